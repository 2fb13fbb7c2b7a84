"""Stand-in envs and policies for the evaluation tests (no simulator needed).

``StandInEnv`` is a 1-d reaching task: the goal depends on ``(task, episode_index)``,
the start position on the seed; the matching ``GoalSeeker`` policy moves at most
``0.15`` per step, so far goals are not reached before the 6-step truncation and
the success rate is neither 0 nor 1. Special task names inject failures:
``"raises"`` raises in ``step``, ``"flaky"`` raises on the first attempt only
(a marker file remembers across processes), ``"dies"`` kills its process,
``"hangs"`` sleeps forever, ``"killed_once"`` SIGKILLs its process on the first attempt only.
"""

from __future__ import annotations

import os
import signal
import time
import zlib
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from edar_rl.keys import ACTION_KEY, DONE_KEY, IMAGE_KEY, REWARD_KEY, STATE_KEY, SUCCESS_KEY, TERMINATED_KEY, TRUNCATED_KEY


class StandInEnv(EnvBase):
    def __init__(
        self, task: str, episode_index: int, seed: int, *, max_episode_steps: int = 6, marker_dir=None, render=False
    ):
        super().__init__(batch_size=())
        self.render = render
        self.task, self.episode_index, self.max_episode_steps = task, episode_index, max_episode_steps
        self.marker_dir = marker_dir
        h = zlib.crc32(f"{task}/{episode_index}".encode())
        self.goal = (h % 1000) / 1000 * 2.0 - 1.0  # in [-1, 1]
        self.observation_spec = Composite({STATE_KEY: Unbounded(shape=(2,))})
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = Composite(
            {k: Bounded(0, 1, shape=(1,), dtype=torch.bool) for k in (DONE_KEY, TERMINATED_KEY, TRUNCATED_KEY)}
        )
        self.full_observation_spec[SUCCESS_KEY] = Bounded(0, 1, shape=(1,), dtype=torch.bool)
        if render:  # two 8x8 "views" whose brightness shows the position
            self.full_observation_spec[IMAGE_KEY] = Bounded(0, 255, shape=(2, 3, 8, 8), dtype=torch.uint8)
        self._seed_value = seed

    def _obs(self, success: bool, truncated: bool = False):
        td = TensorDict(
            {
                STATE_KEY: torch.tensor([self.pos, self.goal], dtype=torch.float32),
                SUCCESS_KEY: torch.tensor([success]),
                TERMINATED_KEY: torch.tensor([success]),
                TRUNCATED_KEY: torch.tensor([truncated and not success]),
            }
        )
        td.set(DONE_KEY, td.get(TERMINATED_KEY) | td.get(TRUNCATED_KEY))
        if self.render:
            level = int((self.pos + 2.5) / 5 * 255) if abs(self.pos) < 2.5 else 255
            td.set(IMAGE_KEY, torch.full((2, 3, 8, 8), level, dtype=torch.uint8))
        return td

    def _reset(self, tensordict=None, **kwargs):
        g = torch.Generator().manual_seed(self._seed_value)
        self.pos = float(torch.rand((), generator=g) * 2 - 1) * 1.5
        self.t = 0
        return self._obs(False)

    def _step(self, tensordict: TensorDictBase):
        self.t += 1
        if self.task == "raises" and self.t == 2:
            raise RuntimeError("stand-in env failure")
        if self.task == "flaky" and self.t == 2:
            marker = Path(self.marker_dir) / f"flaky-{self.episode_index}"
            if not marker.exists():
                marker.touch()
                raise RuntimeError("stand-in env fails once")
        if self.task == "dies" and self.t == 2:
            os._exit(3)
        if self.task == "killed_once" and self.t == 1:
            marker = Path(self.marker_dir) / f"killed-{self.episode_index}"
            if not marker.exists():  # the first attempt's process is killed, as by the OOM killer
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
        if self.task == "hangs":
            time.sleep(3600)
        a = float(tensordict.get(ACTION_KEY).clamp(-1, 1)[0]) * 0.15
        self.pos += a
        success = abs(self.pos - self.goal) < 0.1
        td = self._obs(success, truncated=self.t >= self.max_episode_steps)
        td.set(REWARD_KEY, torch.tensor([-abs(self.pos - self.goal)], dtype=torch.float32))
        return td

    def _set_seed(self, seed):
        self._seed_value = seed


class StandInFactory:
    """Picklable ``(task, episode_index, seed) -> StandInEnv``."""

    def __init__(self, marker_dir=None, max_episode_steps: int = 6, render: bool = False):
        self.marker_dir = None if marker_dir is None else str(marker_dir)
        self.max_episode_steps = max_episode_steps
        self.render = render

    def __call__(self, task, episode_index, seed):
        return StandInEnv(
            task, episode_index, seed, max_episode_steps=self.max_episode_steps, marker_dir=self.marker_dir,
            render=self.render,
        )


class GoalSeeker:
    """Moves towards the goal; a noise term seeded by the runner shows that seeding is per episode."""

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        pos, goal = td.get(STATE_KEY).unbind(-1)
        noise = torch.randn(()) * 0.3
        td.set(ACTION_KEY, ((goal - pos) * 5 + noise).clamp(-1, 1).reshape(1))
        return td


def goal_seeker_factory(task: str) -> GoalSeeker:
    return GoalSeeker()
