"""LatentGymEnv: gymnasium/stable-baselines3 view of EDAR's latent action space (decoding inside TorchRL)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from edar_rl import keys as K
from edar_rl.normalization import NormalizationStats
from edar_rl.modules import EDAR, EDARConfig

_has_metaworld = importlib.util.find_spec("metaworld") is not None
_has_sb3 = importlib.util.find_spec("stable_baselines3") is not None
pytestmark = [
    pytest.mark.metaworld,
    pytest.mark.skipif(not _has_metaworld, reason="pip install edar-rl[metaworld]"),
]

CHUNK, N_EXEC, MAX_STEPS = 16, 8, 40  # 5 gym steps (chunks) per episode


def _edar() -> EDAR:
    torch.manual_seed(0)
    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=CHUNK, context_dim=8, num_context_tokens=3)
    stats = NormalizationStats.from_data(action=torch.rand(200, 4) * 1.6 - 0.8)
    return EDAR(cfg, metadata={"normalization": stats.to_dict()})


def _base():
    from edar_rl.envs.libs.metaworld import MetaWorldEnv

    return MetaWorldEnv("reach-v3", render=False, camera_names=None, max_episode_steps=MAX_STEPS, seed=0)


def _agent(edar: EDAR):
    """A stand-in agent: an untrained tiny flow policy with fitted latent statistics, the given EDAR."""
    from edar_rl.agent import Agent
    from edar_rl.context import ContextSpec
    from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy

    cfg = edar.config
    policy = LatentFlowPolicy(
        FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=cfg.num_latent_tokens, token_dim=cfg.latent_dim)
    )
    policy.fit_target_statistics(torch.randn(256, cfg.num_latent_tokens, cfg.latent_dim) * 0.5 + 0.2)
    stats = NormalizationStats.from_data(
        action=torch.rand(200, 4) * 1.6 - 0.8, state=torch.randn(200, 4), sim_state=torch.randn(200, 39)
    )
    return Agent(policy, edar, context=ContextSpec(), normalization=stats, instruction={"kind": "hashed", "dim": 16},
                 n_exec=N_EXEC, chunk_size=CHUNK, action_dim=4)


@pytest.fixture
def edar() -> EDAR:
    return _edar()


@pytest.fixture
def gym_env(edar):
    from edar_rl.envs.gym_latent import LatentGymEnv, latent_statistics

    loc, scale = latent_statistics(edar, torch.randn(64, CHUNK, 4).clamp(-1, 1), torch.randn(64, 3, 8))
    env = LatentGymEnv.from_edar(edar, _base(), n_exec=N_EXEC, latent_loc=loc, latent_scale=scale)
    yield env
    env.close()


class TestLatentGymEnv:
    def test_spaces(self, gym_env, edar):
        cfg = edar.config
        assert gym_env.action_space.shape == (cfg.num_latent_tokens * cfg.latent_dim,)
        assert float(gym_env.action_space.low.min()) == -1.0 and float(gym_env.action_space.high.max()) == 1.0
        assert gym_env.observation_space.shape == (4 + 39,)
        assert gym_env.observation_space.dtype == np.float32

    @pytest.mark.skipif(not _has_sb3, reason='pip install "edar-rl[sb3]"')
    def test_check_env(self, gym_env):
        from stable_baselines3.common.env_checker import check_env

        check_env(gym_env, warn=True, skip_render_check=True)

    def test_step_decodes_through_the_transform(self, gym_env, edar):
        # What ran in the simulator equals decode(loc + bound * scale * a), un-normalised, clipped, first n_exec.
        obs, info = gym_env.reset(seed=3)
        assert gym_env.observation_space.contains(obs)
        a = np.random.default_rng(0).uniform(-1, 1, gym_env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = gym_env.step(a)
        z = gym_env.latent_loc + gym_env.latent_bound * gym_env.latent_scale * torch.from_numpy(a).reshape(
            gym_env.latent_shape
        )
        with torch.no_grad():
            expected = edar.decode_actions(z[None])[0]
        stats = NormalizationStats.from_dict(edar.metadata["normalization"])
        expected = stats.unnormalize_action(expected)[:N_EXEC].clamp(-1, 1)
        np.testing.assert_allclose(info["executed_chunk"], expected.numpy(), atol=1e-5)
        assert info["executed_steps"] == N_EXEC
        assert isinstance(reward, float) and np.isfinite(reward)
        assert isinstance(info["success"], bool)
        assert not terminated and not truncated

    def test_episode_truncates_after_max_steps(self, gym_env):
        gym_env.reset(seed=0)
        a = np.zeros(gym_env.action_space.shape, np.float32)
        flags = [gym_env.step(a)[2:4] for _ in range(MAX_STEPS // N_EXEC)]
        assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])
        with pytest.raises(RuntimeError, match="call reset"):
            gym_env.step(a)

    def test_action_latent_roundtrip(self, gym_env):
        a = np.linspace(-1, 1, gym_env.action_space.shape[0]).astype(np.float32)
        np.testing.assert_allclose(gym_env.latent_to_action(gym_env.action_to_latent(a)), a, atol=1e-6)

    def test_errors(self, edar):
        from torchrl.envs import TransformedEnv

        from edar_rl.envs.gym_latent import LatentGymEnv

        base = _base()
        with pytest.raises(ValueError, match="LatentActionTransform"):
            LatentGymEnv(base)
        with pytest.raises(KeyError, match="Observations present"):
            LatentGymEnv.from_edar(edar, base, obs_keys=(K.VISUAL_TOKENS_KEY,))
        with pytest.raises(ValueError, match="latent_bound"):
            LatentGymEnv.from_edar(edar, base, latent_bound=0.0)
        assert isinstance(base, TransformedEnv) is False
        base.close()

    def test_from_agent_uses_policy_statistics_and_normalised_obs(self, edar):
        from edar_rl.envs.gym_latent import LatentGymEnv

        agent = _agent(edar)
        policy, stats = agent.policy, agent.normalization
        env = LatentGymEnv.from_agent(agent, _base())
        try:
            torch.testing.assert_close(env.latent_loc, policy.target_loc.expand(env.latent_shape))
            torch.testing.assert_close(env.latent_scale, policy.target_scale.expand(env.latent_shape))
            obs, _ = env.reset(seed=0)
            assert obs.shape == (4 + 39,) and np.isfinite(obs).all()
            raw = env._td  # the TorchRL observation behind obs: raw entries beside the normalised ones
            np.testing.assert_allclose(obs[:4], stats.normalize("state", raw.get(K.STATE_KEY)).numpy(), atol=1e-5)
            np.testing.assert_allclose(obs[4:], stats.normalize("sim_state", raw.get(K.SIM_STATE_KEY)).numpy(),
                                       atol=1e-5)
            a = np.full(env.action_space.shape, 0.5, np.float32)
            *_, info = env.step(a)
            z = policy.target_loc + 3.0 * policy.target_scale * 0.5
            with torch.no_grad():
                expected = stats.unnormalize_action(edar.decode_actions(z.expand(1, *env.latent_shape))[0])
            np.testing.assert_allclose(info["executed_chunk"], expected[:N_EXEC].clamp(-1, 1).numpy(), atol=1e-5)
        finally:
            env.close()

    @pytest.mark.slow
    @pytest.mark.skipif(not _has_sb3, reason='pip install "edar-rl[sb3]"')
    def test_ppo_learns_a_few_hundred_steps(self, gym_env):
        # 64 gym steps = 64 decoded chunks = 512 simulator steps; PPO updates twice.
        from stable_baselines3 import PPO

        model = PPO(
            "MlpPolicy", gym_env, n_steps=32, batch_size=16, n_epochs=2, policy_kwargs={"net_arch": [32, 32]},
            seed=0, device="cpu",
        )
        before = [p.detach().clone() for p in model.policy.parameters()]
        model.learn(total_timesteps=64)
        assert model.num_timesteps == 64
        assert any(not torch.equal(b, p) for b, p in zip(before, model.policy.parameters()))
        obs, _ = gym_env.reset(seed=1)
        action, _ = model.predict(obs, deterministic=False)
        assert gym_env.action_space.contains(np.clip(action, -1, 1))
        _, reward, *_, info = gym_env.step(action)
        assert np.isfinite(info["executed_chunk"]).all() and np.abs(info["executed_chunk"]).max() <= 1.0
        assert np.isfinite(reward)

    @pytest.mark.skipif(not _has_sb3, reason='pip install "edar-rl[sb3]"')
    def test_readme_sac_snippet_learns_a_few_hundred_steps(self, edar):
        # The README's second route, as written there: LatentGymEnv.from_agent + SB3 SAC, one gym step per chunk.
        from stable_baselines3 import SAC

        from edar_rl.envs.gym_latent import LatentGymEnv
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        gym_env = LatentGymEnv.from_agent(_agent(edar), MetaWorldEnv("reach-v3", render=False,
                                                                     max_episode_steps=MAX_STEPS))
        try:
            model = SAC("MlpPolicy", gym_env, learning_starts=50, batch_size=64, seed=0, device="cpu",
                        policy_kwargs={"net_arch": [64, 64]})
            actor_before = [p.detach().clone() for p in model.actor.parameters()]
            critic_before = [p.detach().clone() for p in model.critic.parameters()]
            model.learn(300)
            assert model.num_timesteps == 300 and model.replay_buffer.size() == 300
            stored = model.replay_buffer.actions[:300]
            assert np.abs(stored).max() <= 1.0 and stored.std() > 0.1  # the box SAC explores, tanh-squashed
            # 250 updates reached both networks
            assert any(not torch.equal(b, p) for b, p in zip(actor_before, model.actor.parameters()))
            assert any(not torch.equal(b, p) for b, p in zip(critic_before, model.critic.parameters()))
            obs, _ = gym_env.reset(seed=1)
            action, _ = model.predict(obs, deterministic=True)
            *_, info = gym_env.step(action)
            assert np.isfinite(info["executed_chunk"]).all() and info["executed_steps"] == N_EXEC
        finally:
            gym_env.close()
