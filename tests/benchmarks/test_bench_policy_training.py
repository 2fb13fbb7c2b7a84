"""benchmarks/bench_policy_training.py at toy size: rows, break-even bookkeeping and the report (no compilation)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

import edar_rl.trainer  # noqa: E402
from benchmarks import bench_policy_training as bpt  # noqa: E402


def test_rows_and_report(tmp_path, monkeypatch):
    # compiling is what the script measures, not what this test checks: the "compiled" variant runs eager here
    asked = []
    monkeypatch.setattr(edar_rl.trainer, "maybe_compile", lambda fn, enabled: asked.append(enabled) or fn)
    res = bpt.main(["--preset", "cpu_tiny", "--steps", "2", "--contexts", "sim_state", "--out", str(tmp_path)])
    rows = res["rows"]
    assert [(r["interface"], r["variant"]) for r in rows] == [
        ("raw_chunk", "eager"), ("raw_chunk", "compiled"), ("latent", "eager"), ("latent", "compiled")]
    assert asked == [False, True, False, True]  # each variant is the Trainer train-policy builds, compile as asked
    for eager, comp in (rows[:2], rows[2:]):
        assert eager["params_m"] == comp["params_m"] > 0 and comp["backbone"]["conditioning"] == "adaln"
        assert comp["budget_s"]["eager"] == bpt.BUDGET_STEPS * eager["step_ms_median"] / 1e3
        be = comp["break_even_steps"]
        assert be is None or be == comp["compile_s"] / ((eager["step_ms_median"] - comp["step_ms_median"]) / 1e3)
    # 16 action tokens of 4 against 4 latent tokens of 4: the token embeddings' positions differ
    assert rows[0]["params_m"] > rows[2]["params_m"]
    saved = json.loads((tmp_path / "bench_policy_training.json").read_text())
    assert len(saved["rows"]) == 4 and "--preset cpu_tiny" in saved["command"]
    md = (tmp_path / "bench_policy_training.md").read_text()
    assert "| raw_chunk | sim_state (" in md and "| latent | sim_state (" in md and "| compiled |" in md


def test_one_variant_alone(tmp_path, monkeypatch):
    monkeypatch.setattr(edar_rl.trainer, "maybe_compile", lambda fn, enabled: fn)
    res = bpt.main(["--preset", "cpu_tiny", "--steps", "2", "--contexts", "images", "--interfaces", "latent",
                    "--variants", "eager", "--out", str(tmp_path)])
    (row,) = res["rows"]
    assert row["variant"] == "eager" and row["step_ms_median"] > 0 and "speedup_median" not in row
    assert "| latent | images (8x128) |" in (tmp_path / "bench_policy_training.md").read_text()
