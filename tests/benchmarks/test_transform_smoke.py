"""benchmarks/bench_transform.py runs end to end on a few chunks, batched rows included."""

from __future__ import annotations

import argparse
import statistics

import pytest

pytest.importorskip("metaworld")


@pytest.mark.slow
def test_bench_transform_quick_with_batched_rows():
    from benchmarks import bench_transform

    args = argparse.Namespace(frames=6, frames_render=2, repeats=1, presets=["cpu_small"], compiled=False, bf16=False,
                              batched=2)
    res = bench_transform.run(args)
    no_render = next(c for c in res["configs"] if c["setting"] == "no_render")
    assert set(no_render["median_frames_per_s"]) == {"baseline", "raw_transform", "latent", "baseline_batched",
                                                      "latent_batched"}
    assert no_render["batched_envs"] == 2 and no_render["cpu_ratio_latent_batched_vs_baseline_batched"] > 0
    # a batched collector frame is one env's chunk: 6 requested frames over 2 envs are 6 chunks
    assert all(run["frames"] == 6 for run in no_render["runs"]["latent_batched"])
    report = bench_transform.to_markdown(res)
    assert "Batched, `SerialEnv(2)` inside the transform" in report


@pytest.mark.slow
def test_bench_transform_paired_rounds():
    from benchmarks import bench_transform

    args = argparse.Namespace(paired=3, frames_per_round=4, presets=["cpu_small"], compiled=False)
    res = bench_transform.run_paired(args)
    assert set(res["ms_per_chunk"]) == {"baseline", "raw_transform", "latent"}
    assert all(len(v) == 3 and min(v) > 0 for v in res["ms_per_chunk"].values())
    assert res["median_ratio_vs_baseline"]["baseline"] == 1.0
    # each ratio is taken inside its round (the baseline's time over the row's), then the median over rounds
    ms = res["ms_per_chunk"]
    ratios = [b / x for b, x in zip(ms["baseline"], ms["latent"])]
    assert statistics.median(ratios) == pytest.approx(res["median_ratio_vs_baseline"]["latent"])
    assert "| LatentActionTransform |" in bench_transform.paired_markdown(res)
