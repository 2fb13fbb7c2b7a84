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
from tqdm.auto import tqdm

from edar_rl.objectives import EDARLoss, make_edar_optimizer
from edar_rl.training import TRAINING_STATE_DIR, load_training_state, save_training_state
from recipes.utils import (
    MetricLogger,
    Timer,
    context_shape,
    make_chunk_dataset,
    make_context_spec,
    make_edar,
    sample_batch,
    seed_everything,
    to_container,
    write_json,
)

logger = logging.getLogger(__name__)


def main(cfg: DictConfig) -> dict[str, Any]:
    """Train EDAR; returns a summary (final losses, paths)."""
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
    o = cfg.optim
    optim, sched = make_edar_optimizer(edar, total_steps=int(o.steps), lr=float(o.lr), final_lr=float(o.final_lr),
                                       betas=tuple(o.betas))
    gen = torch.Generator().manual_seed(int(cfg.seed))

    state_dir = out_dir / TRAINING_STATE_DIR
    start = 0
    if state_dir.exists():
        start = load_training_state(state_dir, model=edar, optimizer=optim, scheduler=sched,
                                    generators={"data": gen})["step"]
        logger.info("resuming stage 1 from step %d (%s)", start, state_dir)
    log = MetricLogger(out_dir, tensorboard=bool(cfg.logger.tensorboard), resume=start > 0)
    timer = Timer()

    def update(batch) -> dict[str, torch.Tensor]:
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        sched.step()
        return {**{k: v.detach() for k, v in out.items()}, "loss": total.detach()}

    edar.train()
    last: dict[str, float] = {}
    bar = tqdm(range(start, int(o.steps)), initial=start, total=int(o.steps), desc="train-edar",
               disable=not cfg.logger.progress)
    for step in bar:
        metrics = update(sample_batch(ds, spec, int(o.batch_size), gen))
        done = step + 1
        if done % int(cfg.logger.log_every) == 0 or done == int(o.steps):
            last = {f"train/{k}": float(v) for k, v in metrics.items()}
            last["train/lr"] = sched.get_last_lr()[0]
            last["time/seconds"] = timer()
            log.log(done, last)
            bar.set_postfix(loss=f"{last['train/loss']:.4f}")
        if done % int(cfg.logger.checkpoint_every) == 0 and done < int(o.steps):
            save_training_state(state_dir, model=edar, optimizer=optim, scheduler=sched, step=done,
                                generators={"data": gen})
    log.close()
    edar.eval()
    edar.save_pretrained(
        out_dir / "edar",
        metadata={
            "normalization": ds.normalizer.to_dict(),
            "context": spec.to_dict(),
            "dataset": str(Path(cfg.data.dir).resolve()),
            "train_config": to_container(cfg),
            "steps": int(o.steps),
        },
    )
    save_training_state(state_dir, model=edar, optimizer=optim, scheduler=sched, step=int(o.steps),
                        generators={"data": gen})
    summary = {"edar_dir": str(out_dir / "edar"), "steps": int(o.steps), **last}
    write_json(out_dir / "summary.json", summary)
    return summary
