"""Vision benchmark: image-encoder throughput and the feature cache's training speed-up.

Measures, on this machine's CPU:

1. **images/s** of each frozen encoder at 64 / 128 / 224 px: the offline random-feature
   encoder and DINOv3 ViT-Ti/16, ViT-S/16 and ViT-B/16 (the paper's size), randomly
   initialised from their configs (no download; speed does not depend on the weights);
2. **stage-1 training from the feature cache vs encoding on the fly**: steps/s of an EDAR
   (``cpu_small`` preset) training step that gets ``X_t`` and ``X_{t+H}`` either by
   encoding the two frames' views at every step, or by looking them up in a
   :class:`~edar_rl.vision.FeatureCache` built once beforehand (its build time is
   reported too, with the number of steps after which it has paid for itself).

Writes ``bench_vision.json`` and ``bench_vision.md`` under ``--out``.

Run::

    .venv/bin/python benchmarks/bench_vision.py            # ~5 min on 2 cores
    .venv/bin/python benchmarks/bench_vision.py --quick    # smoke run, ~1 min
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

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from edar_rl.keys import EPISODE_KEY, IMAGE_KEY
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.vision import DINOv3Encoder, ImageEncoder, RandomConvEncoder, build_feature_cache

logger = logging.getLogger("bench_vision")

VIT_SIZES = {
    # name: (hidden, layers, heads); DINOv3 ViTs use 4 register tokens and patch 16
    "ViT-Ti/16": (192, 12, 3),
    "ViT-S/16": (384, 12, 6),
    "ViT-B/16": (768, 12, 12),
}


def dinov3_config(name: str):
    from transformers import DINOv3ViTConfig

    hidden, layers, heads = VIT_SIZES[name]
    return DINOv3ViTConfig(
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        intermediate_size=4 * hidden,
        patch_size=16,
        num_register_tokens=4,
    )


def make_encoder(name: str, image_size: int, token_grid: int | None = None) -> ImageEncoder:
    if name == "offline":
        return RandomConvEncoder(image_size=image_size, token_grid=token_grid)
    return DINOv3Encoder.from_config(dinov3_config(name), image_size=image_size, token_grid=token_grid)


def time_calls(fn, min_seconds: float, min_calls: int = 3) -> dict[str, float]:
    """Per-call seconds of ``fn``: one warm-up call, then at least ``min_calls`` / ``min_seconds``.

    Returns the best and the median wall time of a call, and the median process CPU time
    (all threads summed). Other jobs share these machines: the best call (as ``timeit``
    reports) is the closer estimate of the machine's own speed, the median what a run
    under the current load gets, and CPU time the work done, which other jobs barely
    change.
    """
    fn()
    wall: list[float] = []
    cpu: list[float] = []
    start = time.perf_counter()
    while len(wall) < min_calls or time.perf_counter() - start < min_seconds:
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    wall.sort()
    cpu.sort()
    return {"best": wall[0], "median": wall[len(wall) // 2], "cpu": cpu[len(cpu) // 2], "calls": len(wall)}


def bench_throughput(names: list[str], sizes: list[int], min_seconds: float) -> list[dict]:
    rows = []
    for name in names:
        for size in sizes:
            enc = make_encoder(name, size)
            batch = 64 if name == "offline" else (16 if size <= 128 else 8)
            images = torch.randint(0, 256, (batch, 1, 3, size, size), dtype=torch.uint8)
            timing = time_calls(lambda: enc(images), min_seconds)
            row = {
                "encoder": name if name == "offline" else f"DINOv3 {name}",
                "image_size": size,
                "params_M": round(sum(p.numel() for p in enc.parameters()) / 1e6, 2),
                "tokens_per_view": enc.tokens_per_view,
                "embed_dim": enc.embed_dim,
                "batch": batch,
                "images_per_s": round(batch / timing["best"], 1),
                "images_per_s_median": round(batch / timing["median"], 1),
                "images_per_cpu_s": round(batch / timing["cpu"], 1),
            }
            logger.info("%s", row)
            rows.append(row)
    return rows


def synthetic_frames(num_frames: int, views: int, size: int, episode_len: int) -> TensorDict:
    gen = torch.Generator().manual_seed(0)
    # smooth random scenes (low-frequency colour fields), closer to renders than white noise
    coarse = torch.rand(num_frames * views, 3, 8, 8, generator=gen) * 255
    images = F.interpolate(coarse, size=size, mode="bilinear", align_corners=False)
    images = images.round().clamp(0, 255).to(torch.uint8).view(num_frames, views, 3, size, size)
    return TensorDict(
        {
            IMAGE_KEY: images,
            EPISODE_KEY: torch.arange(num_frames) // episode_len,
            "action": torch.randn(num_frames, 4, generator=gen).clamp(-1, 1),
        },
        batch_size=[num_frames],
    )


def bench_training(
    setups: list[tuple[str, int, int]],
    *,
    num_frames: int,
    views: int,
    frame_size: int,
    batch: int,
    horizon: int,
    min_seconds: float,
    workdir: Path,
) -> list[dict]:
    frames = synthetic_frames(num_frames, views, frame_size, episode_len=48)
    actions_all = frames.get("action")
    rows = []
    for name, image_size, token_grid in setups:
        encoder = make_encoder(name, image_size, token_grid)
        n_tokens, dim = encoder.num_tokens(views), encoder.embed_dim
        cfg = EDARConfig.from_preset(
            "cpu_small", action_dim=4, chunk_size=horizon, context_dim=dim, num_context_tokens=n_tokens
        )
        torch.manual_seed(0)
        edar = EDAR(cfg)
        optim = torch.optim.AdamW(edar.parameters(), lr=1e-4)
        gen = torch.Generator().manual_seed(1)

        t0 = time.perf_counter()
        cache = build_feature_cache(
            frames, encoder, workdir / f"cache-{name.replace('/', '_')}-{image_size}", batch_size=32, progress=False
        )
        build_s = time.perf_counter() - t0

        def sample():
            index = torch.randint(0, num_frames, (batch,), generator=gen)
            future = cache.future_index(index, horizon)
            steps = (index[:, None] + torch.arange(horizon)).clamp_max(num_frames - 1)
            return index, future, actions_all[steps]  # (B,), (B,), (B, H, A)

        def train_step(context, target, actions):
            z = edar.encode(actions, context)
            a_hat, x_hat = edar.decode(z, context)
            loss = F.mse_loss(a_hat, actions) + (1 - F.cosine_similarity(x_hat, target, dim=-1)).mean()
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()

        def step_on_the_fly():
            index, future, actions = sample()
            images = frames.get(IMAGE_KEY)
            tokens = encoder(torch.cat([images[index], images[future]]))  # both frames every step
            train_step(tokens[:batch], tokens[batch:], actions)

        def step_cached():
            index, future, actions = sample()
            train_step(cache.lookup(index), cache.lookup(future), actions)

        fly = time_calls(step_on_the_fly, min_seconds)
        cached = time_calls(step_cached, min_seconds, min_calls=10)
        fly_s, cached_s = fly["best"], cached["best"]
        row = {
            "encoder": name if name == "offline" else f"DINOv3 {name}",
            "image_size": image_size,
            "tokens": f"{n_tokens}x{dim}",
            "batch": batch,
            "horizon": horizon,
            "on_the_fly_steps_per_s": round(1 / fly_s, 3),
            "cached_steps_per_s": round(1 / cached_s, 2),
            "speedup": round(fly_s / cached_s, 1),
            "speedup_median": round(fly["median"] / cached["median"], 1),
            "speedup_cpu": round(fly["cpu"] / cached["cpu"], 1),
            "cache_build_s": round(build_s, 1),
            "cache_frames_per_s": round(num_frames / build_s, 1),
            # None when the cache saved no time per step (then it never pays for itself)
            "breakeven_steps": round(build_s / (fly_s - cached_s), 1) if fly_s > cached_s else None,
        }
        logger.info("%s", row)
        rows.append(row)
    return rows


def machine_info() -> dict:
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),
    }


def to_markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Vision benchmark",
        "",
        f"{m['date_utc']} UTC, {m['processor']}, {m['cpu_count']} CPUs, torch {m['torch']} "
        f"({m['torch_threads']} threads; images per CPU-second sum both threads), 1-min load average at start {m['load_average_1min_at_start']} "
        f"(at end {m.get('load_average_1min_at_end')}; other jobs share this machine, so 'best' is the "
        f"fastest call and 'median' the typical one under that load). Command: `{result['command']}`.",
        "",
        "## Encoder throughput (one view per image, random-init weights: speed only)",
        "",
        "| encoder | px | params (M) | tokens/view | D | batch | images/s (best) | images/s (median) | "
        "images per CPU-second |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["throughput"]:
        lines.append(
            f"| {r['encoder']} | {r['image_size']} | {r['params_M']} | {r['tokens_per_view']} | "
            f"{r['embed_dim']} | {r['batch']} | {r['images_per_s']} | {r['images_per_s_median']} | "
            f"{r['images_per_cpu_s']} |"
        )
    t = result["training_setup"]
    lines += [
        "",
        "## Stage-1 training step: feature cache vs encoding on the fly",
        "",
        f"EDAR `cpu_small`, batch {t['batch']}, chunk H={t['horizon']}, {t['views']} views of "
        f"{t['frame_size']} px, {t['num_frames']} frames. On the fly encodes the current and the "
        "future frame of every sample at every step; cached looks both up in a FeatureCache. "
        "Steps/s from the best step; break-even = cache build time / time saved per step.",
        "",
        "| encoder | px | tokens | on the fly (steps/s) | cached (steps/s) | speed-up (best) | "
        "speed-up (median) | speed-up (CPU time) | cache build (s) | build (frames/s) | break-even (steps) |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["training"]:
        lines.append(
            f"| {r['encoder']} | {r['image_size']} | {r['tokens']} | {r['on_the_fly_steps_per_s']} | "
            f"{r['cached_steps_per_s']} | {r['speedup']}x | {r['speedup_median']}x | {r['speedup_cpu']}x | "
            f"{r['cache_build_s']} | "
            f"{r['cache_frames_per_s']} | {r['breakeven_steps']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "vision")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: torch's choice). On a machine shared with other "
        "jobs, 1 thread avoids stalls at thread barriers and gives the cleaner per-core figure.",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    if args.quick:
        names, sizes, min_s = ["offline", "ViT-Ti/16"], [64, 128], 0.3
        setups = [("offline", 128, 4), ("ViT-Ti/16", 128, 4)]
        train_kw = dict(num_frames=64, views=2, frame_size=128, batch=8, horizon=8)
    else:
        names, sizes, min_s = ["offline", "ViT-Ti/16", "ViT-S/16", "ViT-B/16"], [64, 128, 224], 2.0
        setups = [("offline", 128, 4), ("ViT-S/16", 224, 4)]
        train_kw = dict(num_frames=96, views=2, frame_size=128, batch=16, horizon=8)

    result = {
        "command": "python benchmarks/bench_vision.py"
        + (" --quick" if args.quick else "")
        + (f" --threads {args.threads}" if args.threads is not None else ""),
        "machine": machine_info(),
    }
    with torch.inference_mode(False):
        result["throughput"] = bench_throughput(names, sizes, min_s)
        with tempfile.TemporaryDirectory() as tmp:
            result["training_setup"] = train_kw
            result["training"] = bench_training(setups, min_seconds=min_s, workdir=Path(tmp), **train_kw)
    result["machine"]["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)

    args.out.mkdir(parents=True, exist_ok=True)
    stem = "bench_vision_quick" if args.quick else "bench_vision"
    if args.threads is not None:
        stem += f"_threads{args.threads}"
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    (args.out / f"{stem}.md").write_text(to_markdown(result))
    print(to_markdown(result))


if __name__ == "__main__":
    main()
