"""Feature cache: encode a dataset's frames once, train stage 1 from the tokens.

Encoding images is by far the most expensive part of stage-1 training on CPU (a
ViT-S/16 encodes ~14 images/s here), and every frame is needed twice: as the
current context ``X_t`` and as some earlier frame's effect target ``X_{t+H}``.
:func:`build_feature_cache` therefore encodes every frame of a dataset exactly
once and writes per-frame tokens ``[T, N, D]``, aligned with the frame index, to a
memory-mapped TensorDict on disk. Training then looks tokens up by index
(:meth:`FeatureCache.lookup`, :meth:`FeatureCache.future_index`, or the
replay-buffer transform :class:`CachedVisualTokens`) and never touches an image.

**Coupling with the dataset (kept small on purpose).** The source is anything
that holds frames as a TensorDict with batch size ``[T]``: an edar_rl dataset
(:class:`edar_rl.data.format.EdarDataset` or its directory, whose ``frames/`` is
read), a memmap TensorDict (or its directory), a TorchRL
``TensorStorage``/``LazyMemmapStorage`` (or the directory its ``dumps`` wrote), or
a ``ReplayBuffer``. The resulting :attr:`FeatureCache.tokens` (``[T, N, D]``) or
:attr:`FeatureCache.data` (holding ``VISUAL_TOKENS_KEY``) is what
``edar_rl.data.chunks.ChunkDataset(..., context="tokens", token_cache=...)`` takes. It must have uint8 images
``[T, M, 3, H, W]`` at ``image_key``; if it also has the int64 episode index at
``EPISODE_KEY`` ``[T]``, the cache keeps a copy so that ``t + H`` can be clamped
to the end of ``t``'s episode. Row ``i`` of the cache is frame ``i`` of the
source.

**On-disk layout** of ``out_dir``::

    out_dir/
        manifest.json     # format, encoder identity, image shape, frame count,
                          # source fingerprint + hash, progress (frames_done)
        tokens/           # memmap TensorDict, batch [T]:
                          #   tokens_key: float32 [T, N, D]
                          #   EPISODE_KEY: int64 [T]   (when the source has it)

The manifest is the key: reopening a cache with a different encoder (name,
weights hash, resolution, pooling, embedding size), another image shape or
another source raises :class:`CacheMismatchError`. Building is resumable: frames
are encoded in blocks and the manifest records progress after each block
(written to a temporary file, then ``os.replace``-d, so it is never half
written); calling :func:`build_feature_cache` again with the same arguments
continues where it stopped.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.envs.transforms import Transform
from tqdm.auto import tqdm

from edar_rl.errors import UserValueError, missing_key_error
from edar_rl.keys import (
    EPISODE_KEY,
    FUTURE_VISUAL_TOKENS_KEY,
    IMAGE_KEY,
    INDEX_KEY,
    VISUAL_TOKENS_KEY,
)
from edar_rl.vision.encoders import ImageEncoder, check_images

__all__ = [
    "CACHE_FORMAT_VERSION",
    "CacheMismatchError",
    "FeatureCache",
    "build_feature_cache",
    "cache_key",
    "CachedVisualTokens",
]

logger = logging.getLogger(__name__)

CACHE_FORMAT_VERSION = 1
_MANIFEST = "manifest.json"
_TOKENS_DIR = "tokens"
_FINGERPRINT_FRAMES = 16


class CacheMismatchError(UserValueError):
    """A feature cache does not match the encoder, images or source it is used with (a ``ValueError``)."""


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value))


def _key_str(key: NestedKey) -> list[str] | str:
    key = unravel_key(key)
    return list(key) if isinstance(key, tuple) else key


def cache_key(encoder: ImageEncoder, image_shape: tuple[int, ...] | torch.Size) -> str:
    """A short hash of an encoder identity and an image shape ``(M, 3, H, W)``.

    Handy to name cache directories (``root / cache_key(enc, shape)``) so that
    caches of different encoders or resolutions never share a directory.
    """
    payload = json.dumps(
        {"encoder": _match_identity(encoder.identity), "image_shape": list(image_shape)}, sort_keys=True
    )
    return f"{encoder.name}-{hashlib.sha256(payload.encode()).hexdigest()[:16]}"


def _check_file_sizes(path: Path, manifest: dict[str, Any]) -> None:
    """Refuses token / episode memory maps whose size is not the manifest's (a truncated copy, a full disk).

    Must run before ``TensorDict.load_memmap``: loading maps a short file by growing it with
    zeros, so a cut-off cache would hand out zero tokens silently.
    """
    key = manifest["tokens_key"]
    n = int(manifest["num_frames"])
    expected = {
        path / _TOKENS_DIR / (Path(*key) if isinstance(key, list) else Path(key)).with_suffix(".memmap"):
            n * int(manifest["num_tokens"]) * int(manifest["embed_dim"]) * 4,  # float32
        path / _TOKENS_DIR / f"{EPISODE_KEY}.memmap": n * 8,  # int64, present when the source had episodes
    }
    for filename, size in expected.items():
        if filename.exists() and filename.stat().st_size != size:
            raise CacheMismatchError(
                f"feature cache '{path}': {filename.name} holds {filename.stat().st_size} bytes, the manifest "
                f"needs {size} ({n} frames): a truncated or partly copied cache. Rebuild it with "
                "build_feature_cache(source, encoder, out_dir, overwrite=True)."
            )


def _write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Atomically replaces ``path/manifest.json`` (write a temp file, then rename)."""
    tmp = path / f".{_MANIFEST}.{os.getpid()}.tmp"  # per process: a second writer never renames ours away
    with open(tmp, "w") as file:
        json.dump(manifest, file, indent=2, sort_keys=True)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path / _MANIFEST)


def _read_manifest(path: Path) -> dict[str, Any]:
    manifest_file = path / _MANIFEST
    if not manifest_file.is_file():
        raise FileNotFoundError(
            f"no feature cache at '{path}' ({_MANIFEST} missing). Build one with "
            "edar_rl.vision.build_feature_cache(source, encoder, out_dir)."
        )
    return json.loads(manifest_file.read_text())


class _FrameSource:
    """Uniform block access to the frames of a dataset (TensorDict, storage, buffer, dir)."""

    def __init__(self, source: Any, image_key: NestedKey) -> None:
        self.description = type(source).__name__
        length: int | None = None
        if isinstance(source, (str, os.PathLike)):
            path = Path(source)
            self.description = str(path)
            if (path / "frames" / "meta.json").is_file():  # an edar_rl dataset directory
                path = path / "frames"
            if not (path / "meta.json").is_file():
                raise FileNotFoundError(
                    f"'{path}' is not a memory-mapped TensorDict directory (no meta.json). "
                    "Pass a TensorDict, a TorchRL storage/replay buffer, or the directory "
                    "TensorDict.memmap / storage.dumps wrote."
                )
            metadata = path / "storage_metadata.json"
            if metadata.is_file():  # a TorchRL storage dump: only the first `len` rows are filled
                length = int(json.loads(metadata.read_text())["len"])
            source = TensorDict.load_memmap(path)
        if not isinstance(source, TensorDictBase) and isinstance(getattr(source, "frames", None), TensorDictBase):
            # edar_rl.data.EdarDataset (or anything exposing its frames the same way)
            self.description = f"{type(source).__name__}({getattr(source, 'path', '')})"
            source = source.frames
        if isinstance(source, ReplayBuffer):
            source = source.storage
        if isinstance(source, TensorStorage):
            if len(source) == 0:
                raise ValueError("build_feature_cache: the storage is empty")
            # a slice of a tensor storage is a view (memory-mapped rows stay on disk)
            source = source.get(slice(0, len(source)))
        if not isinstance(source, TensorDictBase):
            raise TypeError(
                "build_feature_cache: source must be a TensorDict, a TorchRL TensorStorage / "
                f"ReplayBuffer, or a memmap directory; got {type(source).__name__}"
            )
        if source.batch_dims != 1:
            raise ValueError(
                f"build_feature_cache: expected frames with batch size [T], got "
                f"{tuple(source.batch_size)}; flatten episodes first (td.reshape(-1))."
            )
        if image_key not in source.keys(True, True):
            raise missing_key_error(
                f"build_feature_cache: image key {image_key!r} not found in the source", source, hint="Pass image_key=."
            )
        self.td = source
        self.image_key = image_key
        self.num_frames = int(source.shape[0] if length is None else length)
        first = source.get(image_key)[:1]
        check_images(first, min_dims=4, name=f"source[{image_key!r}]")
        self.image_shape = tuple(first.shape[1:])
        self.episodes: torch.Tensor | None = None
        if EPISODE_KEY in source.keys(True, True):
            self.episodes = source.get(EPISODE_KEY)[: self.num_frames].reshape(-1).to(torch.int64)

    def images(self, start: int, stop: int) -> torch.Tensor:
        return self.td.get(self.image_key)[start:stop]

    def fingerprint(self) -> str:
        """A cheap fingerprint: shape, dtype, a few evenly spaced frames and the episodes."""
        digest = hashlib.sha256()
        digest.update(f"{self.num_frames}|{self.image_shape}|uint8|".encode())
        count = min(self.num_frames, _FINGERPRINT_FRAMES)
        index = torch.linspace(0, self.num_frames - 1, count).round().long().unique()
        images = self.td.get(self.image_key)
        for i in index.tolist():
            digest.update(images[i].contiguous().numpy().tobytes())
        if self.episodes is not None:
            digest.update(self.episodes.contiguous().numpy().tobytes())
        return digest.hexdigest()


#: identity fields that describe but do not define an encoder: the same weights loaded from
#: a hub id or from a local copy (anywhere on disk) give the same tokens, and the weights'
#: SHA-256 (``weights_sha256``) is what tells them apart.
_DESCRIPTIVE_FIELDS = frozenset({"weights"})


def _match_identity(identity: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in identity.items() if k not in _DESCRIPTIVE_FIELDS}


def _identity_diff(expected: dict[str, Any], given: dict[str, Any]) -> str:
    if isinstance(expected.get("encoder"), dict) and isinstance(given.get("encoder"), dict):
        inner = _identity_diff(_match_identity(expected["encoder"]), _match_identity(given["encoder"]))
        expected = {k: v for k, v in expected.items() if k != "encoder"}
        given = {k: v for k, v in given.items() if k != "encoder"}
        outer = _identity_diff(expected, given)
        return "; ".join(d for d in (inner, outer) if d)
    fields = sorted(set(expected) | set(given))
    diffs = [
        f"{f}: cache={expected.get(f)!r}, given={given.get(f)!r}"
        for f in fields
        if expected.get(f) != given.get(f)
    ]
    return "; ".join(diffs)


class FeatureCache:
    """Per-frame tokens of a dataset, memory-mapped from disk.

    Open with :meth:`open` or get one from :func:`build_feature_cache`. Row ``i``
    holds the tokens of the source's frame ``i``.

    Args:
        path: the cache directory.
        manifest: its parsed manifest.
        data: the memmap TensorDict ``[T]`` of tokens (and episodes).

    Examples:
        >>> cache = FeatureCache.open("caches/mw-offline", encoder=enc)
        >>> x_t = cache.lookup(idx)                          # [B, N, D]
        >>> x_future = cache.lookup(cache.future_index(idx, horizon=16))
    """

    def __init__(self, path: Path, manifest: dict[str, Any], data: TensorDictBase) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self.data = data
        self.tokens_key = unravel_key(
            tuple(manifest["tokens_key"]) if isinstance(manifest["tokens_key"], list) else manifest["tokens_key"]
        )
        self._episode_last: torch.Tensor | None = None
        self._tokens: torch.Tensor | None = None

    # -- opening ---------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        *,
        encoder: ImageEncoder | None = None,
        image_shape: tuple[int, ...] | None = None,
        source: Any = None,
        image_key: NestedKey = IMAGE_KEY,
        allow_incomplete: bool = False,
    ) -> FeatureCache:
        """Opens a cache, checking it matches what it will be used with.

        Args:
            path: the cache directory.
            encoder: if given, its identity must equal the cache's.
            image_shape: if given, ``(M, 3, H, W)`` must equal the cached image shape.
            source: if given, the dataset the cache must have been built from
                (checked by fingerprint).
            image_key: image key of ``source``.
            allow_incomplete: open a cache whose build was interrupted.

        Raises:
            CacheMismatchError: on any mismatch, naming the differing fields.
            FileNotFoundError: if ``path`` holds no cache.
        """
        path = Path(path)
        manifest = _read_manifest(path)
        if manifest.get("format_version") != CACHE_FORMAT_VERSION:
            raise CacheMismatchError(
                f"feature cache '{path}' has format version {manifest.get('format_version')}, "
                f"this edar_rl reads version {CACHE_FORMAT_VERSION}: rebuild it."
            )
        _check_file_sizes(path, manifest)
        cache = cls(path, manifest, TensorDict.load_memmap(path / _TOKENS_DIR))
        cache.check_compatible(encoder=encoder, image_shape=image_shape, source=source, image_key=image_key)
        if not manifest["complete"] and not allow_incomplete:
            raise CacheMismatchError(
                f"feature cache '{path}' is incomplete ({manifest['frames_done']}/"
                f"{manifest['num_frames']} frames encoded): call build_feature_cache again "
                "with the same source, encoder and out_dir to resume it."
            )
        return cache

    def check_compatible(
        self,
        *,
        encoder: ImageEncoder | None = None,
        image_shape: tuple[int, ...] | None = None,
        source: Any = None,
        image_key: NestedKey = IMAGE_KEY,
    ) -> None:
        """Raises :class:`CacheMismatchError` if the cache does not fit these.

        Args:
            encoder: the encoder the tokens must come from.
            image_shape: the image shape ``(M, 3, H, W)`` the tokens must come from.
            source: the dataset the tokens must come from.
            image_key: image key of ``source``.
        """
        hint = "Use another out_dir (see cache_key) or rebuild with overwrite=True."
        if encoder is not None:
            given = _jsonable(encoder.identity)
            if _match_identity(given) != _match_identity(self.manifest["encoder"]):
                raise CacheMismatchError(
                    f"feature cache '{self.path}' was built with another encoder "
                    f"({_identity_diff(self.manifest['encoder'], given)}). {hint}"
                )
        if image_shape is not None and list(image_shape) != self.manifest["image_shape"]:
            raise CacheMismatchError(
                f"feature cache '{self.path}' holds tokens of images {self.manifest['image_shape']} "
                f"(M, 3, H, W), not {list(image_shape)}. {hint}"
            )
        if source is not None:
            frames = source if isinstance(source, _FrameSource) else _FrameSource(source, image_key)
            if frames.num_frames != self.manifest["num_frames"] or list(frames.image_shape) != self.manifest["image_shape"]:
                raise CacheMismatchError(
                    f"feature cache '{self.path}' covers {self.manifest['num_frames']} frames of "
                    f"{self.manifest['image_shape']}, the source has {frames.num_frames} of "
                    f"{list(frames.image_shape)}. {hint}"
                )
            if frames.fingerprint() != self.manifest["source_fingerprint"]:
                raise CacheMismatchError(
                    f"feature cache '{self.path}' was built from another dataset (fingerprints "
                    f"differ; source {frames.description}). {hint}"
                )

    def verify_source(self, source: Any, *, image_key: NestedKey = IMAGE_KEY) -> None:
        """Full check that ``source`` holds exactly the frames the cache was built from.

        :meth:`open` compares a cheap fingerprint (a few frames); this re-hashes every
        frame, block by block, against the hashes recorded while encoding.

        Raises:
            CacheMismatchError: naming the first block (frame range) that differs.
        """
        self.check_compatible(source=source, image_key=image_key)
        frames = _FrameSource(source, image_key)
        block = int(self.manifest["block_size"])
        for i, expected in enumerate(self.manifest["block_sha256"]):
            start, stop = i * block, min((i + 1) * block, len(self))
            got = hashlib.sha256(frames.images(start, stop).contiguous().numpy().tobytes()).hexdigest()
            if got != expected:
                raise CacheMismatchError(
                    f"feature cache '{self.path}': frames {start}..{stop - 1} of the source differ "
                    "from those the cache was built from. Rebuild it with overwrite=True."
                )

    # -- reading ---------------------------------------------------------------------
    @property
    def identity(self) -> dict[str, Any]:
        """The identity of the encoder that produced the tokens."""
        return dict(self.manifest["encoder"])

    @property
    def tokens(self) -> torch.Tensor:
        """All tokens, memory-mapped, ``[T, N, D]`` float32 (a plain tensor view of the file)."""
        if self._tokens is None:
            # same storage, without MemoryMappedTensor's per-op subclass dispatch (3x on lookups)
            self._tokens = self.data.get(self.tokens_key).as_subclass(torch.Tensor)
        return self._tokens

    @property
    def episodes(self) -> torch.Tensor | None:
        """Episode index of each frame ``[T]`` (``None`` if the source had none)."""
        return self.data.get(EPISODE_KEY, None)

    @property
    def num_tokens(self) -> int:
        return int(self.manifest["num_tokens"])

    @property
    def embed_dim(self) -> int:
        return int(self.manifest["embed_dim"])

    def __len__(self) -> int:
        return int(self.manifest["num_frames"])

    def lookup(self, index: torch.Tensor | int | slice) -> torch.Tensor:
        """Tokens of frames ``index`` (any shape ``[*B]``) -> ``[*B, N, D]`` float32."""
        if isinstance(index, torch.Tensor):
            flat = index.reshape(-1).to(torch.long).cpu()
            return self.tokens[flat].reshape(*index.shape, self.num_tokens, self.embed_dim)
        return self.tokens[index].clone()

    __getitem__ = lookup

    def future_index(self, index: torch.Tensor, horizon: int) -> torch.Tensor:
        """``index + horizon``, clamped to the last frame of each frame's episode.

        Without episode information the clamp is to the last frame of the dataset.
        Past an episode's end the scene no longer changes, so its last frame is the
        natural effect target of a chunk that runs over the end (whose padded steps
        are masked by ``action_is_pad``).
        """
        index = index.to(torch.long)
        future = index + int(horizon)
        if self.episodes is None:
            return future.clamp_max(len(self) - 1)
        if self._episode_last is None:
            episodes = self.episodes.to(torch.long)
            # last row of each run of equal episode ids, broadcast back to every row
            is_last = torch.ones_like(episodes, dtype=torch.bool)
            is_last[:-1] = episodes[1:] != episodes[:-1]
            last_rows = torch.nonzero(is_last).squeeze(-1)
            run_id = torch.cumsum(torch.cat([is_last.new_zeros(1), is_last[:-1]]).long(), 0)
            self._episode_last = last_rows[run_id]
        return torch.minimum(future, self._episode_last.to(index.device)[index])

    def as_storage(self) -> TensorStorage:
        """The tokens as a TorchRL ``TensorStorage`` (memmap-backed, no copy)."""
        return TensorStorage(self.data, max_size=len(self))

    def __repr__(self) -> str:
        enc = self.manifest["encoder"]
        return (
            f"FeatureCache(path='{self.path}', frames={len(self)}, tokens=[{self.num_tokens}, "
            f"{self.embed_dim}], encoder={enc.get('name')}, complete={self.manifest['complete']})"
        )


def build_feature_cache(
    source: Any,
    encoder: ImageEncoder,
    out_dir: str | os.PathLike,
    *,
    batch_size: int = 64,
    block_size: int | None = None,
    image_key: NestedKey = IMAGE_KEY,
    tokens_key: NestedKey = VISUAL_TOKENS_KEY,
    overwrite: bool = False,
    progress: bool = True,
) -> FeatureCache:
    """Encodes every frame of a dataset once and stores the tokens on disk.

    Args:
        source: frames ``[T]`` with uint8 images ``[T, M, 3, H, W]`` at
            ``image_key``: an edar_rl dataset (``EdarDataset`` or its
            directory), a TensorDict (memmap or not), a TorchRL
            ``TensorStorage``/``LazyMemmapStorage``, a ``ReplayBuffer``, or the
            directory of a memmap TensorDict / storage dump.
        encoder: the frozen image encoder.
        out_dir: the cache directory (created).

    Keyword Args:
        batch_size: frames per encoder call.
        block_size: frames per resumable block (progress is recorded after each);
            defaults to ``8 * batch_size``. A resumed build keeps the original.
        image_key: where the images are in ``source``.
        tokens_key: key of the tokens inside the cache.
        overwrite: delete an existing cache in ``out_dir`` that does not match
            instead of raising.
        progress: show a tqdm progress bar.

    Returns:
        The complete :class:`FeatureCache`. If ``out_dir`` already holds a complete
        matching cache it is returned without re-encoding; an incomplete matching
        one is resumed.

    Raises:
        CacheMismatchError: ``out_dir`` holds a cache of another encoder, image
            shape or source (and ``overwrite`` is ``False``).

    Examples:
        >>> enc = make_image_encoder("offline", image_size=64, token_grid=4)
        >>> cache = build_feature_cache("data/mw_demos", enc, "caches/" + cache_key(enc, (2, 3, 128, 128)))
        >>> cache.lookup(torch.tensor([0, 5])).shape
        torch.Size([2, 32, 128])
    """
    if batch_size < 1:
        raise ValueError(f"build_feature_cache: batch_size must be >= 1, got {batch_size}")
    out_dir = Path(out_dir)
    # Several processes may ask for the same cache at once (the comparison trains cells in
    # parallel): one builds it while the others wait on the lock, then find it complete.
    with _build_lock(out_dir):
        return _build_feature_cache(source, encoder, out_dir, batch_size=batch_size, block_size=block_size,
                                    image_key=image_key, tokens_key=tokens_key, overwrite=overwrite,
                                    progress=progress)


@contextlib.contextmanager
def _build_lock(out_dir: Path) -> Iterator[None]:
    """An exclusive advisory lock (``fcntl.flock``) on ``<out_dir>.lock`` beside the cache."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(out_dir.parent / f".{out_dir.name}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _build_feature_cache(
    source: Any,
    encoder: ImageEncoder,
    out_dir: Path,
    *,
    batch_size: int,
    block_size: int | None,
    image_key: NestedKey,
    tokens_key: NestedKey,
    overwrite: bool,
    progress: bool,
) -> FeatureCache:
    frames = _FrameSource(source, image_key)
    if frames.num_frames == 0:
        raise ValueError(f"build_feature_cache: the source {frames.description} has no frames")
    num_tokens = encoder.num_tokens(frames.image_shape[0])
    expected = _jsonable(
        {
            "format_version": CACHE_FORMAT_VERSION,
            "encoder": encoder.identity,
            "image_shape": list(frames.image_shape),
            "num_frames": frames.num_frames,
            "num_tokens": num_tokens,
            "embed_dim": encoder.embed_dim,
            "tokens_key": _key_str(tokens_key),
            "source_fingerprint": frames.fingerprint(),
        }
    )
    manifest: dict[str, Any] | None = None
    if (out_dir / _MANIFEST).is_file():
        existing = _read_manifest(out_dir)
        diff = _identity_diff({k: existing.get(k) for k in expected}, expected)
        if not diff:
            manifest = existing
            if manifest["complete"]:
                logger.info("feature cache %s is complete, reusing it", out_dir)
                return FeatureCache.open(out_dir)
            logger.info(
                "resuming feature cache %s at frame %d/%d", out_dir, manifest["frames_done"], frames.num_frames
            )
        elif overwrite:
            logger.warning("overwriting feature cache %s (%s)", out_dir, diff)
            shutil.rmtree(out_dir)
        else:
            raise CacheMismatchError(
                f"'{out_dir}' holds a feature cache that does not match ({diff}). Use another "
                "out_dir (see cache_key) or pass overwrite=True to rebuild it."
            )
    elif out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"'{out_dir}' exists, is not empty and holds no feature cache; pick an empty "
                "directory or pass overwrite=True to delete its content."
            )
        shutil.rmtree(out_dir)

    if manifest is None:
        out_dir.mkdir(parents=True, exist_ok=True)
        data = TensorDict(batch_size=[frames.num_frames]).memmap_(out_dir / _TOKENS_DIR)
        data.make_memmap(tokens_key, (frames.num_frames, num_tokens, encoder.embed_dim), dtype=torch.float32)
        if frames.episodes is not None:
            data.make_memmap(EPISODE_KEY, (frames.num_frames,), dtype=torch.int64).copy_(frames.episodes)
        manifest = {
            **expected,
            "block_size": int(block_size or 8 * batch_size),
            "frames_done": 0,
            "block_sha256": [],
            "source_sha256": None,
            "complete": False,
            "image_key": _key_str(image_key),
            "source": frames.description,
        }
        _write_manifest(out_dir, manifest)
    _check_file_sizes(out_dir, manifest)  # a resumed build must not extend a truncated file with zeros
    tokens = TensorDict.load_memmap(out_dir / _TOKENS_DIR).get(tokens_key)

    block = int(manifest["block_size"])
    start = int(manifest["frames_done"])
    with tqdm(
        total=frames.num_frames,
        initial=start,
        desc=f"encoding frames ({encoder.name})",
        unit="frame",
        disable=not progress,
    ) as bar:
        while start < frames.num_frames:
            stop = min(start + block, frames.num_frames)
            images = frames.images(start, stop).contiguous()
            for i in range(0, stop - start, batch_size):
                chunk = images[i : i + batch_size]
                tokens[start + i : start + i + chunk.shape[0]] = encoder(chunk).cpu()
            manifest["block_sha256"].append(hashlib.sha256(images.numpy().tobytes()).hexdigest())
            manifest["frames_done"] = stop
            _write_manifest(out_dir, manifest)
            bar.update(stop - start)
            start = stop
    manifest["source_sha256"] = hashlib.sha256("".join(manifest["block_sha256"]).encode()).hexdigest()
    manifest["complete"] = True
    _write_manifest(out_dir, manifest)
    logger.info("feature cache %s: %d frames x [%d, %d]", out_dir, frames.num_frames, num_tokens, encoder.embed_dim)
    return FeatureCache.open(out_dir)


class CachedVisualTokens(Transform):
    """Replay-buffer transform: attaches cached ``X_t`` (and ``X_{t+H}``) by frame index.

    Reads the storage row index of each sample at ``index_key`` (TorchRL's replay
    buffers write it on sample) and writes the cached tokens of that frame at
    ``tokens_key``; with ``horizon`` set, also the tokens of frame ``t + horizon``
    (clamped to the episode's end, see :meth:`FeatureCache.future_index`) at
    ``future_tokens_key``. Stage-1 training with this transform never reads an
    image. The rows of the cache must be those of the sampled storage (build the
    cache from that storage).

    Args:
        cache: the feature cache.

    Keyword Args:
        horizon: chunk length ``H``; ``None`` skips the future tokens.
        index_key: frame index in the sample (default :data:`~edar_rl.keys.INDEX_KEY`).
        tokens_key: where ``X_t`` goes (default :data:`~edar_rl.keys.VISUAL_TOKENS_KEY`).
        future_tokens_key: where ``X_{t+H}`` goes
            (default :data:`~edar_rl.keys.FUTURE_VISUAL_TOKENS_KEY`).
    """

    def __init__(
        self,
        cache: FeatureCache,
        *,
        horizon: int | None = None,
        index_key: NestedKey = INDEX_KEY,
        tokens_key: NestedKey = VISUAL_TOKENS_KEY,
        future_tokens_key: NestedKey = FUTURE_VISUAL_TOKENS_KEY,
    ) -> None:
        out_keys = [tokens_key] + ([future_tokens_key] if horizon is not None else [])
        super().__init__(in_keys=[index_key], out_keys=out_keys)
        self.cache = cache
        self.horizon = horizon
        self.index_key = unravel_key(index_key)
        self.tokens_key = unravel_key(tokens_key)
        self.future_tokens_key = unravel_key(future_tokens_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.index_key, None)
        if index is None:
            raise missing_key_error(
                f"CachedVisualTokens: frame index key {self.index_key!r} not found", tensordict, hint="Pass index_key=."
            )
        index = index.to(torch.long)
        if index.shape != tensordict.batch_size:
            index = index.reshape(tensordict.batch_size)
        device = tensordict.device
        tensordict.set(self.tokens_key, self.cache.lookup(index).to(device or "cpu"))
        if self.horizon is not None:
            future = self.cache.lookup(self.cache.future_index(index, self.horizon))
            tensordict.set(self.future_tokens_key, future.to(device or "cpu"))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "CachedVisualTokens reads a dataset's feature cache: use it on replay-buffer "
            "samples, not inside an env (use VisualTokens there)."
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(cache={self.cache.path}, horizon={self.horizon})"

