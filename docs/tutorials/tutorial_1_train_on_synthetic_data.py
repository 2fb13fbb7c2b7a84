"""
Train EDAR and the latent policy from Python
============================================

The two training stages on a synthetic dataset at toy size (seconds on a CPU), then the trained
agent acting in Meta-World through :class:`~edar_rl.envs.LatentActionTransform`. The same keyword
arguments, at the demo's sizes (``cpu_small``, chunks of 16, 1500 / 2500 steps), are what
``edar-rl train-edar`` and ``edar-rl train-policy`` pass.
"""

# %%
# A dataset
# ---------
# :func:`~edar_rl.data.synthetic.write_synthetic_dataset` writes a small dataset in edar_rl's format
# (memory-mapped frames + ``meta.json``) with Meta-World's sizes: 4-d actions, a 39-d simulator
# state. ``edar-rl collect`` or ``edar-rl convert`` output reads the same way.
import tempfile
from pathlib import Path

import torch

from edar_rl.context import ContextSpec
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.data.training_batches import context_shape, make_chunk_dataset
from edar_rl.trainer import read_scalars, seed_everything

# sphinx_gallery_start_ignore
import logging

for name in ("torchrl", "edar_rl"):  # keep the pages' outputs to what the code prints
    logging.getLogger(name).setLevel(logging.WARNING)
torch.set_num_threads(1)
# sphinx_gallery_end_ignore
work = Path(tempfile.mkdtemp(prefix="edar_tutorial1_"))
data_dir = write_synthetic_dataset(work / "data", episode_lengths=(20, 7, 33, 3, 16, 25))
seed_everything(0)

# %%
# The context ``X_t`` is privileged simulator state here (one token per entity); ``kind="images"``
# would encode the rendered views once into a feature cache instead.
spec = ContextSpec(kind="sim_state")
ds = make_chunk_dataset(data_dir, spec, chunk_size=8)
n_tokens, token_dim = context_shape(ds, spec)
print(f"{ds.action_dim}-d actions, context of {n_tokens} tokens x {token_dim}")

# %%
# Stage 1: EDAR
# -------------
# :class:`~edar_rl.modules.EDAR` encodes a chunk with the context into K latent tokens and decodes
# both the chunk and the future context; :func:`~edar_rl.trainer.train_edar` minimises
# ``L_act + λ L_eff`` and saves ``out_dir/edar`` (safetensors + JSON).
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.trainer import train_edar

cfg = EDARConfig.from_preset("cpu_tiny", action_dim=ds.action_dim, chunk_size=8,
                             context_dim=token_dim, num_context_tokens=n_tokens)
edar = EDAR(cfg)
train_edar(edar, ds, context=spec, out_dir=work / "edar", steps=40, batch_size=16,
           progress=False)
print(sorted(p.name for p in (work / "edar" / "edar").iterdir()))

# %%
# Stage 2: the latent flow-matching policy
# ----------------------------------------
# EDAR is frozen; the policy learns to produce its latents from noise by flow matching. The result
# is an agent folder: policy + EDAR + normalisation statistics + context spec.
from edar_rl.trainer import train_policy

summary = train_policy(ds, context=spec, edar=edar, out_dir=work / "policy",
                       preset="cpu_tiny", steps=40, batch_size=16, n_exec=4,
                       stats_samples=64, progress=False)
print(summary["agent_dir"])

# %%
# The loss curves come back from TorchRL's CSV logger:
import matplotlib.pyplot as plt

fig, ax = plt.subplots(figsize=(5, 3))
for name, run in (("stage 1", "edar"), ("stage 2", "policy")):
    steps, values = zip(*read_scalars(work / run)["train/loss"])
    ax.plot(steps, values, label=name)
ax.set_xlabel("step")
ax.set_ylabel("train/loss")
ax.legend()
fig.tight_layout()

# %%
# Acting through the env transform
# --------------------------------
# :class:`~edar_rl.agent.Agent` wraps any TorchRL env with the agent's observation transforms and
# :class:`~edar_rl.envs.LatentActionTransform`: the policy emits a latent ``[K, d_latent]``, the
# transform decodes it into a chunk and runs its first ``n_exec`` actions in the base env. Our toy
# agent has Meta-World's sizes, so it can drive a Meta-World task (badly: it was trained on noise).
from edar_rl.agent import Agent
from edar_rl.keys import EXECUTED_CHUNK_KEY, LATENT_KEY

agent = Agent.from_pretrained(summary["agent_dir"], device="cpu")
env = agent.make_metaworld_env("reach-v3", episode_index=0)
rollout = env.rollout(3, agent.actor())
print("latent:", tuple(rollout.get(LATENT_KEY).shape))
print("executed chunk:", tuple(rollout.get(EXECUTED_CHUNK_KEY).shape))
env.close()
