"""``make_*`` factories shared by the recipes: configs in, library objects out.

Library classes take typed keyword arguments; this is the only place that reads
Hydra configs (STYLE.md §9).
"""

from __future__ import annotations

import csv
import json
import logging
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from edar_rl import keys as K
from edar_rl.data.chunks import ChunkDataset
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.pipeline import ContextSpec, prepare_context

__all__ = [
    "seed_everything",
    "MetricLogger",
    "make_context_spec",
    "make_chunk_dataset",
    "make_edar",
    "make_instruction_config",
    "to_container",
]

logger = logging.getLogger(__name__)


def to_container(cfg: DictConfig | dict) -> dict[str, Any]:
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class MetricLogger:
    """Metrics to ``metrics.csv`` (always) and TensorBoard (when enabled), keyed ``train/``, ``eval/``, ``time/``."""

    def __init__(self, out_dir: str | Path, *, tensorboard: bool = True, resume: bool = False) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.out_dir / "metrics.csv"
        if not resume and self.csv_path.exists():
            self.csv_path.unlink()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.out_dir / "tensorboard"))

    def log(self, step: int, metrics: dict[str, float]) -> None:
        row = {"step": step, **{k: float(v) for k, v in metrics.items()}}
        new = not self.csv_path.exists()
        with open(self.csv_path, "a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(["step", "key", "value"])
            for key, value in row.items():
                if key != "step":
                    writer.writerow([step, key, value])
        if self._tb is not None:
            for key, value in metrics.items():
                self._tb.add_scalar(key, float(value), step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def make_context_spec(cfg: DictConfig) -> ContextSpec:
    c = to_container(cfg)
    return ContextSpec(
        kind=c.get("kind", "sim_state"),
        camera_names=tuple(c.get("camera_names", ("corner", "corner2"))),
        image_size=int(c.get("image_size", 64)),
        encoder=c.get("encoder", "offline"),
        encoder_kwargs=dict(c.get("encoder_kwargs") or {}),
    )


def make_chunk_dataset(
    data_dir: str | Path, spec: ContextSpec, *, chunk_size: int, seed: int, cache_dir: str | Path | None = None,
    progress: bool = True,
) -> ChunkDataset:
    """A chunk sampler whose context matches ``spec`` (building the feature cache for images once)."""
    if spec.kind == "sim_state":
        return ChunkDataset(data_dir, chunk_size=chunk_size, context="sim_state", seed=seed)
    from edar_rl.data.format import EdarDataset
    from edar_rl.vision import build_feature_cache

    dataset = EdarDataset(data_dir)
    encoder = spec.image_encoder
    cache_dir = Path(cache_dir) if cache_dir else Path(data_dir) / "features" / encoder.name
    cache = build_feature_cache(dataset.frames, encoder, cache_dir, progress=progress)
    return ChunkDataset(dataset, chunk_size=chunk_size, context="tokens", token_cache=cache.tokens, seed=seed)


def sample_batch(ds: ChunkDataset, spec: ContextSpec, batch_size: int, gen: torch.Generator) -> Any:
    """One training batch with context tokens and the normalised state under ``STATE_NORM_KEY``."""
    batch = prepare_context(ds.sample(batch_size, generator=gen), spec)
    batch.set(K.STATE_NORM_KEY, batch.get(K.STATE_KEY))  # ChunkDataset normalises STATE_KEY
    return batch


def context_shape(ds: ChunkDataset, spec: ContextSpec) -> tuple[int, int]:
    """``(N, D)`` of the context tokens a batch of ``ds`` carries after :func:`prepare_context`."""
    probe = sample_batch(ds, spec, 2, torch.Generator().manual_seed(0))
    n, d = probe.get(K.VISUAL_TOKENS_KEY).shape[-2:]
    return int(n), int(d)


def make_edar(model_cfg: DictConfig, *, action_dim: int, chunk_size: int, context_tokens: tuple[int, int]) -> EDAR:
    m = to_container(model_cfg)
    cfg = EDARConfig.from_preset(
        m.get("preset", "cpu_small"),
        variant=m.get("variant", "edar"),
        action_dim=action_dim,
        chunk_size=chunk_size,
        context_dim=context_tokens[1],
        num_context_tokens=context_tokens[0],
        latent_dim=m.get("latent_dim"),
        num_latent_tokens=int(m.get("num_latent_tokens", 4)),
        decoder_mask=m.get("decoder_mask", "appendix_a"),
    )
    return EDAR(cfg)


class _Snapshot:
    """A state dict already gathered, behind the ``state_dict()`` that ``save_training_state`` calls."""

    def __init__(self, state: dict[str, Any]) -> None:
        self._state = state

    def state_dict(self) -> dict[str, Any]:
        return self._state


def make_instruction_config(policy_cfg: DictConfig) -> dict[str, Any]:
    return dict(to_container(policy_cfg).get("instruction") or {"kind": "hashed", "dim": 64})


def write_json(path: str | Path, obj: Any) -> None:
    from edar_rl.checkpoint import atomic_write_json

    atomic_write_json(path, obj)


class Timer:
    """Wall-clock seconds since construction, for ``time/`` metrics."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.start


def read_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())


def run_training(
    *,
    model: torch.nn.Module,
    loss_fn: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    next_batch,
    steps: int,
    out_dir: Path,
    generators: dict[str, torch.Generator],
    logger_cfg: DictConfig,
    desc: str,
    grad_clip: float | None = None,
    distributed=None,
    seed: int = 0,
    periodic_eval=None,
    eval_every: int = 0,
) -> dict[str, float]:
    """The training loop both stages share: resume, ``update`` closure, metrics, periodic state.

    Resumes from ``out_dir/training_state`` when it exists (model, optimiser,
    scheduler, step and RNG, so the run continues identically), logs ``train/*``
    and ``time/*`` every ``log_every`` steps, and writes the resumable state every
    ``checkpoint_every`` steps and at the end. Returns the last logged metrics.

    With ``distributed`` (an :class:`edar_rl.distributed.DistributedContext` of a torchrun job)
    ``loss_fn`` is the DDP/FSDP-wrapped loss, metrics are averaged over ranks, only rank 0 writes
    the state (the unwrapped model's full state dict), metrics and the progress bar, and every
    rank's generators are saved so that a resumed job continues identically (``seed`` re-seeds a
    rank that has none).

    ``periodic_eval(step) -> {name: value}``, when given, runs every ``eval_every`` steps on
    rank 0 (the model in eval mode, restored to train mode after) and is logged under ``eval/``.
    """
    from tqdm.auto import tqdm

    from edar_rl import distributed as D
    from edar_rl.training import TRAINING_STATE_DIR, load_training_state, save_training_state

    ctx = distributed or D.DistributedContext()
    state_model, state_optim = D.training_state_views(model, optimizer, ctx)
    state_dir = Path(out_dir) / TRAINING_STATE_DIR
    start = 0
    resume = state_dir.exists()
    D.barrier()  # every rank has looked before rank 0 can write a state
    if resume:
        start = load_training_state(state_dir, model=state_model, optimizer=state_optim, scheduler=scheduler,
                                    generators=generators)["step"]
        D.load_rank_generators(state_dir, generators, ctx, seed=seed, step=start)
        logger.info("%s: resuming from step %d (%s)", desc, start, state_dir)
    log = MetricLogger(out_dir, tensorboard=bool(logger_cfg.tensorboard), resume=start > 0) if ctx.is_main else None
    timer = Timer()

    def update(batch) -> dict[str, torch.Tensor]:
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        optimizer.step()
        scheduler.step()
        return {**{k: v.detach() for k, v in out.items()}, "loss": total.detach()}

    def save(step: int) -> None:
        if not ctx.is_distributed:
            save_training_state(state_dir, model=model, optimizer=optimizer, scheduler=scheduler, step=step,
                                generators=generators)
            return
        # FSDP gathers the full state on every rank (a collective); only rank 0 writes it.
        snapshot = _Snapshot(state_model.state_dict()), _Snapshot(state_optim.state_dict())
        if ctx.is_main:
            save_training_state(state_dir, model=snapshot[0], optimizer=snapshot[1], scheduler=scheduler,
                                step=step, generators=generators)
        D.save_rank_generators(state_dir, generators, ctx)
        D.barrier()

    model.train()
    last: dict[str, float] = {}
    bar = tqdm(range(start, steps), initial=start, total=steps, desc=desc,
               disable=not logger_cfg.progress or not ctx.is_main)
    for step in bar:
        metrics = update(next_batch())
        done = step + 1
        if done % int(logger_cfg.log_every) == 0 or done == steps:
            metrics = ctx.all_reduce_mean(metrics)
            last = {f"train/{k}": float(v) for k, v in metrics.items()}
            last["train/lr"] = scheduler.get_last_lr()[0]
            last["time/seconds"] = timer()
            if log is not None:
                log.log(done, last)
            bar.set_postfix(loss=f"{last['train/loss']:.4f}")
        if periodic_eval is not None and eval_every > 0 and done % eval_every == 0 and ctx.is_main:
            model.eval()
            scores = {f"eval/{k}": float(v) for k, v in periodic_eval(done).items()}
            model.train()
            if log is not None:
                log.log(done, scores)
            last.update(scores)
        if done % int(logger_cfg.checkpoint_every) == 0 and done < steps:
            save(done)
    save(steps)
    if log is not None:
        log.close()
    model.eval()
    return last
