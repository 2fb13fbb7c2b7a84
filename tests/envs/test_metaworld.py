"""Tests of the Meta-World env, its task lists and the scripted experts (real simulator)."""

from __future__ import annotations

import importlib.util
import os
import pickle

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from edar_rl.envs.libs.metaworld_tasks import (
    DIFFICULTY_GROUPS,
    MT10_TASKS,
    MT50_TASKS,
    TASK_INSTRUCTIONS,
    resolve_tasks,
    task_difficulty,
    task_instruction,
)
from edar_rl.keys import (
    EPISODE_INDEX_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    SIM_STATE_KEY,
    STATE_KEY,
    SUCCESS_KEY,
)

_has_metaworld = importlib.util.find_spec("metaworld") is not None
needs_metaworld = pytest.mark.skipif(not _has_metaworld, reason="pip install edar-rl[metaworld]")

S = 32  # small images keep CI fast


class TestMetaWorldTasks:
    def test_group_sizes_and_partition(self):
        assert [len(DIFFICULTY_GROUPS[k]) for k in ("easy", "medium", "hard", "very_hard")] == [28, 11, 6, 5]
        union = [t for g in DIFFICULTY_GROUPS.values() for t in g]
        assert len(union) == len(set(union)) == 50
        assert set(union) == set(MT50_TASKS)
        assert set(MT10_TASKS) <= set(MT50_TASKS)
        assert set(TASK_INSTRUCTIONS) == set(MT50_TASKS)
        assert all(isinstance(v, str) and v for v in TASK_INSTRUCTIONS.values())

    @needs_metaworld
    def test_lists_match_metaworld(self):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT10_V3, MT50_V3

        assert tuple(MT10_V3) == MT10_TASKS
        assert tuple(MT50_V3) == MT50_TASKS
        assert set(ALL_V3_ENVIRONMENTS) == set(MT50_TASKS)

    def test_resolve(self):
        assert resolve_tasks("MT10") == MT10_TASKS
        assert resolve_tasks("very-hard") == DIFFICULTY_GROUPS["very_hard"]
        assert resolve_tasks(["reach-v3", "easy"])[0] == "reach-v3"
        assert len(resolve_tasks(["reach-v3", "easy"])) == 28  # reach-v3 is easy: no duplicate
        assert task_difficulty("stick-pull-v3") == "very_hard"
        assert task_instruction("reach-v3") == TASK_INSTRUCTIONS["reach-v3"]

    def test_unknown_task(self):
        with pytest.raises(ValueError, match="Valid task names:.*reach-v3"):
            resolve_tasks("reach-v9")
        with pytest.raises(ValueError, match="Did you mean 'reach-v3'"):
            task_instruction("reach-v2")


@pytest.fixture(scope="module")
def reach_env():
    from edar_rl.envs.libs.metaworld import MetaWorldEnv

    env = MetaWorldEnv("reach-v3", image_size=S)
    yield env
    env.close()


@needs_metaworld
@pytest.mark.metaworld
class TestMetaWorldEnv:
    def test_specs_and_layout(self, reach_env):
        from torchrl.envs.utils import check_env_specs

        check_env_specs(reach_env)
        td = reach_env.rollout(3)
        nxt = td["next"]
        assert nxt[IMAGE_KEY].shape == (3, 2, 3, S, S) and nxt[IMAGE_KEY].dtype == torch.uint8
        assert nxt[STATE_KEY].shape == (3, 4) and nxt[STATE_KEY].dtype == torch.float32
        assert nxt[SIM_STATE_KEY].shape == (3, 39) and nxt[SIM_STATE_KEY].dtype == torch.float32
        torch.testing.assert_close(nxt[STATE_KEY], nxt[SIM_STATE_KEY][:, :4])
        assert nxt[SUCCESS_KEY].dtype == torch.bool and nxt[SUCCESS_KEY].shape == (3, 1)
        assert nxt["reward"].shape == (3, 1)
        assert td[INSTRUCTION_KEY][0] == TASK_INSTRUCTIONS["reach-v3"]
        assert reach_env.action_spec.shape == (4,)
        assert (reach_env.action_spec.space.low == -1).all() and (reach_env.action_spec.space.high == 1).all()
        assert nxt[IMAGE_KEY].float().std() > 0  # a real picture, not a blank buffer

    def test_nested_custom_keys(self):
        from torchrl.envs.utils import check_env_specs

        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = MetaWorldEnv("reach-v3", render=False, state_key=("obs", "proprio"), success_key=("info", "ok"))
        check_env_specs(env)
        td = env.reset()
        assert td["obs", "proprio"].shape == (4,) and td["info", "ok"].shape == (1,)
        assert IMAGE_KEY not in td.keys(True)

    def test_upright_is_a_180_rotation(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = MetaWorldEnv("drawer-open-v3", camera_names=("corner", "topview"), image_size=S, upright=False)
        env.reset()
        raw = env.render_views()
        env.upright = True
        up = env.render_views()
        # corner cameras flipped on both image axes, others untouched
        torch.testing.assert_close(up[0], raw[0].flip(-1, -2))
        torch.testing.assert_close(up[1], raw[1])

    def test_render_switch_and_quality(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = MetaWorldEnv("reach-v3", image_size=S, camera_names=("corner2",))
        td = env.reset()
        assert td[IMAGE_KEY].any()
        env.set_render_images(False)
        td = env.rand_step(td)
        assert not td["next", IMAGE_KEY].any()
        assert env.render_views().any()  # on-demand rendering still works
        env.set_render_images(True)
        assert env.rand_step(td)["next", IMAGE_KEY].any()

        hq = MetaWorldEnv("reach-v3", image_size=S, camera_names=("corner2",), render_quality="default")
        hq.reset()
        assert hq.render_views().shape == (1, 3, S, S)
        assert hq._env.model.vis.quality.offsamples > 0
        assert env._env.model.vis.quality.offsamples == 0
        with pytest.raises(RuntimeError, match="render=False"):
            MetaWorldEnv("reach-v3", render=False).set_render_images(True)

    def test_goals_per_episode_index(self):
        import metaworld

        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        a = MetaWorldEnv("push-v3", render=False)
        b = MetaWorldEnv("push-v3", render=False, episode_index=3)
        first = [a.reset()[SIM_STATE_KEY] for _ in range(4)]
        assert a.reset()[EPISODE_INDEX_KEY].item() == 4
        td_b = b.reset()
        assert td_b[EPISODE_INDEX_KEY].item() == 3
        # episode 3 is the same whether reached in order or directly
        torch.testing.assert_close(first[3], td_b[SIM_STATE_KEY])
        assert not torch.equal(first[2], first[3])
        # and it is Meta-World's own goal 3 of MT1(seed=0)
        expected = pickle.loads(metaworld.MT1("push-v3", seed=0).train_tasks[3].data)["rand_vec"]
        np.testing.assert_allclose(b._env._last_rand_vec, expected)
        # explicit choice at reset and by method
        torch.testing.assert_close(a.reset(episode_index=3)[SIM_STATE_KEY], first[3])
        a.set_episode_index(1)
        torch.testing.assert_close(a.reset()[SIM_STATE_KEY], first[1])
        with pytest.raises(ValueError, match="episode_index must be >= 0"):
            a.set_episode_index(-1)

    def test_stride_and_seed(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = MetaWorldEnv("reach-v3", render=False, episode_index=1, episode_stride=2, seed=0)
        assert [env.reset()[EPISODE_INDEX_KEY].item() for _ in range(3)] == [1, 3, 5]
        x = MetaWorldEnv("reach-v3", render=False, seed=7).reset()
        y = MetaWorldEnv("reach-v3", render=False, seed=7).reset()
        z = MetaWorldEnv("reach-v3", render=False, seed=8).reset()
        torch.testing.assert_close(x[SIM_STATE_KEY], y[SIM_STATE_KEY])
        # goals depend on the episode index only, not on the worker seed
        torch.testing.assert_close(x[SIM_STATE_KEY], z[SIM_STATE_KEY])

    def test_truncation(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = MetaWorldEnv("reach-v3", render=False, max_episode_steps=5)
        td = env.rollout(12, break_when_any_done=False)  # auto-resets past the horizon
        trunc = td["next", "truncated"].squeeze(-1)
        assert trunc.tolist() == [False] * 4 + [True] + [False] * 4 + [True] + [False] * 2
        assert torch.equal(td["next", "done"], td["next", "truncated"])
        assert not td["next", "terminated"].any()
        assert td[EPISODE_INDEX_KEY][5].item() == 1

    def test_unknown_camera(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        with pytest.raises(ValueError, match="valid cameras:.*corner2"):
            MetaWorldEnv("reach-v3", camera_names=("front",))
        with pytest.raises(ValueError, match="Valid task names"):
            MetaWorldEnv("reach-v9")


@needs_metaworld
@pytest.mark.metaworld
@needs_metaworld
class TestGoalMarker:
    def test_marker_drawn_larger_only_where_the_task_has_a_goal_site(self):
        from edar_rl.envs import MetaWorldEnv

        def first_frame(task, size):
            env = MetaWorldEnv(task, camera_names=("corner",), image_size=64, goal_marker_size=size)
            try:
                return env.reset()[IMAGE_KEY].int(), env.reset()[SIM_STATE_KEY]
            finally:
                env.close()

        plain, sim_plain = first_frame("reach-v3", 0.0)
        big, sim_big = first_frame("reach-v3", 0.05)
        assert torch.equal(sim_plain, sim_big)  # rendering only: the simulation is the same
        assert ((plain - big).abs().sum(-3) > 30).sum() >= 4  # a blob of changed pixels
        # no "goal" site in button-press-topdown: the views are the benchmark's
        assert torch.equal(first_frame("button-press-topdown-v3", 0.0)[0], first_frame("button-press-topdown-v3", 0.05)[0])
        with pytest.raises(ValueError, match="goal_marker_size must be >= 0"):
            MetaWorldEnv("reach-v3", goal_marker_size=-0.1)


class TestScriptedExpert:
    @pytest.mark.parametrize("task", ["reach-v3", "button-press-topdown-v3"])
    def test_solves_through_env(self, task):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv
        from edar_rl.envs.libs.metaworld_experts import run_expert_episode

        env = MetaWorldEnv(task, render=False)
        for episode in (0, 7):
            traj = run_expert_episode(env, episode_index=episode)
            assert traj["next", SUCCESS_KEY][-1].item(), f"{task} episode {episode} not solved"
            assert traj["next", "terminated"][-1].item()
            assert not traj["next", SUCCESS_KEY][0].item()
            assert (traj[EPISODE_INDEX_KEY] == episode).all()
        assert not env.terminate_on_success  # restored

    def test_success_latches(self):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv
        from edar_rl.envs.libs.metaworld_experts import MetaWorldExpertPolicy

        env = MetaWorldEnv("reach-v3", render=False, max_episode_steps=150)
        td = env.rollout(150, MetaWorldExpertPolicy("reach-v3"))
        success = td["next", SUCCESS_KEY].squeeze(-1)
        first = int(success.int().argmax())
        assert success[first:].all() and not success[:first].any()
        assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()

    def test_expert_function_and_errors(self):
        from tensordict import TensorDict

        from edar_rl.envs.libs.metaworld_experts import MetaWorldExpertPolicy, scripted_expert

        action = scripted_expert("push-v3")(np.zeros(39))
        assert action.shape == (4,) and action.dtype == np.float32 and np.abs(action).max() <= 1
        with pytest.raises(KeyError, match="sim_state.*Keys present"):
            MetaWorldExpertPolicy("push-v3")(TensorDict({"x": torch.zeros(1)}))
        noisy = MetaWorldExpertPolicy("push-v3", noise_std=0.5, generator=torch.Generator().manual_seed(0))
        out = noisy(TensorDict({SIM_STATE_KEY: torch.zeros(3, 39)}, batch_size=[3]))
        assert out["action"].shape == (3, 4) and out["action"].abs().max() <= 1


@needs_metaworld
@pytest.mark.metaworld
@pytest.mark.slow
class TestBatched:
    def test_serial_and_collector(self):
        from torchrl.collectors import Collector
        from torchrl.envs.utils import check_env_specs

        from edar_rl.envs.libs.metaworld import make_metaworld_env
        from edar_rl.envs.libs.metaworld_experts import MetaWorldExpertPolicy

        env = make_metaworld_env(["reach-v3", "push-v3"], serial=True, image_size=16, camera_names=("corner",))
        check_env_specs(env)
        td = env.reset()
        assert td[IMAGE_KEY].shape == (2, 1, 3, 16, 16)
        assert list(td[INSTRUCTION_KEY]) == [TASK_INSTRUCTIONS["reach-v3"], TASK_INSTRUCTIONS["push-v3"]]
        collector = Collector(
            env,
            MetaWorldExpertPolicy(["reach-v3", "push-v3"]),
            frames_per_batch=20,
            total_frames=40,
            auto_register_policy_transforms=False,
        )
        batches = list(collector)
        collector.shutdown()
        assert len(batches) == 2 and batches[0].batch_size == (2, 10)
        assert batches[0]["next", SIM_STATE_KEY].shape == (2, 10, 39)

    def test_envs_per_task_split_episodes(self):
        from edar_rl.envs.libs.metaworld import make_metaworld_env

        env = make_metaworld_env("reach-v3", envs_per_task=2, serial=True, render=False)
        assert env.reset()[EPISODE_INDEX_KEY].squeeze(-1).tolist() == [0, 1]
        assert env.reset()[EPISODE_INDEX_KEY].squeeze(-1).tolist() == [2, 3]
        env.set_episode_index(10)
        assert env.reset()[EPISODE_INDEX_KEY].squeeze(-1).tolist() == [10, 10]

    def test_parallel(self):
        from torchrl.envs.utils import check_env_specs

        from edar_rl.envs.libs.metaworld import make_metaworld_env

        env = make_metaworld_env(["reach-v3", "drawer-open-v3"], image_size=16, camera_names=("corner",))
        try:
            check_env_specs(env)
            td = env.reset(list_of_kwargs=[{"episode_index": 5}, {"episode_index": 6}])
            assert td[EPISODE_INDEX_KEY].squeeze(-1).tolist() == [5, 6]
            assert td[IMAGE_KEY].shape == (2, 1, 3, 16, 16) and td[IMAGE_KEY].any()
            env.set_render_images(False)
            nxt = env.rand_step(td)["next"]
            assert not nxt[IMAGE_KEY].any()
            assert list(nxt[INSTRUCTION_KEY]) == [TASK_INSTRUCTIONS["reach-v3"], TASK_INSTRUCTIONS["drawer-open-v3"]]
        finally:
            env.close()
