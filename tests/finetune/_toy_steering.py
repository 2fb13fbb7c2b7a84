"""A toy task where the right noise is known: the reward is highest when the executed actions match
what the frozen flow policy + EDAR produce from one particular ``z_0*``.

``TargetChunkEnv`` is a one-chunk episode (``n_exec`` env steps) over a random 2-d state drawn per
episode index; each env step pays ``-||a_t - a*_t(s)||^2`` where ``a*(s)`` is the decoded chunk of
``flow(s, z_0 = z_0*)``; the episode succeeds (``terminated``) when the chunk's mean squared error is
below ``success_threshold``. ``z_0 = 0`` (the BC policy's deterministic sample) does not succeed.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from edar_rl import keys as K
from edar_rl.envs.transforms import LatentActionTransform
from edar_rl.finetune.latent_sac import FlowSteeringTransform
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy

ACTION_DIM, CHUNK, N_EXEC, TOKENS = 2, 4, 2, 2


class TargetChunkEnv(EnvBase):
    """One chunk per episode; state ``[2]`` fixed per episode index (``seed``, ``episode``)."""

    def __init__(self, target_fn: Callable[[torch.Tensor], torch.Tensor], *, episode_index: int = 0, seed: int = 0,
                 success_threshold: float = 0.01) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.target_fn, self.seed_, self.success_threshold = target_fn, int(seed), float(success_threshold)
        self.next_episode = int(episode_index)
        self.observation_spec = Composite({K.STATE_KEY: Unbounded(shape=(2,)),
                                           K.SUCCESS_KEY: Unbounded(shape=(1,), dtype=torch.bool),
                                           K.EPISODE_INDEX_KEY: Unbounded(shape=(1,), dtype=torch.int64)})
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,))
        self.reward_spec = Unbounded(shape=(1,))
        flag = Unbounded(shape=(1,), dtype=torch.bool)
        self.done_spec = Composite({K.DONE_KEY: flag.clone(), K.TERMINATED_KEY: flag.clone(),
                                    K.TRUNCATED_KEY: flag.clone()})
        self._state = torch.zeros(2)
        self._target = torch.zeros(N_EXEC, ACTION_DIM)
        self._t, self._err = 0, 0.0

    def _obs(self, success: bool) -> TensorDict:
        return TensorDict({K.STATE_KEY: self._state.clone(), K.SUCCESS_KEY: torch.tensor([success]),
                           K.EPISODE_INDEX_KEY: torch.tensor([self._episode])}, [])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode = self.next_episode
        self.next_episode += 1
        gen = torch.Generator().manual_seed(self.seed_ * 100_003 + self._episode)
        self._state = torch.rand(2, generator=gen) * 2 - 1
        self._target = self.target_fn(self._state)
        self._t, self._err = 0, 0.0
        out = self._obs(False)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get(K.ACTION_KEY)
        err = float((a - self._target[self._t]).pow(2).sum())
        self._err += err
        self._t += 1
        last = self._t >= N_EXEC
        success = last and self._err / N_EXEC < self.success_threshold
        out = self._obs(success)
        out.set(K.REWARD_KEY, torch.tensor([-err]))
        out.set(K.TERMINATED_KEY, torch.tensor([success]))
        out.set(K.TRUNCATED_KEY, torch.tensor([last and not success]))
        out.set(K.DONE_KEY, torch.tensor([last]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        pass


def make_parts(seed: int = 0) -> tuple[LatentFlowPolicy, EDAR]:
    """A random (untrained) tiny flow policy and EDAR: any smooth map from ``z_0`` to actions will do."""
    torch.manual_seed(seed)
    policy = LatentFlowPolicy(FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=TOKENS, token_dim=ACTION_DIM,
                                                             state_dim=2), num_inference_steps=4)
    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=ACTION_DIM, chunk_size=CHUNK, context_dim=4,
                                 num_context_tokens=1, num_latent_tokens=TOKENS, latent_dim=ACTION_DIM)
    return policy.eval(), EDAR(cfg).eval()


class ToyFactory:
    """``episode -> TargetChunkEnv + LatentActionTransform + FlowSteeringTransform`` (the trainer's env_factory)."""

    def __init__(self, policy: LatentFlowPolicy, edar: EDAR, z0_star: torch.Tensor, *, mode: str = "noise",
                 offset: int = 0, seed: int = 0, **steer_kwargs) -> None:
        self.policy, self.edar, self.z0_star = policy, edar, z0_star
        self.mode, self.offset, self.seed, self.steer_kwargs = mode, offset, seed, steer_kwargs

    @torch.no_grad()
    def target(self, state: torch.Tensor) -> torch.Tensor:
        z = self.policy.sample(state=state[None], z0=self.z0_star[None])
        return self.edar.decode_actions(z)[0, :N_EXEC].clamp(-1, 1)  # identity normalisation, env bounds

    def __call__(self, episode: int) -> TransformedEnv:
        env = TransformedEnv(TargetChunkEnv(self.target, episode_index=self.offset + episode, seed=self.seed))
        env.append_transform(LatentActionTransform(self.edar, n_exec=N_EXEC, normalization="identity"))
        env.append_transform(FlowSteeringTransform(self.policy, mode=self.mode, state_key=K.STATE_KEY,
                                                   **self.steer_kwargs))
        return env
