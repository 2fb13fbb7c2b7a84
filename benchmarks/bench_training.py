"""Stage-1 (EDAR) training throughput: samples/s and achieved GFLOP/s against this machine's matmul peak.

Command::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py                 # cpu_tiny, cpu_small, paper
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_training.py --presets cpu_small --steps 20

For each EDAR preset and each context shape (privileged state: Meta-World's 39-d state cut into
entity tokens; images: two views x 2x2 pooled offline-encoder tokens of width 128), one full
training step (EDARLoss forward, backward, Adam step) on a synthetic batch of normalised chunks
(H=16, A=4) is timed; FLOPs of forward + backward are counted once with
``torch.utils.flop_counter.FlopCounterMode`` (the optimiser's element-wise update is not counted).
In the same run a large fp32 ``torch.mm`` is timed with the same thread count: its rate is the
peak the training step is compared against. Wall and CPU (process) time are both reported: the
machine is shared, and CPU time is the figure the other jobs disturb least.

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
from edar_rl.modules import EDAR, EDARConfig  # noqa: E402
from edar_rl.objectives import EDARLoss, make_edar_optimizer  # noqa: E402

__all__ = ["matmul_peak", "context_shapes", "synthetic_batch", "bench_preset", "main"]

logger = logging.getLogger(__name__)


def matmul_peak(n: int = 1024, reps: int = 10) -> dict[str, float]:
    """Time ``torch.mm`` of two ``n x n`` fp32 matrices; ``2 n^3`` FLOPs per call.

    Returns:
        ``{"n", "gflops_best", "gflops_median", "gflops_per_cpu_s", "threads"}`` (per CPU-s: median
        FLOPs per second of this process's CPU time, the rate the other jobs disturb least).
    """
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(2):
        torch.mm(a, b)
    times, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    flops = 2.0 * n**3
    return {"n": n, "gflops_best": flops / min(times) / 1e9, "gflops_median": flops / statistics.median(times) / 1e9,
            "gflops_per_cpu_s": flops / statistics.median(cpu) / 1e9, "threads": torch.get_num_threads()}


def context_shapes() -> dict[str, tuple[int, int]]:
    """``(N, D)`` of the context tokens of the two settings, as the pipeline builds them."""
    from edar_rl.pipeline import ContextSpec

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
                 action_dim: int = 4, steps: int = 10, warmup: int = 2) -> dict[str, Any]:
    """Time ``steps`` training steps of one preset; count one step's FLOPs.

    Returns:
        A row: parameters, FLOPs/step, wall and CPU step times, samples/s, GFLOP/s.
    """
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    edar = EDAR(EDARConfig.from_preset(preset, action_dim=action_dim, chunk_size=chunk, context_dim=ctx[1],
                                       num_context_tokens=ctx[0]))
    loss_fn = EDARLoss(edar, effect_weight=0.2)
    optim, sched = make_edar_optimizer(edar, total_steps=10_000, lr=1e-4)
    edar.train()

    def step(batch: TensorDict) -> None:
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        sched.step()

    batches = [synthetic_batch(batch_size, chunk, action_dim, ctx, gen) for _ in range(4)]
    counter = FlopCounterMode(display=False)
    with counter:
        out = loss_fn(batches[0])
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    optim.zero_grad(set_to_none=True)
    flops = float(counter.get_total_flops())
    for i in range(warmup):
        step(batches[i % 4])
    wall, cpu = [], []
    for i in range(steps):
        b = batches[i % 4]
        t0, c0 = time.perf_counter(), time.process_time()
        step(b)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    best, med, cmed = min(wall), statistics.median(wall), statistics.median(cpu)
    return {
        "preset": preset, "context": context, "context_tokens": list(ctx), "batch_size": batch_size,
        "chunk_size": chunk, "action_dim": action_dim,
        "params_m": sum(p.numel() for p in edar.parameters()) / 1e6, "gflop_per_step": flops / 1e9,
        "steps_timed": steps, "step_ms_best": 1e3 * best, "step_ms_median": 1e3 * med, "cpu_ms_median": 1e3 * cmed,
        "samples_per_s_best": batch_size / best, "samples_per_s_median": batch_size / med,
        "samples_per_cpu_s": batch_size / cmed,
        "gflops_best": flops / best / 1e9, "gflops_median": flops / med / 1e9, "gflops_per_cpu_s": flops / cmed / 1e9,
    }


def _markdown(res: dict[str, Any]) -> str:
    pk = res["matmul_peak"]
    lines = [
        "# Stage-1 training throughput (EDAR)", "",
        f"{res['date']}, {res['machine']}, torch {res['torch']} ({pk['threads']} thread(s)), "
        f"1-min load average {res['load_before']:.1f} before / {res['load_after']:.1f} after "
        "(the machine is shared with other jobs: wall times are inflated; 'best' is the least disturbed step, "
        "CPU time the figure the other jobs disturb least). "
        f"Command: `{res['command']}`.", "",
        f"Matmul peak (fp32 `torch.mm`, {pk['n']}x{pk['n']}, same run, same threads): "
        f"**{pk['gflops_best']:.1f} GFLOP/s** best wall, {pk['gflops_median']:.1f} median wall, "
        f"**{pk['gflops_per_cpu_s']:.1f} GFLOP/s per CPU-second**.", "",
        "| preset | context (N x D) | params (M) | GFLOP/step | step ms (best / median / CPU) | samples/s (best / median / per CPU-s) "
        "| batch | GFLOP/s (best / per CPU-s) | % of peak (best wall / per CPU-s) |",
        "|---|---|---:|---:|---|---|---:|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['preset']} | {r['context']} ({r['context_tokens'][0]}x{r['context_tokens'][1]}) | {r['params_m']:.2f} "
            f"| {r['gflop_per_step']:.3f} | {r['step_ms_best']:.1f} / {r['step_ms_median']:.1f} / {r['cpu_ms_median']:.1f} "
            f"| {r['samples_per_s_best']:.3g} / {r['samples_per_s_median']:.3g} / {r['samples_per_cpu_s']:.4g} "
            f"| {r['batch_size']} "
            f"| {r['gflops_best']:.2f} / {r['gflops_per_cpu_s']:.2f} | {100 * r['gflops_best'] / pk['gflops_best']:.1f}% / "
            f"{100 * r['gflops_per_cpu_s'] / pk['gflops_per_cpu_s']:.1f}% |")
    lines += ["", f"Chunks of H={res['rows'][0]['chunk_size']}, "
              f"A={res['rows'][0]['action_dim']}; synthetic normalised data (speed only). FLOPs: forward + backward "
              "of EDARLoss counted by FlopCounterMode (matmuls/attention; element-wise ops and the Adam update "
              "are not counted, so the % of peak is a lower bound on hardware use). Under a load average above the core "
              "count the wall-clock columns mix this process's share of the CPU into the figure (a 'best' step can "
              "even beat the 'best' matmul, timed at another moment); compare the per-CPU-second columns."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", default=["cpu_tiny", "cpu_small", "paper"])
    p.add_argument("--contexts", nargs="+", default=["sim_state", "images"], choices=["sim_state", "images"])
    p.add_argument("--steps", type=int, default=10, help="timed steps per preset (paper: a fifth of it, at least 2)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--paper-batch-size", type=int, default=8,
                   help="batch of the paper preset (one step at 64 takes minutes on one shared core)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "training"))
    args = p.parse_args(argv)
    load_before = os.getloadavg()[0]
    peak = matmul_peak()
    shapes = context_shapes()
    rows: list[dict[str, Any]] = []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def report(peaks: list[dict[str, float]]) -> dict[str, Any]:
        res = {
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "torch": torch.__version__,
            "load_before": load_before, "load_after": os.getloadavg()[0],
            "command": "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "") + " python benchmarks/bench_training.py "
                       + " ".join(argv if argv is not None else sys.argv[1:]),
            "matmul_peak": {k: max(p[k] for p in peaks) for k in peaks[0]},
            "matmul_peak_runs": peaks, "rows": rows,
        }
        (out / "bench_training.json").write_text(json.dumps(res, indent=2))
        (out / "bench_training.md").write_text(_markdown(res))
        return res

    for preset in args.presets:
        for context in args.contexts:
            paper = preset == "paper"
            steps = max(2, args.steps // 5) if paper else args.steps
            batch = args.paper_batch_size if paper else args.batch_size
            logger.info("timing %s / %s (%d steps, batch %d)", preset, context, steps, batch)
            rows.append(bench_preset(preset, context, shapes[context], batch_size=batch, steps=steps,
                                     warmup=1 if paper else 2))
            report([peak])  # written after every row: a long run killed midway keeps what it measured
    res = report([peak, matmul_peak()])
    print(_markdown(res))
    return res


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    main()
