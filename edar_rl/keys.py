"""Every TensorDict key used by edar_rl, in one place.

Shared names come from :mod:`torchrl.data.vla.schema` so that TorchRL's VLA
transforms, datasets and losses read our data unchanged; EDAR's own entries live
under the ``"edar"`` namespace. Dotted LeRobot names (``observation.images.top``)
are converted to these keys at the dataset boundary only.

The full layout of one step (``*B`` are batch dims, ``M`` views, ``N`` context
tokens, ``H`` chunk length, ``A`` action dim, ``K`` latent tokens)::

    TensorDict(
        observation: TensorDict(
            image: uint8 [*B, M, 3, Hi, Wi]         # IMAGE_KEY, views stacked, channels first
            state: float32 [*B, S]                  # STATE_KEY, proprio (Meta-World: hand xyz + gripper)
            sim_state: float32 [*B, S_sim]          # SIM_STATE_KEY, full simulator obs (Meta-World: 39-d)
        ),
        language_instruction: NonTensorData[str]    # INSTRUCTION_KEY
        action: float32 [*B, A]                     # ACTION_KEY, one raw env action
        vla_action: TensorDict(
            chunk: float32 [*B, H, A]               # ACTION_CHUNK_KEY, raw action chunk
        ),
        action_is_pad: bool [*B, H]                 # ACTION_IS_PAD_KEY, True past the episode end
        success: bool [*B, 1]                       # SUCCESS_KEY
        edar: TensorDict(
            visual_tokens: float32 [*B, N, D]       # X_t: frozen features of the current views
            future_visual_tokens: float32 [*B, N, D]  # X_{t+H}: the stage-1 effect target
            future_image: uint8 [*B, M, 3, Hi, Wi]  # I_{t+H} before encoding
            latent: float32 [*B, K, d_latent]       # Z_t: what the latent policy emits
            action_chunk_pred: float32 [*B, H, A]   # \\hat A_t: decoder's reconstruction
            future_visual_tokens_pred: float32 [*B, N, D]  # \\hat X_{t+H}
            instruction_embedding: float32 [*B, E]  # sentence embedding of the instruction
            executed_chunk: float32 [*B, n_exec, A] # raw actions LatentActionTransform ran
            executed_steps: int64 [*B, 1]           # how many of them ran before a done
            steering_action: float32 [*B, K * d_latent]  # latent-space RL action in [-1, 1] (noise z_0 or residual)
            rl_reward: float32 [*B, 1]              # under "next": the shaped reward the critic fits
        ),
        next: TensorDict(...)                       # TorchRL's TED layout
    )
"""

from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
)

__all__ = [
    "OBSERVATION_KEY",
    "IMAGE_KEY",
    "STATE_KEY",
    "SIM_STATE_KEY",
    "INSTRUCTION_KEY",
    "ACTION_KEY",
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "SUCCESS_KEY",
    "REWARD_KEY",
    "DONE_KEY",
    "TERMINATED_KEY",
    "TRUNCATED_KEY",
    "EDAR_KEY",
    "VISUAL_TOKENS_KEY",
    "FUTURE_VISUAL_TOKENS_KEY",
    "FUTURE_IMAGE_KEY",
    "LATENT_KEY",
    "ACTION_CHUNK_PRED_KEY",
    "FUTURE_VISUAL_TOKENS_PRED_KEY",
    "INSTRUCTION_EMBEDDING_KEY",
    "EXECUTED_CHUNK_KEY",
    "EXECUTED_STEPS_KEY",
    "EPISODE_KEY",
    "TASK_KEY",
    "INSTRUCTION_INDEX_KEY",
    "STEP_KEY",
    "INDEX_KEY",
    "EPISODE_INDEX_KEY",
    "STATE_NORM_KEY",
    "SIM_STATE_NORM_KEY",
    "STEERING_ACTION_KEY",
    "RL_REWARD_KEY",
]

#: Full simulator observation (object poses, goal, ...), the privileged-state context.
SIM_STATE_KEY: NestedKey = (OBSERVATION_KEY, "sim_state")
#: Boolean task success, ``[*B, 1]``.
SUCCESS_KEY: NestedKey = "success"
REWARD_KEY: NestedKey = "reward"
DONE_KEY: NestedKey = "done"
TERMINATED_KEY: NestedKey = "terminated"
TRUNCATED_KEY: NestedKey = "truncated"

#: Namespace of every EDAR-specific entry.
EDAR_KEY: NestedKey = "edar"
#: ``X_t``: context tokens of the current views (or of the privileged state).
VISUAL_TOKENS_KEY: NestedKey = (EDAR_KEY, "visual_tokens")
#: ``X_{t+H}``: the same features after the chunk, the effect target.
FUTURE_VISUAL_TOKENS_KEY: NestedKey = (EDAR_KEY, "future_visual_tokens")
#: ``I_{t+H}``: future views before encoding (datasets without a feature cache).
FUTURE_IMAGE_KEY: NestedKey = (EDAR_KEY, "future_image")
#: ``Z_t``: latent action tokens, ``[*B, K, d_latent]``.
LATENT_KEY: NestedKey = (EDAR_KEY, "latent")
#: ``\\hat A_t``: reconstructed (normalised) action chunk.
ACTION_CHUNK_PRED_KEY: NestedKey = (EDAR_KEY, "action_chunk_pred")
#: ``\\hat X_{t+H}``: predicted future context tokens.
FUTURE_VISUAL_TOKENS_PRED_KEY: NestedKey = (EDAR_KEY, "future_visual_tokens_pred")
#: Sentence embedding of :data:`INSTRUCTION_KEY`.
INSTRUCTION_EMBEDDING_KEY: NestedKey = (EDAR_KEY, "instruction_embedding")
#: Raw actions executed by :class:`~edar_rl.envs.transforms.LatentActionTransform`.
EXECUTED_CHUNK_KEY: NestedKey = (EDAR_KEY, "executed_chunk")
#: Number of those actions that ran before a ``done`` stopped the chunk.
EXECUTED_STEPS_KEY: NestedKey = (EDAR_KEY, "executed_steps")
#: Episode index inside a dataset (int64), used by the slice sampler.
EPISODE_KEY: NestedKey = "episode"
#: Integer task id inside a dataset (int64).
TASK_KEY: NestedKey = "task_id"
#: Index of a training sample's instruction (int64) into its dataset's instruction set (the task
#: instructions, then the episodes' own sentences: CALVIN's paraphrases).
INSTRUCTION_INDEX_KEY: NestedKey = "instruction_id"
#: Step of a frame inside its episode (int64), 0 at the episode's first frame.
STEP_KEY: NestedKey = "step_count"
#: Row of a frame in its dataset storage (int64); TorchRL's replay buffers write it on sample.
INDEX_KEY: NestedKey = "index"
#: Env-side episode index (int64 ``[*B, 1]``): which fixed goal / initial state the env runs.
EPISODE_INDEX_KEY: NestedKey = "episode_index"
#: Proprio state normalised with the dataset statistics: what the policy conditions on.
STATE_NORM_KEY: NestedKey = (EDAR_KEY, "state_normalized")
#: Privileged simulator state normalised with the dataset statistics (the "sim_state" context).
SIM_STATE_NORM_KEY: NestedKey = (EDAR_KEY, "sim_state_normalized")
#: The latent-space RL actor's action, flat ``[K * d_latent]`` in ``[-1, 1]``
#: (:class:`~edar_rl.finetune.latent_sac.FlowSteeringTransform` maps it to ``Z_t``).
STEERING_ACTION_KEY: NestedKey = (EDAR_KEY, "steering_action")
#: The shaped reward latent-space RL fits (under ``"next"``; the task reward stays at ``REWARD_KEY``).
RL_REWARD_KEY: NestedKey = (EDAR_KEY, "rl_reward")
