"""Stage 2: train the flow-matching policy in EDAR's latent space (EDAR frozen), or a baseline.

Command::

    edar-rl train-policy data.dir=data/demo edar_dir=runs/edar/edar out_dir=runs/policy
    edar-rl train-policy policy.interface=raw_chunk data.dir=data/demo out_dir=runs/raw   # raw-action baseline
    edar-rl train-policy policy.interface=action_only_latent edar_dir=runs/vae/edar ...    # action-only latents

The three interfaces share the backbone, the data, the conditioning and the
budget; only the target differs: EDAR latents ``Z_t = f_θ(A_t, X_t)``, the raw
normalised chunk, or an action-only EDAR's latents. Targets are normalised with
statistics fitted on the training data (stored in the policy) so that flow
matching from ``N(0, I)`` sees unit-scale targets. The result is a
self-contained agent folder ``out_dir/agent`` (policy + frozen EDAR + context
spec + normalisation) that :class:`edar_rl.agent.Agent` loads. The training
itself is :func:`edar_rl.trainer.train_policy`; this script builds its arguments
from the config.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from edar_rl import distributed as D
from edar_rl.context import ContextSpec
from edar_rl.data.training_batches import make_chunk_dataset
from edar_rl.errors import ConfigError
from edar_rl.modules import EDAR
from edar_rl.trainer import MetaWorldPeriodicEval, seed_everything, train_policy

from .utils import ema_decay, logger_kwargs, make_context_spec, make_instruction_config, to_container, training_options

logger = logging.getLogger(__name__)


def main(cfg: DictConfig) -> dict[str, Any]:
    """Train the stage-2 policy; ``distributed=ddp|fsdp`` under torchrun as in ``train_edar``."""
    dctx = D.init_distributed(str(cfg.get("distributed", "none")), device=cfg.get("device", "auto"))
    seed_everything(int(cfg.seed))
    interface = str(cfg.policy.interface)
    edar = None
    if interface != "raw_chunk":
        if not cfg.get("edar_dir"):
            raise ConfigError(f"policy.interface={interface} needs edar_dir=",
                              hint="pass the stage-1 output (e.g. edar_dir=runs/edar/edar), or policy.interface=raw_chunk",
                              key="edar_dir")
        edar = EDAR.from_pretrained(cfg.edar_dir).eval().requires_grad_(False)  # train_policy moves it
        spec = ContextSpec.from_dict(edar.metadata["context"])
        # state_extra shapes only the policy's state input (EDAR never reads it): stage 2's config decides
        spec = dataclasses.replace(spec, state_extra=make_context_spec(cfg.context).state_extra)
        if interface == "latent" and edar.config.variant == "action_only":
            logger.warning("interface=latent with an action_only EDAR: use interface=action_only_latent to label it.")
    else:
        spec = make_context_spec(cfg.context, cfg.data.dir)
    ds = make_chunk_dataset(cfg.data.dir, spec, chunk_size=int(cfg.data.chunk_size), seed=int(cfg.seed),
                            cache_root=cfg.data.get("cache_dir"), progress=bool(cfg.logger.progress),
                            device=dctx.device)
    p, o = cfg.policy, cfg.policy_optim
    ev = to_container(cfg.get("periodic_eval") or {})
    periodic = None
    if int(ev.get("every", 0)) > 0:
        periodic = MetaWorldPeriodicEval(
            Path(cfg.out_dir) / "periodic_eval", tasks=list(ev.get("tasks") or ds.meta.tasks),
            episodes_per_task=int(ev.get("episodes_per_task", 2)), seed=int(ev.get("seed", 1000)),
            max_episode_steps=int(ev.get("max_episode_steps", 500)), device=dctx.device,
        )
    # the attention layout and size overrides of the preset, e.g. {hidden_dim: 64}
    backbone = {"attention": str(p.get("attention", "prefix")), "conditioning": str(p.get("conditioning", "tokens")),
                **(to_container(p).get("backbone") or {})}
    return train_policy(
        ds, context=spec, out_dir=cfg.out_dir, edar=edar, interface=interface, preset=str(p.preset),
        backbone=backbone, num_inference_steps=int(p.num_inference_steps), instruction=make_instruction_config(p),
        n_exec=int(p.n_exec), steps=int(o.steps), batch_size=int(o.batch_size), lr=float(o.lr),
        final_lr=float(o.final_lr), betas=tuple(o.betas), weight_decay=float(o.weight_decay),
        stats_samples=int(p.get("stats_samples", 4096)),
        target_statistics=str(p.get("target_statistics", "per_dimension")), seed=int(cfg.seed), distributed=dctx,
        periodic_eval=periodic, eval_every=int(ev.get("every", 0)), **logger_kwargs(cfg.logger),
        **training_options(o, key="policy_optim"), device=dctx.device,
        time_sampling=str(p.get("time_sampling", "uniform")), ema_decay=ema_decay(o),
        state_noise=float(o.get("state_noise", 0.0)),
    )
