"""The comparison's peer policy: a plain MLP doing chunked behaviour cloning on the flow policy's inputs.

:class:`MLPChunkPolicy` maps ``[state, flattened context tokens, instruction embedding]`` to a
normalised action chunk ``[H, A]``; it is trained with TorchRL's
:class:`~torchrl.objectives.BCLoss` (MSE, padded chunk steps masked through ``pad_mask``,
see :func:`edar_rl.trainer.train_mlp`) and acts through
:class:`~edar_rl.envs.transforms.RawChunkTransform` like the raw-chunk flow policy
(:class:`edar_rl.agent.MLPAgent`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from edar_rl.checkpoint import load_checkpoint, save_checkpoint
from edar_rl.keys import ACTION_CHUNK_KEY, INSTRUCTION_EMBEDDING_KEY, STATE_KEY, VISUAL_TOKENS_KEY

__all__ = ["MLPChunkPolicy", "MLPChunkActor"]

_KIND = "mlp_chunk_policy"


class MLPChunkPolicy(nn.Module):
    """Plain chunked behaviour cloning: ``[state, flat context, instruction] -> [H, A]`` (normalised).

    Args:
        state_dim: proprio dimension ``S``.
        context_shape: ``(N, D)`` of the context tokens (flattened to ``N * D``).
        instruction_dim: instruction embedding width ``E``.
        chunk_size: ``H``.
        action_dim: ``A``.
        hidden_dim: width of the hidden layers.
        depth: number of hidden layers (GELU after each).

    Shape:
        context ``(*B, N, D)``, state ``(*B, S)``, instruction ``(*B, E)`` -> ``(*B, H, A)``.

    Examples:
        >>> p = MLPChunkPolicy(4, (2, 8), 16, 8, 4)
        >>> p(torch.zeros(3, 2, 8), torch.zeros(3, 4), torch.zeros(3, 16)).shape
        torch.Size([3, 8, 4])
    """

    interface = "raw_chunk"  # what Agent.metadata records: it acts through RawChunkTransform

    def __init__(self, state_dim: int, context_shape: Sequence[int], instruction_dim: int, chunk_size: int,
                 action_dim: int, hidden_dim: int = 256, depth: int = 3) -> None:
        super().__init__()
        self.config = dict(state_dim=int(state_dim), context_shape=[int(c) for c in context_shape],
                           instruction_dim=int(instruction_dim), chunk_size=int(chunk_size),
                           action_dim=int(action_dim), hidden_dim=int(hidden_dim), depth=int(depth))
        n_in = state_dim + math.prod(context_shape) + instruction_dim
        layers: list[nn.Module] = []
        for i in range(depth):
            layers += [nn.Linear(n_in if i == 0 else hidden_dim, hidden_dim), nn.GELU()]
        layers.append(nn.Linear(hidden_dim if depth else n_in, chunk_size * action_dim))
        self.net = nn.Sequential(*layers)  # plain tensors in and out: no TensorDict inside the model
        self.metadata: dict[str, Any] = {}

    def forward(self, context: torch.Tensor, state: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        batch = state.shape[:-1]
        x = torch.cat([state, context.flatten(-2), instruction], dim=-1)  # (*B, S + N*D + E)
        return self.net(x).reshape(*batch, self.config["chunk_size"], self.config["action_dim"])

    def save_pretrained(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Writes ``model.safetensors`` + ``config.json`` (kind ``"mlp_chunk_policy"``); ``metadata`` is merged in."""
        if metadata:
            self.metadata.update(metadata)
        return save_checkpoint(path, self.state_dict(), kind=_KIND, config=self.config, metadata=self.metadata)

    @classmethod
    def from_pretrained(cls, path: str | Path, *, map_location: str | torch.device = "cpu") -> MLPChunkPolicy:
        """Loads a checkpoint written by :meth:`save_pretrained`.

        Raises:
            edar_rl.checkpoint.CheckpointError: missing/damaged files or another kind of checkpoint.
        """
        ckpt = load_checkpoint(path, kind=_KIND, map_location=map_location)
        policy = cls(**ckpt.config)
        ckpt.load_into(policy)
        policy.metadata = dict(ckpt.metadata)
        return policy.to(map_location)


class MLPChunkActor(TensorDictModule):
    """TorchRL actor around :class:`MLPChunkPolicy`: reads the three conditions, writes the chunk.

    Args:
        policy: the MLP.

    Keyword Args:
        context_key: visual tokens. Defaults to :data:`~edar_rl.keys.VISUAL_TOKENS_KEY`.
        state_key: proprio state. Defaults to :data:`~edar_rl.keys.STATE_KEY`.
        instruction_key: instruction embedding. Defaults to :data:`~edar_rl.keys.INSTRUCTION_EMBEDDING_KEY`.
        out_key: where the chunk goes. Defaults to :data:`~edar_rl.keys.ACTION_CHUNK_KEY` (what
            ``RawChunkTransform`` reads and ``BCLoss`` compares with the expert chunk).

    Examples:
        >>> from tensordict import TensorDict
        >>> actor = MLPChunkActor(MLPChunkPolicy(4, (2, 8), 16, 8, 4), state_key=("obs", "s"))
        >>> td = TensorDict({("edar", "visual_tokens"): torch.zeros(3, 2, 8), ("obs", "s"): torch.zeros(3, 4),
        ...                  ("edar", "instruction_embedding"): torch.zeros(3, 16)}, batch_size=[3])
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([3, 8, 4])
    """

    def __init__(
        self,
        policy: MLPChunkPolicy,
        *,
        context_key: NestedKey = VISUAL_TOKENS_KEY,
        state_key: NestedKey = STATE_KEY,
        instruction_key: NestedKey = INSTRUCTION_EMBEDDING_KEY,
        out_key: NestedKey = ACTION_CHUNK_KEY,
    ) -> None:
        super().__init__(policy, in_keys=[context_key, state_key, instruction_key], out_keys=[out_key])
