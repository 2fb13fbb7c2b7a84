"""benchmarks/libero_experts.py without the simulator: units of work, the episode log, resuming a stopped run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import libero_experts as le  # noqa: E402


@pytest.fixture()
def fake_episodes(monkeypatch):
    """run_task stand-in: initial state 3 of libero_object/1 fails, everything else succeeds; records its calls."""
    calls = []

    def run_task(suite, task_id, init_states):
        calls.append((suite, task_id, list(init_states)))
        return [{"task": f"{suite}/{task_id}", "name": f"task {task_id}", "init_state": i,
                 "success": not (task_id == 1 and i == 3), "steps": 100 + i, "seconds": 0.1} for i in init_states]

    monkeypatch.setattr(le, "run_task", run_task)
    return calls


def test_units_are_blocks_of_missing_episodes():
    done = {("libero_object/0", i) for i in range(12)}
    units = le.plan_units(["libero_object"], [0, 1], list(range(25)), done)
    assert [(t, len(s)) for _, t, s in units] == [(0, 10), (0, 3), (1, 10), (1, 10), (1, 5)]
    assert units[0][2][0] == 12 and sum(len(s) for *_, s in units) == 13 + 25


def test_log_results_and_resume(tmp_path, fake_episodes):
    out = tmp_path / "run"
    args = ["--suites", "libero_object", "--tasks", "0", "1", "--init-states", "0", "1", "2", "3", "--out", str(out)]
    le.main(args)
    log = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(log) == 8 and fake_episodes == [("libero_object", 0, [0, 1, 2, 3]), ("libero_object", 1, [0, 1, 2, 3])]
    record = json.loads((out / "results.json").read_text())
    assert record["summary"]["tasks"]["libero_object/1"]["success"] == 0.75
    assert record["summary"]["suites"]["libero_object"] == pytest.approx(
        {"success": 0.875, "tasks": 2, "episodes": 8, "min_task": 0.75, "meets_bar": False})
    assert "| libero_object | 87.5% | 2 | 8 | 75% | NOT met" in (out / "results.md").read_text()

    # a second run into the same folder must say how to go on, not mix two runs silently
    with pytest.raises(SystemExit):
        le.main(args)

    # stopped mid-run: the log lost task 1's last two episodes and its last line was cut by the kill
    kept = (out / "episodes.jsonl").read_text().splitlines()[:6]
    (out / "episodes.jsonl").write_text("\n".join(kept) + '\n{"task": "libero_obj')
    fake_episodes.clear()
    le.main(args + ["--resume", "--init-states", "0", "1", "2", "3", "4"])
    assert fake_episodes == [("libero_object", 0, [4]), ("libero_object", 1, [2, 3, 4])]
    record = json.loads((out / "results.json").read_text())
    assert record["resumed_episodes"] == 6 and len(record["episodes"]) == 10
    # rows come back in the order asked, whatever order the units finished in
    assert [(r["task"], r["init_state"]) for r in record["episodes"]][:6] == [
        ("libero_object/0", i) for i in range(5)] + [("libero_object/1", 0)]
    assert record["summary"]["tasks"]["libero_object/1"]["success"] == 0.8
    # the cut line was dropped, not glued to the first episode appended after it: every episode reads back
    log = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted((r["task"], r["init_state"]) for r in log) == sorted(
        (r["task"], r["init_state"]) for r in record["episodes"])
