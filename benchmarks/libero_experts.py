"""Success of the scripted LIBERO experts per task, over the suites' fixed initial states.

Command (inside ``.venv-libero``)::

    python benchmarks/libero_experts.py --suites libero_object libero_spatial --workers 2 \\
        --out runs/libero_experts                     # the 50 initial states of each task
    python benchmarks/libero_experts.py --suites libero_10 --tasks 0 1 4 5 6 7 --init-states 0 1

Each episode follows the evaluation protocol of :class:`~edar_rl.envs.libs.libero.LiberoEnv`
(the task's initial state ``i``, 10 no-op settle steps, the suite's step limit, success by the task's
own predicate at any step) on LIBERO's robosuite env with no camera (the expert reads the
simulator); :class:`~edar_rl.envs.libs.libero_experts.LiberoPickPlaceExpert` acts. Prints a
markdown table, per task and per suite, with the check against issue 31's bar (:data:`BAR_SUITE` mean
success over a suite's tasks and :data:`BAR_TASK` on every task; for LIBERO-10, at least
:data:`BAR_LIBERO_10_TASKS` tasks at :data:`BAR_SUITE`); ``--out`` is a folder that gets
``results.json`` (every episode, the summary, the wall time, the CPU) and ``results.md``.

The 50 initial states of two suites are 1 000 episodes (~8 CPU-s each): ``--workers`` runs blocks of
:data:`BLOCK` initial states of a task in parallel processes, every finished episode is appended to
``OUT/episodes.jsonl`` as it comes, and ``--resume`` runs only the episodes that log lacks, so a run
stopped at a deadline keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from concurrent.futures import as_completed
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from edar_rl.child_processes import spawn_process_pool
from edar_rl.eval.runner import EpisodeLog

#: Issue 31's bar: mean success over a suite's tasks, success on every task, LIBERO-10 tasks at the suite bar.
BAR_SUITE, BAR_TASK, BAR_LIBERO_10_TASKS = 0.90, 0.70, 2
#: Initial states per unit of work: small enough that two workers stay busy to the end, large enough that
#: building the task's env (~1 s) is a small part of a unit.
BLOCK = 10


def run_task(suite: str, task_id: int, init_states: list[int]) -> list[dict]:
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv

    from edar_rl.envs.libs.libero import (LIBERO_MAX_STEPS, LIBERO_SETTLE_STEPS, _ensure_libero_config,
                                          fixtures_placed_by_init_state)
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
            with fixtures_placed_by_init_state(i % len(states)):  # as LiberoEnv places them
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


def plan_units(suites: list[str], tasks: list[int], init_states: list[int], done: set[tuple[str, int]]
               ) -> list[tuple[str, int, list[int]]]:
    """(suite, task, initial states) units of at most :data:`BLOCK` episodes, leaving out the ``done`` ones.

    ``done`` holds ``(f"{suite}/{task}", init_state)`` pairs already in the episode log.
    """
    units = []
    for suite in suites:
        for task in tasks:
            todo = [i for i in init_states if (f"{suite}/{task}", i) not in done]
            units += [(suite, task, todo[k:k + BLOCK]) for k in range(0, len(todo), BLOCK)]
    return units


def run_units(units: list[tuple[str, int, list[int]]], workers: int, log: Path | None) -> list[dict]:
    """Runs the units (in ``workers`` spawned processes when > 1), appending each finished unit to ``log``."""
    from tqdm.auto import tqdm

    rows, episode_log = [], None if log is None else EpisodeLog(log, index_key="init_state")

    def keep(new: list[dict]) -> None:
        rows.extend(new)
        if episode_log is not None:
            for row in new:
                episode_log.append(row)
        bar.update(len(new))

    with tqdm(total=sum(len(u[2]) for u in units), desc=f"expert episodes ({workers} workers)", unit="ep") as bar:
        if workers <= 1:
            for unit in units:
                keep(run_task(*unit))
        else:
            with spawn_process_pool(workers) as pool:
                for future in as_completed([pool.submit(run_task, *u) for u in units]):
                    keep(future.result())
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", nargs="+", default=["libero_object", "libero_spatial"])
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--init-states", nargs="+", type=int, default=list(range(50)))
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (one core each)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for episodes.jsonl (as the run goes), results.json and results.md")
    parser.add_argument("--resume", action="store_true",
                        help="keep the episodes already in OUT/episodes.jsonl and run only the missing ones")
    args = parser.parse_args(argv)
    # every (task, initial state) asked, in the order the table lists them
    order = {(f"{s}/{t}", i): k for k, (s, t, i) in enumerate((s, t, i) for s in args.suites for t in args.tasks
                                                             for i in args.init_states)}
    log, earlier = None, []
    if args.out is not None:
        log = args.out / "episodes.jsonl"
        if log.exists() and not args.resume:
            parser.error(f"{log} already holds episodes: pass --resume to add the missing ones to it, "
                         "or choose another --out")
        args.out.mkdir(parents=True, exist_ok=True)
        earlier = [r for key, r in EpisodeLog(log, index_key="init_state").load().items() if key in order]
    start = time.perf_counter()
    units = plan_units(args.suites, args.tasks, args.init_states, {(r["task"], r["init_state"]) for r in earlier})
    rows = earlier + run_units(units, args.workers, log)
    rows.sort(key=lambda r: order[(r["task"], r["init_state"])])  # whatever order the workers finished in
    wall, summary = time.perf_counter() - start, summarize(rows)
    cpu = cpu_model()
    resumed = f"; {len(earlier)} episodes from the earlier run's log, wall time is this run's" if earlier else ""
    text = (table(summary) + f"\ninitial states {args.init_states}; {args.workers} worker(s); wall time {wall:.0f} s "
            f"on {cpu} ({os.cpu_count()} cores){resumed}\n")
    print(text)
    if args.out is not None:
        (args.out / "results.md").write_text(text)
        record = {"suites": args.suites, "tasks": args.tasks, "init_states": args.init_states, "workers": args.workers,
                  "wall_s": wall, "resumed_episodes": len(earlier), "cpu": cpu, "cores": os.cpu_count(),
                  "summary": summary, "episodes": rows}
        (args.out / "results.json").write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
