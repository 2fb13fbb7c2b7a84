"""Data throughput: chunk samples/s from memory-mapped storage, demo-collection steps/s.

Command::

    python benchmarks/bench_data.py            # writes benchmarks/results/data/bench_data.json
    python benchmarks/bench_data.py --quick    # smaller dataset, fewer repeats

Chunk sampling is measured on a synthetic dataset written in the edar_rl format (frames in a
memory map written through LazyMemmapStorage, the token table a memory-mapped tensor), for each
context source, H = 16, batch 256. Collection is measured with the Meta-World scripted experts
in one process (skipped when metaworld is not installed); its steps/s include env creation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

# MuJoCo picks its GL backend when torchrl first imports it; the collection renders headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from tensordict import MemoryMappedTensor

from edar_rl.data.chunks import ChunkDataset
from edar_rl.data.synthetic import write_synthetic_dataset

RESULTS = Path(__file__).parent / "results" / "data"


def bench_sampler(root: Path, *, episodes: int, length: int, image_size: int, tokens: tuple[int, int], repeats: int, batch: int, H: int):
    t0 = time.perf_counter()
    path = write_synthetic_dataset(root / "ds", episode_lengths=[length] * episodes, image_size=image_size, num_views=2)
    write_s = time.perf_counter() - t0
    T = episodes * length
    tok = MemoryMappedTensor.empty((T, *tokens), dtype=torch.float32, filename=str(root / "tokens.memmap"))
    tok.copy_(torch.randn(T, *tokens))
    out = {"frames": T, "episodes": episodes, "image_size": image_size, "views": 2, "tokens": list(tokens),
           "chunk_size": H, "batch_size": batch, "dataset_write_s": round(write_s, 2), "samples_per_s": {}}
    for context in ("none", "sim_state", "tokens", "images"):
        ds = ChunkDataset(path, chunk_size=H, context=context, token_cache=tok if context == "tokens" else None)
        ds.sample(batch)  # warm-up (trajectory boundaries cached, pages touched)
        t0 = time.perf_counter()
        for _ in range(repeats):
            ds.sample(batch)
        dt = time.perf_counter() - t0
        out["samples_per_s"][context] = round(repeats * batch / dt)
        print(f"chunk sampler  context={context:<9}  {repeats * batch / dt:10.0f} samples/s  ({dt / repeats * 1e3:.2f} ms / batch of {batch})")
    return out


def bench_collect(root: Path, *, episodes: int, image_size: int):
    try:
        import metaworld  # noqa: F401
    except ImportError:
        print("collection: metaworld not installed, skipped")
        return None
    from edar_rl.data.collect import collect_metaworld_demos
    from edar_rl.data.format import EdarDataset

    out = {}
    for name, render in (("render_2x%dpx" % image_size, True), ("state_only", False)):
        t0 = time.perf_counter()
        path = collect_metaworld_demos(["reach-v3"], episodes, root / f"demos_{name}", image_size=image_size,
                                       render=render, num_workers=0, progress=False)
        dt = time.perf_counter() - t0
        frames = EdarDataset(path).meta.num_frames
        out[name] = {"episodes": episodes, "frames": frames, "seconds": round(dt, 2), "steps_per_s": round(frames / dt, 1)}
        print(f"collection     {name:<14}  {frames / dt:8.1f} steps/s  ({frames} steps, {episodes} episodes, {dt:.1f} s incl. env build)")
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(RESULTS / "bench_data.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        kw = dict(episodes=40, length=100, repeats=20) if args.quick else dict(episodes=200, length=100, repeats=100)
        sampler = bench_sampler(root, image_size=64, tokens=(32, 128), batch=256, H=16, **kw)
        collect = bench_collect(root, episodes=2 if args.quick else 5, image_size=64)
    result = {
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": 1},
        "chunk_sampler": sampler,
        "collection": collect,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
