"""Meta-World demo collector: data layout, dropped episodes, resume, reproducibility; summary CLI."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("metaworld")

import edar_rl.data.collect as collect_mod  # noqa: E402
from edar_rl.data.collect import collect_metaworld_demos, main  # noqa: E402
from edar_rl.data.format import EdarDataset  # noqa: E402
from edar_rl.data.summary import main as summary_main  # noqa: E402
from edar_rl.data.summary import summarize  # noqa: E402
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY, TASK_KEY  # noqa: E402

TASKS = ["reach-v3", "button-press-topdown-v3"]
KW = dict(image_size=16, num_workers=0, progress=False, steps_after_success=3)

pytestmark = pytest.mark.metaworld


class TestCollectMetaWorldDemos:
    def test_resume_is_identical_to_one_run(self, tmp_path, monkeypatch):
        full = EdarDataset(collect_metaworld_demos(TASKS, 1, tmp_path / "full", **KW))
        m = full.meta
        assert [e.task_id for e in m.episodes] == [0, 1] and all(e.success for e in m.episodes)
        assert m.tasks == TASKS and m.views == ["corner", "corner2"] and m.image_size == [16, 16]
        assert m.instructions[0] == "reach the goal position" and m.fps == 80.0
        f = full.frames
        assert f[IMAGE_KEY].shape[1:] == (2, 3, 16, 16) and f[STATE_KEY].shape[1:] == (4,)
        assert f[SIM_STATE_KEY].shape[1:] == (39,) and f[ACTION_KEY].abs().max() <= 1
        torch.testing.assert_close(f[STATE_KEY], f[SIM_STATE_KEY][:, :4])
        for ep in m.episodes:  # every episode ends with its first success + 3 steps
            succ = full.episode(ep.index)[SUCCESS_KEY][:, 0]
            assert succ[-3:].all() and not succ[:-4].any()
        assert not (tmp_path / "full.shards").exists()

        # an interrupted run: the second task crashes after the first task's shard was written
        calls = []
        real = collect_mod._run_episode

        def crashing(env, task, attempt, cfg):
            calls.append(task)
            if task == TASKS[1]:
                raise KeyboardInterrupt
            return real(env, task, attempt, cfg)

        monkeypatch.setattr(collect_mod, "_run_episode", crashing)
        with pytest.raises(KeyboardInterrupt):
            collect_metaworld_demos(TASKS, 1, tmp_path / "resumed", **KW)
        assert not (tmp_path / "resumed").exists()
        assert (tmp_path / "resumed.shards" / TASKS[0] / "meta.json").exists()
        calls.clear()

        def counting(env, task, attempt, cfg):
            calls.append(task)
            return real(env, task, attempt, cfg)

        monkeypatch.setattr(collect_mod, "_run_episode", counting)
        resumed = EdarDataset(collect_metaworld_demos(TASKS, 1, tmp_path / "resumed", **KW))
        assert calls == [TASKS[1]]  # the finished task was not collected again
        assert (resumed.frames == full.frames).all()  # same seed -> identical data
        assert resumed.meta.episodes == full.meta.episodes

        # a shard made with other settings is not silently mixed in
        monkeypatch.setattr(collect_mod, "_run_episode", crashing)
        with pytest.raises(KeyboardInterrupt):
            collect_metaworld_demos(TASKS, 1, tmp_path / "other", **KW)
        with pytest.raises(ValueError, match="another configuration"):
            collect_metaworld_demos(TASKS, 1, tmp_path / "other", **(KW | {"image_size": 32}))

    def test_dropped_episodes_and_cli(self, tmp_path, capsys):
        # a 20-step horizon is too short for the expert: every episode fails and is dropped ...
        with pytest.raises(RuntimeError, match="failed all 2 attempts"):
            collect_metaworld_demos(["reach-v3"], 1, tmp_path / "none", max_episode_steps=20, render=False, **KW)
        assert not (tmp_path / "none").exists()
        # ... unless failed episodes are kept
        path = collect_metaworld_demos(
            ["reach-v3"], 2, tmp_path / "kept", max_episode_steps=20, keep_failed=True, render=False, **KW
        )
        ds = EdarDataset(path)
        assert [e.success for e in ds.meta.episodes] == [False, False] and len(ds) == 40
        assert IMAGE_KEY not in ds.frames.keys(True)
        # the CLI on the default horizon, then the summary command
        out = main(["--tasks", "reach-v3", "--episodes-per-task", "1", "--out", str(tmp_path / "cli"),
                    "--no-render", "--workers", "0", "--max-attempts-per-task", "1"])
        assert EdarDataset(out).meta.episodes[0].success
        summary_main([str(out)])
        text = capsys.readouterr().out
        assert "reach-v3" in text and "action statistics" in text and "episodes  1" in text
        assert "dropped   0" in summarize(out)

    def test_noisy_demonstrations_seeded_successful_only(self, tmp_path):
        kw = KW | {"render": False, "teleop_noise_scale": 1.0, "max_attempts_per_task": 8}
        noisy = EdarDataset(collect_metaworld_demos(["reach-v3"], 2, tmp_path / "n1", **kw))
        again = EdarDataset(collect_metaworld_demos(["reach-v3"], 2, tmp_path / "n2", **kw))
        clean = EdarDataset(collect_metaworld_demos(["reach-v3"], 2, tmp_path / "c", **(kw | {"teleop_noise_scale": 0.0})))
        assert (noisy.frames == again.frames).all()  # same seed -> identical noisy data
        assert all(e.success for e in noisy.meta.episodes) and len(noisy.meta.episodes) == 2
        assert noisy.meta.collection["teleop_noise_scale"] == 1.0
        # the perturbation shows: longer episodes, and translation pauses the clean expert never makes
        assert len(noisy) > len(clean)
        still = (noisy.frames[ACTION_KEY][:, :3] == 0).all(-1)
        assert still.any() and not (clean.frames[ACTION_KEY][:, :3] == 0).all(-1).any()
        # only successful episodes are kept: a horizon too short for the noisy expert drops them all
        with pytest.raises(RuntimeError, match="failed all 8 attempts"):
            collect_metaworld_demos(["reach-v3"], 1, tmp_path / "short", max_episode_steps=20, **kw)

    @pytest.mark.slow
    def test_parallel_workers_match_serial(self, tmp_path):
        serial = EdarDataset(collect_metaworld_demos(TASKS, 1, tmp_path / "s", **KW))
        par = EdarDataset(collect_metaworld_demos(TASKS, 1, tmp_path / "p", **(KW | {"num_workers": 2})))
        assert (serial.frames == par.frames).all()
        assert par.frames[TASK_KEY].unique().tolist() == [0, 1]
