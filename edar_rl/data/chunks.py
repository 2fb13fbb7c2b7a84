"""Chunk sampling for stage 1 (EDAR) and stage 2 (latent policy) on TorchRL's replay buffer.

A sample is the context ``X_t`` at a chunk's first frame, the chunk ``A_t = a_t ... a_{t+H-1}``
with ``action_is_pad`` past the episode end, the context ``X_{t+H}`` after the chunk (the
episode's last frame when ``t + H`` runs past it), the proprio state and the task id.

How TorchRL does the windowing: a :class:`~torchrl.data.SliceSampler` over the dataset's
frames draws windows of ``H + 1`` frames inside one episode (``traj_key=EPISODE_KEY``: a window
never mixes two episodes), with ``span=(False, True)`` so that a window may *start at every
frame*, including the last ``H`` frames of an episode, and ``output_layout="batch_time"`` so that
windows cut by the episode end come back padded to ``H + 1`` by repeating the last real frame,
with a validity mask. Frames ``0 ... H-1`` of the window are the chunk (the mask gives
``action_is_pad``, padded actions repeat the last real action, as
:class:`~torchrl.envs.transforms.ActionChunkTransform` pads), frame ``H`` is the future frame,
already clamped to the episode end. :class:`~torchrl.envs.transforms.ActionChunkTransform` itself
is not applied: it would build a chunk for each of the ``H + 1`` window steps to keep one.

The replay buffer's storage holds only the low-dimensional columns (in RAM, a few floats per
frame); images and feature tokens stay memory-mapped and are gathered at the two frames a
sample needs (``t`` and ``t + H``) instead of the ``H + 1`` of the window.

.. note:: ``SliceSampler`` draws an episode uniformly, then a start frame uniformly inside it:
    every frame can start a chunk, and frames of short episodes are drawn more often than
    frames of long ones (episode-balanced rather than frame-uniform sampling).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage

from edar_rl.data.format import EdarDataset
from edar_rl.errors import UserKeyError, missing_key_error
from edar_rl.normalization import NormalizationStats
from edar_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    FUTURE_IMAGE_KEY,
    FUTURE_VISUAL_TOKENS_KEY,
    IMAGE_KEY,
    INDEX_KEY,
    INSTRUCTION_INDEX_KEY,
    SIM_STATE_KEY,
    SIM_STATE_NORM_KEY,
    STATE_KEY,
    STATE_NORM_KEY,
    STEP_KEY,
    TASK_KEY,
    VISUAL_TOKENS_KEY,
)

__all__ = ["ChunkDataset", "ContextSource"]

logger = logging.getLogger(__name__)

ContextSource = Literal["images", "tokens", "sim_state", "none"]
_MASK_KEY = ("collector", "mask")


def _instruction_set(meta) -> tuple[list[str], torch.Tensor]:
    """The dataset's sentences (task instructions first, index = task id, then the episodes' own)
    and each episode's index into them (int64 ``[E]``).

    Training on every paraphrase is what the policy meets at evaluation, where the benchmark's
    sentence (CALVIN: the validation one) may be none of the task's first sentences.
    """
    texts = list(meta.instructions)
    first: dict[str, int] = {}
    per_episode = []
    for ep in meta.episodes:
        text = meta.instruction_of_episode(ep.index)
        if text == texts[ep.task_id]:
            per_episode.append(ep.task_id)
            continue
        if text not in first:
            first[text] = len(texts)
            texts.append(text)
        per_episode.append(first[text])
    return texts, torch.tensor(per_episode, dtype=torch.int64)


def _plain(t: torch.Tensor) -> torch.Tensor:
    # the same (memory-mapped) storage seen as a plain tensor: skips the subclass dispatch per gather
    return t.as_subclass(torch.Tensor) if type(t) is not torch.Tensor else t


class ChunkDataset:
    """Seedable action-chunk sampler over an edar_rl dataset directory.

    Args:
        dataset: a dataset directory (or an opened :class:`~edar_rl.data.format.EdarDataset`).
        chunk_size: ``H``, the number of actions per chunk.
        context: where ``X_t`` / ``X_{t+H}`` come from:

            - ``"images"``: the stored views, uint8, under ``IMAGE_KEY`` / ``FUTURE_IMAGE_KEY``
              (``[B, M, 3, S, S]``);
            - ``"tokens"``: a per-frame token table (``token_cache``), under
              ``VISUAL_TOKENS_KEY`` / ``FUTURE_VISUAL_TOKENS_KEY`` (``[B, N, D]``);
            - ``"sim_state"``: the privileged simulator state as one token ``[B, 1, S_sim]``
              (normalised when ``normalize``), under the same token keys;
            - ``"none"``: no context (the action-only baseline).
        token_cache: for ``context="tokens"``: a tensor ``[T, N, D]`` (memory-mapped or not), a
            TensorDict holding ``VISUAL_TOKENS_KEY``, or a :class:`~edar_rl.vision.cache.FeatureCache`
            (its ``tokens``), aligned with the dataset's frame rows.
        views: names of the views to keep (default: all, in stored order).
        image_size: resize images to ``image_size x image_size`` on the fly (default: stored size).
        normalize: when ``True`` (default) ``ACTION_CHUNK_KEY`` is normalised with the dataset's
            statistics (what EDAR consumes) and the normalised states are added under
            ``STATE_NORM_KEY`` / ``SIM_STATE_NORM_KEY`` (what the policy and the ``"sim_state"``
            context read, as the agent's env writes them); ``STATE_KEY`` / ``SIM_STATE_KEY`` stay
            raw either way. ``False`` returns raw values only.
        episodes: restrict sampling to these episode indices (e.g. a train/validation split).
        seed: seed of the default generator; ``sample`` without a generator is reproducible.
        device: where batches are moved.

    Examples:
        >>> ds = ChunkDataset("data/mt10", chunk_size=16, context="tokens", token_cache=tokens)  # doctest: +SKIP
        >>> batch = ds.sample(256, generator=torch.Generator().manual_seed(0))
        >>> batch[ACTION_CHUNK_KEY].shape, batch[ACTION_IS_PAD_KEY].shape
        (torch.Size([256, 16, 4]), torch.Size([256, 16]))
        >>> raw = ds.normalizer.unnormalize_action(batch[ACTION_CHUNK_KEY])
        >>> ds.instructions[batch[TASK_KEY][0]]
        'pick up the puck and place it at the goal'
    """

    def __init__(
        self,
        dataset: str | Path | EdarDataset,
        *,
        chunk_size: int = 16,
        context: ContextSource = "images",
        token_cache: torch.Tensor | TensorDictBase | Any | None = None,
        views: Sequence[str] | None = None,
        image_size: int | None = None,
        normalize: bool = True,
        episodes: Sequence[int] | None = None,
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
        if context not in ("images", "tokens", "sim_state", "none"):
            raise ValueError(f"Unknown context {context!r}: use 'images', 'tokens', 'sim_state' or 'none'.")
        self.dataset = dataset if isinstance(dataset, EdarDataset) else EdarDataset(dataset)
        self.meta = self.dataset.meta
        self.chunk_size = int(chunk_size)
        self.context = context
        self.normalize = bool(normalize)
        self.normalizer: NormalizationStats = self.dataset.stats
        self.device = torch.device(device) if device is not None else None
        frames = self.dataset.frames
        present = set(frames.keys(include_nested=True, leaves_only=True))

        # Frame rows this sampler draws from (all, or the chosen episodes').
        if episodes is None:
            episodes = range(self.dataset.num_episodes)
        episodes = list(episodes)
        bad = [e for e in episodes if not 0 <= e < self.dataset.num_episodes]
        if bad or not episodes:
            raise ValueError(
                f"episodes must be a non-empty subset of 0..{self.dataset.num_episodes - 1}; bad: {bad[:5]}."
            )
        eps = [self.meta.episodes[e] for e in episodes]
        self._rows = torch.cat([torch.arange(e.start, e.start + e.length) for e in eps])  # local -> global row
        self.episodes = episodes

        # Low-dimensional columns in RAM: the replay buffer's storage holds what the window needs.
        low = TensorDict(
            {ACTION_KEY: frames.get(ACTION_KEY)[self._rows], EPISODE_KEY: frames.get(EPISODE_KEY)[self._rows]},
            batch_size=[self._rows.numel()],
        )
        self._state = frames.get(STATE_KEY)[self._rows]
        self._sim_state = frames.get(SIM_STATE_KEY)[self._rows] if SIM_STATE_KEY in present else None
        self._task = frames.get(TASK_KEY)[self._rows]
        self._instruction_texts, episode_sentence = _instruction_set(self.meta)
        self._instruction = episode_sentence[frames.get(EPISODE_KEY)[self._rows]]
        self._step = frames.get(STEP_KEY)[self._rows]
        self._sampler = SliceSampler(
            slice_len=self.chunk_size + 1,
            traj_key=EPISODE_KEY,
            strict_length=False,
            span=(False, True),
            output_layout="batch_time",
            cache_values=True,
            truncated_key=None,
            init_key=None,
        )
        self._rb = TensorDictReplayBuffer(storage=TensorStorage(low), sampler=self._sampler)
        self._actions, self._episode = low.get(ACTION_KEY), low.get(EPISODE_KEY)
        # last local row of each local row's episode: where chunks_at's windows stop and pad
        lengths = torch.tensor([e.length for e in eps])
        self._episode_last = torch.repeat_interleave(torch.cumsum(lengths, 0) - 1, lengths)
        self._generator = torch.Generator().manual_seed(int(seed))

        # Context source.
        self._images = None
        self._tokens = None
        self._view_index = None
        self.image_size = None
        if context == "images":
            if IMAGE_KEY not in present:
                raise missing_key_error(
                    f"context='images' but {self.dataset.path} has no {IMAGE_KEY} frames", present,
                    hint="Use context='sim_state' or 'tokens'.",
                )
            self._images = _plain(frames.get(IMAGE_KEY))
            if views is not None:
                missing = [v for v in views if v not in self.meta.views]
                if missing:
                    raise UserKeyError(f"Views {missing} not in the dataset {self.dataset.path}",
                                       hint=f"choose among its views {self.meta.views}")
                self._view_index = torch.tensor([self.meta.views.index(v) for v in views])
            stored = tuple(self._images.shape[-2:])
            self.image_size = stored if image_size is None else (int(image_size), int(image_size))
            self._resize = self.image_size != stored
        elif context == "tokens":
            if token_cache is None:
                raise ValueError("context='tokens' needs token_cache (a [T, N, D] per-frame token table).")
            if not isinstance(token_cache, (torch.Tensor, TensorDictBase)) and hasattr(token_cache, "tokens"):
                token_cache = token_cache.tokens  # an edar_rl.vision.cache.FeatureCache
            if isinstance(token_cache, TensorDictBase):
                if VISUAL_TOKENS_KEY not in token_cache.keys(include_nested=True):
                    raise missing_key_error(f"token_cache has no {VISUAL_TOKENS_KEY}", token_cache)
                token_cache = token_cache.get(VISUAL_TOKENS_KEY)
            if token_cache.ndim != 3 or token_cache.shape[0] != self.meta.num_frames:
                raise ValueError(
                    f"token_cache must be [T={self.meta.num_frames}, N, D] aligned with the dataset's frames; "
                    f"got {tuple(token_cache.shape)}. Was it computed on another dataset?"
                )
            self._tokens = _plain(torch.as_tensor(token_cache))
        elif context == "sim_state" and self._sim_state is None:
            raise UserKeyError(f"context='sim_state' but {self.dataset.path} has no {SIM_STATE_KEY} frames",
                               hint="use context=images, or collect the dataset with its simulator state")
        if views is not None and context != "images":
            logger.warning("views=%s is ignored with context=%r.", list(views), context)

    # -- metadata -------------------------------------------------------------------------
    def __len__(self) -> int:
        """Number of frames that can start a chunk."""
        return int(self._rows.numel())

    @property
    def tasks(self) -> list[str]:
        return self.meta.tasks

    @property
    def instructions(self) -> list[str]:
        """Every instruction the dataset holds: entry ``i < len(tasks)`` is task ``i``'s
        (``TASK_KEY``), the episodes' own sentences follow (CALVIN's paraphrases); a batch's
        ``INSTRUCTION_INDEX_KEY`` indexes this list."""
        return self._instruction_texts

    @property
    def action_dim(self) -> int:
        return self.meta.action_dim

    @property
    def context_shape(self) -> tuple[int, ...] | None:
        """Shape of one ``X_t`` (``[M, 3, S, S]`` images, ``[N, D]`` tokens), ``None`` without context."""
        if self.context == "images":
            m = len(self._view_index) if self._view_index is not None else self._images.shape[1]
            return (m, 3, *self.image_size)
        if self.context == "tokens":
            return tuple(self._tokens.shape[1:])
        if self.context == "sim_state":
            return (1, self._sim_state.shape[-1])
        return None

    # -- sampling -------------------------------------------------------------------------
    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        """Draw ``batch_size`` chunks.

        Args:
            batch_size: number of chunks ``B``.
            generator: the random generator to draw with (default: the dataset's own, seeded
                with ``seed``); the same generator state gives the same batch.

        Returns:
            a TensorDict of batch size ``[B]`` with ``ACTION_CHUNK_KEY`` ``[B, H, A]``
            (normalised iff ``normalize``), ``ACTION_IS_PAD_KEY`` ``[B, H]``, the raw ``STATE_KEY``
            and ``SIM_STATE_KEY`` (when stored), with ``normalize`` also ``STATE_NORM_KEY`` and
            ``SIM_STATE_NORM_KEY``, then ``TASK_KEY``, ``INSTRUCTION_INDEX_KEY`` (the episode's
            sentence in :attr:`instructions`), ``EPISODE_KEY``, ``STEP_KEY`` and
            ``INDEX_KEY`` (the dataset row of frame ``t``), plus the context pair.
        """
        H = self.chunk_size
        self._rb.set_rng(generator if generator is not None else self._generator)
        window = self._rb.sample(batch_size * (H + 1))  # [B, H+1]
        local = window.get(INDEX_KEY)[..., 0]  # (B, H+1), padded steps repeat the last real row
        return self._assemble(local, window.get(_MASK_KEY), window.get(ACTION_KEY)[:, :H])

    def starts_at_step(self, step: int) -> torch.Tensor:
        """Local frame indices of step ``step`` of every episode that reaches it, for :meth:`chunks_at`.

        ``starts_at_step(0)`` is every episode's first frame: on a benchmark whose robot starts each episode in
        the same pose, the chunks there differ only by the scene.
        """
        if step < 0:
            raise ValueError(f"step must be >= 0 (a step within an episode), got {step}.")
        return torch.nonzero(self._step == int(step)).flatten()

    def chunks_at(self, starts: torch.Tensor) -> TensorDict:
        """The chunks that start at these frames, as :meth:`sample` returns them (no randomness).

        Args:
            starts: local frame indices ``[B]`` in ``0 .. len(self) - 1`` (the sampler's rows: row
                ``i`` is dataset row ``INDEX_KEY = rows[i]``).

        Returns:
            What :meth:`sample` returns for a batch whose chunks start at ``starts`` (the same
            window: padded past the episode end by repeating its last frame).
        """
        starts = torch.as_tensor(starts, dtype=torch.long).reshape(-1)
        if starts.numel() and not (0 <= int(starts.min()) and int(starts.max()) < len(self)):
            raise IndexError(f"chunk starts must be in 0..{len(self) - 1}, got {int(starts.min())}..{int(starts.max())}.")
        steps = starts.unsqueeze(1) + torch.arange(self.chunk_size + 1)  # (B, H+1)
        last = self._episode_last.index_select(0, starts).unsqueeze(1)
        local = torch.minimum(steps, last)
        chunk = self._actions.index_select(0, local[:, : self.chunk_size].reshape(-1))
        return self._assemble(local, steps <= last, chunk.reshape(starts.numel(), self.chunk_size, -1))

    def _assemble(self, local: torch.Tensor, valid: torch.Tensor, chunk: torch.Tensor) -> TensorDict:
        # local (B, H+1): the window's local rows; valid (B, H+1); chunk (B, H, A), raw actions
        H, batch_size = self.chunk_size, local.shape[0]
        start, future = local[:, 0], local[:, H]
        state = self._state.index_select(0, start)
        if self.normalize:
            chunk = self.normalizer.normalize_action(chunk)
        out = TensorDict(
            {
                ACTION_CHUNK_KEY: chunk,
                ACTION_IS_PAD_KEY: ~valid[:, :H],
                STATE_KEY: state,
                TASK_KEY: self._task.index_select(0, start),
                INSTRUCTION_INDEX_KEY: self._instruction.index_select(0, start),
                EPISODE_KEY: self._episode.index_select(0, start),
                STEP_KEY: self._step.index_select(0, start),
                INDEX_KEY: self._rows.index_select(0, start),
            },
            batch_size=[batch_size],
        )
        if self.normalize:
            # a dataset without statistics for the state passes it through unchanged
            out.set(STATE_NORM_KEY, self.normalizer.normalize_state(state) if self.normalizer.has("state") else state)
        if self._sim_state is not None:
            sim = self._sim_state.index_select(0, torch.cat([start, future]))
            out.set(SIM_STATE_KEY, sim[:batch_size])
            if self.normalize and self.normalizer.has("sim_state"):
                sim = self.normalizer.normalize("sim_state", sim)
            if self.normalize:
                out.set(SIM_STATE_NORM_KEY, sim[:batch_size])
            if self.context == "sim_state":
                out.set(VISUAL_TOKENS_KEY, sim[:batch_size].unsqueeze(1))
                out.set(FUTURE_VISUAL_TOKENS_KEY, sim[batch_size:].unsqueeze(1))
        if self.context == "images":
            # one memmap gather; index_select is ~10x faster than advanced indexing on uint8 images
            img = self._images.index_select(0, self._rows.index_select(0, torch.cat([start, future])))  # (2B, M, 3, S, S)
            if self._view_index is not None:
                img = img.index_select(1, self._view_index)
            if self._resize:
                img = self._resize_images(img)
            out.set(IMAGE_KEY, img[:batch_size])
            out.set(FUTURE_IMAGE_KEY, img[batch_size:])
        elif self.context == "tokens":
            tok = self._tokens.index_select(0, self._rows.index_select(0, torch.cat([start, future])))  # (2B, N, D)
            out.set(VISUAL_TOKENS_KEY, tok[:batch_size])
            out.set(FUTURE_VISUAL_TOKENS_KEY, tok[batch_size:])
        if self.device is not None:
            out = out.to(self.device)
        return out

    def _resize_images(self, img: torch.Tensor) -> torch.Tensor:
        lead = img.shape[:-3]
        x = img.reshape(-1, *img.shape[-3:]).float()
        x = F.interpolate(x, size=self.image_size, mode="bilinear", antialias=True, align_corners=False)
        return x.round().clamp_(0, 255).to(torch.uint8).reshape(*lead, 3, *self.image_size)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({str(self.dataset.path)!r}, chunk_size={self.chunk_size}, "
            f"context={self.context!r}, frames={len(self)}, normalize={self.normalize})"
        )
