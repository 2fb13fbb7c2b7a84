"""Meta-World v3 as a TorchRL environment with the edar_rl observation layout.

GitHub: https://github.com/Farama-Foundation/Metaworld — Paper: Yu et al., 2019,
*Meta-World: A Benchmark and Evaluation for Multi-Task and Meta Reinforcement Learning*
(https://arxiv.org/abs/1910.10897).

Every step emits (keys from :mod:`edar_rl.keys`)::

    observation/image      uint8   [M, 3, S, S]   IMAGE_KEY, corner cameras, upright (if render=True)
    observation/state      float32 [4]            STATE_KEY, hand xyz + gripper opening (the paper's 4-d state)
    observation/sim_state  float32 [39]           SIM_STATE_KEY, Meta-World's full observation (goal visible)
    language_instruction   str                    INSTRUCTION_KEY
    episode_index          int64   [1]            EPISODE_INDEX_KEY, which fixed goal this episode uses
    success                bool    [1]            SUCCESS_KEY, True from the first successful step on
    reward                 float32 [1]            Meta-World's dense (v2) reward
    done/terminated/truncated bool [1]

with a ``[4]`` action in ``[-1, 1]`` (xyz delta + gripper effort).

Goals. Meta-World defines 50 fixed goals per task (``metaworld.MT1(task, seed)``); episode
``i`` of task ``T`` always uses goal ``i % 50`` of the set drawn with ``goal_seed``, whatever the
process, worker or order the episode runs in. An env instance walks through
``episode_index, episode_index + episode_stride, ...`` on successive resets; give worker ``w``
of ``W`` ``episode_index=w, episode_stride=W`` (what :func:`make_metaworld_env` does) and the
union of the episodes is the same for any ``W``. ``env.reset(episode_index=i)`` or
:meth:`MetaWorldWrapper.set_episode_index` pick an episode explicitly (through a
``ParallelEnv``, ``env.set_episode_index(i)`` is dispatched to every worker, and
``env.reset(list_of_kwargs=[{"episode_index": i} for i in ...])`` sets one per worker).
The emitted ``episode_index`` lets an evaluator keep exactly the episodes it asked for.

Rendering. Rendering dominates the cost of a step on CPU, so by default (``render_quality=
"fast"``) MSAA is off (``model.vis.quality.offsamples = 0`` before the first render) and
shadows and reflections are off; ``"default"`` keeps the simulator's own settings. The corner
cameras render rotated by 180 degrees: they are turned upright. Rendering can be switched off at
run time (``env.set_render_images(False)``; the image entry is then all zeros) and a frame can
be rendered on demand with :meth:`MetaWorldWrapper.render_views`, so a chunk executor can
render only at chunk boundaries.

The scripted experts live in :mod:`edar_rl.envs.libs.metaworld_experts`.

.. note::
    Headless rendering needs an OpenGL backend, ``MUJOCO_GL=egl`` (or ``osmesa``), set before
    MuJoCo is first imported (importing ``torchrl.envs`` already imports it): export it in the
    shell, as ``run.sh`` does; the ``edar-rl`` CLI and the test suite default to ``egl``.
"""

from __future__ import annotations

import atexit
import functools
import importlib.util
import logging
import weakref
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Unbounded
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.envs.common import _EnvWrapper

from edar_rl.envs.libs._layout import SimulatorLayout, current_views, layout_observation
from edar_rl.envs.libs.metaworld_tasks import check_task, resolve_tasks, task_instruction

_has_metaworld = importlib.util.find_spec("metaworld") is not None

logger = logging.getLogger(__name__)

__all__ = [
    "MetaWorldWrapper",
    "MetaWorldEnv",
    "make_metaworld_env",
    "metaworld_goals",
    "DEFAULT_CAMERAS",
    "NUM_GOALS",
]

_INSTALL_LINE = 'pip install "torch==2.13.0" -e ".[metaworld]" from the edar_rl checkout (or: pip install metaworld==3.1.1)'

#: The two corner cameras used by default (the views of the paper's multi-view setting).
DEFAULT_CAMERAS: tuple[str, ...] = ("corner", "corner2")
#: Meta-World renders these cameras upside down (rotated by 180 degrees).
_INVERTED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
#: Number of fixed goals Meta-World draws per task (``metaworld._N_GOALS``).
NUM_GOALS = 50


_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_renderers() -> None:
    # A renderer garbage-collected after EGL's own atexit teardown raises in __del__.
    for renderer in list(_RENDERERS):
        try:
            renderer.close()
        except Exception:  # noqa: BLE001 - best effort at interpreter exit
            pass


def _require_metaworld() -> None:
    if not _has_metaworld:
        raise ImportError(f"Meta-World is not installed. Install it with: {_INSTALL_LINE}")


@functools.lru_cache(maxsize=64)
def metaworld_goals(task: str, goal_seed: int = 0) -> tuple[Any, ...]:
    """The 50 fixed goals (``metaworld.Task`` objects) of ``task`` drawn with ``goal_seed``.

    These are exactly ``metaworld.MT1(task, seed=goal_seed).train_tasks``; cached per process.

    Args:
        task: a Meta-World v3 task name.
        goal_seed: the seed of the goal set (Meta-World's benchmark seed).

    Returns:
        A tuple of 50 tasks; episode ``i`` uses entry ``i % 50``.
    """
    _require_metaworld()
    import metaworld

    check_task(task)
    return tuple(metaworld.MT1(task, seed=goal_seed).train_tasks)


class MetaWorldWrapper(SimulatorLayout, _EnvWrapper):
    """Wraps a built Meta-World v3 simulator (``SawyerXYZEnv``) as a TorchRL env.

    See the module docstring for the emitted layout, the goal protocol and rendering.

    Args:
        env: an unwrapped Meta-World v3 env, e.g. ``metaworld.env_dict.ALL_V3_ENVIRONMENTS[task]()``.

    Keyword Args:
        task (str): the task name (for goals and the instruction). Defaults to the env's own.
        camera_names (sequence of str or None): cameras stacked under ``IMAGE_KEY``. ``None`` or
            empty: no images. Defaults to :data:`DEFAULT_CAMERAS`.
        image_size (int): rendered square size in pixels. Defaults to ``64``.
        render (bool): emit images. ``False`` drops ``IMAGE_KEY`` from the specs. Defaults to ``True``.
        render_quality ("fast" | "default"): ``"fast"`` turns MSAA, shadows and reflections off
            (10x faster on CPU); ``"default"`` keeps the simulator's settings. Defaults to ``"fast"``.
        upright (bool): rotate the corner cameras by 180 degrees so the table is at the bottom.
            Defaults to ``True``.
        goal_marker_size (float): radius in metres of the task's goal marker (the ``"goal"`` site) in
            the rendered views; ``0`` keeps the benchmark's own (2 cm: about a pixel at 64 px, which no
            image encoder we probed reads). **A departure from the benchmark**, for isolating how much
            an image policy loses to the unseen goal; rendering only (sites do not collide). Tasks
            without a goal site (button-press-topdown, coffee-push) are unchanged. Defaults to ``0``.
        max_episode_steps (int): truncation horizon. Defaults to ``500`` (Meta-World's).
        terminate_on_success (bool): set ``terminated`` at the first successful step. Defaults
            to ``False`` (the episode runs to the horizon; ``success`` stays latched).
        goal_seed (int): seed of the 50-goal set (see :func:`metaworld_goals`). Defaults to ``0``.
        instruction (str): overrides the task's English instruction.
        episode_index (int): the first episode.
        episode_stride (int): the increment of the episode index between resets.
        image_key / state_key / sim_state_key / instruction_key / success_key / episode_index_key:
            (NestedKey) output keys, defaults from :mod:`edar_rl.keys` (all six and the two
            episode arguments: see :class:`~edar_rl.envs.libs._layout.SimulatorLayout`).
        device: device of the output tensordicts.

    Examples:
        >>> from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        >>> env = MetaWorldWrapper(ALL_V3_ENVIRONMENTS["reach-v3"](), task="reach-v3", image_size=32)
        >>> env.reset()["observation", "image"].shape
        torch.Size([2, 3, 32, 32])
    """

    git_url = "https://github.com/Farama-Foundation/Metaworld"
    libname = "metaworld"

    @property
    def lib(self):
        import metaworld

        return metaworld

    def __init__(
        self,
        env=None,
        *,
        task: str | None = None,
        camera_names: Sequence[str] | None = DEFAULT_CAMERAS,
        image_size: int = 64,
        render: bool = True,
        render_quality: Literal["fast", "default"] = "fast",
        upright: bool = True,
        goal_marker_size: float = 0.0,
        max_episode_steps: int = 500,
        terminate_on_success: bool = False,
        goal_seed: int = 0,
        instruction: str | None = None,
        **kwargs,
    ):
        if env is not None:
            kwargs["env"] = env
        if render_quality not in ("fast", "default"):
            raise ValueError(f"render_quality must be 'fast' or 'default', got {render_quality!r}.")
        if int(image_size) < 1:
            raise ValueError(f"image_size must be a positive int, got {image_size}.")
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}.")
        cams = tuple(camera_names) if camera_names else ()
        # attributes are set before super().__init__: _EnvWrapper.__getattr__ forwards unknown
        # names to the simulator, which would hide a typo here.
        self.task = task
        self.camera_names = cams
        self.image_size = int(image_size)
        self.render = bool(render) and len(cams) > 0
        self.render_images = self.render
        self.render_quality = render_quality
        if float(goal_marker_size) < 0:
            raise ValueError(f"goal_marker_size must be >= 0 (metres; 0: the benchmark's marker), got {goal_marker_size}.")
        self.goal_marker_size = float(goal_marker_size)
        self.upright = bool(upright)
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        self.goal_seed = int(goal_seed)
        self.instruction = instruction
        self._renderer = None
        super().__init__(**kwargs)

    # -- construction ---------------------------------------------------------------------
    def _check_kwargs(self, kwargs: dict):
        if "env" not in kwargs:
            raise TypeError("MetaWorldWrapper needs a Meta-World env: MetaWorldWrapper(env, task=...).")

    def _build_env(self, env):
        if self.task is None:
            from metaworld.env_dict import ALL_V3_ENVIRONMENTS

            names = [k for k, cls in ALL_V3_ENVIRONMENTS.items() if type(env) is cls]
            if not names:
                raise ValueError(
                    f"Could not infer the Meta-World task of {type(env).__name__}: pass task=... "
                    "(e.g. task='reach-v3')."
                )
            self.task = names[0]
        check_task(self.task)
        if self.instruction is None:
            self.instruction = task_instruction(self.task)
        # Meta-World raises past max_path_length: let our horizon be the one that counts.
        env.max_path_length = self.max_episode_steps
        bad = [c for c in self.camera_names if c not in {env.model.camera(i).name for i in range(env.model.ncam)}]
        if bad:
            valid = [env.model.camera(i).name for i in range(env.model.ncam)]
            raise ValueError(f"Unknown camera(s) {bad} for Meta-World; valid cameras: {valid}.")
        return env

    def _make_specs(self, env) -> None:
        self._set_layout_specs(
            state_dim=4,
            sim_state_dim=39,
            action_spec=Bounded(low=-1.0, high=1.0, shape=(4,), dtype=torch.float32, device=self.device),
            reward_spec=Unbounded(shape=(1,), dtype=torch.float32, device=self.device),
        )

    def _init_env(self) -> None:
        self._goals = metaworld_goals(self.task, self.goal_seed)

    def _set_seed(self, seed: int | None) -> None:
        # Goals and initial states depend on (task, episode_index, goal_seed) only, so that an
        # evaluation does not change with the number of workers (ParallelEnv seeds each worker
        # differently). The seed reaches the simulator's own generators.
        if seed is not None:
            self._env.seed(int(seed))

    # -- rendering --------------------------------------------------------------------------
    def render_views(self) -> torch.Tensor:
        """Render every camera of the current state now.

        Returns:
            uint8 tensor ``[M, 3, S, S]``, upright.
        """
        import mujoco

        if not self.camera_names:
            raise RuntimeError("No camera to render: build the env with camera_names=('corner', 'corner2').")
        if self._renderer is None:
            model = self._env.model
            if self.render_quality == "fast":
                # must precede the renderer's GL context: the offscreen buffer is sized then
                model.vis.quality.offsamples = 0
            if self.goal_marker_size > 0:
                goal = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
                if goal >= 0:  # a sphere site: size[0] is its radius
                    model.site_size[goal] = self.goal_marker_size
                    model.site_rgba[goal, 3] = 1.0
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.image_size)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.image_size)
            self._renderer = mujoco.Renderer(model, self.image_size, self.image_size)
            _RENDERERS.add(self._renderer)
            global _ATEXIT_REGISTERED
            if not _ATEXIT_REGISTERED:
                # registered after the GL context exists, so it runs before EGL's teardown
                atexit.register(_close_renderers)
                _ATEXIT_REGISTERED = True
            if self.render_quality == "fast":
                self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        frames = []
        for cam in self.camera_names:
            self._renderer.update_scene(self._env.data, camera=cam)
            frame = self._renderer.render()  # (S, S, 3), a fresh array
            if self.upright and cam in _INVERTED_CAMERAS:
                frame = frame[::-1, ::-1]
            frames.append(frame)
        views = np.ascontiguousarray(np.stack(frames).transpose(0, 3, 1, 2))  # (M, 3, S, S)
        return torch.from_numpy(views)

    # -- reset / step -----------------------------------------------------------------------
    def _read_obs(self, obs: np.ndarray) -> TensorDict:
        sim = torch.as_tensor(obs, dtype=torch.float32)
        return layout_observation(
            self, state=sim[:4].clone(), sim_state=sim, success=self._success,
            images=current_views(self) if self.render else None,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, *, episode_index: int | None = None, **kwargs):
        index = self._start_episode(episode_index)
        self._env.set_task(self._goals[index % len(self._goals)])
        obs, _ = self._env.reset()
        return self._first_observation(lambda: self._read_obs(obs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().to("cpu", torch.float32).numpy()
        # the simulator takes any float; the benchmark's action space is [-1, 1]
        action = np.clip(action, -1.0, 1.0)
        obs, reward, _, _, info = self._env.step(action)
        terminated, truncated = self._count_step(info["success"])
        return self._step_output(self._read_obs(obs), reward=reward, terminated=terminated, truncated=truncated)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)


class MetaWorldEnv(MetaWorldWrapper):
    """Meta-World v3 env built from a task name.

    Args:
        task: a Meta-World v3 task name (``"reach-v3"``...; see
            :mod:`edar_rl.envs.libs.metaworld_tasks` for MT10/MT50 and the difficulty groups).

    Keyword Args:
        seed (int, optional): seeds the simulator's generators (goals do not depend on it,
            see ``goal_seed``).
        **kwargs: see :class:`MetaWorldWrapper`.

    Examples:
        >>> env = MetaWorldEnv("button-press-topdown-v3", image_size=32, terminate_on_success=True)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "state"].shape
        torch.Size([3, 4])
    """

    def __init__(self, task: str, *, seed: int | None = None, **kwargs):
        _require_metaworld()
        check_task(task)
        super().__init__(task=task, **kwargs)
        if seed is not None:
            self.set_seed(seed)

    def _check_kwargs(self, kwargs: dict):
        if "env" in kwargs:
            raise TypeError("MetaWorldEnv builds its simulator from the task name: use MetaWorldWrapper(env) to wrap one.")

    def _build_env(self):  # type: ignore[override]
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        return super()._build_env(ALL_V3_ENVIRONMENTS[self.task]())


def make_metaworld_env(
    tasks: str | Sequence[str],
    *,
    envs_per_task: int = 1,
    serial: bool = False,
    episode_index: int = 0,
    **env_kwargs,
) -> EnvBase:
    """A batched env with one (or ``envs_per_task``) Meta-World env per task.

    The ``envs_per_task`` envs of one task split its episodes: env ``j`` runs
    ``episode_index + j, episode_index + j + envs_per_task, ...``, so the episodes a task gets
    do not depend on how many envs run it.

    Args:
        tasks: task names or a set name (``"MT10"``, ``"MT50"``, ``"easy"``, ``"medium"``,
            ``"hard"``, ``"very_hard"``).
        envs_per_task: workers per task.
        serial: a :class:`~torchrl.envs.SerialEnv` (same process) instead of a
            :class:`~torchrl.envs.ParallelEnv`.
        episode_index: the first episode index of every task.
        **env_kwargs: forwarded to :class:`MetaWorldEnv`.

    Returns:
        A batched env with batch size ``[len(tasks) * envs_per_task]``, tasks in order, each
        task's envs contiguous.

    Examples:
        >>> env = make_metaworld_env(["reach-v3", "push-v3"], serial=True, render=False)
        >>> env.reset()["observation", "sim_state"].shape
        torch.Size([2, 39])
    """
    names = resolve_tasks(tasks)
    if envs_per_task < 1:
        raise ValueError(f"envs_per_task must be >= 1, got {envs_per_task}.")
    makers = [
        functools.partial(
            MetaWorldEnv,
            name,
            episode_index=episode_index + j,
            episode_stride=envs_per_task,
            **env_kwargs,
        )
        for name in names
        for j in range(envs_per_task)
    ]
    cls = SerialEnv if serial else ParallelEnv
    # every worker's specs are equal except the instruction string: let each report its own
    return cls(len(makers), makers, **({} if serial else {"metadata_from_workers": True}))
