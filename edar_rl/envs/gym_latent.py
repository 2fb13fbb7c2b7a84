"""A gymnasium view of a TorchRL env that acts through EDAR's latent space (stable-baselines3 interop).

:class:`LatentGymEnv` exposes the latent action interface of
:class:`~edar_rl.envs.transforms.LatentActionTransform` to off-the-shelf RL
libraries (stable-baselines3, cleanrl, ...):

* **action**: a flat ``Box(-1, 1, (K * d_latent,))``. Step ``a`` is reshaped to
  ``[K, d_latent]`` and mapped to the latent ``Z = loc + latent_bound * scale * a``,
  i.e. the box covers ``loc ± latent_bound`` standard deviations of the latent
  distribution (default ``latent_bound=3``: ±3 std of the dataset's latents, which
  holds >99% of a Gaussian's mass per dimension; RL never needs latents far off the
  manifold the decoder was trained on). ``loc`` / ``scale`` are the policy's target
  statistics when built :meth:`~LatentGymEnv.from_agent` (fitted on the encoded
  training chunks by ``train-policy``), or passed explicitly (see
  :func:`latent_statistics`). A ``[-1, 1]`` box is what SB3 recommends and what
  SAC's tanh squashing produces.
* **decoding and execution** stay in the TorchRL env: the latent is written at
  ``latent_key`` and the env's ``LatentActionTransform`` decodes it with the frozen
  EDAR, un-normalises, clips and executes the first ``n_exec`` actions through
  ``MultiAction``. Nothing is re-implemented here.
* **observation**: a flat float32 ``Box`` concatenating the chosen low-dim entries
  (default: the normalised proprio state and privileged sim state an
  :class:`~edar_rl.agent.Agent` env produces; raw ``STATE_KEY`` /
  ``SIM_STATE_KEY`` for :meth:`~LatentGymEnv.from_edar`). Token entries
  ``[N, D]`` listed in ``pool_keys`` (e.g. ``VISUAL_TOKENS_KEY``) are mean-pooled
  over the tokens first.
* **reward** is the chunk's aggregated reward (summed over the executed steps by
  default), ``terminated`` / ``truncated`` come from the TorchRL env, ``info``
  holds ``success``, ``executed_chunk`` (``[n_exec, A]`` raw actions) and
  ``executed_steps``.

One gym step is one executed chunk, so an SB3 ``total_timesteps`` counts chunks.

Examples:
    >>> env = LatentGymEnv.from_agent(Agent.from_pretrained("runs/policy/agent"),  # doctest: +SKIP
    ...                               MetaWorldEnv("reach-v3", render=False, camera_names=None))
    >>> from stable_baselines3 import SAC  # doctest: +SKIP
    >>> SAC("MlpPolicy", env).learn(10_000)  # doctest: +SKIP
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import EnvBase, Transform, TransformedEnv

from edar_rl.errors import missing_key_error
from edar_rl.keys import (
    EXECUTED_CHUNK_KEY,
    EXECUTED_STEPS_KEY,
    REWARD_KEY,
    SIM_STATE_KEY,
    SIM_STATE_NORM_KEY,
    STATE_KEY,
    STATE_NORM_KEY,
    SUCCESS_KEY,
    TERMINATED_KEY,
    TRUNCATED_KEY,
)

try:
    import gymnasium as gym
except ImportError as err:  # pragma: no cover - gymnasium is a core dependency
    raise ImportError("edar_rl.envs.gym_latent needs gymnasium: pip install gymnasium") from err

__all__ = ["LatentGymEnv", "latent_statistics", "DEFAULT_LATENT_BOUND"]

logger = logging.getLogger(__name__)

#: Half-width of the action box in latent standard deviations.
DEFAULT_LATENT_BOUND = 3.0


def _find_latent_transform(env: EnvBase):
    from edar_rl.envs.transforms import LatentActionTransform

    if not isinstance(env, TransformedEnv):
        return None
    stack: list[Transform] = [env.transform]
    while stack:
        t = stack.pop()
        if isinstance(t, LatentActionTransform):
            return t
        stack.extend(getattr(t, "transforms", []) or [])
    return _find_latent_transform(env.base_env)


@torch.no_grad()
def latent_statistics(
    edar: torch.nn.Module, chunks: torch.Tensor, context: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension mean and std of EDAR's latents of ``chunks`` (what the action box is scaled by).

    Args:
        edar: the frozen :class:`~edar_rl.modules.EDAR`.
        chunks: **normalised** action chunks ``[M, H, A]`` (e.g. a ``ChunkDataset`` sample).
        context: their context tokens ``[M, N, D]`` when the encoder reads context.

    Returns:
        ``(loc, scale)``, each ``[K, d_latent]`` (statistics over samples and tokens, broadcast
        per token, as :meth:`~edar_rl.policies.LatentFlowPolicy.fit_target_statistics` does).
    """
    ctx = context if edar.config.encoder_context else None
    z = edar.encode(chunks, ctx).float()  # (M, K, d)
    loc = z.mean((0, 1), keepdim=True)[0].expand(z.shape[-2:])
    scale = z.std((0, 1), keepdim=True, correction=0)[0].clamp_min(1e-6).expand(z.shape[-2:])
    return loc.clone(), scale.clone()


class LatentGymEnv(gym.Env):
    """``gymnasium.Env`` over a TorchRL env with a :class:`~edar_rl.envs.transforms.LatentActionTransform`.

    Args:
        env: an unbatched TorchRL env whose transforms include a ``LatentActionTransform``
            (build one with :meth:`from_agent` or :meth:`from_edar`).

    Keyword Args:
        obs_keys: low-dim observation entries concatenated (flattened) into the observation.
        pool_keys: entries of ``obs_keys`` shaped ``[N, D]`` that are mean-pooled over ``N`` first.
        latent_loc, latent_scale: latent statistics ``[K, d]`` (or broadcastable); default 0 / 1.
        latent_bound: half-width of the box in units of ``latent_scale`` (default 3).
        render_mode: only ``None`` (render pixels through the TorchRL env's cameras instead).

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from edar_rl.envs.libs.metaworld import MetaWorldEnv
        >>> from edar_rl.envs.transforms import LatentActionTransform
        >>> from edar_rl.modules import EDAR, EDARConfig
        >>> cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16, context_dim=8, num_context_tokens=3)
        >>> edar = EDAR(cfg)
        >>> base = MetaWorldEnv("reach-v3", render=False, camera_names=None)  # doctest: +SKIP
        >>> env = LatentGymEnv.from_edar(edar, base, normalization="identity")  # doctest: +SKIP
        >>> env.action_space.shape  # doctest: +SKIP
        (16,)
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        env: EnvBase,
        *,
        obs_keys: Sequence[NestedKey] = (STATE_NORM_KEY, SIM_STATE_NORM_KEY),
        pool_keys: Sequence[NestedKey] = (),
        latent_loc: torch.Tensor | float | None = None,
        latent_scale: torch.Tensor | float | None = None,
        latent_bound: float = DEFAULT_LATENT_BOUND,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None:
            raise ValueError(
                f"LatentGymEnv has no render modes (got render_mode={render_mode!r}); render through the "
                "TorchRL env's cameras (MetaWorldEnv(camera_names=...)) and read IMAGE_KEY instead."
            )
        if env.batch_size.numel() != 1 or len(env.batch_size) > 0:
            raise ValueError(
                f"LatentGymEnv wraps one unbatched env, got batch_size={tuple(env.batch_size)}; vectorise with "
                "stable-baselines3's DummyVecEnv/SubprocVecEnv over several LatentGymEnv instead."
            )
        transform = _find_latent_transform(env)
        if transform is None:
            raise ValueError(
                "LatentGymEnv needs a TorchRL env with a LatentActionTransform appended (the latent is decoded "
                "there); use LatentGymEnv.from_edar(edar, base_env) or LatentGymEnv.from_agent(agent, base_env)."
            )
        if not latent_bound > 0:
            raise ValueError(f"latent_bound must be positive, got {latent_bound}.")
        self.env = env
        self.render_mode = None
        self.latent_key = transform.latent_key
        cfg = transform.edar.config
        self.latent_shape = (int(cfg.num_latent_tokens), int(cfg.latent_dim))
        self.n_exec = int(transform.n_exec)
        self.latent_bound = float(latent_bound)
        loc = torch.zeros(()) if latent_loc is None else torch.as_tensor(latent_loc, dtype=torch.float32)
        scale = torch.ones(()) if latent_scale is None else torch.as_tensor(latent_scale, dtype=torch.float32)
        self.latent_loc = torch.broadcast_to(loc, self.latent_shape).clone()
        self.latent_scale = torch.broadcast_to(scale, self.latent_shape).clone()
        if not bool((self.latent_scale > 0).all()):
            raise ValueError("latent_scale must be positive everywhere.")

        self.obs_keys = [unravel_key(k) for k in obs_keys]
        self.pool_keys = {unravel_key(k) for k in pool_keys}
        if not self.obs_keys:
            raise ValueError("obs_keys is empty: name at least one observation entry (e.g. STATE_KEY).")
        unknown = self.pool_keys - set(self.obs_keys)
        if unknown:
            raise ValueError(f"pool_keys {sorted(map(str, unknown))} are not in obs_keys {self.obs_keys}.")
        obs_spec = env.full_observation_spec
        present = list(obs_spec.keys(True, True))
        sizes = []
        for key in self.obs_keys:
            if key not in present:
                raise missing_key_error(
                    f"LatentGymEnv: observation {key!r} is not produced by the env", present, noun="Observations",
                    hint="Pass obs_keys= (e.g. (STATE_KEY, SIM_STATE_KEY) for a raw env).",
                )
            shape = tuple(obs_spec[key].shape)
            if key in self.pool_keys:
                if len(shape) < 2:
                    raise ValueError(f"pool_keys entry {key!r} must be [N, D] tokens, its spec has shape {shape}.")
                shape = shape[:-2] + shape[-1:]
            sizes.append(int(np.prod(shape)) if shape else 1)
        obs_dim = int(sum(sizes))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(int(np.prod(self.latent_shape)),), dtype=np.float32)
        self._td: TensorDictBase | None = None
        self._done = True

    # -- construction --------------------------------------------------------------------
    @classmethod
    def from_agent(cls, agent, base_env: EnvBase, **kwargs: Any) -> LatentGymEnv:
        """``agent.wrap_env(base_env)`` as a gym env, the box scaled by the policy's latent statistics.

        Args:
            agent: a latent-interface :class:`~edar_rl.agent.Agent` (its EDAR decodes; its
                policy's ``target_loc`` / ``target_scale`` are the latent statistics).
            base_env: e.g. ``MetaWorldEnv("reach-v3", render=False, camera_names=None)``.
            **kwargs: forwarded to :class:`LatentGymEnv` (``obs_keys``, ``latent_bound``, ...).
        """
        if agent.edar is None:
            raise ValueError("LatentGymEnv.from_agent needs a latent agent; this one is raw_chunk (no EDAR).")
        policy = agent.policy
        kwargs.setdefault("latent_loc", policy.target_loc.detach().cpu().reshape(-1, policy.target_loc.shape[-1]))
        kwargs.setdefault("latent_scale", policy.target_scale.detach().cpu().reshape(-1, policy.target_scale.shape[-1]))
        return cls(agent.wrap_env(base_env), **kwargs)

    @classmethod
    def from_edar(
        cls,
        edar: torch.nn.Module,
        base_env: EnvBase,
        *,
        n_exec: int = 8,
        normalization: Any = None,
        transforms: Sequence[Transform] = (),
        obs_keys: Sequence[NestedKey] = (STATE_KEY, SIM_STATE_KEY),
        **kwargs: Any,
    ) -> LatentGymEnv:
        """``base_env`` + ``LatentActionTransform(edar)`` (+ ``transforms`` after it) as a gym env.

        Args:
            edar: a (frozen) EDAR; ``normalization=None`` reads its checkpoint's statistics.
            base_env: the TorchRL env executing the decoded actions.
            n_exec: actions executed per chunk.
            normalization: action statistics, see :class:`~edar_rl.envs.transforms.LatentActionTransform`.
            transforms: observation transforms appended after the action transform (run once per chunk),
                e.g. ``VisualTokens`` for a decoder that reads the current context.
            obs_keys: observation entries (raw state and sim state by default).
            **kwargs: forwarded to :class:`LatentGymEnv` (``latent_loc``, ``latent_scale``, ...).
        """
        from edar_rl.envs.transforms import LatentActionTransform

        env = TransformedEnv(base_env, LatentActionTransform(edar, n_exec=n_exec, normalization=normalization))
        for t in transforms:
            env.append_transform(t)
        return cls(env, obs_keys=obs_keys, **kwargs)

    # -- conversions ---------------------------------------------------------------------
    def action_to_latent(self, action: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Flat box action ``[K * d]`` in ``[-1, 1]`` -> latent ``[K, d]`` (clipped to the box first)."""
        a = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(self.latent_shape).clamp(-1.0, 1.0)
        return self.latent_loc + self.latent_bound * self.latent_scale * a

    def latent_to_action(self, latent: torch.Tensor) -> np.ndarray:
        """Inverse of :meth:`action_to_latent` (unclipped), e.g. to start RL from a flow policy's latents."""
        a = (latent.reshape(self.latent_shape).float() - self.latent_loc) / (self.latent_bound * self.latent_scale)
        return a.reshape(-1).numpy().astype(np.float32)

    def _observation(self, td: TensorDictBase) -> np.ndarray:
        parts = []
        for key in self.obs_keys:
            value = td.get(key, None)
            if value is None:
                raise missing_key_error(f"LatentGymEnv: the env returned no {key!r}", td)
            value = value.float()
            if key in self.pool_keys:
                value = value.mean(-2)
            parts.append(value.reshape(-1))
        return torch.cat(parts).cpu().numpy().astype(np.float32, copy=False)

    # -- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
        kwargs = dict(options or {})
        td = self.env.reset(**kwargs) if kwargs else self.env.reset()
        self._td = td
        self._done = False
        return self._observation(td), self._info(td)

    def step(self, action):
        if self._td is None or self._done:
            raise RuntimeError("LatentGymEnv.step called before reset() or after the episode ended; call reset().")
        td = self._td
        td.set(self.latent_key, self.action_to_latent(action))
        nxt = self.env.step(td).get("next")
        terminated = bool(nxt.get(TERMINATED_KEY).any())
        truncated = bool(nxt.get(TRUNCATED_KEY).any()) if TRUNCATED_KEY in nxt.keys() else False
        reward = float(nxt.get(REWARD_KEY).sum())
        self._td = nxt.exclude(REWARD_KEY, "done", TERMINATED_KEY, TRUNCATED_KEY)
        self._done = terminated or truncated
        return self._observation(nxt), reward, terminated, truncated, self._info(nxt)

    @staticmethod
    def _info(td: TensorDictBase) -> dict[str, Any]:
        info: dict[str, Any] = {}
        success = td.get(SUCCESS_KEY, None)
        if success is not None:
            info["success"] = bool(success.any())
        chunk = td.get(EXECUTED_CHUNK_KEY, None)
        if chunk is not None:
            info["executed_chunk"] = chunk.detach().cpu().numpy()
            info["executed_steps"] = int(td.get(EXECUTED_STEPS_KEY).reshape(-1)[0])
        return info

    def close(self) -> None:
        if not self.env.is_closed:
            self.env.close()
