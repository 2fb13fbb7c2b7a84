"""Acting through an action representation: :class:`LatentActionTransform` and :class:`RawChunkTransform`.

``env = env.append_transform(LatentActionTransform(edar))`` is all a user writes: the
env's policy-facing action becomes EDAR's latent ``Z_t`` ``[K, d_latent]``; on
``env.step`` the transform

1. reads the latent (and, only for a decoder whose mask lets action queries see
   them — the main-text mask — the **current** visual tokens ``X_t``),
2. refuses non-finite latents (``ValueError`` before anything reaches the simulator),
3. decodes the chunk with the frozen decoder, ``g_phi(Z_t, V[, X_t]) -> [H, A]``,
4. un-normalises it with the dataset statistics the EDAR was trained with,
   clips it to the base env's action bounds, keeps the first ``n_exec`` actions
   (paper: 8 of ``H = 16``),
5. executes them through TorchRL's :class:`~torchrl.envs.transforms.MultiAction`
   (rewards summed over the executed steps; a ``done`` inside the chunk stops
   execution, which Meta-World requires: it raises when stepped past truncation),
6. writes what ran into the transition: ``("next", EXECUTED_CHUNK_KEY)``
   ``[n_exec, A]`` (raw actions; entries past ``executed_steps`` were planned but not run)
   and ``("next", EXECUTED_STEPS_KEY)`` ``[1]``. The latent stays at the root, where
   the policy wrote it, so a replay buffer stores ``(obs, Z_t, executed actions,
   summed reward, next obs)``.

:class:`RawChunkTransform` is the same execution path for the raw-action baseline
(the policy emits an ``[H, A]`` chunk, normalised or not): un-normalise, clip, first
``n_exec``, ``MultiAction``. The paper's controlled comparison needs exactly that:
one executor, different action interfaces. The action-only baseline is an EDAR
checkpoint of the ``action_only`` variant and goes through
:class:`LatentActionTransform` unchanged.

**Structure.** Both are a :class:`~torchrl.envs.transforms.Compose` of
``[MultiAction-based executor, decode head]``. The inverse pass runs a Compose from
its last transform to its first, so the head (latent -> raw chunk) runs first and the
executor (raw chunk -> steps) second, and ``transform_input_spec`` runs forward: the
executor turns ``action [A]`` into the chunk spec, the head turns that into the latent
spec. Nothing needs to be placed by hand.

**Transform order and rendering** (rendering dominates CPU cost). Transforms appended
*before* this one run on every inner step; those appended *after* it run once per
chunk. So append observation encoders after it::

    env = MetaWorldEnv("reach-v3", camera_names=("corner",))
    # append_transform returns the TransformedEnv (a bare env is left untouched): keep it
    env = env.append_transform(LatentActionTransform(edar, n_exec=8))
    env = env.append_transform(VisualTokens(image_encoder))    # once per executed chunk
    env = env.append_transform(InstructionEmbedding(encoder))

When the base env exposes ``set_render_images(bool)`` (Meta-World's wrapper does),
``render_inner_steps=False`` (the default) switches pixels off for the inner steps
of a chunk and on for its last one, so only the observations the policy sees are
rendered; if a ``done`` stops the chunk early, the terminal frame is rendered
on demand (``render_views()``). With a batched base env (``SerialEnv`` /
``ParallelEnv`` *inside* the transform) the sub-envs cannot be switched from here:
put the transform in each worker instead, ``SerialEnv(n, lambda:
make_env().append_transform(LatentActionTransform(edar)))``.

When a ``done`` stops the chunk early in every env, TorchRL skips the final step of the
whole transform chain (``MultiAction`` leaves nothing to execute); the executor then runs
the transforms appended after it itself, so ``RewardSum``, ``VisualTokens`` and the like
still see the terminal transition.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.tensor_specs import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Compose, MultiAction, Transform, TransformedEnv

from edar_rl.errors import keys_present, missing_key_error
from edar_rl.normalization import NormalizationStats
from edar_rl.compilation import (
    INFERENCE_OPTIONS,
    SMALL_GEMM_OPTIONS,
    AheadOfTimeModule,
    CompiledFunction,
    CompileMode,
    check_compile,
    compiled_cache,
)
from edar_rl.devices import DeviceLike, resolve_device
from edar_rl.precision import Precision, autocast, check_precision
from edar_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    EXECUTED_CHUNK_KEY,
    EXECUTED_STEPS_KEY,
    LATENT_KEY,
    VISUAL_TOKENS_KEY,
)

__all__ = ["LatentActionTransform", "RawChunkTransform", "resolve_action_unnormalizer"]

logger = logging.getLogger(__name__)

Unnormalizer = Callable[[torch.Tensor], torch.Tensor]
NormalizationLike = NormalizationStats | Mapping[str, Any] | Callable[[torch.Tensor], torch.Tensor] | Literal["identity"]

#: Where :class:`LatentActionTransform` looks for the action statistics in ``edar.metadata``.
METADATA_NORMALIZATION_KEYS = ("normalization", "action_normalization")


def _identity(x: torch.Tensor) -> torch.Tensor:
    # module-level (not a lambda) so the transform pickles into ParallelEnv workers under spawn
    return x


def resolve_action_unnormalizer(normalization: NormalizationLike | None, metadata: Mapping[str, Any] | None = None) -> Unnormalizer:
    """Turns the accepted forms of action statistics into ``normalised chunk -> raw chunk``.

    Args:
        normalization: a :class:`~edar_rl.normalization.NormalizationStats`, its
            :meth:`~edar_rl.normalization.NormalizationStats.to_dict` form, a callable,
            ``"identity"`` (the policy already emits raw actions), or ``None`` to read
            ``metadata["normalization"]`` (the dict an EDAR checkpoint stores).
        metadata: checkpoint metadata searched when ``normalization`` is ``None``.

    Raises:
        ValueError: if ``normalization`` is ``None`` and the metadata holds no statistics.
    """
    if normalization is None:
        metadata = metadata or {}
        for key in METADATA_NORMALIZATION_KEYS:
            if key in metadata:
                normalization = metadata[key]
                break
        else:
            raise ValueError(
                "No action normalisation statistics: the EDAR checkpoint's metadata has none of "
                f"{list(METADATA_NORMALIZATION_KEYS)} (keys present: {keys_present(metadata)}). Pass "
                "normalization=NormalizationStats (from the training dataset's meta.json), or "
                "normalization='identity' if the decoder outputs raw actions."
            )
    if isinstance(normalization, str):
        if normalization != "identity":
            raise ValueError(f"normalization must be statistics, a callable or 'identity', got {normalization!r}.")
        return _identity
    if isinstance(normalization, Mapping):
        normalization = NormalizationStats.from_dict(normalization)
    if isinstance(normalization, NormalizationStats):
        return normalization.unnormalize_action
    if callable(normalization):
        return normalization
    raise TypeError(
        f"normalization must be NormalizationStats, its dict, a callable or 'identity'; got {type(normalization).__name__}."
    )


class _ChunkExecutor(MultiAction):
    """``MultiAction`` that also records the executed chunk and how many of its steps ran.

    The chunk arrives (raw, ``[*B, n_exec, A]``) at ``chunk_key``; it is clipped to the
    base env's bounds, executed by ``MultiAction``, and the executed chunk and step count
    are written on the root of the working tensordict, from where ``_step`` (or, when a
    ``done`` made TorchRL skip the final step, ``_skip_tensordict``) copies them into
    ``"next"``.
    """

    def __init__(
        self,
        *,
        n_exec: int,
        action_key: NestedKey,
        chunk_key: NestedKey,
        executed_steps_key: NestedKey,
        reward_aggregation: Literal["sum", "mean", "last"],
        clip_actions: bool,
        render_inner_steps: bool,
    ) -> None:
        super().__init__(action_key=action_key, chunk_key=chunk_key, reward_aggregation=reward_aggregation)
        self.n_exec = n_exec
        self.action_key = unravel_key(action_key)
        self.chunk_key = unravel_key(chunk_key)
        self.executed_steps_key = unravel_key(executed_steps_key)
        self.clip_actions = clip_actions
        self.render_inner_steps = render_inner_steps
        self._bounds: tuple[torch.Tensor, torch.Tensor] | None = None
        self._action_dim: int | None = None
        # plain attributes (not module state), set through __dict__ in the hot path
        self.__dict__["_active_log"] = []
        self.__dict__["_render_env"] = None
        self.__dict__["_render_switch"] = None
        self.__dict__["_parent_keys"] = set()
        self.__dict__["_reward_keys"] = []

    # -- rendering switch -----------------------------------------------------------
    def _switchable_env(self) -> Any:
        if self.render_inner_steps:
            return None
        base = self.parent.base_env
        # Looked up on the type: batched envs proxy any attribute to their workers.
        if callable(getattr(type(base), "set_render_images", None)) and getattr(base, "render", False) is True:
            return base
        return None

    def _write_chunk_action(self, td, index, global_idx, active, *, actions):
        # Called once per chunk step with the mask of envs that will really step: logged
        # here (a list append, no tensor op in the inner loop) and summed once per chunk
        # into the precise count of executed actions, including the last one.
        self._active_log.append((global_idx, active))
        if self._render_env is not None:
            self._render_env.set_render_images(index == len(actions) - 1)
        action = actions[index]
        if global_idx is not None:
            action = action[global_idx]
        # In place, where MultiAction copies the tensordict (``td.replace``): every td reaching here
        # is this executor's own (the first is the chunk-less copy _inv_call makes, the others come
        # from step_mdp or indexing), so nobody else sees the write.
        td.set(self.action_key, action)
        return td

    def _accumulate_rewards(self, next_td, active, global_idx):
        # MultiAction's generic version selects a reward tensordict and iterates over it for every
        # inner step; for the summed reward of envs stepped all together (the usual case) the same
        # sum is two tensor ops per reward key.
        if self.reward_aggregation != "sum" or global_idx is not None or not self._reward_keys:
            return super()._accumulate_rewards(next_td, active, global_idx)
        total = self._reward_total
        for key in self._reward_keys:
            reward = next_td.get(key)
            live = active.reshape(*active.shape, *([1] * (reward.ndim - active.ndim)))
            step = torch.where(live, reward, 0)
            if total is None:
                total = self._reward_total = next_td.select(*self._reward_keys).new_zeros(self._reward_batch_size)
            total.set(key, total.get(key) + step)

    def _env_action_info(self) -> None:
        # Bounds and width of the base env's one-step action, read once from the parent.
        if self._action_dim is not None:
            return
        actions = self.parent.full_action_spec
        if self.action_key not in actions.keys(True, True):
            raise KeyError(
                f"{type(self).__name__}: the base env has no action {self.action_key!r}; its actions are "
                f"{list(actions.keys(True, True))}. Pass action_key=."
            )
        leaf = actions[self.action_key]
        self.__dict__["_render_switch"] = self._switchable_env()
        parent = self.parent
        specs = (parent.full_observation_spec, parent.full_state_spec, actions, parent.full_reward_spec,
                 parent.full_done_spec)
        self.__dict__["_parent_keys"] = {k for spec in specs for k in spec.keys(True, True)} | {"_step"}
        self.__dict__["_reward_keys"] = list(parent.reward_keys)
        self._action_dim = int(leaf.shape[-1])
        if isinstance(leaf, Bounded):
            self._bounds = (leaf.space.low.unsqueeze(-2).clone(), leaf.space.high.unsqueeze(-2).clone())  # (*B, 1, A)

    @staticmethod
    def _executed_count(log: list, tensordict: TensorDictBase) -> torch.Tensor:
        shape = tensordict.shape
        if all(idx is None for idx, _ in log):
            return torch.stack([a.reshape(shape) for _, a in log]).sum(0, dtype=torch.long)
        count = torch.zeros(shape, dtype=torch.long, device=tensordict.device)
        for idx, active in log:
            if idx is None:
                count = count + active.reshape(shape).long()
            else:
                count[idx] += active.reshape(active.shape[: idx.ndim]).long()
        return count

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is None:
            # No env (replay buffer, plain TensorDict): the decoded chunk is the result.
            return tensordict
        self._env_action_info()
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise missing_key_error(f"{type(self).__name__}: no chunk at {self.chunk_key!r}", tensordict)
        if chunk.shape[-2] != self.n_exec:
            raise ValueError(f"expected {self.n_exec} actions to execute, got a chunk of shape {tuple(chunk.shape)}.")
        if self.clip_actions and self._bounds is not None:
            low, high = self._bounds
            chunk = torch.maximum(torch.minimum(chunk, high.to(chunk.device)), low.to(chunk.device))
            tensordict.set(self.chunk_key, chunk)
        log = self.__dict__["_active_log"] = []
        self.__dict__["_render_env"] = self._render_switch
        # Entries the base env and the transforms before this one never read (the latent, the
        # outer observations such as visual tokens, the chunk itself once split into actions)
        # would be cloned by every inner step: set them aside and put them back once per chunk.
        parent_keys = self.__dict__["_parent_keys"]
        extra = [k for k in tensordict.keys(True, True) if k not in parent_keys]
        aside = tensordict.select(*extra)
        actions = chunk.unbind(-2)  # what MultiAction._inv_call builds, without its tensordict round trip
        try:
            td_out = self._execute_steps(
                tensordict.exclude(*extra), self.n_exec, functools.partial(self._write_chunk_action, actions=actions)
            )
        finally:
            if self._render_env is not None:
                self._render_env.set_render_images(True)
        count = self._executed_count(log, tensordict).unsqueeze(-1)
        if self._render_env is not None and bool((count < self.n_exec).all()):
            # A done stopped the chunk before its last (rendered) step: render the terminal frame now.
            base = self._render_env
            td_out.set(base.image_key, base.render_views().to(td_out.device))
        self.__dict__["_render_env"] = None
        td_out.update(aside)  # the executed (clipped) chunk is among the entries set aside
        td_out.set(self.executed_steps_key, count)
        step_mask = td_out.get("_step", None)
        if step_mask is not None and not step_mask.any():
            self._run_transforms_after(td_out)
        return td_out

    def _run_transforms_after(self, td_out: TensorDictBase) -> None:
        # Every env stopped before the chunk's last step: TorchRL then builds "next" from the
        # root of td_out (``_skip_tensordict``) and skips the ``_step`` of the whole chain, so
        # the transforms after this one (RewardSum, VisualTokens, ...) would not see the
        # terminal transition. Run them here on the "next" TorchRL will build, and write their
        # outputs on the root, from where ``_skip_tensordict`` copies them.
        node: Transform = self
        after: list[Transform] = []
        env = None
        while True:
            ref = node.__dict__.get("_container")
            holder = ref() if ref is not None else None
            if isinstance(holder, Compose):
                siblings = list(holder.transforms)
                index = next(i for i, t in enumerate(siblings) if t is node)
                after += siblings[index + 1 :]
                node = holder
            else:
                env = holder
                break
        if env is None or not after:
            return
        nxt = env._skip_tensordict(td_out)
        for t in after:
            nxt = t._step(td_out, nxt)
        td_out.update(nxt)

    def _step(self, tensordict: TensorDictBase | None, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict = super()._step(tensordict, next_tensordict)
        if tensordict is not None:
            next_tensordict.set(self.chunk_key, tensordict.get(self.chunk_key))
            next_tensordict.set(self.executed_steps_key, tensordict.get(self.executed_steps_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._env_action_info()
        shape = tensordict_reset.shape
        device = tensordict_reset.device
        tensordict_reset.set(self.chunk_key, torch.zeros(*shape, self.n_exec, self._action_dim, device=device))
        tensordict_reset.set(self.executed_steps_key, torch.zeros(*shape, 1, dtype=torch.long, device=device))
        return tensordict_reset

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        output_spec = super().transform_output_spec(output_spec)
        obs = output_spec["full_observation_spec"]
        self._env_action_info()
        shape = obs.shape
        obs[self.chunk_key] = Unbounded(shape=(*shape, self.n_exec, self._action_dim), device=obs.device)
        obs[self.executed_steps_key] = Bounded(
            low=0, high=self.n_exec, shape=(*shape, 1), dtype=torch.long, device=obs.device
        )
        output_spec["full_observation_spec"] = obs
        return output_spec


class _ChunkHead(Transform):
    """Inverse: policy output -> raw chunk of ``n_exec`` actions at ``chunk_key`` (subclasses decode)."""

    def __init__(self, *, input_key: NestedKey, chunk_key: NestedKey, n_exec: int, unnormalize: Unnormalizer) -> None:
        # Torchrl's inverse convention: out_keys_inv is read (policy side), in_keys_inv written (env side).
        super().__init__(in_keys_inv=[chunk_key], out_keys_inv=[input_key])
        self.input_key = unravel_key(input_key)
        self.chunk_key = unravel_key(chunk_key)
        self.n_exec = n_exec
        self.unnormalize = unnormalize

    # subclasses
    def policy_spec_shape(self) -> tuple[int, ...]:
        raise NotImplementedError

    def normalized_chunk(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """``(*B, ...)`` policy output -> ``(*B, >= n_exec, A)`` normalised chunk (at least the executed steps)."""
        raise NotImplementedError

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = tensordict.get(self.input_key, None)
        if value is None:
            if self.parent is None:
                # Replay-buffer extend with data that carries no policy output: pass through.
                return tensordict
            owner = type(self.container).__name__ if self.container is not None else type(self).__name__
            raise missing_key_error(f"{owner}: the policy must write {self.input_key!r} before env.step", tensordict)
        chunk = self.raw_chunk(value, tensordict)  # (*B, >= n_exec, A)
        if chunk.shape[-2] != self.n_exec:
            chunk = chunk[..., : self.n_exec, :]
        tensordict.set(self.chunk_key, chunk.to(value.device))
        return tensordict

    def raw_chunk(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """``(*B, ...)`` policy output -> ``(*B, >= n_exec, A)`` raw chunk; refuses non-finite outputs."""
        self.check_finite(bool(torch.isfinite(value).all()))
        return self.unnormalize(self.normalized_chunk(value, tensordict))

    def check_finite(self, finite: bool) -> None:
        if not finite:
            raise ValueError(
                f"non-finite values (NaN/inf) at {self.input_key!r}: refusing to decode and execute them. "
                "Check the policy (diverged training, un-normalised inputs)."
            )

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        actions = input_spec["full_action_spec"]
        chunk_spec = actions[self.chunk_key]
        del actions[self.chunk_key]
        actions[self.input_key] = Unbounded(
            shape=(*actions.shape, *self.policy_spec_shape()), dtype=torch.float32, device=chunk_spec.device
        )
        input_spec["full_action_spec"] = actions
        return input_spec


def _decode_actions(edar: torch.nn.Module, z: torch.Tensor, context: torch.Tensor | None, n_exec: int) -> torch.Tensor:
    # only the executed actions: under the Appendix-A mask that skips the later queries (EDAR.decode_actions)
    return edar.decode_actions(z, context, num_actions=n_exec)


_COMPILED: dict[str, CompiledFunction] = {}


def _compiled_decode() -> CompiledFunction:
    # One compiled function for every decoder (Dynamo guards on the module and the shapes), kept off
    # the transform so that its clones stay plain objects. Also the fallback of the ahead-of-time path.
    if "decode" not in _COMPILED:
        # freezing: the decoder is frozen (eval, no grad), so Inductor may fold its weights into the
        # graph and pre-pack them for oneDNN/MKL (3-5x faster small linears than eager addmm on CPU).
        _COMPILED["decode"] = CompiledFunction(_decode_actions, options={"freezing": True, **INFERENCE_OPTIONS})
    return _COMPILED["decode"]


class _ExecutedChunk(torch.nn.Module):
    """The decode a chunk executor needs as one module: ``Z (+ X_t) ->`` the ``(B, n_exec, A)`` fp32 chunk, raw
    when ``affine`` (the action statistics' ``(center, scale)``) is given, and whether ``Z`` is all finite.

    One module, so that ``compile="aot"`` runs the whole head as one runner call: on one core each eager
    op between runner calls (the finite check, the un-normalisation) cost 25-50 us, several times its
    cost alone (the head 415 -> ~300 us per chunk before the small-GEMM kernels, ad hoc; now 0.33 ms
    against 0.94 ms eager: ``benchmarks/bench_micro.py -k transform_head``).
    """

    def __init__(self, edar: torch.nn.Module, n_exec: int, precision: Precision,
                 affine: tuple[torch.Tensor, torch.Tensor] | None, decode: Callable[..., torch.Tensor]) -> None:
        super().__init__()
        self.edar = edar
        self.n_exec = n_exec
        self.precision = precision
        self.decode = decode
        center, scale = (None, None) if affine is None else affine
        self.register_buffer("center", center, persistent=False)
        self.register_buffer("scale", scale, persistent=False)

    def forward(self, z: torch.Tensor, *context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        finite = torch.isfinite(z).all()
        with autocast(self.precision, device=z.device):
            actions = self.decode(self.edar, z, context[0] if context else None, self.n_exec)
        actions = actions.float()
        if self.center is not None:
            actions = actions * self.scale + self.center
        return actions, finite


def _affine_of(unnormalize: Unnormalizer) -> tuple[torch.Tensor, torch.Tensor] | None:
    # The (center, scale) of an un-normalisation by dataset statistics, which the AOT runner can apply
    # itself; None for anything else (identity, a user's callable: applied after the runner).
    stats = getattr(unnormalize, "__self__", None)
    if isinstance(stats, NormalizationStats) and unnormalize.__func__ is NormalizationStats.unnormalize_action:
        center, scale = stats.affine("action")
        return center.float(), scale.float()
    return None


def _affine_key(affine: tuple[torch.Tensor, torch.Tensor] | None) -> tuple[float, ...] | None:
    # the statistics by value: transforms on one EDAR with other statistics get their own runner
    return None if affine is None else tuple(torch.cat(affine).tolist())


def _ahead_of_time_decode(edar: torch.nn.Module, z: torch.Tensor, context: torch.Tensor | None, n_exec: int,
                          precision: Precision, affine: tuple[torch.Tensor, torch.Tensor] | None,
                          affine_key: tuple[float, ...] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``compile="aot"``: AOTInductor, one runner per input signature; ``torch.compile`` (then eager) where that fails.

    Returns what :class:`_ExecutedChunk` returns. Called outside inference mode: the runner keeps no autograd
    state, and its outputs stay normal tensors (no copy out of inference mode). ``affine_key`` is
    ``_affine_key(affine)``, which a caller in a loop computes once.
    """
    cache = compiled_cache(edar)  # shared by every transform on this EDAR (SerialEnv workers, clones)
    if affine is not None and affine_key is None:
        affine_key = _affine_key(affine)
    key = ("decode", n_exec, precision, affine_key)
    decode = cache.get(key)
    if decode is None:
        compiled = _compiled_decode()
        affine = None if affine is None else (affine[0].to(z.device), affine[1].to(z.device))
        fallback = _ExecutedChunk(edar, n_exec, precision, affine, decode=compiled)

        def run_fallback(z: torch.Tensor, *context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            with torch.no_grad():
                return fallback(z, *context)

        decode = cache[key] = AheadOfTimeModule(
            _ExecutedChunk(edar, n_exec, precision, affine, decode=_decode_actions), fallback=run_fallback,
            name="the EDAR decode of LatentActionTransform(compile='aot')", options=SMALL_GEMM_OPTIONS)
    return decode(z) if context is None else decode(z, context)


class _LatentDecodeHead(_ChunkHead):
    def __init__(self, edar: torch.nn.Module, *, context_key: NestedKey, precision: Precision, compile: CompileMode,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.edar = edar
        self.context_key = unravel_key(context_key)
        self.precision = precision
        self.compile = compile

    def policy_spec_shape(self) -> tuple[int, ...]:
        cfg = self.edar.config
        return (cfg.num_latent_tokens, cfg.latent_dim)

    def _context(self, tensordict: TensorDictBase, n: int, device: torch.device) -> torch.Tensor | None:
        ctx = tensordict.get(self.context_key, None)
        if ctx is None:
            raise missing_key_error(
                f"LatentActionTransform: this EDAR's decoder reads the current visual tokens at "
                f"{self.context_key!r} (main-text mask), but they are missing", tensordict,
                hint="Append VisualTokens after LatentActionTransform, or pass context_key=.",
            )
        return ctx.reshape(n, *ctx.shape[-2:]).to(device)

    def _decoder_inputs(self, value: torch.Tensor, tensordict: TensorDictBase
                        ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Size]:
        # (n, K, d) latents and (n, N, D) context (or None) on the decoder's device, and the batch shape
        edar = self.edar
        shape = self.policy_spec_shape()
        if tuple(value.shape[-2:]) != shape:
            raise ValueError(f"latents at {self.input_key!r} must end with {shape}, got {tuple(value.shape)}.")
        lead = value.shape[:-2]
        n = lead.numel()
        device = edar.decoder.latent_in.weight.device
        z = value.reshape(n, *shape).to(device)
        context = self._context(tensordict, n, device) if edar.decode_actions_needs_context else None
        return z, context, lead

    def raw_chunk(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        if self.compile != "aot":
            return super().raw_chunk(value, tensordict)
        # the finite check, decode and un-normalisation in one runner call (see _ExecutedChunk)
        z, context, lead = self._decoder_inputs(value, tensordict)
        if "_affine" not in self.__dict__:  # plain attributes, read once (the statistics do not change)
            affine = self.__dict__["_affine"] = _affine_of(self.unnormalize)
            self.__dict__["_affine_key"] = _affine_key(affine)
        affine = self.__dict__["_affine"]
        chunk, finite = _ahead_of_time_decode(self.edar, z, context, self.n_exec, self.precision, affine,
                                              self.__dict__["_affine_key"])
        self.check_finite(bool(finite))
        chunk = chunk.reshape(*lead, *chunk.shape[-2:])
        return chunk if affine is not None else self.unnormalize(chunk)

    def normalized_chunk(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        z, context, lead = self._decoder_inputs(value, tensordict)
        # inference_mode is ~40% faster than no_grad for this small decoder on CPU; the clone
        # turns the result back into a normal tensor (later in-place ops on it stay legal).
        with torch.inference_mode():
            decode = _compiled_decode() if self.compile else _decode_actions
            with autocast(self.precision, device=z.device):
                a_hat = decode(self.edar, z, context, self.n_exec)  # (n, n_exec, A), normalised
        # float() of a bf16 decode is already a copy; fp32 actions reach the env either way
        a_hat = a_hat.float() if a_hat.dtype != torch.float32 else a_hat.clone()
        return a_hat.reshape(*lead, *a_hat.shape[-2:])


class _RawChunkHead(_ChunkHead):
    def __init__(self, *, chunk_size: int, action_dim: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.chunk_size = chunk_size
        self.action_dim = action_dim

    def policy_spec_shape(self) -> tuple[int, ...]:
        return (self.chunk_size, self.action_dim)

    def normalized_chunk(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        if tuple(value.shape[-2:]) != self.policy_spec_shape():
            raise ValueError(
                f"chunks at {self.input_key!r} must end with {self.policy_spec_shape()}, got {tuple(value.shape)}."
            )
        return value


class _ChunkInterfaceTransform(Compose):
    """Shared machinery: ``Compose(executor, head)`` plus a clone that keeps the class."""

    def __init__(self, head: _ChunkHead, executor: _ChunkExecutor, init_kwargs: dict[str, Any]) -> None:
        super().__init__(executor, head)
        self._init_kwargs = init_kwargs

    @property
    def executor(self) -> _ChunkExecutor:
        return self.transforms[0]

    @property
    def head(self) -> _ChunkHead:
        return self.transforms[1]

    def clone(self) -> _ChunkInterfaceTransform:
        # Compose.clone returns a plain Compose, which would lose this class's forward.
        return type(self)(**self._init_kwargs)

    def _rebuild_up_to(self, final_transform: Transform) -> tuple[Any, Any]:
        # The parent env of the executor. torchrl 0.15's Compose._rebuild_up_to appends the
        # inner transforms as a nested Compose, which Compose.append flattens: with no
        # transform before this one in the outer chain it then indexes an empty list. Append
        # them to the rebuilt env one by one instead (same parent, no nesting).
        ref = self.__dict__["_container"]
        container = ref() if ref is not None else None
        if isinstance(container, Compose):
            out, _ = container._rebuild_up_to(self)
            if out is None:
                return None, None
        elif isinstance(container, TransformedEnv):
            out = TransformedEnv(container.base_env, auto_unwrap=False)
        else:
            return None, None
        for t in self.transforms:
            if t is final_transform:
                break
            clone = t.clone()
            clone.reset_parent()
            out.append_transform(clone)
        return out, out.transform

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict


class LatentActionTransform(_ChunkInterfaceTransform):
    """Acts through a frozen EDAR decoder: the policy emits ``Z_t``, the env executes actions.

    See the module docstring for the step semantics, the recommended transform order and
    rendering. On a plain TensorDict or a replay-buffer sample (no env), ``forward`` goes the
    other way and **encodes** raw chunks into latents (the stage-2 targets), mirroring
    :class:`~torchrl.envs.transforms.ActionTokenizerTransform`: ``normalise -> edar.encode``;
    ``inv`` decodes (a sample without a latent passes through, so ``extend`` is safe).

    Args:
        edar: a trained :class:`~edar_rl.modules.EDAR` (any variant, incl. ``action_only``); it
            is frozen (``eval()``, no grad) and shared, not copied, by clones.

    Keyword Args:
        n_exec: actions executed per chunk (paper: 8 of 16).
        normalization: action statistics of EDAR's training data (see
            :func:`resolve_action_unnormalizer`); ``None`` reads ``edar.metadata["normalization"]``.
        latent_key: where the policy writes ``Z_t``.
        context_key: current visual tokens (read when the decoder needs them, and by ``forward``).
        chunk_key: raw chunk read by ``forward`` (the data path). Defaults to ``ACTION_CHUNK_KEY``.
        action_key: the base env's one-step action.
        executed_chunk_key, executed_steps_key: where the executed actions and their count go.
        reward_aggregation: ``"sum"`` (default), ``"mean"`` or ``"last"`` over executed steps.
        clip_actions: clip decoded actions to the base env's bounded action spec.
        render_inner_steps: render pixels on the inner steps of a chunk (default ``False``, see
            module docstring; only effective for a base env with ``set_render_images``).
        precision: ``"fp32"`` (default) or ``"bf16"``: the autocast the decoder (and
            :meth:`encode`) run under (:mod:`edar_rl.precision`); decoded actions are fp32 either way.
        compile: ``True`` decodes through ``torch.compile`` (:mod:`edar_rl.compilation`; eager where
            the compiler is unavailable): one graph per batch size, with the decoder's weights
            folded in (frozen by this transform: weights changed in place afterwards are not seen),
            paying after a few thousand chunks. ``"aot"`` decodes through a runner AOTInductor
            compiled ahead of time, one per batch size, shared by every transform on this EDAR and
            reading its live weights (:class:`~edar_rl.compilation.AheadOfTimeModule`;
            ``torch.compile``, then eager, where that is unavailable), which also checks and
            un-normalises the chunk: ~25 s to compile per batch size on a 2-core CPU, the fastest
            calls (long collection runs, deployment).
        device: moves ``edar`` there (:func:`~edar_rl.devices.resolve_device`: ``"auto"``, ``"cpu"``,
            ``"cuda"``, ``"cuda:N"``); ``None`` (default) decodes wherever ``edar`` is. The latents are
            copied to EDAR's device for the decode and the actions back to the env's device, so a GPU
            decoder serves a CPU simulator.

    Examples:
        >>> from edar_rl.modules import EDAR, EDARConfig
        >>> from edar_rl.normalization import NormalizationStats
        >>> cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16, context_dim=8, num_context_tokens=3)
        >>> edar = EDAR(cfg, metadata={"normalization": NormalizationStats.from_data(action=torch.randn(50, 4)).to_dict()})
        >>> t = LatentActionTransform(edar, n_exec=8)
        >>> from tensordict import TensorDict
        >>> td = t.inv(TensorDict({("edar", "latent"): torch.zeros(2, 4, 4)}, batch_size=[2]))
        >>> td["edar", "executed_chunk"].shape
        torch.Size([2, 8, 4])
        >>> # in an env: env = env.append_transform(LatentActionTransform(edar)); check_env_specs(env)
    """

    def __init__(
        self,
        edar: torch.nn.Module,
        *,
        n_exec: int = 8,
        normalization: NormalizationLike | None = None,
        latent_key: NestedKey = LATENT_KEY,
        context_key: NestedKey = VISUAL_TOKENS_KEY,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        executed_chunk_key: NestedKey = EXECUTED_CHUNK_KEY,
        executed_steps_key: NestedKey = EXECUTED_STEPS_KEY,
        reward_aggregation: Literal["sum", "mean", "last"] = "sum",
        clip_actions: bool = True,
        render_inner_steps: bool = False,
        precision: Precision = "fp32",
        compile: CompileMode = False,
        device: DeviceLike = None,
    ) -> None:
        init_kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        check_precision(precision)
        check_compile(compile)
        if device is not None:
            edar.to(resolve_device(device))
        cfg = edar.config
        if not 1 <= n_exec <= cfg.chunk_size:
            raise ValueError(f"n_exec must be in [1, chunk_size={cfg.chunk_size}], got {n_exec}.")
        edar.eval()
        edar.requires_grad_(False)
        unnormalize = resolve_action_unnormalizer(normalization, getattr(edar, "metadata", None))
        head = _LatentDecodeHead(
            edar,
            context_key=context_key,
            precision=precision,
            compile=check_compile(compile),
            input_key=latent_key,
            chunk_key=executed_chunk_key,
            n_exec=n_exec,
            unnormalize=unnormalize,
        )
        executor = _ChunkExecutor(
            n_exec=n_exec,
            action_key=action_key,
            chunk_key=executed_chunk_key,
            executed_steps_key=executed_steps_key,
            reward_aggregation=reward_aggregation,
            clip_actions=clip_actions,
            render_inner_steps=render_inner_steps,
        )
        super().__init__(head, executor, init_kwargs)
        self.edar = edar
        self.n_exec = n_exec
        self.latent_key = unravel_key(latent_key)
        self.context_key = unravel_key(context_key)
        self.chunk_key = unravel_key(chunk_key)
        self.precision: Precision = precision
        self._normalize = self._resolve_normalizer(normalization)

    def _resolve_normalizer(self, normalization: NormalizationLike | None) -> Unnormalizer | None:
        # The data path needs the forward map; only statistics provide one.
        if normalization is None:
            meta = getattr(self.edar, "metadata", {}) or {}
            normalization = next((meta[k] for k in METADATA_NORMALIZATION_KEYS if k in meta), None)
        if isinstance(normalization, Mapping):
            normalization = NormalizationStats.from_dict(normalization)
        if isinstance(normalization, NormalizationStats):
            return normalization.normalize_action
        if isinstance(normalization, str) and normalization == "identity":
            return _identity
        return None

    def encode(self, chunk: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """Raw chunks ``(*B, H, A)`` (+ context ``(*B, N, D)``) -> latents ``(*B, K, d)``."""
        if self._normalize is None:
            raise ValueError(
                "LatentActionTransform.forward needs the forward normalisation: pass normalization= as "
                "NormalizationStats (or its dict) or 'identity', not a bare callable."
            )
        lead = chunk.shape[:-2]
        n = lead.numel()
        device = next(self.edar.parameters()).device
        a = self._normalize(chunk.reshape(n, *chunk.shape[-2:]).to(device))
        ctx = None if context is None else context.reshape(n, *context.shape[-2:]).to(device)
        with torch.inference_mode(), autocast(self.precision, device=device):
            z = self.edar.encode(a, ctx)
        return z.float().clone().reshape(*lead, *z.shape[-2:]).to(chunk.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            if self.missing_tolerance:
                return tensordict
            raise missing_key_error(
                f"LatentActionTransform.forward encodes {self.chunk_key!r} into {self.latent_key!r}, but the "
                f"tensordict has no {self.chunk_key!r}", tensordict,
            )
        context = None
        if self.edar.config.encoder_context:
            context = tensordict.get(self.context_key, None)
            if context is None:
                raise missing_key_error(
                    f"LatentActionTransform.forward: this EDAR's encoder reads the visual tokens at {self.context_key!r}",
                    tensordict,
                )
        tensordict.set(self.latent_key, self.encode(chunk, context))
        return tensordict


class RawChunkTransform(_ChunkInterfaceTransform):
    """The raw-action baseline's execution path: the policy emits an ``[H, A]`` chunk.

    Identical to :class:`LatentActionTransform` past decoding: un-normalise, clip, execute
    the first ``n_exec`` actions through ``MultiAction``, record what ran.

    Args:
        chunk_size: ``H`` of the policy's chunks.
        action_dim: ``A``.

    Keyword Args:
        n_exec: actions executed per chunk.
        normalization: statistics the chunks are normalised with (see
            :func:`resolve_action_unnormalizer`); ``"identity"`` (default) for raw chunks.
        chunk_key: where the policy writes its chunk. Defaults to ``ACTION_CHUNK_KEY``.
        action_key, executed_chunk_key, executed_steps_key, reward_aggregation, clip_actions,
        render_inner_steps: as in :class:`LatentActionTransform`.

    Examples:
        >>> from tensordict import TensorDict
        >>> t = RawChunkTransform(16, 4, n_exec=8)
        >>> t.inv(TensorDict({("vla_action", "chunk"): torch.zeros(16, 4)}))["edar", "executed_chunk"].shape
        torch.Size([8, 4])
    """

    def __init__(
        self,
        chunk_size: int,
        action_dim: int,
        *,
        n_exec: int = 8,
        normalization: NormalizationLike = "identity",
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        executed_chunk_key: NestedKey = EXECUTED_CHUNK_KEY,
        executed_steps_key: NestedKey = EXECUTED_STEPS_KEY,
        reward_aggregation: Literal["sum", "mean", "last"] = "sum",
        clip_actions: bool = True,
        render_inner_steps: bool = False,
    ) -> None:
        init_kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        if not 1 <= n_exec <= chunk_size:
            raise ValueError(f"n_exec must be in [1, chunk_size={chunk_size}], got {n_exec}.")
        if unravel_key(chunk_key) == unravel_key(executed_chunk_key):
            raise ValueError("chunk_key and executed_chunk_key must differ.")
        head = _RawChunkHead(
            chunk_size=chunk_size,
            action_dim=action_dim,
            input_key=chunk_key,
            chunk_key=executed_chunk_key,
            n_exec=n_exec,
            unnormalize=resolve_action_unnormalizer(normalization),
        )
        executor = _ChunkExecutor(
            n_exec=n_exec,
            action_key=action_key,
            chunk_key=executed_chunk_key,
            executed_steps_key=executed_steps_key,
            reward_aggregation=reward_aggregation,
            clip_actions=clip_actions,
            render_inner_steps=render_inner_steps,
        )
        super().__init__(head, executor, init_kwargs)
        self.n_exec = n_exec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Data path: nothing to encode, raw chunks are the policy's targets as they are.
        return tensordict
