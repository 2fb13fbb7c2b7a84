"""Deprecated: the old home of the context spec, the training glue and the agent; import from their modules.

=======================================================================  =====================================
names                                                                    module
=======================================================================  =====================================
``Agent``, ``MLPAgent``, ``load_agent_cached``, ``AgentEnvFactory``,     :mod:`edar_rl.agent`
``AgentPolicyFactory``, ``normalization_transform``
``ContextSpec``, ``prepare_context``, ``check_context``,                 :mod:`edar_rl.context`
``default_cache_root``, ``feature_cache_dir``
``make_chunk_dataset``, ``sample_batch``, ``context_shape``,             :mod:`edar_rl.data.training_batches`
``encode_latent_table``, ``TargetBuilder``
``make_instruction_encoder``                                             :mod:`edar_rl.policies.instruction`
=======================================================================  =====================================

Kept for one release, for code written against the README's ``from edar_rl.pipeline import Agent``.
"""

from __future__ import annotations

import warnings

from edar_rl.agent import (
    Agent,
    AgentEnvFactory,
    AgentPolicyFactory,
    MLPAgent,
    load_agent_cached,
    normalization_transform,
)
from edar_rl.context import ContextSpec, check_context, default_cache_root, feature_cache_dir, prepare_context
from edar_rl.data.training_batches import (
    TargetBuilder,
    context_shape,
    encode_latent_table,
    make_chunk_dataset,
    sample_batch,
)
from edar_rl.policies.instruction import make_instruction_encoder

__all__ = [
    "ContextSpec",
    "Agent",
    "AgentEnvFactory",
    "AgentPolicyFactory",
    "MLPAgent",
    "prepare_context",
    "check_context",
    "default_cache_root",
    "feature_cache_dir",
    "make_chunk_dataset",
    "sample_batch",
    "context_shape",
    "TargetBuilder",
    "encode_latent_table",
    "normalization_transform",
    "make_instruction_encoder",
    "load_agent_cached",
]

warnings.warn(
    "edar_rl.pipeline is deprecated and will be removed in the next release: import Agent and its factories "
    "from edar_rl.agent, ContextSpec from edar_rl.context, the training batches (make_chunk_dataset, "
    "sample_batch, context_shape, TargetBuilder) from edar_rl.data.training_batches and "
    "make_instruction_encoder from edar_rl.policies.instruction.",
    DeprecationWarning,
    stacklevel=2,
)
