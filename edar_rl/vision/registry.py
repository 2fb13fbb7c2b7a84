"""The image encoders by name: :func:`make_image_encoder` and :func:`available_encoders`.

The names a :class:`~edar_rl.context.ContextSpec` stores (``"offline"``, ``"efficientnet_lite0"``,
``"dinov3"``, ``"dinov2"``) mapped to their classes. It sits above the encoders' modules, which
never import it: :mod:`edar_rl.vision.efficientnet` builds on :mod:`edar_rl.vision.encoders`'
:class:`~edar_rl.vision.encoders.ImageEncoder`, and the registry names both.
"""

from __future__ import annotations

from typing import Any

from edar_rl.vision.efficientnet import EfficientNetLite0Encoder
from edar_rl.vision.encoders import DINOv2Encoder, DINOv3Encoder, ImageEncoder, RandomConvEncoder

__all__ = ["make_image_encoder", "available_encoders"]

_ENCODERS = {
    "offline": RandomConvEncoder,
    "efficientnet_lite0": EfficientNetLite0Encoder,
    "dinov3": DINOv3Encoder,
    "dinov2": DINOv2Encoder,
}


def available_encoders() -> list[str]:
    """Names accepted by :func:`make_image_encoder`."""
    return list(_ENCODERS)


def make_image_encoder(name: str = "offline", **kwargs: Any) -> ImageEncoder:
    """Builds a frozen image encoder by name.

    Args:
        name: ``"offline"`` (default, :class:`~edar_rl.vision.encoders.RandomConvEncoder`, not
            pretrained, no weights), ``"efficientnet_lite0"`` (ImageNet-pretrained, offline),
            ``"dinov3"`` or ``"dinov2"``.
        **kwargs: for ``"offline"`` the :class:`~edar_rl.vision.encoders.RandomConvEncoder`
            arguments; for ``"efficientnet_lite0"`` those of
            :class:`~edar_rl.vision.efficientnet.EfficientNetLite0Encoder` (``stage``,
            ``image_size``, ``token_grid``, ``token_norm``, ``weights_path``); for
            ``"dinov3"``/``"dinov2"``: ``pretrained_path`` (hub id or local
            directory, defaults to the family's base model), ``image_size``,
            ``token_grid``, ``revision``; or ``config=`` (a ``transformers`` config)
            with ``seed=`` for a randomly initialised model.

    Returns:
        The encoder, frozen and in eval mode.

    Examples:
        >>> enc = make_image_encoder("offline", image_size=64, token_grid=4)
        >>> enc.num_tokens(2)
        32
    """
    if name not in _ENCODERS:
        raise ValueError(f"unknown image encoder '{name}'; available: {available_encoders()}")
    cls = _ENCODERS[name]
    if name in ("offline", "efficientnet_lite0"):
        return cls(**kwargs)
    config = kwargs.pop("config", None)
    if config is not None:
        if "pretrained_path" in kwargs:
            raise ValueError("make_image_encoder: pass either config= or pretrained_path=, not both")
        return cls.from_config(config, **kwargs)
    return cls.from_pretrained(kwargs.pop("pretrained_path", None), **kwargs)
