"""Scripted LIBERO experts: pick-and-place from the simulator's privileged object poses.

LIBERO (https://github.com/Lifelong-Robot-Learning/LIBERO) ships human demonstrations only, and
they cannot be downloaded on these machines; LIBERO-Object ("pick X and place it in the basket"),
LIBERO-Spatial ("pick the bowl ... and place it on the plate") and several LIBERO-10 tasks (two
such stages) are pick-and-place motions that a phase machine over the true object poses solves.
:class:`LiberoPickPlaceExpert` reads the task's goal from its BDDL problem
(``parsed_problem["goal_state"]``: ``("in", object, region)`` / ``("on", object, other)``), the
object and target positions from ``sim.data`` (``body_xpos`` of ``obj_body_id[name]``, or the
region's site), the scene's collision geometry from ``sim.model`` (MuJoCo's per-geom ``geom_aabb``,
posed by ``geom_xmat``), and emits the 7-d delta end-effector actions of LIBERO's OSC_POSE controller
(``output_max`` 5 cm per unit of position and 0.5 rad per unit of rotation, an axis-angle in the
world frame; gripper ``-1`` open / ``+1`` closed) through the phases

    above the object (turning to the grasp yaw) -> down to it -> close -> lift -> carry above the target
    -> lower -> open -> up

for every stage in turn. When a stage starts it plans, from the geometry:

* **the grasp and its yaw.** The gripper points down (LIBERO's start orientation); its closing axis (the
  line between the finger pads) is turned about the world z to a yaw chosen by :func:`choose_grasp` over yaws 15 degrees apart:
  the object's footprint along the closing axis must fit the fully open gripper's opening between the
  pads (7.9 cm on the Panda) with 1.5 cm to spare, and the open gripper's collision geoms, lowered onto
  the grasp, must hit the fewest geoms of the other objects and fixtures that stand above the object's
  bottom; ties go to the smaller turn (so a lone can keeps the start yaw). Of a yaw and the same yaw
  turned by pi, the one within a quarter turn of the episode's first is commanded, so that two stages
  never wind the wrist to its joint limit. The cream-cheese box (8.1 x 4.3 cm) is gripped across
  its short side, and turned a further 15 degrees where a tall neighbour stands under the Panda hand,
  which is some 20 cm long along the closing axis. Objects are gripped at their origin, but no lower
  than keeps the fingertips ``tip_clearance`` above the object's bottom (the 1.8-cm cream-cheese box); a bowl is
  pinched by its rim wall, the closing axis radial, at the rim point (24 tried all round) whose gripper
  clears the scene, nearest the end effector among equals (in the open top drawer of LIBERO-Spatial's
  task 4 the +y rim put the outer finger on the drawer's front wall; the rim chosen is 30 to 90 degrees
  round from it). That orientation (the stage's start orientation turned about z to the
  yaw) is commanded every step of the stage, the carry and the release included, so the object keeps the offset it was grasped with.
* **the approach height:** the fingertips pass above whatever stands within the hand's reach of the
  object (a 13-cm milk carton 3 cm from the cream-cheese box in LIBERO-10's scene 2), and the move
  across to it keeps its height until above the grasp, so that leaving the basket after a first stage
  does not hook the fingers on its handle and drag it.
* **the carry height:** the carried object's bottom clears, by ``lift_height``, the highest geom near
  its straight path to the target (the target and the source's support included), rather than a fixed
  height above the higher end, which on top of the wooden cabinet was out of the arm's reach.

Without ``robots`` or a MuJoCo model (a kinematic stand-in) the orientation is held (zero rotation) and
objects are points. Measured success: ``benchmarks/RESULTS.md`` (the section on LIBERO experts).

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

__all__ = ["PickPlaceStage", "pick_place_stages", "footprint_width", "choose_grasp", "LiberoPickPlaceExpert"]

#: Phases of one stage, in order.
PHASES: tuple[str, ...] = ("above", "down", "close", "lift", "carry", "lower", "open", "up")
#: Corners of a unit box, ``(8, 3)``.
_SIGNS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
#: MuJoCo's ``mjGEOM_MESH``.
_MESH = 7
#: Grid over a unit box (4 per side, corners included), ``(64, 3)``: where a gripper geom is sampled.
_GRID = np.array(np.meshgrid(*[np.linspace(-1, 1, 4)] * 3)).reshape(3, -1).T


def _wrap_half_turn(angle: float | np.ndarray) -> float | np.ndarray:
    """An angle between two closing axes, in ``[-pi/2, pi/2)``: a parallel gripper is the same turned by pi."""
    return (np.asarray(angle) + np.pi / 2) % np.pi - np.pi / 2


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Boxes:
    """Oriented boxes in the world frame: ``center`` ``(K, 3)``, ``rot`` ``(K, 3, 3)`` (box to world), ``half`` ``(K, 3)``."""

    center: np.ndarray
    rot: np.ndarray
    half: np.ndarray

    def corners(self) -> np.ndarray:
        """``(K * 8, 3)`` world corners."""
        if not len(self.center):
            return np.zeros((0, 3))
        return (self.center[:, None] + np.einsum("kij,knj->kni", self.rot, _SIGNS[None] * self.half[:, None])).reshape(-1, 3)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``(N,)`` whether each of ``points`` ``(N, 3)`` lies in a box grown by ``margin``."""
        if not len(self.center):
            return np.zeros(len(points), dtype=bool)
        local = np.einsum("kji,knj->kni", self.rot, points[None] - self.center[:, None])  # (K, N, 3)
        return (np.abs(local) <= self.half[:, None] + margin).all(-1).any(0)


def footprint_width(points: np.ndarray, yaw: float) -> float:
    """Extent of ``points`` ``(N, >=2)`` along the horizontal direction ``(cos yaw, sin yaw)``: what the fingers must span."""
    proj = np.asarray(points)[:, :2] @ np.array([np.cos(yaw), np.sin(yaw)])
    return float(proj.max() - proj.min())


def choose_grasp(
    grasps: Sequence[tuple[np.ndarray, float]],
    current_yaw: float,
    *,
    object_points: np.ndarray | None = None,
    opening: float = np.inf,
    gripper_points: np.ndarray | None = None,
    obstacles: Boxes | None = None,
    margin: float = 0.005,
    fit_margin: float = 0.015,
    descent: Sequence[float] = (0.0, 0.04, 0.08),
) -> int:
    """Index of the best of ``grasps`` (grasp point ``(3,)``, closing-axis yaw) for a gripper whose axis is at ``current_yaw``.

    A grasp is feasible when the object's footprint along its closing axis (:func:`footprint_width` of
    ``object_points``) fits the ``opening`` less ``fit_margin`` (slack for the position error of the
    descent). Among the feasible ones, the one whose gripper, lowered onto it (``gripper_points``: the
    open gripper sampled, as offsets from the end effector at ``current_yaw``, turned about z and placed
    at the grasp point and at each ``descent`` above it), puts the fewest points inside ``obstacles``
    (grown by ``margin``); ties go to the smaller turn, then to the earlier grasp. With no feasible
    grasp, the one whose footprint is narrowest.

    Returns:
        int: the index into ``grasps``.
    """
    scores = []
    for point, yaw in grasps:
        turn = float(_wrap_half_turn(yaw - current_yaw))
        width = 0.0 if object_points is None else footprint_width(object_points, yaw)
        hits = 0
        if gripper_points is not None and obstacles is not None:
            placed = gripper_points @ _rot_z(turn).T
            hits = sum(int(obstacles.contains(placed + point + [0.0, 0.0, dz], margin).sum()) for dz in descent)
        fits = width <= opening - fit_margin
        scores.append((not fits, width if not fits else 0.0, hits, abs(turn)))
    return min(range(len(grasps)), key=scores.__getitem__)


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


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector ``(3,)`` of a rotation matrix (angles below pi)."""
    angle = float(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return axis / (2 * np.sin(angle)) * angle


class LiberoPickPlaceExpert:
    """A phase machine over a LIBERO task's pick-and-place stages (see the module docstring).

    Args:
        env: the robosuite env of a LIBERO task (:attr:`~edar_rl.envs.libs.libero.LiberoEnv.robosuite_env`,
            or ``ControlEnv(...).env``): its ``sim``, ``obj_body_id``, ``parsed_problem`` and ``robots[0]``
            (the end effector's orientation, the gripper's geoms) are read. Without ``robots`` or a
            MuJoCo model (a kinematic stand-in) the orientation is held and objects are points.

    Keyword Args:
        gain (float): action per metre of position error (saturating at 1). Defaults to ``10``.
        lift_height (float): clearance of the carried object's bottom over the highest thing near its
            straight path to the target (the target included). Defaults to ``0.05`` m.
        place_height (float): height above the target where the object is released. Defaults to ``0.10`` m.
        grasp_offset (float): height of the grasp relative to the object's origin. Defaults to ``-0.005`` m.
        close_steps / open_steps (int): steps the gripper is given to close / open. Defaults to ``15`` / ``10``.
        tip_clearance (float): least height of the fingertips over the grasped object's bottom. Defaults to
            ``0.004`` m.
        tolerance (float): position error that ends a motion phase. Defaults to ``0.01`` m.
        yaw_step (float): spacing of the grasp yaws tried. Defaults to ``pi / 12`` (15 degrees).

    Examples:
        >>> expert = LiberoPickPlaceExpert(env.robosuite_env)  # doctest: +SKIP
        >>> action = expert(eef_pos)                            # (7,): delta position, delta rotation, gripper
    """

    def __init__(
        self,
        env: Any,
        *,
        gain: float = 10.0,
        lift_height: float = 0.05,
        place_height: float = 0.10,
        grasp_offset: float = -0.005,
        close_steps: int = 15,
        open_steps: int = 10,
        tip_clearance: float = 0.004,
        tolerance: float = 0.01,
        yaw_step: float = np.pi / 12,
    ) -> None:
        self.env = env
        self.stages = pick_place_stages(env.parsed_problem["goal_state"])
        self.gain, self.lift_height, self.place_height = float(gain), float(lift_height), float(place_height)
        self.grasp_offset, self.tolerance, self.yaw_step = float(grasp_offset), float(tolerance), float(yaw_step)
        self.tip_clearance = float(tip_clearance)
        self.close_steps, self.open_steps = int(close_steps), int(open_steps)
        # the sim is read lazily: a namespace with the parsed goal alone can be checked for a refusal
        self._geometry = getattr(getattr(env, "sim", None), "model", None) is not None
        robots = getattr(env, "robots", None)
        self._robot = robots[0] if robots and self._geometry else None
        self.reset()

    def reset(self) -> None:
        """Back to the first stage's first phase (call after each env reset)."""
        self.stage, self.phase, self.count = 0, 0, 0
        self._start_yaw: float | None = None  # the gripper's closing-axis yaw when the first stage is planned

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

    # -- scene geometry ---------------------------------------------------------------------------

    def _boxes(self, geoms: np.ndarray) -> Boxes:
        """The collision boxes (MuJoCo's per-geom ``geom_aabb``, posed by ``geom_xmat``) of ``geoms``."""
        model, data = self.env.sim.model._model, self.env.sim.data._data
        rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
        center = data.geom_xpos[geoms] + np.einsum("kij,kj->ki", rot, model.geom_aabb[geoms, :3])
        return Boxes(center, rot, model.geom_aabb[geoms, 3:].copy())

    def _colliding(self) -> np.ndarray:
        model = self.env.sim.model._model
        return np.flatnonzero((model.geom_contype != 0) | (model.geom_conaffinity != 0))

    def _object_geoms(self, name: str) -> np.ndarray:
        model, geoms = self.env.sim.model._model, self._colliding()
        root = model.body_rootid[self.env.obj_body_id[name]]
        return geoms[model.body_rootid[model.geom_bodyid[geoms]] == root]

    def _scene_geoms(self, name: str) -> np.ndarray:
        """Collision geoms of everything but the robot and object ``name``."""
        model, geoms = self.env.sim.model._model, self._colliding()
        roots = model.body_rootid[model.geom_bodyid[geoms]]
        skip = [model.body_rootid[self.env.obj_body_id[name]]]
        if self._robot is not None:
            skip.append(model.body_rootid[model.site_bodyid[self._robot.eef_site_id]])
        return geoms[~np.isin(roots, skip)]

    def extent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds ``(low, high)`` of an object's collision geoms (its body and sub-bodies)."""
        if not self._geometry:
            return self.position(name), self.position(name)
        corners = self._boxes(self._object_geoms(name)).corners()
        points = corners if len(corners) else self.position(name)[None]
        return points.min(0), points.max(0)

    def _lowest(self, geoms: np.ndarray) -> float:
        """World height of the lowest point of ``geoms``: a mesh's vertices, other shapes' bounding boxes.

        A mesh's ``geom_aabb`` reaches ~4 mm below the Panda finger's own lowest vertex, too coarse for
        the clearance over the support of a 1.8-cm-high box.
        """
        model, data = self.env.sim.model._model, self.env.sim.data._data
        meshes = geoms[(model.geom_type[geoms] == _MESH) & (model.geom_dataid[geoms] >= 0)]
        others = self._boxes(np.setdiff1d(geoms, meshes)).corners()
        lows = [float(others[:, 2].min())] if len(others) else []
        for g in meshes:
            start, count = model.mesh_vertadr[model.geom_dataid[g]], model.mesh_vertnum[model.geom_dataid[g]]
            world = data.geom_xpos[g] + model.mesh_vert[start:start + count] @ data.geom_xmat[g].reshape(3, 3).T
            lows.append(float(world[:, 2].min()))
        return min(lows)

    def _gripper(self) -> tuple[float, float, np.ndarray, float]:
        """The open gripper now: closing-axis yaw, opening between the pads, points sampled over its
        collision geoms ``(M, 3)`` as offsets from the end effector, and the height of its lowest point
        under the end effector (negative)."""
        sim, gripper = self.env.sim, self._robot.gripper
        model = sim.model._model

        def pads(side: str) -> np.ndarray:
            ids = np.array([sim.model.geom_name2id(g) for g in gripper.important_geoms[f"{side}_fingerpad"]])
            return self._boxes(ids).corners()

        left, right = pads("left"), pads("right")
        axis = left.mean(0) - right.mean(0)
        axis /= np.linalg.norm(axis)
        # the opening when fully open (the pads now plus the fingers' travel left to their stops): after
        # LIBERO's 10 settle steps the Panda fingers are ~1 mm short of them, and those 2 mm decided whether
        # the cream-cheese box fitted the turned grasp that keeps the hand off the milk carton beside it
        joints = [sim.model.joint_name2id(j) for j in gripper.joints]
        travel = sum(float(np.abs(model.jnt_range[j]).max() - abs(sim.data.qpos[model.jnt_qposadr[j]])) for j in joints)
        opening = float((left @ axis).min() - (right @ axis).max()) + max(travel, 0.0)
        geoms = self._colliding()
        mine = [g for g in geoms if (sim.model.body_id2name(int(model.geom_bodyid[g])) or "").startswith(gripper.naming_prefix)]
        boxes = self._boxes(np.array(mine))
        points = (boxes.center[:, None] + np.einsum("kij,knj->kni", boxes.rot, _GRID[None] * boxes.half[:, None])).reshape(-1, 3)
        eef = np.asarray(sim.data.site_xpos[self._robot.eef_site_id])
        return float(np.arctan2(axis[1], axis[0])), opening, points - eef, self._lowest(np.array(mine)) - float(eef[2])

    def _eef_rot(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xmat[self._robot.eef_site_id]).reshape(3, 3)

    def _plan_grasp(self, stage: PickPlaceStage, eef: np.ndarray) -> None:
        """Fix this stage's grasp point (as an offset from the object), its yaw and the carry height."""
        obj = self.position(stage.obj)
        low, high = self.extent(stage.obj)
        self._rot = None
        if "bowl" in stage.obj:
            # a bowl is pinched by its rim wall, the closing axis radial: try the rim all round
            center, radius = (low + high) / 2, float(np.mean(high[:2] - low[:2])) / 2
            yaws = np.arange(0.0, 2 * np.pi, self.yaw_step)
            grasps = [(np.r_[center[:2] + (radius - 0.012) * np.array([np.cos(a), np.sin(a)]), high[2] - 0.015], a)
                      for a in yaws]
            grasps.sort(key=lambda g: float(np.linalg.norm(g[0][:2] - eef[:2])))
            points = None
        else:
            points = self._boxes(self._object_geoms(stage.obj)).corners() if self._geometry else None
            yaws = np.arange(-np.pi / 2, np.pi / 2, self.yaw_step)
            grasps = []
            # the pads may slide along the object (across the closing axis) while 1.5 cm of it stays
            # between them: off the centre, away from a neighbour, is tried after the centre
            for shift in (0.0, 0.015, -0.015, 0.03, -0.03):
                for a in yaws:
                    across = np.array([-np.sin(a), np.cos(a)])
                    if shift and (points is None or abs(shift) > footprint_width(points, a + np.pi / 2) / 2 - 0.015):
                        continue
                    grasps.append((obj + np.r_[shift * across, self.grasp_offset], a))
        self._above = 0.10
        if self._robot is None:
            best = min(range(len(grasps)), key=lambda i: abs(float(_wrap_half_turn(grasps[i][1]))))
            point = grasps[best][0]
        else:
            yaw, opening, gripper, tip = self._gripper()
            # the fingertips stay `tip_clearance` above the object's bottom (its support): the 1.8-cm-high
            # cream-cheese box, gripped 5 mm under its origin, put the fingertips into the table, whose
            # friction held the fingers open
            floor = float(low[2]) - tip + self.tip_clearance
            grasps = [(np.r_[p[:2], max(float(p[2]), floor)], a) for p, a in grasps]
            scene = self._scene_geoms(stage.obj)
            boxes = self._boxes(scene)
            # obstacles: what stands above the object's bottom within the gripper's reach (not its support)
            corners = boxes.corners().reshape(-1, 8, 3)
            top, lo, hi = corners[:, :, 2].max(1), corners.min(1), corners.max(1)
            near = np.all((lo[:, :2] < obj[:2] + 0.25) & (hi[:, :2] > obj[:2] - 0.25), axis=1)
            keep = near & (top > low[2] + 0.005)
            obstacles = Boxes(boxes.center[keep], boxes.rot[keep], boxes.half[keep])
            # the approach starts with the fingertips above whatever stands within the hand's reach
            close = keep & np.all((lo[:, :2] < obj[:2] + 0.12) & (hi[:, :2] > obj[:2] - 0.12), axis=1)
            grasp_z = grasps[0][0][2]
            if close.any():
                self._above = max(self._above, float(top[close].max()) - float(gripper[:, 2].min()) + 0.02 - grasp_z)
            # each grasp yaw as the one of its two (a parallel gripper's yaw is the same turned by pi) within
            # a quarter turn of the episode's first: a second stage that turned the same way again took the
            # wrist to its joint limit (LIBERO-10 task 7: 90 degrees for the can, 75 more for the box)
            if self._start_yaw is None:
                self._start_yaw = yaw
            grasps = [(p, self._start_yaw + float(_wrap_half_turn(a - self._start_yaw))) for p, a in grasps]
            best = choose_grasp(grasps, yaw, object_points=points, opening=opening, gripper_points=gripper,
                                obstacles=obstacles, descent=np.arange(0.0, self._above + 1e-9, 0.03))
            point = grasps[best][0]
            # the stage's start orientation (LIBERO's: down, tilted ~3 degrees) turned about z; forcing it
            # exactly down left the arm short of the pose at the far reach of LIBERO-Spatial's cabinet top
            self._rot = _rot_z(grasps[best][1] - yaw) @ self._eef_rot()
        self._grasp = point - obj
        self._carry_z = self._carry_height(stage, point[2] - low[2])

    def _carry_height(self, stage: PickPlaceStage, hang: float) -> float:
        """End-effector height of the carry: the object (hanging ``hang`` below the end effector)
        clears the highest geom near its straight path to the target by ``lift_height``."""
        start, end = self.position(stage.obj), self.position(stage.target)
        low, high = self.extent(stage.obj)
        top = max(low[2], end[2])
        if self._geometry:
            corners = self._boxes(self._scene_geoms(stage.obj)).corners().reshape(-1, 8, 3)
            lo, hi = corners.min(1)[:, :2], corners.max(1)[:, :2]
            reach = float(np.linalg.norm(high[:2] - low[:2])) / 2 + 0.02
            path = start[:2] + np.linspace(0.0, 1.0, 50)[:, None] * (end[:2] - start[:2])  # (50, 2)
            gap = np.maximum(np.maximum(lo[None] - path[:, None], path[:, None] - hi[None]), 0.0)  # (50, K, 2)
            near = (np.linalg.norm(gap, axis=-1) < reach).any(0)
            if near.any():
                top = max(top, float(corners[near][:, :, 2].max()))
        return top + hang + self.lift_height

    # -- the phase machine ------------------------------------------------------------------------

    def _target(self, eef: np.ndarray, stage: PickPlaceStage) -> tuple[np.ndarray, float]:
        name = PHASES[self.phase]
        if self.phase == 0 and self.count == 0:
            self._plan_grasp(stage, eef)
        if name in ("above", "down", "close"):
            grasp = self.position(stage.obj) + self._grasp
            z = grasp[2] + (self._above if name == "above" else 0.0)
            if name == "above" and np.linalg.norm(grasp[:2] - eef[:2]) > 2 * self.tolerance:
                # across at the height it is at (or the approach height, if lower): no diagonal descent
                # that hooks the fingers on what it leaves (the basket's handle after a first stage)
                z = max(z, eef[2])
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

    def _turn(self) -> np.ndarray:
        """The rotation part of the action that takes the end effector to this stage's orientation."""
        if self._rot is None:
            return np.zeros(3)
        err = _axis_angle(self._rot @ self._eef_rot().T)  # world frame, as OSC's delta rotation
        scale = float(np.asarray(getattr(self._robot.controller, "output_max", 0.5), dtype=float).reshape(-1)[-1])
        return err / max(scale, float(np.abs(err).max()))

    def _advance(self, err: np.ndarray, eef: np.ndarray, turn: np.ndarray) -> None:
        name, tol = PHASES[self.phase], self.tolerance
        xy = float(np.linalg.norm(err[:2]))
        finished = {
            # the turn to the grasp yaw ends before the descent (0.1 action = 3 degrees)
            "above": xy < tol and abs(err[2]) < 2 * tol and float(np.abs(turn).max()) < 0.1,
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
        action[3:6] = self._turn()
        action[6] = grip
        self.count += 1
        self._advance(err, eef, action[3:6])
        return action
