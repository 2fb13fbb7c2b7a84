"""TensorDict wrappers around :class:`~edar_rl.modules.edar.EDAR`.

Thin plumbing only: every key is a keyword argument (defaults from
:mod:`edar_rl.keys`), missing keys raise an error naming the key and listing
what the TensorDict holds.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from edar_rl import keys as K
from edar_rl.errors import missing_key_error
from edar_rl.modules.edar import EDAR

__all__ = ["EDARModule", "EDAREncoderModule", "EDARDecoderModule", "get_entry"]


def get_entry(td: TensorDictBase, key: NestedKey, owner: str) -> torch.Tensor:
    """``td.get(key)`` that fails with the key name and the keys present."""
    value = td.get(key, default=None)
    if value is None:
        raise missing_key_error(f"{owner} needs the entry {key!r}, which is missing", td)
    return value


def _flat(x: torch.Tensor, event_ndim: int) -> tuple[torch.Tensor, torch.Size]:
    """Merge leading batch dims: ``[*B, *event] -> [prod(B), *event]``, returning ``B`` too."""
    batch = x.shape[: x.ndim - event_ndim]
    return x.reshape(-1, *x.shape[x.ndim - event_ndim :]), batch


class EDARModule(TensorDictModuleBase):
    """Full EDAR pass on a TensorDict: chunk (+ context) -> latent, reconstruction, future prediction.

    Args:
        edar: the model.
        action_chunk_key: normalised chunk ``[*B, H, A]``.
        context_key: current context tokens ``[*B, N, D]``.
        latent_key, action_chunk_pred_key, future_pred_key: outputs.

    Examples:
        >>> from tensordict import TensorDict
        >>> from edar_rl.modules import EDAR, EDARConfig
        >>> edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=8,
        ...                                    context_dim=16, num_context_tokens=4))
        >>> td = TensorDict({("vla_action", "chunk"): torch.zeros(3, 8, 4),
        ...                  ("edar", "visual_tokens"): torch.zeros(3, 4, 16)}, [3])
        >>> EDARModule(edar)(td)["edar", "latent"].shape
        torch.Size([3, 4, 4])
    """

    def __init__(
        self,
        edar: EDAR,
        *,
        action_chunk_key: NestedKey = K.ACTION_CHUNK_KEY,
        context_key: NestedKey = K.VISUAL_TOKENS_KEY,
        latent_key: NestedKey = K.LATENT_KEY,
        action_chunk_pred_key: NestedKey = K.ACTION_CHUNK_PRED_KEY,
        future_pred_key: NestedKey = K.FUTURE_VISUAL_TOKENS_PRED_KEY,
    ) -> None:
        super().__init__()
        self.edar = edar
        self.action_chunk_key, self.context_key = action_chunk_key, context_key
        self.in_keys = [action_chunk_key] + ([context_key] if edar.needs_context else [])
        self.out_keys = [latent_key, action_chunk_pred_key] + ([future_pred_key] if edar.config.predict_future else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk, batch = _flat(get_entry(tensordict, self.action_chunk_key, type(self).__name__), 2)
        context = None
        if self.edar.needs_context:
            context, _ = _flat(get_entry(tensordict, self.context_key, type(self).__name__), 2)
        z, a_hat, x_hat = self.edar(chunk, context)
        outs = [z, a_hat] + ([x_hat] if x_hat is not None else [])
        for key, value in zip(self.out_keys, outs):
            tensordict.set(key, value.reshape(*batch, *value.shape[1:]))
        return tensordict


class EDAREncoderModule(TensorDictModuleBase):
    """``f_θ`` only: normalised chunk (+ context) -> latent ``[*B, K, d]`` (stage-2 targets)."""

    def __init__(
        self,
        edar: EDAR,
        *,
        action_chunk_key: NestedKey = K.ACTION_CHUNK_KEY,
        context_key: NestedKey = K.VISUAL_TOKENS_KEY,
        latent_key: NestedKey = K.LATENT_KEY,
    ) -> None:
        super().__init__()
        self.edar = edar
        self.action_chunk_key, self.context_key, self.latent_key = action_chunk_key, context_key, latent_key
        self.in_keys = [action_chunk_key] + ([context_key] if edar.config.encoder_context else [])
        self.out_keys = [latent_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk, batch = _flat(get_entry(tensordict, self.action_chunk_key, type(self).__name__), 2)
        context = None
        if self.edar.config.encoder_context:
            context, _ = _flat(get_entry(tensordict, self.context_key, type(self).__name__), 2)
        z = self.edar.encode(chunk, context)
        tensordict.set(self.latent_key, z.reshape(*batch, *z.shape[1:]))
        return tensordict


class EDARDecoderModule(TensorDictModuleBase):
    """Action path of ``g_φ``: latent (+ context when the mask needs it) -> normalised chunk ``[*B, H, A]``."""

    def __init__(
        self,
        edar: EDAR,
        *,
        latent_key: NestedKey = K.LATENT_KEY,
        context_key: NestedKey = K.VISUAL_TOKENS_KEY,
        action_chunk_pred_key: NestedKey = K.ACTION_CHUNK_PRED_KEY,
    ) -> None:
        super().__init__()
        self.edar = edar
        self.latent_key, self.context_key, self.out_key = latent_key, context_key, action_chunk_pred_key
        self.in_keys = [latent_key] + ([context_key] if edar.decode_actions_needs_context else [])
        self.out_keys = [action_chunk_pred_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, batch = _flat(get_entry(tensordict, self.latent_key, type(self).__name__), 2)
        context = None
        if self.edar.decode_actions_needs_context:
            context, _ = _flat(get_entry(tensordict, self.context_key, type(self).__name__), 2)
        chunk = self.edar.decode_actions(z, context)
        tensordict.set(self.out_key, chunk.reshape(*batch, *chunk.shape[1:]))
        return tensordict
