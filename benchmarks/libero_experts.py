"""Success of the scripted LIBERO experts per task, over the suites' fixed initial states.

Command (inside ``.venv-libero``)::

    python benchmarks/libero_experts.py --suites libero_object libero_spatial --init-states 0 1 2 \\
        --out runs/libero_experts.md
    python benchmarks/libero_experts.py --suites libero_10 --tasks 0 1 7 --init-states 0 1

Each episode follows the evaluation protocol of :class:`~edar_rl.envs.libs.libero.LiberoEnv`
(the task's initial state ``i``, 10 no-op settle steps, the suite's step limit, success by the task's
own predicate at any step) on LIBERO's robosuite env with no camera (the expert reads the
simulator); :class:`~edar_rl.envs.libs.libero_experts.LiberoPickPlaceExpert` acts. Prints a
markdown table, per task and per suite; ``--out`` writes it too.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np


def run_task(suite: str, task_id: int, init_states: list[int]) -> list[dict]:
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv

    from edar_rl.envs.libs.libero import LIBERO_MAX_STEPS, LIBERO_SETTLE_STEPS, _ensure_libero_config
    from edar_rl.envs.libs.libero_experts import LiberoPickPlaceExpert

    _ensure_libero_config()
    bench = benchmark.get_benchmark_dict()[suite]()
    task = bench.get_task(task_id)
    env = ControlEnv(bddl_file_name=f"{get_libero_path('bddl_files')}/{task.problem_folder}/{task.bddl_file}",
                     use_camera_obs=False, has_offscreen_renderer=False)
    states, rows = bench.get_task_init_states(task_id), []
    try:
        for i in init_states:
            start = time.perf_counter()
            env.reset()
            obs = env.set_init_state(states[i % len(states)])
            for _ in range(LIBERO_SETTLE_STEPS):
                obs, *_ = env.step(np.r_[np.zeros(6), -1.0])
            expert, success, steps = LiberoPickPlaceExpert(env.env), False, 0
            for steps in range(1, LIBERO_MAX_STEPS[suite] + 1):
                obs, *_ = env.step(expert(obs["robot0_eef_pos"]))
                if env.env._check_success():
                    success = True
                    break
            rows.append({"task": f"{suite}/{task_id}", "name": task.name, "init_state": i, "success": success,
                         "steps": steps, "seconds": time.perf_counter() - start})
            print(f"{suite}/{task_id} init {i}: success={success} steps={steps}", flush=True)
    finally:
        env.close()
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| task | instruction (task name) | success | episodes | mean steps |", "|---|---|---|---|---|"]
    suites: dict[str, list[bool]] = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        mine = [r for r in rows if r["task"] == task]
        ok = [r["success"] for r in mine]
        suites.setdefault(task.split("/")[0], []).extend(ok)
        lines.append(f"| {task} | {mine[0]['name']} | {100 * np.mean(ok):.0f}% | {len(ok)} | "
                     f"{np.mean([r['steps'] for r in mine]):.0f} |")
    lines += ["", "| suite | success | episodes |", "|---|---|---|"]
    lines += [f"| {s} | {100 * np.mean(ok):.1f}% | {len(ok)} |" for s, ok in suites.items()]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", nargs="+", default=["libero_object", "libero_spatial"])
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--init-states", nargs="+", type=int, default=list(range(50)))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    start = time.perf_counter()
    rows = [r for suite in args.suites for t in args.tasks for r in run_task(suite, t, args.init_states)]
    text = table(rows) + f"\nwall time {time.perf_counter() - start:.0f} s\n"
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
