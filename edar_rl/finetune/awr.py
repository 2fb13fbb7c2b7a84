"""The RL option: advantage-weighted flow matching in latent space (a TorchRL ``LossModule``).

The flow policy has no tractable log-likelihood, so likelihood-ratio losses (PPO, A2C)
and SAC/IQL-style actor losses do not apply to it directly. Advantage-weighted
regression (AWR, Peng et al. 2019, https://arxiv.org/abs/1910.00177) needs only a
weighted *regression* loss on the actions taken: with flow matching as the regression,
each stored latent ``Z_t`` is imitated with weight ``exp(A(s_t, Z_t) / beta)``.

* **Critic**: a state-value network ``V(s)`` over the policy's conditioning
  (:class:`ConditionValueNet` in a :class:`~torchrl.modules.ValueOperator`), trained on
  TorchRL value-estimator targets (:class:`~torchrl.objectives.value.TD0Estimator` by
  default: ``r + gamma (1 - terminated) V(s')``, valid on shuffled transitions; TD(lambda)
  and GAE need time-ordered trajectories, e.g. a whole episode per batch).
* **Actor**: the flow-matching loss of each sample weighted by
  ``w = min(exp(A / beta), w_max)``, ``A`` the estimator's advantage (detached).

.. math::

    \\mathcal{L}_{\\pi} = \\frac{\\sum_i w_i \\, \\| v_\\psi(Z_{\\tau,i}, \\tau_i, c_i) - (Z_{1,i} - Z_{0,i}) \\|^2}
                             {\\sum_i w_i}, \\qquad
    \\mathcal{L}_V = \\tfrac12 \\, \\mathbb{E}\\big[(V(s) - \\hat V)^2\\big]

The actor loss is normalised by the sum of the weights (AWR uses the raw weights): its
scale then matches the demonstrations' flow-matching loss it is mixed with, whatever
``beta``. The estimator bootstraps from a Polyak-averaged target copy of the critic
(``target_tau``): with the online critic the TD targets diverged on a small buffer
(critic loss 0.2 -> 60 in 200 steps, measured). Where the latent is all a
rollout stores (the executed chunk is decoded from it), this is RL *in latent space*:
the critic never sees raw actions.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import ValueOperator
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator

from edar_rl import keys as K
from edar_rl.policies.flow_matching import interpolate, sample_time, target_velocity
from edar_rl.policies.latent_flow import LatentFlowPolicy

__all__ = ["ConditionValueNet", "make_value_operator", "AdvantageWeightedFlowLoss"]


class ConditionValueNet(nn.Module):
    """``V(s)`` from the flow policy's conditions: pooled context tokens, state, instruction.

    Args:
        context_dim: width ``D`` of a context token (``0``: no context).
        state_dim: proprio width ``S`` (``0``: none).
        instruction_dim: instruction-embedding width ``E`` (``0``: none).
        hidden: hidden width.

    Shape:
        - context: ``(*B, N, D)``; state: ``(*B, S)``; instruction: ``(*B, E)``
        - output: ``(*B, 1)``

    Examples:
        >>> net = ConditionValueNet(context_dim=8, state_dim=4, instruction_dim=0)
        >>> net(torch.zeros(2, 5, 8), torch.zeros(2, 4)).shape
        torch.Size([2, 1])
    """

    def __init__(self, *, context_dim: int, state_dim: int, instruction_dim: int, hidden: int = 128) -> None:
        super().__init__()
        if not (context_dim or state_dim or instruction_dim):
            raise ValueError("ConditionValueNet needs at least one of context_dim, state_dim, instruction_dim > 0.")
        self.dims = (int(context_dim), int(state_dim), int(instruction_dim))
        # token-wise projection then a mean: any number of context tokens
        self.token_proj = nn.Linear(context_dim, hidden) if context_dim else None
        width = (hidden if context_dim else 0) + state_dim + instruction_dim
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 1)
        )

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        parts: list[torch.Tensor] = []
        it = iter(inputs)
        if self.token_proj is not None:
            parts.append(self.token_proj(next(it)).mean(-2))  # (*B, hidden)
        if self.dims[1]:
            parts.append(next(it))  # (*B, S)
        if self.dims[2]:
            parts.append(next(it))  # (*B, E)
        return self.mlp(torch.cat(parts, -1))  # (*B, 1)


def make_value_operator(
    policy: LatentFlowPolicy,
    *,
    hidden: int = 128,
    context_key: NestedKey = K.VISUAL_TOKENS_KEY,
    state_key: NestedKey = K.STATE_NORM_KEY,
    instruction_key: NestedKey = K.INSTRUCTION_EMBEDDING_KEY,
    out_key: NestedKey = "state_value",
) -> ValueOperator:
    """A :class:`~torchrl.modules.ValueOperator` reading the conditions ``policy`` was built with.

    Args:
        policy: the flow policy (its backbone config gives the input widths).
        hidden: hidden width of :class:`ConditionValueNet`.
        context_key, state_key, instruction_key: where the conditions are.
        out_key: where ``V(s)`` goes (TorchRL's default ``"state_value"``).
    """
    cfg = policy.backbone_config
    in_keys = [k for k, d in ((context_key, cfg.context_dim), (state_key, cfg.state_dim),
                              (instruction_key, cfg.instruction_dim)) if d]
    net = ConditionValueNet(context_dim=cfg.context_dim or 0, state_dim=cfg.state_dim or 0,
                            instruction_dim=cfg.instruction_dim or 0, hidden=hidden)
    return ValueOperator(net, in_keys=in_keys, out_keys=[out_key])


class AdvantageWeightedFlowLoss(LossModule):
    """Advantage-weighted flow matching with a learned state value (see the module docstring).

    Args:
        policy: the :class:`~edar_rl.policies.LatentFlowPolicy` (its target statistics stay fixed).
        value_network: ``V(s)``, e.g. :func:`make_value_operator`.

    Keyword Args:
        beta: temperature of the weights ``exp(A / beta)`` (in reward units).
        max_weight: clip of the weights (AWR's ``w_max``).
        gamma: discount per policy step (one executed chunk).
        reward_scale: multiplies the stored (chunk-summed) reward before the estimator.
        target_tau: Polyak rate of the target critic the estimator bootstraps from (updated
            at every loss evaluation; ``1.0``: the online critic of the previous step).

    Returns (from :meth:`forward`): ``loss_actor``, ``loss_critic`` and the detached
    diagnostics ``advantage_mean``, ``advantage_std``, ``weight_mean``, ``weight_max``,
    ``value_mean``.

    Examples:
        >>> from edar_rl.policies import FlowBackboneConfig
        >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=4, state_dim=3)
        >>> policy = LatentFlowPolicy(cfg)
        >>> loss = AdvantageWeightedFlowLoss(policy, make_value_operator(policy, hidden=16))
        >>> s = ("edar", "state_normalized")
        >>> data = TensorDict({("edar", "latent"): torch.randn(8, 4, 4), s: torch.randn(8, 3),
        ...     ("next", *s): torch.randn(8, 3), ("next", "reward"): torch.randn(8, 1),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, batch_size=[8])
        >>> sorted(k for k in loss(data).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_critic']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``set_keys``).

        Attributes:
            target: the latent (or chunk) the rollout executed.
            context, state, instruction: the policy's conditions.
            advantage, value_target, value: written by the value estimator / critic.
            reward, done, terminated: read under ``"next"`` by the estimator.
        """

        target: NestedKey = K.LATENT_KEY
        context: NestedKey = K.VISUAL_TOKENS_KEY
        state: NestedKey = K.STATE_NORM_KEY
        instruction: NestedKey = K.INSTRUCTION_EMBEDDING_KEY
        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_value"
        reward: NestedKey = K.REWARD_KEY
        done: NestedKey = K.DONE_KEY
        terminated: NestedKey = K.TERMINATED_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda,
                                  ValueEstimators.GAE)
    out_keys = ["loss_actor", "loss_critic", "advantage_mean", "advantage_std", "weight_mean", "weight_max",
                "value_mean"]

    def __init__(
        self,
        policy: LatentFlowPolicy,
        value_network: ValueOperator,
        *,
        beta: float = 1.0,
        max_weight: float = 20.0,
        gamma: float = 0.99,
        reward_scale: float = 1.0,
        target_tau: float = 0.01,
    ) -> None:
        if beta <= 0 or max_weight <= 0:
            raise ValueError(f"beta and max_weight must be > 0, got beta={beta}, max_weight={max_weight}.")
        super().__init__()
        self.policy = policy
        self.value_network = value_network
        if not 0.0 < target_tau <= 1.0:
            raise ValueError(f"target_tau must be in (0, 1], got {target_tau}.")
        self.target_tau = float(target_tau)
        # Bootstrapping from the network being fitted diverged on small buffers (the deadly triad):
        # the estimator reads a Polyak-averaged copy instead, as DQN/SAC-style critics do.
        self.target_value_network = copy.deepcopy(value_network).requires_grad_(False)
        self.beta, self.max_weight = float(beta), float(max_weight)
        self.gamma, self.reward_scale = float(gamma), float(reward_scale)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                advantage=self.tensor_keys.advantage,
                value_target=self.tensor_keys.value_target,
                value=self.tensor_keys.value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "advantage": self.tensor_keys.advantage,
                "value_target": self.tensor_keys.value_target,
                "value": self.tensor_keys.value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=self.target_value_network,
            **hp,
        )
        return self

    @torch.no_grad()
    def update_target(self) -> None:
        """``target <- (1 - tau) target + tau online`` (called once per loss evaluation)."""
        online = list(self.value_network.parameters())
        target = list(self.target_value_network.parameters())
        torch._foreach_lerp_(target, online, self.target_tau)

    @property
    def in_keys(self) -> list[NestedKey]:
        cfg = self.policy.backbone_config
        conds = [k for k, d in ((self.tensor_keys.context, cfg.context_dim), (self.tensor_keys.state, cfg.state_dim),
                                (self.tensor_keys.instruction, cfg.instruction_dim)) if d]
        nxt = [("next", *((k,) if isinstance(k, str) else k)) for k in
               (*conds, self.tensor_keys.reward, self.tensor_keys.done, self.tensor_keys.terminated)]
        return [self.tensor_keys.target, *conds, *nxt]

    def _check(self, tensordict: TensorDictBase) -> None:
        present = set(tensordict.keys(True, True))
        missing = [k for k in self.in_keys if k not in present]
        if missing:
            raise KeyError(
                f"AdvantageWeightedFlowLoss needs {missing}; the batch has {sorted(present, key=str)}. "
                "Re-key the loss with set_keys(...) or store rollouts with collect_rollouts."
            )

    def per_sample_flow_loss(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Flow-matching error of each sample, averaged over tokens and dims: ``(n,)``."""
        cfg = self.policy.backbone_config
        target = tensordict.get(self.tensor_keys.target)
        shape = self.policy.target_shape
        if target.shape[-2:] != shape:
            raise ValueError(f"target {self.tensor_keys.target!r} has shape {tuple(target.shape)}, the policy "
                             f"predicts {tuple(shape)} per sample.")
        n = target.shape[:-2].numel()
        cond = {}
        if cfg.context_dim:
            ctx = tensordict.get(self.tensor_keys.context)
            cond["context"] = ctx.reshape(n, *ctx.shape[-2:])
        if cfg.state_dim:
            cond["state"] = tensordict.get(self.tensor_keys.state).reshape(n, -1)
        if cfg.instruction_dim:
            cond["instruction"] = tensordict.get(self.tensor_keys.instruction).reshape(n, -1)
        z1 = self.policy.normalize_target(target.reshape(n, *shape))  # (n, T, d)
        z0 = torch.randn_like(z1)
        tau = sample_time(n, device=z1.device, dtype=z1.dtype)
        v = self.policy.velocity(interpolate(z0, z1, tau), tau, **cond)  # (n, T, d)
        return (v - target_velocity(z0, z1)).pow(2).mean((-2, -1))  # (n,)

    def _estimate(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor]:
        """The flattened batch with the scaled reward, its advantages and value targets (no grad)."""
        self._check(tensordict)
        self.update_target()
        td = tensordict.select(*self.in_keys).clone(False).reshape(-1)
        reward_key = ("next", *((self.tensor_keys.reward,) if isinstance(self.tensor_keys.reward, str)
                               else self.tensor_keys.reward))
        td.set(reward_key, td.get(reward_key) * self.reward_scale)
        with torch.no_grad():
            self.value_estimator(td)
        return td, td.get(self.tensor_keys.advantage).reshape(-1), td.get(self.tensor_keys.value_target).reshape(-1)

    def _critic(self, td: TensorDictBase, value_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        value = self.value_network(td.select(*self.value_network.in_keys)).get(self.tensor_keys.value).reshape(-1)
        return 0.5 * (value - value_target).pow(2).mean(), value.detach()

    def value_loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Only ``loss_critic`` (and ``value_mean``): a critic warm-up before the actor is weighted."""
        td, _, value_target = self._estimate(tensordict)
        loss, value = self._critic(td, value_target)
        return TensorDict({"loss_critic": loss, "value_mean": value.mean()}, batch_size=[])

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td, adv, value_target = self._estimate(tensordict)
        weight = torch.exp(adv / self.beta).clamp_max(self.max_weight)  # (n,), no grad
        flow = self.per_sample_flow_loss(td)  # (n,)
        loss_actor = (weight * flow).sum() / weight.sum().clamp_min(1e-8)
        loss_critic, value = self._critic(td, value_target)
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_critic": loss_critic,
                "advantage_mean": adv.mean(),
                "advantage_std": adv.std(correction=0),
                "weight_mean": weight.mean(),
                "weight_max": weight.max(),
                "value_mean": value.mean(),
            },
            batch_size=[],
        )
