"""A tiny stand-in env that emits observations in edar_rl's layout (no simulator)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from edar_rl.keys import IMAGE_KEY, SIM_STATE_KEY


class StandInImageEnv(EnvBase):
    """Stand-in for a simulator: uint8 views ``[M, 3, H, W]`` and a 39-d sim state.

    The image is a deterministic function of an internal counter (so steps differ),
    the state a random vector; actions are 4-d and ignored except for the reward.
    """

    def __init__(self, num_views: int = 2, height: int = 32, width: int = 32, state_dim: int = 39):
        super().__init__(batch_size=torch.Size([]))
        self.num_views, self.height, self.width, self.state_dim = num_views, height, width, state_dim
        self.observation_spec = Composite(
            {
                IMAGE_KEY: Bounded(
                    low=0, high=255, shape=(num_views, 3, height, width), dtype=torch.uint8
                ),
                SIM_STATE_KEY: Unbounded(shape=(state_dim,), dtype=torch.float32),
            }
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(4,))
        self.reward_spec = Unbounded(shape=(1,))
        self._t = 0

    def _obs(self) -> TensorDict:
        base = torch.arange(self.num_views * 3 * self.height * self.width) + 7 * self._t
        image = (base % 256).to(torch.uint8).view(self.num_views, 3, self.height, self.width)
        return TensorDict(
            {IMAGE_KEY: image, SIM_STATE_KEY: torch.randn(self.state_dim)}, batch_size=[]
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._t = 0
        out = self._obs()
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t += 1
        out = self._obs()
        out.set("reward", tensordict.get("action").sum(-1, keepdim=True))
        done = torch.tensor([self._t >= 5])
        out.set("done", done)
        out.set("terminated", done)
        return out

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(0 if seed is None else seed)


def make_visual_tokens_env(num_views: int = 2) -> EnvBase:
    """The stand-in env followed by VisualTokens with a small offline encoder (picklable factory)."""
    from torchrl.envs import TransformedEnv

    from edar_rl.vision import RandomConvEncoder, VisualTokens

    encoder = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)
    return TransformedEnv(StandInImageEnv(num_views=num_views), VisualTokens(encoder))
