"""TorchRL transforms that turn observations into EDAR's context tokens.

* :class:`VisualTokens` encodes the current views (``IMAGE_KEY``, uint8
  ``[*B, M, 3, H, W]``) with a frozen :class:`~edar_rl.vision.encoders.ImageEncoder`
  into ``VISUAL_TOKENS_KEY`` (float32 ``[*B, M * P, D]``).
* :class:`StateTokens` splits a flat privileged state (``SIM_STATE_KEY``, e.g.
  Meta-World's 39-d observation) into segment tokens ``[*B, N, D]``: the
  "privileged-state" environment context.
* :class:`AppendStateSegments` appends ranges of the privileged state to the proprio state (an
  isolation option that departs from the benchmark's observation, e.g. the goal position).

They work in an env (``env = env.append_transform(...)``, after the transform that
renders pixels), inside ``SerialEnv``/``ParallelEnv`` and on replay-buffer
samples (``ReplayBuffer(transform=...)``), where they also encode the ``"next"``
entry of a transition when it is present.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from edar_rl.devices import DeviceLike, resolve_device
from edar_rl.errors import missing_key_error
from edar_rl.keys import IMAGE_KEY, SIM_STATE_KEY, SIM_STATE_NORM_KEY, STATE_NORM_KEY, VISUAL_TOKENS_KEY
from edar_rl.vision.encoders import ImageEncoder, check_images

__all__ = [
    "METAWORLD_STATE_SEGMENTS",
    "CALVIN_STATE_SEGMENTS",
    "state_segments_for",
    "VisualTokens",
    "StateTokens",
    "split_state_into_tokens",
    "AppendStateSegments",
]

logger = logging.getLogger(__name__)

#: Meta-World v3's 39-d observation split into entities: hand xyz + gripper
#: (0:4), object 1 position + quaternion (4:11), object 2 position + quaternion
#: (11:18), the previous frame's copy of those 18 values (18:36), goal (36:39).
METAWORLD_STATE_SEGMENTS: tuple[tuple[int, int], ...] = ((0, 4), (4, 11), (11, 18), (18, 36), (36, 39))

#: CALVIN's 39-d ``robot_obs ++ scene_obs`` split into entities: end effector (tcp position,
#: euler angles, gripper width; 0:7), arm (7 joints, last gripper action; 7:15), the articulated
#: scene (sliding door, drawer, button, switch, lightbulb, green light; 15:21), and the red, blue
#: and pink blocks' poses (position + euler; 21:27, 27:33, 33:39).
CALVIN_STATE_SEGMENTS: tuple[tuple[int, int], ...] = ((0, 7), (7, 15), (15, 21), (21, 27), (27, 33), (33, 39))

_SEGMENTS_BY_SOURCE = {"metaworld": METAWORLD_STATE_SEGMENTS, "calvin": CALVIN_STATE_SEGMENTS}


def state_segments_for(source: str) -> tuple[tuple[int, int], ...]:
    """The entity segments of a benchmark's simulator state, by dataset ``source`` (``meta.json``).

    Args:
        source: ``"metaworld"`` or ``"calvin"`` (what their collectors / converters write).

    Returns:
        :data:`METAWORLD_STATE_SEGMENTS` or :data:`CALVIN_STATE_SEGMENTS`.

    Raises:
        ValueError: no entity layout is known for ``source`` (LIBERO's simulator state is the
            task's flattened MuJoCo state, whose size and layout differ per task).
    """
    if source not in _SEGMENTS_BY_SOURCE:
        raise ValueError(
            f"No entity layout of the simulator state is known for {source!r} data (known: "
            f"{sorted(_SEGMENTS_BY_SOURCE)}): pass segments=((start, stop), ...) yourself, or use the images context."
        )
    return _SEGMENTS_BY_SOURCE[source]


def _next_key(key: NestedKey) -> tuple:
    key = unravel_key(key)
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


class _ContextTokens(Transform):
    """Shared plumbing of :class:`VisualTokens` and :class:`StateTokens`.

    Reads one source entry, writes tokens, optionally drops the source, in an env
    (``_call``/``_reset``) and on plain TensorDicts (``forward``, which also
    tokenises the ``"next"`` entry of a transition). Subclasses provide
    :meth:`_apply_transform` (source tensor -> tokens) and :meth:`_token_spec`
    (source spec -> tokens spec, validating it).
    """

    _source_name = "source"  # "image" / "state": used in error messages
    _missing_hint = ""

    def __init__(self, source_key: NestedKey, tokens_key: NestedKey, keep_source: bool) -> None:
        super().__init__(in_keys=[source_key], out_keys=[tokens_key])
        self._source_key = unravel_key(source_key)
        self.tokens_key = unravel_key(tokens_key)
        self._keep_source = keep_source

    def _token_spec(self, source_spec: TensorSpec) -> TensorSpec:
        raise NotImplementedError

    def _tokenize(self, tensordict: TensorDictBase, source_key: NestedKey, tokens_key: NestedKey) -> None:
        source = tensordict.get(source_key, None)
        if source is None:
            raise missing_key_error(
                f"{type(self).__name__}: key {source_key!r} not found", tensordict, hint=self._missing_hint
            )
        tensordict.set(tokens_key, self._apply_transform(source))
        if not self._keep_source:
            tensordict.exclude(source_key, inplace=True)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._tokenize(next_tensordict, self._source_key, self.tokens_key)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Tokenises a tensordict outside an env (and its ``"next"`` entry if present)."""
        self._tokenize(tensordict, self._source_key, self.tokens_key)
        next_source_key = _next_key(self._source_key)
        if next_source_key in tensordict.keys(True, True):
            self._tokenize(tensordict, next_source_key, _next_key(self.tokens_key))
        return tensordict

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite) or self._source_key not in observation_spec.keys(
            True, True
        ):
            raise missing_key_error(
                f"{type(self).__name__}: the observation spec has no {self._source_name} entry {self._source_key!r}",
                observation_spec if isinstance(observation_spec, Composite) else [],
                hint=self._missing_hint,
            )
        observation_spec[self.tokens_key] = self._token_spec(observation_spec[self._source_key])
        if not self._keep_source:
            del observation_spec[self._source_key]
        return observation_spec


class VisualTokens(_ContextTokens):
    """Encodes the current views of an observation into frozen visual tokens.

    Reads uint8 images ``[*B, M, 3, H, W]`` at ``image_key`` and writes float32
    tokens ``[*B, M * P, D]`` at ``tokens_key`` (``P`` and ``D`` come from the
    encoder: :meth:`~edar_rl.vision.encoders.ImageEncoder.num_tokens`,
    :attr:`~edar_rl.vision.encoders.ImageEncoder.embed_dim`). The encoder is frozen
    and runs under ``torch.no_grad``. The observation spec gains an ``Unbounded``
    float32 spec for the tokens (and loses the image spec with
    ``keep_images=False``).

    On replay-buffer samples (:meth:`forward`) the ``("next", *image_key)`` entry
    is encoded too when present. For a dataset's future frames, compose a second
    instance with ``image_key=FUTURE_IMAGE_KEY, tokens_key=FUTURE_VISUAL_TOKENS_KEY``
    sharing the same encoder (or, better for training, read a
    :class:`~edar_rl.vision.cache.FeatureCache`).

    Args:
        encoder: the frozen image encoder.

    Keyword Args:
        image_key: where the images are (default :data:`~edar_rl.keys.IMAGE_KEY`).
        tokens_key: where the tokens go (default :data:`~edar_rl.keys.VISUAL_TOKENS_KEY`).
        keep_images: keep the raw images in the output (default ``True``); ``False``
            deletes them, which saves replay-buffer memory.
        encode_batch_size: encode at most this many observations at a time (bounds memory
            on large replay-buffer samples); ``None`` encodes all at once.
        device: moves the encoder there (:func:`~edar_rl.devices.resolve_device`); ``None`` (default)
            encodes wherever it is. Images go to the encoder's device, tokens come back to the images'.

    Examples:
        >>> from tensordict import TensorDict
        >>> from edar_rl.vision import make_image_encoder
        >>> t = VisualTokens(make_image_encoder("offline", token_grid=2))
        >>> td = TensorDict({"observation": {"image": torch.zeros(4, 2, 3, 64, 64, dtype=torch.uint8)}}, [4])
        >>> t(td)["edar", "visual_tokens"].shape
        torch.Size([4, 8, 128])
    """

    def __init__(
        self,
        encoder: ImageEncoder,
        *,
        image_key: NestedKey = IMAGE_KEY,
        tokens_key: NestedKey = VISUAL_TOKENS_KEY,
        keep_images: bool = True,
        encode_batch_size: int | None = None,
        device: DeviceLike = None,
    ) -> None:
        if not isinstance(encoder, ImageEncoder):
            raise TypeError(
                f"VisualTokens expects an ImageEncoder (see edar_rl.vision.make_image_encoder), "
                f"got {type(encoder).__name__}"
            )
        if encode_batch_size is not None and encode_batch_size < 1:
            raise ValueError(f"VisualTokens: encode_batch_size must be >= 1 or None, got {encode_batch_size}")
        super().__init__(image_key, tokens_key, keep_images)
        self.encoder = encoder if device is None else encoder.to(resolve_device(device))
        self.encode_batch_size = encode_batch_size

    _source_name = "image"
    _missing_hint = (
        "Pass image_key= where your images are, or place the transform that renders pixels before VisualTokens."
    )

    @property
    def image_key(self) -> NestedKey:
        return self._source_key

    @property
    def keep_images(self) -> bool:
        return self._keep_source

    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        check_images(images, min_dims=4, name=f"VisualTokens[{self.image_key!r}]")
        lead = images.shape[:-4]
        flat = images.reshape(-1, *images.shape[-4:])  # (B, M, 3, H, W)
        num_tokens = self.encoder.num_tokens(images.shape[-4])
        if flat.shape[0] == 0:
            return torch.zeros(*lead, num_tokens, self.encoder.embed_dim, device=images.device)
        step = flat.shape[0] if self.encode_batch_size is None else self.encode_batch_size
        tokens = torch.cat([self.encoder(flat[i : i + step]) for i in range(0, flat.shape[0], step)])
        return tokens.reshape(*lead, num_tokens, self.encoder.embed_dim).to(images.device)

    def _token_spec(self, image_spec: TensorSpec) -> TensorSpec:
        shape = image_spec.shape
        if len(shape) < 4 or shape[-3] != 3 or image_spec.dtype != torch.uint8:
            raise ValueError(
                f"VisualTokens: the spec at {self.image_key!r} must be uint8 "
                f"[*B, M, 3, H, W] (channels first), got {image_spec.dtype} {tuple(shape)}."
            )
        return Unbounded(
            shape=(*shape[:-4], self.encoder.num_tokens(shape[-4]), self.encoder.embed_dim),
            dtype=torch.float32,
            device=image_spec.device,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(encoder={self.encoder.name}, image_key={self.image_key}, "
            f"tokens_key={self.tokens_key}, keep_images={self.keep_images})"
        )


def split_state_into_tokens(
    state: torch.Tensor, index: torch.Tensor, segment_ids: bool = False
) -> torch.Tensor:
    """Gathers state segments into zero-padded tokens.

    Args:
        state: ``(*B, S)`` flat state.
        index: ``(N, W)`` int64 indices into ``state``; the value ``S`` (one past
            the end) marks padding.
        segment_ids: append a one-hot of the segment index (``N`` extra dims).

    Returns:
        ``(*B, N, W)`` float32 tokens (``(*B, N, W + N)`` with ``segment_ids``).
    """
    state = state.to(torch.float32)
    padded = torch.cat([state, state.new_zeros(*state.shape[:-1], 1)], dim=-1)  # (*B, S + 1)
    tokens = padded[..., index]  # (*B, N, W)
    if segment_ids:
        eye = torch.eye(index.shape[0], dtype=tokens.dtype, device=tokens.device)
        tokens = torch.cat([tokens, eye.expand(*tokens.shape[:-1], index.shape[0])], dim=-1)
    return tokens


class StateTokens(_ContextTokens):
    """Turns a flat privileged state into context tokens, one per state segment.

    The state ``[*B, S]`` at ``state_key`` is cut into the ``segments`` index
    ranges ``(start, stop)``; each segment becomes one token, zero-padded to the
    widest segment, giving float32 ``[*B, N, W]`` at ``tokens_key`` (``N =
    len(segments)``, ``W = max(stop - start)``). This is the "privileged-state"
    environment context: the same place in the layout as visual tokens, so EDAR
    and the policy read it unchanged.

    Args:
        segments: ``(start, stop)`` ranges (default
            :data:`METAWORLD_STATE_SEGMENTS`: 5 tokens of width 18 for Meta-World's
            39-d observation).

    Keyword Args:
        state_key: where the flat state is (default :data:`~edar_rl.keys.SIM_STATE_KEY`).
        tokens_key: where the tokens go (default :data:`~edar_rl.keys.VISUAL_TOKENS_KEY`).
        keep_state: keep the flat state in the output (default ``True``).
        segment_ids: append a one-hot segment id to every token, so tokens stay
            distinguishable for a model without positional embeddings (default ``False``).

    Examples:
        >>> from tensordict import TensorDict
        >>> t = StateTokens()
        >>> td = TensorDict({"observation": {"sim_state": torch.randn(3, 39)}}, [3])
        >>> t(td)["edar", "visual_tokens"].shape
        torch.Size([3, 5, 18])
    """

    def __init__(
        self,
        segments: Sequence[tuple[int, int]] = METAWORLD_STATE_SEGMENTS,
        *,
        state_key: NestedKey = SIM_STATE_KEY,
        tokens_key: NestedKey = VISUAL_TOKENS_KEY,
        keep_state: bool = True,
        segment_ids: bool = False,
    ) -> None:
        segments = [(int(a), int(b)) for a, b in segments]
        if not segments or any(a < 0 or b <= a for a, b in segments):
            raise ValueError(
                f"StateTokens: segments must be non-empty (start, stop) ranges with "
                f"0 <= start < stop, got {segments}"
            )
        super().__init__(state_key, tokens_key, keep_state)
        self.segments = segments
        self.segment_ids = segment_ids
        self.state_dim = max(b for _, b in segments)
        width = max(b - a for a, b in segments)
        index = torch.full((len(segments), width), -1, dtype=torch.long)
        for i, (a, b) in enumerate(segments):
            index[i, : b - a] = torch.arange(a, b)
        self.register_buffer("_index", index, persistent=False)

    _source_name = "state"
    _missing_hint = "Pass state_key= where the flat state is."

    @property
    def state_key(self) -> NestedKey:
        return self._source_key

    @property
    def keep_state(self) -> bool:
        return self._keep_source

    @property
    def num_tokens(self) -> int:
        """``N``: one token per segment."""
        return len(self.segments)

    @property
    def token_dim(self) -> int:
        """``W``: the widest segment (plus ``N`` with ``segment_ids``)."""
        return self._index.shape[1] + (self.num_tokens if self.segment_ids else 0)

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        if state.ndim < 1 or state.shape[-1] < self.state_dim:
            raise ValueError(
                f"StateTokens: the state at {self.state_key!r} must be [*B, S] with "
                f"S >= {self.state_dim} (the largest segment stop), got shape {tuple(state.shape)}."
            )
        index = self._index.to(state.device)
        # padding (-1) points at the zero column appended after the state
        index = torch.where(index < 0, torch.full_like(index, state.shape[-1]), index)
        return split_state_into_tokens(state, index, self.segment_ids)

    def _token_spec(self, state_spec: TensorSpec) -> TensorSpec:
        if state_spec.shape[-1] < self.state_dim:
            raise ValueError(
                f"StateTokens: the state spec at {self.state_key!r} has {state_spec.shape[-1]} "
                f"dims, fewer than the largest segment stop {self.state_dim}."
            )
        return Unbounded(
            shape=(*state_spec.shape[:-1], self.num_tokens, self.token_dim),
            dtype=torch.float32,
            device=state_spec.device,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(segments={self.segments}, state_key={self.state_key}, "
            f"tokens_key={self.tokens_key})"
        )


class AppendStateSegments(Transform):
    """Appends ranges of the (normalised) privileged state to the proprio state the policy reads.

    ``state_key`` ``[*B, S]`` becomes ``[*B, S + sum(stop - start)]``: the state followed by
    ``sim_state[..., start:stop]`` for every segment, in order. This hands the policy privileged
    information the benchmark's observation does not carry, e.g. Meta-World's goal position
    (``segments=((36, 39),)``) to an image policy: the goal-isolation row of the comparison
    (:attr:`~edar_rl.context.ContextSpec.state_extra`), a departure from the benchmark.

    Args:
        segments: ``(start, stop)`` ranges of the flat state at ``sim_state_key``.

    Keyword Args:
        state_key: the state to extend, in place (default :data:`~edar_rl.keys.STATE_NORM_KEY`).
        sim_state_key: the flat privileged state (default :data:`~edar_rl.keys.SIM_STATE_NORM_KEY`).

    Examples:
        >>> from tensordict import TensorDict
        >>> t = AppendStateSegments([(36, 39)])
        >>> td = TensorDict({"observation": {"state_norm": torch.zeros(2, 4), "sim_state_norm": torch.ones(2, 39)}}, [2])
        >>> t(td)["observation", "state_norm"].shape
        torch.Size([2, 7])
    """

    def __init__(self, segments: Sequence[tuple[int, int]], *, state_key: NestedKey = STATE_NORM_KEY,
                 sim_state_key: NestedKey = SIM_STATE_NORM_KEY) -> None:
        segments = [(int(a), int(b)) for a, b in segments]
        if not segments or any(a < 0 or b <= a for a, b in segments):
            raise ValueError(f"AppendStateSegments: segments must be non-empty (start, stop) ranges with "
                             f"0 <= start < stop, got {segments}")
        super().__init__(in_keys=[state_key, sim_state_key], out_keys=[state_key])
        self.segments = segments
        self.extra_dim = sum(b - a for a, b in segments)

    @property
    def state_key(self) -> NestedKey:
        return self.in_keys[0]

    @property
    def sim_state_key(self) -> NestedKey:
        return self.in_keys[1]

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in (self.state_key, self.sim_state_key):
            if key not in next_tensordict.keys(include_nested=True):
                raise missing_key_error(
                    f"AppendStateSegments needs {key!r}", next_tensordict,
                    hint="place it after the ObservationNorm transforms that write the state and the simulator state",
                )
        sim = next_tensordict.get(self.sim_state_key)
        parts = [next_tensordict.get(self.state_key), *(sim[..., a:b] for a, b in self.segments)]
        return next_tensordict.set(self.state_key, torch.cat(parts, dim=-1))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Outside an env (replay-buffer samples): the entry itself and its ``"next"`` when that holds the state."""
        nxt = tensordict.get("next", None)
        if isinstance(nxt, TensorDictBase) and self.state_key in nxt.keys(include_nested=True):
            self._call(nxt)
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.state_key]
        observation_spec[self.state_key] = Unbounded(
            shape=(*spec.shape[:-1], spec.shape[-1] + self.extra_dim), dtype=spec.dtype, device=spec.device)
        return observation_spec
