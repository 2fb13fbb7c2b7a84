"""CALVIN's ``PlayTableSimEnv`` as a TorchRL environment with the edar_rl observation layout.

GitHub: https://github.com/mees/calvin_env (simulator), https://github.com/mees/calvin (benchmark)
— Paper: Mees et al., 2022, *CALVIN: A Benchmark for Language-Conditioned Policy Learning for
Long-Horizon Robot Manipulation Tasks* (https://arxiv.org/abs/2112.03227).

Installation. ``calvin_env`` is not on PyPI; install it from its repository, without its
(unpinned, tactile-sensor) dependencies, after the extra that carries the PyPI ones (from the
edar_rl checkout, torch pinned on the same line: a looser torch pulls a CUDA build)::

    pip install "torch==2.13.0" -e ".[calvin,test]"
    git clone --recursive https://github.com/mees/calvin_env.git
    pip install --no-deps --config-settings editable_mode=compat -e calvin_env

Keep the clone (its constructor reads the git commit). ``editable_mode=compat``: with the default
editable mode, running Python from the folder that holds the clone imports the clone's
``calvin_env`` folder as a namespace package instead of the install.

Layout (keys from :mod:`edar_rl.keys`)::

    observation/image      uint8   [M, 3, S, S]  IMAGE_KEY: rgb_static, rgb_gripper (resized to S if needed)
    observation/state      float32 [15]          STATE_KEY: robot_obs (tcp pos, tcp euler, gripper width,
                                                  7 joints, last gripper action)
    observation/sim_state  float32 [39]          SIM_STATE_KEY: robot_obs ++ scene_obs (24-d)
    language_instruction   str                   INSTRUCTION_KEY: the current subtask's instruction
    episode_index          int64   [1]           EPISODE_INDEX_KEY
    success                bool    [1]           SUCCESS_KEY: the task oracle says the current subtask is done
    reward                 float32 [1]           the success indicator (CALVIN has no reward)

with a relative 7-d action in ``[-1, 1]``: ``(dx, dy, dz, droll, dpitch, dyaw, gripper)``. The
first six are clipped to ``[-1, 1]`` (nothing inside CALVIN clips them) and the gripper is
snapped to exactly ``+1`` (open, ``>= 0``) or ``-1`` (close), which is what the robot expects.

Success. CALVIN's task oracle (``calvin_env.envs.tasks.Tasks``) compares the scene *at the start
of the subtask* with the current one. :meth:`CalvinWrapper.set_subtask` starts a new subtask
from the current scene (how the 5-instruction chains of the official evaluation run: the scene
is not reset between subtasks); ``reset`` starts one from a (given) initial state. The official
protocol's 360 steps per subtask and stop at success are the defaults.

.. note::
    Rendering goes through pybullet's EGL plugin (``use_egl``) or its CPU TinyRenderer. One
    CALVIN env per process: pybullet connection ids are reused, so run several envs in a
    :class:`~torchrl.envs.ParallelEnv`, never in a ``SerialEnv``.
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded
from torchrl.envs.common import _EnvWrapper

from edar_rl.envs.libs._layout import SimulatorLayout, current_views, layout_observation

_has_calvin = importlib.util.find_spec("calvin_env") is not None

logger = logging.getLogger(__name__)

__all__ = [
    "CalvinWrapper",
    "CalvinEnv",
    "CALVIN_INSTRUCTIONS",
    "CALVIN_INSTALL",
    "CALVIN_MAX_SUBTASK_STEPS",
    "convert_calvin_action",
    "resize_view",
    "calvin_env_config",
]

#: How to install the simulator (used in every "missing calvin_env" error).
CALVIN_INSTALL = (
    'from the edar_rl checkout: pip install "torch==2.13.0" -e ".[calvin]" && git clone --recursive '
    "https://github.com/mees/calvin_env.git && pip install --no-deps --config-settings editable_mode=compat "
    "-e calvin_env (compat mode: otherwise the clone's folder shadows the install when Python runs beside it)"
)
#: Steps per subtask in the official evaluation (``EP_LEN`` in calvin_models' evaluate_policy.py).
CALVIN_MAX_SUBTASK_STEPS = 360

#: The validation instruction of each of the 34 evaluation subtasks, verbatim (case included: the
#: instruction encoders are case-sensitive) from calvin_models/conf/annotations/new_playtable_validation.yaml
#: at the repository's head (commit c7051d2; older commits held other sentences).
CALVIN_INSTRUCTIONS: dict[str, str] = {
    "rotate_red_block_right": "take the red block and rotate it to the right",
    "rotate_red_block_left": "take the red block and rotate it to the left",
    "rotate_blue_block_right": "take the blue block and rotate it to the right",
    "rotate_blue_block_left": "take the blue block and rotate it to the left",
    "rotate_pink_block_right": "take the pink block and rotate it to the right",
    "rotate_pink_block_left": "take the pink block and rotate it to the left",
    "push_red_block_right": "go push the red block right",
    "push_red_block_left": "go push the red block left",
    "push_blue_block_right": "go push the blue block right",
    "push_blue_block_left": "go push the blue block left",
    "push_pink_block_right": "go push the pink block right",
    "push_pink_block_left": "go push the pink block left",
    "move_slider_left": "push the sliding door to the left side",
    "move_slider_right": "push the sliding door to the right side",
    "open_drawer": "pull the handle to open the drawer",
    "close_drawer": "push the handle to close the drawer",
    "lift_red_block_table": "grasp and lift the red block",
    "lift_blue_block_table": "grasp and lift the blue block",
    "lift_pink_block_table": "grasp and lift the pink block",
    "lift_red_block_slider": "lift the red block from the sliding cabinet",
    "lift_blue_block_slider": "lift the blue block from the sliding cabinet",
    "lift_pink_block_slider": "lift the pink block from the sliding cabinet",
    "lift_red_block_drawer": "Take the red block from the drawer",
    "lift_blue_block_drawer": "Take the blue block from the drawer",
    "lift_pink_block_drawer": "Take the pink block from the drawer",
    "place_in_slider": "store the grasped block in the sliding cabinet",
    "place_in_drawer": "store the grasped block in the drawer",
    "push_into_drawer": "slide the block that it falls into the drawer",
    "stack_block": "stack the grasped block",
    "unstack_block": "remove the stacked block",
    "turn_on_lightbulb": "use the switch to turn on the light bulb",
    "turn_off_lightbulb": "use the switch to turn off the light bulb",
    "turn_on_led": "press the button to turn on the led light",
    "turn_off_led": "press the button to turn off the led light",
}


def resize_view(frame: torch.Tensor, size: int) -> torch.Tensor:
    """Resize one uint8 view ``[3, h, w]`` to ``[3, size, size]``: bilinear with antialiasing, rounded.

    The one resize of CALVIN frames: :func:`edar_rl.data.calvin.convert_calvin` applies it to the
    dataset's 200 / 84-px frames and :class:`CalvinEnv` (``render_size="native"``) to the frames it
    renders at those sizes, so training and evaluation see the same pixels.
    """
    if tuple(frame.shape[-2:]) == (size, size):
        return frame
    x = F.interpolate(frame[None].float(), size=(size, size), mode="bilinear", antialias=True)[0]
    return x.round().clamp_(0, 255).to(torch.uint8)


def _require_calvin() -> None:
    if not _has_calvin:
        raise ImportError(f"calvin_env is not installed (it is not on PyPI). Install it with: {CALVIN_INSTALL}")


def convert_calvin_action(action: np.ndarray | torch.Tensor) -> np.ndarray:
    """Turn a policy action into what ``PlayTableSimEnv.step`` expects.

    Args:
        action: a relative 7-d action ``(dpos[3], deuler[3], gripper)``.

    Returns:
        ``float64 [7]``: the first six clipped to ``[-1, 1]``, the gripper exactly ``+1`` (open,
        input ``>= 0``) or ``-1`` (close).
    """
    a = np.asarray(action.detach().cpu() if isinstance(action, torch.Tensor) else action, dtype=np.float64)
    if a.shape != (7,):
        raise ValueError(f"CALVIN takes a relative 7-d action, got shape {a.shape}.")
    out = np.clip(a, -1.0, 1.0)
    out[6] = 1.0 if a[6] >= 0 else -1.0
    return out


class CalvinWrapper(SimulatorLayout, _EnvWrapper):
    """Wraps a built ``calvin_env.envs.play_table_env.PlayTableSimEnv``.

    Args:
        env: the simulator (built with ``use_scene_info=True``: the oracle reads the scene info).

    Keyword Args:
        task_oracle: ``calvin_env.envs.tasks.Tasks`` (``hydra.utils.instantiate(cfg.tasks)``); needed
            for ``success`` whenever a subtask is set.
        subtask (str, optional): the first subtask (a key of :data:`CALVIN_INSTRUCTIONS`). ``None``:
            free play (``success`` is always False, the instruction empty).
        instruction (str, optional): overrides the subtask's instruction.
        camera_names (sequence of str): CALVIN camera names stacked under ``IMAGE_KEY``, in order.
            Defaults to ``("static", "gripper")``.
        image_size (int): side of the emitted views; frames of another size are resized with
            :func:`resize_view` (bilinear, antialiased). Defaults to ``64``.
        render (bool): emit images. Defaults to ``True``.
        initial_states (sequence of (robot_obs, scene_obs), optional): episode ``i`` resets to
            ``initial_states[i % len]``; ``None`` uses the scene's default reset.
        max_episode_steps (int): truncation horizon per subtask. Defaults to 360.
        terminate_on_success (bool): end the episode when the oracle reports success. Defaults to True.
        episode_index (int): first episode index. Defaults to ``0``.
        episode_stride (int): increment of the episode index between resets. Defaults to ``1``.
        image_key, state_key, sim_state_key, instruction_key, success_key, episode_index_key: output
            keys (these and the two episode arguments: see
            :class:`~edar_rl.envs.libs._layout.SimulatorLayout`).
        device: device of the output tensordicts.

    Examples:
        >>> env = CalvinEnv("open_drawer", image_size=64)   # doctest: +SKIP
        >>> env.reset()["observation", "image"].shape        # doctest: +SKIP
        torch.Size([2, 3, 64, 64])
    """

    git_url = "https://github.com/mees/calvin_env"
    libname = "calvin_env"

    @property
    def lib(self):
        import calvin_env

        return calvin_env

    def __init__(
        self,
        env=None,
        *,
        task_oracle: Any = None,
        subtask: str | None = None,
        instruction: str | None = None,
        camera_names: Sequence[str] = ("static", "gripper"),
        image_size: int = 64,
        render: bool = True,
        initial_states: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
        max_episode_steps: int = CALVIN_MAX_SUBTASK_STEPS,
        terminate_on_success: bool = True,
        **kwargs,
    ):
        if env is not None:
            kwargs["env"] = env
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}.")
        self.task_oracle = task_oracle
        self.camera_names = tuple(camera_names)
        self.image_size = int(image_size)
        self.render = bool(render) and len(self.camera_names) > 0
        self.render_images = self.render
        self.initial_states = list(initial_states) if initial_states is not None else None
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        self.subtask: str | None = None
        self.instruction: str = ""
        self._start_info: dict | None = None
        self._set_subtask_fields(subtask, instruction)
        super().__init__(**kwargs)

    # -- construction -----------------------------------------------------------------------
    def _check_kwargs(self, kwargs: dict):
        if "env" not in kwargs:
            raise TypeError("CalvinWrapper needs a PlayTableSimEnv: CalvinWrapper(env, task_oracle=...).")

    def _build_env(self, env):
        missing = [n for n in ("reset", "step", "get_info", "get_state_obs") if not hasattr(env, n)]
        if missing:
            raise TypeError(f"{type(env).__name__} is not a CALVIN PlayTableSimEnv: it lacks {missing}.")
        if self.render:
            available = [getattr(c, "name", None) for c in getattr(env, "cameras", [])]
            bad = [c for c in self.camera_names if c not in available]
            if bad:
                raise ValueError(
                    f"Camera(s) {bad} are not in the CALVIN env; its cameras: {available}. Build it with "
                    "cameras=static_and_gripper or pass camera_names=... ."
                )
        return env

    def _make_specs(self, env) -> None:
        state = env.get_state_obs()
        n_robot = int(np.asarray(state["robot_obs"]).shape[-1])
        n_scene = int(np.asarray(state["scene_obs"]).shape[-1])
        self._set_layout_specs(
            state_dim=n_robot,
            sim_state_dim=n_robot + n_scene,
            action_spec=Bounded(low=-1.0, high=1.0, shape=(7,), dtype=torch.float32, device=self.device),
            reward_spec=Bounded(low=0.0, high=1.0, shape=(1,), dtype=torch.float32, device=self.device),
        )

    def _init_env(self) -> None:
        if self.subtask is not None and self.task_oracle is None:
            raise ValueError(
                "A subtask needs the task oracle: pass task_oracle=hydra.utils.instantiate(cfg.tasks) "
                "(CalvinEnv builds it for you)."
            )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None and hasattr(self._env, "seed"):
            self._env.seed(int(seed))

    # -- subtask bookkeeping -------------------------------------------------------------------
    def _set_subtask_fields(self, subtask: str | None, instruction: str | None) -> None:
        if subtask is not None and subtask not in CALVIN_INSTRUCTIONS and instruction is None:
            raise ValueError(
                f"Unknown CALVIN subtask {subtask!r} (pass instruction=... for a custom one). "
                f"Known subtasks: {sorted(CALVIN_INSTRUCTIONS)}."
            )
        self.subtask = subtask
        if instruction is not None:
            self.instruction = instruction
        else:
            self.instruction = CALVIN_INSTRUCTIONS[subtask] if subtask is not None else ""

    def set_subtask(self, subtask: str | None, instruction: str | None = None) -> TensorDictBase:
        """Start a new subtask from the current scene (no reset), as in a CALVIN chain.

        The oracle's reference becomes the current scene, the step budget restarts and
        ``success`` clears.

        Args:
            subtask: the subtask name (a key of :data:`CALVIN_INSTRUCTIONS`), ``None`` for free play.
            instruction: overrides its instruction.

        Returns:
            The current observation (a root tensordict like ``reset``'s, with cleared done flags),
            to feed the policy for the new subtask.
        """
        if subtask is not None and self.task_oracle is None:
            raise ValueError("set_subtask needs a task_oracle (see CalvinWrapper's arguments).")
        self._set_subtask_fields(subtask, instruction)
        self._start_info = self._env.get_info()
        return self._first_observation(lambda: self._read_obs(self._observe()))

    # -- simulator I/O -----------------------------------------------------------------------
    def _cameras_by_name(self) -> list:
        by_name = {c.name: c for c in self._env.cameras}
        return [by_name[n] for n in self.camera_names]

    def render_views(self) -> torch.Tensor:
        """Render the chosen cameras now: uint8 ``[M, 3, S, S]``."""
        frames = []
        for cam in self._cameras_by_name():
            rgb, _ = cam.render()
            frame = torch.from_numpy(np.ascontiguousarray(rgb[..., :3], dtype=np.uint8)).permute(2, 0, 1)
            frames.append(resize_view(frame, self.image_size))
        return torch.stack(frames)

    def _sim_call(self, fn, *args, **kwargs):
        # PlayTableSimEnv renders every camera in reset/step (8-15 steps/s instead of 300-600):
        # hide them for the call and render only ours, only when asked.
        cameras = self._env.cameras
        self._env.cameras = []
        try:
            return fn(*args, **kwargs)
        finally:
            self._env.cameras = cameras

    def _observe(self) -> dict:
        return self._env.get_state_obs()

    def _read_obs(self, obs: dict) -> TensorDict:
        robot = torch.as_tensor(np.asarray(obs["robot_obs"]), dtype=torch.float32)
        scene = torch.as_tensor(np.asarray(obs["scene_obs"]), dtype=torch.float32)
        return layout_observation(
            self, state=robot, sim_state=torch.cat([robot, scene]), success=self._success,
            images=current_views(self) if self.render else None,
        )

    def _check_success(self, info: dict) -> bool:
        if self.subtask is None:
            return False
        done = self.task_oracle.get_task_info_for_set(self._start_info, info, {self.subtask})
        return self.subtask in done

    def _reset(
        self,
        tensordict: TensorDictBase | None = None,
        *,
        episode_index: int | None = None,
        robot_obs: np.ndarray | None = None,
        scene_obs: np.ndarray | None = None,
        subtask: str | None = None,
        instruction: str | None = None,
        **kwargs,
    ) -> TensorDictBase:
        index = self._start_episode(episode_index)
        if subtask is not None or instruction is not None:
            self._set_subtask_fields(subtask if subtask is not None else self.subtask, instruction)
        if robot_obs is None and scene_obs is None and self.initial_states:
            robot_obs, scene_obs = self.initial_states[index % len(self.initial_states)]
        self._sim_call(self._env.reset, robot_obs=robot_obs, scene_obs=scene_obs)
        self._start_info = self._env.get_info()
        return self._first_observation(lambda: self._read_obs(self._observe()))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = convert_calvin_action(tensordict.get("action"))
        obs, _, _, info = self._sim_call(self._env.step, action)
        # the oracle is asked only until the subtask first succeeds (success is latched)
        terminated, truncated = self._count_step(self._success or self._check_success(info))
        return self._step_output(
            self._read_obs(obs), reward=float(self._success), terminated=terminated, truncated=truncated
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        super().close(raise_if_closed=raise_if_closed)
        # PlayTableSimEnv.__del__ closes again and raises on the already-closed connection
        if hasattr(self._env, "ownsPhysicsClient"):
            self._env.ownsPhysicsClient = False


def calvin_env_config(root: str | Path) -> Path | None:
    """The env config a CALVIN dataset was recorded with, or ``None`` when it ships none.

    Looks for ``validation/.hydra/merged_config.yaml`` under ``root`` (a split's parent such as
    ``task_D_D``), beside it (``root`` is a split folder, ``task_D_D/training``), or in ``root``
    itself (``root`` is the ``validation`` folder).

    Args:
        root: a CALVIN dataset folder or one of its splits.

    Returns:
        The path of the ``merged_config.yaml``, or ``None``.
    """
    root = Path(root)
    for candidate in (root / "validation", root.parent / "validation", root):
        path = candidate / ".hydra" / "merged_config.yaml"
        if path.is_file():
            return path
    return None


def _compose_calvin_config(conf_dir: Path, overrides: list[str]):
    """Compose calvin_env's Hydra config, also from inside a running Hydra app."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    gh = GlobalHydra.instance()
    previous = gh.hydra if gh.is_initialized() else None
    if previous is not None:
        gh.clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir), version_base=None):
            return compose(config_name="config_data_collection", overrides=overrides)
    finally:
        if previous is not None:
            GlobalHydra.instance().clear()
            GlobalHydra.instance().initialize(previous)


class CalvinEnv(CalvinWrapper):
    """CALVIN env built from calvin_env's own Hydra config.

    Composes ``conf/config_data_collection.yaml`` of the installed ``calvin_env`` with
    ``cameras=static_and_gripper`` (no tactile sensor), ``env.show_gui=false`` and
    ``env.use_scene_info=true`` (the oracle needs it), then builds the task oracle from
    ``conf/tasks/new_playtable_tasks.yaml``.

    Rendering size. The CALVIN datasets hold frames rendered at the cameras' own sizes (static
    200 px, gripper 84 px); :func:`~edar_rl.data.calvin.convert_calvin` resizes them with
    :func:`resize_view`. ``render_size="native"`` (default) renders at those sizes and resizes
    the same way, so a policy trained on a converted dataset sees the same pixels here;
    ``"target"`` renders at ``image_size`` directly (cheaper, but the pixels differ from the
    converted dataset's). Measured at 64 px on the first 8 chains' initial scenes: ``"target"``
    differs from ``"native"`` by 10.0 / 7.1 of 255 on average (static / gripper) and renders
    7.6 instead of 5.8 view pairs per second (CPU TinyRenderer, one thread, loaded 2-core machine).

    Args:
        subtask: the first subtask (see :data:`CALVIN_INSTRUCTIONS`), or ``None`` for free play.

    Keyword Args:
        env_config (str or Path, optional): the env config a CALVIN dataset was recorded with,
            ``<dataset>/validation/.hydra/merged_config.yaml`` (see :func:`calvin_env_config`):
            the official evaluation builds its env from it (``calvin_env``'s ``get_env``). Only
            the cameras of ``camera_names`` are kept (no tactile sensor), the GUI is off and the
            scene info on. ``None`` composes calvin_env's own ``config_data_collection.yaml``.
        scene (str, optional): a scene config of calvin_env (``"calvin_scene_D"`` is the ABCD->D
            evaluation scene); replaces ``env_config``'s scene when both are given. Defaults to
            ``"calvin_scene_D"`` without ``env_config``.
        conf_dir (str or Path, optional): calvin_env's ``conf`` folder. Defaults to the one next to
            the installed package.
        use_egl (bool): pybullet's EGL renderer (GPU/Mesa) instead of its CPU TinyRenderer.
            Defaults to ``False`` (works everywhere).
        render_size ("native" | "target"): render at the cameras' dataset sizes and resize (see
            above), or at ``image_size``. Defaults to ``"native"``.
        overrides (list of str): extra Hydra overrides.
        seed (int, optional): the simulator seed.
        **kwargs: see :class:`CalvinWrapper`.

    Raises:
        ImportError: ``calvin_env`` is not installed (the message gives the install line).
    """

    def __init__(
        self,
        subtask: str | None = None,
        *,
        env_config: str | Path | None = None,
        scene: str | None = None,
        conf_dir: str | Path | None = None,
        use_egl: bool = False,
        overrides: Sequence[str] = (),
        seed: int | None = None,
        render_size: Literal["native", "target"] = "native",
        **kwargs,
    ):
        _require_calvin()
        if render_size not in ("native", "target"):
            raise ValueError(f"render_size must be 'native' or 'target', got {render_size!r}.")
        self._build_args = dict(
            scene=scene, conf_dir=conf_dir, use_egl=use_egl, overrides=list(overrides), seed=seed,
            render_size=render_size, env_config=None if env_config is None else str(env_config),
        )
        super().__init__(subtask=subtask, **kwargs)

    def _check_kwargs(self, kwargs: dict):
        if "env" in kwargs:
            raise TypeError("CalvinEnv builds its simulator: use CalvinWrapper(env) to wrap one.")

    def _build_env(self):  # type: ignore[override]
        import calvin_env
        import hydra

        args = self._build_args
        # calvin_env.__path__, not __file__: the latter is None when a namespace package shadows it
        package_dir = Path(next(iter(calvin_env.__path__)))
        conf_dir = Path(args["conf_dir"]) if args["conf_dir"] is not None else package_dir.parent / "conf"
        if not (conf_dir / "config_data_collection.yaml").exists():
            raise FileNotFoundError(
                f"calvin_env's config folder was not found at {conf_dir}: install calvin_env editable from "
                f"its clone ({CALVIN_INSTALL}) or pass conf_dir=<clone>/conf."
            )
        s = self.image_size
        common = [
            "use_vr=false",
            "env.show_gui=false",
            "env.use_scene_info=true",
            f"env.use_egl={str(bool(args['use_egl'])).lower()}",
        ]
        if args["render_size"] == "target":
            common += [f"cameras.{cam}.{side}={s}" for cam in self.camera_names for side in ("width", "height")]
        if args["seed"] is not None:
            common.append(f"env.seed={int(args['seed'])}")
        common += args["overrides"]
        if args["env_config"] is None:
            scene = args["scene"] or "calvin_scene_D"
            cfg = _compose_calvin_config(conf_dir, ["cameras=static_and_gripper", f"scene={scene}", *common])
        else:
            cfg = self._load_env_config(Path(args["env_config"]), conf_dir, common)
        env = hydra.utils.instantiate(cfg.env, show_gui=False, use_vr=False, use_scene_info=True)
        if self.task_oracle is None:
            tasks = cfg.get("tasks") or _compose_calvin_config(conf_dir, ["cameras=no_cameras"]).tasks
            self.task_oracle = hydra.utils.instantiate(tasks)
        return super()._build_env(env)

    def _load_env_config(self, path: Path, conf_dir: Path, overrides: list[str]):
        """A dataset's ``merged_config.yaml`` as the official ``get_env`` reads it, with our overrides."""
        from omegaconf import OmegaConf, open_dict

        if not path.is_file():
            raise FileNotFoundError(
                f"CALVIN env config {path} not found: pass <dataset>/validation/.hydra/merged_config.yaml "
                "(CALVIN splits ship it), or env_config=None for calvin_env's default config."
            )
        cfg = OmegaConf.load(path)
        with open_dict(cfg):
            cameras = cfg.get("cameras") or {}
            missing = [c for c in self.camera_names if c not in cameras]
            if missing:
                raise ValueError(f"{path} has no camera(s) {missing}; its cameras: {sorted(cameras)}.")
            for name in [c for c in cameras if c not in self.camera_names]:
                del cfg.cameras[name]  # the tactile sensor needs tacto; we render only camera_names
            data_path = str(cfg.get("data_path", "data"))
            if Path(data_path).is_absolute() and not Path(data_path).exists():
                cfg.data_path = "data"  # the recording machine's path: calvin_env's own data instead
            if self._build_args["scene"] is not None:
                cfg.scene = OmegaConf.load(conf_dir / "scene" / f"{self._build_args['scene']}.yaml")
            cfg.merge_with_dotlist(overrides)
        return cfg
