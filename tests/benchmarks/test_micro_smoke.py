"""The micro-benchmark harness runs and writes its report (no figure is checked: tests never time)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_micro_writes_json_and_markdown(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_micro.py"), "--quick", "-k",
                           "decode or sampler", "--out", str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "bench_micro.json").read_text())
    names = {b["name"] for b in report["benchmarks"]}
    assert "test_edar_decode_actions_one_chunk[images]" in names
    assert "test_chunk_sampler[sim_state]" in names
    assert all(b["extra_info"]["items"] > 0 for b in report["benchmarks"])
    md = (tmp_path / "bench_micro.md").read_text()
    assert md.count("| `test_") == len(names)
    assert "samples/s" in md and "chunks/s" in md
