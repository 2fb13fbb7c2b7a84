"""Inference paths side by side: flow-policy sampling and the EDAR decode, each variant interleaved call by call.

Command::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_inference.py              # ~3 min on a shared core
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_inference.py --calls 200  # quicker
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_inference.py --alone      # each variant on its own

The micro benchmarks (``benchmarks/bench_micro.py``) time each path alone, one after the other;
on a shared machine their ratios drift with the load. Here every variant of a group is called in
turn, round after round, in one process, so the ratios the issue-19 targets ask for share the
load (``--alone`` times each variant's calls one after the other instead: the latency of a loop
running that path only, without the other variants' cache misses). Per call: CPU time of this
process (median; the figure other jobs disturb least) and wall time (median). Compiled variants are compiled before timing; their compilation time and the
break-even call count (compilation / CPU time saved per call against the eager default) are
reported.

Groups (shapes of the default comparison, one torch thread, batch 1):

* ``sample`` — one observation, 10 Euler steps, the comparison's 64 x 3 flow backbone over EDAR
  latents (4 x 4) and over raw chunks (16 x 4): ``full`` (bidirectional, the whole backbone at
  every step: before issue 19), ``prefix`` (conditions encoded once, the default), ``prefix bf16``,
  ``prefix compiled, Python wrapper`` (``torch.compile`` with TorchInductor's default wrapper),
  ``prefix compiled`` (``LatentFlowPolicy(compile=True)``: ``torch.compile`` with the C++ wrapper of
  :data:`edar_rl.compilation.INFERENCE_OPTIONS`), ``prefix compiled ahead of time``
  (``compile="aot"``: AOTInductor, :class:`edar_rl.compilation.AheadOfTimeModule`); the outputs of
  ``prefix`` against ``full`` are not the same model (see :mod:`edar_rl.policies.backbone`), the
  others are checked against ``prefix``.
* ``decode`` — EDAR ``cpu_small`` (privileged state) decoding one chunk: ``16 actions`` (before),
  ``8 actions`` (the executed ones, what :class:`~edar_rl.envs.transforms.LatentActionTransform`
  decodes now), ``8 actions bf16``, ``8 actions compiled, Python wrapper``, ``8 actions compiled``
  (``compile=True``: frozen weights, C++ wrapper), ``8 actions compiled ahead of time``
  (``compile="aot"``).

Writes ``benchmarks/results/inference/bench_inference.{json,md}``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_training import synthetic_batch  # noqa: E402
from edar_rl import keys as K  # noqa: E402
from edar_rl.compilation import CompiledFunction  # noqa: E402
from edar_rl.envs.transforms import _ahead_of_time_decode, _compiled_decode, _decode_actions  # noqa: E402
from edar_rl.modules import EDAR, EDARConfig  # noqa: E402
from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy, latent_flow  # noqa: E402
from edar_rl.precision import autocast  # noqa: E402

HERE = Path(__file__).resolve().parent
H, A, N, D = 16, 4, 5, 18


#: How the variants of a group are timed: ``"interleaved"`` (each round calls every variant once, so
#: their ratios share the machine's drift; each call follows the other variants' and pays their cache
#: misses) or ``"alone"`` (``--alone``: each variant's calls one after the other, after 20 untimed ones:
#: the latency of a loop that runs only that path).
MODE = {"timing": "interleaved"}


def _interleave(fns: dict[str, Callable[[], torch.Tensor]], calls: int) -> dict[str, dict[str, float]]:
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    wall: dict[str, list[float]] = {k: [] for k in fns}

    def timed(name: str, fn: Callable[[], torch.Tensor]) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall[name].append(time.perf_counter() - t0)
        cpu[name].append(time.process_time() - c0)

    if MODE["timing"] == "alone":
        for name, fn in fns.items():
            for _ in range(20):
                fn()
            for _ in range(calls):
                timed(name, fn)
    else:
        for _ in range(calls):
            for name, fn in fns.items():
                timed(name, fn)
    return {k: {"cpu_us": 1e6 * statistics.median(cpu[k]), "wall_us": 1e6 * statistics.median(wall[k]),
                "wall_us_min": 1e6 * min(wall[k])} for k in fns}


def _policy(interface: str, attention: str, precision: str, compiled: bool) -> LatentFlowPolicy:
    torch.manual_seed(0)
    tokens = 4 if interface == "latent" else H
    cfg = FlowBackboneConfig(num_tokens=tokens, token_dim=A, context_dim=D, num_context_tokens=N, state_dim=4,
                             instruction_dim=32, hidden_dim=64, depth=3, attention=attention)
    policy = LatentFlowPolicy(cfg, interface=interface, precision=precision, compile=compiled).eval()
    torch.nn.init.normal_(policy.net.head.weight, std=0.1)  # a non-zero field, so outputs can be compared
    return policy


def _through(integrate: Callable, policy: LatentFlowPolicy, ctx: torch.Tensor, state: torch.Tensor,
             instr: torch.Tensor) -> torch.Tensor:
    # LatentFlowPolicy.sample (deterministic) with its integration replaced by ``integrate``
    z0 = torch.zeros(1, *policy.target_shape)
    return policy.denormalize_target(integrate(policy, z0, policy.num_inference_steps, ctx, state, instr))


def sample_group(interface: str, calls: int) -> dict[str, Any]:
    ctx, state, instr = torch.randn(1, N, D), torch.randn(1, 4), torch.randn(1, 32)
    variants = {"full": ("full", "fp32", False), "prefix": ("prefix", "fp32", False),
                "prefix bf16": ("prefix", "bf16", False),
                "prefix compiled, Python wrapper": ("prefix", "fp32", False),
                "prefix compiled": ("prefix", "fp32", True),
                "prefix compiled ahead of time": ("prefix", "fp32", "aot")}
    # compile=True's integration with TorchInductor's default (Python) wrapper instead of the C++ wrapper
    # of INFERENCE_OPTIONS
    through = {"prefix compiled, Python wrapper": CompiledFunction(latent_flow._integrate)}
    fns, compile_s, outs = {}, {}, {}
    with torch.inference_mode():
        for name, (attention, precision, compiled) in variants.items():
            policy = _policy(interface, attention, precision, compiled)
            if name in through:
                sample = functools.partial(_through, through[name], policy, ctx, state, instr)
            else:
                sample = functools.partial(policy.sample, ctx, state, instr, deterministic=True)
            t0 = time.perf_counter()
            outs[name] = sample()
            if compiled or name in through:
                compile_s[name] = time.perf_counter() - t0
            fns[name] = sample
        timing = _interleave(fns, calls)
    return _finish(timing, compile_s, outs, reference="prefix", before="full")


def decode_group(calls: int) -> dict[str, Any]:
    torch.manual_seed(0)
    edar = EDAR(EDARConfig.from_preset("cpu_small", action_dim=A, chunk_size=H, context_dim=D,
                                       num_context_tokens=N)).eval().requires_grad_(False)
    batch = synthetic_batch(1, H, A, (N, D), torch.Generator().manual_seed(0))
    compiled = _compiled_decode()
    python_wrapper = CompiledFunction(_decode_actions, options={"freezing": True})  # before INFERENCE_OPTIONS

    def call(decode: Callable, num: int, precision: str) -> torch.Tensor:
        with autocast(precision):
            return decode(edar, z, None, num).float()

    fns = {"16 actions": lambda: call(_decode_actions, H, "fp32"), "8 actions": lambda: call(_decode_actions, 8, "fp32"),
           "8 actions bf16": lambda: call(_decode_actions, 8, "bf16"),
           "8 actions compiled, Python wrapper": lambda: call(python_wrapper, 8, "fp32"),
           "8 actions compiled": lambda: call(compiled, 8, "fp32"),  # LatentActionTransform(compile=True)
           # LatentActionTransform(compile="aot")
           "8 actions compiled ahead of time": lambda: _ahead_of_time_decode(edar, z, None, 8, "fp32", None)[0]}
    with torch.inference_mode():
        z = edar.encode(batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY))
        outs, compile_s = {}, {}
        for name, fn in fns.items():
            t0 = time.perf_counter()
            outs[name] = fn()[:, :8]
            if "compile" in name:
                compile_s[name] = time.perf_counter() - t0
        timing = _interleave(fns, calls)
    return _finish(timing, compile_s, outs, reference="8 actions", before="16 actions")


def _finish(timing: dict[str, dict[str, float]], compile_s: dict[str, float], outs: dict[str, torch.Tensor], *,
            reference: str, before: str) -> dict[str, Any]:
    ref = outs[reference]
    for name, row in timing.items():
        row["x_before_cpu"] = timing[before]["cpu_us"] / row["cpu_us"]
        row["max_abs_diff_vs_" + reference.replace(" ", "_")] = float((outs[name] - ref).abs().max())
        if name in compile_s:
            row["compile_s"] = compile_s[name]
            saved = timing[reference]["cpu_us"] - row["cpu_us"]
            row["break_even_calls"] = compile_s[name] / (saved / 1e6) if saved > 0 else None
    return timing


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--calls", type=int, default=500, help="interleaved rounds per group (calls per variant)")
    p.add_argument("--alone", action="store_true",
                   help="time each variant's calls one after the other instead of interleaved (see MODE)")
    p.add_argument("--out", default=str(HERE / "results" / "inference"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    MODE["timing"] = "alone" if args.alone else "interleaved"
    load = [os.getloadavg()[0]]
    groups = {"sample, latent (4x4)": sample_group("latent", args.calls),
              "sample, raw chunk (16x4)": sample_group("raw_chunk", args.calls),
              "decode, EDAR cpu_small": decode_group(args.calls)}
    load.append(os.getloadavg()[0])
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "calls": args.calls, "timing": MODE["timing"], "load_averages": load,
           "groups": groups,
           "command": "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "") + " python benchmarks/bench_inference.py "
                      + " ".join(argv if argv is not None else sys.argv[1:])}
    title = "interleaved call by call" if MODE["timing"] == "interleaved" else "each variant alone, calls one after the other"
    lines = [f"# Inference paths, {title}", "",
             f"{res['date']}, torch {res['torch']}, {res['threads']} thread, {args.calls} calls per variant, 1-min load "
             f"{load[0]:.1f} before / {load[1]:.1f} after. Command: `{res['command']}`.", "",
             "| group | variant | CPU us/call (median) | wall us (median / min) | x before (CPU) | max abs diff "
             "| compile s | break-even calls |", "|---|---|---:|---|---:|---:|---:|---:|"]
    for group, rows in groups.items():
        for name, r in rows.items():
            diff = next(v for k, v in r.items() if k.startswith("max_abs_diff"))
            be = r.get("break_even_calls")
            lines.append(f"| {group} | {name} | {r['cpu_us']:.0f} | {r['wall_us']:.0f} / {r['wall_us_min']:.0f} "
                         f"| {r['x_before_cpu']:.2f} | {diff:.1e} | {r.get('compile_s', float('nan')):.1f} "
                         f"| {'–' if 'compile_s' not in r else ('never' if be is None else f'{be:,.0f}')} |")
    lines += ["", "max abs diff: against `prefix` (sampling) or `8 actions` (decode); `full` is another "
              "attention layout (a different model with the same weights), so its difference is not an error."]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_inference.json").write_text(json.dumps(res, indent=2))
    (out / "bench_inference.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return res


if __name__ == "__main__":
    main()
