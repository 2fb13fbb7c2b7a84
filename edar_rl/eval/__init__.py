"""Benchmark evaluation under the official protocols, on parallel worker processes.

* :mod:`edar_rl.eval.episode` — one work item and its deterministic rollout.
* :mod:`edar_rl.eval.runner` — the resumable, fault-tolerant parallel runner of the items.
* :mod:`edar_rl.eval.metaworld` — per task, per difficulty group, unweighted mean of groups.
* :mod:`edar_rl.eval.libero` — per suite, 10 tasks x 50 fixed initial states.
* :mod:`edar_rl.eval.calvin` — 1000 chains of 5 instructions, 1/5 ... 5/5 and average length
  (the chains themselves: :mod:`edar_rl.eval.calvin_chains`).
"""

from __future__ import annotations

from edar_rl.eval.calvin import aggregate_calvin, calvin_chain_specs, evaluate_calvin
from edar_rl.eval.calvin_chains import get_sequences
from edar_rl.eval.libero import LiberoEnvFactory, aggregate_libero, evaluate_libero, libero_specs
from edar_rl.eval.metaworld import (
    MetaWorldEnvFactory,
    aggregate_metaworld,
    evaluate_metaworld,
    expert_policy_factory,
    metaworld_specs,
)
from edar_rl.eval.runner import DETERMINISTIC_FIELDS, EpisodeFailedError, EpisodeLog, EpisodeSpec, run_episodes

__all__ = [
    "DETERMINISTIC_FIELDS",
    "EpisodeFailedError",
    "EpisodeLog",
    "EpisodeSpec",
    "run_episodes",
    "MetaWorldEnvFactory",
    "aggregate_metaworld",
    "evaluate_metaworld",
    "expert_policy_factory",
    "metaworld_specs",
    "LiberoEnvFactory",
    "aggregate_libero",
    "evaluate_libero",
    "libero_specs",
    "aggregate_calvin",
    "calvin_chain_specs",
    "evaluate_calvin",
    "get_sequences",
]
