"""Frozen image encoders, context-token transforms and the feature cache.

* :mod:`~edar_rl.vision.encoders`: :class:`ImageEncoder` (uint8 views
  ``[B, M, 3, H, W]`` -> tokens ``[B, M * P, D]``), the offline
  :class:`RandomConvEncoder` (not pretrained, no weights: tests and an explicit
  baseline), :class:`DINOv3Encoder` / :class:`DINOv2Encoder` through ``transformers``.
* :mod:`~edar_rl.vision.efficientnet`: :class:`EfficientNetLite0Encoder`, ImageNet
  EfficientNet-Lite0 features from an installed package (pretrained, offline; the
  default encoder of ``context=images``).
* :mod:`~edar_rl.vision.registry`: :func:`make_image_encoder` / :func:`available_encoders`,
  every encoder above by name.
* :mod:`~edar_rl.vision.transforms`: :class:`VisualTokens` and :class:`StateTokens`,
  TorchRL transforms writing ``VISUAL_TOKENS_KEY``.
* :mod:`~edar_rl.vision.cache`: :func:`build_feature_cache` / :class:`FeatureCache`,
  per-frame tokens of a dataset on disk, and :class:`CachedVisualTokens`.
"""

from __future__ import annotations

from edar_rl.vision.cache import (
    CacheMismatchError,
    CachedVisualTokens,
    FeatureCache,
    build_feature_cache,
    cache_key,
)
from edar_rl.vision.efficientnet import EfficientNetLite0, EfficientNetLite0Encoder
from edar_rl.vision.encoders import (
    DINOV2_DEFAULT_ID,
    DINOV3_DEFAULT_ID,
    DINOEncoder,
    DINOv2Encoder,
    DINOv3Encoder,
    ImageEncoder,
    RandomConvEncoder,
    WeightsNotAvailableError,
)
from edar_rl.vision.registry import available_encoders, make_image_encoder
from edar_rl.vision.transforms import (
    CALVIN_STATE_SEGMENTS,
    METAWORLD_STATE_SEGMENTS,
    AppendStateSegments,
    StateTokens,
    VisualTokens,
    split_state_into_tokens,
    state_segments_for,
)

__all__ = [
    "ImageEncoder",
    "RandomConvEncoder",
    "EfficientNetLite0",
    "EfficientNetLite0Encoder",
    "DINOEncoder",
    "DINOv3Encoder",
    "DINOv2Encoder",
    "DINOV3_DEFAULT_ID",
    "DINOV2_DEFAULT_ID",
    "WeightsNotAvailableError",
    "make_image_encoder",
    "available_encoders",
    "VisualTokens",
    "StateTokens",
    "AppendStateSegments",
    "METAWORLD_STATE_SEGMENTS",
    "CALVIN_STATE_SEGMENTS",
    "state_segments_for",
    "split_state_into_tokens",
    "build_feature_cache",
    "FeatureCache",
    "CacheMismatchError",
    "CachedVisualTokens",
    "cache_key",
]
