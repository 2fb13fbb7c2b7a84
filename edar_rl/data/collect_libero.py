"""Collect scripted LIBERO demonstrations into an edar_rl dataset.

Command (inside ``.venv-libero``; the recipe ``recipes/collect.py`` behind it)::

    edar-rl collect benchmark=libero "suites=[libero_object]" episodes_per_task=20 out_dir=data/libero_object
    edar-rl collect benchmark=libero "suites=[libero_spatial]" "tasks=[0,3]" render=false out_dir=data/spatial_state

The machinery is the Meta-World collector's (:func:`~edar_rl.data.collect.collect_sharded`: one shard
per task, in parallel over processes, resumable, atomic, merged in task order, the expert's success
per task in ``meta.json`` and ``<out>/collection.md``); what is LIBERO's:

- the work items are ``"<suite>/<task_id>"`` (:func:`libero_tasks`, the names ``edar-rl evaluate
  benchmark=libero`` reports), checked before anything starts: an unknown suite, a task index out of
  range, and a task whose goal the expert cannot do (:func:`check_collectable`) are one-line errors;
- each episode runs :class:`~edar_rl.envs.libs.libero.LiberoEnv` (the evaluation env: initial state
  ``(first_init_state + attempt) % 50`` of the suite's fixed ones, 10 no-op settle steps, the suite's step limit, success
  by the task's own predicate) with :class:`~edar_rl.envs.libs.libero_experts.LiberoPickPlaceExpert`
  acting, as ``benchmarks/libero_experts.py`` drives it; attempt ``a`` of a task is seeded from
  ``(seed, suite, task_id, a)`` only, so the data do not depend on the number of workers;
- an episode ends at its first success plus ``steps_after_success`` clean expert steps; the
  teleoperation noise (:class:`~edar_rl.data.demo_noise.TeleopNoise`) moves the translation of the
  OSC delta actions only (clipped to [-1, 1]), so the gripper stays at -1 (open) / +1 (closed);
- the frames are what the evaluation env emits: ``IMAGE_KEY`` holds ``agentview`` and
  ``robot0_eye_in_hand`` upright, named after those cameras (as the converted LIBERO datasets are,
  :mod:`edar_rl.envs.cameras`), rendered with robosuite's own settings (``render_quality="default"``,
  what ``edar-rl evaluate`` renders for an agent); ``STATE_KEY`` the 8-d state (end-effector
  position, axis-angle, gripper joints); ``SIM_STATE_KEY`` the privileged observation of
  :mod:`~edar_rl.envs.libs.libero_state` (``sim_state="privileged"``, the default: the same 50 values
  for every task, what ``context=libero_state`` trains on), or the flattened MuJoCo state
  (``sim_state="mujoco"``), when every task collected has one size (the suites' scenes differ: mixing
  suites drops it, with a warning);
- the dataset's tasks are LIBERO's task names and its instructions the tasks' language (what the
  env's ``language_instruction`` and the LeRobot LIBERO datasets' task strings hold), ``fps`` 20,
  ``source`` and ``benchmark`` ``"libero"``.

``render=False`` writes a state-only dataset, several times faster (no rendering).
"""

from __future__ import annotations

import difflib
import importlib.util
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Literal

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from edar_rl.data.collect import ExpertCollection, _episode_seed, check_collection_args, collect_shard, collect_sharded
from edar_rl.errors import UserValueError
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["LiberoCollectConfig", "libero_tasks", "check_collectable", "collect_libero_demos"]

logger = logging.getLogger(__name__)

#: LIBERO's control frequency (its datasets' ``create_dataset.py``: control_freq=20).
LIBERO_FPS = 20.0
#: The views the evaluation env renders by default (:class:`~edar_rl.envs.libs.libero.LiberoEnv`).
LIBERO_VIEWS: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")


@dataclass
class LiberoCollectConfig(ExpertCollection):
    """Everything that determines a LIBERO collection's data (stored in ``meta.json``).

    ``tasks`` are ``"<suite>/<task_id>"``; ``max_episode_steps`` ``None`` is each suite's limit.
    """

    tasks: list[str]
    episodes_per_task: int
    image_size: int = 128
    camera_names: list[str] = field(default_factory=lambda: list(LIBERO_VIEWS))
    render: bool = True
    render_quality: Literal["fast", "default"] = "default"
    seed: int = 0
    keep_failed: bool = False
    max_attempts_per_task: int | None = None
    steps_after_success: int = 8
    max_episode_steps: int | None = None
    teleop_noise_scale: float = 0.0
    sim_state: bool = True
    #: what ``SIM_STATE_KEY`` holds: ``"privileged"`` (the fixed 50-d layout) or ``"mujoco"``
    sim_state_layout: Literal["privileged", "mujoco"] = "privileged"
    #: attempt ``a`` starts from initial state ``(first_init_state + a) % 50``
    first_init_state: int = 0


def _suites_and_limits() -> tuple[dict[str, int], dict[str, int]]:
    from edar_rl.envs.libs.libero import LIBERO_MAX_STEPS, LIBERO_NUM_TASKS
    from edar_rl.eval.libero import _NUM_TASKS

    return dict(LIBERO_MAX_STEPS), {s: _NUM_TASKS.get(s, LIBERO_NUM_TASKS) for s in LIBERO_MAX_STEPS}


def libero_tasks(suites: Sequence[str], task_ids: Sequence[int] | None = None) -> list[str]:
    """The work items ``"<suite>/<task_id>"`` of ``suites`` (all their tasks, or ``task_ids`` of each).

    Needs no simulator: the suites are those with a published step limit
    (:data:`~edar_rl.envs.libs.libero.LIBERO_MAX_STEPS`).

    Raises:
        UserValueError: no suite, an unknown suite (the closest one suggested), or a task index out of range.

    Examples:
        >>> libero_tasks(["libero_object"], [0, 3])
        ['libero_object/0', 'libero_object/3']
    """
    from edar_rl.eval.libero import libero_task_name

    _, num_tasks = _suites_and_limits()
    if isinstance(suites, str):
        suites = [suites]
    if not list(suites):
        raise UserValueError("suites is empty", hint=f"name one or more LIBERO suites of {sorted(num_tasks)}")
    out = []
    for suite in suites:
        if suite not in num_tasks:
            close = difflib.get_close_matches(str(suite), list(num_tasks), n=1)
            guess = f"did you mean {close[0]!r}? " if close else ""
            raise UserValueError(f"unknown LIBERO suite {suite!r} in suites",
                                 hint=f"{guess}the suites: {sorted(num_tasks)}")
        n = num_tasks[suite]
        for tid in range(n) if task_ids is None else task_ids:
            if isinstance(tid, bool) or not isinstance(tid, int):
                raise UserValueError(f"tasks: {tid!r} is not a task index (benchmark=libero takes the indices of every "
                                     "suite's tasks)", hint=f"pass e.g. tasks=[0,3] with suites=[{suite}]")
            if not 0 <= tid < n:
                raise UserValueError(f"tasks: task {tid} is out of range for {suite}",
                                     hint=f"pass task indices in [0, {n - 1}], or leave tasks unset for all {n}")
            out.append(libero_task_name(suite, tid))
    return list(dict.fromkeys(out))


def _expert_refuses(goal_state: Sequence[Sequence[str]]) -> UserValueError | None:
    """The expert's refusal of a goal (its constructor raises it), ``None`` when it takes the goal."""
    from edar_rl.envs.libs.libero_experts import LiberoPickPlaceExpert

    try:
        # a stand-in with the parsed goal only: whatever else the expert reads at construction is checked
        # by the real episode, in the worker
        LiberoPickPlaceExpert(SimpleNamespace(parsed_problem={"goal_state": goal_state}))
    except UserValueError as err:
        return err
    except Exception:  # noqa: BLE001 - the stand-in lacks the simulator: the goal itself was not refused
        return None
    return None


def check_collectable(
    tasks: Sequence[str],
    goal_of: Callable[[str], Sequence[Sequence[str]]],
    instruction_of: Callable[[str], str] = lambda task: task,
) -> None:
    """Refuse a task whose goal the scripted expert cannot do, naming the suite's tasks it can.

    Args:
        tasks: ``"<suite>/<task_id>"`` work items.
        goal_of: ``task -> its BDDL goal`` (``parsed_problem["goal_state"]``).
        instruction_of: ``task -> its instruction``, for the message.

    Raises:
        UserValueError: one line: the task, its instruction, why, and the collectable tasks of its suite.
    """
    from edar_rl.eval.libero import libero_task_name, parse_libero_task

    _, num_tasks = _suites_and_limits()
    for task in tasks:
        err = _expert_refuses(goal_of(task))
        if err is None:
            continue
        suite, _ = parse_libero_task(task)
        ok = [i for i in range(num_tasks[suite]) if _expert_refuses(goal_of(libero_task_name(suite, i))) is None]
        hint = (f"the scripted expert collects tasks {ok} of {suite}: pass tasks=[{','.join(map(str, ok))}] "
                f"(or leave {suite} out)" if ok else f"the scripted expert collects no task of {suite}: leave it out")
        raise UserValueError(f"{task} ({instruction_of(task)!r}): {err.what.rstrip('.')}", hint=hint)


def _require_libero() -> None:
    from edar_rl.envs.libs.libero import LIBERO_INSTALL

    if importlib.util.find_spec("libero") is None:
        raise UserValueError("benchmark=libero needs LIBERO, which is not installed in this environment",
                             hint=f"install it into {LIBERO_INSTALL}")


def _libero_task(task: str):
    """LIBERO's ``Task`` record (name, language, BDDL file) of ``"<suite>/<task_id>"``."""
    from libero.libero import benchmark

    from edar_rl.envs.libs.libero import _ensure_libero_config
    from edar_rl.eval.libero import parse_libero_task

    _ensure_libero_config()
    suite, tid = parse_libero_task(task)
    return benchmark.get_benchmark_dict()[suite]().get_task(tid)


def _libero_goal(task: str) -> list:
    from libero.libero import get_libero_path
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    t = _libero_task(task)
    return robosuite_parse_problem(f"{get_libero_path('bddl_files')}/{t.problem_folder}/{t.bddl_file}")["goal_state"]


def _sim_state_size(task: str) -> int:
    from libero.libero import benchmark

    from edar_rl.eval.libero import parse_libero_task

    suite, tid = parse_libero_task(task)
    # the initial-state files hold the flattened MuJoCo state the env's SIM_STATE_KEY emits
    return int(benchmark.get_benchmark_dict()[suite]().get_task_init_states(tid).shape[-1])


def _run_libero_episode(env, task: str, attempt: int, cfg: LiberoCollectConfig) -> tuple[TensorDict, bool]:
    """One expert episode from initial state ``(first_init_state + attempt) % 50`` -> (frames [L], success)."""
    from edar_rl.envs.libs.libero_experts import LiberoPickPlaceExpert

    ep_seed = _episode_seed(cfg.seed, task, attempt)
    env.set_seed(ep_seed)
    noise = cfg.teleop_noise.start(torch.Generator().manual_seed(ep_seed))
    env.set_episode_index(cfg.first_init_state + attempt)
    td = env.reset()  # the initial state, then the settle steps
    # built after the reset, as benchmarks/libero_experts.py drives it
    expert = LiberoPickPlaceExpert(env.robosuite_env)
    keys = [STATE_KEY, ACTION_KEY, SUCCESS_KEY] + ([SIM_STATE_KEY] if cfg.sim_state else []) \
        + ([IMAGE_KEY] if cfg.render else [])
    frames, success, after = [], False, 0
    for step in range(env.max_episode_steps + cfg.steps_after_success):
        action = torch.as_tensor(expert(td[STATE_KEY][:3].numpy()), dtype=torch.float32)
        # the clean expert after success: the last frames show the solved scene, not a detour away from it
        td[ACTION_KEY] = action if success else noise(action)
        td = env.step(td)
        frames.append(td.select(*keys))  # the observation before the action, and the action
        if success:
            after += 1
        elif bool(td["next", SUCCESS_KEY]):
            success = True
        elif step + 1 >= env.max_episode_steps:
            break
        if success and after >= cfg.steps_after_success:
            break
        td = step_mdp(td)
    return torch.stack(frames), success


def _collect_libero_task(task: str, cfg: LiberoCollectConfig, shard_dir: Path, progress) -> dict[str, Any]:
    from edar_rl.envs.libs.libero import LiberoEnv
    from edar_rl.eval.libero import parse_libero_task

    suite, tid = parse_libero_task(task)
    # a tuple: the env dispatches list-valued arguments over its workers
    env = LiberoEnv(suite, tid, camera_names=tuple(cfg.camera_names), image_size=cfg.image_size,
                    render_quality=cfg.render_quality, max_episode_steps=cfg.max_episode_steps,
                    sim_state=cfg.sim_state_layout)
    env.set_render_images(cfg.render)  # off: the expert reads the simulator, not pixels
    return collect_shard(
        task, cfg, shard_dir, progress, env, lambda attempt: _run_libero_episode(env, task, attempt, cfg),
        name=_libero_task(task).name, instruction=str(env.instruction), views=cfg.camera_names, fps=LIBERO_FPS,
        source="libero", benchmark="libero",
    )


def collect_libero_demos(
    suites: str | Sequence[str],
    episodes_per_task: int,
    out_dir: str | Path,
    *,
    task_ids: Sequence[int] | None = None,
    image_size: int = 128,
    camera_names: Sequence[str] = LIBERO_VIEWS,
    render: bool = True,
    render_quality: Literal["fast", "default"] = "default",
    num_workers: int = 2,
    seed: int = 0,
    keep_failed: bool = False,
    max_attempts_per_task: int | None = None,
    steps_after_success: int = 8,
    max_episode_steps: int | None = None,
    teleop_noise_scale: float = 0.0,
    sim_state: Literal["privileged", "mujoco"] = "privileged",
    first_init_state: int = 0,
    keep_shards: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Collect scripted-expert demonstrations for LIBERO tasks (see the module docstring).

    Args:
        suites: suite names (``"libero_object"``, ``"libero_spatial"``...).
        episodes_per_task: episodes to keep per task.
        out_dir: the dataset directory to write.
        task_ids: the task indices of every suite to collect (default: all of them).
        image_size: square render size (the LIBERO datasets': 128).
        camera_names: the views, stacked in this order under ``IMAGE_KEY`` (LIBERO cameras).
        render: store images (``False``: state-only dataset, much faster).
        render_quality: ``"default"``: robosuite's settings, what the evaluation renders an agent
            with; ``"fast"``: no MSAA, shadows or reflections (about 2x faster, other pixels).
        num_workers: processes, one task per job; ``0`` or ``1`` collects in this process.
        seed: the collection seed.
        keep_failed: keep episodes in which the expert failed (flagged ``success=False``).
        max_attempts_per_task: episodes tried per task at most (default ``2 * episodes_per_task``).
        steps_after_success: expert steps recorded after the first success.
        max_episode_steps: the step limit (default: the suite's, :data:`~edar_rl.envs.libs.libero.LIBERO_MAX_STEPS`).
        teleop_noise_scale: teleoperation-style perturbations of the expert's translation
            (:class:`~edar_rl.data.demo_noise.TeleopNoise` at this scale); ``0``: clean.
        sim_state: what ``SIM_STATE_KEY`` stores: ``"privileged"`` (default; the fixed-size layout of
            :mod:`~edar_rl.envs.libs.libero_state`, the same for every task) or ``"mujoco"`` (the flattened
            MuJoCo state; dropped, with a warning, when the tasks' sizes differ).
        first_init_state: attempt ``a`` of a task starts from initial state ``(first_init_state + a) % 50``;
            a value past the states an evaluation uses keeps the demonstrations' states out of it.
        keep_shards: keep ``<out_dir>.shards`` after the merge.
        overwrite: replace an existing ``out_dir``.
        progress: show a tqdm progress bar over kept episodes.

    Returns:
        ``out_dir``.

    Raises:
        UserValueError: an unknown suite, a task index out of range, a task the expert cannot do,
            a view no LIBERO camera renders, an unknown ``sim_state``, a ``first_init_state`` outside
            [0, 49], LIBERO not installed (with its install line).

    Examples:
        >>> collect_libero_demos(["libero_object"], 20, "data/libero_object", num_workers=2)  # doctest: +SKIP
    """
    from edar_rl.envs.cameras import check_views

    tasks = libero_tasks(suites, None if task_ids is None else list(task_ids))
    check_collection_args(episodes_per_task, out_dir, overwrite)
    check_views("libero", list(camera_names), where="camera_names")
    if render_quality not in ("fast", "default"):
        raise UserValueError(f"render_quality={render_quality!r} is not 'fast' or 'default'",
                             hint="pass default (the evaluation's renders) or fast")
    if sim_state not in ("privileged", "mujoco"):
        raise UserValueError(f"sim_state={sim_state!r} is not a LIBERO simulator state",
                             hint="pass privileged (the fixed 50-d layout, the default) or mujoco (the flattened "
                             "MuJoCo state of each scene)")
    from edar_rl.envs.libs.libero import LIBERO_NUM_INIT_STATES

    if isinstance(first_init_state, bool) or not 0 <= int(first_init_state) < LIBERO_NUM_INIT_STATES:
        raise UserValueError(f"first_init_state={first_init_state} is out of range",
                             hint=f"pass an initial-state index in [0, {LIBERO_NUM_INIT_STATES - 1}]")
    _require_libero()
    check_collectable(tasks, _libero_goal, lambda t: _libero_task(t).language)
    keep_sim = True
    if sim_state == "mujoco":
        sizes = {t: _sim_state_size(t) for t in tasks}
        keep_sim = len(set(sizes.values())) == 1
    if not keep_sim:
        logger.warning("The tasks' simulator states differ in size (%s): the dataset stores none (collect one suite "
                       "per dataset to keep it).", sorted(set(sizes.values())))
    cfg = LiberoCollectConfig(
        tasks=tasks,
        episodes_per_task=int(episodes_per_task),
        image_size=int(image_size),
        camera_names=list(camera_names),
        render=bool(render),
        render_quality=render_quality,
        seed=int(seed),
        keep_failed=bool(keep_failed),
        max_attempts_per_task=max_attempts_per_task,
        steps_after_success=int(steps_after_success),
        max_episode_steps=None if max_episode_steps is None else int(max_episode_steps),
        teleop_noise_scale=float(teleop_noise_scale),
        sim_state=keep_sim,
        sim_state_layout=sim_state,
        first_init_state=int(first_init_state),
    )
    return collect_sharded(cfg, _collect_libero_task, out_dir, fps=LIBERO_FPS, source="libero",
                           num_workers=num_workers, keep_shards=keep_shards, overwrite=overwrite, progress=progress)
