"""Meta-World's scripted experts as functions and as a TorchRL policy, and one expert episode.

The experts (``metaworld.policies.ENV_POLICY_MAP``) read the full 39-d observation, goal
included (:data:`~edar_rl.keys.SIM_STATE_KEY` of :class:`~edar_rl.envs.libs.metaworld.MetaWorldEnv`),
and succeed on about 98 % of episodes: the demonstrations of :mod:`edar_rl.data.collect` and the
reference row of the Meta-World evaluation.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from edar_rl.data.demo_noise import TeleopNoise
from edar_rl.envs.libs.metaworld import MetaWorldEnv, MetaWorldWrapper, _require_metaworld  # noqa: F401 - MetaWorldEnv: the examples
from edar_rl.envs.libs.metaworld_tasks import check_task
from edar_rl.errors import missing_key_error
from edar_rl.keys import ACTION_KEY, SIM_STATE_KEY

__all__ = ["MetaWorldExpertPolicy", "run_expert_episode", "scripted_expert"]


def scripted_expert(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """Meta-World's scripted expert of ``task`` as ``sim_state[39] -> action[4]``.

    Wraps ``metaworld.policies.ENV_POLICY_MAP[task]``; the experts read the full 39-d
    observation (goal included), i.e. :data:`~edar_rl.keys.SIM_STATE_KEY`.

    Args:
        task: a Meta-World v3 task name.

    Returns:
        A function mapping a ``float`` array ``[39]`` to a ``float32`` action ``[4]`` in ``[-1, 1]``.

    Examples:
        >>> expert = scripted_expert("reach-v3")
        >>> expert(np.zeros(39)).shape
        (4,)
    """
    _require_metaworld()
    from metaworld.policies import ENV_POLICY_MAP

    check_task(task)
    policy = ENV_POLICY_MAP[task]()

    def act(sim_state: np.ndarray) -> np.ndarray:
        obs = np.asarray(sim_state, dtype=np.float64).reshape(39)
        with warnings.catch_warnings():
            # the experts use large P-gains on purpose and warn about it on every call
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            action = policy.get_action(obs)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    return act


class MetaWorldExpertPolicy(TensorDictModuleBase):
    """The scripted experts as a TorchRL policy (reads the sim state, writes the action).

    Works on unbatched and batched tensordicts (``SerialEnv``/``ParallelEnv`` over tasks):
    row ``b`` uses ``tasks[b]``.

    Args:
        tasks: one task name for every row, or one per row of a flat batch.
        noise_std: std of Gaussian noise added to the expert action (then clipped to [-1, 1]),
            for diverse demonstrations. ``0`` gives the plain expert.
        generator: the noise generator (seed it for reproducible noisy demos).
        teleop_noise: teleoperation-style perturbations (:class:`~edar_rl.data.demo_noise.TeleopNoise`:
            correlated drift, pauses, corrective detours), applied after ``noise_std``. The process
            keeps per-episode state: call :meth:`reset` between episodes (a new policy per episode,
            as :func:`run_expert_episode` does, is the same).
        sim_state_key: where the 39-d observation is read.
        action_key: where the action is written.

    Examples:
        >>> env = MetaWorldEnv("reach-v3", render=False, terminate_on_success=True)
        >>> td = env.rollout(500, MetaWorldExpertPolicy("reach-v3"))
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(
        self,
        tasks: str | Sequence[str],
        *,
        noise_std: float = 0.0,
        generator: torch.Generator | None = None,
        teleop_noise: TeleopNoise | None = None,
        sim_state_key: NestedKey = SIM_STATE_KEY,
        action_key: NestedKey = ACTION_KEY,
    ):
        super().__init__()
        self.tasks = (tasks,) if isinstance(tasks, str) else tuple(tasks)
        self._experts = [scripted_expert(t) for t in self.tasks]
        self.noise_std = float(noise_std)
        self.generator = generator
        self.teleop_noise = teleop_noise
        self._teleop = None
        self.sim_state_key = sim_state_key
        self.action_key = action_key
        self.in_keys = [sim_state_key]
        self.out_keys = [action_key]

    def reset(self) -> None:
        """Start a new episode's teleoperation-noise process (pauses, drift and detours end)."""
        self._teleop = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sim = tensordict.get(self.sim_state_key, None)
        if sim is None:
            raise missing_key_error(
                f"MetaWorldExpertPolicy reads {self.sim_state_key!r}, which is missing", tensordict,
                hint="Pass sim_state_key= where the env writes the 39-d Meta-World observation.",
            )
        flat = sim.detach().to("cpu", torch.float64).reshape(-1, sim.shape[-1]).numpy()
        if len(self._experts) not in (1, flat.shape[0]):
            raise ValueError(f"{len(self._experts)} tasks for a batch of {flat.shape[0]} rows.")
        experts = self._experts * flat.shape[0] if len(self._experts) == 1 else self._experts
        action = torch.from_numpy(np.stack([e(row) for e, row in zip(experts, flat)]))
        if self.noise_std > 0:
            noise = torch.randn(action.shape, generator=self.generator) * self.noise_std
            action = (action + noise).clamp(-1.0, 1.0)
        if self.teleop_noise is not None and self.teleop_noise.active:
            if self._teleop is None:
                self._teleop = self.teleop_noise.start(self.generator)
            action = self._teleop(action)
        tensordict.set(self.action_key, action.reshape(*sim.shape[:-1], 4).to(sim.device))
        return tensordict


def run_expert_episode(
    env: MetaWorldWrapper,
    *,
    episode_index: int | None = None,
    max_steps: int | None = None,
    stop_on_success: bool = True,
    noise_std: float = 0.0,
    generator: torch.Generator | None = None,
    teleop_noise: TeleopNoise | None = None,
) -> TensorDictBase:
    """Run one scripted-expert episode in ``env`` and return the trajectory.

    Args:
        env: a (non-batched) :class:`MetaWorldEnv` / :class:`MetaWorldWrapper`.
        episode_index: which episode (goal) to run; default: the env's next one.
        max_steps: cap on the steps (default: the env's horizon).
        stop_on_success: end the episode at the first success (its last step then has
            ``terminated=True``), as demonstrations usually do.
        noise_std: Gaussian action noise (see :class:`MetaWorldExpertPolicy`).
        generator: noise generator.
        teleop_noise: teleoperation-style perturbations (see :class:`MetaWorldExpertPolicy`).

    Returns:
        A TorchRL rollout ``[T]`` (TED layout, ``("next", ...)`` entries).

    Examples:
        >>> env = MetaWorldEnv("reach-v3", image_size=32)
        >>> traj = run_expert_episode(env, episode_index=3)
        >>> bool(traj["next", "success"][-1])
        True
    """
    if env.batch_size != torch.Size([]):
        raise ValueError(f"run_expert_episode needs an unbatched env, got batch size {tuple(env.batch_size)}.")
    policy = MetaWorldExpertPolicy(env.task, noise_std=noise_std, generator=generator, teleop_noise=teleop_noise,
                                   sim_state_key=env.sim_state_key)
    horizon = env.max_episode_steps if max_steps is None else min(int(max_steps), env.max_episode_steps)
    td = env.reset(episode_index=episode_index) if episode_index is not None else env.reset()
    previous = env.terminate_on_success
    env.terminate_on_success = previous or stop_on_success
    try:
        return env.rollout(horizon, policy, auto_reset=False, tensordict=td, break_when_any_done=True)
    finally:
        env.terminate_on_success = previous
