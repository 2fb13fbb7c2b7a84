"""Success of the scripted LIBERO experts per task, over the suites' fixed initial states.

Command (inside ``.venv-libero``)::

    python benchmarks/libero_experts.py --suites libero_object libero_spatial --init-states 0 1 2 \\
        --out runs/libero_experts
    python benchmarks/libero_experts.py --suites libero_10 --tasks 0 1 4 5 6 7 --init-states 0 1

Each episode follows the evaluation protocol of :class:`~edar_rl.envs.libs.libero.LiberoEnv`
(the task's initial state ``i``, 10 no-op settle steps, the suite's step limit, success by the task's
own predicate at any step) on LIBERO's robosuite env with no camera (the expert reads the
simulator); :class:`~edar_rl.envs.libs.libero_experts.LiberoPickPlaceExpert` acts. Prints a
markdown table, per task and per suite, with the check against issue 31's bar (:data:`BAR_SUITE` mean
success over a suite's tasks and :data:`BAR_TASK` on every task; for LIBERO-10, at least
:data:`BAR_LIBERO_10_TASKS` tasks at :data:`BAR_SUITE`); ``--out`` is a folder that gets
``results.json`` (every episode, the summary, the wall time, the CPU) and ``results.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

#: Issue 31's bar: mean success over a suite's tasks, success on every task, LIBERO-10 tasks at the suite bar.
BAR_SUITE, BAR_TASK, BAR_LIBERO_10_TASKS = 0.90, 0.70, 2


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


def summarize(rows: list[dict]) -> dict:
    """Per-task and per-suite success, and the bar check (LIBERO-10: tasks at the suite bar counted)."""
    tasks = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        mine = [r for r in rows if r["task"] == task]
        tasks[task] = {"name": mine[0]["name"], "success": float(np.mean([r["success"] for r in mine])),
                       "episodes": len(mine), "mean_steps": float(np.mean([r["steps"] for r in mine]))}
    suites = {}
    for suite in dict.fromkeys(t.split("/")[0] for t in tasks):
        mine = {t: v for t, v in tasks.items() if t.startswith(suite + "/")}
        rates = [v["success"] for v in mine.values()]
        entry = {"success": float(np.mean(rates)), "tasks": len(mine), "episodes": sum(v["episodes"] for v in mine.values()),
                 "min_task": min(rates)}
        if suite == "libero_10":
            entry["tasks_at_bar"] = sum(r >= BAR_SUITE for r in rates)
            entry["meets_bar"] = entry["tasks_at_bar"] >= BAR_LIBERO_10_TASKS
        else:
            entry["meets_bar"] = entry["success"] >= BAR_SUITE and entry["min_task"] >= BAR_TASK
        suites[suite] = entry
    return {"tasks": tasks, "suites": suites}


def table(summary: dict) -> str:
    lines = ["| task | instruction (task name) | success | episodes | mean steps |", "|---|---|---|---|---|"]
    lines += [f"| {t} | {v['name']} | {100 * v['success']:.0f}% | {v['episodes']} | {v['mean_steps']:.0f} |"
              for t, v in summary["tasks"].items()]
    lines += ["", "| suite | success (mean over tasks) | tasks | episodes | lowest task | bar |", "|---|---|---|---|---|---|"]
    for s, v in summary["suites"].items():
        bar = (f"{v['tasks_at_bar']} tasks ≥ {100 * BAR_SUITE:.0f}% (need {BAR_LIBERO_10_TASKS})" if "tasks_at_bar" in v
               else f"mean ≥ {100 * BAR_SUITE:.0f}%, every task ≥ {100 * BAR_TASK:.0f}%")
        lines.append(f"| {s} | {100 * v['success']:.1f}% | {v['tasks']} | {v['episodes']} | {100 * v['min_task']:.0f}% | "
                     f"{'met' if v['meets_bar'] else 'NOT met'}: {bar} |")
    return "\n".join(lines) + "\n"


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", nargs="+", default=["libero_object", "libero_spatial"])
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--init-states", nargs="+", type=int, default=list(range(50)))
    parser.add_argument("--out", type=Path, default=None, help="folder for results.json and results.md")
    args = parser.parse_args()
    start = time.perf_counter()
    rows = [r for suite in args.suites for t in args.tasks for r in run_task(suite, t, args.init_states)]
    wall, summary = time.perf_counter() - start, summarize(rows)
    cpu = cpu_model()
    text = (table(summary) + f"\ninitial states {args.init_states}; wall time {wall:.0f} s on {cpu} "
            f"({os.cpu_count()} cores)\n")
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.md").write_text(text)
        record = {"suites": args.suites, "tasks": args.tasks, "init_states": args.init_states, "wall_s": wall,
                  "cpu": cpu, "cores": os.cpu_count(), "summary": summary, "episodes": rows}
        (args.out / "results.json").write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
