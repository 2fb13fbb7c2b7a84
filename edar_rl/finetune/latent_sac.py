"""Online RL in the flow policy's noise or latent space: SAC that steers a frozen BC policy (issue 17).

DSRL (Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space Reinforcement
Learning", https://arxiv.org/abs/2506.15799) fine-tunes a behaviour-cloned diffusion/flow policy
*without touching its weights*: a small SAC actor chooses the initial noise ``z_0`` the frozen
policy integrates from, so every action stays on the policy's learned manifold and RL only has to
find which of the policy's behaviours pay off. With EDAR the chain is

.. code-block:: text

    a in [-1, 1]^(K d)  --FlowSteeringTransform-->  Z_t  --LatentActionTransform-->  n_exec env actions
    (SAC actor)          (frozen flow policy)             (frozen EDAR decoder, MultiAction)

and it all lives in the env: :class:`FlowSteeringTransform` is appended to the agent's env
(:meth:`~edar_rl.agent.Agent.wrap_env`), its action spec becomes the bounded box, and any
TorchRL off-policy algorithm trains on it unchanged. **One RL step is one executed chunk**; the
transition's reward is the task reward summed over the chunk's executed steps (``MultiAction``'s
aggregation), and a success ends the episode (the agent's Meta-World env sets ``terminated``).

Two action parametrisations (``mode``):

* ``"noise"`` (DSRL, the default): ``z_0 = noise_bound * a``, ``Z_t = flow(c_t, z_0)``. DSRL bounds
  the noise action to a box of half-width ``action_magnitude`` (1.5 in the authors' robomimic
  configs); ``a = 0`` is the flow policy's deterministic sample (``z_0 = 0``).
* ``"latent"``: ``Z_t = flow(c_t, z_0=0) + residual_scale * sigma_Z * a``: a residual around the BC
  policy's deterministic prediction, ``sigma_Z`` the policy's per-dimension target scale (the
  spread of the dataset's latents). More reach than the noise (any latent in the box, not only
  those the flow maps to), less protection from off-manifold latents.

Both are deterministic functions of ``(c_t, a)``, so the critic ``Q(c_t, a)`` is learned on the
stored actions directly and training never runs the flow policy: it runs only when the env steps.
This is DSRL's plain variant (SAC in the noise MDP). Its noise-aliased variant DSRL-NA, which trains
a critic on the executed *actions* and distils it into a noise critic on fresh ``z_0 ~ N(0, I)``, is
not implemented here.

The TorchRL parts: :class:`~torchrl.objectives.SACLoss` (two critics, automatic temperature, TD(0)
targets from Polyak-averaged target critics via :class:`~torchrl.objectives.SoftUpdate`), a
:class:`~torchrl.data.TensorDictReplayBuffer` on a :class:`~torchrl.data.LazyMemmapStorage`, a
:class:`~torchrl.collectors.Collector` yielding one transition per iteration (``utd_ratio`` updates
each). :class:`LatentSACTrainer` is generic over the env: the benchmark's "SAC from scratch on raw
actions" row runs it on a plain Meta-World env (``action_key=ACTION_KEY``).

**Resuming.** A checkpoint (``out_dir/checkpoint``: the SAC networks, target critics, temperature,
optimiser, torch's RNG and the replay sampler's generator in ``training_state/``, the replay buffer
in ``replay/``, the counters and the evaluation history in the state's JSON) is written only at
episode ends, where the env's state is nothing but the next episode index: a killed run rebuilds
its env at that episode and continues exactly as the uninterrupted run (tested).
"""

from __future__ import annotations

import csv
import logging
import math
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.tensor_specs import Bounded, Composite
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from edar_rl import keys as K
from edar_rl.checkpoint import CheckpointError, atomic_write_json, load_checkpoint, save_checkpoint
from edar_rl.devices import DeviceLike, collector_devices, prepare_device, resolve_device, to_device
from edar_rl.errors import missing_key_error
from edar_rl.finetune.rollouts import make_rollout_buffer
from edar_rl.training_state import load_training_state, save_training_state

__all__ = [
    "SteeringMode",
    "DSRL_NOISE_BOUND",
    "FlowSteeringTransform",
    "ConditionMLP",
    "make_sac_actor",
    "make_sac_critic",
    "absorbing_success_bonus",
    "EpisodeEvaluator",
    "LatentSACTrainer",
    "save_sac_actor",
    "load_sac_actor",
    "save_replay",
    "load_replay",
    "AgentSteeringEnvFactory",
    "MetaWorldRawEnvFactory",
    "agent_observation_keys",
    "ActionSpace",
    "train_metaworld_sac",
]

logger = logging.getLogger(__name__)

SteeringMode = Literal["noise", "latent"]
#: What the SAC actor of :func:`train_metaworld_sac` chooses: the flow's noise, a latent residual, or raw actions.
ActionSpace = Literal["noise", "latent", "raw"]
#: DSRL's half-width of the noise box (``action_magnitude`` in the authors' robomimic configs).
DSRL_NOISE_BOUND = 1.5
_ACTOR_KIND = "latent_sac_actor"
_CHECKPOINT = "checkpoint"


def _next(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return ("next", *((key,) if isinstance(key, str) else key))


# ---------------------------------------------------------------------------------------------
# The env side: a bounded RL action -> the latent the frozen flow policy and EDAR execute
# ---------------------------------------------------------------------------------------------
class FlowSteeringTransform(Transform):
    """Maps a bounded RL action to the latent ``Z_t`` through a frozen flow policy (see the module docstring).

    Append it *last* to an env that acts through :class:`~edar_rl.envs.transforms.LatentActionTransform`
    (e.g. :meth:`~edar_rl.agent.Agent.wrap_env`): its inverse runs first on ``env.step``, reads the
    action and the conditions the env emitted (visual tokens, normalised state, instruction
    embedding: the keys the agent's actor reads), writes ``Z_t`` at ``latent_key``, and the latent
    transform decodes and executes it. The env's action spec becomes
    ``Bounded(-1, 1, (K * d_latent,))`` at ``action_key``.

    Args:
        policy: the frozen :class:`~edar_rl.policies.LatentFlowPolicy` (put in eval mode, gradients off;
            shared, not copied).

    Keyword Args:
        mode: ``"noise"`` (``z_0 = noise_bound * a``) or ``"latent"`` (residual around the
            deterministic prediction).
        noise_bound: half-width of the noise box (DSRL: 1.5).
        residual_scale: half-width of the latent residual, in units of the policy's target scale.
        action_key: where the RL actor writes ``a`` (flat ``[K * d]``).
        latent_key: where ``Z_t`` goes (what ``LatentActionTransform`` reads).
        context_key, state_key, instruction_key: the policy's conditions (only those its backbone reads).
        steps: Euler steps (default: the policy's ``num_inference_steps``).

    Examples:
        >>> from tensordict import TensorDict
        >>> from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy
        >>> policy = LatentFlowPolicy(FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=2, token_dim=3, state_dim=2))
        >>> t = FlowSteeringTransform(policy, state_key=("observation", "state"))
        >>> td = TensorDict({("edar", "steering_action"): torch.zeros(4, 6), ("observation", "state"): torch.zeros(4, 2)}, [4])
        >>> torch.equal(t.inv(td)["edar", "latent"], policy.sample(state=torch.zeros(4, 2), deterministic=True))
        True
    """

    def __init__(
        self,
        policy: nn.Module,
        *,
        mode: SteeringMode = "noise",
        noise_bound: float = DSRL_NOISE_BOUND,
        residual_scale: float = 0.5,
        action_key: NestedKey = K.STEERING_ACTION_KEY,
        latent_key: NestedKey = K.LATENT_KEY,
        context_key: NestedKey = K.VISUAL_TOKENS_KEY,
        state_key: NestedKey = K.STATE_NORM_KEY,
        instruction_key: NestedKey = K.INSTRUCTION_EMBEDDING_KEY,
        steps: int | None = None,
    ) -> None:
        if mode not in ("noise", "latent"):
            raise ValueError(f"mode must be 'noise' or 'latent', got {mode!r}.")
        if not noise_bound > 0 or not residual_scale > 0:
            raise ValueError(f"noise_bound and residual_scale must be > 0, got {noise_bound} and {residual_scale}.")
        action_key, latent_key = unravel_key(action_key), unravel_key(latent_key)
        if action_key == latent_key:
            raise ValueError("action_key and latent_key must differ.")
        super().__init__(in_keys_inv=[latent_key], out_keys_inv=[action_key])
        policy.eval()
        policy.requires_grad_(False)
        self.policy = policy
        self.mode: SteeringMode = mode
        self.noise_bound, self.residual_scale = float(noise_bound), float(residual_scale)
        self.action_key, self.latent_key = action_key, latent_key
        self.steps = steps
        cfg = policy.backbone_config
        self._conditions = {
            name: unravel_key(key)
            for name, key, dim in (("context", context_key, cfg.context_dim), ("state", state_key, cfg.state_dim),
                                   ("instruction", instruction_key, cfg.instruction_dim))
            if dim
        }

    @property
    def latent_shape(self) -> torch.Size:
        """``(K, d_latent)``: what the flow policy predicts."""
        return self.policy.target_shape

    @property
    def action_dim(self) -> int:
        """Width of the flat RL action, ``K * d_latent``."""
        return int(self.latent_shape.numel())

    @property
    def condition_keys(self) -> list[NestedKey]:
        """The conditions read from the tensordict (those the policy's backbone was built with)."""
        return list(self._conditions.values())

    @torch.no_grad()
    def latent(self, action: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """``Z_t`` for the RL action ``a`` ``(*B, K * d)`` and the conditions in ``tensordict``: ``(*B, K, d)``."""
        if action.shape[-1] != self.action_dim:
            raise ValueError(f"{self.action_key!r} must end with {self.action_dim} (= K * d_latent), got "
                             f"{tuple(action.shape)}.")
        cond = {}
        for name, key in self._conditions.items():
            value = tensordict.get(key, None)
            if value is None:
                raise missing_key_error(
                    f"FlowSteeringTransform: the flow policy conditions on {key!r}, which is missing", tensordict,
                    hint="Append this transform last (after the observation transforms), or pass "
                    "context_key=/state_key=/instruction_key=.",
                )
            cond[name] = value.to(self.policy.target_loc.device)  # the env's observations, the policy's device
        a = action.reshape(*action.shape[:-1], *self.latent_shape).to(self.policy.target_loc)  # (*B, K, d)
        if self.mode == "noise":
            return self.policy.sample(**cond, z0=self.noise_bound * a, steps=self.steps)
        z_det = self.policy.sample(**cond, deterministic=True, steps=self.steps)
        return z_det + self.residual_scale * self.policy.target_scale * a

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            raise missing_key_error(f"FlowSteeringTransform: no RL action at {self.action_key!r}", tensordict)
        tensordict.set(self.latent_key, self.latent(action, tensordict).to(action.device))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Data path (a replay-buffer sample): nothing to encode, the stored RL action is the target.
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        actions = input_spec["full_action_spec"]
        if self.latent_key not in actions.keys(True, True):
            raise missing_key_error(
                f"FlowSteeringTransform: the env has no latent action {self.latent_key!r} to steer", actions,
                noun="Actions", hint="Append LatentActionTransform (agent.wrap_env) before this one.",
            )
        device = actions[self.latent_key].device
        del actions[self.latent_key]
        shape = (*actions.shape, self.action_dim)
        actions[self.action_key] = Bounded(-1.0, 1.0, shape=shape, dtype=torch.float32, device=device)
        input_spec["full_action_spec"] = actions
        return input_spec


# ---------------------------------------------------------------------------------------------
# The SAC networks
# ---------------------------------------------------------------------------------------------
class ConditionMLP(nn.Module):
    """An MLP over several inputs, each flattened (or mean-pooled over its tokens) and concatenated.

    The body of the SAC actor and critics. Hidden blocks are ``Linear -> LayerNorm -> Tanh``, the
    layout of DSRL's networks (LayerNorm after each linear layer, tanh activations), which keeps
    the critics stable at high update-to-data ratios.

    Args:
        input_shapes: the event shape of each input, in call order (e.g. ``[(5, 18), (4,), (16,)]``).
        out_features: output width.

    Keyword Args:
        pool: per input, ``True`` averages a ``[N, D]`` input over its ``N`` tokens instead of
            flattening it (for many image tokens).
        hidden: hidden width.
        depth: number of hidden blocks (>= 1).
        zero_output: initialise the output layer at zero (the actor starts at ``a = 0``: the BC policy).

    Shape:
        - inputs: ``(*B, *input_shapes[i])``
        - output: ``(*B, out_features)``

    Examples:
        >>> net = ConditionMLP([(5, 18), (4,)], 3, hidden=32, depth=2)
        >>> net(torch.zeros(7, 5, 18), torch.zeros(7, 4)).shape
        torch.Size([7, 3])
    """

    def __init__(
        self,
        input_shapes: Sequence[Sequence[int]],
        out_features: int,
        *,
        pool: Sequence[bool] | None = None,
        hidden: int = 256,
        depth: int = 3,
        zero_output: bool = False,
    ) -> None:
        super().__init__()
        if not input_shapes:
            raise ValueError("ConditionMLP needs at least one input shape.")
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}.")
        self.input_shapes = [tuple(int(d) for d in s) for s in input_shapes]
        self.pool = list(pool) if pool is not None else [False] * len(self.input_shapes)
        if len(self.pool) != len(self.input_shapes):
            raise ValueError(f"pool has {len(self.pool)} entries for {len(self.input_shapes)} inputs.")
        for shape, pooled in zip(self.input_shapes, self.pool):
            if pooled and len(shape) != 2:
                raise ValueError(f"only [N, D] inputs can be pooled, got shape {shape}.")
        width = sum(s[-1] if p else math.prod(s) for s, p in zip(self.input_shapes, self.pool))
        layers: list[nn.Module] = []
        for i in range(depth):
            layers += [nn.Linear(width if i == 0 else hidden, hidden), nn.LayerNorm(hidden), nn.Tanh()]
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(hidden, out_features)
        if zero_output:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != len(self.input_shapes):
            raise ValueError(f"ConditionMLP expects {len(self.input_shapes)} inputs, got {len(inputs)}.")
        lead = inputs[0].shape[: inputs[0].ndim - len(self.input_shapes[0])]
        parts = []
        for x, shape, pooled in zip(inputs, self.input_shapes, self.pool):
            x = x.float()
            parts.append(x.mean(-2) if pooled else x.reshape(*lead, math.prod(shape)))  # (*B, width_i)
        return self.head(self.body(torch.cat(parts, -1)))  # (*B, out_features)


def _input_shapes(env: EnvBase, keys: Sequence[NestedKey]) -> list[tuple[int, ...]]:
    spec = env.full_observation_spec
    present = list(spec.keys(True, True))
    shapes = []
    for key in keys:
        if key not in present:
            raise missing_key_error(f"observation {key!r} is not produced by the env", present,
                                    noun="Observations", hint="Pass obs_keys=.")
        shapes.append(tuple(spec[key].shape[len(env.batch_size):]))
    return shapes


def make_sac_actor(
    obs_shapes: Sequence[Sequence[int]],
    obs_keys: Sequence[NestedKey],
    action_spec: Bounded,
    *,
    action_key: NestedKey = K.STEERING_ACTION_KEY,
    pool: Sequence[bool] | None = None,
    hidden: int = 256,
    depth: int = 3,
) -> ProbabilisticActor:
    """The tanh-Gaussian SAC actor over ``obs_keys``, bounded by ``action_spec`` and starting at its centre.

    The output layer starts at zero: ``loc = 0`` and ``scale = 1`` (``NormalParamExtractor``'s biased
    softplus), so the deterministic action starts at the box's centre (the BC policy's
    deterministic sample, for :class:`FlowSteeringTransform`) and the stochastic one explores
    around it.

    Args:
        obs_shapes: event shape of each observation.
        obs_keys: where they are.
        action_spec: a flat ``Bounded`` spec ``[A]``.
        action_key: where the action goes.
        pool, hidden, depth: see :class:`ConditionMLP`.
    """
    if not isinstance(action_spec, Bounded) or action_spec.ndim < 1:
        raise TypeError(f"SAC needs a Bounded action spec, got {type(action_spec).__name__}.")
    dim = int(action_spec.shape[-1])
    module = TensorDictSequential(
        TensorDictModule(ConditionMLP(obs_shapes, 2 * dim, pool=pool, hidden=hidden, depth=depth, zero_output=True),
                         in_keys=list(obs_keys), out_keys=["params"]),
        TensorDictModule(NormalParamExtractor(), in_keys=["params"], out_keys=["loc", "scale"]),
    )
    low, high = action_spec.space.low.reshape(-1, dim)[0], action_spec.space.high.reshape(-1, dim)[0]
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        default_interaction_type=ExplorationType.RANDOM,
    )


def make_sac_critic(
    obs_shapes: Sequence[Sequence[int]],
    obs_keys: Sequence[NestedKey],
    action_dim: int,
    *,
    action_key: NestedKey = K.STEERING_ACTION_KEY,
    pool: Sequence[bool] | None = None,
    hidden: int = 256,
    depth: int = 3,
) -> ValueOperator:
    """``Q(s, a)`` over ``obs_keys`` and the flat action, writing ``"state_action_value"`` ``[*B, 1]``."""
    pool = list(pool) if pool is not None else [False] * len(obs_shapes)
    net = ConditionMLP([*obs_shapes, (action_dim,)], 1, pool=[*pool, False], hidden=hidden, depth=depth)
    return ValueOperator(net, in_keys=[*obs_keys, action_key], out_keys=["state_action_value"])


def absorbing_success_bonus(*, reward_scale: float, max_step_reward: float, gamma_env: float,
                            steps_per_action: int) -> float:
    """The success bonus that makes ending an episode at success never worth less than continuing.

    With success ending the episode, a dense reward alone would pay more for hovering next to
    success than for reaching it. Treating success as an absorbing state that earns the maximal
    reward forever gives the bonus ``r_max * n / (1 - gamma_env ** n)`` per RL step of ``n`` env
    steps (Meta-World: ``r_max = 10``).

    Args:
        reward_scale: factor on the task reward.
        max_step_reward: the task's largest reward per env step.
        gamma_env: discount per env step.
        steps_per_action: env steps per RL step (``n_exec``; 1 for raw actions).

    Returns:
        The bonus in scaled reward units.
    """
    if not 0.0 < gamma_env < 1.0:
        raise ValueError(f"gamma_env must be in (0, 1), got {gamma_env}.")
    n = int(steps_per_action)
    return float(reward_scale * max_step_reward * n / (1.0 - gamma_env**n))


# ---------------------------------------------------------------------------------------------
# Evaluation on fixed episodes
# ---------------------------------------------------------------------------------------------
class EpisodeEvaluator:
    """Deterministic evaluation of an actor on fixed episodes: ``evaluator(actor) -> metrics``.

    Each episode ``i`` of ``episodes`` runs on a fresh ``env_factory(i)`` (Meta-World: goal ``i``)
    under ``ExplorationType.DETERMINISTIC`` until ``done`` or ``max_steps`` RL steps; the success
    is ``("next", success_key)`` at any step.

    Args:
        env_factory: ``episode_index -> env`` (the same env the actor trains on, other episodes).
        episodes: the episode indices.

    Keyword Args:
        max_steps: RL steps per episode at most (e.g. ``ceil(500 / n_exec) + 1``).
        success_key: the success flag.

    Returns (from ``__call__``): ``success_rate``, ``return_mean`` (task reward) and ``env_steps_mean``.
    """

    def __init__(self, env_factory: Callable[[int], EnvBase], episodes: Sequence[int], *, max_steps: int,
                 success_key: NestedKey = K.SUCCESS_KEY) -> None:
        if not episodes:
            raise ValueError("EpisodeEvaluator needs at least one episode index.")
        self.env_factory, self.episodes = env_factory, [int(e) for e in episodes]
        self.max_steps, self.success_key = int(max_steps), success_key

    @torch.no_grad()
    def __call__(self, actor: Callable[[TensorDictBase], TensorDictBase]) -> dict[str, float]:
        successes, returns, steps = [], [], []
        for episode in self.episodes:
            env = self.env_factory(episode)
            try:
                with set_exploration_type(ExplorationType.DETERMINISTIC):
                    # the actor may sit on a GPU, the simulator on the CPU
                    td = env.rollout(self.max_steps, actor, break_when_any_done=True, auto_cast_to_device=True)
            finally:
                env.close()
            successes.append(float(td.get(_next(self.success_key)).any()))
            returns.append(float(td.get(_next(K.REWARD_KEY)).sum()))
            executed = td.get(_next(K.EXECUTED_STEPS_KEY), None)
            steps.append(float(executed.sum()) if executed is not None else float(td.shape[-1]))
        n = len(self.episodes)
        return {"success_rate": sum(successes) / n, "return_mean": sum(returns) / n, "env_steps_mean": sum(steps) / n}


# ---------------------------------------------------------------------------------------------
# The trainer
# ---------------------------------------------------------------------------------------------
_REPLAY_FORMAT = "latent_sac_replay/1"


def save_replay(buffer: TensorDictReplayBuffer, path: str | Path, *, max_size: int) -> Path:
    """The filled rows of ``buffer`` (a tensordict memmap) and its writer's state (JSON, written last).

    ``ReplayBuffer.dumps`` would copy the whole memory-mapped storage, its capacity included
    (130 MB for a 100k-transition buffer holding 250); this writes only what was stored.

    Args:
        buffer: a replay buffer with a round-robin writer (:func:`~edar_rl.finetune.make_rollout_buffer`).
        path: folder to write.
        max_size: the buffer's capacity (stored, checked on load).
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    n = len(buffer)
    if n:
        # "index" is written by the buffer on extend: it comes back when the rows are re-extended
        buffer[:].exclude("index").to_tensordict().memmap(path / "data")
    atomic_write_json(path / "replay.json", {"format": _REPLAY_FORMAT, "len": n, "max_size": int(max_size),
                                             "writer": {k: int(v) for k, v in buffer.writer.state_dict().items()}})
    return path


def load_replay(path: str | Path, *, scratch_dir: str | Path, max_size: int) -> TensorDictReplayBuffer:
    """Rebuilds a buffer written by :func:`save_replay` in ``scratch_dir``: same rows, same writer cursor.

    Raises:
        CheckpointError: no complete replay in ``path`` or another capacity.
    """
    path = Path(path)
    import json

    try:
        info = json.loads((path / "replay.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"No complete replay buffer in {path} ({err}); delete the checkpoint to restart.") from err
    if info.get("format") != _REPLAY_FORMAT or int(info["max_size"]) != int(max_size):
        raise CheckpointError(f"{path} holds a {info.get('format')!r} replay of capacity {info.get('max_size')}, "
                              f"not a {_REPLAY_FORMAT!r} one of {max_size}.")
    buffer = make_rollout_buffer(scratch_dir, max_size=max_size)
    if info["len"]:
        # rows go back to the indices they had (0..len-1), then the cursor to where the writer was
        buffer.extend(TensorDict.load_memmap(path / "data").to_tensordict())
    buffer.writer.load_state_dict(info["writer"])
    return buffer


class LatentSACTrainer:
    """SAC with a TorchRL ``Collector``, an on-disk replay buffer and exact resume (see the module docstring).

    Args:
        env_factory: ``first_episode -> env``: an env whose first reset runs episode ``first_episode``
            and whose later resets continue with the next ones (Meta-World: ``episode_index=offset +
            first_episode``); called once per (re)start, so a resumed run continues the episode sequence.
            Its action at ``action_key`` must be a flat ``Bounded`` spec.

    Keyword Args:
        out_dir: where the checkpoint, the logs, the evaluation curve and the final actor go.
        obs_keys: observations the actor and critics read (flattened; see ``pool_keys``).
        pool_keys: ``[N, D]`` entries of ``obs_keys`` averaged over their tokens instead.
        action_key: the env's (bounded, flat) action.
        hidden, depth: network sizes (:class:`ConditionMLP`).
        num_qvalue_nets: critics (min over them in the targets, SAC's clipped double-Q).
        lr: Adam learning rate of actor, critics and temperature.
        batch_size: replay sample size per update.
        utd_ratio: gradient updates per collected transition.
        gamma: discount per RL step (one chunk: DSRL uses ``gamma_env ** chunk``).
        tau: Polyak rate of the target critics.
        alpha_init: initial entropy temperature (tuned towards ``target_entropy`` unless ``fixed_alpha``).
        target_entropy: ``"auto"`` (``-A``) or a number.
        fixed_alpha: keep the temperature at ``alpha_init``.
        reward_scale: factor on the stored task reward.
        success_bonus: added to the scaled reward of a transition that reaches success
            (see :func:`absorbing_success_bonus`).
        buffer_size: replay capacity in transitions (memory-mapped under ``out_dir``).
        learning_starts: transitions collected before the first update.
        seed: seeds torch and the replay sampler.
        evaluator: ``actor -> {name: value}`` (e.g. :class:`EpisodeEvaluator`), run at env step 0,
            every ``eval_every`` env steps (at the next episode end) and at the end; logged under ``eval/``.
        tensorboard: also log to TensorBoard (``out_dir/tensorboard``); CSV is always written.
        log_every: updates between ``train/`` log rows.
        device: where the actor, the critics and the updates run (``"auto"``: the GPU when there is one;
            :func:`~edar_rl.devices.resolve_device`). The simulator and the replay buffer stay on the CPU:
            the collector carries each observation to the actor's device and its action back, and every
            replay sample is copied to the device for its update.

    Examples:
        >>> trainer = LatentSACTrainer(AgentSteeringEnvFactory(agent, "reach-v3"), out_dir="runs/lsac",  # doctest: +SKIP
        ...                            obs_keys=agent_observation_keys(agent))
        >>> summary = trainer.train(50_000, eval_every=5_000, checkpoint_every=5_000)  # doctest: +SKIP
    """

    def __init__(
        self,
        env_factory: Callable[[int], EnvBase],
        *,
        out_dir: str | Path,
        obs_keys: Sequence[NestedKey],
        pool_keys: Sequence[NestedKey] = (),
        action_key: NestedKey = K.STEERING_ACTION_KEY,
        hidden: int = 256,
        depth: int = 3,
        num_qvalue_nets: int = 2,
        lr: float = 3e-4,
        batch_size: int = 256,
        utd_ratio: int = 4,
        gamma: float = 0.99**8,
        tau: float = 0.005,
        alpha_init: float = 1.0,
        target_entropy: float | Literal["auto"] = "auto",
        fixed_alpha: bool = False,
        reward_scale: float = 1.0,
        success_bonus: float = 0.0,
        buffer_size: int = 100_000,
        learning_starts: int = 256,
        seed: int = 0,
        evaluator: Callable[[Any], dict[str, float]] | None = None,
        tensorboard: bool = False,
        log_every: int = 100,
        device: DeviceLike = "auto",
    ) -> None:
        if utd_ratio < 1 or batch_size < 1 or learning_starts < 1:
            raise ValueError(f"utd_ratio, batch_size and learning_starts must be >= 1, got {utd_ratio}, {batch_size}, "
                             f"{learning_starts}.")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}.")
        self.env_factory = env_factory
        self.out_dir = Path(out_dir)
        self.obs_keys = [unravel_key(k) for k in obs_keys]
        if not self.obs_keys:
            raise ValueError("obs_keys is empty: name the observations the actor and critics read.")
        pooled = {unravel_key(k) for k in pool_keys}
        if pooled - set(self.obs_keys):
            raise ValueError(f"pool_keys {sorted(map(str, pooled - set(self.obs_keys)))} are not in obs_keys.")
        self.action_key = unravel_key(action_key)
        self.batch_size, self.utd_ratio, self.learning_starts = int(batch_size), int(utd_ratio), int(learning_starts)
        self.reward_scale, self.success_bonus = float(reward_scale), float(success_bonus)
        self.seed, self.evaluator, self.log_every = int(seed), evaluator, int(log_every)
        self.tensorboard = bool(tensorboard)
        self.buffer_size = int(buffer_size)
        self.config = {
            "obs_keys": [list(k) if isinstance(k, tuple) else k for k in self.obs_keys],
            "pool_keys": sorted(str(k) for k in pooled), "action_key": str(self.action_key), "hidden": int(hidden),
            "depth": int(depth), "num_qvalue_nets": int(num_qvalue_nets), "lr": float(lr),
            "batch_size": self.batch_size, "utd_ratio": self.utd_ratio, "gamma": float(gamma), "tau": float(tau),
            "alpha_init": float(alpha_init), "target_entropy": target_entropy, "fixed_alpha": bool(fixed_alpha),
            "reward_scale": self.reward_scale, "success_bonus": self.success_bonus, "buffer_size": self.buffer_size,
            "learning_starts": self.learning_starts, "seed": self.seed,
        }

        torch.manual_seed(self.seed)
        probe = env_factory(0)
        try:
            shapes = _input_shapes(probe, self.obs_keys)
            actions = probe.full_action_spec
            if self.action_key not in actions.keys(True, True):
                raise missing_key_error(f"the env has no action {self.action_key!r}", actions, noun="Actions",
                                        hint="Pass action_key=.")
            action_spec = actions[self.action_key]
            self._has_executed_steps = _next(K.EXECUTED_STEPS_KEY) in probe.fake_tensordict().keys(True, True)
        finally:
            probe.close()
        if not isinstance(action_spec, Bounded) or len(action_spec.shape) != 1:
            raise TypeError(f"the action {self.action_key!r} must be a flat Bounded spec, got {action_spec}.")
        pool = [k in pooled for k in self.obs_keys]
        self.obs_shapes = shapes
        self.pool = pool
        self.action_low = action_spec.space.low.tolist()
        self.action_high = action_spec.space.high.tolist()
        #: where the networks and the updates are (the collector's policy device)
        self.device = prepare_device(resolve_device(device))
        # on the device before SACLoss is built: it creates its temperature and target networks there, and
        # the actor it trains stays the very module the collector runs (a LossModule.to() would copy it)
        self.actor = make_sac_actor(shapes, self.obs_keys, action_spec, action_key=self.action_key, pool=pool,
                                    hidden=hidden, depth=depth).to(self.device)
        critic = make_sac_critic(shapes, self.obs_keys, int(action_spec.shape[-1]), action_key=self.action_key,
                                 pool=pool, hidden=hidden, depth=depth).to(self.device)
        self.loss_module = SACLoss(
            self.actor, critic, num_qvalue_nets=num_qvalue_nets, loss_function="l2", alpha_init=alpha_init,
            fixed_alpha=fixed_alpha, target_entropy=target_entropy, action_spec=action_spec,
        )
        self.loss_module.set_keys(action=self.action_key, reward=K.RL_REWARD_KEY)
        self.loss_module.make_value_estimator(ValueEstimators.TD0, gamma=float(gamma))
        self.target_updater = SoftUpdate(self.loss_module, tau=float(tau))
        # One Adam over three parameter groups equals three Adams here: each SAC loss term only
        # reaches its own parameters (the actor loss reads detached critics, the targets no_grad).
        groups = [{"params": list(self.loss_module.actor_network_params.values(True, True))},
                  {"params": list(self.loss_module.qvalue_network_params.values(True, True))}]
        if not fixed_alpha:
            groups.append({"params": [self.loss_module.log_alpha]})
        self.optimizer = torch.optim.Adam(groups, lr=float(lr))
        self.generators = {"replay": torch.Generator().manual_seed(self.seed + 1)}
        self.buffer = make_rollout_buffer(self.out_dir / "replay_live", max_size=self.buffer_size)
        self.buffer.set_rng(self.generators["replay"])
        self.progress: dict[str, Any] = {"env_steps": 0, "rl_steps": 0, "episodes": 0, "updates": 0,
                                         "next_eval": 0, "next_checkpoint": 0, "finished": False, "evals": []}
        self._stored_keys: list[NestedKey] | None = None
        self._loggers: list[Any] = []

    # -- persistence -------------------------------------------------------------------------
    @property
    def checkpoint_dir(self) -> Path:
        return self.out_dir / _CHECKPOINT

    def _state_module(self) -> nn.Module:
        return nn.ModuleDict({"sac": self.loss_module})

    def save_checkpoint(self) -> Path:
        """Writes ``out_dir/checkpoint`` (state + replay buffer) atomically: a new folder swapped in."""
        tmp = self.out_dir / f".{_CHECKPOINT}.tmp"
        old = self.out_dir / f".{_CHECKPOINT}.old"
        if tmp.exists():
            shutil.rmtree(tmp)
        save_replay(self.buffer, tmp / "replay", max_size=self.buffer_size)
        save_training_state(tmp / "training_state", model=self._state_module(), optimizer=self.optimizer,
                            scheduler=None, step=int(self.progress["updates"]), generators=self.generators,
                            extra={"progress": self.progress, "config": self.config})
        if self.checkpoint_dir.exists():
            if old.exists():
                shutil.rmtree(old)
            os.replace(self.checkpoint_dir, old)
        os.replace(tmp, self.checkpoint_dir)
        if old.exists():
            shutil.rmtree(old)
        return self.checkpoint_dir

    def _find_checkpoint(self) -> Path | None:
        for path in (self.checkpoint_dir, self.out_dir / f".{_CHECKPOINT}.old"):  # .old: killed mid-swap
            if (path / "training_state").exists() and (path / "replay").exists():
                return path
        return None

    def load_checkpoint(self, path: Path) -> None:
        """Restores networks, optimiser, RNGs, counters and the replay buffer from ``path``.

        Raises:
            ValueError: the checkpoint was written with other hyperparameters.
        """
        import json

        info = json.loads((path / "training_state" / "state.json").read_text())
        saved = info.get("extra", {}).get("config")
        if saved != json.loads(json.dumps(self.config)):
            diff = {k: (saved.get(k) if saved else None, v) for k, v in self.config.items()
                    if not saved or saved.get(k) != json.loads(json.dumps(v))}
            raise ValueError(f"{path} was written with other settings (saved, now): {diff}; use another out_dir or "
                             "the same settings to resume.")
        self.buffer = load_replay(path / "replay", scratch_dir=self.out_dir / "replay_live", max_size=self.buffer_size)
        self.buffer.set_rng(self.generators["replay"])
        state = load_training_state(path / "training_state", model=self._state_module(), optimizer=self.optimizer,
                                    scheduler=None, generators=self.generators)
        self.progress = dict(state["extra"]["progress"])

    # -- logging -------------------------------------------------------------------------------
    def _open_loggers(self) -> None:
        from torchrl.record.loggers import CSVLogger

        self._loggers = [CSVLogger(exp_name="logs", log_dir=str(self.out_dir))]
        if self.tensorboard:
            from torchrl.record.loggers import TensorboardLogger

            self._loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(self.out_dir)))

    def _log(self, metrics: dict[str, float], step: int) -> None:
        for lg in self._loggers:
            for name, value in metrics.items():
                lg.log_scalar(name, float(value), step=step)

    def _write_curve(self) -> None:
        evals = self.progress["evals"]
        if not evals:
            return
        names = sorted({k for e in evals for k in e})
        tmp = self.out_dir / ".eval_curve.csv.tmp"
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=names)
            writer.writeheader()
            writer.writerows(evals)
        os.replace(tmp, self.out_dir / "eval_curve.csv")

    def _evaluate(self) -> None:
        if self.evaluator is None:
            return
        # The evaluation must not move the training's random stream (resume equivalence).
        with torch.random.fork_rng():
            self.actor.eval()
            scores = self.evaluator(self.actor)
            self.actor.train()
        record = {"env_steps": int(self.progress["env_steps"]), "rl_steps": int(self.progress["rl_steps"]),
                  "updates": int(self.progress["updates"]), **{k: float(v) for k, v in scores.items()}}
        self.progress["evals"].append(record)
        self._log({f"eval/{k}": v for k, v in scores.items()}, record["env_steps"])
        self._write_curve()
        logger.info("eval at %d env steps: %s", record["env_steps"], scores)

    # -- one update ----------------------------------------------------------------------------
    def shaped_reward(self, batch: TensorDictBase) -> torch.Tensor:
        """``reward_scale * reward + success_bonus * success`` of each transition: ``[*B, 1]``."""
        reward = batch.get(_next(K.REWARD_KEY)).float() * self.reward_scale
        if self.success_bonus:
            reward = reward + self.success_bonus * batch.get(_next(K.SUCCESS_KEY)).float()
        return reward

    def update(self) -> dict[str, torch.Tensor]:
        """One SAC gradient step on a replay sample; returns the detached loss entries."""
        batch = to_device(self.buffer.sample(self.batch_size), self.device)
        batch.set(_next(K.RL_REWARD_KEY), self.shaped_reward(batch))
        out = self.loss_module(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.target_updater.step()
        self.progress["updates"] += 1
        return {k: v.detach() for k, v in out.items()}

    def _transition(self, batch: TensorDictBase) -> TensorDictBase:
        if self._stored_keys is None:
            present = set(batch.keys(True, True))
            wanted = [*self.obs_keys, self.action_key, *map(_next, self.obs_keys),
                      *map(_next, (K.REWARD_KEY, K.DONE_KEY, K.TERMINATED_KEY, K.TRUNCATED_KEY, K.SUCCESS_KEY,
                                   K.EXECUTED_STEPS_KEY))]
            needed = [*self.obs_keys, self.action_key, _next(K.REWARD_KEY), _next(K.DONE_KEY), _next(K.TERMINATED_KEY)]
            if self.success_bonus:
                needed.append(_next(K.SUCCESS_KEY))
            missing = [k for k in needed if k not in present]
            if missing:
                raise missing_key_error(f"collected transitions lack {missing}", present)
            self._stored_keys = [k for k in wanted if k in present]
        return batch.select(*self._stored_keys).reshape(-1).clone()

    # -- the loop ------------------------------------------------------------------------------
    def train(self, total_env_steps: int, *, eval_every: int = 5_000, checkpoint_every: int = 5_000) -> dict[str, Any]:
        """Collects and trains until ``total_env_steps`` env steps; resumes from ``out_dir/checkpoint``.

        Args:
            total_env_steps: simulator steps in all (a chunk of ``n`` executed actions counts ``n``).
            eval_every: env steps between evaluations (run at the first episode end past each mark).
            checkpoint_every: env steps between checkpoints (likewise at episode ends).

        Returns:
            A summary: the counters, the evaluation history and the last training metrics.
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        found = self._find_checkpoint()
        if found is not None:
            self.load_checkpoint(found)
            logger.info("resuming from %s at %d env steps (%d episodes)", found, self.progress["env_steps"],
                        self.progress["episodes"])
            if self.progress["finished"] and self.progress["env_steps"] >= total_env_steps:
                return self._summary({})
            if self.progress["finished"]:
                logger.warning("continuing a finished run: the episode it stopped in is abandoned, the next starts")
            self.progress["finished"] = False
        # Checkpoints sit at episode ends: the env's whole state is the index of the next episode.
        env = self.env_factory(int(self.progress["episodes"]))
        collector = None
        try:
            rng = torch.get_rng_state()
            collector = Collector(env, self.actor, frames_per_batch=1, total_frames=-1,
                                  exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False,
                                  **collector_devices(self.device))
            # whatever the collector drew while probing the policy, the run's stream continues from here
            torch.set_rng_state(rng)
            self._open_loggers()
            if not self.progress["evals"] and self.progress["env_steps"] == 0:
                self._evaluate()
                self.progress["next_eval"] = int(eval_every)
            last: dict[str, torch.Tensor] = {}
            episode_return, episode_success = 0.0, False
            for batch in collector:
                data = self._transition(batch)
                self.buffer.extend(data)
                p = self.progress
                p["rl_steps"] += 1
                p["env_steps"] += int(data.get(_next(K.EXECUTED_STEPS_KEY)).sum()) if self._has_executed_steps else 1
                episode_return += float(data.get(_next(K.REWARD_KEY)).sum())
                success = data.get(_next(K.SUCCESS_KEY), None)
                episode_success = episode_success or bool(success is not None and success.any())
                if len(self.buffer) >= self.learning_starts:
                    for _ in range(self.utd_ratio):
                        last = self.update()
                        if p["updates"] % self.log_every == 0:
                            self._log({f"train/{k}": float(v) for k, v in last.items()}, p["env_steps"])
                done = bool(data.get(_next(K.DONE_KEY)).any())
                if done:
                    p["episodes"] += 1
                    self._log({"train/episode_return": episode_return, "train/episode_success": float(episode_success)},
                              p["env_steps"])
                    episode_return, episode_success = 0.0, False
                if p["env_steps"] >= total_env_steps:
                    break
                if done and p["env_steps"] >= p["next_eval"]:
                    self._evaluate()
                    while p["next_eval"] <= p["env_steps"]:
                        p["next_eval"] += int(eval_every)
                if done and p["env_steps"] >= p["next_checkpoint"]:
                    p["next_checkpoint"] = p["env_steps"] + int(checkpoint_every)
                    self.save_checkpoint()
            self._evaluate()
            self.progress["finished"] = True
            self.save_checkpoint()
            self.save_actor(self.out_dir / "actor")
            summary = self._summary(last)
            atomic_write_json(self.out_dir / "summary.json", summary)
            return summary
        finally:
            if collector is not None:
                collector.shutdown()
            if not env.is_closed:
                env.close()
            for lg in self._loggers:
                experiment = getattr(lg, "experiment", None)
                if hasattr(experiment, "close"):
                    experiment.close()
            self._loggers = []

    def _summary(self, last: dict[str, torch.Tensor]) -> dict[str, Any]:
        p = self.progress
        evals = p["evals"]
        return {
            "env_steps": int(p["env_steps"]), "rl_steps": int(p["rl_steps"]), "episodes": int(p["episodes"]),
            "updates": int(p["updates"]), "evals": evals,
            "start": evals[0] if evals else None, "final": evals[-1] if evals else None,
            "train": {k: float(v) for k, v in last.items()}, "config": self.config,
        }

    def save_actor(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """The trained actor alone (safetensors + JSON); :func:`load_sac_actor` rebuilds it."""
        return save_sac_actor(self.actor, path, obs_keys=self.obs_keys, obs_shapes=self.obs_shapes, pool=self.pool,
                              action_key=self.action_key, low=self.action_low, high=self.action_high,
                              hidden=self.config["hidden"], depth=self.config["depth"], metadata=metadata)


def save_sac_actor(
    actor: ProbabilisticActor,
    path: str | Path,
    *,
    obs_keys: Sequence[NestedKey],
    obs_shapes: Sequence[Sequence[int]],
    pool: Sequence[bool],
    action_key: NestedKey,
    low: Sequence[float],
    high: Sequence[float],
    hidden: int,
    depth: int,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Writes the actor's weights and everything :func:`load_sac_actor` needs to rebuild it."""
    def _key(k):
        k = unravel_key(k)
        return list(k) if isinstance(k, tuple) else k

    config = {"obs_keys": [_key(k) for k in obs_keys], "obs_shapes": [list(s) for s in obs_shapes],
              "pool": [bool(p) for p in pool], "action_key": _key(action_key), "low": list(low), "high": list(high),
              "hidden": int(hidden), "depth": int(depth)}
    return save_checkpoint(path, actor.state_dict(), kind=_ACTOR_KIND, config=config, metadata=metadata)


def load_sac_actor(path: str | Path) -> ProbabilisticActor:
    """Rebuilds an actor written by :func:`save_sac_actor` / :meth:`LatentSACTrainer.save_actor`.

    Raises:
        edar_rl.checkpoint.CheckpointError: missing or damaged files, or another kind of checkpoint.
    """
    ckpt = load_checkpoint(path, kind=_ACTOR_KIND)
    c = ckpt.config
    try:
        keys = [tuple(k) if isinstance(k, list) else k for k in c["obs_keys"]]
        action_key = tuple(c["action_key"]) if isinstance(c["action_key"], list) else c["action_key"]
        low, high = torch.tensor(c["low"]), torch.tensor(c["high"])
        spec = Bounded(low, high, shape=low.shape, dtype=torch.float32)
        actor = make_sac_actor([tuple(s) for s in c["obs_shapes"]], keys, spec, action_key=action_key, pool=c["pool"],
                               hidden=c["hidden"], depth=c["depth"])
    except KeyError as err:
        raise CheckpointError(f"{path}: the actor config lacks {err}; it was not written by save_sac_actor.") from err
    ckpt.load_into(actor)
    return actor


# ---------------------------------------------------------------------------------------------
# Meta-World env factories (picklable, one per training run or evaluation)
# ---------------------------------------------------------------------------------------------
def agent_observation_keys(agent) -> list[NestedKey]:
    """What an agent's flow policy conditions on (visual tokens, normalised state, instruction embedding)."""
    cfg = agent.policy.backbone_config
    return [k for k, d in ((K.VISUAL_TOKENS_KEY, cfg.context_dim), (K.STATE_NORM_KEY, cfg.state_dim),
                           (K.INSTRUCTION_EMBEDDING_KEY, cfg.instruction_dim)) if d]


@dataclass
class AgentSteeringEnvFactory:
    """``episode -> agent.make_metaworld_env(task, episode_index=offset + episode) + FlowSteeringTransform``.

    Args:
        agent: a latent-interface :class:`~edar_rl.agent.Agent` (its policy becomes the frozen flow).
        task: Meta-World task name.
        mode, noise_bound, residual_scale: see :class:`FlowSteeringTransform`.
        episode_offset: goal index of episode 0 (training: apart from the evaluation goals).
        seed: simulator seed (evaluation: the protocol's ``1000 + i`` when ``seed_per_episode``).
        seed_per_episode: seed each env with ``seed + episode``.
        max_episode_steps: env steps per episode.
    """

    agent: Any
    task: str
    mode: SteeringMode = "noise"
    noise_bound: float = DSRL_NOISE_BOUND
    residual_scale: float = 0.5
    episode_offset: int = 0
    seed: int = 0
    seed_per_episode: bool = False
    max_episode_steps: int = 500

    def __post_init__(self) -> None:
        if self.agent.edar is None:
            raise ValueError("latent-space RL needs a latent agent (an EDAR to decode); this one is raw_chunk.")

    def __call__(self, episode: int) -> TransformedEnv:
        seed = self.seed + episode if self.seed_per_episode else self.seed
        env = self.agent.make_metaworld_env(self.task, episode_index=self.episode_offset + episode, seed=seed,
                                            max_episode_steps=self.max_episode_steps, terminate_on_success=True)
        env.append_transform(FlowSteeringTransform(self.agent.policy, mode=self.mode, noise_bound=self.noise_bound,
                                                   residual_scale=self.residual_scale))
        return env


@dataclass
class MetaWorldRawEnvFactory:
    """``episode -> MetaWorldEnv(task)`` acting with raw one-step actions (the SAC-from-scratch baseline).

    Observations: the raw proprio state and 39-d simulator state (``STATE_KEY``, ``SIM_STATE_KEY``);
    success ends the episode, as for the latent-space runs.
    """

    task: str
    episode_offset: int = 0
    seed: int = 0
    seed_per_episode: bool = False
    max_episode_steps: int = 500

    def __call__(self, episode: int) -> EnvBase:
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        seed = self.seed + episode if self.seed_per_episode else self.seed
        return MetaWorldEnv(self.task, seed=seed, episode_index=self.episode_offset + episode, render=False,
                            camera_names=None, max_episode_steps=self.max_episode_steps, terminate_on_success=True)


def train_metaworld_sac(
    task: str,
    *,
    out_dir: str | Path,
    agent: Any = None,
    action_space: ActionSpace = "noise",
    env_steps: int = 50_000,
    noise_bound: float = DSRL_NOISE_BOUND,
    residual_scale: float = 0.5,
    episode_offset: int = 100,
    max_episode_steps: int = 500,
    eval_episodes: int = 10,
    eval_seed: int = 1000,
    eval_every: int = 5_000,
    checkpoint_every: int = 5_000,
    gamma_env: float = 0.99,
    reward_scale: float = 1.0,
    success_bonus: float | None = None,
    max_step_reward: float = 10.0,
    hidden: int = 256,
    depth: int = 3,
    num_qvalue_nets: int = 2,
    lr: float = 3e-4,
    batch_size: int = 256,
    utd_ratio: int = 4,
    tau: float = 0.005,
    alpha_init: float = 1.0,
    target_entropy: float | Literal["auto"] = "auto",
    buffer_size: int = 100_000,
    learning_starts: int = 256,
    seed: int = 0,
    tensorboard: bool = False,
    device: DeviceLike = "auto",
) -> dict[str, Any]:
    """SAC on one Meta-World task, in the agent's noise / latent space or on raw actions; resumable.

    Training runs on goals ``episode_offset, episode_offset + 1, ...``; the evaluation on goals
    ``0 .. eval_episodes - 1`` with seeds ``eval_seed + i`` under deterministic exploration (the
    project's Meta-World protocol), at env step 0 (the starting policy: ``a = 0`` is the BC
    policy's deterministic sample in the latent spaces) and every ``eval_every`` env steps.

    Args:
        task: Meta-World task name.
        out_dir: the run folder (a rerun resumes it).
        agent: the :class:`~edar_rl.agent.Agent` to steer (not needed for ``action_space="raw"``).
        action_space: ``"noise"`` (DSRL), ``"latent"`` (residual around the BC prediction) or ``"raw"``
            (SAC from scratch on one-step actions, the baseline a user would try first).
        env_steps: simulator steps of training.
        noise_bound, residual_scale: see :class:`FlowSteeringTransform`.
        episode_offset: first training goal.
        max_episode_steps: env steps per episode (success ends it earlier).
        eval_episodes, eval_seed, eval_every: the periodic evaluation.
        checkpoint_every: env steps between checkpoints.
        gamma_env: discount per env step (per RL step: ``gamma_env ** n`` for ``n`` env steps per action).
        reward_scale: factor on the task reward.
        success_bonus: added at success; ``None``: :func:`absorbing_success_bonus` with ``max_step_reward``.
        max_step_reward: the task's largest reward per env step (Meta-World v3: 10).
        hidden, depth, num_qvalue_nets, lr, batch_size, utd_ratio, tau, alpha_init, target_entropy,
        buffer_size, learning_starts, seed, tensorboard: see :class:`LatentSACTrainer`.
        device: where SAC trains and the steered agent's policy and EDAR run (``"auto"``: the GPU when
            there is one); the agent is moved there.

    Returns:
        The trainer's summary plus ``task``, ``action_space`` and ``wall_s``.
    """
    import time

    if action_space not in ("noise", "latent", "raw"):
        raise ValueError(f"action_space must be 'noise', 'latent' or 'raw', got {action_space!r}.")
    t0 = time.perf_counter()
    if action_space == "raw":
        steps_per_action = 1
        train_envs = MetaWorldRawEnvFactory(task, episode_offset=episode_offset, seed=seed,
                                            max_episode_steps=max_episode_steps)
        eval_envs = MetaWorldRawEnvFactory(task, seed=eval_seed, seed_per_episode=True,
                                           max_episode_steps=max_episode_steps)
        obs_keys, action_key = [K.STATE_KEY, K.SIM_STATE_KEY], K.ACTION_KEY
    else:
        if agent is None:
            raise ValueError(f"action_space={action_space!r} steers an agent's flow policy: pass agent=.")
        agent.to(device)
        steps_per_action = int(agent.n_exec)
        steer = dict(mode=action_space, noise_bound=noise_bound, residual_scale=residual_scale,
                     max_episode_steps=max_episode_steps)
        train_envs = AgentSteeringEnvFactory(agent, task, episode_offset=episode_offset, seed=seed, **steer)
        eval_envs = AgentSteeringEnvFactory(agent, task, seed=eval_seed, seed_per_episode=True, **steer)
        obs_keys, action_key = agent_observation_keys(agent), K.STEERING_ACTION_KEY
    if success_bonus is None:
        success_bonus = absorbing_success_bonus(reward_scale=reward_scale, max_step_reward=max_step_reward,
                                                gamma_env=gamma_env, steps_per_action=steps_per_action)
    evaluator = EpisodeEvaluator(eval_envs, range(eval_episodes),
                                 max_steps=math.ceil(max_episode_steps / steps_per_action) + 1)
    trainer = LatentSACTrainer(
        train_envs, out_dir=out_dir, obs_keys=obs_keys, action_key=action_key, hidden=hidden, depth=depth,
        num_qvalue_nets=num_qvalue_nets, lr=lr, batch_size=batch_size, utd_ratio=utd_ratio,
        gamma=gamma_env**steps_per_action, tau=tau, alpha_init=alpha_init, target_entropy=target_entropy,
        reward_scale=reward_scale, success_bonus=success_bonus, buffer_size=buffer_size,
        learning_starts=learning_starts, seed=seed, evaluator=evaluator, tensorboard=tensorboard, device=device,
    )
    summary = trainer.train(env_steps, eval_every=eval_every, checkpoint_every=checkpoint_every)
    return {"task": task, "action_space": action_space, **summary, "wall_s": time.perf_counter() - t0}
