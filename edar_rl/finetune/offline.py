"""Fine-tuning a trained agent offline on its own rollouts (and its demonstrations).

:func:`finetune_from_rollouts` is what ``edar-rl finetune method=self_imitation|awr`` runs after
it has collected (or loaded) the rollouts: the flow policy is trained, EDAR frozen and the
policy's target statistics fixed, on batches that mix rollout transitions with demonstration
chunks (``demo_ratio`` of each batch), and the result is saved as a new agent folder.

* ``method="self_imitation"``: flow matching onto the latents of *successful* rollout episodes;
* ``method="awr"``: advantage-weighted flow matching on every rollout with a state-value critic
  on TorchRL TD targets (``critic_warmup`` critic-only steps first: the advantages of an untrained
  critic are noise).

Examples:
    >>> from edar_rl.finetune import collect_rollouts, finetune_from_rollouts  # doctest: +SKIP
    >>> buffer, manifest = collect_rollouts(agent, ["reach-v3"], episodes_per_task=10, out_dir="runs/ft/rollouts")
    >>> summary = finetune_from_rollouts(agent, buffer[:], manifest, method="awr", out_dir="runs/ft",
    ...                                  data_dir="data/metaworld", steps=500)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from edar_rl import keys as K
from edar_rl.devices import DeviceLike, fused_optimizer, prepare_device, resolve_device, to_device
from edar_rl.errors import UserValueError
from edar_rl.finetune.awr import AdvantageWeightedFlowLoss, make_value_operator
from edar_rl.finetune.mixing import (
    DEMO_BATCH_KEY,
    ROLLOUT_BATCH_KEY,
    MixedFinetuneLoss,
    sampling_buffer,
    split_batch_size,
)
from edar_rl.agent import Agent
from edar_rl.data.training_batches import TargetBuilder, make_chunk_dataset, sample_batch
from edar_rl.finetune.rollouts import rollout_summary, successful_transitions
from edar_rl.objectives.flow_matching import FlowMatchingLoss
from edar_rl.policies.latent_flow import default_out_key
from edar_rl.trainer import Trainer

__all__ = ["OfflineMethod", "AWROptions", "finetune_from_rollouts"]

logger = logging.getLogger(__name__)

OfflineMethod = Literal["self_imitation", "awr"]
OFFLINE_METHODS: tuple[str, ...] = ("self_imitation", "awr")


@dataclass
class AWROptions:
    """The advantage-weighted option's critic and weighting (``awr:`` in the recipe config).

    Args:
        beta: temperature of ``exp(A / beta)``, in scaled-reward units.
        max_weight: clip of the advantage weights.
        gamma: discount per policy step (one executed chunk).
        reward_scale: factor on the chunk's summed reward.
        target_tau: Polyak rate of the target critic the TD targets bootstrap from.
        value_hidden: width of the state-value network.
        value_estimator: TorchRL value estimator (``td0`` works on shuffled transitions).
        critic_warmup: critic-only steps before the actor is weighted.
    """

    beta: float = 1.0
    max_weight: float = 20.0
    gamma: float = 0.95
    reward_scale: float = 0.01
    target_tau: float = 0.01
    value_hidden: int = 128
    value_estimator: str = "td0"
    critic_warmup: int = 200


def finetune_from_rollouts(
    agent: Agent,
    rollouts: TensorDictBase,
    manifest: dict[str, Any],
    *,
    method: OfflineMethod,
    out_dir: str | Path,
    data_dir: str | Path | None = None,
    seed: int = 0,
    demo_ratio: float = 0.5,
    steps: int = 500,
    batch_size: int = 64,
    lr: float = 1e-4,
    final_lr: float = 1e-5,
    critic_lr: float = 1e-3,
    betas: tuple[float, float] = (0.9, 0.99),
    weight_decay: float = 0.0,
    awr: AWROptions | None = None,
    source_dir: str | Path | None = None,
    log_every: int = 50,
    checkpoint_every: int = 500,
    tensorboard: bool = False,
    progress: bool = True,
    device: DeviceLike = "auto",
) -> dict[str, Any]:
    """Fine-tune ``agent``'s flow policy (in place) on ``rollouts`` mixed with its demonstrations.

    Resumable like every :class:`~edar_rl.trainer.Trainer` run: a rerun on the same ``out_dir``
    continues from ``out_dir/training_state``.

    Args:
        agent: the agent to fine-tune (its policy is trained in place; EDAR stays frozen).
        rollouts: the rollout transitions (``buffer[:]`` of :func:`~edar_rl.finetune.collect_rollouts`).
        manifest: the rollouts' manifest (its ``"tasks"`` name the rollout episodes' tasks).

    Keyword Args:
        method: ``"self_imitation"`` or ``"awr"``.
        out_dir: where the metrics, training state and the new ``agent`` folder go.
        data_dir: the demonstrations mixed in; needed when ``demo_ratio > 0``.
        seed: seed of the batch sampler.
        demo_ratio: share of each batch drawn from the demonstrations.
        steps, batch_size, lr, final_lr, critic_lr, betas, weight_decay: the optimisation (AdamW,
            cosine decay from ``lr`` to ``final_lr``; ``critic_lr`` for the AWR critic).
        awr: the AWR options (defaults: :class:`AWROptions`).
        source_dir: the folder ``agent`` was loaded from, recorded in the new agent's metadata.
        log_every, checkpoint_every, tensorboard, progress: the :class:`~edar_rl.trainer.Trainer`'s logging.
        device: where the fine-tuning runs (``"auto"``: the GPU when there is one); the agent is moved
            there (:meth:`~edar_rl.agent.Agent.to`), with the critic and the instruction table; the rollouts
            stay in host memory and each batch is copied over.

    Returns:
        The run's summary: ``agent_dir`` (the new agent folder), the rollouts per task, the batch
        split and the last logged ``train/*`` metrics.
    """
    if method not in OFFLINE_METHODS:
        raise UserValueError(f"method must be one of {OFFLINE_METHODS}, got {method!r}", hint="pass one of them")
    awr = awr or AWROptions()
    out_dir = Path(out_dir)
    device = prepare_device(resolve_device(device))
    policy = agent.to(device).policy
    target_key = default_out_key(policy.interface)
    per_task = rollout_summary(rollouts, manifest["tasks"])
    logger.info("rollouts: %s", {t: f"{v['successes']}/{v['episodes']}" for t, v in per_task.items()})
    train_data = successful_transitions(rollouts) if method == "self_imitation" else rollouts
    gen = torch.Generator().manual_seed(int(seed) + 7)
    n_roll, n_demo = split_batch_size(int(batch_size), float(demo_ratio),
                                      rollouts_available=train_data.batch_size.numel() > 0)
    if n_roll == 0 and float(demo_ratio) < 1.0:
        logger.warning("no %s rollout transitions to train on (0 successful episodes?): fine-tuning on the "
                       "demonstrations only.", "successful" if method == "self_imitation" else "")
    rollout_rb = sampling_buffer(train_data.to_tensordict(), gen) if n_roll else None

    # the demonstrations, with the targets of stage 2
    ds = targets = demo_loss = None
    if n_demo:
        if data_dir is None:
            raise UserValueError("demo_ratio > 0 needs the demonstrations (data_dir)",
                                 hint="pass the demonstrations the agent was trained on, or demo_ratio=0")
        ds = make_chunk_dataset(data_dir, agent.context, chunk_size=agent.chunk_size, seed=int(seed),
                                progress=progress)
        table = agent.instruction_encoder().encode(list(ds.instructions)).float()
        targets = TargetBuilder(policy.interface, agent.edar, table.to(device))
        demo_loss = FlowMatchingLoss(policy)
        demo_loss.set_keys(target=target_key, state=K.STATE_NORM_KEY)

    if method == "self_imitation":
        rollout_loss = FlowMatchingLoss(policy)
        rollout_loss.set_keys(target=target_key, state=K.STATE_NORM_KEY)
        value = None
    else:
        value = make_value_operator(policy, hidden=int(awr.value_hidden)).to(device)  # before its target copy
        rollout_loss = AdvantageWeightedFlowLoss(policy, value, beta=float(awr.beta), max_weight=float(awr.max_weight),
                                                 gamma=float(awr.gamma), reward_scale=float(awr.reward_scale),
                                                 target_tau=float(awr.target_tau))
        rollout_loss.set_keys(target=target_key)
        rollout_loss.make_value_estimator(str(awr.value_estimator))
    loss_fn = MixedFinetuneLoss(rollout_loss, demo_loss)

    def next_batch(demos: bool = True) -> TensorDict:
        parts = {}
        if n_roll:
            parts[ROLLOUT_BATCH_KEY] = to_device(rollout_rb.sample(n_roll), device)
        if n_demo and demos:
            parts[DEMO_BATCH_KEY] = targets(to_device(sample_batch(ds, agent.context, n_demo, gen), device))
        return TensorDict(parts, batch_size=[])

    logging_kwargs = dict(log_every=int(log_every), checkpoint_every=int(checkpoint_every),
                          tensorboard=bool(tensorboard), progress=bool(progress))
    model = nn.ModuleDict({"policy": policy})
    if value is not None:
        # the target critic is training state too: a resumed run continues from the same one
        model.update({"value": value, "value_target": rollout_loss.target_value_network})
    generators = {"data": gen}
    if value is not None and n_roll and int(awr.critic_warmup) > 0:
        # The advantages of an untrained critic are noise: fit V first, the actor untouched.
        warmup = int(awr.critic_warmup)
        critic_optim = torch.optim.AdamW(value.parameters(), lr=float(critic_lr))
        Trainer(
            model=value, loss_fn=lambda batch: rollout_loss.value_loss(batch[ROLLOUT_BATCH_KEY]),
            optimizer=critic_optim, scheduler=torch.optim.lr_scheduler.ConstantLR(critic_optim, 1.0, warmup),
            next_batch=lambda: next_batch(demos=False), steps=warmup, out_dir=out_dir / "critic_warmup",
            generators=generators, desc="finetune[critic warm-up]", grad_clip=1.0, device=device, **logging_kwargs,
        ).train()
    groups = [{"params": list(policy.parameters()), "lr": float(lr)}]
    if value is not None:
        groups.append({"params": list(value.parameters()), "lr": float(critic_lr)})
    optim = torch.optim.AdamW(groups, betas=tuple(betas), weight_decay=float(weight_decay),
                              fused=fused_optimizer(device))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=max(int(steps), 1), eta_min=float(final_lr))
    last = Trainer(
        model=model, loss_fn=loss_fn, optimizer=optim, scheduler=sched, next_batch=next_batch,
        steps=int(steps), out_dir=out_dir, generators=generators, desc=f"finetune[{method}]", grad_clip=1.0,
        device=device, **logging_kwargs,
    ).train()
    policy.eval()

    policy.metadata["finetune"] = {
        "method": method,
        "from_agent": None if source_dir is None else str(Path(source_dir).resolve()),
        "demo_ratio": float(demo_ratio),
        "rollout_samples_per_batch": n_roll,
        "steps": int(steps),
        "rollout_tasks": manifest["tasks"],
    }
    new_dir = agent.save_pretrained(out_dir / "agent")
    return {
        "agent_dir": str(new_dir),
        "method": method,
        "rollouts": per_task,
        "rollout_transitions": int(rollouts.batch_size.numel()),
        "train_transitions": int(train_data.batch_size.numel()),
        "rollout_per_batch": n_roll,
        "demo_per_batch": n_demo,
        **last,
    }
