"""Collect scripted Meta-World demonstrations into an edar_rl dataset directory.

Command::

    edar-rl collect tasks=[reach-v3,button-press-topdown-v3] episodes_per_task=20 out_dir=data/demo

Parallel over processes by task, a progress bar, resumable (a rerun skips finished task
shards), reproducible (same seed -> identical data); only successful episodes are kept by
default and the number dropped is logged and stored in ``meta.json``. ``teleop_noise_scale=1.0``
perturbs the experts like a human operator (correlated drift, pauses, corrective detours;
:mod:`edar_rl.data.demo_noise`); raise ``max_attempts_per_task`` with it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from edar_rl.data.collect import collect_metaworld_demos

from .utils import to_container


def main(cfg: DictConfig) -> dict[str, Any]:
    c = to_container(cfg)
    out = collect_metaworld_demos(
        c["tasks"],
        int(c["episodes_per_task"]),
        c["out_dir"],
        image_size=int(c["image_size"]),
        camera_names=tuple(c["camera_names"]),
        render=bool(c["render"]),
        num_workers=int(c["num_workers"]),
        seed=int(c["seed"]),
        keep_failed=bool(c.get("keep_failed", False)),
        max_attempts_per_task=c.get("max_attempts_per_task"),
        teleop_noise_scale=float(c.get("teleop_noise_scale", 0.0)),
        goal_marker_size=float(c.get("goal_marker_size", 0.0)),
        max_episode_steps=int(c.get("max_episode_steps", 500)),
        progress=bool(c.get("progress", True)),
    )
    return {"dataset_dir": str(Path(out))}
