"""benchmarks/gpu_check.py runs end to end at toy sizes on the CPU, writes its report, and fails loudly.

The script is what a person with a GPU runs first; here (CI, no GPU) it runs with ``--device cpu --toy``
so that every section's code path is exercised. No figure is checked: tests never time.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"


def _module():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_toy_run_on_the_cpu_writes_json_and_markdown(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--toy", "--out", str(tmp_path)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    sections = results["sections"]
    assert list(sections) == ["environment", "stage1", "stage2", "inference", "pipeline", "evaluation"]
    assert results["failed"] == [] and results["device"] == "cpu" and results["toy"] is True
    assert all(sections[name]["status"] == "ok" for name in ("environment", "stage1", "stage2", "inference", "pipeline"))
    assert sections["evaluation"]["status"] in ("ok", "skipped")  # skipped only without Meta-World
    assert sections["environment"]["torch"] and sections["environment"]["bf16_peak_tflops"] is None
    rows = sections["stage1"]["rows"]
    assert [r["precision"] for r in rows] == ["fp32", "bf16"]
    assert all(r["ms_per_step"] > 0 and r["gflop_per_step"] > 0 and r["mfu"] is None for r in rows)
    assert [r["precision"] for r in sections["stage2"]["rows"]] == ["fp32", "bf16"]
    assert len(sections["inference"]["rows"]) == 4
    md = (tmp_path / "results.md").read_text()
    assert "| step | precision | batch | ms/step | samples/s |" in md and "| batch-1 inference |" in md
    assert md.count("| stage 1 ") == 2 and md.count("| stage 2 ") == 2 and "| pipeline | ok |" in md


def test_a_failure_is_reported_and_the_exit_status_is_one(tmp_path, capsys):
    gpu_check = _module()
    rc = gpu_check.main(["--device", "cpu", "--toy", "--out", str(tmp_path), "--inject-failure", "pipeline"])
    assert rc == 1
    results = json.loads((tmp_path / "results.json").read_text())
    sections = results["sections"]
    assert sections["pipeline"]["status"] == "failed" and "InjectedFailure" in sections["pipeline"]["error"]
    assert "Traceback" in sections["pipeline"]["traceback"]
    # the sections after it still ran (the evaluation has no agent to evaluate, or no simulator)
    assert sections["evaluation"]["status"] in ("failed", "skipped")
    assert "pipeline" in results["failed"]
    assert "| pipeline | failed |" in (tmp_path / "results.md").read_text()


def test_bf16_peaks_by_card_name():
    gpu_check = _module()
    assert gpu_check.bf16_peak_tflops("NVIDIA H100 80GB HBM3") == 989.4
    assert gpu_check.bf16_peak_tflops("NVIDIA H100 PCIe") == 756.0
    assert gpu_check.bf16_peak_tflops("NVIDIA H200") == 989.4
    assert gpu_check.bf16_peak_tflops("NVIDIA A100-SXM4-80GB") == 312.0
    assert gpu_check.bf16_peak_tflops("NVIDIA L4") == 121.0
    assert gpu_check.bf16_peak_tflops("Some Future GPU") is None
