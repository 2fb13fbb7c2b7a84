"""The batches of training: a chunk sampler whose context matches a :class:`~edar_rl.context.ContextSpec`.

Stage 1 (EDAR) and stage 2 (the policy) draw their batches through the same glue, so that the
context tokens of training are those the agent's env produces:

* :func:`make_chunk_dataset`: a normalising :class:`~edar_rl.data.ChunkDataset` over a dataset
  folder, reading the privileged state (``"sim_state"``) or the tokens of a feature cache built
  once by the spec's image encoder (``"images"``);
* :func:`sample_batch`: one batch, its context cut into the env's tokens
  (:func:`~edar_rl.context.prepare_context`); :func:`context_shape`: their ``(N, D)``;
  :func:`add_state_noise`: stage 2's optional noise on the proprio state the policy reads;
* stage 2's targets: :class:`TargetBuilder` (the instruction embedding and the regression
  target, EDAR's latents or the normalised chunk) and :func:`encode_latent_table` (every
  chunk's latent, encoded once by the frozen EDAR).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase

from edar_rl import keys as K
from edar_rl.context import ContextSpec, check_context, feature_cache_dir, prepare_context
from edar_rl.data.chunks import ChunkDataset
from edar_rl.data.format import EdarDataset
from edar_rl.devices import DeviceLike, resolve_device
from edar_rl.precision import module_device
from edar_rl.vision import build_feature_cache

if TYPE_CHECKING:
    from edar_rl.modules import EDAR

__all__ = [
    "make_chunk_dataset",
    "sample_batch",
    "add_state_noise",
    "context_shape",
    "encode_latent_table",
    "TargetBuilder",
]


def make_chunk_dataset(
    data_dir: str | Path,
    spec: ContextSpec,
    *,
    chunk_size: int,
    seed: int = 0,
    cache_dir: str | Path | None = None,
    cache_root: str | Path | None = None,
    progress: bool = True,
    device: DeviceLike = "auto",
) -> ChunkDataset:
    """A normalising chunk sampler over ``data_dir`` whose context matches ``spec``.

    ``"sim_state"`` reads the privileged state; ``"images"`` encodes every stored frame once
    with ``spec``'s image encoder into a feature cache (built on first use, reused after) and
    samples its tokens, so training never re-encodes images. ``spec`` is checked against the
    dataset first (:func:`~edar_rl.context.check_context`).

    Args:
        data_dir: an edar_rl dataset directory.
        spec: the context the model will see.
        chunk_size: ``H``.
        seed: seed of the dataset's default generator.
        cache_dir: the feature cache's folder (default :func:`~edar_rl.context.feature_cache_dir`).
        cache_root: the root of the caches when ``cache_dir`` is not given (default
            :func:`~edar_rl.context.default_cache_root`: ``$EDAR_CACHE_DIR`` or ``~/.cache/edar_rl/features``).
        progress: show the cache build's progress bar.
        device: where a feature cache is encoded when it has to be built (``"auto"``: the GPU when there is
            one; :func:`~edar_rl.devices.resolve_device`). A copy of the spec's encoder goes there: the
            spec's own stays where it is. The tokens are stored on disk either way, and the batches are
            drawn on the CPU.

    Returns:
        a :class:`~edar_rl.data.ChunkDataset`.

    Raises:
        UserValueError: the dataset does not hold the context ``spec`` asks for.
    """
    dataset = EdarDataset(data_dir)
    check_context(spec, dataset.meta, where=str(data_dir))
    if spec.kind == "sim_state":
        return ChunkDataset(dataset, chunk_size=chunk_size, context="sim_state", seed=seed)
    cache_dir = Path(cache_dir) if cache_dir else feature_cache_dir(data_dir, spec, root=cache_root)
    cache = build_feature_cache(dataset.frames, _encoder_on(spec.image_encoder, resolve_device(device)), cache_dir,
                                progress=progress)
    return ChunkDataset(dataset, chunk_size=chunk_size, context="tokens", token_cache=cache.tokens, seed=seed)


def _encoder_on(encoder: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    # the cache's identity (weights hash) is computed here, once, before the copy moves
    if module_device(encoder) == device:
        return encoder
    encoder.identity  # noqa: B018 - fills the identity cache the copy inherits
    return copy.deepcopy(encoder).to(device)


def sample_batch(
    dataset: ChunkDataset, spec: ContextSpec, batch_size: int, generator: torch.Generator | None = None
) -> TensorDictBase:
    """One training batch: ``dataset.sample`` with its context cut into the tokens the env produces.

    The batch holds the raw ``STATE_KEY`` and the normalised ``STATE_NORM_KEY`` (what the
    policy conditions on), as the agent's env does.
    """
    return prepare_context(dataset.sample(batch_size, generator=generator), spec)


def add_state_noise(batch: TensorDictBase, std: float, generator: torch.Generator) -> TensorDictBase:
    """Adds ``N(0, std^2)`` to the normalised proprio state the policy reads (``STATE_NORM_KEY``), in place.

    A training-time perturbation of the policy's proprio input (the raw ``STATE_KEY`` and the context
    tokens are left as they are), meant to keep the policy from keying its chunk on the demonstrated hand
    position: from images the flow policy's chunk follows a centimetre's move of the hand far more than
    the MLP peer's does, a shortcut that breaks once a closed loop leaves the demonstrated path
    (benchmarks/RESULTS.md §7g, where the remedy's closed-loop effect is reported). Not in the paper:
    stage 2's ``state_noise`` option, 0 (off) by default.

    Args:
        batch: a :func:`sample_batch` result.
        std: the noise's standard deviation in normalised-state units (the state's dataset std is 1
            for mean/std statistics); 0 returns ``batch`` untouched and draws nothing.
        generator: a CPU generator, saved with the training state so that a resume replays the noise.
    """
    if std <= 0:
        return batch
    state = batch.get(K.STATE_NORM_KEY, None)
    if state is None:
        raise KeyError(f"state_noise={std} perturbs the proprio state {K.STATE_NORM_KEY!r}, but the batch has none "
                       "(a dataset without a proprio state); set state_noise to 0.")
    noise = torch.randn(state.shape, generator=generator, dtype=state.dtype)
    batch.set(K.STATE_NORM_KEY, state + float(std) * noise.to(state.device))
    return batch


def context_shape(dataset: ChunkDataset, spec: ContextSpec) -> tuple[int, int]:
    """``(N, D)`` of the context tokens a batch of ``dataset`` carries.

    Those of :func:`sample_batch`, after :func:`~edar_rl.context.prepare_context`.
    """
    probe = sample_batch(dataset, spec, 2, torch.Generator().manual_seed(0))
    n, d = probe.get(K.VISUAL_TOKENS_KEY).shape[-2:]
    return int(n), int(d)


@torch.no_grad()
def encode_latent_table(dataset: ChunkDataset, spec: ContextSpec, edar: EDAR, *, block: int = 256) -> torch.Tensor:
    """The frozen EDAR's latent of every chunk the dataset can draw, indexed by dataset row.

    A chunk and its context are functions of the chunk's start frame (state tokens, cached image
    features: nothing random), and EDAR is frozen in stage 2, so each row's latent target is
    fixed: stage 2 can look it up instead of encoding every batch (the encode was ~30% of a
    ``cpu_small`` stage-2 step; RESULTS section 3.9). The rows are encoded in order, in blocks of
    ``block``, so the table does not depend on the order batches were drawn in (a resumed run
    rebuilds the same table).

    Args:
        dataset: the stage-2 chunk sampler (:func:`make_chunk_dataset`).
        spec: its context (as for :func:`sample_batch`).
        edar: the frozen EDAR.
        block: chunks encoded per call.

    Returns:
        ``[meta.num_frames, K, d_latent]`` on EDAR's device; rows of episodes the dataset does not
        sample from stay zero.
    """
    cfg, device = edar.config, next(edar.parameters()).device
    table = torch.zeros(dataset.meta.num_frames, cfg.num_latent_tokens, cfg.latent_dim, device=device)
    for first in range(0, len(dataset), block):
        batch = prepare_context(dataset.chunks_at(torch.arange(first, min(first + block, len(dataset)))), spec)
        ctx = batch.get(K.VISUAL_TOKENS_KEY).to(device) if cfg.encoder_context else None
        rows = batch.get(K.INDEX_KEY).long().to(device)
        table[rows] = edar.encode(batch.get(K.ACTION_CHUNK_KEY).to(device), ctx)
    return table


class TargetBuilder:
    """Adds stage 2's regression target and the instruction embedding to a chunk batch.

    Args:
        interface: the policy's action interface (``"raw_chunk"``: the target is the normalised
            chunk already in the batch; otherwise EDAR's latents, written at ``LATENT_KEY``).
        edar: the frozen EDAR encoding the latents (``None`` for ``"raw_chunk"``).
        instruction_table: ``[len(dataset.instructions), E]`` embeddings of the dataset's instruction
            set, indexed by the batch's ``INSTRUCTION_INDEX_KEY`` (``TASK_KEY`` where it has none).

    Keyword Args:
        latent_table: :func:`encode_latent_table` of the dataset the batches come from: the targets
            are looked up by the batch's ``INDEX_KEY`` instead of encoded (equal within float
            tolerance: the same chunks encoded in other batches). ``None``: encode every batch.

    Attributes:
        key: where the target is (``ACTION_CHUNK_KEY`` or ``LATENT_KEY``).
    """

    def __init__(self, interface: str, edar: EDAR | None, instruction_table: torch.Tensor, *,
                 latent_table: torch.Tensor | None = None) -> None:
        self.interface, self.edar, self.table = interface, edar, instruction_table
        self.latent_table = latent_table
        self.key = K.ACTION_CHUNK_KEY if interface == "raw_chunk" else K.LATENT_KEY

    @torch.no_grad()
    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        # the sample's own sentence (a paraphrase) when the dataset has several per task
        key = K.INSTRUCTION_INDEX_KEY if K.INSTRUCTION_INDEX_KEY in batch.keys() else K.TASK_KEY
        batch.set(K.INSTRUCTION_EMBEDDING_KEY, self.table[batch.get(key).long().reshape(-1)])
        if self.edar is not None and self.latent_table is not None:
            rows = batch.get(K.INDEX_KEY).long().to(self.latent_table.device)
            batch.set(K.LATENT_KEY, self.latent_table[rows].to(batch.get(K.ACTION_CHUNK_KEY).device))
        elif self.edar is not None:
            ctx = batch.get(K.VISUAL_TOKENS_KEY) if self.edar.config.encoder_context else None
            batch.set(K.LATENT_KEY, self.edar.encode(batch.get(K.ACTION_CHUNK_KEY), ctx))
        return batch
