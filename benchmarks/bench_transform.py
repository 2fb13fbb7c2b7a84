"""Collection throughput through :class:`~edar_rl.envs.transforms.LatentActionTransform`.

Compares, on Meta-World ``reach-v3`` with a TorchRL :class:`~torchrl.collectors.Collector`:

* **baseline** — plain :class:`~torchrl.envs.transforms.MultiAction` (``reward_aggregation="sum"``)
  executing pre-decoded raw chunks of ``n_exec = 8`` actions: no decoder in the loop;
* **latent** — ``LatentActionTransform(edar)``: the policy emits the latents those chunks were
  decoded from, and the transform decodes (frozen EDAR decoder), un-normalises, clips and executes
  them through ``MultiAction``.

Both execute exactly the same actions (the chunks are the transform's own decode of a fixed,
seeded list of latents), so the ratio ``latent / baseline`` is the cost of decoding in the loop.
Settings:

1. ``no_render``: the env without cameras;
2. ``render``: one corner camera at 64 px (fast settings), ``VisualTokens`` appended after the
   executor (so it runs once per chunk). The baseline renders every inner step (what a
   ``MultiAction`` user gets); the latent path is measured both with the same rendering work
   (``render_inner_steps=True``, isolating the decoder) and with its default of rendering only
   the observation the policy sees (``render_inner_steps=False``).

Without rendering, ``--compiled`` adds a ``latent_compiled`` row
(``LatentActionTransform(compile=True)``: the decode through ``torch.compile`` with the frozen
weights folded in) and a ``latent_aot`` row (``compile="aot"``: a runner AOTInductor compiled ahead
of time), both compiled in the warm-up outside the timing, and ``--bf16`` a ``latent_bf16``
row (bf16 autocast decode), and ``--batched N`` rows with ``N`` envs in a
:class:`~torchrl.envs.SerialEnv` inside the transform (one decode call per step for all of them),
each against plain ``MultiAction`` on the same batched env. Since issue 19 the transform decodes only the ``n_exec`` executed
actions (``EDAR.decode_actions(num_actions=)``).

Each configuration runs ``--repeats`` times, interleaved with its baseline (the 2 CPU cores
are shared); the median is reported. Frames are collector frames (one per chunk); env steps/s
count the executed base-env steps.

``--paired ROUNDS`` measures the no-render rows another way, for a machine whose speed drifts by
tens of percent within seconds (the development machine of 2026-12-19/20): one env and collector
per row for the whole run, ``ROUNDS`` rounds in which each row collects ``--frames-per-round``
chunks in turn, and the ratio to ``MultiAction`` taken inside each round (median and quartiles
over rounds). Writes ``bench_transform_paired.{json,md}``.

Run::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_transform.py           # ~3 min on 2 cores
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_transform.py --quick   # smoke run
    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_transform.py --presets cpu_small \
        --compiled --paired 60   # paired rounds, ~5 min

Writes ``bench_transform.json`` and ``bench_transform.md`` under ``--out``.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.transforms import MultiAction
from tqdm import tqdm

from edar_rl.normalization import NormalizationStats
from edar_rl.envs.libs.metaworld import MetaWorldEnv
from edar_rl.envs.transforms import LatentActionTransform, RawChunkTransform
from edar_rl.keys import ACTION_CHUNK_KEY, EXECUTED_STEPS_KEY, LATENT_KEY
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.vision import VisualTokens, make_image_encoder

logger = logging.getLogger("bench_transform")

TASK = "reach-v3"
A, H, N_EXEC = 4, 16, 8


class ReplayPolicy(TensorDictModuleBase):
    """Emits a fixed sequence of precomputed entries (latents or chunks), one per call."""

    def __init__(self, values: torch.Tensor, out_key):
        super().__init__()
        self.values = values
        self.out_key = out_key
        self.in_keys = []
        self.out_keys = [out_key]
        self.i = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self.values[self.i % len(self.values)].expand(*tensordict.shape, *self.values.shape[1:]))
        self.i += 1
        return tensordict


def _edar(preset: str, context_dim: int, num_tokens: int) -> EDAR:
    torch.manual_seed(0)
    cfg = EDARConfig.from_preset(preset, action_dim=A, chunk_size=H, context_dim=context_dim, num_context_tokens=num_tokens)
    stats = NormalizationStats.from_data(action=torch.randn(1000, A, generator=torch.Generator().manual_seed(0)) * 0.5)
    return EDAR(cfg, metadata={"normalization": stats.to_dict()})


def _base(render: bool) -> MetaWorldEnv:
    if render:
        return MetaWorldEnv(TASK, camera_names=("corner",), image_size=64, seed=0)
    return MetaWorldEnv(TASK, render=False, seed=0)


@dataclass
class _Case:
    """One preset's measurement inputs: the image encoder, the EDAR, seeded latents and their decoded chunks."""

    enc: Any
    edar: EDAR
    latents: torch.Tensor
    chunks: torch.Tensor  # the baseline's chunks: the transform's own decode, clipped to Meta-World's [-1, 1]

    @classmethod
    def build(cls, preset: str) -> _Case:
        enc = make_image_encoder("offline", image_size=64, patch_size=8, embed_dim=64, token_grid=(4, 4))
        edar = _edar(preset, context_dim=enc.embed_dim, num_tokens=enc.num_tokens(1))
        gen = torch.Generator().manual_seed(1)
        latents = torch.randn(64, edar.config.num_latent_tokens, edar.config.latent_dim, generator=gen)
        decoder = LatentActionTransform(edar, n_exec=N_EXEC)
        chunks = decoder.inv(TensorDict({LATENT_KEY: latents}, [64]))[("edar", "executed_chunk")].clamp(-1, 1)
        return cls(enc, edar, latents, chunks)

    def make(self, kind: str, *, render: bool, batched: int = 1) -> tuple[TransformedEnv, ReplayPolicy]:
        """The env and replay policy of one row (``kind``; a ``_batched`` suffix: ``batched`` envs in a SerialEnv)."""
        if kind.endswith("_batched"):
            # n envs stepped in one process, one decode call for all their chunks
            env = TransformedEnv(SerialEnv(batched, functools.partial(_base, render)))
            kind = kind.removesuffix("_batched")
        else:
            env = TransformedEnv(_base(render))
        if kind == "baseline":
            env.append_transform(MultiAction(action_key="action", chunk_key=ACTION_CHUNK_KEY, reward_aggregation="sum"))
            policy = ReplayPolicy(self.chunks, ACTION_CHUNK_KEY)
        elif kind == "raw_transform":
            # the same executor and bookkeeping without a decoder: splits the transform's cost
            env.append_transform(RawChunkTransform(N_EXEC, A, n_exec=N_EXEC))
            policy = ReplayPolicy(self.chunks, ACTION_CHUNK_KEY)
        else:
            env.append_transform(LatentActionTransform(
                self.edar, n_exec=N_EXEC, render_inner_steps=kind == "latent_same_render",
                compile={"latent_compiled": True, "latent_aot": "aot"}.get(kind, False),
                precision="bf16" if kind == "latent_bf16" else "fp32"))
            policy = ReplayPolicy(self.latents, LATENT_KEY)
        if render:
            env.append_transform(VisualTokens(self.enc))
        return env, policy


def _collect(env: TransformedEnv, policy: ReplayPolicy, frames: int) -> dict[str, float]:
    env.rollout(2, policy)  # warm-up outside the timing: renderer/GL context, first-call allocations
    policy.i = 0
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames, auto_register_policy_transforms=False)
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        batch = next(iter(collector))
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        collector.shutdown()
    frames = batch.numel()  # a batched env's collector rounds frames_per_batch to its batch size
    key = ("next", *EXECUTED_STEPS_KEY)
    steps = int(batch[key].sum()) if key in batch.keys(True, True) else None
    return {
        "seconds": dt,
        "cpu_seconds": cpu,
        "frames": frames,
        "frames_per_s": frames / dt,
        "frames_per_cpu_s": frames / cpu,
        "env_steps": steps,
    }


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(1)  # the collector loop is sequential; avoid oversubscribing the shared cores
    results: dict = {
        "task": TASK,
        "n_exec": N_EXEC,
        "chunk_size": H,
        "frames_per_measurement": {"no_render": args.frames, "render": args.frames_render},
        "repeats": args.repeats,
        "torch": torch.__version__,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        # the machine is shared with other jobs: the load says how contended the timings were
        "load_average_at_start": os.getloadavg(),
        "configs": [],
    }
    settings = [("no_render", False, args.frames), ("render", True, args.frames_render)]
    for preset in args.presets:
        for setting, render, frames in settings:
            case = _Case.build(preset)
            make = functools.partial(case.make, render=render, batched=args.batched)

            extra = (["latent_compiled", "latent_aot"] if args.compiled else []) + (["latent_bf16"] if args.bf16 else [])
            if args.batched > 1:
                extra += ["baseline_batched", "latent_batched"] + (["latent_compiled_batched"] if args.compiled else [])
            kinds = ["baseline", "latent_same_render", "latent"] if render else ["baseline", "raw_transform", "latent", *extra]
            runs: dict[str, list[dict]] = {k: [] for k in kinds}
            for r in range(args.repeats):
                for kind in kinds:
                    env, policy = make(kind)
                    runs[kind].append(_collect(env, policy, frames))
                    try:
                        env.close()
                    except RuntimeError:  # already closed by the collector
                        pass
                    logger.info("%s %s %s repeat %d: %.1f frames/s", preset, setting, kind, r, runs[kind][-1]["frames_per_s"])
            med = {k: statistics.median(x["frames_per_s"] for x in v) for k, v in runs.items()}
            med_cpu = {k: statistics.median(x["frames_per_cpu_s"] for x in v) for k, v in runs.items()}
            steps = next((x["env_steps"] for x in runs["latent"] if x["env_steps"] is not None), None)
            cfg = {
                "edar_preset": preset,
                "setting": setting,
                "median_frames_per_s": med,
                "median_frames_per_cpu_s": med_cpu,
                "env_steps_per_frame": steps / frames if steps else None,
                "ratio_latent_vs_baseline": med["latent"] / med["baseline"],
                "cpu_ratio_latent_vs_baseline": med_cpu["latent"] / med_cpu["baseline"],
                "runs": runs,
            }
            if "raw_transform" in med:
                cfg["cpu_ratio_raw_transform_vs_baseline"] = med_cpu["raw_transform"] / med_cpu["baseline"]
            for kind in ("latent_compiled", "latent_aot", "latent_bf16"):
                if kind in med:
                    cfg[f"ratio_{kind}_vs_baseline"] = med[kind] / med["baseline"]
                    cfg[f"cpu_ratio_{kind}_vs_baseline"] = med_cpu[kind] / med_cpu["baseline"]
            for kind in ("latent_batched", "latent_compiled_batched"):
                if kind in med:  # against the baseline on the same batched env
                    cfg["batched_envs"] = args.batched
                    cfg[f"ratio_{kind}_vs_baseline_batched"] = med[kind] / med["baseline_batched"]
                    cfg[f"cpu_ratio_{kind}_vs_baseline_batched"] = med_cpu[kind] / med_cpu["baseline_batched"]
            if render:
                cfg["ratio_latent_same_render_vs_baseline"] = med["latent_same_render"] / med["baseline"]
                cfg["cpu_ratio_latent_same_render_vs_baseline"] = med_cpu["latent_same_render"] / med_cpu["baseline"]
            results["configs"].append(cfg)
    results["load_average_at_end"] = os.getloadavg()
    return results


def run_paired(args: argparse.Namespace) -> dict:
    """``--paired``: one env and collector per configuration, kept for the whole run, and ``rounds`` rounds in
    which every configuration collects ``frames_per_round`` chunks in turn (the order rotating); each round's
    ratios to the baseline are taken inside the round, so a slow phase of the machine (seconds long, up to 60%
    slower here) shifts a round's numerator and denominator alike instead of one configuration's median."""
    torch.set_num_threads(1)
    preset = args.presets[0]
    case = _Case.build(preset)
    kinds = ["baseline", "raw_transform", "latent"] + (["latent_compiled", "latent_aot"] if args.compiled else [])
    collectors, iterators = {}, {}
    load_start = os.getloadavg()
    for kind in kinds:
        env, policy = case.make(kind, render=False)
        env.rollout(2, policy)  # compiles the decode (outside the timing)
        policy.i = 0
        collectors[kind] = Collector(env, policy, frames_per_batch=args.frames_per_round, total_frames=-1,
                                     auto_register_policy_transforms=False)
        iterators[kind] = iter(collectors[kind])
        next(iterators[kind])  # first batch: allocations, not timed
    ms = {k: [] for k in kinds}
    try:
        for r in tqdm(range(args.paired), desc="paired rounds", unit="round"):
            order = kinds[r % len(kinds):] + kinds[: r % len(kinds)]
            for kind in order:
                c0 = time.process_time()
                batch = next(iterators[kind])
                ms[kind].append(1e3 * (time.process_time() - c0) / batch.numel())
    finally:
        for collector in collectors.values():
            collector.shutdown()
    ratios = {k: [b / x for b, x in zip(ms["baseline"], ms[k])] for k in kinds}
    quartiles = {k: statistics.quantiles(v, n=4) for k, v in ratios.items()}
    return {
        "task": TASK, "n_exec": N_EXEC, "chunk_size": H, "edar_preset": preset, "rounds": args.paired,
        "frames_per_round": args.frames_per_round, "torch": torch.__version__, "platform": platform.platform(),
        "cpu_count": os.cpu_count(), "load_average_at_start": load_start, "load_average_at_end": os.getloadavg(),
        "median_ms_per_chunk": {k: statistics.median(v) for k, v in ms.items()},
        "median_ratio_vs_baseline": {k: statistics.median(v) for k, v in ratios.items()},
        "ratio_quartiles_vs_baseline": {k: [q[0], q[2]] for k, q in quartiles.items()},
        "ms_per_chunk": ms,
    }


def paired_markdown(res: dict) -> str:
    labels = {"baseline": "MultiAction (baseline)", "raw_transform": "RawChunkTransform (executor, no decoder)",
              "latent": "LatentActionTransform", "latent_compiled": "LatentActionTransform(compile=True)",
              "latent_aot": 'LatentActionTransform(compile="aot")'}
    lines = [
        "# LatentActionTransform against MultiAction, paired rounds",
        "",
        f"Meta-World `{res['task']}` without rendering, EDAR `{res['edar_preset']}`, chunks of H={res['chunk_size']}, "
        f"first n_exec={res['n_exec']} executed; one env and TorchRL Collector per row for the whole run, "
        f"{res['rounds']} rounds of {res['frames_per_round']} chunks per row, rows in rotating order; one torch thread; "
        f"{res['cpu_count']} CPU cores, load average {res['load_average_at_start'][0]:.1f} at start, "
        f"{res['load_average_at_end'][0]:.1f} at end; torch {res['torch']}. CPU time of this process.",
        "",
        "| configuration | ms CPU per chunk (median of rounds) | ratio to MultiAction (median of per-round ratios) "
        "| quartiles of the ratio |",
        "|---|---:|---:|---|",
    ]
    for kind, label in labels.items():
        if kind in res["median_ms_per_chunk"]:
            q = res["ratio_quartiles_vs_baseline"][kind]
            lines.append(f"| {label} | {res['median_ms_per_chunk'][kind]:.2f} | "
                         f"{res['median_ratio_vs_baseline'][kind]:.3f} | {q[0]:.3f}–{q[1]:.3f} |")
    lines += ["", "A ratio is chunks per CPU-second of the row over the baseline's in the same round (> 1: faster).", ""]
    return "\n".join(lines)


def to_markdown(res: dict) -> str:
    lines = [
        "# LatentActionTransform collection throughput",
        "",
        f"Meta-World `{res['task']}`, chunks of H={res['chunk_size']}, first n_exec={res['n_exec']} executed, "
        f"TorchRL Collector, one torch thread, median of {res['repeats']} interleaved runs; {res['cpu_count']} CPU "
        f"cores shared with other jobs (load average {res['load_average_at_start'][0]:.1f} at start, "
        f"{res['load_average_at_end'][0]:.1f} at end), torch {res['torch']}. A frame is one chunk (one policy call).",
        "",
        "Throughput per CPU-second of this process (robust to the other jobs on the machine) and, in brackets, "
        "per wall-clock second:",
        "",
        "| EDAR preset | setting | baseline MultiAction | LatentActionTransform, same rendering | "
        "LatentActionTransform, default | ratio, same work | ratio, default |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in res["configs"]:
        m, mc = c["median_frames_per_s"], c["median_frames_per_cpu_s"]
        same = "latent_same_render" if "latent_same_render" in m else "latent"
        r_same = c.get("cpu_ratio_latent_same_render_vs_baseline", c["cpu_ratio_latent_vs_baseline"])
        r_same_wall = c.get("ratio_latent_same_render_vs_baseline", c["ratio_latent_vs_baseline"])
        lines.append(
            f"| {c['edar_preset']} | {c['setting']} | {mc['baseline']:.1f} ({m['baseline']:.1f}) | "
            f"{mc[same]:.1f} ({m[same]:.1f}) | {mc['latent']:.1f} ({m['latent']:.1f}) | "
            f"{r_same:.3f} ({r_same_wall:.3f}) | {c['cpu_ratio_latent_vs_baseline']:.3f} "
            f"({c['ratio_latent_vs_baseline']:.3f}) |"
        )
    lines += [
        "",
        "Frames/s (one frame = one chunk = ~8 env steps). *Same work*: both paths render the same observations "
        "(no rendering, or every inner step), so the ratio is the cost of decoding the latent in the loop (goal: "
        "within 10%, ratio >= 0.90). *Default*: the transform renders only the last step of each chunk "
        "(`render_inner_steps=False`), which plain MultiAction cannot do.",
        "",
    ]
    for c in res["configs"]:
        if "raw_transform" in c["median_frames_per_cpu_s"]:
            mc = c["median_frames_per_cpu_s"]
            per_chunk = {k: 1e3 / v for k, v in mc.items()}
            lines.append(
                f"Cost split ({c['edar_preset']}, {c['setting']}, ms of CPU per chunk): MultiAction "
                f"{per_chunk['baseline']:.2f}, RawChunkTransform (the same executor and bookkeeping, no decoder) "
                f"{per_chunk['raw_transform']:.2f} (ratio {c['cpu_ratio_raw_transform_vs_baseline']:.3f}), "
                f"LatentActionTransform {per_chunk['latent']:.2f}: bookkeeping "
                f"{per_chunk['raw_transform'] - per_chunk['baseline']:.2f} ms, decoding in the loop "
                f"{per_chunk['latent'] - per_chunk['raw_transform']:.2f} ms.")
            for kind, label in (("latent_compiled", "compiled decode (torch.compile)"),
                                ("latent_aot", "decode compiled ahead of time (AOTInductor)"), ("latent_bf16", "bf16 decode")):
                if kind in mc:
                    lines.append(
                        f"With the {label} ({c['edar_preset']}): {mc[kind]:.1f} frames per CPU-s "
                        f"({c['median_frames_per_s'][kind]:.1f} wall), ratio {c[f'cpu_ratio_{kind}_vs_baseline']:.3f} "
                        f"({c[f'ratio_{kind}_vs_baseline']:.3f}); decoding in the loop "
                        f"{1e3 / mc[kind] - per_chunk['raw_transform']:.2f} ms per chunk.")
            for kind, label in (("latent_batched", "eager decode"), ("latent_compiled_batched", "compiled decode")):
                if kind in mc:
                    n = c["batched_envs"]
                    lines.append(
                        f"Batched, `SerialEnv({n})` inside the transform ({c['edar_preset']}, {label}; one decode call "
                        f"for the {n} envs' chunks): MultiAction {mc['baseline_batched']:.1f} chunks per CPU-s, "
                        f"LatentActionTransform {mc[kind]:.1f}, ratio {c[f'cpu_ratio_{kind}_vs_baseline_batched']:.3f} "
                        f"({c[f'ratio_{kind}_vs_baseline_batched']:.3f} wall); the transform's cost "
                        f"{1e3 / mc[kind] - 1e3 / mc['baseline_batched']:.2f} ms per chunk.")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "transform")
    parser.add_argument("--frames", type=int, default=150, help="chunks per measurement without rendering")
    parser.add_argument("--frames-render", type=int, default=40, help="chunks per measurement with rendering")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--presets", nargs="+", default=["cpu_small", "paper"])
    parser.add_argument("--quick", action="store_true", help="smoke run: few frames, one repeat")
    parser.add_argument("--compiled", action="store_true", help="add compiled-decode rows (no rendering)")
    parser.add_argument("--bf16", action="store_true", help="add a bf16-decode row (no rendering)")
    parser.add_argument("--batched", type=int, default=1, metavar="N",
                        help="add rows with N envs in a SerialEnv inside the transform (no rendering; N > 1)")
    parser.add_argument("--paired", type=int, default=0, metavar="ROUNDS",
                        help="instead: the no-render rows in ROUNDS paired rounds (persistent envs, per-round ratios)")
    parser.add_argument("--frames-per-round", type=int, default=40, help="chunks per row and round with --paired")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.paired:
        res = run_paired(args)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_transform_paired.json").write_text(json.dumps(res, indent=2))
        (args.out / "bench_transform_paired.md").write_text(paired_markdown(res))
        print(paired_markdown(res))
        return
    if args.quick:
        args.frames, args.frames_render, args.repeats, args.presets = 20, 5, 1, ["cpu_small"]
    res = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "bench_transform_quick" if args.quick else "bench_transform"
    (args.out / f"{stem}.json").write_text(json.dumps(res, indent=2))
    (args.out / f"{stem}.md").write_text(to_markdown(res))
    print(to_markdown(res))


if __name__ == "__main__":
    main()
