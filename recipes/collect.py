"""Collect scripted-expert demonstrations (Meta-World or LIBERO) into an edar_rl dataset directory.

Commands::

    edar-rl collect tasks=[reach-v3,button-press-topdown-v3] episodes_per_task=20 out_dir=data/demo
    edar-rl collect benchmark=libero "suites=[libero_object]" episodes_per_task=20 out_dir=data/libero_object
    edar-rl collect benchmark=libero "suites=[libero_spatial]" "tasks=[0,3]" render=false out_dir=data/spatial

Parallel over processes by task, a progress bar, resumable (a rerun skips finished task
shards), reproducible (same seed -> identical data, for any number of workers); only successful
episodes are kept by default and the number dropped is logged and stored in ``meta.json``, with
the expert's success per task (also ``<out_dir>/collection.md``). ``teleop_noise_scale=1.0``
perturbs the experts like a human operator (correlated drift, pauses, corrective detours;
:mod:`edar_rl.data.demo_noise`); raise ``max_attempts_per_task`` with it.

``benchmark=libero`` (inside ``.venv-libero``) runs LIBERO's scripted pick-and-place expert
(:mod:`edar_rl.data.collect_libero`) in the evaluation env, from the suites' fixed initial states:
``tasks`` are then task indices of every suite in ``suites`` (all by default), the views
LIBERO's ``agentview`` and wrist camera at 128 px, upright and named as ``edar-rl evaluate
benchmark=libero`` renders them, so an agent trained on the dataset evaluates with no renaming.
The expert does the pick-and-place goals (LIBERO-Object, LIBERO-Spatial, some LIBERO-10 tasks); a
task it cannot do is refused before anything runs, naming the suite's tasks it can.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from edar_rl.data.collect import collect_metaworld_demos
from edar_rl.errors import ConfigError

from .utils import to_container

#: ``tasks: null`` of ``benchmark=metaworld`` (the four tasks of ``edar-rl demo``).
METAWORLD_TASKS = ("button-press-topdown-v3", "drawer-close-v3", "reach-v3", "window-open-v3")
#: The benchmark's value of each option left ``null``.
DEFAULTS: dict[str, dict[str, Any]] = {
    "metaworld": {"tasks": list(METAWORLD_TASKS), "image_size": 64, "camera_names": ["corner", "corner2"],
                  "max_episode_steps": 500},
    "libero": {"tasks": None, "image_size": 128, "camera_names": ["agentview", "robot0_eye_in_hand"],
               "max_episode_steps": None, "sim_state": "privileged"},
}
#: Options only ``benchmark=libero`` reads, and the value that leaves them unset for Meta-World.
LIBERO_ONLY = {"sim_state": None, "first_init_state": 0}


def resolve(c: dict[str, Any]) -> dict[str, Any]:
    """The config with every ``null`` option of :data:`DEFAULTS` set to its benchmark's value.

    Raises:
        ConfigError: an unknown benchmark, or a Meta-World-only option set for LIBERO.
    """
    benchmark = str(c.get("benchmark") or "metaworld")
    if benchmark not in DEFAULTS:
        raise ConfigError(f"benchmark={benchmark!r} is not one of {sorted(DEFAULTS)}", key="benchmark",
                          hint="pass benchmark=metaworld or benchmark=libero (CALVIN ships no scripted expert)")
    out = {**c, "benchmark": benchmark}
    for key, default in DEFAULTS[benchmark].items():
        if out.get(key) is None:
            out[key] = default
    if benchmark == "metaworld":
        for key, unset in LIBERO_ONLY.items():
            if out.get(key, unset) != unset:
                raise ConfigError(f"{key}={out[key]} with benchmark=metaworld", key=key,
                                  hint=f"{key} is a LIBERO option: leave it unset, or pass benchmark=libero")
    if benchmark == "libero" and float(out.get("goal_marker_size") or 0.0) > 0:
        raise ConfigError(f"goal_marker_size={out['goal_marker_size']} with benchmark=libero", key="goal_marker_size",
                          hint="goal markers are Meta-World's: leave goal_marker_size at 0")
    return out


def main(cfg: DictConfig) -> dict[str, Any]:
    c = resolve(to_container(cfg))
    common = dict(
        image_size=int(c["image_size"]),
        camera_names=tuple(c["camera_names"]),
        render=bool(c["render"]),
        num_workers=int(c["num_workers"]),
        seed=int(c["seed"]),
        keep_failed=bool(c.get("keep_failed", False)),
        max_attempts_per_task=c.get("max_attempts_per_task"),
        steps_after_success=int(c.get("steps_after_success", 8)),
        teleop_noise_scale=float(c.get("teleop_noise_scale", 0.0)),
        progress=bool(c.get("progress", True)),
    )
    if c["benchmark"] == "libero":
        from edar_rl.data.collect_libero import collect_libero_demos

        steps = c["max_episode_steps"]
        out = collect_libero_demos(
            list(c["suites"]), int(c["episodes_per_task"]), c["out_dir"], task_ids=c["tasks"],
            render_quality=str(c.get("render_quality", "default")), sim_state=str(c["sim_state"]),
            first_init_state=int(c.get("first_init_state", 0)),
            max_episode_steps=None if steps is None else int(steps), **common,
        )
    else:
        out = collect_metaworld_demos(
            c["tasks"], int(c["episodes_per_task"]), c["out_dir"],
            goal_marker_size=float(c.get("goal_marker_size", 0.0)), max_episode_steps=int(c["max_episode_steps"]),
            **common,
        )
    return {"dataset_dir": str(Path(out))}
