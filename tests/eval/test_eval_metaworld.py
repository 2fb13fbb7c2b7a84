"""Meta-World protocol: aggregation, and identical results for 1 and 2 workers on the real simulator."""

from __future__ import annotations

import importlib.util
import json

import pytest

from edar_rl.eval.metaworld import (
    MetaWorldEnvFactory,
    aggregate_metaworld,
    evaluate_metaworld,
    expert_policy_factory,
    metaworld_markdown,
    metaworld_specs,
)
from edar_rl.eval.runner import DETERMINISTIC_FIELDS

_has_mw = importlib.util.find_spec("metaworld") is not None


class TestAggregate:
    def test_groups_and_unweighted_mean(self):
        groups = {"easy": ["a", "b", "c"], "hard": ["d"]}
        recs = [{"task": t, "success": s} for t, s in
                [("a", True), ("a", True), ("b", False), ("b", True), ("c", False), ("c", False), ("d", True),
                 ("d", True)]]
        s = aggregate_metaworld(recs, groups=groups)
        assert s["per_task"]["b"]["success_rate"] == 0.5
        assert s["per_group"]["easy"] == pytest.approx((1 + 0.5 + 0) / 3)
        assert s["per_group"]["hard"] == 1.0
        # Mean of groups, not of tasks: (0.5 + 1) / 2, while the task mean is 2.5 / 4.
        assert s["groups_mean"] == pytest.approx(0.75)
        assert s["task_mean"] == pytest.approx(2.5 / 4)
        md = metaworld_markdown(s)
        assert "| Easy | Hard | Avg. |" in md and "| 50.0 | 100.0 | 75.0 |" in md

    def test_missing_group_left_out(self):
        s = aggregate_metaworld([{"task": "reach-v3", "success": True}])
        assert s["per_group"]["easy"] == 1.0 and s["per_group"]["hard"] is None
        assert s["groups_mean"] == 1.0

    def test_specs_fixed_seeds(self):
        specs = metaworld_specs(["reach-v3", "push-v3"], 3, seed=10)
        assert [(s.task, s.episode_index, s.seed) for s in specs] == [
            ("reach-v3", 0, 10), ("reach-v3", 1, 11), ("reach-v3", 2, 12),
            ("push-v3", 0, 10), ("push-v3", 1, 11), ("push-v3", 2, 12)]
        with pytest.raises(ValueError, match="episodes_per_task"):
            metaworld_specs(["reach-v3"], 0)


@pytest.mark.metaworld
@pytest.mark.slow
@pytest.mark.skipif(not _has_mw, reason="needs metaworld (pip install edar-rl[metaworld])")
class TestEvaluateMetaWorld:
    def test_one_and_two_workers_identical(self, tmp_path):
        kw = dict(policy_factory=expert_policy_factory, tasks=["reach-v3", "button-press-topdown-v3"],
                  episodes_per_task=2, seed=0, max_steps=500)
        factory = MetaWorldEnvFactory(render=False)
        one = evaluate_metaworld(factory, num_workers=1, out_dir=tmp_path / "w1", **kw)
        two = evaluate_metaworld(factory, num_workers=2, out_dir=tmp_path / "w2", **kw)
        det = lambda s: [{k: r[k] for k in DETERMINISTIC_FIELDS} for r in s["episodes"]]  # noqa: E731
        assert det(one) == det(two)
        assert {r["worker"] for r in two["episodes"]} == {0, 1}
        # The scripted expert solves these; the rollout stops at success (terminate_on_success).
        assert all(r["success"] for r in one["episodes"])
        assert all(r["length"] == r["success_step"] + 1 < 500 for r in one["episodes"])
        saved = json.loads((tmp_path / "w2" / "results.json").read_text())
        assert saved["groups_mean"] == 1.0 and len(saved["episodes"]) == 4
        assert "| Easy |" in (tmp_path / "w2" / "results.md").read_text()
