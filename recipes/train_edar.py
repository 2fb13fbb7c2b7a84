"""Stage 1: learn EDAR from a demonstration dataset.

Command::

    edar-rl train-edar data.dir=data/demo out_dir=runs/edar            # CPU preset
    edar-rl train-edar --config train_edar_toy data.dir=...            # minutes on CPU
    edar-rl train-edar +paper=metaworld context=images ...             # the paper's recipe (GPU)
    edar-rl train-edar ... device=cpu                                  # device: auto (default) | cpu | cuda | cuda:N

Writes ``out_dir/edar`` (safetensors + JSON, with the dataset's normalisation
statistics and the context spec), ``metrics/`` (TorchRL CSV logs), TensorBoard logs,
and a resumable ``training_state`` every ``logger.checkpoint_every`` steps: a killed
run started again with the same command continues where it stopped and ends
with exactly the weights of an uninterrupted run. The training itself is
:func:`edar_rl.trainer.train_edar`; this script builds its arguments from the config.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig

from edar_rl import distributed as D
from edar_rl.data.training_batches import context_shape, make_chunk_dataset
from edar_rl.trainer import seed_everything, train_edar

from .utils import logger_kwargs, make_context_spec, make_edar, to_container, training_options


def main(cfg: DictConfig) -> dict[str, Any]:
    """Train EDAR; returns a summary (final losses, paths).

    ``distributed=ddp|fsdp`` under torchrun trains data parallel (see :mod:`edar_rl.distributed`)::

        torchrun --standalone --nproc_per_node=4 -m edar_rl.cli train-edar distributed=ddp data.dir=... out_dir=...
    """
    dctx = D.init_distributed(str(cfg.get("distributed", "none")), device=cfg.get("device", "auto"))
    seed_everything(int(cfg.seed))
    spec = make_context_spec(cfg.context, cfg.data.dir)
    ds = make_chunk_dataset(cfg.data.dir, spec, chunk_size=int(cfg.data.chunk_size), seed=int(cfg.seed),
                            cache_root=cfg.data.get("cache_dir"), progress=bool(cfg.logger.progress),
                            device=dctx.device)
    edar = make_edar(cfg.model, action_dim=ds.normalizer.features["action"].dim, chunk_size=ds.chunk_size,
                     context_tokens=context_shape(ds, spec))
    o = cfg.optim
    return train_edar(
        edar, ds, context=spec, out_dir=cfg.out_dir, steps=int(o.steps), batch_size=int(o.batch_size),
        lr=float(o.lr), final_lr=float(o.final_lr), betas=tuple(o.betas), effect_weight=float(cfg.model.effect_weight),
        latent_noise=float(cfg.model.get("latent_noise", 0.0)),
        seed=int(cfg.seed), distributed=dctx, metadata={"train_config": to_container(cfg)}, **logger_kwargs(cfg.logger),
        **training_options(o), device=dctx.device,
    )
