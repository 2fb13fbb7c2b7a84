"""Scripted LIBERO experts: pick-and-place from the simulator's privileged object poses.

LIBERO (https://github.com/Lifelong-Robot-Learning/LIBERO) ships human demonstrations only, and
they cannot be downloaded on these machines; LIBERO-Object ("pick X and place it in the basket"),
LIBERO-Spatial ("pick the bowl ... and place it on the plate") and several LIBERO-10 tasks (two
such stages) are pick-and-place motions that a phase machine over the true object poses solves.
:class:`LiberoPickPlaceExpert` reads the task's goal from its BDDL problem
(``parsed_problem["goal_state"]``: ``("in", object, region)`` / ``("on", object, other)``), the
object and target positions from ``sim.data`` (``body_xpos`` of ``obj_body_id[name]``, or the
region's site), and emits the 7-d delta end-effector actions of LIBERO's OSC_POSE controller
(``output_max`` 5 cm per unit action, gripper ``-1`` open / ``+1`` closed) through the phases

    above the object -> down to it -> close -> lift -> carry above the target -> lower -> open -> up

for every stage in turn. The orientation is held (zero rotation), as LIBERO's gripper starts
pointing down. Measured success: ``benchmarks/RESULTS.md`` (the section on LIBERO experts).

Examples:
    >>> from edar_rl.envs.libs.libero import LiberoEnv  # doctest: +SKIP
    >>> env = LiberoEnv("libero_object", 0, image_size=64)
    >>> expert = LiberoPickPlaceExpert(env.robosuite_env)
    >>> td = env.reset()
    >>> td["action"] = torch.as_tensor(expert(td["observation", "state"][:3].numpy()), dtype=torch.float32)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from edar_rl.errors import UserValueError

__all__ = ["PickPlaceStage", "pick_place_stages", "LiberoPickPlaceExpert"]

#: Phases of one stage, in order.
PHASES: tuple[str, ...] = ("above", "down", "close", "lift", "carry", "lower", "open", "up")


@dataclass(frozen=True)
class PickPlaceStage:
    """Pick ``obj`` (an object body) and place it in / on ``target`` (an object body or a region site)."""

    obj: str
    target: str


def pick_place_stages(goal_state: Sequence[Sequence[str]]) -> list[PickPlaceStage]:
    """The pick-and-place stages of a BDDL goal, in order.

    Args:
        goal_state: ``parsed_problem["goal_state"]``, e.g. ``[["in", "ketchup_1", "basket_1_contain_region"]]``.

    Raises:
        UserValueError: a goal predicate other than ``in`` / ``on`` (opening a drawer, turning on
            the stove...), which this expert does not do.
    """
    stages = []
    for predicate in goal_state:
        name = str(predicate[0]).lower()
        if name not in ("in", "on") or len(predicate) != 3:
            raise UserValueError(f"goal {list(predicate)} is not a pick-and-place",
                                 hint="the scripted LIBERO expert solves goals of (in X region) and (on X Y) only")
        stages.append(PickPlaceStage(str(predicate[1]), str(predicate[2])))
    if not stages:
        raise UserValueError("the task's goal has no predicate", hint="pass a LIBERO task with a pick-and-place goal")
    return stages


class LiberoPickPlaceExpert:
    """A phase machine over a LIBERO task's pick-and-place stages (see the module docstring).

    Args:
        env: the robosuite env of a LIBERO task (:attr:`~edar_rl.envs.libs.libero.LiberoEnv.robosuite_env`,
            or ``ControlEnv(...).env``): its ``sim``, ``obj_body_id`` and ``parsed_problem`` are read.

    Keyword Args:
        gain (float): action per metre of position error (saturating at 1). Defaults to ``10``.
        lift_height (float): height of the carry above the higher of the object and the target
            (LIBERO's floor scenes sit at z = 0, its table scenes at z = 0.9). Defaults to ``0.25`` m.
        place_height (float): height above the target where the object is released. Defaults to ``0.10`` m.
        grasp_offset (float): height of the grasp relative to the object's origin. Defaults to ``-0.005`` m.
        close_steps / open_steps (int): steps the gripper is given to close / open. Defaults to ``15`` / ``10``.
        tolerance (float): position error that ends a motion phase. Defaults to ``0.01`` m.

    Examples:
        >>> expert = LiberoPickPlaceExpert(env.robosuite_env)  # doctest: +SKIP
        >>> action = expert(eef_pos)                            # (7,): delta position, zero rotation, gripper
    """

    def __init__(
        self,
        env: Any,
        *,
        gain: float = 10.0,
        lift_height: float = 0.25,
        place_height: float = 0.10,
        grasp_offset: float = -0.005,
        close_steps: int = 15,
        open_steps: int = 10,
        tolerance: float = 0.01,
    ) -> None:
        self.env = env
        self.stages = pick_place_stages(env.parsed_problem["goal_state"])
        self.gain, self.lift_height, self.place_height = float(gain), float(lift_height), float(place_height)
        self.grasp_offset, self.tolerance = float(grasp_offset), float(tolerance)
        self.close_steps, self.open_steps = int(close_steps), int(open_steps)
        self.reset()

    def reset(self) -> None:
        """Back to the first stage's first phase (call after each env reset)."""
        self.stage, self.phase, self.count = 0, 0, 0

    @property
    def done(self) -> bool:
        """Every stage has placed its object and moved up."""
        return self.stage >= len(self.stages)

    def position(self, name: str) -> np.ndarray:
        """World position of an object body or a site (a region such as ``basket_1_contain_region``)."""
        ids = self.env.obj_body_id
        if name in ids:
            return np.array(self.env.sim.data.body_xpos[ids[name]], dtype=np.float64)
        return np.array(self.env.sim.data.get_site_xpos(name), dtype=np.float64)

    def extent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds ``(low, high)`` of an object's collision geoms (its body and sub-bodies)."""
        model, data = self.env.sim.model._model, self.env.sim.data._data
        root = self.env.obj_body_id[name]
        corners = []
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T  # (8, 3)
        for g in range(model.ngeom):
            body = model.geom_bodyid[g]
            if model.body_rootid[body] != model.body_rootid[root] or not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue
            center, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
            rot = data.geom_xmat[g].reshape(3, 3)
            corners.append(data.geom_xpos[g] + (center + signs * half) @ rot.T)
        points = np.concatenate(corners) if corners else self.position(name)[None]
        return points.min(0), points.max(0)

    def grasp_point(self, name: str) -> np.ndarray:
        """Where the gripper closes on object ``name``: a bowl by its rim wall, anything else at its origin."""
        pos = self.position(name)
        if "bowl" not in name:
            return pos + np.array([0.0, 0.0, self.grasp_offset])
        low, high = self.extent(name)
        # the fingers close along the world y axis (the gripper points down): pinch the wall at +y
        center = (low + high) / 2
        return np.array([center[0], high[1] - 0.012, high[2] - 0.015])

    def _target(self, eef: np.ndarray, stage: PickPlaceStage) -> tuple[np.ndarray, float]:
        name = PHASES[self.phase]
        if self.phase == 0 and self.count == 0:
            # the carry height and the grasp point of this stage, fixed when it starts
            self._carry_z = max(self.position(stage.obj)[2], self.position(stage.target)[2]) + self.lift_height
            self._grasp = self.grasp_point(stage.obj) - self.position(stage.obj)
        if name in ("above", "down", "close"):
            grasp = self.position(stage.obj) + self._grasp
            z = grasp[2] + (0.10 if name == "above" else 0.0)
            return np.r_[grasp[:2], z], (-1.0 if name != "close" else 1.0)
        if name == "lift":
            return np.r_[eef[:2], self._carry_z], 1.0
        target = self.position(stage.target)
        if name == "carry":
            return np.r_[target[:2] + self._grasp[:2], self._carry_z], 1.0
        if name == "lower":
            return np.r_[target[:2] + self._grasp[:2], target[2] + self.place_height], 1.0
        if name == "open":
            return eef.copy(), -1.0
        return np.r_[eef[:2], self._carry_z], -1.0

    def _advance(self, err: np.ndarray, eef: np.ndarray) -> None:
        name, tol = PHASES[self.phase], self.tolerance
        xy = float(np.linalg.norm(err[:2]))
        finished = {
            "above": xy < tol and abs(err[2]) < 2 * tol,
            "down": (xy < tol and abs(err[2]) < tol) or self.count > 40,
            "close": self.count >= self.close_steps,
            "lift": eef[2] > self._carry_z - 3 * tol,
            "carry": xy < 1.5 * tol,
            "lower": abs(err[2]) < 1.5 * tol or self.count > 40,
            "open": self.count >= self.open_steps,
            "up": self.count >= 15,
        }[name]
        if finished:
            self.phase, self.count = self.phase + 1, 0
            if self.phase == len(PHASES):
                self.stage, self.phase = self.stage + 1, 0

    def __call__(self, eef_pos: np.ndarray) -> np.ndarray:
        """The next action for the end effector at ``eef_pos`` (``[3]``, world frame): ``[7]`` float64.

        After the last stage the arm holds still with the gripper open.
        """
        eef = np.asarray(eef_pos, dtype=np.float64)[:3]
        action = np.zeros(7)
        if self.done:
            action[6] = -1.0
            return action
        target, grip = self._target(eef, self.stages[self.stage])
        err = target - eef
        action[:3] = np.clip(self.gain * err, -1.0, 1.0)
        action[6] = grip
        self.count += 1
        self._advance(err, eef)
        return action
