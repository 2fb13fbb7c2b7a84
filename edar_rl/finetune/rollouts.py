"""Latent-policy rollouts in a TorchRL replay buffer on disk (the first step of fine-tuning).

The agent acts through its env (:meth:`~edar_rl.agent.Agent.make_metaworld_env`:
``LatentActionTransform`` decodes each latent and executes ``n_exec`` actions with
``MultiAction``), driven by a TorchRL :class:`~torchrl.collectors.Collector`. Every
*policy step* (one executed chunk) becomes one transition of a
:class:`~torchrl.data.TensorDictReplayBuffer` over a
:class:`~torchrl.data.LazyMemmapStorage` whose files live on disk::

    TensorDict(
        edar: {latent [K, d]            # Z_t the policy emitted (data units)
               visual_tokens [N, D], state_normalized [S], instruction_embedding [E]},  # what it conditioned on
        task_id: int64 []               # TASK_KEY, index into the manifest's task list
        episode: int64 []               # EPISODE_KEY, global id of the episode in this buffer
        episode_index: int64 [1]        # EPISODE_INDEX_KEY, the env's fixed goal / initial state
        next: {edar: {executed_chunk [n_exec, A], executed_steps [1], <same observations>},
               reward [1] (summed over the chunk), done, terminated, truncated, success [1]},
    )

Only whole episodes are stored (the collector's last, unfinished episode of a task is
dropped), images and non-tensor entries (the instruction string) are left out: the
policy conditions on the tokens, and a buffer of plain tensors reloads without
unpickling anything.

**Persistence.** :func:`save_rollout_buffer` is TorchRL's ``ReplayBuffer.dumps`` plus a
JSON manifest (tasks, episodes per task, settings); :func:`load_rollout_buffer` is
``loads``. TorchRL 0.15's ``dumps`` also writes ``prefetch.pkl`` (the prefetch queue,
empty here) which ``loads`` would unpickle; the project loads no pickles of user files,
so the file is removed at save time and a buffer folder holding one is refused.

**Resuming.** :func:`collect_rollouts` saves the buffer after each finished task; rerun
on the same folder it reloads it and collects only the tasks still missing.
"""

from __future__ import annotations

import logging
import math
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType

from edar_rl import keys as K
from edar_rl.checkpoint import atomic_write_json
from edar_rl.devices import collector_devices
from edar_rl.errors import missing_key_error

__all__ = [
    "ROLLOUT_OBSERVATION_KEYS",
    "make_rollout_buffer",
    "save_rollout_buffer",
    "load_rollout_buffer",
    "collect_rollouts",
    "episode_success",
    "successful_transitions",
    "rollout_summary",
]

logger = logging.getLogger(__name__)

#: The conditioning entries a transition keeps at the root and under ``"next"``.
ROLLOUT_OBSERVATION_KEYS: tuple[NestedKey, ...] = (
    K.VISUAL_TOKENS_KEY,
    K.STATE_NORM_KEY,
    K.INSTRUCTION_EMBEDDING_KEY,
)
MANIFEST = "manifest.json"
_BUFFER = "buffer"
_STORAGE = "storage"
_FORMAT = "edar_rollouts/1"


def make_rollout_buffer(
    scratch_dir: str | Path, *, max_size: int = 100_000, batch_size: int | None = None
) -> TensorDictReplayBuffer:
    """An empty rollout buffer whose storage is memory-mapped under ``scratch_dir``.

    Args:
        scratch_dir: folder of the memory-mapped storage files (created on first write).
        max_size: capacity in transitions.
        batch_size: default sample size (``buffer.sample()`` without argument).

    Returns:
        A :class:`~torchrl.data.TensorDictReplayBuffer` with a uniform
        :class:`~torchrl.data.RandomSampler`.
    """
    storage = LazyMemmapStorage(int(max_size), scratch_dir=str(scratch_dir), existsok=True)
    return TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=batch_size)


def save_rollout_buffer(buffer: TensorDictReplayBuffer, path: str | Path, manifest: dict[str, Any]) -> Path:
    """``buffer.dumps(path/buffer)`` plus ``path/manifest.json`` (written last: a manifest means complete).

    Args:
        buffer: the rollout buffer.
        path: folder to write.
        manifest: JSON-serialisable description (tasks, episodes, settings).

    Returns:
        ``path``.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    target = path / _BUFFER
    tmp = path / f".{_BUFFER}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    buffer.dumps(tmp)
    # torchrl writes the (empty) prefetch queue as a pickle; we never load pickles of user files.
    (tmp / "prefetch.pkl").unlink(missing_ok=True)
    if target.exists():
        shutil.rmtree(target)
    tmp.rename(target)
    atomic_write_json(path / MANIFEST, {"format": _FORMAT, **manifest, "num_transitions": len(buffer)})
    return path


def load_rollout_buffer(
    path: str | Path, *, scratch_dir: str | Path | None = None, batch_size: int | None = None
) -> tuple[TensorDictReplayBuffer, dict[str, Any]]:
    """Reloads a folder written by :func:`save_rollout_buffer`.

    Args:
        path: the folder.
        scratch_dir: where the reloaded storage is memory-mapped (default: ``path/storage``).
        batch_size: default sample size.

    Returns:
        ``(buffer, manifest)``.

    Raises:
        FileNotFoundError: no complete buffer in ``path``.
        ValueError: the folder holds a pickle that ``loads`` would execute.
    """
    import json

    path = Path(path)
    if not (path / MANIFEST).exists() or not (path / _BUFFER).exists():
        raise FileNotFoundError(
            f"No rollout buffer in {path}: need {MANIFEST} and {_BUFFER}/ (written by save_rollout_buffer / "
            f"collect_rollouts); found {sorted(p.name for p in path.iterdir()) if path.exists() else 'no folder'}."
        )
    if (path / _BUFFER / "prefetch.pkl").exists():
        raise ValueError(
            f"{path / _BUFFER / 'prefetch.pkl'} would be unpickled by ReplayBuffer.loads; edar_rl loads no pickles. "
            "Delete that file if the buffer is yours (save_rollout_buffer never writes it)."
        )
    manifest = json.loads((path / MANIFEST).read_text())
    buffer = make_rollout_buffer(
        scratch_dir or path / _STORAGE, max_size=int(manifest.get("max_size", 100_000)), batch_size=batch_size
    )
    buffer.loads(path / _BUFFER)
    return buffer, manifest


def _episode_slices(batch: TensorDictBase, wanted: int) -> tuple[TensorDictBase, int]:
    """The first ``wanted`` whole episodes of a flat collector batch (frames in time order)."""
    done = batch.get(("next", K.DONE_KEY)).reshape(-1)
    ends = done.nonzero().reshape(-1)
    n = min(int(ends.numel()), wanted)
    if n == 0:
        return batch[:0], 0
    stop = int(ends[n - 1]) + 1
    kept = batch[:stop]
    lengths = torch.diff(ends[:n], prepend=torch.tensor([-1]))  # (n,) frames per episode
    episode = torch.repeat_interleave(torch.arange(n), lengths)
    kept.set(K.EPISODE_KEY, episode)
    return kept, n


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", *((key,) if isinstance(key, str) else key))


def _select_transition(batch: TensorDictBase) -> TensorDictBase:
    """The entries a stored transition keeps (see the module docstring)."""
    root = [*ROLLOUT_OBSERVATION_KEYS, K.LATENT_KEY, K.ACTION_CHUNK_KEY, K.EPISODE_INDEX_KEY]
    nxt = [
        *ROLLOUT_OBSERVATION_KEYS,
        K.EXECUTED_CHUNK_KEY,
        K.EXECUTED_STEPS_KEY,
        K.REWARD_KEY,
        K.DONE_KEY,
        K.TERMINATED_KEY,
        K.TRUNCATED_KEY,
        K.SUCCESS_KEY,
    ]
    present = set(batch.keys(True, True))
    keys = [k for k in root if k in present] + [_next(k) for k in nxt if _next(k) in present]
    # a raw-chunk agent emits ACTION_CHUNK_KEY instead of a latent
    needed = [_next(K.EXECUTED_CHUNK_KEY), K.LATENT_KEY if K.ACTION_CHUNK_KEY not in present else K.ACTION_CHUNK_KEY]
    missing = [k for k in needed if k not in present]
    if missing:
        raise missing_key_error(
            f"collected transitions lack {missing}", present,
            hint="The env must be the agent's (LatentActionTransform / RawChunkTransform).",
        )
    return batch.select(*keys).clone()


def collect_rollouts(
    agent,
    tasks: Sequence[str],
    *,
    episodes_per_task: int,
    out_dir: str | Path,
    max_episode_steps: int = 500,
    seed: int = 0,
    episode_offset: int = 0,
    exploration: Literal["random", "deterministic"] = "random",
    max_size: int | None = None,
) -> tuple[TensorDictReplayBuffer, dict[str, Any]]:
    """Rolls the agent out with a TorchRL ``Collector`` and stores every policy step on disk.

    One collector per task runs ``episodes_per_task`` consecutive episodes on one env
    (Meta-World's env moves to the next fixed goal on each reset: episodes
    ``episode_offset, episode_offset + 1, ...``). After each task the buffer and its
    manifest are saved in ``out_dir`` (resumable: a rerun skips the saved tasks).

    Args:
        agent: an :class:`~edar_rl.agent.Agent`.
        tasks: Meta-World task names.
        episodes_per_task: whole episodes stored per task.
        out_dir: the buffer folder (see :func:`save_rollout_buffer`).
        max_episode_steps: env-step horizon of an episode (the env truncates there).
        seed: env seed of the first task (task ``i`` uses ``seed + i``).
        episode_offset: first goal index (keep it apart from the evaluation episodes to
            fine-tune on goals that are not tested, e.g. ``100``).
        exploration: ``"random"`` samples ``Z_0 ~ N(0, I)`` in the flow policy
            (``ExplorationType.RANDOM``), ``"deterministic"`` starts it from 0.
        max_size: buffer capacity in transitions (default: the most these episodes can
            produce; the memory map is allocated at full size on disk).

    Returns:
        ``(buffer, manifest)``; the manifest lists ``tasks``, ``episodes`` (per task) and the
        settings.

    Raises:
        ValueError: a rerun on ``out_dir`` with different settings.
    """
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
    if exploration not in ("random", "deterministic"):
        raise ValueError(f"exploration must be 'random' or 'deterministic', got {exploration!r}.")
    out_dir = Path(out_dir)
    # One policy step executes n_exec env steps (the env truncates itself at max_episode_steps).
    horizon = math.ceil(max_episode_steps / agent.n_exec) + 1
    if max_size is None:
        max_size = len(tasks) * episodes_per_task * horizon
    settings = {
        "episodes_per_task": int(episodes_per_task),
        "max_episode_steps": int(max_episode_steps),
        "seed": int(seed),
        "episode_offset": int(episode_offset),
        "exploration": exploration,
        "n_exec": int(agent.n_exec),
        "max_size": int(max_size),
    }
    if (out_dir / MANIFEST).exists():
        buffer, manifest = load_rollout_buffer(out_dir)
        old = {k: manifest.get(k) for k in settings if k != "max_size"}
        if old != {k: v for k, v in settings.items() if k != "max_size"}:
            raise ValueError(
                f"{out_dir} holds rollouts collected with {old}, not {settings}; use another out_dir or the same "
                "settings to resume."
            )
        logger.info("resuming rollouts in %s: %d transitions, tasks done %s", out_dir, len(buffer),
                    list(manifest["episodes"]))
    else:
        buffer = make_rollout_buffer(out_dir / _STORAGE, max_size=max_size)
        manifest = {**settings, "tasks": [], "episodes": {}, "next_episode": 0}
    mode = ExplorationType.RANDOM if exploration == "random" else ExplorationType.DETERMINISTIC
    actor = agent.actor()  # on the agent's device; the collector carries observations there and actions back
    for i, task in enumerate(tasks):
        if task in manifest["episodes"]:
            continue
        env = agent.make_metaworld_env(
            task, episode_index=episode_offset, seed=seed + i, max_episode_steps=max_episode_steps
        )
        collector = Collector(
            env,
            actor,
            frames_per_batch=horizon,
            total_frames=-1,
            exploration_type=mode,
            auto_register_policy_transforms=False,  # the flow actor reads no is_init flag
            **collector_devices(agent.device),
        )
        batches: list[TensorDictBase] = []
        done = 0
        try:
            for batch in collector:
                batches.append(_select_transition(batch))
                done += int(batch.get(("next", K.DONE_KEY)).sum())
                if done >= episodes_per_task:
                    break
        finally:
            collector.shutdown()
            env.close()
        data, n = _episode_slices(torch.cat(batches), episodes_per_task)
        if task not in manifest["tasks"]:
            manifest["tasks"].append(task)
        task_id = manifest["tasks"].index(task)
        count = data.batch_size.numel()
        data.set(K.TASK_KEY, torch.full(data.shape, task_id, dtype=torch.long))
        data.set(K.EPISODE_KEY, data.get(K.EPISODE_KEY) + int(manifest["next_episode"]))
        capacity = int(manifest["max_size"])
        if len(buffer) + count > capacity:
            # the round-robin writer would silently overwrite the oldest rollouts
            raise ValueError(
                f"{out_dir} holds {len(buffer)} of {capacity} transitions and {task} adds {count}: "
                "collect the extra tasks into a new out_dir (or pass a larger max_size to a fresh one)."
            )
        buffer.extend(data)
        manifest["next_episode"] = int(manifest["next_episode"]) + n
        successes = int(episode_success(data).reshape(-1)[_first_frames(data)].sum())
        manifest["episodes"][task] = {"episodes": n, "successes": successes, "transitions": count}
        logger.info("%s: %d episodes, %d successful, %d transitions", task, n, successes, count)
        save_rollout_buffer(buffer, out_dir, manifest)
    return buffer, manifest


def _first_frames(data: TensorDictBase) -> torch.Tensor:
    ep = data.get(K.EPISODE_KEY).reshape(-1)
    first = torch.ones_like(ep, dtype=torch.bool)
    first[1:] = ep[1:] != ep[:-1]
    return first


def episode_success(data: TensorDictBase, *, success_key: NestedKey = K.SUCCESS_KEY,
                    episode_key: NestedKey = K.EPISODE_KEY) -> torch.Tensor:
    """Per transition: did its episode succeed at any step? ``bool [N]``.

    Args:
        data: transitions with ``("next", success_key)`` and ``episode_key`` (any order).
        success_key: the success flag.
        episode_key: the episode id.
    """
    keys = data.keys(True, True)
    nxt = _next(success_key)
    for key in (nxt, episode_key):
        if key not in keys:
            raise missing_key_error(f"episode_success needs {key!r}", keys)
    success = data.get(nxt).reshape(-1).bool()
    episode = data.get(episode_key).reshape(-1).long()
    ids, inverse = torch.unique(episode, return_inverse=True)
    per_episode = torch.zeros(ids.numel(), dtype=torch.long).index_add_(0, inverse, success.long()) > 0
    return per_episode[inverse]


def successful_transitions(data: TensorDictBase, **kwargs: Any) -> TensorDictBase:
    """The transitions of successful episodes (self-imitation data); keyword args as :func:`episode_success`."""
    return data[episode_success(data, **kwargs)]


def rollout_summary(data: TensorDictBase, tasks: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per task: episodes, successful episodes and their rate in a rollout storage."""
    ep = data.get(K.EPISODE_KEY).reshape(-1)
    task = data.get(K.TASK_KEY).reshape(-1)
    ok = episode_success(data)
    out: dict[str, dict[str, float]] = {}
    for tid, name in enumerate(tasks):
        mask = task == tid
        ids = torch.unique(ep[mask])
        succ = torch.unique(ep[mask & ok])
        n = int(ids.numel())
        out[name] = {"episodes": n, "successes": int(succ.numel()), "success_rate": succ.numel() / n if n else 0.0}
    return out
