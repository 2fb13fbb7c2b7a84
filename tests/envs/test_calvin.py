"""Tests of the CALVIN wrapper.

The wrapper's own logic (observation mapping, action conversion, oracle bookkeeping,
rendering switch) is tested against :class:`CalvinStandIn`, a small stand-in object that
mimics the parts of ``PlayTableSimEnv`` the wrapper touches, and :class:`StandInTaskOracle`.
They are test doubles, not CALVIN. The real simulator is exercised by ``TestRealCalvin`` when
``calvin_env`` is importable.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json

import numpy as np
import pytest
import torch

from edar_rl.envs.libs.calvin import (
    CALVIN_INSTALL,
    CALVIN_INSTRUCTIONS,
    CalvinEnv,
    CalvinWrapper,
    convert_calvin_action,
)
from edar_rl.keys import EPISODE_INDEX_KEY, IMAGE_KEY, INSTRUCTION_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY

_has_calvin = importlib.util.find_spec("calvin_env") is not None

S = 16


class _StandInCamera:
    def __init__(self, owner, name, size):
        self.owner, self.name, self.size = owner, name, size
        self.renders = 0

    def render(self):
        self.renders += 1
        value = int(200 * self.owner.drawer) % 256
        rgb = np.full((self.size, self.size, 3), value, dtype=np.uint8)
        rgb[0, 0] = (255, 0, 0) if self.name == "static" else (0, 255, 0)
        return rgb, np.zeros((self.size, self.size), dtype=np.float32)


class CalvinStandIn:
    """Stand-in for ``PlayTableSimEnv``: 15-d robot_obs, 24-d scene_obs, two cameras.

    A positive x action opens the "drawer" (scene_obs[1]) by 0.025 per step.
    """

    def __init__(self):
        self.cameras = [_StandInCamera(self, "static", 20), _StandInCamera(self, "gripper", 12)]
        self.actions: list[np.ndarray] = []
        self.reset()

    def seed(self, seed=None):
        self.np_random = np.random.default_rng(seed)
        return [seed]

    def reset(self, robot_obs=None, scene_obs=None):
        self.robot = np.zeros(15) if robot_obs is None else np.array(robot_obs, dtype=np.float64)
        self.scene = np.zeros(24) if scene_obs is None else np.array(scene_obs, dtype=np.float64)
        return self.get_obs()

    @property
    def drawer(self):
        return self.scene[1]

    def get_state_obs(self):
        return {"robot_obs": self.robot.copy(), "scene_obs": self.scene.copy()}

    def get_camera_obs(self):
        rgb, depth = {}, {}
        for cam in self.cameras:
            rgb[f"rgb_{cam.name}"], depth[f"depth_{cam.name}"] = cam.render()
        return rgb, depth

    def get_obs(self):
        rgb, depth = self.get_camera_obs()
        return {"rgb_obs": rgb, "depth_obs": depth, **self.get_state_obs()}

    def get_info(self):
        return {"robot_info": {"tcp_pos": self.robot[:3].copy()}, "scene_info": {"drawer": float(self.drawer)}}

    def step(self, action):
        assert isinstance(action, np.ndarray) and action.shape == (7,)
        self.actions.append(action.copy())
        self.robot[:3] += 0.01 * action[:3]
        self.robot[14] = action[6]
        self.scene[1] = np.clip(self.scene[1] + 0.025 * action[0], 0.0, 0.24)
        return self.get_obs(), 0, False, self.get_info()

    def close(self):
        pass


class StandInTaskOracle:
    """Stand-in for ``calvin_env.envs.tasks.Tasks``: only the drawer subtasks."""

    def get_task_info_for_set(self, start_info, end_info, task_filter):
        delta = end_info["scene_info"]["drawer"] - start_info["scene_info"]["drawer"]
        done = set()
        if delta > 0.12:
            done.add("open_drawer")
        if delta < -0.12:
            done.add("close_drawer")
        return done & set(task_filter)


def make_env(**kwargs):
    kwargs.setdefault("subtask", "open_drawer")
    kwargs.setdefault("image_size", S)
    return CalvinWrapper(CalvinStandIn(), task_oracle=StandInTaskOracle(), **kwargs)


def push(x: float, gripper: float = 1.0) -> torch.Tensor:
    return torch.tensor([x, 0, 0, 0, 0, 0, gripper], dtype=torch.float32)


def const_policy(x: float):
    from tensordict.nn import TensorDictModule

    return TensorDictModule(lambda: push(x), in_keys=[], out_keys=["action"])


class TestConvertAction:
    def test_clip_and_snap(self):
        out = convert_calvin_action(np.array([2.0, -3.0, 0.5, 0, 0, 0, 0.2]))
        np.testing.assert_allclose(out, [1.0, -1.0, 0.5, 0, 0, 0, 1.0])
        assert convert_calvin_action(torch.tensor([0, 0, 0, 0, 0, 0, -0.01]))[6] == -1.0
        assert convert_calvin_action(np.zeros(7))[6] == 1.0  # 0 opens, as in CALVIN's datasets
        with pytest.raises(ValueError, match="7-d"):
            convert_calvin_action(np.zeros(4))


class TestCalvinWrapper:
    def test_specs_and_layout(self):
        from torchrl.envs.utils import check_env_specs

        env = make_env()
        check_env_specs(env)
        td = env.reset()
        assert td[IMAGE_KEY].shape == (2, 3, S, S) and td[IMAGE_KEY].dtype == torch.uint8
        assert td[STATE_KEY].shape == (15,) and td[SIM_STATE_KEY].shape == (39,)
        assert td[INSTRUCTION_KEY] == CALVIN_INSTRUCTIONS["open_drawer"]
        assert env.action_spec.shape == (7,)
        # views keep their order: static first (red corner), gripper second (green corner)
        assert td[IMAGE_KEY][0, 0].float().mean() >= 0 and td[IMAGE_KEY][0, :, 0, 0].argmax() == 0
        assert td[IMAGE_KEY][1, :, 0, 0].argmax() == 1

    def test_observation_mapping(self):
        env = make_env()
        env.reset()
        robot = np.arange(15.0)
        scene = np.arange(24.0) + 100
        td = env.reset(robot_obs=robot, scene_obs=scene)
        torch.testing.assert_close(td[STATE_KEY], torch.arange(15.0))
        torch.testing.assert_close(td[SIM_STATE_KEY], torch.cat([torch.arange(15.0), torch.arange(24.0) + 100]))

    def test_actions_reach_the_simulator_converted(self):
        env = make_env()
        td = env.reset()
        td["action"] = torch.tensor([3.0, 0, 0, 0, 0, -2.0, 0.3])
        env.step(td)
        np.testing.assert_allclose(env._env.actions[-1], [1.0, 0, 0, 0, 0, -1.0, 1.0])
        td["action"] = push(0.5, gripper=-0.7)
        env.step(td)
        assert env._env.actions[-1][6] == -1.0

    def test_oracle_success_and_termination(self):
        env = make_env(max_episode_steps=50)
        td = env.reset()
        td["action"] = push(1.0)
        td = env.rollout(50, policy=const_policy(1.0), auto_reset=False, tensordict=td)
        success = td["next", SUCCESS_KEY].squeeze(-1)
        # 0.025 per step: the drawer passes +0.12 at step 5, which ends the episode
        assert success.tolist() == [False] * 4 + [True]
        assert td["next", "terminated"][-1].item() and not td["next", "truncated"].any()
        assert td["next", "reward"].squeeze(-1).tolist() == [0.0] * 4 + [1.0]

    def test_chained_subtask_uses_new_reference(self):
        env = make_env(terminate_on_success=False, max_episode_steps=100)
        td = env.reset()
        for _ in range(10):
            td = env.step(td.set("action", push(1.0)))["next"]
        assert td[SUCCESS_KEY].item()
        td = env.set_subtask("close_drawer")
        assert not td[SUCCESS_KEY].item() and td[INSTRUCTION_KEY] == CALVIN_INSTRUCTIONS["close_drawer"]
        for i in range(5):
            td = env.step(td.set("action", push(-1.0)))["next"]
            # relative to the scene at set_subtask (drawer at 0.24), not at reset (0.0)
            assert td[SUCCESS_KEY].item() == (i == 4)
        # open_drawer is not re-reported when it is not the current subtask
        env.set_subtask("open_drawer")
        td = env.step(td.set("action", push(0.0)))["next"]
        assert not td[SUCCESS_KEY].item()

    def test_truncation_and_episode_index(self):
        init = [(np.zeros(15), np.full(24, float(i))) for i in range(3)]
        env = make_env(max_episode_steps=4, initial_states=init, episode_index=1)
        td = env.rollout(9, break_when_any_done=False, policy=const_policy(0.0))
        assert td["next", "truncated"].squeeze(-1).tolist() == [False, False, False, True] * 2 + [False]
        assert td[EPISODE_INDEX_KEY].squeeze(-1).tolist() == [1] * 4 + [2] * 4 + [3]
        assert td[SIM_STATE_KEY][0, 15].item() == 1.0 and td[SIM_STATE_KEY][4, 15].item() == 2.0
        assert td[SIM_STATE_KEY][8, 15].item() == 0.0  # episode 3 wraps to initial state 0

    def test_render_switch_skips_rendering(self):
        env = make_env()
        cams = env._env.cameras
        td = env.reset()
        counts = [c.renders for c in cams]
        td = env.step(td.set("action", push(1.0)))["next"]
        assert [c.renders for c in cams] == [n + 1 for n in counts]  # one render per view per step
        env.set_render_images(False)
        td = env.step(td.set("action", push(1.0)))["next"]
        assert [c.renders for c in cams] == [n + 1 for n in counts]
        assert not td[IMAGE_KEY].any()
        assert env.render_views().any()
        state_only = make_env(render=False)
        assert IMAGE_KEY not in state_only.reset().keys(True)
        with pytest.raises(RuntimeError, match="render=False"):
            state_only.set_render_images(True)

    def test_errors(self):
        with pytest.raises(ValueError, match="Unknown CALVIN subtask 'open_door'.*open_drawer"):
            make_env(subtask="open_door")
        with pytest.raises(ValueError, match="task oracle"):
            CalvinWrapper(CalvinStandIn(), subtask="open_drawer")
        with pytest.raises(ValueError, match=r"Camera\(s\) \['wrist'\].*\['static', 'gripper'\]"):
            make_env(camera_names=("static", "wrist"))
        free = CalvinWrapper(CalvinStandIn(), image_size=S)
        with pytest.raises(ValueError, match="needs a task_oracle"):
            free.set_subtask("open_drawer")
        assert not free.rollout(3)["next", SUCCESS_KEY].any()

    def test_nested_keys_serial_and_collector(self):
        from torchrl.collectors import Collector
        from torchrl.envs import SerialEnv
        from torchrl.envs.utils import check_env_specs

        env = make_env(state_key=("robot", "proprio"))
        check_env_specs(env)
        assert env.reset()["robot", "proprio"].shape == (15,)
        batched = SerialEnv(2, [make_env, make_env])
        check_env_specs(batched)
        collector = Collector(batched, None, frames_per_batch=8, total_frames=8)
        batch = next(iter(collector))
        collector.shutdown()
        assert batch[IMAGE_KEY].shape == (2, 4, 2, 3, S, S)

    def test_seeding(self):
        a, b = make_env(), make_env()
        a.set_seed(3)
        b.set_seed(3)
        torch.testing.assert_close(a.reset()[SIM_STATE_KEY], b.reset()[SIM_STATE_KEY])


def test_instructions_are_the_official_validation_sentences():
    # sha256 of json.dumps({task: sentence}, sort_keys=True) of mees/calvin's
    # calvin_models/conf/annotations/new_playtable_validation.yaml at c7051d2 (its head)
    digest = hashlib.sha256(json.dumps(CALVIN_INSTRUCTIONS, sort_keys=True).encode()).hexdigest()
    assert digest == "7f9a671d68ab58d2c99730650d6d9efdb7b5413c501f05e81e53d1df1f1d4949"
    assert CALVIN_INSTRUCTIONS["stack_block"] == "stack the grasped block"
    assert CALVIN_INSTRUCTIONS["lift_red_block_drawer"] == "Take the red block from the drawer"  # case as there


@pytest.mark.skipif(_has_calvin, reason="calvin_env is installed")
def test_missing_calvin_env_gives_install_line():
    with pytest.raises(ImportError, match="git clone --recursive https://github.com/mees/calvin_env"):
        CalvinEnv("open_drawer")
    # the package is not on the registry: an editable install from the checkout, torch pinned beside it
    assert 'pip install "torch==2.13.0" -e ".[calvin]"' in CALVIN_INSTALL
    assert "--no-deps --config-settings editable_mode=compat -e calvin_env" in CALVIN_INSTALL
    assert "edar-rl[" not in CALVIN_INSTALL


@pytest.mark.calvin
@pytest.mark.slow
@pytest.mark.skipif(not _has_calvin, reason=f"needs calvin_env: {CALVIN_INSTALL}")
class TestRealCalvin:
    def test_real_simulator(self):
        from torchrl.envs.utils import check_env_specs

        env = CalvinEnv("open_drawer", image_size=S)
        check_env_specs(env)
        td = env.rollout(5)
        assert td["next", IMAGE_KEY].shape == (5, 2, 3, S, S) and td["next", IMAGE_KEY].any()
        assert td["next", SIM_STATE_KEY].shape == (5, 39)
        assert not td["next", SUCCESS_KEY].all()
        # the real task oracle, driven through the scene state: the drawer (scene_obs[1]) goes
        # from closed to 0.2 open between the subtask's start and the next step
        robot = td[-1]["next", STATE_KEY].numpy().astype(np.float64)
        scene = td[-1]["next", SIM_STATE_KEY][15:].numpy().astype(np.float64)
        scene[1] = 0.0
        start = env.reset(robot_obs=robot, scene_obs=scene)
        assert abs(env._env.get_info()["scene_info"]["doors"]["base__drawer"]["current_state"]) < 1e-3
        opened = scene.copy()
        opened[1] = 0.2
        env._env.reset(robot_obs=robot, scene_obs=opened)  # behind the wrapper's back: start info kept
        nxt = env.step(start.set("action", torch.tensor([0, 0, 0, 0, 0, 0, 1.0])))["next"]
        assert nxt[SUCCESS_KEY].item() and nxt["terminated"].item()
        env.set_subtask("close_drawer")
        nxt = env.step(nxt.set("action", torch.tensor([0, 0, 0, 0, 0, 0, 1.0])))["next"]
        assert not nxt[SUCCESS_KEY].item()
        env.close()

    def test_frames_match_the_converted_dataset(self, tmp_path):
        # what the policy sees here must be what it was trained on: a converted CALVIN split holds
        # frames rendered at 200 / 84 px, resized by the converter
        from edar_rl.data.calvin import convert_calvin
        from edar_rl.data.format import EdarDataset

        env = CalvinEnv("open_drawer", image_size=64)
        try:
            td = env.reset()
            native = [cam.render()[0][..., :3] for cam in env._cameras_by_name()]
            state = env._env.get_state_obs()
        finally:
            env.close()
        assert [f.shape for f in native] == [(200, 200, 3), (84, 84, 3)]
        split = tmp_path / "training"
        split.mkdir()
        np.savez(split / "episode_0000000.npz", rgb_static=native[0], rgb_gripper=native[1],
                 robot_obs=state["robot_obs"], scene_obs=state["scene_obs"], rel_actions=np.zeros(7))
        np.save(split / "ep_start_end_ids.npy", np.array([[0, 0]]))
        data = EdarDataset(convert_calvin(split, tmp_path / "ds", segments="episodes", image_size=64))
        assert torch.equal(data.frames[IMAGE_KEY][0], td[IMAGE_KEY])

    def test_env_from_the_dataset_config(self, tmp_path):
        # the official evaluation builds its env from <dataset>/validation/.hydra/merged_config.yaml
        from pathlib import Path

        import calvin_env
        from omegaconf import OmegaConf

        from edar_rl.envs.libs.calvin import _compose_calvin_config, calvin_env_config

        conf_dir = Path(next(iter(calvin_env.__path__))).parent / "conf"
        recorded = _compose_calvin_config(conf_dir, ["cameras=static_gripper_tactile", "cameras.static.fov=20"])
        hydra_dir = tmp_path / "task_D_D" / "validation" / ".hydra"
        hydra_dir.mkdir(parents=True)
        OmegaConf.save(recorded, hydra_dir / "merged_config.yaml")
        assert calvin_env_config(tmp_path / "task_D_D" / "training") == hydra_dir / "merged_config.yaml"
        assert calvin_env_config(tmp_path / "task_D_D") == hydra_dir / "merged_config.yaml"
        assert calvin_env_config(tmp_path) is None
        env = CalvinEnv("open_drawer", env_config=hydra_dir / "merged_config.yaml", image_size=S)
        try:
            cameras = {c.name: c for c in env._env.cameras}
            assert set(cameras) == {"static", "gripper"}  # the tactile sensor is left out
            assert cameras["static"].fov == 20  # the recorded config, not calvin_env's default (10)
            assert env.reset()[IMAGE_KEY].shape == (2, 3, S, S)
        finally:
            env.close()
        with pytest.raises(FileNotFoundError, match="merged_config.yaml"):
            CalvinEnv("open_drawer", env_config=tmp_path / "missing.yaml")

    def test_parallel_env(self):
        import functools

        from torchrl.envs import ParallelEnv
        from torchrl.envs.utils import check_env_specs

        makers = [
            functools.partial(CalvinEnv, "open_drawer", image_size=S, episode_index=i, episode_stride=2) for i in range(2)
        ]
        env = ParallelEnv(2, makers, metadata_from_workers=True)  # one pybullet simulator per process
        try:
            check_env_specs(env)
            td = env.reset()
            assert td[EPISODE_INDEX_KEY].squeeze(-1).tolist() == [2, 3]
            env.set_render_images(False)
            assert not env.rand_step(td)["next", IMAGE_KEY].any()
        finally:
            env.close()
