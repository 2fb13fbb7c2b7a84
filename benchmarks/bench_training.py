"""Stage-1 (EDAR) training throughput: samples/s and achieved GFLOP/s against this machine's matmul peak.

Command::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py                 # cpu_tiny, cpu_small, paper
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py --presets cpu_small --steps 20
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py --presets cpu_small --compile  # + compiled rows
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py --compile --paper-batch-size 8 64  # issue-19 run

For each EDAR preset and each context shape (privileged state: Meta-World's 39-d state cut into
entity tokens; images: two views x 2x2 pooled offline-encoder tokens of width 128), one full
training step (EDARLoss forward, backward, Adam step) on a synthetic batch of normalised chunks
(H=16, A=4) is timed in several **variants**, interleaved step by step in one process so that
their ratios share the machine's load:

* ``fp32 before``: the step as it was before issue 19 (fp32, eager, Adam's per-tensor loop);
* ``fp32``: fp32, eager, the fused Adam kernel (:func:`~edar_rl.objectives.make_edar_optimizer`'s default);
* ``bf16``: bf16 autocast (:mod:`edar_rl.precision`), fused Adam;
* with ``--compile``: ``fp32 compiled`` and ``bf16 compiled`` (:class:`~edar_rl.trainer.Trainer`'s
  ``compile=True``: the loss forward+backward through ``torch.compile``); their first step
  (compilation) is reported and the break-even step count against the same precision eager.

FLOPs of forward + backward are counted once with ``torch.utils.flop_counter.FlopCounterMode``
(the optimiser's element-wise update is not counted). In the same run large ``torch.mm`` of fp32
and of bf16 matrices are timed with the same thread count: their rates are the two peaks every
row is compared against. Wall and CPU (process) time are both reported: the machine is shared,
and CPU time is the figure the other jobs disturb least.

Writes ``benchmarks/results/training/bench_training.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edar_rl import keys as K  # noqa: E402
from edar_rl.compilation import maybe_compile  # noqa: E402
from edar_rl.modules import EDAR, EDARConfig  # noqa: E402
from edar_rl.objectives import EDARLoss, make_edar_optimizer  # noqa: E402
from edar_rl.precision import autocast, cpu_has_bf16_matmul  # noqa: E402

__all__ = ["VARIANTS", "matmul_peak", "context_shapes", "synthetic_batch", "bench_preset", "main"]

#: variant -> (precision, compiled, fused Adam)
VARIANTS: dict[str, tuple[str, bool, bool]] = {
    "fp32 before": ("fp32", False, False),
    "fp32": ("fp32", False, True),
    "bf16": ("bf16", False, True),
    "fp32 compiled": ("fp32", True, True),
    "bf16 compiled": ("bf16", True, True),
}

logger = logging.getLogger(__name__)


def matmul_peak(n: int = 1024, reps: int = 10, dtype: torch.dtype = torch.float32) -> dict[str, float]:
    """Time ``torch.mm`` of two ``n x n`` matrices of ``dtype``; ``2 n^3`` FLOPs per call.

    Returns:
        ``{"n", "dtype", "gflops_best", "gflops_median", "gflops_per_cpu_s", "threads"}`` (per CPU-s: median
        FLOPs per second of this process's CPU time, the rate the other jobs disturb least).
    """
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        torch.mm(a, b)
    times, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    flops = 2.0 * n**3
    return {"n": n, "dtype": str(dtype).removeprefix("torch."), "gflops_best": flops / min(times) / 1e9, "gflops_median": flops / statistics.median(times) / 1e9,
            "gflops_per_cpu_s": flops / statistics.median(cpu) / 1e9, "threads": torch.get_num_threads()}


def context_shapes() -> dict[str, tuple[int, int]]:
    """``(N, D)`` of the context tokens of the two settings, as training builds them (:class:`~edar_rl.context.ContextSpec`)."""
    from edar_rl.context import ContextSpec

    tok = ContextSpec(kind="sim_state").state_tokens(state_key="s")
    n, d = tok(TensorDict({"s": torch.zeros(1, 39)}, batch_size=[1])).get(K.VISUAL_TOKENS_KEY).shape[-2:]
    # context=images: 2 views x (2x2 pooled tokens) of the offline encoder's 128-d features
    return {"sim_state": (int(n), int(d)), "images": (8, 128)}


def synthetic_batch(batch_size: int, chunk: int, action_dim: int, ctx: tuple[int, int], gen: torch.Generator) -> TensorDict:
    """A stage-1 batch of random normalised chunks and ``(N, D)`` context / future tokens (speed only)."""
    n, d = ctx
    return TensorDict({
        K.ACTION_CHUNK_KEY: torch.randn(batch_size, chunk, action_dim, generator=gen),
        K.ACTION_IS_PAD_KEY: torch.zeros(batch_size, chunk, dtype=torch.bool),
        K.VISUAL_TOKENS_KEY: torch.randn(batch_size, n, d, generator=gen),
        K.FUTURE_VISUAL_TOKENS_KEY: torch.randn(batch_size, n, d, generator=gen),
    }, batch_size=[batch_size])


def bench_preset(preset: str, context: str, ctx: tuple[int, int], *, batch_size: int = 64, chunk: int = 16,
                 action_dim: int = 4, steps: int = 10, warmup: int = 2,
                 variants: Sequence[str] = ("fp32 before", "fp32", "bf16")) -> list[dict[str, Any]]:
    """Time ``steps`` training steps of one preset in each of ``variants`` (interleaved); count one step's FLOPs.

    Every variant starts from the same seeded weights. Compiled variants compile on their first
    (warm-up) step, timed as ``compile_s``.

    Returns:
        One row per variant: parameters, FLOPs/step, wall and CPU step times, samples/s, GFLOP/s.
    """
    gen = torch.Generator().manual_seed(0)
    batches = [synthetic_batch(batch_size, chunk, action_dim, ctx, gen) for _ in range(4)]
    steppers, flops, params = {}, 0.0, 0.0
    for name in variants:
        precision, compiled, fused = VARIANTS[name]
        torch.manual_seed(0)
        edar = EDAR(EDARConfig.from_preset(preset, action_dim=action_dim, chunk_size=chunk, context_dim=ctx[1],
                                           num_context_tokens=ctx[0])).train()
        loss_fn = EDARLoss(edar, effect_weight=0.2)
        optim, sched = make_edar_optimizer(edar, total_steps=10_000, lr=1e-4, fused=fused)
        if not flops:
            counter = FlopCounterMode(display=False)
            with counter:
                out = loss_fn(batches[0])
                sum(v for k, v in out.items() if k.startswith("loss_")).backward()
            optim.zero_grad(set_to_none=True)
            flops, params = float(counter.get_total_flops()), sum(p.numel() for p in edar.parameters()) / 1e6
        forward = maybe_compile(loss_fn, enabled=compiled)

        # the Trainer's update (edar_rl.trainer.Trainer._update): autocast forward, fp32 sum and backward
        def step(batch: TensorDict, forward=forward, optim=optim, sched=sched, precision=precision) -> None:
            with autocast(precision):
                out = forward(batch)
            total = sum(v.float() for k, v in out.items() if k.startswith("loss_"))
            optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
            sched.step()

        t0 = time.perf_counter()
        step(batches[0])
        first = time.perf_counter() - t0
        for i in range(1, warmup):
            step(batches[i % 4])
        steppers[name] = (step, first, [], [])
    for i in range(steps):
        for name, (step, _, wall, cpu) in steppers.items():
            b = batches[i % 4]
            t0, c0 = time.perf_counter(), time.process_time()
            step(b)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    rows = []
    for name, (_, first, wall, cpu) in steppers.items():
        precision, compiled, fused = VARIANTS[name]
        best, med, cmed = min(wall), statistics.median(wall), statistics.median(cpu)
        rows.append({
            "preset": preset, "context": context, "context_tokens": list(ctx), "batch_size": batch_size,
            "chunk_size": chunk, "action_dim": action_dim, "variant": name, "precision": precision,
            "compiled": compiled, "fused_adam": fused, "first_step_s": first,
            "params_m": params, "gflop_per_step": flops / 1e9,
            "steps_timed": steps, "step_ms_best": 1e3 * best, "step_ms_median": 1e3 * med, "cpu_ms_median": 1e3 * cmed,
            "samples_per_s_best": batch_size / best, "samples_per_s_median": batch_size / med,
            "samples_per_cpu_s": batch_size / cmed,
            "gflops_best": flops / best / 1e9, "gflops_median": flops / med / 1e9, "gflops_per_cpu_s": flops / cmed / 1e9,
        })
    base = next((r for r in rows if r["variant"] == "fp32 before"), rows[0])
    for r in rows:
        r["speedup_vs_before_cpu"] = base["cpu_ms_median"] / r["cpu_ms_median"]
        if r["compiled"]:
            eager = next((e for e in rows if not e["compiled"] and e["fused_adam"] and e["precision"] == r["precision"]),
                         None)
            if eager is not None:
                saved = eager["step_ms_median"] - r["step_ms_median"]  # per step, wall
                r["compile_s"] = r["first_step_s"] - r["step_ms_median"] / 1e3
                r["break_even_steps"] = r["compile_s"] / (saved / 1e3) if saved > 0 else None
    return rows


def _markdown(res: dict[str, Any]) -> str:
    pk, pk16 = res["matmul_peak"], res["matmul_peak_bf16"]
    lines = [
        "# Stage-1 training throughput (EDAR)", "",
        f"{res['date']}, {res['machine']}, torch {res['torch']} ({pk['threads']} thread(s)), "
        f"1-min load average {res['load_before']:.1f} before / {res['load_after']:.1f} after "
        "(the machine is shared with other jobs: wall times are inflated; 'best' is the least disturbed step, "
        "CPU time the figure the other jobs disturb least; the variants of a preset are timed interleaved, "
        "step by step, so their ratios share the load). "
        f"Command: `{res['command']}`.", "",
        f"Matmul peaks (`torch.mm`, {pk['n']}x{pk['n']}, same run, same threads): fp32 "
        f"**{pk['gflops_best']:.1f} GFLOP/s** best wall / {pk['gflops_per_cpu_s']:.1f} per CPU-second; bf16 "
        f"**{pk16['gflops_best']:.1f} GFLOP/s** best wall / {pk16['gflops_per_cpu_s']:.1f} per CPU-second "
        + ("(the CPU has bf16 matrix units: AMX-BF16 or AVX512-BF16)." if res.get("cpu_bf16_matmul_units", True)
           else "(**this CPU has no bf16 matrix units**: bf16 is emulated, so its rows say nothing of a CPU that has them)."),
        "",
        "| preset | context (N x D) | batch | variant | GFLOP/step | step ms (best / median / CPU) "
        "| samples/s (median / per CPU-s) | x before (CPU) | GFLOP/s per CPU-s | % fp32 peak | % bf16 peak "
        "| first step s | break-even steps |",
        "|---|---|---:|---|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["rows"]:
        be = r.get("break_even_steps")
        lines.append(
            f"| {r['preset']} | {r['context']} ({r['context_tokens'][0]}x{r['context_tokens'][1]}) | {r['batch_size']} "
            f"| {r['variant']} | {r['gflop_per_step']:.3f} "
            f"| {r['step_ms_best']:.1f} / {r['step_ms_median']:.1f} / {r['cpu_ms_median']:.1f} "
            f"| {r['samples_per_s_median']:.4g} / {r['samples_per_cpu_s']:.4g} | {r['speedup_vs_before_cpu']:.2f} "
            f"| {r['gflops_per_cpu_s']:.2f} | {100 * r['gflops_per_cpu_s'] / pk['gflops_per_cpu_s']:.1f}% "
            f"| {100 * r['gflops_per_cpu_s'] / pk16['gflops_per_cpu_s']:.1f}% | {r['first_step_s']:.1f} "
            f"| {'–' if not r['compiled'] else ('never' if be is None else f'{be:,.0f}')} |")
    lines += ["", f"Chunks of H={res['rows'][0]['chunk_size']}, "
              f"A={res['rows'][0]['action_dim']}; synthetic normalised data (speed only). Variants: `fp32 before` is the "
              "step before issue 19 (fp32, eager, Adam's per-tensor loop), `fp32` the fused Adam kernel, `bf16` bf16 "
              "autocast with fp32 weights, optimiser and loss (attention kept fp32 on the CPU), `compiled` the loss "
              "forward+backward through torch.compile (first step = compilation; break-even = compilation time / wall "
              "time saved per step against the same precision eager). FLOPs: forward + backward "
              "of EDARLoss counted by FlopCounterMode (matmuls/attention; element-wise ops and the Adam update "
              "are not counted, so the % of peak is a lower bound on hardware use)."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", default=["cpu_tiny", "cpu_small", "paper"])
    p.add_argument("--contexts", nargs="+", default=["sim_state", "images"], choices=["sim_state", "images"])
    p.add_argument("--steps", type=int, default=10, help="timed steps per variant (paper: a fifth of it, at least 2)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--paper-batch-size", type=int, nargs="+", default=[8],
                   help="batch(es) of the paper preset (the paper trains at 64; a step at 64 takes seconds here)")
    p.add_argument("--compile", nargs="*", default=None, metavar="PRESET",
                   help="also time the compiled variants (minutes of compilation each) of these presets "
                        "(no name: every preset but paper)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "training"))
    args = p.parse_args(argv)
    load_before = os.getloadavg()[0]
    peaks = {torch.float32: [matmul_peak()], torch.bfloat16: [matmul_peak(dtype=torch.bfloat16)]}
    shapes = context_shapes()
    rows: list[dict[str, Any]] = []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    compiled = set() if args.compile is None else set(args.compile or [x for x in args.presets if x != "paper"])

    def best(runs: list[dict[str, float]]) -> dict[str, Any]:
        return {k: (max(r[k] for r in runs) if isinstance(runs[0][k], float) else runs[0][k]) for k in runs[0]}

    def report() -> dict[str, Any]:
        res = {
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "torch": torch.__version__,
            # bf16 ratios mean nothing on a CPU that emulates bf16: say which kind of CPU this was
            "cpu_bf16_matmul_units": cpu_has_bf16_matmul(),
            "load_before": load_before, "load_after": os.getloadavg()[0],
            "command": "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "") + " python benchmarks/bench_training.py "
                       + " ".join(argv if argv is not None else sys.argv[1:]),
            "matmul_peak": best(peaks[torch.float32]), "matmul_peak_bf16": best(peaks[torch.bfloat16]),
            "matmul_peak_runs": peaks[torch.float32], "matmul_peak_bf16_runs": peaks[torch.bfloat16], "rows": rows,
        }
        (out / "bench_training.json").write_text(json.dumps(res, indent=2))
        (out / "bench_training.md").write_text(_markdown(res))
        return res

    for preset in args.presets:
        paper = preset == "paper"
        for batch in (args.paper_batch_size if paper else [args.batch_size]):
            for context in args.contexts:
                variants = ["fp32 before", "fp32", "bf16"] + (["fp32 compiled", "bf16 compiled"]
                                                              if preset in compiled else [])
                steps = max(2, args.steps // 5) if paper else args.steps
                logger.info("timing %s / %s (%d steps, batch %d, %s)", preset, context, steps, batch, variants)
                rows.extend(bench_preset(preset, context, shapes[context], batch_size=batch, steps=steps,
                                         warmup=1 if paper else 2, variants=variants))
                report()  # written after every preset: a long run killed midway keeps what it measured
    peaks[torch.float32].append(matmul_peak())
    peaks[torch.bfloat16].append(matmul_peak(dtype=torch.bfloat16))
    res = report()
    print(_markdown(res))
    return res


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    main()
