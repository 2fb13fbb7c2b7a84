"""The trained agent: a policy, the frozen EDAR it acts through, and everything needed to run it in an env.

An :class:`Agent` bundles a trained flow policy, the frozen EDAR it acts
through (``None`` for the raw-chunk baseline), the context spec
(:class:`~edar_rl.context.ContextSpec`) and the normalisation statistics, saved as
one self-contained folder; :meth:`Agent.wrap_env` appends, in order::

    LatentActionTransform(edar) / RawChunkTransform   # policy output -> n_exec env actions (MultiAction)
    FiniteObservationCheck, ObservationNorm(state),   # run once per executed chunk,
    context transforms,
    InstructionEmbedding                              # after the chunk executor

The observation transforms sit *after* the chunk executor so they run once per
executed chunk, not on the inner steps (rendering dominates the cost of a CPU step).

**Devices.** The simulator and the observation transforms run on the CPU; the policy, the frozen
EDAR and the frozen image encoder run on the agent's device (:meth:`Agent.to`,
``Agent.from_pretrained(device=...)``; ``"auto"``: the GPU when there is one).
``env.rollout(..., auto_cast_to_device=True)`` and TorchRL's collectors carry each observation to
the policy's device and its output back; the decode and the image encoding move their inputs to
their modules and their outputs back to the env's device.

:class:`MLPAgent` is the same around the MLP chunked-BC peer; :class:`AgentEnvFactory` and
:class:`AgentPolicyFactory` are the picklable factories of the parallel evaluation, loading the
agent once per worker (:func:`load_agent_cached`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from torchrl.envs import EnvBase, ObservationNorm, Transform, TransformedEnv

from edar_rl import keys as K
from edar_rl.compilation import CompileMode, check_compile
from edar_rl.context import ContextSpec
from edar_rl.devices import DeviceLike, check_device_name, resolve_device
from edar_rl.normalization import NormalizationStats
from edar_rl.policies.instruction import InstructionEmbedding, make_instruction_encoder
from edar_rl.precision import PrecisionOption, check_precision, module_device, resolve_precision
from edar_rl.vision import AppendStateSegments, VisualTokens

__all__ = [
    "Benchmark",
    "Agent",
    "MLPAgent",
    "load_agent_cached",
    "AgentEnvFactory",
    "AgentPolicyFactory",
    "normalization_transform",
]

Benchmark = Literal["metaworld", "libero", "calvin"]


def normalization_transform(stats: NormalizationStats, name: str, in_key, out_key) -> ObservationNorm:
    """TorchRL's ``ObservationNorm`` applying ``stats``' affine map for feature ``name``."""
    center, scale = stats.affine(name)
    return ObservationNorm(loc=center, scale=scale, in_keys=[in_key], out_keys=[out_key], standard_normal=True)



class Agent:
    """A trained policy, the frozen EDAR it acts through, and everything needed to run it in an env.

    Args:
        policy: a :class:`~edar_rl.policies.LatentFlowPolicy`.
        edar: the frozen EDAR (``None`` for the ``raw_chunk`` interface).
        context: the :class:`~edar_rl.context.ContextSpec` it was trained with.
        normalization: the dataset's statistics (actions, state, sim state).
        instruction: how instructions are embedded (``{"kind": "hashed", "dim": 64}``).
        n_exec: actions executed per chunk.
        precision: inference precision of the policy's sampling and the decoder
            (``"fp32"`` | ``"bf16"`` | ``"auto"``: bf16 on CUDA, :mod:`edar_rl.precision`); not saved with
            the agent.
        compile: compile the policy's sampling and the decoder (``True``: ``torch.compile``, ``"aot"``:
            ahead of time; :mod:`edar_rl.compilation`); not saved with the agent.
    """

    def __init__(
        self,
        policy,
        edar,
        *,
        context: ContextSpec,
        normalization: NormalizationStats,
        instruction: dict[str, Any],
        n_exec: int,
        chunk_size: int,
        action_dim: int,
        precision: PrecisionOption = "fp32",
        compile: CompileMode = False,
    ) -> None:
        self.policy, self.edar = policy.eval(), edar
        self.context, self.normalization = context, normalization
        self.instruction, self.n_exec = dict(instruction), int(n_exec)
        self.chunk_size, self.action_dim = int(chunk_size), int(action_dim)
        self.precision: PrecisionOption = precision if precision == "auto" else check_precision(precision)
        self.compile: CompileMode = check_compile(compile)

    # -- device -----------------------------------------------------------------------
    @property
    def device(self):
        """Where the policy is (read from its parameters: the agent keeps no device of its own)."""
        return module_device(self.policy)

    def to(self, device: DeviceLike) -> Agent:
        """Moves the policy, the frozen EDAR and the frozen image encoder to ``device``; returns the agent.

        Args:
            device: ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a :class:`torch.device`
                (:func:`~edar_rl.devices.resolve_device`).
        """
        target = resolve_device(device)
        self.policy.to(target)
        if self.edar is not None:
            self.edar.to(target)
        if self.context.kind == "images":
            self.context.image_encoder.to(target)
        return self

    def _inference_precision(self):
        return resolve_precision(self.precision, self.device)

    # -- persistence ------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        return {
            "context": self.context.to_dict(),
            "normalization": self.normalization.to_dict(),
            "instruction": self.instruction,
            "n_exec": self.n_exec,
            "chunk_size": self.chunk_size,
            "action_dim": self.action_dim,
            "interface": self.policy.interface,
        }

    def save_pretrained(self, path: str | Path) -> Path:
        """Policy in ``path``, its frozen EDAR in ``path/edar`` — one self-contained folder."""
        path = Path(path)
        if self.edar is not None:
            self.edar.save_pretrained(path / "edar")
        self.policy.save_pretrained(path, metadata=self.metadata())
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path, *, precision: PrecisionOption = "fp32", compile: CompileMode = False,
                        device: DeviceLike = "auto") -> Agent:
        """Loads an agent folder; ``precision`` and ``compile`` are the run's inference options (see the class).

        ``device``: where the policy, EDAR and the image encoder run (:meth:`to`; ``"auto"``: the GPU when
        there is one). Checkpoints hold CPU tensors, so a folder trained on a GPU loads on a CPU-only
        machine and the reverse.
        """
        from edar_rl.modules import EDAR
        from edar_rl.policies import LatentFlowPolicy

        path = Path(path)
        # "auto" is resolved against the device when acting (actor(), action_transform())
        policy = LatentFlowPolicy.from_pretrained(path, precision="fp32" if precision == "auto" else precision,
                                                  compile=compile)
        meta = policy.metadata
        edar = EDAR.from_pretrained(path / "edar") if (path / "edar").exists() else None
        if meta.get("interface") != "raw_chunk" and edar is None:
            raise FileNotFoundError(f"{path} holds a latent policy but no frozen EDAR in {path / 'edar'}.")
        return cls(
            policy,
            edar,
            context=ContextSpec.from_dict(meta["context"]),
            normalization=NormalizationStats.from_dict(meta["normalization"]),
            instruction=meta["instruction"],
            n_exec=meta["n_exec"],
            chunk_size=meta["chunk_size"],
            action_dim=meta["action_dim"],
            precision=precision,
            compile=compile,
        ).to(device)

    # -- acting -------------------------------------------------------------------------
    def instruction_encoder(self):
        return make_instruction_encoder(**self.instruction)

    def actor(self):
        from edar_rl.policies import FlowPolicyActor

        self.policy.precision, self.policy.compile = self._inference_precision(), self.compile
        return FlowPolicyActor(self.policy, state_key=K.STATE_NORM_KEY)

    def action_transform(self) -> Transform:
        from edar_rl.envs.transforms import LatentActionTransform, RawChunkTransform

        if self.edar is None:
            return RawChunkTransform(
                self.chunk_size, self.action_dim, n_exec=self.n_exec, normalization=self.normalization
            )
        return LatentActionTransform(self.edar, n_exec=self.n_exec, normalization=self.normalization,
                                     precision=self._inference_precision(), compile=self.compile)

    def observation_transforms(self) -> list[Transform]:
        from edar_rl.envs.checks import FiniteObservationCheck

        out: list[Transform] = [
            FiniteObservationCheck(),  # NaN/inf from the simulator is reported, never fed to the policy
            normalization_transform(self.normalization, "state", K.STATE_KEY, K.STATE_NORM_KEY),
        ]
        if self.context.kind == "sim_state" or self.context.state_extra:
            out.append(normalization_transform(self.normalization, "sim_state", K.SIM_STATE_KEY, K.SIM_STATE_NORM_KEY))
        if self.context.state_extra:  # an isolation option: privileged state in the policy's proprio input
            out.append(AppendStateSegments(self.context.state_extra))
        if self.context.kind == "sim_state":
            out.append(self.context.state_tokens())
        else:
            out.append(VisualTokens(self.context.image_encoder))
        out.append(InstructionEmbedding(self.instruction_encoder()))
        return out

    def wrap_env(self, base_env: EnvBase) -> TransformedEnv:
        """``base_env`` + chunk execution + observation transforms, ready for :meth:`actor`.

        Raises:
            ValueError: the env's action dimension differs from the one the agent was trained on.
        """
        env_dim = base_env.full_action_spec[base_env.action_key].shape[-1]
        if env_dim != self.action_dim:
            raise ValueError(
                f"This agent acts with {self.action_dim}-d actions (its training data), but the env takes "
                f"{env_dim}-d actions: it was trained for another robot or benchmark. Use an agent trained on "
                f"this env's demonstrations."
            )
        env = TransformedEnv(base_env)
        env.append_transform(self.action_transform())
        for t in self.observation_transforms():
            env.append_transform(t)
        return env

    def make_metaworld_env(
        self, task: str, *, episode_index: int = 0, seed: int = 0, max_episode_steps: int = 500,
        terminate_on_success: bool = True, film: bool = False, film_size: int = 128,
    ) -> TransformedEnv:
        """The agent in Meta-World's ``task`` (goal ``episode_index``), ready for :meth:`actor`.

        Args:
            task: a Meta-World v3 task name.
            episode_index: the task's fixed goal.
            seed: the env's seed.
            max_episode_steps: the truncation horizon.
            terminate_on_success: end the episode at its first success (the protocol's rollouts).
            film: also render views for a video when the policy sees none (``"sim_state"``):
                Meta-World's two corner cameras at ``film_size`` px, once per executed chunk.
                An image context is filmed through the views it renders anyway.
            film_size: the filmed views' size for ``"sim_state"`` agents.
        """
        from edar_rl.envs.libs.metaworld import DEFAULT_CAMERAS, MetaWorldEnv

        images = self.context.kind == "images"
        render = images or film
        base = MetaWorldEnv(
            task,
            seed=seed,
            episode_index=episode_index,
            camera_names=self.context.camera_names if images else (DEFAULT_CAMERAS if film else None),
            image_size=self.context.image_size if images else int(film_size),
            render=render,
            goal_marker_size=self.context.goal_marker_size,
            max_episode_steps=max_episode_steps,
            terminate_on_success=terminate_on_success,
        )
        return self.wrap_env(base)

    def make_libero_env(
        self, task: str, *, episode_index: int = 0, seed: int = 0, max_episode_steps: int | None = None,
        **env_kwargs: Any,
    ) -> TransformedEnv:
        """The agent in LIBERO's ``task`` (``"<suite>/<task_id>"``, initial state ``episode_index % 50``).

        The views are the context's cameras at its size: a converted LIBERO dataset names them
        ``agentview`` / ``robot0_eye_in_hand``; LeRobot's LIBERO names (``image``, ``image2``,
        ``wrist_image``) of a dataset converted before the view mapping existed are read as those
        cameras too (:mod:`edar_rl.envs.cameras`). A ``"sim_state"`` agent reads LIBERO's fixed-size
        privileged observation (:mod:`edar_rl.envs.libs.libero_state`; the env renders nothing for it).

        Args:
            task: ``"libero_spatial/3"`` and the like (:func:`~edar_rl.eval.libero.libero_task_name`).
            episode_index: the initial state.
            seed: the env's seed.
            max_episode_steps: the truncation horizon (default: the suite's protocol limit).
            **env_kwargs: forwarded to :class:`~edar_rl.envs.libs.libero.LiberoEnv`; ``render_quality``
                defaults to ``"default"`` here (robosuite's settings, those of LIBERO's datasets), not to
                the env's faster ``"fast"``.

        Raises:
            UserValueError: a ``"sim_state"`` agent trained on another state than LIBERO's privileged
                observation (:meth:`check_libero_context`), or a view that no LIBERO camera renders (both
                before the simulator is built).
        """
        from edar_rl.envs.libs.libero import LiberoEnv
        from edar_rl.eval.libero import parse_libero_task

        suite, task_id = parse_libero_task(task)
        cameras = self.check_libero_context(where="the agent")
        images = self.context.kind == "images"
        # LIBERO's datasets were rendered with robosuite's own settings (MSAA, shadows, reflections): the agent is
        # evaluated on the pixels it was trained on unless the caller asks for the 2x faster "fast" renders
        env_kwargs.setdefault("render_quality", "default")
        base = LiberoEnv(suite, task_id, camera_names=cameras, image_size=self.context.image_size if images else 64,
                         episode_index=episode_index, max_episode_steps=max_episode_steps,
                         sim_state="mujoco" if images else "privileged", **env_kwargs)
        base.set_render_images(images)  # a privileged-state agent sees no pixels: none are rendered
        base.set_seed(seed)
        return self.wrap_env(base)

    def check_libero_context(self, *, where: str = "the agent") -> tuple[str, ...]:
        """Refuse, before any simulator is built, a context LIBERO cannot give; returns the cameras to render.

        ``"images"``: the views must be LIBERO cameras (:func:`~edar_rl.envs.cameras.check_views`).
        ``"sim_state"``: the agent must have been trained on LIBERO's privileged observation
        (:data:`~edar_rl.envs.libs.libero_state.LIBERO_PRIVILEGED_DIM` values; the flattened MuJoCo state
        changes with the scene).

        Raises:
            UserValueError: one line naming what is wrong and what to do.
        """
        from edar_rl.envs.cameras import check_views
        from edar_rl.envs.libs.libero_state import check_privileged_state

        if self.context.kind == "images":
            return check_views("libero", self.context.camera_names, where=where)
        dim = self.normalization.features["sim_state"].dim if self.normalization.has("sim_state") else 0
        check_privileged_state(dim, where=where)
        return ("agentview",)  # built, never rendered

    def make_calvin_env(
        self, *, episode_index: int = 0, seed: int = 0, env_config: str | Path | None = None, film: bool = False,
        **env_kwargs: Any,
    ) -> TransformedEnv:
        """The agent in CALVIN (the chains set the subtasks: :func:`~edar_rl.eval.calvin.run_chain`).

        Args:
            episode_index: the chain's index.
            seed: the simulator's seed.
            env_config: the dataset's ``validation/.hydra/merged_config.yaml``
                (:func:`~edar_rl.envs.libs.calvin.calvin_env_config`), as the official evaluation.
            film: render the views for a video when the policy sees none (``"sim_state"``).
            **env_kwargs: forwarded to :class:`~edar_rl.envs.libs.calvin.CalvinEnv`.
        """
        from edar_rl.envs.libs.calvin import CalvinEnv

        images = self.context.kind == "images"
        cameras = self.context.camera_names if images else ("static", "gripper")
        base = CalvinEnv(None, camera_names=cameras, image_size=self.context.image_size, render=images or film,
                         env_config=env_config, seed=seed, episode_index=episode_index, **env_kwargs)
        return self.wrap_env(base)

    def make_env(self, benchmark: Benchmark, task: str, *, episode_index: int = 0, seed: int = 0,
                 **env_kwargs: Any) -> TransformedEnv:
        """:meth:`make_metaworld_env`, :meth:`make_libero_env` or :meth:`make_calvin_env` by ``benchmark``.

        ``task`` is a Meta-World task, a ``"<suite>/<task_id>"`` LIBERO task, or ignored for CALVIN
        (a chain's subtasks are set as it runs).
        """
        if benchmark == "metaworld":
            return self.make_metaworld_env(task, episode_index=episode_index, seed=seed, **env_kwargs)
        if benchmark == "libero":
            return self.make_libero_env(task, episode_index=episode_index, seed=seed, **env_kwargs)
        if benchmark == "calvin":
            return self.make_calvin_env(episode_index=episode_index, seed=seed, **env_kwargs)
        raise ValueError(f"Unknown benchmark {benchmark!r}: use 'metaworld', 'libero' or 'calvin'.")


class MLPAgent(Agent):
    """An :class:`Agent` whose policy is an :class:`~edar_rl.policies.MLPChunkPolicy` (no EDAR).

    Everything past the policy is the Agent's: ``RawChunkTransform`` with the dataset's action
    statistics, the same observation transforms, ``make_metaworld_env``.
    """

    def actor(self):
        from edar_rl.policies.mlp import MLPChunkActor

        return MLPChunkActor(self.policy, state_key=K.STATE_NORM_KEY)

    @classmethod
    def from_pretrained(cls, path: str | Path, *, precision: PrecisionOption = "fp32", compile: CompileMode = False,
                        device: DeviceLike = "auto") -> MLPAgent:
        """Loads an MLP agent folder on ``device`` (``precision`` / ``compile``: accepted for the common signature,
        unused)."""
        from edar_rl.policies.mlp import MLPChunkPolicy

        policy = MLPChunkPolicy.from_pretrained(path)
        meta = policy.metadata
        return cls(policy, None, context=ContextSpec.from_dict(meta["context"]),
                   normalization=NormalizationStats.from_dict(meta["normalization"]),
                   instruction=meta["instruction"], n_exec=meta["n_exec"], chunk_size=meta["chunk_size"],
                   action_dim=meta["action_dim"]).to(device)


@functools.lru_cache(maxsize=8)
def load_agent_cached(path: str, agent_cls: type[Agent] | None = None, precision: PrecisionOption = "fp32",
                      compile: CompileMode = False, device: str = "auto") -> Agent:
    """``agent_cls.from_pretrained(path)`` (default :class:`Agent`), once per process, folder, class and options.

    Workers ask for the agent per task and episode. ``agent_cls`` is for :class:`Agent` subclasses
    with their own checkpoint kind (the comparison's MLP peer); it must be importable by name so
    that spawned workers can unpickle the factories below. ``precision`` / ``compile``: the
    inference options of :class:`Agent`; ``device``: where its policy runs (a name, as the cache key:
    ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``). Every worker on one GPU holds its own copy there.
    """
    return (agent_cls or Agent).from_pretrained(path, precision=precision, compile=compile, device=device)


@dataclass(frozen=True)
class AgentEnvFactory:
    """Picklable ``(task, episode_index, seed) -> env`` for :func:`edar_rl.eval.runner.run_episodes`.

    ``film`` lists the ``(task, episode_index)`` episodes to be filmed: their envs render views
    even for an agent that sees none (:meth:`Agent.make_metaworld_env`'s ``film``).
    """

    agent_dir: str
    max_episode_steps: int | None = 500
    agent_cls: type[Agent] | None = None
    precision: PrecisionOption = "fp32"
    compile: CompileMode = False
    film: frozenset[tuple[str, int]] = frozenset()
    #: which simulator: Meta-World tasks, LIBERO "<suite>/<id>" tasks or CALVIN chains
    benchmark: Benchmark = "metaworld"
    #: extra keyword arguments of the env (CALVIN's ``env_config``...), as ``(name, value)`` pairs
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    #: where the agent's models run in the worker (the same agent as :class:`AgentPolicyFactory`'s)
    device: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "device", check_device_name(self.device))

    def __call__(self, task: str, episode_index: int, seed: int) -> TransformedEnv:
        agent = load_agent_cached(self.agent_dir, self.agent_cls, self.precision, self.compile, self.device)
        kwargs = dict(self.env_kwargs)
        if self.benchmark == "metaworld":
            kwargs.update(max_episode_steps=self.max_episode_steps, film=(task, int(episode_index)) in self.film)
        elif self.benchmark == "libero":
            kwargs.update(max_episode_steps=self.max_episode_steps)  # None: the suite's limit
        else:
            kwargs.update(film=(task, int(episode_index)) in self.film)
        return agent.make_env(self.benchmark, task, episode_index=episode_index, seed=seed, **kwargs)


@dataclass(frozen=True)
class AgentPolicyFactory:
    """Picklable ``task -> actor`` for :func:`edar_rl.eval.runner.run_episodes`.

    ``device``: where the policy runs in each worker (``"auto"``: the GPU when there is one, shared by
    the workers of one GPU and spread over several, :func:`~edar_rl.devices.assign_worker_gpu`;
    ``"cpu"`` keeps every worker's policy on the CPU).
    """

    agent_dir: str
    agent_cls: type[Agent] | None = None
    precision: PrecisionOption = "fp32"
    compile: CompileMode = False
    device: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "device", check_device_name(self.device))

    def __call__(self, task: str):
        return load_agent_cached(self.agent_dir, self.agent_cls, self.precision, self.compile, self.device).actor()
