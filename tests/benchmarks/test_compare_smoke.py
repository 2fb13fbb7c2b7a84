"""The Meta-World comparison harness at toy size: cells, reports, resume, aggregation, the MLP peer."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import compare_metaworld as cm  # noqa: E402


def test_aggregate_mean_std_over_seeds_and_group_order():
    records = [
        {"variant": "edar", "seed": s, "per_task": {"push-v3": p, "reach-v3": r},
         "per_group": {"very_hard": None, "hard": p, "easy": r, "medium": None}, "groups_mean": (p + r) / 2}
        for s, (p, r) in enumerate([(0.2, 1.0), (0.4, 0.8), (0.6, 0.6)])
    ]
    agg = cm.aggregate_cells(records)["edar"]
    assert list(agg["per_group"]) == ["easy", "medium", "hard", "very_hard"]
    assert agg["per_group"]["hard"]["mean"] == pytest.approx(0.4)
    assert agg["per_group"]["hard"]["std"] == pytest.approx(0.2)  # sample std (ddof=1)
    assert agg["per_group"]["medium"]["mean"] is None
    assert agg["groups_mean"]["mean"] == pytest.approx(0.6)
    assert list(agg["per_task"]) == ["reach-v3", "push-v3"]  # easy before hard
    md = cm.comparison_markdown({"edar": agg}, title="t")
    assert "| EDAR (ours) | 80.0 ± 20.0 | – | 40.0 ± 20.0 | – | 60.0 ± 0.0 | 3 |" in md


def test_default_task_set_spans_all_groups():
    from edar_rl.envs.libs.metaworld_tasks import DIFFICULTY_GROUPS

    covered = {g for g, names in DIFFICULTY_GROUPS.items() for t in cm.DEFAULT_TASKS if t in names}
    assert covered == set(DIFFICULTY_GROUPS)
    assert len(set(cm.DEFAULT_TASKS)) == len(cm.DEFAULT_TASKS) == 10


def test_mlp_policy_shape():
    policy = cm.MLPChunkPolicy(4, (3, 5), 8, 6, 4, hidden_dim=16, depth=2)
    x = (torch.randn(2, 3, 5), torch.randn(2, 4), torch.randn(2, 8))
    assert policy(*x).shape == (2, 6, 4)


def test_unknown_variant_is_named(tmp_path):
    with pytest.raises(ValueError, match="Unknown variants"):
        cm.run_comparison(out=tmp_path, variants=["edar", "vae"], tasks=["reach-v3"])


@pytest.mark.metaworld
@pytest.mark.slow
def test_toy_comparison_end_to_end_and_resume(tmp_path):
    pytest.importorskip("metaworld")
    out = tmp_path / "cmp"
    kwargs = dict(out=out, setting="sim_state", tasks=["reach-v3"], seeds=[0], scale="toy",
                  variants=["raw_chunk", "edar", "mlp"], eval_workers=0, floor=None)
    res = cm.run_comparison(**kwargs)
    assert set(res["aggregate"]) == {"raw_chunk", "edar", "mlp"}
    for name in ("results.json", "results.md", "results.png"):
        assert (out / name).stat().st_size > 0
    saved = json.loads((out / "results.json").read_text())
    assert [c["variant"] for c in saved["cells"]] == ["raw_chunk", "edar", "mlp"]
    assert all(c["num_episodes"] == 1 for c in saved["cells"])
    # each cell's episode outcomes are in the report: a later run pairs with it once the cell folders are gone
    assert all(c["episodes"] == [["reach-v3", 0, c["per_task"]["reach-v3"]]] for c in saved["cells"])
    md = (out / "results.md").read_text()
    assert "| MLP chunked BC (peer) |" in md and "| reach-v3 |" in md
    assert "Budgets: stage 1 10 steps at batch 16 (the latent rows), stage 2 10 steps at batch 16" in md
    assert saved["config"]["budgets"]["stage2_steps"] == 10
    # paired differences on the same episodes, from the cells' episode logs
    assert set(saved["paired"]["raw_chunk"]) == {"edar", "mlp"} and saved["paired"]["raw_chunk"]["edar"]["num_units"] == 1
    assert "### Against Raw action chunks" in md
    # the MLP peer's folder reloads as an Agent and acts through RawChunkTransform
    agent = cm.MLPAgent.from_pretrained(out / "cells" / "mlp" / "seed0" / "policy" / "agent")
    assert agent.edar is None and type(agent.action_transform()).__name__ == "RawChunkTransform"
    # a rerun skips finished cells: their records are not rewritten
    cell = out / "cells" / "edar" / "seed0" / "cell.json"
    before = cell.stat().st_mtime_ns
    cm.run_comparison(**kwargs, data_dir=out / "data")
    assert cell.stat().st_mtime_ns == before
    # the same command again (no --data-dir) resumes on the dataset it collected instead of refusing it
    data_meta = out / "data" / "meta.json"
    data_before = data_meta.stat().st_mtime_ns
    cm.run_comparison(**kwargs)
    assert cell.stat().st_mtime_ns == before and data_meta.stat().st_mtime_ns == data_before
    # a report-only rebuild does not pass its own (tiny) wall time off as the run's
    cm.run_comparison(**kwargs, report_only=True)
    assert "Report rebuilt from finished cells" in (out / "results.md").read_text()
    assert "Wall time of this invocation" not in (out / "results.md").read_text()
    # the offline probe reads the same cells: reconstruction for EDAR only, prediction for every row
    from benchmarks import action_error_probe

    probe = action_error_probe.main(["--compare-dir", str(out), "--num-chunks", "32", "--state-noise", "0.5",
                                     "--token-noise", "0.5", "--out", str(tmp_path / "probe")])
    assert set(probe["cells"]) == {"raw_chunk", "edar", "mlp"}
    for variant in ("raw_chunk", "edar", "mlp"):  # the perturbed conditions move every row's chunk
        row = probe["cells"][variant]["seed0"]
        assert set(row["perturbed"]) == {"state@0.5", "tokens@0.5"}
        assert row["perturbed"]["state@0.5"] != row["prediction"]["all"]
    assert "| variant | clean | state@0.5 | tokens@0.5 |" in (tmp_path / "probe" / "probe.md").read_text()
    assert "reconstruction" in probe["cells"]["edar"]["seed0"]
    assert "reconstruction" not in probe["cells"]["raw_chunk"]["seed0"]
    assert probe["cells"]["edar"]["seed0"]["prediction"]["per_task"]["reach-v3"] >= 0.0
    assert "| EDAR (ours) |" in (tmp_path / "probe" / "probe.md").read_text()
    # --episode-step: the chunk at that step of every demonstration (the toy run's 2 demonstrations of reach)
    first = action_error_probe.main(["--compare-dir", str(out), "--episode-step", "0", "--out", str(tmp_path / "first")])
    assert first["num_chunks"] == 2 and first["episode_step"] == 0
    assert first["cells"]["mlp"]["seed0"]["prediction"]["all"] != probe["cells"]["mlp"]["seed0"]["prediction"]["all"]
    assert "the chunk at step 0 of every demonstration" in (tmp_path / "first" / "probe.md").read_text()
    with pytest.raises(ValueError, match="--episode-step 100000: no demonstration"):
        action_error_probe.main(["--compare-dir", str(out), "--episode-step", "100000", "--out", str(tmp_path / "x")])
    # the root-cause measurements read the same cells (the MLP peer is not among their rows)
    from benchmarks import latent_rootcause

    rc = latent_rootcause.main(["--compare-dir", str(out), "--num-chunks", "16", "--closed-loop-tasks", "reach-v3",
                                "--episodes", "1", "--max-episode-steps", "24", "--out", str(tmp_path / "rc")])
    assert set(rc["rows"]) == {"raw_chunk", "edar"}
    edar_row = rc["rows"]["edar"]
    assert edar_row["context"]["decode_shuffled_context_max_abs_change"] == 0.0  # Appendix-A: actions need only Z
    assert edar_row["decoder_gain"]["gain"] > 0 and set(edar_row["sampling"]) == {"1", "2", "5", "10", "20", "50"}
    assert set(edar_row["closed_loop"]["reach-v3"]["per_episode"][0]["rows"][0]["rows"]) == {"raw_chunk", "edar"}
    assert "## Closed loop" in (tmp_path / "rc" / "rootcause.md").read_text()
    # per task: the raw row has no reconstruction floor; every row carries its cell's closed-loop success
    per_task = {v: rc["rows"][v]["per_task"]["reach-v3"] for v in ("raw_chunk", "edar")}
    assert per_task["raw_chunk"]["reconstruction"] == 0.0 < per_task["edar"]["reconstruction"]
    cell = json.loads((out / "cells" / "edar" / "seed0" / "cell.json").read_text())
    assert per_task["edar"]["success"] == dict(cell["per_task"])["reach-v3"]
    assert all(m["flow_loss"] > 0 and m["open_loop"] >= 0 and m["decoder_gain"] > 0 for m in per_task.values())
    assert "**stage-1 reconstruction MSE**" in (tmp_path / "rc" / "rootcause.md").read_text()


@pytest.mark.metaworld
@pytest.mark.slow
def test_toy_images_comparison_with_parallel_cells(tmp_path, monkeypatch, capsys):
    """Images: the feature cache is built once before the cells, then two cells train in parallel, the bar saying
    where each running cell is."""
    pytest.importorskip("metaworld")
    monkeypatch.setattr(cm, "PROGRESS_POLL_S", 0.2)
    out = tmp_path / "cmp"
    res = cm.run_comparison(out=out, setting="images", tasks=["reach-v3"], seeds=[0], scale="toy",
                            variants=["raw_chunk", "edar", "no_future"], eval_workers=0, jobs=2, floor=None)
    assert [c["variant"] for c in res["cells"]] == ["raw_chunk", "edar", "no_future"]  # all three in one pool (no floor to check first)
    assert re.search(r"(raw_chunk|edar|no_future) seed 0 (starting|stage [12] \d+/\d+)", capsys.readouterr().err)
    assert res["timings"]["feature_cache_s"] > 0
    from omegaconf import OmegaConf

    from edar_rl.cli import compose_config
    from edar_rl.context import ContextSpec, feature_cache_dir

    cfg = compose_config("train_edar", [*cm.SCALES["toy"]["edar"], "context=images"])
    spec = ContextSpec.from_config(OmegaConf.to_container(cfg.context, resolve=True))  # the library, as the harness
    manifest = json.loads((feature_cache_dir(out / "data", spec) / "manifest.json").read_text())
    assert manifest["complete"] and manifest["frames_done"] == manifest["num_frames"]
    assert "feature cache" in (out / "results.md").read_text()


@pytest.mark.parametrize(("user", "steps"), [((), 6000), (("optim.steps=1500",), 1500)])
def test_default_stage1_budget_and_user_override(user, steps, tmp_path):
    """The default comparison trains stage 1 for 6000 steps (1500 left both autoencoders ~6x above their
    reconstruction error at 6000, RESULTS §1g); ``--edar-override optim.steps=...`` still wins."""
    from edar_rl.cli import compose_config

    plan = cm._Plan(out=str(tmp_path), setting="sim_state", scale="default", data_dir="/nonexistent",
                    tasks=("reach-v3",), episodes_per_task=1, eval_seed=1000, eval_workers=1,
                    context_overrides=(), edar_overrides=user, policy_overrides=())
    for variant in ("action_only", "edar"):
        cfg = compose_config("train_edar", plan.stage1_overrides(variant, 0, tmp_path / "edar"))
        assert cfg.optim.steps == steps and cfg.model.variant == variant and cfg.model.preset == "cpu_small"


@pytest.mark.parametrize(("setting", "user", "steps"), [
    ("sim_state", (), 2500), ("images", (), 10000), ("images", ("policy_optim.steps=2500",), 2500)])
def test_default_stage2_budget_per_setting_and_user_override(setting, user, steps, tmp_path):
    """Every row of a setting, the MLP peer included, shares one stage-2 budget: 10 000 steps from images (2500 left
    every image row far from trained, RESULTS section 7d), 2500 with privileged state; ``--policy-override`` wins."""
    from edar_rl.cli import compose_config

    plan = cm._Plan(out=str(tmp_path), setting=setting, scale="default", data_dir="/nonexistent",
                    tasks=("reach-v3",), episodes_per_task=1, eval_seed=1000, eval_workers=1,
                    context_overrides=(), edar_overrides=(), policy_overrides=user)
    for variant in ("raw_chunk", "action_only", "edar", "no_future", "mlp"):
        cfg = compose_config("train_policy", plan.stage2_overrides(variant, 0, tmp_path / "policy", None))
        assert cfg.policy_optim.steps == steps and cfg.context.kind == setting
    # the report's notes state the budget the cells were asked for, not the scale's base value
    assert plan.budgets() == {"stage1_steps": 6000, "stage1_batch": 64, "stage2_steps": steps, "stage2_batch": 64}


def test_cell_progress_reads_each_stages_last_step(tmp_path):
    """The parallel bar's per-cell text: the newest of a stage's CSV loss and resumable state, a finished stage's
    summary, stage 1 before stage 2."""
    budgets = {"stage1_steps": 6000, "stage2_steps": 10000}
    cell = tmp_path / "cells" / "edar" / "seed0"
    assert cm.cell_progress(cell, budgets) == "starting"
    scalars = cell / "edar" / "metrics" / "scalars" / "train"
    scalars.mkdir(parents=True)
    (scalars / "loss.csv").write_text("50,0.9\n100,0.5\n")
    assert cm.cell_progress(cell, budgets) == "stage 1 100/6000"
    (cell / "edar" / "training_state").mkdir()
    (cell / "edar" / "training_state" / "state.json").write_text(json.dumps({"step": 500}))  # a resumed run
    assert cm.cell_progress(cell, budgets) == "stage 1 500/6000"
    (cell / "edar" / "summary.json").write_text(json.dumps({"steps": 6000}))
    assert cm.cell_progress(cell, budgets) == "stage 2 0/10000"
    (cell / "policy" / "metrics" / "scalars" / "train").mkdir(parents=True)
    (cell / "policy" / "metrics" / "scalars" / "train" / "loss.csv").write_text("step,value\n")  # header only
    assert cm.cell_progress(cell, budgets) == "stage 2 0/10000"
    (cell / "policy" / "metrics" / "scalars" / "train" / "loss.csv").write_text("3450,0.2\n")
    assert cm.cell_progress(cell, budgets) == "stage 2 3450/10000"


def test_resume_refuses_a_cell_trained_for_another_budget(tmp_path):
    """A rerun in a folder made with the earlier 1500-step stage 1 must not report those checkpoints as 6000."""
    from edar_rl.errors import ConfigError

    def plan(edar=(), policy=()):
        return cm._Plan(out=str(tmp_path), setting="sim_state", scale="default", data_dir="/nonexistent",
                        tasks=("reach-v3",), episodes_per_task=1, eval_seed=1000, eval_workers=1,
                        context_overrides=(), edar_overrides=edar, policy_overrides=policy)

    cell = tmp_path / "cells" / "edar" / "seed0"
    (cell / "edar").mkdir(parents=True)
    (cell / "edar" / "summary.json").write_text(json.dumps({"steps": 1500}))
    with pytest.raises(ConfigError, match=r"1500 steps, but this run asks for 6000.*optim\.steps=1500"):
        cm.check_resumed_budgets(plan(), "edar", 0)
    cm.check_resumed_budgets(plan(edar=("optim.steps=1500",)), "edar", 0)  # the same budget resumes
    cm.check_resumed_budgets(plan(), "raw_chunk", 0)  # nothing finished there: nothing to check
    (cell / "policy").mkdir()
    (cell / "policy" / "summary.json").write_text(json.dumps({"steps": 2500}))
    with pytest.raises(ConfigError, match="stage 2 of 2500 steps, but this run asks for 1000"):
        cm.check_resumed_budgets(plan(edar=("optim.steps=1500",), policy=("policy_optim.steps=1000",)), "edar", 0)


@pytest.mark.parametrize("scale", sorted(cm.SCALES))
@pytest.mark.parametrize("setting", ["sim_state", "images"])
def test_scale_overrides_compose(scale, setting):
    from edar_rl.cli import compose_config

    common = [f"context={setting}", "data.dir=/nonexistent", "seed=0", "logger.tensorboard=false"]
    edar = compose_config("train_edar", [*cm.SCALES[scale]["edar"], *common, "model.variant=no_future"])
    policy = compose_config("train_policy", [*cm.SCALES[scale]["policy"], *common, "policy.interface=raw_chunk"])
    assert edar.model.variant == "no_future" and edar.context.kind == setting
    assert policy.policy.interface == "raw_chunk"
    # both stages see the same chunks
    assert edar.data.chunk_size == policy.data.chunk_size
    if scale == "paper":
        assert edar.model.preset == policy.policy.preset == "paper"
    if scale == "default":  # the measured choice (RESULTS section 7): the preset's 128 x 4 with adaLN, for every row
        from edar_rl.policies.backbone import FlowBackboneConfig

        size = FlowBackboneConfig.from_preset(policy.policy.preset, num_tokens=4, token_dim=4,
                                              **dict(policy.policy.backbone))
        assert (size.hidden_dim, size.depth, policy.policy.conditioning) == (128, 4, "adaln")


def test_probe_perturbations_scale_with_each_dimensions_spread():
    from tensordict import TensorDict

    from benchmarks.action_error_probe import perturbations
    from edar_rl import keys as K

    g = torch.Generator().manual_seed(0)
    batch = TensorDict({K.VISUAL_TOKENS_KEY: torch.randn(4000, 2, 3, generator=g) * torch.tensor([1.0, 10.0, 0.1]),
                        K.STATE_NORM_KEY: torch.randn(4000, 4, generator=g) * 3.0}, [4000])
    out = perturbations(batch, [0.2], [0.5], seed=0)
    assert set(out) == {"state@0.2", "tokens@0.5"}
    ctx, state = out["state@0.2"]
    assert ctx is batch.get(K.VISUAL_TOKENS_KEY)  # one condition moved at a time
    assert abs((state - batch.get(K.STATE_NORM_KEY)).std().item() - 0.2 * 3.0) < 0.03
    ctx, state = out["tokens@0.5"]
    assert state is batch.get(K.STATE_NORM_KEY)
    moved = (ctx - batch.get(K.VISUAL_TOKENS_KEY)).std(dim=(0, 1))
    torch.testing.assert_close(moved, torch.tensor([0.5, 5.0, 0.05]), rtol=0.05, atol=0)
    again = perturbations(batch, [0.2], [0.5], seed=0)  # seeded: every cell sees the same draw
    assert torch.equal(again["tokens@0.5"][0], ctx)
