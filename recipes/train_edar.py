"""Stage 1: learn EDAR from a demonstration dataset.

Command::

    edar-rl train-edar data.dir=data/demo out_dir=runs/edar            # CPU preset
    edar-rl train-edar --config train_edar_toy data.dir=...            # minutes on CPU
    edar-rl train-edar +paper=metaworld context=images ...             # the paper's recipe (GPU)

Writes ``out_dir/edar`` (safetensors + JSON, with the dataset's normalisation
statistics and the context spec), ``metrics.csv``, TensorBoard logs, and a
resumable ``training_state`` every ``logger.checkpoint_every`` steps: a killed
run started again with the same command continues where it stopped and ends
with exactly the weights of an uninterrupted run.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from edar_rl import distributed as D
from edar_rl.modules import EDAR
from edar_rl.objectives import EDARLoss, make_edar_optimizer
from recipes.utils import (
    context_shape,
    make_chunk_dataset,
    make_context_spec,
    make_edar,
    run_training,
    sample_batch,
    seed_everything,
    to_container,
    write_json,
)

logger = logging.getLogger(__name__)


def main(cfg: DictConfig) -> dict[str, Any]:
    """Train EDAR; returns a summary (final losses, paths).

    ``distributed=ddp|fsdp`` under torchrun trains data parallel (see :mod:`edar_rl.distributed`)::

        torchrun --standalone --nproc_per_node=4 -m edar_rl.cli train-edar distributed=ddp data.dir=... out_dir=...
    """
    dctx = D.init_distributed(str(cfg.get("distributed", "none")))
    seed_everything(int(cfg.seed))
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = make_context_spec(cfg.context)
    ds = make_chunk_dataset(cfg.data.dir, spec, chunk_size=int(cfg.data.chunk_size), seed=int(cfg.seed),
                            progress=bool(cfg.logger.progress))
    action_dim = ds.normalizer.features["action"].dim
    edar = make_edar(cfg.model, action_dim=action_dim, chunk_size=ds.chunk_size,
                     context_tokens=context_shape(ds, spec))
    loss_fn = EDARLoss(edar, effect_weight=float(cfg.model.effect_weight))
    # Wrapped before the optimiser is built (FSDP replaces the parameters); same init on every rank.
    train_loss = D.wrap_model(loss_fn, dctx.strategy, context=dctx)
    if dctx.rank > 0:
        torch.manual_seed(D.rank_seed(int(cfg.seed), dctx.rank))
    o = cfg.optim
    optim, sched = make_edar_optimizer(edar, total_steps=int(o.steps), lr=float(o.lr), final_lr=float(o.final_lr),
                                       betas=tuple(o.betas))
    gen = torch.Generator().manual_seed(D.rank_seed(int(cfg.seed), dctx.rank))

    def next_batch():
        batch = sample_batch(ds, spec, int(o.batch_size), gen)
        return batch if dctx.device.type == "cpu" else batch.to(dctx.device)

    last = run_training(
        model=edar, loss_fn=train_loss, optimizer=optim, scheduler=sched, next_batch=next_batch,
        steps=int(o.steps), out_dir=out_dir, generators={"data": gen}, logger_cfg=cfg.logger, desc="train-edar",
        distributed=dctx, seed=int(cfg.seed),
    )
    final = D.export_module(edar, dctx, lambda: EDAR(edar.config))
    summary = {"edar_dir": str(out_dir / "edar"), "steps": int(o.steps), **last}
    if not dctx.is_main:
        D.barrier()  # rank 0 writes the checkpoint
        return summary
    final.save_pretrained(
        out_dir / "edar",
        metadata={
            "normalization": ds.normalizer.to_dict(),
            "context": spec.to_dict(),
            "dataset": str(Path(cfg.data.dir).resolve()),
            "train_config": to_container(cfg),
            "steps": int(o.steps),
        },
    )
    write_json(out_dir / "summary.json", summary)
    D.barrier()
    return summary
