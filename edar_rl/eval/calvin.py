"""CALVIN long-horizon evaluation: 1000 chains of 5 instructions, as the official benchmark.

The chains, their symbolic initial states and the scenes those become are generated in
:mod:`edar_rl.eval.calvin_chains` (our faithful re-implementation of ``calvin_agent``'s
generator).

Evaluation (``evaluate_policy.py``): the env is reset once per chain to the
chain's initial state; each subtask then runs from the scene the previous one
left, for at most 360 simulator steps, with CALVIN's task oracle checked at
every step (relative to the scene at the start of the subtask); the chain stops
at the first failure. Reported: the fraction of chains with at least ``k``
completed subtasks for ``k = 1..5`` ("1/5 … 5/5") and the average number
completed ("Avg. Len.").

Env contract (met by :class:`edar_rl.envs.libs.calvin.CalvinWrapper`, possibly
under transforms): ``env.reset(robot_obs=..., scene_obs=..., subtask=...,
episode_index=...)`` starts a chain; the innermost env's
``set_subtask(subtask)`` starts the next subtask from the current scene (its
observation then goes through every transform's reset hook, as
:class:`~torchrl.envs.TransformedEnv` does on reset); the env truncates after
``max_episode_steps`` (360) simulator steps per subtask and emits a boolean
``success``, terminating on it.

Examples:
    >>> from edar_rl.eval.calvin import calvin_chain_specs
    >>> calvin_chain_specs(2)[0].payload["sequence"]
    ['rotate_blue_block_right', 'move_slider_right', 'lift_red_block_slider', 'place_in_slider', 'turn_off_lightbulb']
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from edar_rl.eval.calvin_chains import CHAIN_LEN, NUM_SEQUENCES, get_sequences, initial_condition_to_obs
from edar_rl.eval.episode import EpisodeSpec, record_video, rollout_frames, rollout_with_stats, seed_everything
from edar_rl.eval.runner import count_note, run_protocol
from edar_rl.keys import IMAGE_KEY, SUCCESS_KEY

if TYPE_CHECKING:
    from typing_extensions import Unpack

    from edar_rl.eval.runner import RunOptions

__all__ = [
    "EP_LEN",
    "calvin_chain_specs",
    "run_chain",
    "aggregate_calvin",
    "calvin_markdown",
    "evaluate_calvin",
]

logger = logging.getLogger(__name__)

#: Simulator steps per subtask in the official evaluation.
EP_LEN = 360

# ----------------------------------------------------------------------------- running chains
def calvin_chain_specs(
    num_chains: int = NUM_SEQUENCES, *, seed: int = 0, max_steps: int = EP_LEN, task: str = "calvin"
) -> list[EpisodeSpec]:
    """Work items for the first ``num_chains`` of the official 1000 chains.

    Args:
        num_chains: how many chains (a prefix of the official list; 1000 for the
            official number).
        seed: seed of chain 0 (chain ``i`` uses ``seed + i``, for the policy's RNG).
        max_steps: policy-step cap per subtask (the env truncates at 360 simulator steps).
        task: the ``task`` passed to the env factory.

    Returns:
        One :class:`~edar_rl.eval.runner.EpisodeSpec` per chain, its payload the
        symbolic initial state and the subtask names.
    """
    if not 1 <= num_chains <= NUM_SEQUENCES:
        raise ValueError(f"num_chains must be in [1, {NUM_SEQUENCES}], got {num_chains}.")
    chains = get_sequences(NUM_SEQUENCES)[:num_chains]
    return [
        EpisodeSpec(task, i, seed + i, max_steps, payload={"initial_state": st, "sequence": list(seq)})
        for i, (st, seq) in enumerate(chains)
    ]


def _start_next_subtask(env, subtask: str) -> TensorDictBase:
    """Start ``subtask`` from the current scene and pass the observation through every transform's reset."""
    if isinstance(env, TransformedEnv):
        inner = _start_next_subtask(env.base_env, subtask)
        return env.transform._reset(inner.empty(), inner)
    set_subtask = getattr(env, "set_subtask", None)
    if set_subtask is None:
        raise TypeError(
            f"CALVIN chains need an env with set_subtask(subtask) (CalvinWrapper, possibly under "
            f"TransformedEnv); got {type(env).__name__}, which has none."
        )
    return set_subtask(subtask)


def run_chain(
    spec: EpisodeSpec,
    env_factory: Callable[..., Any],
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    video_path: str | None = None,
    image_key=IMAGE_KEY,
    success_key=SUCCESS_KEY,
) -> dict:
    """Run one 5-instruction chain; stop at the first failed subtask.

    Args:
        spec: a chain item from :func:`calvin_chain_specs`.
        env_factory: ``env_factory(task, episode_index, seed) -> env`` meeting the
            contract in the module docstring.
        policy: the acting policy (reset before every subtask, as the original
            calls ``model.reset()``).
        video_path: film the whole chain there.
        image_key: frames for the video.
        success_key: the subtask success entry.

    Returns:
        ``completed`` (0..5), ``success`` (all 5), ``length``/``env_steps``
        (totals), ``subtasks`` (per attempted subtask: name, success, length,
        env_steps), plus the chain's ``initial_state`` and ``sequence``.
    """
    if not spec.payload or "sequence" not in spec.payload or "initial_state" not in spec.payload:
        raise KeyError(f"CALVIN chain item {spec.describe()} needs payload keys 'initial_state' and 'sequence'.")
    sequence = list(spec.payload["sequence"])
    robot_obs, scene_obs = initial_condition_to_obs(spec.payload["initial_state"])
    seed_everything(spec.seed)
    env = env_factory(spec.task, spec.episode_index, spec.seed)
    subtasks, rollouts = [], []
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            for i, subtask in enumerate(sequence):
                if i == 0:
                    td = env.reset(
                        robot_obs=robot_obs, scene_obs=scene_obs, subtask=subtask, episode_index=spec.episode_index
                    )
                else:
                    td = _start_next_subtask(env, subtask)
                rollout, stats = rollout_with_stats(env, policy, spec.max_steps, tensordict=td, success_key=success_key)
                subtasks.append(
                    {"subtask": subtask, "success": stats["success"], "length": stats["length"],
                     "env_steps": stats["env_steps"]}
                )
                if video_path is not None:
                    rollouts.append(rollout)
                if not stats["success"]:
                    break  # the official protocol stops the chain at the first failure
        completed = sum(1 for s in subtasks if s["success"])
        rec = {
            "success": completed == len(sequence),
            "completed": completed,
            "length": sum(s["length"] for s in subtasks),
            "env_steps": sum(s["env_steps"] for s in subtasks),
            "subtasks": subtasks,
            "initial_state": dict(spec.payload["initial_state"]),
            "sequence": sequence,
        }
        if video_path is not None:
            record_video(
                rec, lambda: np.concatenate([rollout_frames(r, image_key) for r in rollouts], 0), video_path, spec=spec
            )
    finally:
        env.close()
    return rec


def aggregate_calvin(records: Sequence[Mapping[str, Any]]) -> dict:
    """Chain success rates 1/5 … 5/5, average length and per-subtask success.

    Args:
        records: chain records (``completed``, ``subtasks``).

    Returns:
        ``{"chain_sr": {"1": ..., ..., "5": ...}, "avg_len": ..., "task_info":
        {subtask: {"success", "total"}}, "num_chains": n, "errors": n}`` —
        ``chain_sr[k]`` is the fraction of chains that completed at least ``k``
        subtasks in a row (the official ``count_success``).
    """
    n = len(records)
    completed = [int(r.get("completed", 0)) for r in records]
    chain_sr = {str(k): (sum(c >= k for c in completed) / n if n else float("nan")) for k in range(1, CHAIN_LEN + 1)}
    ok, total = Counter(), Counter()
    for r in records:
        for s in r.get("subtasks", []):
            total[s["subtask"]] += 1
            ok[s["subtask"]] += int(bool(s["success"]))
    return {
        "chain_sr": chain_sr,
        "avg_len": sum(completed) / n if n else float("nan"),
        "task_info": {t: {"success": ok[t], "total": total[t]} for t in sorted(total)},
        "num_chains": n,
        "errors": sum(1 for r in records if "error" in r),
    }


def calvin_markdown(summary: Mapping[str, Any], *, title: str = "CALVIN") -> str:
    """The paper-style row (1/5 … 5/5, Avg. Len.) plus per-subtask success."""
    sr = summary["chain_sr"]
    lines = [
        f"## {title}",
        "",
        "| 1/5 | 2/5 | 3/5 | 4/5 | 5/5 | Avg. Len. |",
        "|---|---|---|---|---|---|",
        "| " + " | ".join(f"{100 * sr[str(k)]:.1f}" for k in range(1, 6)) + f" | {summary['avg_len']:.2f} |",
        "",
        count_note(summary["num_chains"], "chains of 5 instructions", summary["errors"]),
        "",
        "| subtask | success | attempts | rate (%) |",
        "|---|---|---|---|",
    ]
    for t, info in summary["task_info"].items():
        lines.append(f"| {t} | {info['success']} | {info['total']} | {100 * info['success'] / info['total']:.1f} |")
    return "\n".join(lines) + "\n"


def evaluate_calvin(
    env_factory: Callable[..., Any],
    *,
    policy: Callable | None = None,
    policy_factory: Callable[[str], Any] | None = None,
    num_chains: int = NUM_SEQUENCES,
    seed: int = 0,
    max_steps: int = EP_LEN,
    out_dir: str | Path | None = None,
    episode_timeout_s: float = 3600.0,
    video_episodes: Collection[int] = (),
    **run_options: Unpack[RunOptions],
) -> dict:
    """Evaluate a policy on CALVIN's multi-step chains (see the module docstring).

    Args:
        env_factory: picklable ``env_factory(task, episode_index, seed)``, e.g.
            building ``CalvinEnv(scene="calvin_scene_D", ...)`` plus the policy's
            transforms. One env per process (pybullet).
        policy: picklable policy (exclusive with ``policy_factory``).
        policy_factory: picklable ``task -> policy`` (called with ``"calvin"``).
        num_chains: a prefix of the official 1000 chains.
        seed: seed of chain 0.
        max_steps: policy-step cap per subtask.
        out_dir: ``episodes.jsonl`` (one line per chain), ``results.json``,
            ``results.md``, ``videos/``; a rerun resumes.
        episode_timeout_s: wall-clock limit per chain.
        video_episodes: chain indices to film.
        **run_options: workers, backend, retries, progress bar: see
            :class:`~edar_rl.eval.runner.RunOptions`.

    Returns:
        :func:`aggregate_calvin`'s summary plus ``"episodes"`` (every chain record).
    """
    specs = calvin_chain_specs(num_chains, seed=seed, max_steps=max_steps)
    protocol = {"benchmark": "calvin", "num_chains": num_chains, "seed": seed, "max_steps": max_steps}
    return run_protocol(
        specs, env_factory, protocol=protocol, aggregate=aggregate_calvin, markdown=calvin_markdown,
        policy=policy, policy_factory=policy_factory, episode_fn=run_chain, out_dir=out_dir,
        episode_timeout_s=episode_timeout_s, video_episodes=[("calvin", int(i)) for i in video_episodes],
        **run_options,
    )
