"""Downstream policies: the latent flow-matching actor, the baselines sharing its backbone, and the MLP peer."""

from __future__ import annotations

from edar_rl.policies.backbone import FlowBackboneConfig, FlowTransformer
from edar_rl.policies.flow_matching import euler_integrate, interpolate, sample_time, target_velocity
from edar_rl.policies.instruction import (
    HashedInstructionEncoder,
    InstructionEmbedding,
    InstructionEncoder,
    TransformersInstructionEncoder,
    make_instruction_encoder,
    minilm_instruction_encoder,
)
from edar_rl.policies.latent_flow import ActionInterface, FlowPolicyActor, LatentFlowPolicy, default_out_key
from edar_rl.policies.mlp import MLPChunkActor, MLPChunkPolicy

__all__ = [
    "ActionInterface",
    "FlowBackboneConfig",
    "FlowTransformer",
    "FlowPolicyActor",
    "LatentFlowPolicy",
    "default_out_key",
    "MLPChunkPolicy",
    "MLPChunkActor",
    "sample_time",
    "interpolate",
    "target_velocity",
    "euler_integrate",
    "InstructionEncoder",
    "HashedInstructionEncoder",
    "TransformersInstructionEncoder",
    "minilm_instruction_encoder",
    "make_instruction_encoder",
    "InstructionEmbedding",
]
