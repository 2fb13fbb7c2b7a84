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
spec + normalisation) that :class:`edar_rl.pipeline.Agent` loads.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from edar_rl import distributed as D
from edar_rl import keys as K
from edar_rl.modules import EDAR
from edar_rl.objectives.flow_matching import FlowMatchingLoss
from edar_rl.pipeline import Agent, ContextSpec, make_instruction_encoder
from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy
from recipes.utils import (
    context_shape,
    make_chunk_dataset,
    make_context_spec,
    make_instruction_config,
    run_training,
    sample_batch,
    seed_everything,
    write_json,
)

logger = logging.getLogger(__name__)


class TargetBuilder:
    """Adds the regression target and the instruction embedding to a chunk batch."""

    def __init__(self, interface: str, edar: EDAR | None, instruction_table: torch.Tensor) -> None:
        self.interface, self.edar, self.table = interface, edar, instruction_table
        self.key = K.ACTION_CHUNK_KEY if interface == "raw_chunk" else K.LATENT_KEY

    @torch.no_grad()
    def __call__(self, batch):
        batch.set(K.INSTRUCTION_EMBEDDING_KEY, self.table[batch.get(K.TASK_KEY).long().reshape(-1)])
        if self.edar is not None:
            ctx = batch.get(K.VISUAL_TOKENS_KEY) if self.edar.config.encoder_context else None
            batch.set(K.LATENT_KEY, self.edar.encode(batch.get(K.ACTION_CHUNK_KEY), ctx))
        return batch


def main(cfg: DictConfig) -> dict[str, Any]:
    """Train the stage-2 policy; ``distributed=ddp|fsdp`` under torchrun as in ``train_edar``."""
    dctx = D.init_distributed(str(cfg.get("distributed", "none")))
    seed_everything(int(cfg.seed))
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    interface = str(cfg.policy.interface)
    edar = None
    if interface != "raw_chunk":
        if not cfg.get("edar_dir"):
            raise ValueError(f"policy.interface={interface} needs edar_dir= (the stage-1 output, e.g. runs/edar/edar).")
        edar = EDAR.from_pretrained(cfg.edar_dir).eval().requires_grad_(False)
        spec = ContextSpec.from_dict(edar.metadata["context"])
        if interface == "latent" and edar.config.variant == "action_only":
            logger.warning("interface=latent with an action_only EDAR: use interface=action_only_latent to label it.")
    else:
        spec = make_context_spec(cfg.context)
    ds = make_chunk_dataset(cfg.data.dir, spec, chunk_size=int(cfg.data.chunk_size), seed=int(cfg.seed),
                            progress=bool(cfg.logger.progress))
    action_dim = ds.normalizer.features["action"].dim
    if edar is not None and (edar.config.chunk_size != ds.chunk_size or edar.config.action_dim != action_dim):
        raise ValueError(
            f"EDAR at {cfg.edar_dir} was trained on chunks of {edar.config.chunk_size}x{edar.config.action_dim}, "
            f"but the dataset gives {ds.chunk_size}x{action_dim}; set data.chunk_size to match or retrain EDAR."
        )
    instruction = make_instruction_config(cfg.policy)
    encoder = make_instruction_encoder(**instruction)
    table = encoder.encode(list(ds.instructions)).float()  # (num_tasks, E), instructions repeat per task
    targets = TargetBuilder(interface, edar, table)

    n_ctx, d_ctx = context_shape(ds, spec)
    tokens, token_dim = ((ds.chunk_size, action_dim) if interface == "raw_chunk"
                         else (edar.config.num_latent_tokens, edar.config.latent_dim))
    backbone = FlowBackboneConfig.from_preset(
        str(cfg.policy.preset), num_tokens=tokens, token_dim=token_dim, context_dim=d_ctx,
        num_context_tokens=n_ctx, state_dim=ds.normalizer.features["state"].dim, instruction_dim=table.shape[-1],
        attention=str(cfg.policy.get("attention", "prefix")),
        **dict(cfg.policy.get("backbone") or {}),  # size overrides of the preset, e.g. {hidden_dim: 64}
    )
    policy = LatentFlowPolicy(backbone, interface=interface, num_inference_steps=int(cfg.policy.num_inference_steps))
    gen = torch.Generator().manual_seed(int(cfg.seed) + 1)
    fit = targets(sample_batch(ds, spec, int(cfg.policy.get("stats_samples", 4096)), gen))
    policy.fit_target_statistics(fit.get(targets.key))

    loss_fn = FlowMatchingLoss(policy)
    loss_fn.set_keys(target=targets.key, state=K.STATE_NORM_KEY)
    # Wrapped before the optimiser is built (FSDP replaces the parameters). Every rank fitted the
    # same target statistics from the same sample; from here on each samples its own batches.
    train_loss = D.wrap_model(loss_fn, dctx.strategy, context=dctx)
    if dctx.rank > 0:
        torch.manual_seed(D.rank_seed(int(cfg.seed), dctx.rank))
        gen.manual_seed(D.rank_seed(int(cfg.seed) + 1, dctx.rank))
    if dctx.device.type != "cpu":
        targets.table = table.to(dctx.device)
        if edar is not None:
            edar.to(dctx.device)
    o = cfg.policy_optim
    optim = torch.optim.AdamW(policy.parameters(), lr=float(o.lr), betas=tuple(o.betas),
                              weight_decay=float(o.weight_decay))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=int(o.steps), eta_min=float(o.final_lr))

    def next_batch():
        batch = sample_batch(ds, spec, int(o.batch_size), gen)
        return targets(batch if dctx.device.type == "cpu" else batch.to(dctx.device))

    ev = cfg.get("periodic_eval") or {}

    def periodic_eval(step: int) -> dict[str, float]:
        # Deterministic rollouts of the current weights on a few fixed episodes, in-process.
        from edar_rl.eval.metaworld import evaluate_metaworld
        from edar_rl.pipeline import AgentEnvFactory, AgentPolicyFactory

        snapshot = out_dir / "periodic_eval" / f"step_{step:07d}"
        Agent(policy, edar, context=spec, normalization=ds.normalizer, instruction=instruction,
              n_exec=int(cfg.policy.n_exec), chunk_size=ds.chunk_size, action_dim=action_dim,
              ).save_pretrained(snapshot / "agent")
        horizon = int(ev.get("max_episode_steps", 500))
        summary = evaluate_metaworld(
            AgentEnvFactory(str(snapshot / "agent"), max_episode_steps=horizon),
            policy_factory=AgentPolicyFactory(str(snapshot / "agent")),
            tasks=list(ev.get("tasks") or ds.meta.tasks), episodes_per_task=int(ev.get("episodes_per_task", 2)),
            seed=int(ev.get("seed", 1000)), max_steps=horizon // int(cfg.policy.n_exec) + 1, num_workers=0,
            out_dir=snapshot / "eval",
        )
        policy.train()
        return {"success_rate": summary["task_mean"]}

    last = run_training(
        model=policy, loss_fn=train_loss, optimizer=optim, scheduler=sched, next_batch=next_batch,
        steps=int(o.steps), out_dir=out_dir, generators={"data": gen}, logger_cfg=cfg.logger,
        desc=f"train-policy[{interface}]", grad_clip=1.0, distributed=dctx, seed=int(cfg.seed),
        periodic_eval=periodic_eval if int(ev.get("every", 0)) > 0 else None, eval_every=int(ev.get("every", 0)),
    )
    policy = D.export_module(policy, dctx, lambda: LatentFlowPolicy(
        backbone, interface=interface, num_inference_steps=int(cfg.policy.num_inference_steps)))
    summary = {"agent_dir": str(out_dir / "agent"), "interface": interface, "steps": int(o.steps), **last}
    if not dctx.is_main:
        D.barrier()  # rank 0 writes the agent
        return summary
    agent = Agent(policy, edar, context=spec, normalization=ds.normalizer, instruction=instruction,
                  n_exec=int(cfg.policy.n_exec), chunk_size=ds.chunk_size, action_dim=action_dim)
    agent.save_pretrained(out_dir / "agent")
    write_json(out_dir / "summary.json", summary)
    D.barrier()
    return summary
