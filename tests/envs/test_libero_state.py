"""LIBERO's fixed-size privileged observation: the layout, its reading from a (stand-in) scene, and the checks
that keep the flattened MuJoCo state out of training and evaluation. No simulator."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from edar_rl.envs.libs.libero_state import (
    LIBERO_MAX_GOAL_STAGES,
    LIBERO_PRIVILEGED_DIM,
    LIBERO_PRIVILEGED_SEGMENTS,
    GoalStage,
    StageReading,
    check_privileged_state,
    goal_stages,
    pack_privileged_state,
    read_privileged_state,
)

_YAW90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z


class TestLayout:
    def test_sizes_and_segments_tile_the_state(self):
        assert LIBERO_MAX_GOAL_STAGES == 3 and LIBERO_PRIVILEGED_DIM == 50
        assert LIBERO_PRIVILEGED_SEGMENTS[0] == (0, 8) and LIBERO_PRIVILEGED_SEGMENTS[-1][1] == 50
        assert all(a == b for (_, a), (b, _) in zip(LIBERO_PRIVILEGED_SEGMENTS, LIBERO_PRIVILEGED_SEGMENTS[1:]))
        # the robot, then per stage the object's position and rotation (9) and its target (position, joint, flag: 5)
        assert [b - a for a, b in LIBERO_PRIVILEGED_SEGMENTS] == [8, 9, 5, 9, 5, 9, 5]

    def test_context_option_names_the_same_segments(self):
        path = Path(__file__).resolve().parents[2] / "recipes" / "config" / "context" / "libero_state.yaml"
        cfg = yaml.safe_load(path.read_text())
        assert cfg["kind"] == "sim_state" and tuple(map(tuple, cfg["segments"])) == LIBERO_PRIVILEGED_SEGMENTS

    def test_pack_puts_every_value_at_its_offset(self):
        proprio = np.arange(8.0)
        first = StageReading(np.array([1.0, 2.0, 3.0]), _YAW90, np.array([4.0, 5.0, 6.0]))
        second = StageReading(np.array([7.0, 8.0, 9.0]), np.eye(3), None, joint=0.25)
        x = pack_privileged_state(proprio, [first, second])
        assert x.shape == (50,) and x.dtype == np.float32
        np.testing.assert_array_equal(x[:8], proprio)
        # position, the body's x axis (world +y after the turn) and y axis (world -x), target, joint, flag
        np.testing.assert_allclose(x[8:22], [1, 2, 3, 0, 1, 0, -1, 0, 0, 4, 5, 6, 0, 1])
        np.testing.assert_allclose(x[22:36], [7, 8, 9, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0.25, 1])  # no target, the joint
        np.testing.assert_array_equal(x[36:], np.zeros(14))  # a padding stage: all zeros, flag 0

    def test_pack_refusals(self):
        with pytest.raises(ValueError, match="takes the 8-d robot state, got 7 values"):
            pack_privileged_state(np.zeros(7), [])
        reading = StageReading(np.zeros(3), np.eye(3))
        with pytest.raises(ValueError, match="4 goal stages, the privileged LIBERO observation holds 3"):
            pack_privileged_state(np.zeros(8), [reading] * 4)

    def test_goal_stages(self):
        goal = [["In", "ketchup_1", "basket_1_contain_region"], ["turnon", "flat_stove_1"]]
        assert goal_stages(goal) == [GoalStage("in", "ketchup_1", "basket_1_contain_region"),
                                     GoalStage("turnon", "flat_stove_1", None)]
        with pytest.raises(ValueError, match=r"libero_90/7: the goal has 4 predicates, the privileged LIBERO "
                                             r"observation holds 3 — use the images context"):
            goal_stages([["on", "a", "b"]] * 4, task="libero_90/7")
        with pytest.raises(ValueError, match="has 3 arguments"):
            goal_stages([["on", "a", "b", "c"]])
        with pytest.raises(ValueError, match="the goal has no predicate"):
            goal_stages([])

    def test_orientation_is_continuous_where_a_quaternion_flips(self):
        # a can resting at w ~ 0 (LIBERO's alphabet soup), tilted by +-0.1 degree: a w >= 0 quaternion would jump
        # from (x, y, z) to (-x, -y, -z); the matrix columns move by ~0.002
        def tilt(deg):
            a = np.radians(deg)
            flip = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x: w = 0
            return flip @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

        x1, x2 = (pack_privileged_state(np.zeros(8), [StageReading(np.zeros(3), tilt(d))]) for d in (-0.1, 0.1))
        assert np.abs(x1[11:17] - x2[11:17]).max() < 0.01

    def test_check_names_what_the_state_is(self):
        check_privileged_state(50, where="the dataset")
        with pytest.raises(ValueError, match=r"^the dataset holds a 110-d simulator state, not LIBERO's 50-d "
                                             r"privileged observation .* — collect the dataset with .*sim_state="
                                             r"privileged .*context=images$"):
            check_privileged_state(110, where="the dataset")
        with pytest.raises(ValueError, match="the agent holds no simulator state"):
            check_privileged_state(0, where="the agent")


class _Sim:
    """A stand-in for a LIBERO scene: two bodies, one region site, a drawer joint."""

    def __init__(self):
        self.data = SimpleNamespace(
            body_xpos=np.array([[0.1, 0.2, 0.9], [0.4, 0.5, 0.95]]),
            body_xmat=np.stack([np.eye(3).ravel(), _YAW90.ravel()]),
            qpos=np.array([0.0, 0.0, -0.12]),
            get_site_xpos=lambda name: {"basket_1_contain_region": np.array([0.3, -0.1, 0.92]),
                                        "cabinet_1_top_region": np.array([0.0, 0.3, 1.1])}[name],
            get_site_xmat=lambda name: np.eye(3),
        )
        self.model = SimpleNamespace(get_joint_qpos_addr=lambda joint: {"top_slide": 2}[joint])


def _scene(goal):
    return SimpleNamespace(sim=_Sim(), obj_body_id={"ketchup_1": 0, "butter_1": 1}, parsed_problem={"goal_state": goal},
                           object_sites_dict={"basket_1_contain_region": SimpleNamespace(joints=[]),
                                              "cabinet_1_top_region": SimpleNamespace(joints=["top_slide"])})


class TestReadPrivilegedState:
    def test_bodies_sites_and_joints(self):
        env = _scene([["in", "ketchup_1", "basket_1_contain_region"], ["on", "butter_1", "ketchup_1"],
                      ["open", "cabinet_1_top_region"]])
        x = read_privileged_state(env, np.arange(8.0))
        np.testing.assert_allclose(x[8:22], [0.1, 0.2, 0.9, 1, 0, 0, 0, 1, 0, 0.3, -0.1, 0.92, 0, 1], atol=1e-6)
        np.testing.assert_allclose(x[22:36], [0.4, 0.5, 0.95, 0, 1, 0, -1, 0, 0, 0.1, 0.2, 0.9, 0, 1], atol=1e-6)
        np.testing.assert_allclose(x[36:50], [0, 0.3, 1.1, 1, 0, 0, 0, 1, 0, 0, 0, 0, -0.12, 1], atol=1e-6)

    def test_unknown_name_is_one_line(self):
        env = _scene([["in", "ketchup_1", "nowhere_region"]])
        with pytest.raises(ValueError, match=r"libero_object/3: the goal names 'nowhere_region', which is neither an "
                                             r"object nor a region site"):
            read_privileged_state(env, np.zeros(8), task="libero_object/3")


class TestTrainingChecks:
    def _dataset(self, tmp_path, dim, layout):
        meta = dict(tasks=["t"], instructions=["t"], views=[], image_size=None, fps=20.0, episodes=[], num_frames=0,
                    action_dim=7, state_dim=8, sim_state_dim=dim, normalization={}, source="libero",
                    collection={"sim_state_layout": layout}, benchmark="libero")
        (tmp_path / "meta.json").write_text(json.dumps(meta))
        return SimpleNamespace(**meta)

    def test_segments_follow_a_privileged_dataset_and_mujoco_state_is_refused(self, tmp_path):
        from edar_rl.context import ContextSpec, check_context

        meta = self._dataset(tmp_path, 50, "privileged")
        spec = ContextSpec.from_config({"kind": "sim_state"}, tmp_path)
        assert spec.segments == LIBERO_PRIVILEGED_SEGMENTS
        check_context(spec, meta)
        with pytest.raises(ValueError, match=r"segments \[\[0, 4\], .* not its entities — pass context=libero_state"):
            check_context(ContextSpec(kind="sim_state"), meta)
        mujoco = self._dataset(tmp_path, 110, "mujoco")
        with pytest.raises(ValueError, match="holds a 110-d simulator state, not LIBERO's 50-d privileged"):
            check_context(ContextSpec(kind="sim_state", segments=((0, 110),)), mujoco)
