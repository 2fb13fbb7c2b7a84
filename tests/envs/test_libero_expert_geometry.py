"""The scripted LIBERO expert's grasp geometry (footprints, the grasp yaw, obstacle boxes): no simulator needed."""

from __future__ import annotations

import numpy as np
import pytest

from edar_rl.envs.libs.libero_experts import Boxes, choose_grasp, footprint_width


def box_points(size, yaw=0.0, center=(0.0, 0.0, 0.0)):
    """Corners of a box of ``size`` turned by ``yaw`` about z."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return np.asarray(center) + (signs * np.asarray(size) / 2) @ rot.T


def yaws(step=np.pi / 12):
    return [k * step for k in range(-round(np.pi / 2 / step), round(np.pi / 2 / step))]


class TestFootprintWidth:
    def test_box_along_its_axes_and_diagonal(self):
        cheese = box_points([0.081, 0.043, 0.018])  # LIBERO's cream-cheese box
        assert footprint_width(cheese, 0.0) == pytest.approx(0.081)
        assert footprint_width(cheese, np.pi / 2) == pytest.approx(0.043)
        # naive reference: project every corner on the direction
        u = np.array([np.cos(0.3), np.sin(0.3)])
        assert footprint_width(cheese, 0.3) == pytest.approx(np.ptp(cheese[:, :2] @ u))


class TestBoxes:
    def test_contains_a_turned_box_with_margin(self):
        c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
        boxes = Boxes(np.array([[1.0, 0.0, 0.0]]), np.array([[[c, -s, 0], [s, c, 0], [0, 0, 1]]]), np.array([[0.1, 0.01, 0.1]]))
        points = np.array([[1.05, 0.05, 0.0], [1.05, -0.05, 0.0], [1.0, 0.0, 0.5]])
        assert boxes.contains(points).tolist() == [True, False, False]
        assert boxes.contains(np.array([[1.0, 0.0, 0.105]]), margin=0.01).tolist() == [True]
        assert len(boxes.corners()) == 8 and Boxes(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))).contains(points).sum() == 0


class TestChooseGrasp:
    opening = 0.078  # the Panda gripper's, between the pads

    def test_turns_to_the_narrow_side_of_a_long_box(self):
        cheese = box_points([0.081, 0.043, 0.018])
        grasps = [(np.zeros(3), a) for a in yaws()]
        # fingers closing along x: 8.1 cm does not fit; the smallest turn whose footprint leaves 1.5 cm of slack
        best = grasps[choose_grasp(grasps, 0.0, object_points=cheese, opening=self.opening)][1]
        fitting = [a for _, a in grasps if footprint_width(cheese, a) <= self.opening - 0.015]  # naive reference
        assert abs(best) == pytest.approx(min(abs(a) for a in fitting)) and abs(best) > np.pi / 3
        # fingers already along y: no turn
        assert grasps[choose_grasp(grasps, np.pi / 2, object_points=cheese, opening=self.opening)][1] == pytest.approx(-np.pi / 2)
        # the box turned by 30 degrees: the closing axis follows its short side
        turned = box_points([0.081, 0.043, 0.018], yaw=np.pi / 6)
        best = grasps[choose_grasp(grasps, 0.0, object_points=turned, opening=self.opening)][1]
        assert footprint_width(turned, best) <= self.opening - 0.015
        assert abs(best) == pytest.approx(min(abs(a) for _, a in grasps if footprint_width(turned, a) <= self.opening - 0.015))

    def test_a_small_object_keeps_the_yaw(self):
        can = box_points([0.063, 0.063, 0.076])
        grasps = [(np.zeros(3), a) for a in yaws()]
        assert grasps[choose_grasp(grasps, 0.0, object_points=can, opening=self.opening)][1] == 0.0

    def test_turns_the_hand_away_from_a_tall_neighbour(self):
        # the hand: a bar 20 cm long along the closing axis (x at yaw 0), 3 cm above the grasp point
        hand = box_points([0.20, 0.06, 0.02], center=(0.0, 0.0, 0.03))
        neighbour = Boxes(np.array([[0.11, 0.0, 0.04]]), np.eye(3)[None], np.array([[0.03, 0.03, 0.04]]))
        grasps = [(np.zeros(3), a) for a in yaws()]
        best = choose_grasp(grasps, 0.0, object_points=box_points([0.04, 0.04, 0.02]), opening=self.opening,
                            gripper_points=hand, obstacles=neighbour)
        turn = grasps[best][1]
        c, s = np.cos(turn), np.sin(turn)
        placed = hand @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        assert turn != 0.0 and not neighbour.contains(placed, margin=0.005).any()
        # the smallest turn that clears it (ties broken toward less rotation)
        for a in yaws():
            if abs(a) < abs(turn):
                c, s = np.cos(a), np.sin(a)
                assert neighbour.contains(hand @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T, margin=0.005).any()

    def test_too_wide_everywhere_takes_the_narrowest(self):
        slab = box_points([0.20, 0.10, 0.02], yaw=0.2)
        grasps = [(np.zeros(3), a) for a in yaws()]
        best = grasps[choose_grasp(grasps, 0.0, object_points=slab, opening=self.opening)][1]
        assert footprint_width(slab, best) == pytest.approx(min(footprint_width(slab, a) for a in yaws()))
