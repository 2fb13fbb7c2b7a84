"""LIBERO protocol on a stand-in env (LIBERO itself is not installed here)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from edar_rl.eval.libero import (
    aggregate_libero,
    evaluate_libero,
    libero_markdown,
    libero_specs,
    libero_task_name,
    parse_libero_task,
)

from _eval_standins import GoalSeeker, StandInFactory


class TestLiberoProtocol:
    def test_specs(self):
        specs = libero_specs(["libero_spatial", "libero_10"])
        assert len(specs) == 2 * 10 * 50
        first = specs[0]
        assert (first.task, first.episode_index, first.max_steps) == ("libero_spatial/0", 0, 220)
        assert {s.max_steps for s in specs if s.task.startswith("libero_10/")} == {520}
        # Every (task, initial state) pair exactly once; initial state i is seeded i.
        assert len({s.key for s in specs}) == len(specs)
        assert all(s.seed == s.episode_index for s in specs)
        assert len(libero_specs(["libero_90"], num_init_states=1)) == 90
        with pytest.raises(ValueError, match="unknown LIBERO suite"):
            libero_specs(["libero_long"])
        with pytest.raises(ValueError, match="num_init_states"):
            libero_specs(num_init_states=51)

    def test_task_names(self):
        assert parse_libero_task(libero_task_name("libero_goal", 7)) == ("libero_goal", 7)
        with pytest.raises(ValueError, match="<suite>/<task_id>"):
            parse_libero_task("libero_goal")

    def test_aggregate(self):
        recs = [{"task": "libero_spatial/0", "success": True}, {"task": "libero_spatial/1", "success": False},
                {"task": "libero_object/0", "success": True}, {"task": "libero_object/0", "success": True}]
        s = aggregate_libero(recs)
        assert s["per_suite"] == {"libero_spatial": 0.5, "libero_object": 1.0}
        assert s["suites_mean"] == pytest.approx(0.75)
        md = libero_markdown(s)
        assert "| Spatial | Object | Avg. |" in md and "| 50.0 | 100.0 | 75.0 |" in md

    def test_evaluate_on_stand_in(self, tmp_path):
        # The stand-in reads the task name as its goal, so each task/initial state differs.
        s = evaluate_libero(StandInFactory(), policy=GoalSeeker(), suites=["libero_goal"], num_init_states=3,
                            task_ids=[0, 1], num_workers=0, out_dir=tmp_path)
        assert s["num_episodes"] == 6
        assert sorted(s["per_task"]) == ["libero_goal/0", "libero_goal/1"]
        assert (tmp_path / "results.md").exists() and (tmp_path / "episodes.jsonl").exists()
        again = evaluate_libero(StandInFactory(), policy=GoalSeeker(), suites=["libero_goal"], num_init_states=3,
                                task_ids=[0, 1], num_workers=0, out_dir=tmp_path)
        assert again["per_suite"] == s["per_suite"]


class ZeroAction:
    """Holds the arm still (zero delta pose, gripper open)."""

    def __call__(self, td):
        action = torch.zeros(7)
        action[-1] = -1.0
        td.set("action", action)
        return td


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="needs LIBERO (the libero extra)")
def test_two_episode_protocol_on_the_real_simulator(tmp_path):
    from edar_rl.eval.libero import LiberoEnvFactory

    horizon = 12  # truncation instead of the suite's 220 steps: the protocol, not the policy, is tested
    summary = evaluate_libero(LiberoEnvFactory(image_size=64, max_episode_steps=horizon), policy=ZeroAction(),
                              suites=["libero_spatial"], task_ids=[0], num_init_states=2, num_workers=0,
                              out_dir=tmp_path, video_episodes=[("libero_spatial/0", 1)])
    episodes = summary["episodes"]
    assert [(e["task"], e["episode_index"], e["seed"]) for e in episodes] == [("libero_spatial/0", 0, 0),
                                                                              ("libero_spatial/0", 1, 1)]
    assert all(e["length"] == e["env_steps"] == horizon and not e["success"] and "error" not in e for e in episodes)
    assert summary["per_suite"] == {"libero_spatial": 0.0} and summary["num_episodes"] == 2
    assert Path(episodes[1]["video"]).stat().st_size > 0 and "video" not in episodes[0]
    assert "| Spatial | Avg. |" in (tmp_path / "results.md").read_text()
