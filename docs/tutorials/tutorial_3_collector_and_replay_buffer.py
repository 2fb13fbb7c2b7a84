"""
The env transform with TorchRL's Collector and a replay buffer
==============================================================

:class:`~edar_rl.envs.LatentActionTransform` makes the env act in EDAR's latent space, so TorchRL's
collectors and replay buffers work on it unchanged. This is what fine-tuning from rollouts builds on.
"""

# %%
# An EDAR and an env
# ------------------
# An untrained toy EDAR is enough to see the shapes (a trained one, with its action statistics, comes from an agent folder:
# ``Agent.from_pretrained(path).edar``). The context is Meta-World's simulator state, turned into
# tokens by :class:`~edar_rl.vision.StateTokens`, appended *after* the latent transform so it runs
# once per executed chunk.
import torch
from torchrl.envs.utils import check_env_specs

from edar_rl.envs import LatentActionTransform, MetaWorldEnv
from edar_rl.keys import EXECUTED_CHUNK_KEY, LATENT_KEY
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.vision import StateTokens

# sphinx_gallery_start_ignore
import logging

for name in ("torchrl", "edar_rl"):  # keep the pages' outputs to what the code prints
    logging.getLogger(name).setLevel(logging.WARNING)
torch.set_num_threads(1)
# sphinx_gallery_end_ignore
torch.manual_seed(0)
state_tokens = StateTokens()  # Meta-World's 39-d state -> 5 tokens of width 18
cfg = EDARConfig.from_preset(
    "cpu_tiny", action_dim=4, chunk_size=8,
    context_dim=state_tokens.token_dim, num_context_tokens=state_tokens.num_tokens,
)
edar = EDAR(cfg)

env = MetaWorldEnv("reach-v3", render=False)
# the policy emits Z; 8 actions are decoded, 4 run ("identity": untrained, no statistics)
env = env.append_transform(LatentActionTransform(edar, n_exec=4, normalization="identity"))
env = env.append_transform(state_tokens)
check_env_specs(env)
print("action spec:", env.full_action_spec[LATENT_KEY].shape)

# %%
# A Collector
# -----------
# Each frame is one executed chunk (4 env steps here); a random policy samples latents from the
# action spec. A trained agent's ``agent.actor()`` goes in the same place.
from torchrl.collectors import Collector

collector = Collector(env, policy=None, frames_per_batch=8, total_frames=16)

# %%
# A replay buffer
# ---------------
# The executed chunk stays in the output (``("edar", "executed_chunk")``), so a buffer holds both the
# latent the policy chose and the raw actions that ran.
from torchrl.data import LazyTensorStorage, ReplayBuffer

buffer = ReplayBuffer(storage=LazyTensorStorage(64), batch_size=4)
for batch in collector:
    buffer.extend(batch.reshape(-1))
collector.shutdown()

sample = buffer.sample()
print(len(buffer), "chunks stored")
print("latent", tuple(sample.get(LATENT_KEY).shape))
print("executed", tuple(sample.get(EXECUTED_CHUNK_KEY).shape))
env.close()
