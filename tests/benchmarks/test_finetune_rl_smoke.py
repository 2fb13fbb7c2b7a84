"""bench_finetune.py --rl at toy size: every method runs on the same budget, the reports and the curves come out."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import bench_finetune as bf  # noqa: E402


def test_pick_tasks_takes_the_band_nearest_its_middle():
    start = {"a": 1.0, "b": 0.6, "c": 0.3, "d": 0.0, "e": 0.4, "f": 0.6, "g": 0.1}
    assert bf.pick_tasks(start) == ["c", "e", "b"]  # 0.3 and 0.4 first; b, f and g tie at 0.25 from 0.35: order
    with pytest.raises(SystemExit, match="only 1 tasks"):
        bf.pick_tasks({"a": 0.3, "b": 0.9})


@pytest.mark.metaworld
@pytest.mark.slow
def test_rl_comparison_toy(tmp_path):
    pytest.importorskip("metaworld")
    from edar_rl.cli import main

    data, edar, pol = tmp_path / "data", tmp_path / "edar", tmp_path / "policy"
    assert main(["collect", "--config", "collect_toy", f"out_dir={data}", "num_workers=1", "render=false",
                 "progress=false"]) == 0
    assert main(["train-edar", "--config", "train_edar_toy", f"data.dir={data}", f"out_dir={edar}",
                 "logger.progress=false"]) == 0
    assert main(["train-policy", "--config", "train_policy_toy", f"data.dir={data}", f"edar_dir={edar}/edar",
                 f"out_dir={pol}", "logger.progress=false"]) == 0
    out = tmp_path / "out"
    args = ["--rl", "--agent-dir", str(pol / "agent"), "--data-dir", str(data), "--work-dir", str(tmp_path / "work"),
            "--out", str(out), "--tasks", "reach-v3", "--seeds", "0", "--env-steps", "48", "--eval-every", "24",
            "--max-steps", "24", "--eval-episodes", "1", "--workers", "0", "--learning-starts", "4",
            "--sac-batch", "8", "--sac-hidden", "16", "--finetune-steps", "2", "--batch-size", "8"]
    assert bf.main(args) == 0
    result = json.loads((out / "bench_finetune_rl.json").read_text())
    runs = result["runs"]["reach-v3"]
    assert set(runs) == set(bf.RL_METHODS)
    for method in ("latent_sac_noise", "latent_sac_latent", "sac_raw"):
        record = runs[method]["0"]
        assert record["env_steps"] == 48 and [e["env_steps"] for e in record["evals"]] == [0, 24, 48]
    # the latent runs start from the BC policy's deterministic sample: both start where the rollout methods do
    starts = {m: runs[m]["0"]["evals"][0]["success_rate"] for m in bf.RL_METHODS if m != "sac_raw"}
    assert len(set(starts.values())) == 1
    for method in ("self_imitation", "awr"):  # one point: after rollouts worth the budget (two 24-step episodes)
        assert runs[method]["0"]["rollout_episodes"] == 2 and runs[method]["0"]["env_steps"] <= 48
    md = (out / "bench_finetune_rl.md").read_text()
    assert "| reach-v3 | latent SAC on the noise z0 (DSRL) |" in md and "mean final" in md
    # each SAC run's end state is read back from its own logs: the temperature, the entropy against -A
    diag = runs["latent_sac_noise"]["0"]["diagnostics"]
    assert diag["target_entropy"] == -diag["action_dim"] and diag["alpha_final"] > 0
    assert runs["sac_raw"]["0"]["diagnostics"]["action_dim"] == 4 and "diagnostics" not in runs["awr"]["0"]
    assert "Issue 17's target" in md and "| SAC from scratch, raw actions | 4 |" in md
    assert (out / "bench_finetune_rl.png").stat().st_size > 0
    # finished runs are reused on a rerun; --render rewrites the markdown from the JSON
    assert bf.main(args) == 0
    assert json.loads((out / "bench_finetune_rl.json").read_text())["runs"] == result["runs"]
    md = (out / "bench_finetune_rl.md").read_text()
    (out / "bench_finetune_rl.md").unlink()
    assert bf.main(["--render", str(out / "bench_finetune_rl.json")]) == 0
    assert (out / "bench_finetune_rl.md").read_text() == md
    # --jobs 2 (spawned runs, the dependent ones started once their inputs exist) gives the same records
    out2 = tmp_path / "out2"
    jobs = [*args, "--jobs", "2"]
    jobs[jobs.index("--work-dir") + 1], jobs[jobs.index("--out") + 1] = str(tmp_path / "work2"), str(out2)
    assert bf.main(jobs) == 0
    parallel = json.loads((out2 / "bench_finetune_rl.json").read_text())["runs"]["reach-v3"]

    def summary(r):
        return r["env_steps"], r.get("updates"), [(e["env_steps"], e["success_rate"]) for e in r["evals"]]

    assert {m: summary(r["0"]) for m, r in parallel.items()} == {m: summary(r["0"]) for m, r in runs.items()}


def test_dependent_runs_wait_for_their_inputs():
    assert bf._depends_on("awr", list(bf.RL_METHODS)) == ["latent_sac_noise", "self_imitation"]
    assert bf._depends_on("self_imitation", list(bf.RL_METHODS)) == ["latent_sac_noise"]
    assert bf._depends_on("awr", ["awr", "sac_raw"]) == []  # it evaluates the start itself
    assert bf._depends_on("sac_raw", list(bf.RL_METHODS)) == []
