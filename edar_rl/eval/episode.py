"""One evaluation episode: the work item, its deterministic rollout and its record.

A benchmark protocol is a list of :class:`EpisodeSpec` work items and an episode function
(:data:`EpisodeFn`) that turns one item into a JSON record: :func:`rollout_episode` for the
single-task protocols (Meta-World, LIBERO), :func:`edar_rl.eval.calvin.run_chain` for CALVIN's
chains. Both build a fresh env from the item, re-seed torch / numpy / random with its seed and
roll out under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` with
:func:`rollout_with_stats`, so a record depends on the item and the policy only.
:mod:`edar_rl.eval.runner` runs the items on worker processes (or Ray) and keeps the log.

The rollout itself is TorchRL's :meth:`~torchrl.envs.EnvBase.rollout` with
``break_when_any_done=True``; nothing here steps an env by hand.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import random
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from edar_rl.errors import missing_key_error
from edar_rl.keys import EXECUTED_STEPS_KEY, IMAGE_KEY, REWARD_KEY, SUCCESS_KEY

logger = logging.getLogger(__name__)

__all__ = [
    "EpisodeSpec",
    "EpisodeFn",
    "rollout_episode",
    "rollout_with_stats",
    "rollout_stats",
    "rollout_frames",
    "save_video",
    "record_video",
    "seed_everything",
    "reset_policy",
    "specs_from",
]


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation work item.

    Args:
        task: task name as the env factory understands it (``"reach-v3"``,
            ``"libero_spatial/3"``, ``"calvin"``).
        episode_index: index of the episode within the task; selects the
            initial state / goal (Meta-World goal index, LIBERO init state,
            CALVIN chain).
        seed: seed of the episode (env and policy RNGs).
        max_steps: cap on policy steps of the rollout.
        payload: JSON-serialisable extra data the episode function reads (a
            CALVIN chain's initial condition and instructions).
    """

    task: str
    episode_index: int
    seed: int
    max_steps: int
    payload: Mapping[str, Any] | None = None

    @property
    def key(self) -> tuple[str, int]:
        """``(task, episode_index)``: unique within a run."""
        return (self.task, self.episode_index)

    def describe(self) -> str:
        """Human-readable identity used in error messages."""
        return f"task={self.task!r} episode_index={self.episode_index} seed={self.seed}"


#: ``episode_fn(spec, env_factory, policy) -> record`` — runs one item in a worker.
EpisodeFn = Callable[[EpisodeSpec, Callable[..., Any], Callable[[TensorDictBase], TensorDictBase]], dict]


def specs_from(tasks: Iterable[str], episodes_per_task: int, *, seed: int, max_steps: int) -> list[EpisodeSpec]:
    """``episodes_per_task`` items per task, episode ``i`` seeded ``seed + i``.

    The seed depends on the episode index only, so the same goal/initial state
    gets the same seed in every run, whatever the task order or worker count.
    """
    return [EpisodeSpec(task, i, seed + i, max_steps) for task in tasks for i in range(episodes_per_task)]


def seed_everything(seed: int) -> None:
    """Seed torch, numpy's legacy global generator and :mod:`random` with ``seed``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def reset_policy(policy: Any) -> None:
    """Call ``policy.reset()`` where the policy has one."""
    # Stateful policies (chunk queues, recurrent states) must not leak across episodes.
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()


def rollout_stats(rollout: TensorDictBase, *, success_key=SUCCESS_KEY) -> dict:
    """Success / length / return of one rollout of batch size ``[T]``.

    Returns:
        ``success`` (at any step), ``length`` (policy steps), ``env_steps`` (simulator steps,
        from :data:`~edar_rl.keys.EXECUTED_STEPS_KEY` under chunked execution), ``success_step``
        (the first successful policy step or ``None``) and ``return`` (NaN without rewards).
    """
    nxt = rollout.get("next")
    keys = nxt.keys(True, True)
    if success_key not in keys:
        raise missing_key_error(
            f"The rollout has no success entry at ('next', {success_key!r})", keys, noun="Keys under 'next'",
            hint="The env must emit a boolean success flag (edar_rl.keys.SUCCESS_KEY) at every step.",
        )
    success = nxt.get(success_key).reshape(rollout.shape[0], -1).any(-1)  # (T,)
    success_steps = success.nonzero()
    length = int(rollout.shape[0])
    # ("next", ...) holds what each policy step executed; the root copy is the previous step's
    # (zero after reset), so summing it would drop the last chunk.
    env_steps = int(nxt.get(EXECUTED_STEPS_KEY).sum()) if EXECUTED_STEPS_KEY in keys else length
    ret = float(nxt.get(REWARD_KEY).sum()) if REWARD_KEY in keys else float("nan")
    return {
        "success": bool(success.any()),
        "length": length,
        "env_steps": env_steps,
        "success_step": int(success_steps[0, 0]) if success_steps.numel() else None,
        "return": ret,
    }


def rollout_with_stats(
    env,
    policy: Callable[[TensorDictBase], TensorDictBase],
    max_steps: int,
    *,
    tensordict: TensorDictBase | None = None,
    success_key=SUCCESS_KEY,
) -> tuple[TensorDictBase, dict]:
    """Reset the policy, roll out deterministically until done, and summarise the rollout.

    Args:
        env: the env (already reset when ``tensordict`` is given).
        policy: the acting policy.
        max_steps: cap on policy steps.
        tensordict: the observation to start from without a reset (a CALVIN chain's next
            subtask); ``None`` lets the rollout reset the env.
        success_key: boolean success entry.

    Returns:
        The rollout ``[T]`` and its :func:`rollout_stats`.
    """
    reset_policy(policy)
    start = {} if tensordict is None else {"auto_reset": False, "tensordict": tensordict}
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = env.rollout(max_steps, policy, break_when_any_done=True, auto_cast_to_device=True, **start)
    return rollout, rollout_stats(rollout, success_key=success_key)


def rollout_frames(rollout: TensorDictBase, image_key=IMAGE_KEY) -> np.ndarray:
    """``(T+1, H, W*M, 3)`` uint8 frames of a rollout, views side by side, the final one included."""
    keys = rollout.keys(True, True)
    if image_key not in keys:
        raise missing_key_error(
            f"Video requested but the rollout has no {image_key!r} entry", keys,
            hint="Build the env with rendering on (e.g. MetaWorldEnv(render=True)).",
        )
    imgs = torch.cat([rollout.get(image_key), rollout.get(("next", *_as_tuple(image_key)))[-1:]], 0)
    if imgs.ndim == 4:  # (T, 3, H, W): a single view
        imgs = imgs.unsqueeze(1)
    # (T, M, 3, H, W) -> (T, H, M*W, 3)
    t, m, c, h, w = imgs.shape
    return imgs.permute(0, 3, 1, 4, 2).reshape(t, h, m * w, c).to(torch.uint8).cpu().numpy()


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def save_video(frames: np.ndarray, path: str | Path, fps: int = 20) -> Path:
    """Write ``(T, H, W, 3)`` uint8 frames as mp4 (with ``imageio-ffmpeg``) or GIF.

    Args:
        frames: video frames.
        path: target path without or with extension; the extension is chosen
            from what is installed (``.mp4`` needs ``pip install imageio-ffmpeg``).
        fps: frames per second.

    Returns:
        The written path.
    """
    try:
        import imageio.v2 as imageio
    except ImportError as err:
        raise ImportError(
            f"Writing evaluation videos needs imageio ({err}): pip install imageio (and imageio-ffmpeg for mp4)."
        ) from err

    path = Path(path)
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        path = path.with_suffix(".mp4")
        imageio.mimsave(path, list(frames), fps=fps, macro_block_size=1)
    else:
        path = path.with_suffix(".gif")
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
    return path


def rollout_episode(
    spec: EpisodeSpec,
    env_factory: Callable[..., Any],
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    video_path: str | None = None,
    image_key=IMAGE_KEY,
    success_key=SUCCESS_KEY,
) -> dict:
    """Run one single-task episode: fresh env, one ``env.rollout``, success at any step.

    Args:
        spec: the work item.
        env_factory: ``env_factory(task, episode_index, seed) -> EnvBase``.
        policy: the acting policy.
        video_path: where to save the episode's frames (``None``: no video).
        image_key: frames for the video.
        success_key: boolean success entry.

    Returns:
        The record fields ``success``, ``length`` (policy steps), ``env_steps``
        (simulator steps; differs from ``length`` under chunked execution),
        ``success_step`` and ``return`` (plus ``video``, or ``video_error`` when writing it failed).
    """
    seed_everything(spec.seed)
    env = env_factory(spec.task, spec.episode_index, spec.seed)
    try:
        rollout, rec = rollout_with_stats(env, policy, spec.max_steps, success_key=success_key)
        if video_path is not None:
            record_video(rec, lambda: rollout_frames(rollout, image_key), video_path, spec=spec)
    finally:
        env.close()
    return rec


def record_video(rec: dict, frames: Callable[[], np.ndarray], path: str | Path, *, spec: EpisodeSpec) -> dict:
    """Write the episode's video into ``rec["video"]``; a failure goes to ``rec["video_error"]``.

    The episode already ran: a missing image entry or video writer must not turn its result
    into an env error (and a rerun of the episode).

    Args:
        rec: the episode record, updated in place.
        frames: returns the ``(T, H, W, 3)`` frames (called here, so that its errors are caught too).
        path: the video path without extension.
        spec: the episode, named in the warning.

    Returns:
        ``rec``.
    """
    try:
        rec["video"] = str(save_video(frames(), path))
    except Exception as err:  # noqa: BLE001 - any video failure is reported, never fatal
        rec["video_error"] = f"{type(err).__name__}: {err}"
        logger.warning("No video for episode %s: %s", spec.describe(), rec["video_error"])
    return rec
