"""Numerics of bf16 training: a seeded stage-1 run in fp32 and in bf16 autocast, final losses side by side.

Command::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_precision.py            # 1000 steps, cpu_small
    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_precision.py --steps 50  # smoke run

Collects scripted Meta-World demonstrations once (privileged state, no rendering; the default
comparison's four tasks), then trains EDAR ``cpu_small`` with :func:`edar_rl.trainer.train_edar`
from the same seed in each precision (optionally also compiled), and reports the final losses
(mean of the last ``--tail`` logged values, each the loss of one step), their relative
difference, and the held-out action reconstruction error of the two trained models evaluated
in fp32 on the same batch. The runs are interleaved with nothing: each trains alone, one after the
other; wall times are reported but the machine is shared.

Writes ``benchmarks/results/training/bench_precision.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edar_rl import keys as K  # noqa: E402
from edar_rl.context import ContextSpec  # noqa: E402
from edar_rl.data.collect import collect_metaworld_demos  # noqa: E402
from edar_rl.data.training_batches import context_shape, make_chunk_dataset, sample_batch  # noqa: E402
from edar_rl.modules import EDAR, EDARConfig  # noqa: E402
from edar_rl.objectives import EDARLoss  # noqa: E402
from edar_rl.trainer import read_scalars, seed_everything, train_edar  # noqa: E402

TASKS = ["button-press-topdown-v3", "drawer-close-v3", "reach-v3", "window-open-v3"]
HERE = Path(__file__).resolve().parent


def _train(data: Path, out: Path, *, precision: str, compile: bool, steps: int, seed: int) -> dict[str, Any]:
    seed_everything(seed)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=16, seed=seed, progress=False)
    edar = EDAR(EDARConfig.from_preset("cpu_small", action_dim=ds.normalizer.features["action"].dim, chunk_size=16,
                                       context_dim=context_shape(ds, spec)[1],
                                       num_context_tokens=context_shape(ds, spec)[0]))
    t0 = time.perf_counter()
    summary = train_edar(edar, ds, context=spec, out_dir=out, steps=steps, batch_size=64, seed=seed, log_every=10,
                         checkpoint_every=max(steps, 1), progress=False, precision=precision, compile=compile)
    summary["wall_s"] = time.perf_counter() - t0
    return {"summary": summary, "scalars": read_scalars(out), "edar": edar, "dataset": ds, "spec": spec}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tail", type=int, default=10, help="logged values (every 10 steps) averaged at the end")
    p.add_argument("--compile", action="store_true", help="also train bf16 with compile=True")
    p.add_argument("--work", default="/tmp/edar_bench_precision")
    p.add_argument("--out", default=str(HERE / "results" / "training"))
    args = p.parse_args(argv)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    if not (data / "meta.json").exists():
        collect_metaworld_demos(TASKS, args.episodes_per_task, data, render=False, num_workers=1, seed=args.seed,
                                overwrite=True, progress=False)
    runs = {"fp32": dict(precision="fp32", compile=False), "bf16": dict(precision="bf16", compile=False)}
    if args.compile:
        runs["bf16 compiled"] = dict(precision="bf16", compile=True)
    load = [os.getloadavg()[0]]
    results: dict[str, Any] = {}
    for name, kw in runs.items():
        r = _train(data, work / name.replace(" ", "_"), steps=args.steps, seed=args.seed, **kw)
        results[name] = r
        load.append(os.getloadavg()[0])
    # held-out check: both models, in fp32, on one batch drawn with another seed
    ref = results["fp32"]
    batch = sample_batch(ref["dataset"], ref["spec"], 1024, torch.Generator().manual_seed(12345))
    rows = []
    for name, r in results.items():
        sc = r["scalars"]
        tail = {k: statistics.mean(v for _, v in sc[f"train/{k}"][-args.tail:]) for k in ("loss", "loss_act", "loss_eff")}
        with torch.no_grad():
            held = EDARLoss(r["edar"].eval(), effect_weight=0.2)(batch)
        rows.append({"run": name, **runs[name], "final_loss": tail["loss"], "final_loss_act": tail["loss_act"],
                     "final_loss_eff": tail["loss_eff"], "heldout_act_mse": float(held["loss_act"]),
                     "heldout_loss_eff": float(held["loss_eff"]) / 0.2, "wall_s": r["summary"]["wall_s"]})
    base = rows[0]
    for r in rows:
        for k in ("final_loss", "final_loss_act", "final_loss_eff", "heldout_act_mse", "heldout_loss_eff"):
            r[f"{k}_rel_diff"] = (r[k] - base[k]) / base[k]
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "steps": args.steps, "seed": args.seed,
           "tasks": TASKS, "episodes_per_task": args.episodes_per_task, "load_averages": load, "rows": rows,
           "command": "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "") + " python benchmarks/bench_precision.py "
                      + " ".join(argv if argv is not None else sys.argv[1:])}
    lines = ["# bf16 vs fp32: a seeded stage-1 run (EDAR cpu_small, privileged state)", "",
             f"{res['date']}, {args.steps} steps, batch 64, seed {args.seed}, {len(TASKS)} Meta-World tasks x "
             f"{args.episodes_per_task} scripted episodes; 1-min load {', '.join(f'{x:.1f}' for x in load)} "
             f"(before / after each run). Command: `{res['command']}`.", "",
             f"Final = mean of the last {args.tail} logged losses (logged every 10 steps). Held-out = the trained "
             "model in fp32 on 1024 chunks drawn with another seed. Relative difference against fp32 in brackets.", "",
             "| run | final loss | final L_act | final L_eff | held-out action MSE | held-out L_eff | wall s |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['final_loss']:.5f} ({100 * r['final_loss_rel_diff']:+.2f}%) "
                     f"| {r['final_loss_act']:.5f} ({100 * r['final_loss_act_rel_diff']:+.2f}%) "
                     f"| {r['final_loss_eff']:.5f} ({100 * r['final_loss_eff_rel_diff']:+.2f}%) "
                     f"| {r['heldout_act_mse']:.5f} ({100 * r['heldout_act_mse_rel_diff']:+.2f}%) "
                     f"| {r['heldout_loss_eff']:.5f} ({100 * r['heldout_loss_eff_rel_diff']:+.2f}%) | {r['wall_s']:.0f} |")
    (out / "bench_precision.json").write_text(json.dumps(res, indent=2))
    (out / "bench_precision.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return res


if __name__ == "__main__":
    main()
