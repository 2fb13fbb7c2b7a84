"""The "When does EDAR help?" report: condition folders -> rows, paired differences, plots."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import when_edar_helps as w  # noqa: E402


def _cell(cells: Path, variant: str, seed: int, reach: list[int], push: list[int]) -> None:
    cell = cells / variant / f"seed{seed}"
    (cell / "eval").mkdir(parents=True)
    lines = [json.dumps({"task": t, "episode_index": i, "seed": 1000 + i, "success": bool(ok)})
             for t, oks in (("reach-v3", reach), ("push-v3", push)) for i, ok in enumerate(oks)]
    (cell / "eval" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    easy, hard = sum(reach) / len(reach), sum(push) / len(push)
    (cell / "cell.json").write_text(json.dumps({
        "variant": variant, "seed": seed, "groups_mean": (easy + hard) / 2,
        "per_group": {"easy": easy, "medium": None, "hard": hard, "very_hard": None}}))


@pytest.fixture()
def root(tmp_path):
    default = tmp_path / w.BASELINE / "cells"  # the 1500-step stage 1 every axis but stage 1 varies from
    for s in (0, 1):
        _cell(default, "raw_chunk", s, [1, 1, 1, 0], [1, 0, 1, 0])
        _cell(default, "action_only", s, [1, 1, 0, 0], [1, 0, 1, 0])
        _cell(default, "edar", s, [0, 1, 0, 0], [1, 1, 1, 1])
        _cell(default, "no_future", s, [1, 1, 1, 1], [0, 0, 0, 0])
    _cell(tmp_path / "sim_state_lambda1.0" / "cells", "edar", 0, [1, 1, 1, 1], [1, 1, 1, 1])  # "1.0" as the shell wrote it
    longer = tmp_path / "sim_state" / "cells"  # today's default: stage 1 at 6000 steps
    for v in ("action_only", "edar"):
        _cell(longer, v, 0, [1, 1, 1, 1], [1, 1, 0, 0])
    short = tmp_path / "sim_state_policy1000" / "cells"
    for v in w.ROWS:
        _cell(short, v, 0, [1, 0, 0, 0], [0, 0, 0, 0])
    return tmp_path


def test_report_rows_pairs_and_missing_conditions(root, tmp_path, capsys):
    res = w.main(["--root", str(root), "--episodes-per-task", "4", "--out", str(tmp_path / "out")])
    by = {(e["axis"], e["value"]): e for e in res["entries"]}
    default = by[("stage-2 steps", 2500)]
    assert default["rows"]["raw_chunk"]["groups_mean"] == {"mean": pytest.approx(62.5), "std": 0.0, "n": 2}
    assert default["rows"]["edar"]["per_group"]["easy"]["mean"] == pytest.approx(25.0)
    # EDAR - raw: easy 0.25 - 0.75, hard 1.0 - 0.5 -> mean of groups 0.0; against action-only: easy -0.25, hard +0.5
    vs = default["edar_vs"]
    assert vs["raw_chunk"]["per_group"]["easy"]["diff"] == pytest.approx(-0.5)
    assert vs["raw_chunk"]["groups_mean"]["diff"] == pytest.approx(0.0)
    assert vs["action_only"]["groups_mean"]["diff"] == pytest.approx(0.125)
    assert vs["raw_chunk"]["num_units"] == 16
    # lambda = 0 is the default folder's no_future row; lambda = 0.2 its edar row
    assert by[("λ", 0.0)]["rows"]["edar"]["groups_mean"]["mean"] == pytest.approx(50.0)
    assert by[("λ", 0.2)]["rows"]["edar"]["groups_mean"]["mean"] == pytest.approx(62.5)
    # conditions without folders are reported as not run, and a one-seed condition says so
    assert by[("stage-2 steps", 10000)]["missing"] == list(w.ROWS)
    # a longer stage 1 retrains both autoencoders; raw chunks (no stage 1) come from the default folder
    six = by[("stage-1 steps", 6000)]
    assert six["label"] == "6k (default)" and six["rows"]["edar"]["groups_mean"]["mean"] == pytest.approx(75.0)
    assert six["rows"]["raw_chunk"]["seeds"] == [0, 1] and six["cells"]["raw_chunk"].endswith(f"{w.BASELINE}/cells/raw_chunk")
    assert by[("stage-1 steps", 10000)]["missing"] == ["action_only", "edar"]
    assert by[("λ", 0.05)]["missing"] == ["edar"]
    assert by[("λ", 1.0)]["rows"]["edar"]["groups_mean"]["mean"] == pytest.approx(100.0)
    one = by[("stage-2 steps", 1000)]
    assert one["rows"]["edar"]["groups_mean"] == {"mean": pytest.approx(12.5), "std": 0.0, "n": 1}
    md = (tmp_path / "out" / "when_edar_helps.md").read_text()
    assert "| λ | λ = 0.05 | not run (edar missing) |" in md
    assert "| stage-2 steps | default (2.5k) | 62.5 ± 0.0 | 50.0 ± 0.0 | 62.5 ± 0.0 | +0.0 [" in md
    assert (tmp_path / "out" / "budget.png").stat().st_size > 0 and (tmp_path / "out" / "lambda.png").exists()
    assert (tmp_path / "out" / "stage1.png").stat().st_size > 0
    assert json.loads((tmp_path / "out" / "when_edar_helps.json").read_text())[0]["label"] == "default (2.5k)"
    # no stage-1 checkpoints in these cells: no diagnostic, not a crash
    assert by[("λ", 0.2)]["diagnostic"] is None
