"""The latent flow-matching policy (paper, "Downstream Policy Evaluation") and its TorchRL actor.

The policy learns a velocity field ``v_psi(Z_tau, tau, c)`` whose flow carries
``Z_0 ~ N(0, I)`` to the action representation ``Z_1``; ``c`` is the current
visual tokens, the proprio state and the instruction embedding. The same class
is every policy of the paper's controlled comparison, only the *action
interface* changes:

=========================  ===================  ==========================
``interface``              tokens predicted     written at
=========================  ===================  ==========================
``"latent"``               EDAR's ``[K, d]``     :data:`~edar_rl.keys.LATENT_KEY`
``"action_only_latent"``   the action-only       :data:`~edar_rl.keys.LATENT_KEY`
                           baseline's ``[K, d]``
``"raw_chunk"``            ``[H, A]``            :data:`~edar_rl.keys.ACTION_CHUNK_KEY`
=========================  ===================  ==========================

**Target scale.** Flow matching from ``N(0, I)`` expects unit-scale targets, so
the policy stores per-dimension statistics of its targets (``target_loc``,
``target_scale``; buffers, saved in the checkpoint). Training normalises targets
with them (:meth:`LatentFlowPolicy.normalize_target`) and sampling undoes it, so
the actor always emits targets in their original units (EDAR latents ready for
the decoder; raw-interface chunks in whatever units they were trained in —
normalised dataset actions in the controlled comparison, un-normalised by
:class:`~edar_rl.envs.transforms.RawChunkTransform`).

**Exploration.** Under a deterministic exploration type
(``ExplorationType.DETERMINISTIC``, ``MODE`` or ``MEAN``, see
:func:`torchrl.envs.utils.set_exploration_type`) sampling starts from
``Z_0 = 0``, the mode of the noise, so evaluation is deterministic and needs no
seed; otherwise (``RANDOM``, or no context set: TorchRL's default) ``Z_0 ~ N(0, I)``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from edar_rl.checkpoint import load_checkpoint, save_checkpoint
from edar_rl.compilation import (
    INFERENCE_OPTIONS,
    AheadOfTimeModule,
    CompiledFunction,
    CompileMode,
    check_compile,
    compiled_cache,
)
from edar_rl.keys import (
    ACTION_CHUNK_KEY,
    INSTRUCTION_EMBEDDING_KEY,
    LATENT_KEY,
    STATE_KEY,
    VISUAL_TOKENS_KEY,
)
from edar_rl.policies.backbone import FlowBackboneConfig, FlowTransformer
from edar_rl.policies.flow_matching import euler_integrate
from edar_rl.precision import Precision, autocast, check_precision

__all__ = ["ActionInterface", "LatentFlowPolicy", "FlowPolicyActor", "default_out_key"]

logger = logging.getLogger(__name__)

ActionInterface = Literal["latent", "raw_chunk", "action_only_latent"]
_INTERFACES = ("latent", "raw_chunk", "action_only_latent")
_DETERMINISTIC = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)
_KIND = "latent_flow_policy"


def _integrate(
    policy: LatentFlowPolicy,
    z0: torch.Tensor,
    steps: int,
    context: torch.Tensor | None,
    state: torch.Tensor | None,
    instruction: torch.Tensor | None,
) -> torch.Tensor:
    # The conditioning does not change across Euler steps: encoded once (with the "prefix"
    # attention layout that is the whole condition stack, see FlowTransformer).
    condition = policy.net.encode_condition(context, state, instruction)
    # z stays fp32 under bf16 autocast: fp32 z0 plus a bf16 velocity promotes
    return euler_integrate(lambda z, tau: policy.net.velocity_from(condition, z, tau), z0, steps=steps)


_COMPILED: dict[str, CompiledFunction] = {}


def _compiled_integrate() -> CompiledFunction:
    # One compiled function for every policy (Dynamo guards on the module it is given, so each policy
    # and input shape gets its own graph); kept out of the module so copies of a policy stay plain.
    # Also the fallback of the ahead-of-time path.
    if "integrate" not in _COMPILED:
        _COMPILED["integrate"] = CompiledFunction(_integrate, options=INFERENCE_OPTIONS)
    return _COMPILED["integrate"]


_CONDITIONS = ("context", "state", "instruction")


class _Integration(torch.nn.Module):
    """One sampling integration as a module of positional tensors, what AOTInductor exports:
    ``(z0, *conditions present) -> Z_1`` under the policy's precision."""

    def __init__(self, policy: LatentFlowPolicy, steps: int, present: tuple[str, ...]) -> None:
        super().__init__()
        self.policy = policy
        self.steps = steps
        self.present = present

    def forward(self, z0: torch.Tensor, *conditions: torch.Tensor) -> torch.Tensor:
        given = dict.fromkeys(_CONDITIONS) | dict(zip(self.present, conditions))
        with autocast(self.policy.precision, device=z0.device):
            return _integrate(self.policy, z0, self.steps, **given)


def _ahead_of_time_integrate(policy: LatentFlowPolicy, z0: torch.Tensor, steps: int, **given: torch.Tensor | None
                             ) -> torch.Tensor:
    """``compile="aot"``: AOTInductor per input signature, ``torch.compile`` (then eager) where that fails."""
    present = tuple(name for name in _CONDITIONS if given[name] is not None)
    key = ("integrate", steps, present, policy.precision, policy.training)
    cache = compiled_cache(policy)
    integrate = cache.get(key)
    if integrate is None:
        compiled = _compiled_integrate()

        def fallback(z0: torch.Tensor, *conditions: torch.Tensor) -> torch.Tensor:
            with autocast(policy.precision, device=z0.device):
                return compiled(policy, z0, steps, **(dict.fromkeys(_CONDITIONS) | dict(zip(present, conditions))))

        # (no .eval() on the wrapper: it would switch the policy's mode, which is part of the key)
        integrate = cache[key] = AheadOfTimeModule(_Integration(policy, steps, present), fallback=fallback,
                                                   name="the sampling of LatentFlowPolicy(compile='aot')")
    return integrate(z0, *(given[name] for name in present))


def default_out_key(interface: ActionInterface) -> NestedKey:
    """Where an actor of ``interface`` writes its prediction by default."""
    return ACTION_CHUNK_KEY if interface == "raw_chunk" else LATENT_KEY


class LatentFlowPolicy(nn.Module):
    """Flow-matching policy over action tokens, conditioned on vision, state and language.

    Args:
        backbone: sizes of the velocity network (``num_tokens``/``token_dim`` are the interface).

    Keyword Args:
        interface: ``"latent"`` (EDAR), ``"action_only_latent"`` (the action-only baseline)
            or ``"raw_chunk"`` (raw ``[H, A]`` chunks). Changes only bookkeeping (default
            output key, checkpoint tag): the network and the maths are identical.
        num_inference_steps: Euler steps at sampling time (paper default: 10).
        precision: ``"fp32"`` (default) or ``"bf16"``: the autocast :meth:`sample` runs the
            network under (:mod:`edar_rl.precision`; the Euler state and the weights stay fp32).
            A runtime choice, not saved in checkpoints; settable as an attribute.
        compile: run :meth:`sample`'s integration (condition encoding and every Euler step, one
            graph) compiled: ``True`` through ``torch.compile`` (:mod:`edar_rl.compilation`; eager if
            the compiler is unavailable; seconds to compile with TorchInductor's cache warm, paying
            after a few hundred calls), ``"aot"`` ahead of time by AOTInductor, one runner per input
            shape reading the live weights (:class:`~edar_rl.compilation.AheadOfTimeModule`; ~40 s
            per shape on a 2-core CPU, a few percent faster per call: long runs). A runtime choice
            like ``precision``.

    Shape:
        - context: ``(*B, N, D)`` or ``None``; state: ``(*B, S)`` or ``None``;
          instruction: ``(*B, E)`` or ``None`` (those the backbone was built with)
        - output of :meth:`forward` / :meth:`sample`: ``(*B, T, token_dim)``

    Examples:
        >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=4, state_dim=4)
        >>> policy = LatentFlowPolicy(cfg)
        >>> policy(state=torch.zeros(3, 4)).shape
        torch.Size([3, 4, 4])
    """

    def __init__(
        self,
        backbone: FlowBackboneConfig,
        *,
        interface: ActionInterface = "latent",
        num_inference_steps: int = 10,
        precision: Precision = "fp32",
        compile: CompileMode = False,
    ) -> None:
        super().__init__()
        if interface not in _INTERFACES:
            raise ValueError(f"interface must be one of {_INTERFACES}, got {interface!r}.")
        if num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {num_inference_steps}.")
        self.backbone_config = backbone
        self.interface: ActionInterface = interface
        self.num_inference_steps = int(num_inference_steps)
        self.precision: Precision = check_precision(precision)
        self.compile: CompileMode = check_compile(compile)
        self.net = FlowTransformer(backbone)
        shape = (backbone.num_tokens, backbone.token_dim)
        self.register_buffer("target_loc", torch.zeros(shape))
        self.register_buffer("target_scale", torch.ones(shape))
        self.metadata: dict[str, Any] = {}

    # -- target normalisation -------------------------------------------------------------
    @property
    def target_shape(self) -> torch.Size:
        """``(T, token_dim)``, the shape of one prediction."""
        return torch.Size((self.backbone_config.num_tokens, self.backbone_config.token_dim))

    def set_target_statistics(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        """Stores the target statistics (broadcastable to ``(T, token_dim)``).

        Raises:
            ValueError: if a scale is not strictly positive or a value is not finite.
        """
        loc = torch.as_tensor(loc, dtype=torch.float32).expand(self.target_shape)
        scale = torch.as_tensor(scale, dtype=torch.float32).expand(self.target_shape)
        if not (torch.isfinite(loc).all() and torch.isfinite(scale).all()) or (scale <= 0).any():
            raise ValueError("target statistics must be finite with scale > 0; got non-finite or scale <= 0.")
        self.target_loc.copy_(loc)
        self.target_scale.copy_(scale)

    @torch.no_grad()
    def fit_target_statistics(
        self, targets: torch.Tensor, *, per_token: bool = False, eps: float = 1e-6
    ) -> None:
        """Sets the statistics from a sample of targets ``(M, T, token_dim)``.

        Args:
            targets: training targets (e.g. EDAR latents of the whole dataset).
            per_token: statistics per ``(token, dim)`` instead of per dim over all tokens.
            eps: floor on the standard deviation (a constant dim gets scale ``eps``, not 0).
        """
        if targets.shape[-2:] != self.target_shape:
            raise ValueError(
                f"targets must end with {tuple(self.target_shape)}, got {tuple(targets.shape)}."
            )
        flat = targets.reshape(-1, *self.target_shape).float()
        dims = (0,) if per_token else (0, 1)
        loc = flat.mean(dims, keepdim=True)[0]
        scale = flat.std(dims, keepdim=True, correction=0)[0].clamp_min(eps)
        self.set_target_statistics(loc, scale)

    def normalize_target(self, target: torch.Tensor) -> torch.Tensor:
        """Data units -> unit scale (what the flow is trained on)."""
        return (target - self.target_loc) / self.target_scale

    def denormalize_target(self, z: torch.Tensor) -> torch.Tensor:
        """Unit scale -> data units."""
        return z * self.target_scale + self.target_loc

    # -- the field and sampling -----------------------------------------------------------
    @staticmethod
    def _batch_shape(
        context: torch.Tensor | None, state: torch.Tensor | None, instruction: torch.Tensor | None
    ) -> torch.Size:
        if context is not None:
            return context.shape[:-2]
        if state is not None:
            return state.shape[:-1]
        if instruction is not None:
            return instruction.shape[:-1]
        return torch.Size(())

    def velocity(
        self,
        z_tau: torch.Tensor,
        tau: torch.Tensor,
        context: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        instruction: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``v_psi(Z_tau, tau, c)`` in normalised target units.

        Shape:
            - z_tau: ``(B, T, token_dim)``; tau: ``(B,)``; conditions with leading ``B``.
            - output: ``(B, T, token_dim)``
        """
        return self.net(z_tau, tau, context=context, state=state, instruction=instruction)

    def sample(
        self,
        context: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        instruction: torch.Tensor | None = None,
        *,
        z0: torch.Tensor | None = None,
        steps: int | None = None,
        deterministic: bool | None = None,
        batch_shape: torch.Size | tuple[int, ...] | None = None,
    ) -> torch.Tensor:
        """Integrates the learned flow from ``Z_0`` and returns targets in data units.

        Args:
            context: visual tokens ``(*B, N, D)``.
            state: proprio state ``(*B, S)``.
            instruction: instruction embedding ``(*B, E)``.
            z0: explicit start point ``(*B, T, token_dim)``; overrides ``deterministic``.
            steps: Euler steps (default: ``num_inference_steps``).
            deterministic: ``True`` starts from ``Z_0 = 0``, ``False`` from ``N(0, I)``;
                ``None`` follows :func:`torchrl.envs.utils.exploration_type`.
            batch_shape: batch shape when no condition is given.

        Returns:
            ``(*B, T, token_dim)``.
        """
        shape = self._batch_shape(context, state, instruction)
        if batch_shape is not None:
            shape = torch.Size(batch_shape)
        ref = self.target_loc
        if z0 is None:
            if deterministic is None:
                deterministic = exploration_type() in _DETERMINISTIC
            full = (*shape, *self.target_shape)
            z0 = torch.zeros(full, device=ref.device, dtype=ref.dtype)
            if not deterministic:
                z0.normal_()
        # The backbone takes one flat batch dim.
        n = shape.numel()
        flat = {
            "context": None if context is None else context.reshape(n, *context.shape[-2:]),
            "state": None if state is None else state.reshape(n, state.shape[-1]),
            "instruction": None if instruction is None else instruction.reshape(n, instruction.shape[-1]),
        }
        z0 = z0.reshape(n, *self.target_shape)
        steps = steps or self.num_inference_steps
        if self.compile == "aot":
            z = _ahead_of_time_integrate(self, z0, steps, **flat)
        else:
            integrate = _compiled_integrate() if self.compile else _integrate
            with autocast(self.precision, device=ref.device):
                z = integrate(self, z0, steps, **flat)
        return self.denormalize_target(z).reshape(*shape, *self.target_shape)

    def forward(
        self,
        context: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        instruction: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Samples one prediction per batch element (exploration type decides the noise)."""
        return self.sample(context, state, instruction)

    # -- checkpoints -----------------------------------------------------------------------
    def save_pretrained(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Writes ``model.safetensors`` (weights + target statistics) and ``config.json`` atomically.

        Uses the project's checkpoint format (:mod:`edar_rl.checkpoint`, kind
        ``"latent_flow_policy"``): no pickle, SHA-256 of the weights recorded.

        Args:
            path: directory (created if needed).
            metadata: JSON-serialisable extras (e.g. the EDAR checkpoint used, the dataset's
                normalisation statistics); merged into :attr:`metadata`.

        Returns:
            The directory.
        """
        if metadata:
            self.metadata.update(metadata)
        config = {
            "interface": self.interface,
            "num_inference_steps": self.num_inference_steps,
            "backbone": self.backbone_config.to_dict(),
        }
        return save_checkpoint(path, self.state_dict(), kind=_KIND, config=config, metadata=self.metadata)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        map_location: str | torch.device = "cpu",
        precision: Precision = "fp32",
        compile: CompileMode = False,
    ) -> LatentFlowPolicy:
        """Loads a checkpoint written by :meth:`save_pretrained`.

        Args:
            path: the checkpoint directory.
            map_location: device of the loaded weights.
            precision: sampling precision of the loaded policy (not part of the checkpoint).
            compile: compile its sampling (``False``, ``True`` or ``"aot"``; not part of the checkpoint either).

        Raises:
            edar_rl.checkpoint.CheckpointError: missing/damaged files or another kind of checkpoint.
        """
        ckpt = load_checkpoint(path, kind=_KIND, map_location=map_location)
        cfg = ckpt.config
        policy = cls(
            FlowBackboneConfig.from_dict(cfg["backbone"]),
            interface=cfg["interface"],
            num_inference_steps=cfg["num_inference_steps"],
            precision=precision,
            compile=compile,
        )
        ckpt.load_into(policy)
        policy.metadata = dict(ckpt.metadata)
        return policy.to(map_location)


class FlowPolicyActor(TensorDictModule):
    """TorchRL actor around :class:`LatentFlowPolicy`: reads the conditions, writes the prediction.

    Only the conditions the backbone was built with are read. Works with collectors,
    :class:`~torchrl.envs.EnvBase.rollout` and any batch shape.

    Args:
        policy: the flow policy.

    Keyword Args:
        context_key: visual tokens. Defaults to :data:`~edar_rl.keys.VISUAL_TOKENS_KEY`.
        state_key: proprio state. Defaults to :data:`~edar_rl.keys.STATE_KEY`.
        instruction_key: instruction embedding. Defaults to :data:`~edar_rl.keys.INSTRUCTION_EMBEDDING_KEY`.
        out_key: where to write; defaults to :data:`~edar_rl.keys.LATENT_KEY` for the latent
            interfaces and :data:`~edar_rl.keys.ACTION_CHUNK_KEY` for ``"raw_chunk"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=4, state_dim=4)
        >>> actor = FlowPolicyActor(LatentFlowPolicy(cfg))
        >>> td = actor(TensorDict({("observation", "state"): torch.zeros(2, 4)}, batch_size=[2]))
        >>> td["edar", "latent"].shape
        torch.Size([2, 4, 4])
    """

    def __init__(
        self,
        policy: LatentFlowPolicy,
        *,
        context_key: NestedKey = VISUAL_TOKENS_KEY,
        state_key: NestedKey = STATE_KEY,
        instruction_key: NestedKey = INSTRUCTION_EMBEDDING_KEY,
        out_key: NestedKey | None = None,
    ) -> None:
        cfg = policy.backbone_config
        in_keys: dict[str, NestedKey] = {}  # argument name -> tensordict key
        if cfg.context_dim:
            in_keys["context"] = context_key
        if cfg.state_dim:
            in_keys["state"] = state_key
        if cfg.instruction_dim:
            in_keys["instruction"] = instruction_key
        out_key = default_out_key(policy.interface) if out_key is None else out_key
        super().__init__(policy, in_keys=in_keys, out_keys=[out_key], out_to_in_map=True, strict=True)

    def forward(self, tensordict: TensorDictBase, *args: Any, **kwargs: Any) -> TensorDictBase:
        try:
            return super().forward(tensordict, *args, **kwargs)
        except KeyError as err:
            present = set(tensordict.keys(True, True))
            missing = [k for k in self.in_keys if k not in present]
            if not missing:
                raise
            raise KeyError(
                f"FlowPolicyActor needs {missing} but the tensordict has {sorted(present, key=str)}. "
                "Append VisualTokens / InstructionEmbedding to the env (or re-key the actor with "
                "context_key=/state_key=/instruction_key=)."
            ) from err
