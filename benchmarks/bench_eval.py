"""Evaluation throughput: Meta-World episodes per minute versus worker count.

Runs :func:`edar_rl.eval.metaworld.evaluate_metaworld` with the scripted experts
(``MetaWorldExpertPolicy``) on a few tasks, once per worker count, each time in a
fresh output folder (no resume), and reports episodes/min measured end to end —
worker start-up (spawned interpreters importing torch/torchrl/metaworld) included,
since that is what a user waits for — and also the mean per-episode wall time as
the workers saw it. It also checks that every worker count produced the same
episode records (the runner's determinism guarantee).

Writes ``bench_eval.json`` and ``bench_eval.md`` under ``--out``.

Run::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval.py                      # ~3 min on 2 cores
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval.py --render             # with 2 cameras at 64 px
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval.py --workers 1 2 --episodes 2 --tasks reach-v3
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from edar_rl.eval.metaworld import MetaWorldEnvFactory, evaluate_metaworld, expert_policy_factory  # noqa: E402
from edar_rl.eval.runner import DETERMINISTIC_FIELDS  # noqa: E402

logger = logging.getLogger("bench_eval")

DEFAULT_TASKS = ["reach-v3", "button-press-topdown-v3", "drawer-close-v3", "door-open-v3"]


def run(tasks: list[str], episodes: int, workers: list[int], render: bool, image_size: int) -> dict:
    factory = MetaWorldEnvFactory(render=render, image_size=image_size)
    rows, reference = [], None
    for n in workers:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            summary = evaluate_metaworld(
                factory,
                policy_factory=expert_policy_factory,
                tasks=tasks,
                episodes_per_task=episodes,
                num_workers=n,
                out_dir=tmp,
            )
            wall = time.perf_counter() - t0
        recs = summary["episodes"]
        det = [{k: r[k] for k in DETERMINISTIC_FIELDS} for r in recs]
        if reference is None:
            reference = det
        steps = sum(r["env_steps"] for r in recs)
        rows.append(
            {
                "workers": n,
                "episodes": len(recs),
                "wall_s": round(wall, 2),
                "episodes_per_min": round(60 * len(recs) / wall, 2),
                "env_steps_per_s": round(steps / wall, 1),
                "mean_episode_wall_s": round(sum(r["wall_s"] for r in recs) / len(recs), 3),
                "success_rate": sum(r["success"] for r in recs) / len(recs),
                "identical_to_first": det == reference,
            }
        )
        logger.info("workers=%d: %s", n, rows[-1])
    return {
        "benchmark": "eval_throughput",
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "load_avg_at_end": [round(x, 2) for x in os.getloadavg()],
        },
        "config": {"tasks": tasks, "episodes_per_task": episodes, "render": render, "image_size": image_size,
                   "policy": "MetaWorldExpertPolicy (scripted)"},
        "results": rows,
    }


def markdown(res: dict) -> str:
    cfg = res["config"]
    lines = [
        "## Evaluation throughput (Meta-World, scripted experts)",
        "",
        f"{len(cfg['tasks'])} tasks x {cfg['episodes_per_task']} episodes, render={cfg['render']}"
        + (f" ({cfg['image_size']} px)" if cfg["render"] else "")
        + f"; {res['machine']['cpu_count']} CPU cores, load average at the end "
        f"{res['machine']['load_avg_at_end']} (the machine is shared: numbers are noisy).",
        "",
        "| workers | episodes | wall (s) | episodes/min | env steps/s | mean episode wall (s) | success | same records |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["results"]:
        lines.append(
            f"| {r['workers']} | {r['episodes']} | {r['wall_s']} | {r['episodes_per_min']} | {r['env_steps_per_s']} "
            f"| {r['mean_episode_wall_s']} | {100 * r['success_rate']:.0f}% | {r['identical_to_first']} |"
        )
    lines += ["", "Wall time includes spawning the workers (each imports torch, torchrl and metaworld)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    p.add_argument("--episodes", type=int, default=3, help="episodes per task")
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    p.add_argument("--render", action="store_true", help="render the two corner cameras")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "eval")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    res = run(args.tasks, args.episodes, args.workers, args.render, args.image_size)
    args.out.mkdir(parents=True, exist_ok=True)
    suffix = "_render" if args.render else ""
    (args.out / f"bench_eval{suffix}.json").write_text(json.dumps(res, indent=2))
    (args.out / f"bench_eval{suffix}.md").write_text(markdown(res))
    print(markdown(res))  # noqa: T201 - a script's report


if __name__ == "__main__":
    main()
