"""Thread count and OpenMP wait policy: one ``cpu_small`` images training step, idle or beside busy processes.

Command::

    OMP_NUM_THREADS= .venv/bin/python benchmarks/bench_threads.py                # as the machine is
    OMP_NUM_THREADS= .venv/bin/python benchmarks/bench_threads.py --compete 1    # plus one busy process

Each configuration (torch threads x ``OMP_WAIT_POLICY``: the default, i.e. spinning, or ``PASSIVE``,
which :mod:`edar_rl.threads` sets for ``edar-rl``) runs in its own process (OpenMP reads its wait
policy when it loads), ``--repeats`` times, interleaved; each times ``--steps`` steps of EDAR
``cpu_small`` on a batch of 64 synthetic chunks with the images context (8 x 128 tokens), after
3 warm-up steps. ``--compete N`` starts ``N`` pure-Python busy loops for the duration (the
"beside one competing process" case of issue 19). Reports the median step wall time.

Writes ``benchmarks/results/threads/bench_threads{,_compete<N>}.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent

_WORKER = r"""
import json, statistics, sys, time
import torch
sys.path.insert(0, {root!r})
from benchmarks.bench_training import synthetic_batch
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.objectives import EDARLoss, make_edar_optimizer
torch.set_num_threads({threads})
torch.manual_seed(0)
edar = EDAR(EDARConfig.from_preset("cpu_small", action_dim=4, chunk_size=16, context_dim=128, num_context_tokens=8))
loss_fn = EDARLoss(edar, effect_weight=0.2)
optim, sched = make_edar_optimizer(edar, total_steps=10_000, lr=1e-4)
batch = synthetic_batch(64, 16, 4, (8, 128), torch.Generator().manual_seed(0))
def step():
    out = loss_fn(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    optim.zero_grad(set_to_none=True); total.backward(); optim.step(); sched.step()
for _ in range(3):
    step()
times = []
for _ in range({steps}):
    t0 = time.perf_counter(); step(); times.append(time.perf_counter() - t0)
print(json.dumps({{"median_ms": 1e3 * statistics.median(times)}}))
"""

_BUSY = "import time\nend = time.time() + {seconds}\nwhile time.time() < end:\n    pass\n"


def _run(threads: int, wait: str, steps: int) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    if wait != "default":
        env["OMP_WAIT_POLICY"] = wait
    code = _WORKER.format(root=str(HERE.parent), threads=threads, steps=steps)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1])["median_ms"])


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--compete", type=int, default=0, help="busy-loop processes started beside the runs")
    p.add_argument("--out", default=str(HERE / "results" / "threads"))
    args = p.parse_args(argv)
    busy = [subprocess.Popen([sys.executable, "-c", _BUSY.format(seconds=3600)]) for _ in range(args.compete)]
    load = [os.getloadavg()[0]]
    runs: dict[str, list[float]] = {}
    try:
        for _ in range(args.repeats):
            for wait in ("default", "PASSIVE"):
                for threads in args.threads:
                    runs.setdefault(f"{threads}|{wait}", []).append(_run(threads, wait, args.steps))
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    load.append(os.getloadavg()[0])
    rows = [{"threads": int(k.split("|")[0]), "wait_policy": k.split("|")[1], "runs_ms": v,
             "median_ms": statistics.median(v)} for k, v in runs.items()]
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpu_count": os.cpu_count(),
           "compete": args.compete, "load_averages": load, "rows": rows,
           "command": "python benchmarks/bench_threads.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    lines = ["# Threads and OpenMP wait policy: one cpu_small images training step (batch 64)", "",
             f"{res['date']}, {res['cpu_count']} CPUs, {args.compete} busy process(es) beside, 1-min load "
             f"{load[0]:.1f} before / {load[1]:.1f} after. Command: `{res['command']}`.", "",
             "| torch threads | OMP_WAIT_POLICY | step ms (median over runs) | runs (ms) |", "|---:|---|---:|---|"]
    lines += [f"| {r['threads']} | {r['wait_policy']} | {r['median_ms']:.0f} | "
              f"{', '.join(f'{x:.0f}' for x in r['runs_ms'])} |" for r in rows]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "bench_threads" + (f"_compete{args.compete}" if args.compete else "")
    (out / f"{stem}.json").write_text(json.dumps(res, indent=2))
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return res


if __name__ == "__main__":
    main()
