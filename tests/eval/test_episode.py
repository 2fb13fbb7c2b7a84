"""One evaluation episode (edar_rl.eval.episode): rollout statistics and videos that never cost a result."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase

from edar_rl.envs.transforms import RawChunkTransform
from edar_rl.eval.episode import EpisodeSpec, rollout_episode, rollout_stats, rollout_with_stats
from edar_rl.keys import ACTION_CHUNK_KEY, EXECUTED_STEPS_KEY, IMAGE_KEY, STATE_KEY
from torchrl.envs import TransformedEnv

from _eval_standins import GoalSeeker, StandInEnv, StandInFactory

H, N_EXEC = 4, 3


class ChunkSeeker:
    """Emits a constant ``[H, 1]`` chunk towards the goal (the stand-in's 1-d action)."""

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        pos, goal = td.get(STATE_KEY).unbind(-1)
        td.set(ACTION_CHUNK_KEY, ((goal - pos) * 5).clamp(-1, 1).reshape(1, 1).expand(H, 1).clone())
        return td


class TestRolloutStats:
    @pytest.mark.parametrize("max_episode_steps", [7, 9, 40])
    def test_env_steps_count_every_executed_chunk(self, max_episode_steps):
        # 7 and 9 truncate inside / at the end of a chunk; 40 lets most episodes succeed first.
        for episode in range(4):
            base = StandInEnv("task-a", episode, seed=episode, max_episode_steps=max_episode_steps)
            env = TransformedEnv(base, RawChunkTransform(H, 1, n_exec=N_EXEC))
            rollout, stats = rollout_with_stats(env, ChunkSeeker(), 100)
            # base.t is the number of simulator steps the rollout really made
            assert stats["env_steps"] == base.t
            assert stats["length"] == rollout.shape[0] == -(-base.t // N_EXEC)
            assert stats["env_steps"] == int(rollout.get(("next", *EXECUTED_STEPS_KEY)).sum())

    def test_without_chunks_env_steps_is_the_length(self):
        base = StandInEnv("task-a", 0, seed=0)
        rollout, stats = rollout_with_stats(base, GoalSeeker(), 50)
        assert stats["env_steps"] == stats["length"] == base.t
        assert EXECUTED_STEPS_KEY not in rollout.keys(True, True)

    def test_missing_success_names_the_keys(self):
        base = StandInEnv("task-a", 0, seed=0)
        rollout, _ = rollout_with_stats(base, GoalSeeker(), 3)
        del rollout["next", "success"]
        with pytest.raises(KeyError, match="no success entry.*Keys under 'next'"):
            rollout_stats(rollout)


class TestVideoFailure:
    SPEC = EpisodeSpec("task-a", 1, seed=1, max_steps=50)

    def _reference(self):
        return rollout_episode(self.SPEC, StandInFactory(render=True), GoalSeeker())

    def test_no_image_entry_keeps_the_result(self, tmp_path):
        ref = self._reference()
        rec = rollout_episode(self.SPEC, StandInFactory(render=False), GoalSeeker(), video_path=str(tmp_path / "v"))
        assert "video" not in rec
        assert "Video requested" in rec["video_error"] and str(IMAGE_KEY[-1]) in rec["video_error"]
        assert {k: rec[k] for k in ref} == ref

    def test_missing_writer_keeps_the_result(self, tmp_path, monkeypatch):
        import sys

        ref = self._reference()
        for name in ("imageio", "imageio.v2"):
            monkeypatch.setitem(sys.modules, name, None)  # `import imageio` now raises ImportError
        rec = rollout_episode(self.SPEC, StandInFactory(render=True), GoalSeeker(), video_path=str(tmp_path / "v"))
        assert "imageio" in rec["video_error"] and "pip install" in rec["video_error"]
        assert {k: rec[k] for k in ref} == ref
