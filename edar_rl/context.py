"""Where the environment context ``X_t`` comes from: :class:`ContextSpec`, on both sides of training.

One object, :class:`ContextSpec`, says where the environment context ``X_t``
comes from, and it is used on both sides so that training and acting can never
disagree:

* ``"images"``: the views rendered by the env (``IMAGE_KEY``) through a frozen
  image encoder (:class:`~edar_rl.vision.VisualTokens`); at training time the
  same encoder's tokens come from the dataset's feature cache.
* ``"sim_state"``: the privileged simulator state (Meta-World's 39-d
  observation, CALVIN's 39-d scene state, LIBERO's 50-d privileged observation of
  :mod:`edar_rl.envs.libs.libero_state`), normalised with the dataset statistics and cut
  into one token per entity (:class:`~edar_rl.vision.StateTokens`).

Beside it: :func:`prepare_context` (a dataset batch's context cut as the env cuts it),
:func:`check_context` (a spec refused when the dataset cannot give it) and where the feature
caches of ``"images"`` contexts live (:func:`default_cache_root`, :func:`feature_cache_dir`).
The batches of training are drawn in :mod:`edar_rl.data.training_batches`; the agent that
acts with a spec is :class:`edar_rl.agent.Agent`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from tensordict import TensorDict, TensorDictBase

from edar_rl import keys as K
from edar_rl.envs.cameras import check_views, dataset_benchmark
from edar_rl.errors import UserValueError
from edar_rl.vision import (
    METAWORLD_STATE_SEGMENTS,
    AppendStateSegments,
    StateTokens,
    cache_key,
    make_image_encoder,
    state_segments_for,
)

if TYPE_CHECKING:
    from edar_rl.data.format import DatasetMeta

__all__ = [
    "ContextKind",
    "ContextSpec",
    "prepare_context",
    "check_context",
    "default_cache_root",
    "feature_cache_dir",
]

ContextKind = Literal["sim_state", "images"]


@dataclass
class ContextSpec:
    """Where ``X_t`` comes from; stored in every checkpoint's JSON metadata.

    Args:
        kind: ``"images"`` or ``"sim_state"`` (privileged state).
        camera_names: views rendered for ``"images"``.
        image_size: rendered square size for ``"images"``.
        encoder: image encoder name for :func:`~edar_rl.vision.make_image_encoder`.
        encoder_kwargs: its keyword arguments (e.g. ``pretrained_path``, ``token_grid``).
        segments: ``(start, stop)`` state ranges, one token each, for ``"sim_state"``.
        state_extra: ``(start, stop)`` ranges of the privileged simulator state appended to the
            proprio state the policy reads (normalised with the dataset's simulator-state statistics;
            :class:`~edar_rl.vision.AppendStateSegments`). Default ``()``: none. **A departure from the
            benchmark's observation**, for isolation experiments: ``((36, 39),)`` hands a Meta-World
            image policy the goal position, which its cameras barely show (benchmarks/RESULTS.md).
        goal_marker_size: radius in metres of Meta-World's goal marker in the rendered views (the
            dataset's and the evaluation env's, which must agree); ``0`` (default): the benchmark's
            own 2-cm marker. **A departure from the benchmark** when > 0: it makes the goal visible
            to the cameras (:class:`~edar_rl.envs.MetaWorldWrapper`).
    """

    kind: ContextKind = "sim_state"
    camera_names: tuple[str, ...] = ("corner", "corner2")
    image_size: int = 64
    encoder: str = "offline"
    encoder_kwargs: dict[str, Any] = field(default_factory=dict)
    segments: tuple[tuple[int, int], ...] = METAWORLD_STATE_SEGMENTS
    state_extra: tuple[tuple[int, int], ...] = ()
    goal_marker_size: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("sim_state", "images"):
            raise ValueError(f"context kind must be 'sim_state' or 'images', got {self.kind!r}.")
        self.camera_names = tuple(self.camera_names)
        self.segments = tuple((int(a), int(b)) for a, b in self.segments)
        self.state_extra = tuple((int(a), int(b)) for a, b in self.state_extra)
        if any(a < 0 or b <= a for a, b in self.state_extra):
            raise ValueError(f"state_extra must be (start, stop) ranges with 0 <= start < stop, got {self.state_extra}.")

    @property
    def state_extra_dim(self) -> int:
        """Width :attr:`state_extra` adds to the proprio state."""
        return sum(b - a for a, b in self.state_extra)

    def policy_state_dim(self, state_dim: int) -> int:
        """Width of the state the policy conditions on: the dataset's ``state_dim`` plus :attr:`state_extra`."""
        return int(state_dim) + self.state_extra_dim

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ContextSpec:
        return cls(**values)

    @classmethod
    def from_config(cls, values: Mapping[str, Any], data_dir: str | Path | None = None) -> ContextSpec:
        """A spec from a plain ``context`` mapping (e.g. a recipe config section), unset fields at their defaults.

        ``segments`` given in the mapping (``context=libero_state``) are used as they are; otherwise, with
        ``data_dir``, the state segments of the benchmark that dataset comes from (:meth:`for_dataset`),
        and Meta-World's without it.
        """
        fields = dict(
            kind=values.get("kind", "sim_state"),
            camera_names=tuple(values.get("camera_names", ("corner", "corner2"))),
            image_size=int(values.get("image_size", 64)),
            encoder=values.get("encoder", "offline"),
            encoder_kwargs=dict(values.get("encoder_kwargs") or {}),
            state_extra=tuple(tuple(r) for r in (values.get("state_extra") or ())),
            goal_marker_size=float(values.get("goal_marker_size", 0.0)),
        )
        if values.get("segments") is not None:
            fields["segments"] = tuple(tuple(r) for r in values["segments"])
        return cls.for_dataset(data_dir, **fields) if data_dir is not None else cls(**fields)

    @classmethod
    def for_dataset(cls, data_dir: str | Path, **kwargs: Any) -> ContextSpec:
        """A spec whose state segments fit the benchmark ``data_dir`` comes from (its ``meta.json`` source).

        Meta-World and CALVIN both store a 39-d simulator state, cut into different entities
        (:func:`~edar_rl.vision.state_segments_for`); a LIBERO collection with the privileged
        observation (``collection.sim_state_layout``) is cut by
        :data:`~edar_rl.envs.libs.libero_state.LIBERO_PRIVILEGED_SEGMENTS`; other sources keep the
        default segments.

        Args:
            data_dir: an edar_rl dataset directory.
            **kwargs: the other fields (``kind``, ``camera_names``...); an explicit ``segments`` wins.

        Returns:
            The :class:`ContextSpec`.
        """
        if "segments" not in kwargs:
            meta = json.loads((Path(data_dir) / "meta.json").read_text())
            source = meta.get("source", "unknown")
            if source in ("metaworld", "calvin"):
                kwargs["segments"] = state_segments_for(source)
            elif (meta.get("collection") or {}).get("sim_state_layout") == "privileged":
                from edar_rl.envs.libs.libero_state import LIBERO_PRIVILEGED_SEGMENTS

                kwargs["segments"] = LIBERO_PRIVILEGED_SEGMENTS
        return cls(**kwargs)

    @functools.cached_property
    def image_encoder(self):
        """The frozen encoder (built once per spec); ``None`` for ``"sim_state"``."""
        if self.kind != "images":
            return None
        return make_image_encoder(self.encoder, **self.encoder_kwargs)

    def state_tokens(self, state_key: K.NestedKey = K.SIM_STATE_NORM_KEY) -> StateTokens:
        return StateTokens(self.segments, state_key=state_key, tokens_key=K.VISUAL_TOKENS_KEY)

    @functools.cached_property
    def batch_state_tokens(self) -> StateTokens:
        """The same cut as :meth:`state_tokens`, reading a flat state at ``"s"`` (training batches)."""
        return self.state_tokens(state_key="s")


def prepare_context(batch: TensorDictBase, spec: ContextSpec) -> TensorDictBase:
    """Turn a :class:`~edar_rl.data.ChunkDataset` batch's context into the tokens the env produces.

    For ``"sim_state"`` the dataset returns the normalised state as one token
    ``[B, 1, S]`` for ``X_t`` and ``X_{t+H}``; it is cut into the spec's entity
    tokens exactly as :class:`~edar_rl.vision.StateTokens` does on the env.
    ``"images"`` batches already hold cached encoder tokens. With :attr:`ContextSpec.state_extra`
    the normalised state gets those simulator-state ranges appended, as
    :class:`~edar_rl.vision.AppendStateSegments` does on the env.
    """
    if spec.kind == "sim_state":
        tok = spec.batch_state_tokens
        for key in (K.VISUAL_TOKENS_KEY, K.FUTURE_VISUAL_TOKENS_KEY):
            flat = batch.get(key).squeeze(-2)  # (B, S)
            batch.set(key, tok(TensorDict({"s": flat}, batch_size=flat.shape[:-1])).get(K.VISUAL_TOKENS_KEY))
    if spec.state_extra:  # the transform the agent's env runs, so both sides cut the state alike
        batch = AppendStateSegments(spec.state_extra)(batch)
    return batch


def check_context(spec: ContextSpec, meta: DatasetMeta, *, where: str = "the dataset") -> None:
    """Refuse a context the dataset cannot give: views, image size or simulator state it does not hold.

    The feature cache encodes every stored view, in order, so ``spec.camera_names`` must be the
    dataset's views exactly (they are what the env renders for the trained model), and
    ``spec.image_size`` the stored size (what the env renders at). The views must be cameras of the
    simulator the dataset comes from (:func:`~edar_rl.envs.cameras.check_views`): a view no camera
    renders is refused here, before training, not at the first evaluation episode.

    Args:
        spec: the context the model is trained with.
        meta: the dataset's ``meta.json``.
        where: how the dataset is named in the message (its folder).

    Raises:
        UserValueError: the dataset does not hold what ``spec`` needs.
    """
    if spec.state_extra and max(b for _, b in spec.state_extra) > meta.sim_state_dim:
        raise UserValueError(
            f"context.state_extra={[list(r) for r in spec.state_extra]} reads the simulator state up to index "
            f"{max(b for _, b in spec.state_extra)}, but {where} stores a {meta.sim_state_dim}-d simulator state",
            hint="leave context.state_extra empty, or collect the dataset with its simulator state")
    if spec.kind == "images":
        if not meta.views:
            raise UserValueError(f"context.kind=images but {where} holds no images",
                                 hint="collect it with rendering on (edar-rl collect render=true), or use context=sim_state")
        if list(spec.camera_names) != list(meta.views):
            raise UserValueError(
                f"context.camera_names={list(spec.camera_names)} are not the views of {where} ({list(meta.views)}; "
                "the feature cache encodes every stored view, in order)",
                hint=f"pass context.camera_names=[{','.join(meta.views)}], or leave the option unset to take them "
                "from the dataset",
            )
        drawn = float((meta.collection or {}).get("goal_marker_size", 0.0))
        if spec.goal_marker_size != drawn:
            raise UserValueError(
                f"context.goal_marker_size={spec.goal_marker_size} but {where} was rendered with goal markers of "
                f"{drawn} m (the env would draw other goals than the model was trained on)",
                hint=f"pass context.goal_marker_size={drawn}, or collect the dataset with goal_marker_size="
                f"{spec.goal_marker_size}")
        check_views(dataset_benchmark(meta), meta.views, where=where, mapping=getattr(meta, "view_mapping", None))
        stored = list(meta.image_size or [])
        if len(stored) == 2 and stored[0] == stored[1] and spec.image_size != stored[0]:
            raise UserValueError(
                f"context.image_size={spec.image_size} but {where} stores {stored[0]}-px images (the env would "
                "render at another size than the model was trained on)",
                hint=f"pass context.image_size={stored[0]}, or leave the option unset to take it from the dataset",
            )
    elif meta.sim_state_dim <= 0:
        raise UserValueError(f"context.kind=sim_state but {where} holds no simulator state",
                             hint="use context=images, or collect the dataset with its simulator state")
    elif dataset_benchmark(meta) == "libero":
        from edar_rl.envs.libs.libero_state import LIBERO_PRIVILEGED_SEGMENTS, check_privileged_state

        # a LIBERO state is the privileged observation or nothing a policy can read (the MuJoCo state's layout
        # changes with the scene)
        check_privileged_state(meta.sim_state_dim, where=f"context.kind=sim_state: {where}")
        if tuple(spec.segments) != LIBERO_PRIVILEGED_SEGMENTS:
            raise UserValueError(
                f"the sim_state context cuts {where}'s privileged LIBERO observation into segments "
                f"{[list(r) for r in spec.segments]}, not its entities",
                hint="pass context=libero_state (or context=sim_state, whose segments follow the dataset)")
    else:
        needed = max(b for _, b in spec.segments)
        if needed > meta.sim_state_dim:
            raise UserValueError(
                f"the sim_state context cuts a {needed}-d state into tokens, but {where} stores a "
                f"{meta.sim_state_dim}-d simulator state",
                hint="use context=images, or a ContextSpec(segments=...) that fits the dataset's state",
            )


def default_cache_root() -> Path:
    """Where feature caches go by default: ``$EDAR_CACHE_DIR``, else ``$XDG_CACHE_HOME/edar_rl/features``
    (``~/.cache/edar_rl/features``): outside the dataset, which may be read-only or shared."""
    if os.environ.get("EDAR_CACHE_DIR"):
        return Path(os.environ["EDAR_CACHE_DIR"])
    base = Path(os.environ["XDG_CACHE_HOME"]) if os.environ.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "edar_rl" / "features"


def feature_cache_dir(data_dir: str | Path, spec: ContextSpec, *, root: str | Path | None = None) -> Path:
    """The feature-cache folder of ``data_dir`` under ``spec``'s encoder.

    ``<root>/<dataset name>-<hash>/<cache_key>``: the hash covers the dataset's absolute path and
    its ``meta.json``, so a re-collected dataset never meets the cache of the old one;
    :func:`~edar_rl.vision.cache_key` names the encoder and hashes its identity (weights, sizes,
    pooling) with the image shape, so two encoder settings never share a folder. The cache's own
    manifest still refuses frames that differ.

    Args:
        data_dir: an edar_rl dataset directory.
        spec: an ``"images"`` context.
        root: the root of all caches (default :func:`default_cache_root`).

    Returns:
        The folder (not created).
    """
    data = Path(data_dir).resolve()
    meta = (data / "meta.json").read_bytes()
    digest = hashlib.sha256(str(data).encode() + b"\0" + meta).hexdigest()[:12]
    info = json.loads(meta)
    shape = (len(info.get("views") or []), 3, *(info.get("image_size") or []))
    return Path(root or default_cache_root()) / f"{data.name}-{digest}" / cache_key(spec.image_encoder, shape)
