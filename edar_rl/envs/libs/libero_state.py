"""LIBERO's privileged observation: one fixed-size layout for every task of every suite.

LIBERO's own simulator state (what the initial-state files hold) is the task's flattened MuJoCo
state: its size and its layout change with the scene (110 values for one LIBERO-Object scene,
other sizes elsewhere), so it cannot be the input of a multi-task policy. The privileged
observation here reads, from the simulator, what the task's BDDL goal is about: the robot, and
for each goal predicate (a *stage*) the object it moves and the place it must reach, in one
layout of :data:`LIBERO_PRIVILEGED_DIM` values whatever the scene::

    [0:8]           robot: end-effector position (3), axis-angle (3), gripper joints (2) — the 8-d state
    stage k = 0, 1, 2 (offset o = 8 + 14 k), the goal's k-th predicate:
    [o+0:o+3]       position of the predicate's first argument (the object moved, or the fixture switched)
    [o+3:o+9]       its orientation: the first two columns of its rotation matrix (the body's x and y axes
                    in the world frame, 3 + 3)
    [o+9:o+12]      position of the second argument (the target: an object body or a region site);
                    zeros for a one-argument predicate (open / close / turnon / turnoff)
    [o+12]          one-argument predicates: the first joint position of the articulated object (the
                    drawer's slide, the stove's knob); 0 otherwise
    [o+13]          1 when the goal has a k-th predicate, 0 for a padding stage (all its values 0)

Positions are in the world frame, in metres; bodies are read at ``body_xpos`` / ``body_xmat``,
region sites at ``site_xpos`` / ``site_xmat`` (the same poses LIBERO's own predicates test). The
orientation is two rotation-matrix columns rather than a quaternion: a quaternion's sign must be
chosen (``q`` and ``-q`` are one rotation), and several LIBERO objects rest at ``w`` of about 0 (read
from the simulator: the alphabet-soup can of LIBERO-Object's task 0, ``w`` = 0.002; both moka pots of
LIBERO-10's task 8, ``w`` = 0), where any such choice jumps between two far-apart values under a tilt
of a fraction of a degree; the two columns are continuous in the rotation (Zhou et al., 2019,
*On the Continuity of Rotation Representations in Neural Networks*).
:data:`LIBERO_MAX_GOAL_STAGES` is 3: the longest goal of the five suites (LIBERO-10's task 8:
two moka pots on the stove, then the stove on); 79 of LIBERO-90's tasks and every task of
LIBERO-Spatial / Object / Goal have one predicate. :data:`LIBERO_PRIVILEGED_SEGMENTS` cuts the
layout into one context token per entity (the robot; each stage's object, and its target with
the joint and the flag), as :data:`~edar_rl.vision.METAWORLD_STATE_SEGMENTS` does for Meta-World.

**A departure from the benchmark** (as Meta-World's ``sim_state`` context is): LIBERO's policies
see two camera views; this observation hands the policy the goal's objects and targets, which
the views show only as pixels. It exists so that the controlled comparison runs on 2 CPU cores,
where rendering two 128-px views per step costs most of the time.

This module needs no simulator (the layout and its checks are tested in the main environment);
:func:`read_privileged_state` reads a LIBERO robosuite env.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from edar_rl.errors import UserValueError

__all__ = [
    "LIBERO_MAX_GOAL_STAGES",
    "LIBERO_PROPRIO_DIM",
    "LIBERO_STAGE_DIM",
    "LIBERO_PRIVILEGED_DIM",
    "LIBERO_PRIVILEGED_SEGMENTS",
    "GoalStage",
    "StageReading",
    "goal_stages",
    "pack_privileged_state",
    "read_privileged_state",
    "check_privileged_state",
]

#: Goal predicates the layout holds (the longest goal of the five suites: LIBERO-10's task 8).
LIBERO_MAX_GOAL_STAGES = 3
#: The robot's part: the 8-d state of the LeRobot LIBERO datasets.
LIBERO_PROPRIO_DIM = 8
#: Values per stage: object position (3) and rotation (6), target position (3), joint (1), flag (1).
LIBERO_STAGE_DIM = 14
#: Width of the privileged observation (50).
LIBERO_PRIVILEGED_DIM = LIBERO_PROPRIO_DIM + LIBERO_MAX_GOAL_STAGES * LIBERO_STAGE_DIM
#: One token per entity: the robot, then per stage its object (pose) and its target (position, joint, flag).
LIBERO_PRIVILEGED_SEGMENTS: tuple[tuple[int, int], ...] = ((0, LIBERO_PROPRIO_DIM),) + tuple(
    seg
    for k in range(LIBERO_MAX_GOAL_STAGES)
    for o in [LIBERO_PROPRIO_DIM + k * LIBERO_STAGE_DIM]
    for seg in ((o, o + 9), (o + 9, o + LIBERO_STAGE_DIM))
)


@dataclass(frozen=True)
class GoalStage:
    """One predicate of a BDDL goal: ``subject`` (an object body or a region site) and ``target`` (``None`` for
    one-argument predicates)."""

    predicate: str
    subject: str
    target: str | None


@dataclass(frozen=True)
class StageReading:
    """What the simulator says about one stage: the subject's position ``(3,)`` and rotation matrix ``(3, 3)`` (body
    to world), the target's position ``(3,)`` (``None``: no target) and the subject's first joint (``None``: none read)."""

    position: np.ndarray
    rotation: np.ndarray
    target: np.ndarray | None = None
    joint: float | None = None


def goal_stages(goal_state: Sequence[Sequence[str]], *, task: str = "the task") -> list[GoalStage]:
    """The stages of a BDDL goal (``parsed_problem["goal_state"]``), in order.

    Raises:
        UserValueError: no predicate, a predicate with other than one or two arguments, or more than
            :data:`LIBERO_MAX_GOAL_STAGES` predicates.
    """
    stages = []
    for pred in goal_state:
        if len(pred) not in (2, 3):
            raise UserValueError(f"{task}: goal predicate {list(pred)} has {len(pred) - 1} arguments; the privileged "
                                 "LIBERO observation reads predicates of one or two",
                                 hint="use the images context (context=images) for this task")
        stages.append(GoalStage(str(pred[0]).lower(), str(pred[1]), str(pred[2]) if len(pred) == 3 else None))
    if not stages:
        raise UserValueError(f"{task}: the goal has no predicate", hint="pass a LIBERO task with a BDDL goal")
    if len(stages) > LIBERO_MAX_GOAL_STAGES:
        raise UserValueError(f"{task}: the goal has {len(stages)} predicates, the privileged LIBERO observation holds "
                             f"{LIBERO_MAX_GOAL_STAGES}", hint="use the images context (context=images) for this task")
    return stages


def pack_privileged_state(proprio: np.ndarray, stages: Sequence[StageReading]) -> np.ndarray:
    """The ``(LIBERO_PRIVILEGED_DIM,)`` float32 observation of the layout in the module docstring.

    Args:
        proprio: the 8-d robot state (end-effector position, axis-angle, gripper joints).
        stages: one reading per goal predicate, at most :data:`LIBERO_MAX_GOAL_STAGES`; the rest is padding.

    Raises:
        UserValueError: a part of the wrong size, or too many stages.
    """
    proprio = np.asarray(proprio, dtype=np.float64).reshape(-1)
    if proprio.shape != (LIBERO_PROPRIO_DIM,):
        raise UserValueError(f"the privileged LIBERO observation takes the {LIBERO_PROPRIO_DIM}-d robot state, got "
                             f"{proprio.shape[0]} values", hint="pass eef position, eef axis-angle and the 2 gripper joints")
    if len(stages) > LIBERO_MAX_GOAL_STAGES:
        raise UserValueError(f"{len(stages)} goal stages, the privileged LIBERO observation holds "
                             f"{LIBERO_MAX_GOAL_STAGES}", hint="use the images context for this task")
    out = np.zeros(LIBERO_PRIVILEGED_DIM, dtype=np.float64)
    out[:LIBERO_PROPRIO_DIM] = proprio
    for k, s in enumerate(stages):
        o = LIBERO_PROPRIO_DIM + k * LIBERO_STAGE_DIM
        rot = np.asarray(s.rotation, dtype=np.float64)
        pos = np.asarray(s.position, dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or rot.size != 9:
            raise UserValueError(f"goal stage {k}: a position of {pos.size} values and a rotation of {rot.size}",
                                 hint="pass a 3-d position and a 3 x 3 rotation matrix")
        out[o:o + 3] = pos
        out[o + 3:o + 9] = rot.reshape(3, 3)[:, :2].T.reshape(6)  # the x axis, then the y axis
        if s.target is not None:
            out[o + 9:o + 12] = np.asarray(s.target, dtype=np.float64).reshape(3)
        out[o + 12] = 0.0 if s.joint is None else float(s.joint)
        out[o + 13] = 1.0
    return out.astype(np.float32)


def _pose(env: Any, name: str, task: str) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation matrix of an object body or a region site of a LIBERO scene."""
    data = env.sim.data
    if name in env.obj_body_id:
        i = env.obj_body_id[name]
        return np.array(data.body_xpos[i]), np.array(data.body_xmat[i]).reshape(3, 3)
    try:
        return np.array(data.get_site_xpos(name)), np.array(data.get_site_xmat(name)).reshape(3, 3)
    except (ValueError, KeyError):
        raise UserValueError(f"{task}: the goal names {name!r}, which is neither an object nor a region site of the "
                             "scene", hint="use the images context (context=images) for this task") from None


def _first_joint(env: Any, name: str) -> float | None:
    """The first joint position of an articulated object (a region's parent fixture for a site), ``None`` without one."""
    if name in getattr(env, "object_sites_dict", {}):
        joints = list(getattr(env.object_sites_dict[name], "joints", []) or [])
    else:
        obj = env.get_object(name) if hasattr(env, "get_object") else None
        joints = list(getattr(obj, "joints", []) or []) if obj is not None else []
    if not joints:
        return None
    return float(env.sim.data.qpos[env.sim.model.get_joint_qpos_addr(joints[0])])


def read_privileged_state(env: Any, proprio: np.ndarray, stages: Sequence[GoalStage] | None = None,
                          *, task: str = "the task") -> np.ndarray:
    """The privileged observation of a LIBERO scene now.

    Args:
        env: the task's robosuite env (:attr:`~edar_rl.envs.libs.libero.LiberoEnv.robosuite_env`): its ``sim``,
            ``obj_body_id``, ``object_sites_dict`` and ``parsed_problem`` are read.
        proprio: the 8-d robot state of the same step.
        stages: the goal's stages (default: parsed from ``env.parsed_problem``; pass them to parse once).
        task: how the task is named in errors.
    """
    if stages is None:
        stages = goal_stages(env.parsed_problem["goal_state"], task=task)
    readings = []
    for s in stages:
        pos, rot = _pose(env, s.subject, task)
        target = None if s.target is None else _pose(env, s.target, task)[0]
        readings.append(StageReading(pos, rot, target, _first_joint(env, s.subject) if s.target is None else None))
    return pack_privileged_state(proprio, readings)


def check_privileged_state(dim: int, *, where: str) -> None:
    """Refuse a simulator state that is not the privileged LIBERO layout (one line: what it is, what to do).

    Args:
        dim: the width of the state (a dataset's ``sim_state_dim``, an agent's statistics).
        where: how its owner is named in the message.

    Raises:
        UserValueError: ``dim`` is not :data:`LIBERO_PRIVILEGED_DIM`.
    """
    if int(dim) != LIBERO_PRIVILEGED_DIM:
        what = "no simulator state" if int(dim) <= 0 else f"a {int(dim)}-d simulator state"
        raise UserValueError(
            f"{where} holds {what}, not LIBERO's {LIBERO_PRIVILEGED_DIM}-d privileged observation (the flattened MuJoCo "
            "state changes size and layout with the scene)",
            hint="collect the dataset with edar-rl collect benchmark=libero sim_state=privileged (the default), or use "
            "context=images")
