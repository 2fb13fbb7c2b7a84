"""The scripted LIBERO pick-and-place expert: its phase machine on a kinematic stand-in; one real episode where LIBERO installs."""

from __future__ import annotations

import importlib.util
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from edar_rl.envs.libs.libero_experts import PHASES, LiberoPickPlaceExpert, PickPlaceStage, pick_place_stages


class StandIn:
    """Objects that follow the closed gripper, an end effector that moves 5 cm per unit action (OSC's scale)."""

    def __init__(self, goal, objects):
        self.parsed_problem = {"goal_state": goal}
        self.names = list(objects)
        self.obj_body_id = {n: i for i, n in enumerate(self.names)}
        self.pos = np.array([objects[n] for n in self.names], dtype=float)
        self.sites = {"basket_1_contain_region": np.array([0.3, 0.3, 0.07])}
        self.eef, self.held = np.array([0.0, 0.0, 0.25]), None
        self.sim = SimpleNamespace(data=SimpleNamespace(body_xpos=self.pos, get_site_xpos=self.sites.__getitem__))

    def step(self, action):
        self.eef = self.eef + 0.5 * 0.05 * action[:3]  # the controller closes half the commanded offset per step
        if action[6] > 0 and self.held is None:
            near = [i for i, p in enumerate(self.pos) if np.linalg.norm(p - self.eef) < 0.02]
            self.held = near[0] if near else None
        elif action[6] < 0:
            self.held = None
        if self.held is not None:
            self.pos[self.held] = self.eef


class TestPickPlaceExpert:
    def test_goal_stages(self):
        goal = [["In", "alphabet_soup_1", "basket_1_contain_region"], ["on", "bowl_1", "plate_1"]]
        assert pick_place_stages(goal) == [PickPlaceStage("alphabet_soup_1", "basket_1_contain_region"),
                                           PickPlaceStage("bowl_1", "plate_1")]
        with pytest.raises(ValueError, match=r"goal \['Open', 'drawer_1'\] is not a pick-and-place"):
            pick_place_stages([["Open", "drawer_1"]])
        with pytest.raises(ValueError, match="no predicate"):
            pick_place_stages([])

    def test_two_stages_on_a_stand_in(self):
        env = StandIn([["in", "soup_1", "basket_1_contain_region"], ["on", "sauce_1", "plate_1"]],
                      {"soup_1": [0.1, -0.2, 0.04], "sauce_1": [-0.1, -0.2, 0.04], "plate_1": [-0.3, 0.2, 0.0]})
        expert = LiberoPickPlaceExpert(env, grasp_offset=0.0)
        phases = []
        for _ in range(800):
            if expert.done:
                break
            phases.append(PHASES[expert.phase])
            env.step(expert(env.eef))
        assert expert.done and list(dict.fromkeys(phases)) == list(PHASES)
        # each object released above its target, at the place height
        np.testing.assert_allclose(env.pos[0, :2], [0.3, 0.3], atol=0.02)
        np.testing.assert_allclose(env.pos[1], [-0.3, 0.2, 0.10], atol=0.02)
        assert expert(env.eef).tolist() == [0, 0, 0, 0, 0, 0, -1.0]  # done: still, gripper open
        expert.reset()
        assert (expert.stage, expert.phase) == (0, 0) and not expert.done


def _real_episode(suite: str, task: int, init_state: int) -> tuple[bool, LiberoPickPlaceExpert]:
    """One expert episode on LIBERO's simulator (no rendering): whether it succeeded, and the expert."""
    from torchrl.envs.utils import step_mdp

    from edar_rl.envs.libs.libero import LiberoEnv
    from edar_rl.keys import STATE_KEY, SUCCESS_KEY

    env = LiberoEnv(suite, task, image_size=32, episode_index=init_state)
    try:
        env.set_render_images(False)  # the expert reads the simulator, not pixels
        expert = LiberoPickPlaceExpert(env.robosuite_env)
        td = env.reset()
        for _ in range(env.max_episode_steps):
            td["action"] = torch.as_tensor(expert(td[STATE_KEY][:3].numpy()), dtype=torch.float32)
            td = env.step(td)
            if td["next", SUCCESS_KEY].item():
                return True, expert
            td = step_mdp(td)
        return False, expert
    finally:
        env.close()


needs_libero = pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="needs LIBERO (the libero extra)")


@pytest.mark.libero
@pytest.mark.slow
@needs_libero
def test_one_real_episode():
    success, expert = _real_episode("libero_object", 0, 0)
    assert success and expert.stage == 0 and PHASES[expert.phase] in ("lower", "open", "up")


@pytest.mark.libero
@pytest.mark.slow
@needs_libero
@pytest.mark.parametrize("task, init_state", [
    (1, 7),  # the box's only fitting yaws turned, to keep the hand off the milk carton beside it
    (7, 3),  # the box after a can: the wrist stays within a quarter turn, the fingertips above the table
])
def test_two_stage_tasks_with_the_flat_cream_cheese_box(task, init_state):
    """LIBERO-10 states that failed before the fully open opening, the start-relative yaws and the fingertip floor."""
    success, expert = _real_episode("libero_10", task, init_state)
    assert success and expert.stage == 1
