"""
Meta-World end to end: demonstrations, training, evaluation
===========================================================

What ``./run.sh demo`` does, at toy size: collect scripted demonstrations, train both stages, and
evaluate the agent under the Meta-World protocol with :func:`~edar_rl.eval.evaluate_metaworld`.
"""

# %%
# Scripted demonstrations
# -----------------------
# :func:`~edar_rl.data.collect.collect_metaworld_demos` runs Meta-World's scripted experts and writes
# the successful episodes (``render=False``: privileged state only, no cameras).
import tempfile
from pathlib import Path

import torch

from edar_rl.data.collect import collect_metaworld_demos

# sphinx_gallery_start_ignore
import logging

for name in ("torchrl", "edar_rl"):  # keep the pages' outputs to what the code prints
    logging.getLogger(name).setLevel(logging.WARNING)
torch.set_num_threads(1)
# sphinx_gallery_end_ignore
work = Path(tempfile.mkdtemp(prefix="edar_tutorial2_"))
data_dir = collect_metaworld_demos("reach-v3", 2, work / "data", render=False,
                                  num_workers=0, progress=False)
print(Path(data_dir, "meta.json").exists())

# %%
# Both stages, tiny
# -----------------
from edar_rl.context import ContextSpec
from edar_rl.data.training_batches import context_shape, make_chunk_dataset
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.trainer import seed_everything, train_edar, train_policy

seed_everything(0)
spec = ContextSpec(kind="sim_state")
ds = make_chunk_dataset(data_dir, spec, chunk_size=8)
n, d = context_shape(ds, spec)
cfg = EDARConfig.from_preset("cpu_tiny", action_dim=ds.action_dim, chunk_size=8,
                             context_dim=d, num_context_tokens=n)
edar = EDAR(cfg)
train_edar(edar, ds, context=spec, out_dir=work / "edar", steps=30, batch_size=16,
           progress=False)
summary = train_policy(ds, context=spec, edar=edar, out_dir=work / "policy",
                       preset="cpu_tiny", steps=30, batch_size=16, n_exec=4,
                       stats_samples=64, progress=False)

# %%
# Evaluation under the protocol
# -----------------------------
# The evaluation takes picklable factories, so the same call runs on worker processes
# (``num_workers=2``) or on Ray (``backend="ray"``); ``num_workers=0`` runs in this process. It writes
# ``episodes.jsonl`` (one record per episode: resumable), ``results.json`` and ``results.md``. A policy
# trained for 30 steps on two demonstrations is not expected to succeed; the demo's sizes are in
# ``recipes/config/demo.yaml``.
from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
from edar_rl.eval import evaluate_metaworld

agent_dir = summary["agent_dir"]
results = evaluate_metaworld(
    AgentEnvFactory(agent_dir, max_episode_steps=40, device="cpu"),
    policy_factory=AgentPolicyFactory(agent_dir, device="cpu"),
    tasks=["reach-v3"], episodes_per_task=1, num_workers=0, out_dir=work / "eval",
)
print(Path(work / "eval" / "results.md").read_text())
