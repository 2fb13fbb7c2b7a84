"""Fine-tuning a trained agent from its own rollouts.

* :mod:`~edar_rl.finetune.rollouts`: TorchRL ``Collector`` rollouts through the agent's
  env into an on-disk ``TensorDictReplayBuffer`` (save / reload / resume), and the
  success filter of self-imitation;
* :mod:`~edar_rl.finetune.awr`: the RL option, advantage-weighted flow matching in
  latent space with a TorchRL value estimator (:class:`AdvantageWeightedFlowLoss`);
* :mod:`~edar_rl.finetune.mixing`: batches that mix rollouts with the demonstrations;
* :mod:`~edar_rl.finetune.offline`: :func:`finetune_from_rollouts`, self-imitation or AWR on
  collected rollouts mixed with the demonstrations (what ``edar-rl finetune`` runs);
* :mod:`~edar_rl.finetune.latent_sac`: online SAC that steers the frozen flow policy through its
  initial noise or a bounded latent residual (DSRL, issue 17), on TorchRL's ``SACLoss``.
"""

from __future__ import annotations

from edar_rl.finetune.awr import AdvantageWeightedFlowLoss, ConditionValueNet, make_value_operator
from edar_rl.finetune.latent_sac import (
    AgentSteeringEnvFactory,
    EpisodeEvaluator,
    FlowSteeringTransform,
    LatentSACTrainer,
    MetaWorldRawEnvFactory,
    load_sac_actor,
)
from edar_rl.finetune.mixing import (
    DEMO_BATCH_KEY,
    ROLLOUT_BATCH_KEY,
    MixedFinetuneLoss,
    sampling_buffer,
    split_batch_size,
)
from edar_rl.finetune.offline import AWROptions, finetune_from_rollouts
from edar_rl.finetune.rollouts import (
    ROLLOUT_OBSERVATION_KEYS,
    collect_rollouts,
    episode_success,
    load_rollout_buffer,
    make_rollout_buffer,
    rollout_summary,
    save_rollout_buffer,
    successful_transitions,
)

__all__ = [
    "AdvantageWeightedFlowLoss",
    "ConditionValueNet",
    "make_value_operator",
    "DEMO_BATCH_KEY",
    "ROLLOUT_BATCH_KEY",
    "MixedFinetuneLoss",
    "sampling_buffer",
    "split_batch_size",
    "AWROptions",
    "finetune_from_rollouts",
    "ROLLOUT_OBSERVATION_KEYS",
    "collect_rollouts",
    "episode_success",
    "load_rollout_buffer",
    "make_rollout_buffer",
    "rollout_summary",
    "save_rollout_buffer",
    "successful_transitions",
    "AgentSteeringEnvFactory",
    "EpisodeEvaluator",
    "FlowSteeringTransform",
    "LatentSACTrainer",
    "MetaWorldRawEnvFactory",
    "load_sac_actor",
]
