"""Fine-tune a trained agent from its own rollouts: self-imitation or advantage-weighted flow matching.

Command::

    edar-rl finetune agent_dir=runs/policy/agent data.dir=data/metaworld out_dir=runs/finetune
    edar-rl finetune agent_dir=... data.dir=... out_dir=... method=awr          # the RL option
    edar-rl finetune agent_dir=... out_dir=... method=latent_sac                # online SAC in latent space
    edar-rl finetune --config finetune_toy agent_dir=... data.dir=... out_dir=...

Steps (each resumable: a rerun on the same ``out_dir`` continues):

1. roll the agent out through its env (``LatentActionTransform``) with a TorchRL
   ``Collector`` under ``ExplorationType.RANDOM`` into an on-disk replay buffer
   (``out_dir/rollouts``, or an existing buffer at ``rollouts.dir``), on goals
   ``rollouts.episode_offset, ...``, apart from the evaluation goals ``0, 1, ...``;
2. fine-tune the flow policy (EDAR stays frozen, the policy's target statistics fixed) on
   batches mixing rollouts and demonstrations (``demo_ratio`` of each batch):

   * ``method=self_imitation``: flow matching onto the latents of *successful* rollout
     episodes only;
   * ``method=awr``: advantage-weighted flow matching on all rollouts with a state-value
     critic trained on TorchRL TD(0) targets (``awr.critic_warmup`` critic-only steps first);

3. write ``out_dir/agent`` (the :meth:`~edar_rl.pipeline.Agent.save_pretrained` format),
   ``metrics/`` (TorchRL CSV logs) and ``summary.json``; with ``eval.enabled`` both the starting and the
   fine-tuned agent are evaluated on the same episodes (deterministic sampling) and the
   table goes to ``out_dir/results.md``.

``method=latent_sac`` is online RL instead (:mod:`edar_rl.recipes.latent_sac`): SAC steers the frozen
flow policy through its initial noise (DSRL), the policy's weights untouched; see ``latent_sac:``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torch import nn

from edar_rl import keys as K
from edar_rl.errors import ConfigError, UserFileNotFoundError
from edar_rl.finetune import (
    DEMO_BATCH_KEY,
    ROLLOUT_BATCH_KEY,
    AdvantageWeightedFlowLoss,
    MixedFinetuneLoss,
    collect_rollouts,
    load_rollout_buffer,
    make_value_operator,
    rollout_summary,
    sampling_buffer,
    split_batch_size,
    successful_transitions,
)
from edar_rl.objectives.flow_matching import FlowMatchingLoss
from edar_rl.pipeline import Agent, TargetBuilder, make_chunk_dataset, sample_batch
from edar_rl.policies.latent_flow import default_out_key
from edar_rl.trainer import Trainer, seed_everything

from .utils import logger_kwargs, to_container, write_json

logger = logging.getLogger(__name__)

_METHODS = ("self_imitation", "awr", "latent_sac")


def _rollouts(cfg: DictConfig, agent: Agent, out_dir: Path):
    r = cfg.rollouts
    rollout_dir = Path(r.dir) if r.get("dir") else out_dir / "rollouts"
    if r.get("dir") and not bool(r.get("collect", True)):
        return load_rollout_buffer(rollout_dir)
    return collect_rollouts(
        agent,
        list(to_container(r)["tasks"]),
        episodes_per_task=int(r.episodes_per_task),
        out_dir=rollout_dir,
        max_episode_steps=int(r.max_episode_steps),
        seed=int(r.seed),
        episode_offset=int(r.episode_offset),
        exploration=str(r.exploration),
    )


def _evaluate(cfg: DictConfig, agent_dir: Path, out_dir: Path) -> dict[str, Any]:
    from . import evaluate

    ev = {**to_container(cfg.eval), "agent_dir": str(agent_dir), "out_dir": str(out_dir)}
    ev.pop("enabled", None)
    summary = evaluate.main(OmegaConf.create(ev))
    return {k: v for k, v in summary.items() if k != "episodes"}


def main(cfg: DictConfig) -> dict[str, Any]:
    seed_everything(int(cfg.seed))
    method = str(cfg.method)
    if method not in _METHODS:
        raise ConfigError(f"method must be one of {_METHODS}, got {method!r}", hint="pass one of them", key="method")
    if method == "latent_sac":
        from .latent_sac import main as latent_sac_main

        return latent_sac_main(cfg)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    agent_dir = Path(cfg.agent_dir)
    if not agent_dir.exists():
        raise UserFileNotFoundError(f"agent_dir={agent_dir} does not exist",
                                    hint="pass the `agent` folder of train-policy")
    agent = Agent.from_pretrained(agent_dir)
    policy = agent.policy
    target_key = default_out_key(policy.interface)

    # 1. rollouts
    buffer, manifest = _rollouts(cfg, agent, out_dir)
    data = buffer[:]
    per_task = rollout_summary(data, manifest["tasks"])
    logger.info("rollouts: %s", {t: f"{v['successes']}/{v['episodes']}" for t, v in per_task.items()})
    train_data = successful_transitions(data) if method == "self_imitation" else data
    gen = torch.Generator().manual_seed(int(cfg.seed) + 7)
    o = cfg.optim
    n_roll, n_demo = split_batch_size(int(o.batch_size), float(cfg.demo_ratio),
                                      rollouts_available=train_data.batch_size.numel() > 0)
    if n_roll == 0 and float(cfg.demo_ratio) < 1.0:
        logger.warning("no %s rollout transitions to train on (0 successful episodes?): fine-tuning on the "
                       "demonstrations only.", "successful" if method == "self_imitation" else "")
    rollout_rb = sampling_buffer(train_data.to_tensordict(), gen) if n_roll else None

    # 2. demonstrations, with the targets of stage 2
    ds = None
    demo_loss = None
    if n_demo:
        if not cfg.data.get("dir"):
            raise ConfigError("demo_ratio > 0 needs data.dir=", hint="pass the demonstrations the agent was trained on, "
                              "or demo_ratio=0", key="data.dir")
        ds = make_chunk_dataset(cfg.data.dir, agent.context, chunk_size=agent.chunk_size, seed=int(cfg.seed),
                                progress=bool(cfg.logger.progress))
        table = agent.instruction_encoder().encode(list(ds.instructions)).float()
        targets = TargetBuilder(policy.interface, agent.edar, table)
        demo_loss = FlowMatchingLoss(policy)
        demo_loss.set_keys(target=target_key, state=K.STATE_NORM_KEY)

    if method == "self_imitation":
        rollout_loss = FlowMatchingLoss(policy)
        rollout_loss.set_keys(target=target_key, state=K.STATE_NORM_KEY)
        value = None
    else:
        a = cfg.awr
        value = make_value_operator(policy, hidden=int(a.value_hidden))
        rollout_loss = AdvantageWeightedFlowLoss(policy, value, beta=float(a.beta), max_weight=float(a.max_weight),
                                                 gamma=float(a.gamma), reward_scale=float(a.reward_scale),
                                                 target_tau=float(a.target_tau))
        rollout_loss.set_keys(target=target_key)
        rollout_loss.make_value_estimator(str(a.value_estimator))
    loss_fn = MixedFinetuneLoss(rollout_loss, demo_loss)

    def next_batch(demos: bool = True) -> TensorDict:
        parts = {}
        if n_roll:
            parts[ROLLOUT_BATCH_KEY] = rollout_rb.sample(n_roll)
        if n_demo and demos:
            parts[DEMO_BATCH_KEY] = targets(sample_batch(ds, agent.context, n_demo, gen))
        return TensorDict(parts, batch_size=[])

    model = nn.ModuleDict({"policy": policy})
    if value is not None:
        # the target critic is training state too: a resumed run continues from the same one
        model.update({"value": value, "value_target": rollout_loss.target_value_network})
    generators = {"data": gen}
    if value is not None and n_roll and int(cfg.awr.critic_warmup) > 0:
        # The advantages of an untrained critic are noise: fit V first, the actor untouched.
        steps = int(cfg.awr.critic_warmup)
        critic_optim = torch.optim.AdamW(value.parameters(), lr=float(o.critic_lr))
        Trainer(
            model=value, loss_fn=lambda batch: rollout_loss.value_loss(batch[ROLLOUT_BATCH_KEY]),
            optimizer=critic_optim, scheduler=torch.optim.lr_scheduler.ConstantLR(critic_optim, 1.0, steps),
            next_batch=lambda: next_batch(demos=False), steps=steps, out_dir=out_dir / "critic_warmup",
            generators=generators, desc="finetune[critic warm-up]", grad_clip=1.0, **logger_kwargs(cfg.logger),
        ).train()
    groups = [{"params": list(policy.parameters()), "lr": float(o.lr)}]
    if value is not None:
        groups.append({"params": list(value.parameters()), "lr": float(o.critic_lr)})
    optim = torch.optim.AdamW(groups, betas=tuple(o.betas), weight_decay=float(o.weight_decay))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=max(int(o.steps), 1), eta_min=float(o.final_lr))
    last = Trainer(
        model=model, loss_fn=loss_fn, optimizer=optim, scheduler=sched, next_batch=next_batch,
        steps=int(o.steps), out_dir=out_dir, generators=generators, desc=f"finetune[{method}]", grad_clip=1.0,
        **logger_kwargs(cfg.logger),
    ).train()
    policy.eval()

    # 3. the new agent
    policy.metadata["finetune"] = {
        "method": method,
        "from_agent": str(agent_dir.resolve()),
        "demo_ratio": float(cfg.demo_ratio),
        "rollout_samples_per_batch": n_roll,
        "steps": int(o.steps),
        "rollout_tasks": manifest["tasks"],
    }
    new_dir = agent.save_pretrained(out_dir / "agent")
    summary: dict[str, Any] = {
        "agent_dir": str(new_dir),
        "method": method,
        "rollouts": per_task,
        "rollout_transitions": int(data.batch_size.numel()),
        "train_transitions": int(train_data.batch_size.numel()),
        "rollout_per_batch": n_roll,
        "demo_per_batch": n_demo,
        **last,
    }
    if bool(cfg.eval.get("enabled", False)):
        summary["eval"] = {
            "start": _evaluate(cfg, agent_dir, out_dir / "eval_start"),
            "finetuned": _evaluate(cfg, new_dir, out_dir / "eval_finetuned"),
        }
        (out_dir / "results.md").write_text(results_markdown(summary, list(to_container(cfg.eval)["tasks"])))
    write_json(out_dir / "summary.json", summary)
    return summary


def results_markdown(summary: dict[str, Any], tasks: list[str]) -> str:
    """Starting vs fine-tuned success per task (same evaluation episodes)."""
    lines = [f"# finetune ({summary['method']})", "", "| agent | " + " | ".join(tasks) + " | mean |",
             "|---|" + "---:|" * (len(tasks) + 1)]
    for name in ("start", "finetuned"):
        per_task = summary["eval"][name]["per_task"]
        rates = [per_task[t]["success_rate"] for t in tasks]
        lines.append(f"| {name} | " + " | ".join(f"{100 * r:.0f}%" for r in rates)
                     + f" | {100 * sum(rates) / len(rates):.1f}% |")
    return "\n".join(lines) + "\n"
