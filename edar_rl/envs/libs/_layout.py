"""The observation layout every simulator wrapper emits, built in one place.

Each wrapper (Meta-World, LIBERO, CALVIN) reads its simulator differently but
writes the same entries under the keys it was given (see :mod:`edar_rl.keys`):
proprio state, full simulator state, latched success, the episode index, the
instruction and, when the wrapper renders, the stacked views.
:class:`SimulatorLayout` holds what the three share besides: the output keys, the
episode-index bookkeeping, the run-time rendering switch, the specs and the
latched-success step flags.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, NonTensor, TensorSpec, Unbounded

from edar_rl.keys import EPISODE_INDEX_KEY, IMAGE_KEY, INSTRUCTION_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["SimulatorLayout", "blank_views", "current_views", "layout_observation"]


class SimulatorLayout:
    """Mixin of the three simulator wrappers: output keys, episode indices, specs, step flags.

    Listed before the TorchRL env base (``class MetaWorldWrapper(SimulatorLayout, _EnvWrapper)``):
    its ``__init__`` takes the keyword arguments below, sets them and passes the rest on, so the
    attributes exist before the base class builds the simulator. A wrapper sets
    ``camera_names``, ``image_size``, ``render`` (the env has an image entry) and
    ``render_images`` (rendering is on now) itself, and ``instruction`` before its specs.

    Episode ``i`` of an instance is the one its simulator maps to index ``i`` (a Meta-World goal,
    a LIBERO or CALVIN initial state). An instance walks through ``episode_index,
    episode_index + episode_stride, ...`` on successive resets, so ``W`` workers given
    ``episode_index=w, episode_stride=W`` run the same union of episodes as one.

    Keyword Args:
        image_key (NestedKey): the stacked views ``[M, 3, S, S]``. Defaults to :data:`~edar_rl.keys.IMAGE_KEY`.
        state_key (NestedKey): the proprio state. Defaults to :data:`~edar_rl.keys.STATE_KEY`.
        sim_state_key (NestedKey): the full simulator state. Defaults to :data:`~edar_rl.keys.SIM_STATE_KEY`.
        instruction_key (NestedKey): the instruction string. Defaults to :data:`~edar_rl.keys.INSTRUCTION_KEY`.
        success_key (NestedKey): the latched success flag. Defaults to :data:`~edar_rl.keys.SUCCESS_KEY`.
        episode_index_key (NestedKey): the running episode's index. Defaults to
            :data:`~edar_rl.keys.EPISODE_INDEX_KEY`.
        episode_index (int): the first episode this instance runs. Defaults to ``0``.
        episode_stride (int): increment of the episode index between resets. Defaults to ``1``.
    """

    def __init__(
        self,
        *args,
        image_key: NestedKey = IMAGE_KEY,
        state_key: NestedKey = STATE_KEY,
        sim_state_key: NestedKey = SIM_STATE_KEY,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        success_key: NestedKey = SUCCESS_KEY,
        episode_index_key: NestedKey = EPISODE_INDEX_KEY,
        episode_index: int = 0,
        episode_stride: int = 1,
        **kwargs,
    ) -> None:
        if int(episode_stride) < 1:
            raise ValueError(f"episode_stride must be >= 1, got {episode_stride}.")
        if int(episode_index) < 0:
            raise ValueError(f"episode_index must be >= 0, got {episode_index}.")
        self.image_key = image_key
        self.state_key = state_key
        self.sim_state_key = sim_state_key
        self.instruction_key = instruction_key
        self.success_key = success_key
        self.episode_index_key = episode_index_key
        self.episode_stride = int(episode_stride)
        self._next_episode_index = int(episode_index)
        self._current_episode_index = int(episode_index)
        self._elapsed = 0
        self._success = False
        super().__init__(*args, **kwargs)

    # -- episode indices ------------------------------------------------------------------
    def set_episode_index(self, episode_index: int) -> None:
        """Make the next reset run episode ``episode_index`` (then continue with the stride)."""
        if int(episode_index) < 0:
            raise ValueError(f"episode_index must be >= 0, got {episode_index}.")
        self._next_episode_index = int(episode_index)

    @property
    def current_episode_index(self) -> int:
        """The episode index of the running episode."""
        return self._current_episode_index

    def _start_episode(self, episode_index: int | None = None) -> int:
        """Advance to the next episode (or to ``episode_index``) on reset; returns its index."""
        if episode_index is not None:
            self.set_episode_index(episode_index)
        index = self._next_episode_index
        self._next_episode_index = index + self.episode_stride
        self._current_episode_index = index
        return index

    # -- rendering --------------------------------------------------------------------------
    def set_render_images(self, render_images: bool) -> None:
        """Switch rendering on or off at run time (images are zeros while off)."""
        if render_images and not self.render:
            raise RuntimeError(
                "This env was built with render=False (or without cameras): it has no image entry. "
                "Build it with render=True and camera_names=... to switch rendering on."
            )
        self.render_images = bool(render_images)

    # -- specs ------------------------------------------------------------------------------
    def _set_layout_specs(
        self, *, state_dim: int, sim_state_dim: int, action_spec: TensorSpec, reward_spec: TensorSpec
    ) -> None:
        """Observation spec of the shared layout (the image entry when ``render``) and done flags."""
        device = self.device
        obs = Composite(
            {
                self.state_key: Unbounded(shape=(int(state_dim),), dtype=torch.float32, device=device),
                self.sim_state_key: Unbounded(shape=(int(sim_state_dim),), dtype=torch.float32, device=device),
            },
            shape=(),
            device=device,
        )
        if self.render:
            s = self.image_size
            obs[self.image_key] = Bounded(
                low=0, high=255, shape=(len(self.camera_names), 3, s, s), dtype=torch.uint8, device=device
            )
        obs[self.instruction_key] = NonTensor(shape=(), example_data=self.instruction, device=device)
        obs[self.success_key] = Categorical(2, dtype=torch.bool, shape=(1,), device=device)
        obs[self.episode_index_key] = Unbounded(shape=(1,), dtype=torch.int64, device=device)
        self.observation_spec = obs
        self.action_spec = action_spec
        self.reward_spec = reward_spec
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,), device=device),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,), device=device),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,), device=device),
            shape=(),
            device=device,
        )

    # -- reset / step bookkeeping -----------------------------------------------------------
    def _first_observation(self, read: Callable[[], TensorDictBase]) -> TensorDictBase:
        """Restart the step count and the latched success, then ``read()`` with cleared done flags."""
        self._elapsed = 0
        self._success = False
        out = read()
        out.update(self.full_done_spec.zero())
        return out

    def _count_step(self, success: bool) -> tuple[bool, bool]:
        """Count one simulator step and latch ``success``; returns ``(terminated, truncated)``.

        Needs ``terminate_on_success`` and ``max_episode_steps``; call it before reading the
        observation, which carries the latched flag.
        """
        self._elapsed += 1
        self._success = self._success or bool(success)
        terminated = self.terminate_on_success and self._success
        truncated = (not terminated) and self._elapsed >= self.max_episode_steps
        return terminated, truncated

    def _step_output(self, out: TensorDictBase, *, reward: float, terminated: bool, truncated: bool) -> TensorDictBase:
        """``out`` with the reward and the three done flags of one step."""
        out.set("reward", torch.tensor([float(reward)], dtype=torch.float32, device=self.device))
        out.set("terminated", torch.tensor([terminated], device=self.device))
        out.set("truncated", torch.tensor([truncated], device=self.device))
        out.set("done", torch.tensor([terminated or truncated], device=self.device))
        return out


def blank_views(num_views: int, size: int) -> torch.Tensor:
    """All-zero uint8 views ``[M, 3, S, S]`` for steps whose pixels are switched off."""
    # numpy's calloc: torch.zeros fills in parallel and stalls on a busy 2-core machine
    return torch.from_numpy(np.zeros((num_views, 3, size, size), np.uint8))


def current_views(env) -> torch.Tensor:
    """The rendered views, or blank ones while ``env.render_images`` is off."""
    if env.render_images:
        return env.render_views()
    return blank_views(len(env.camera_names), env.image_size)


def layout_observation(
    env, *, state: torch.Tensor, sim_state: torch.Tensor, success: bool, images: torch.Tensor | None = None
) -> TensorDict:
    """One observation of ``env`` in the shared layout, on ``env.device``."""
    out = TensorDict(
        {
            env.state_key: state,
            env.sim_state_key: sim_state,
            env.success_key: torch.tensor([bool(success)]),
            env.episode_index_key: torch.tensor([env._current_episode_index]),
        },
        batch_size=(),
    )
    if images is not None:
        out.set(env.image_key, images)
    out.set_non_tensor(env.instruction_key, env.instruction)
    return out.to(env.device) if env.device is not None else out
