"""Latent-space SAC (noise-space steering of the frozen flow policy): the transform, the networks, the
trainer's learning on a toy task whose right noise is known, and its exact resume after a kill."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from edar_rl import keys as K
from edar_rl.checkpoint import CheckpointError
from edar_rl.envs.transforms import LatentActionTransform
from edar_rl.finetune.latent_sac import (
    ConditionMLP,
    EpisodeEvaluator,
    FlowSteeringTransform,
    LatentSACTrainer,
    absorbing_success_bonus,
    load_sac_actor,
    make_sac_actor,
    make_sac_critic,
)
from torchrl.data.tensor_specs import Bounded

sys.path.insert(0, str(Path(__file__).parent))
from _toy_steering import ACTION_DIM, N_EXEC, TOKENS, TargetChunkEnv, ToyFactory, make_parts  # noqa: E402

STAR = torch.full((TOKENS, ACTION_DIM), 1.0)  # the noise whose decoded chunk the toy task pays for


@pytest.fixture(scope="module")
def parts():
    return make_parts(0)


def _trainer(parts, out_dir, *, evaluator=None, mode="noise", **kwargs):
    policy, edar = parts
    settings = dict(obs_keys=[K.STATE_KEY], hidden=64, depth=2, batch_size=64, utd_ratio=2, gamma=0.9, lr=1e-3,
                    learning_starts=32, success_bonus=1.0,
                    # the toy's rewards are ~1: a unit temperature would outweigh them (Meta-World's are ~10 per step)
                    alpha_init=0.01, log_every=1000)
    settings.update(kwargs)
    return LatentSACTrainer(ToyFactory(policy, edar, STAR, mode=mode), out_dir=out_dir, evaluator=evaluator,
                            **settings)


class TestFlowSteeringTransform:
    def test_noise_mode_integrates_from_the_scaled_action(self, parts):
        policy, _ = parts
        t = FlowSteeringTransform(policy, noise_bound=1.5, state_key=K.STATE_KEY)
        a, s = torch.rand(3, TOKENS * ACTION_DIM) * 2 - 1, torch.randn(3, 2)
        z = t.inv(TensorDict({K.STEERING_ACTION_KEY: a, K.STATE_KEY: s}, [3])).get(K.LATENT_KEY)
        torch.testing.assert_close(z, policy.sample(state=s, z0=1.5 * a.reshape(3, TOKENS, ACTION_DIM)))

    def test_latent_mode_is_a_residual_around_the_deterministic_prediction(self, parts):
        policy, _ = parts
        t = FlowSteeringTransform(policy, mode="latent", residual_scale=0.5, state_key=K.STATE_KEY)
        a, s = torch.rand(3, TOKENS * ACTION_DIM) * 2 - 1, torch.randn(3, 2)
        z = t.inv(TensorDict({K.STEERING_ACTION_KEY: a, K.STATE_KEY: s}, [3])).get(K.LATENT_KEY)
        expected = policy.sample(state=s, deterministic=True) + 0.5 * policy.target_scale * a.reshape(3, TOKENS, -1)
        torch.testing.assert_close(z, expected)

    def test_env_specs_and_execution(self, parts):
        policy, edar = parts
        env = ToyFactory(policy, edar, STAR)(0)
        check_env_specs(env)
        spec = env.full_action_spec[K.STEERING_ACTION_KEY]
        assert isinstance(spec, Bounded) and spec.shape == (TOKENS * ACTION_DIM,)
        assert K.LATENT_KEY not in env.full_action_spec.keys(True, True)
        td = env.reset()
        a = torch.full((TOKENS * ACTION_DIM,), 0.3)
        td.set(K.STEERING_ACTION_KEY, a)
        nxt = env.step(td).get("next")
        with torch.no_grad():
            z = policy.sample(state=td.get(K.STATE_KEY)[None], z0=1.5 * a.reshape(1, TOKENS, ACTION_DIM))
            expected = edar.decode_actions(z)[0, :N_EXEC].clamp(-1, 1)
        torch.testing.assert_close(nxt.get(K.EXECUTED_CHUNK_KEY), expected)

    def test_nested_action_key(self, parts):
        policy, edar = parts
        key = ("rl", "deep", "steer")
        env = TransformedEnv(TargetChunkEnv(lambda s: torch.zeros(N_EXEC, ACTION_DIM)))
        env.append_transform(LatentActionTransform(edar, n_exec=N_EXEC, normalization="identity"))
        env.append_transform(FlowSteeringTransform(policy, action_key=key, state_key=K.STATE_KEY))
        check_env_specs(env)
        assert key in env.full_action_spec.keys(True, True)

    def test_errors(self, parts):
        policy, _ = parts
        with pytest.raises(ValueError, match="mode"):
            FlowSteeringTransform(policy, mode="actions")
        with pytest.raises(ValueError, match="noise_bound"):
            FlowSteeringTransform(policy, noise_bound=0.0)
        t = FlowSteeringTransform(policy, state_key=K.STATE_KEY)
        with pytest.raises(KeyError, match="observation.*Keys present"):
            t.inv(TensorDict({K.STEERING_ACTION_KEY: torch.zeros(1, 4)}, [1]))
        with pytest.raises(KeyError, match="no RL action"):
            t.inv(TensorDict({K.STATE_KEY: torch.zeros(1, 2)}, [1]))
        with pytest.raises(ValueError, match="K \\* d_latent"):
            t.inv(TensorDict({K.STEERING_ACTION_KEY: torch.zeros(1, 5), K.STATE_KEY: torch.zeros(1, 2)}, [1]))
        with pytest.raises(KeyError, match="LatentActionTransform"):
            TransformedEnv(TargetChunkEnv(lambda s: torch.zeros(N_EXEC, ACTION_DIM)),
                           FlowSteeringTransform(policy, state_key=K.STATE_KEY)).full_action_spec


class TestNetworks:
    def test_condition_mlp_flattens_and_pools(self):
        torch.manual_seed(0)
        flat = ConditionMLP([(3, 2), (4,)], 5, hidden=8, depth=1)
        pooled = ConditionMLP([(3, 2), (4,)], 5, pool=[True, False], hidden=8, depth=1)
        tok, s = torch.randn(6, 3, 2), torch.randn(6, 4)
        assert flat(tok, s).shape == (6, 5) and pooled(tok, s).shape == (6, 5)
        # pooling is permutation invariant over tokens, flattening is not
        torch.testing.assert_close(pooled(tok.flip(-2), s), pooled(tok, s))
        assert not torch.allclose(flat(tok.flip(-2), s), flat(tok, s))
        ref = pooled.head(pooled.body(torch.cat([tok.mean(-2), s], -1)))
        torch.testing.assert_close(pooled(tok, s), ref)
        with pytest.raises(ValueError, match="pooled"):
            ConditionMLP([(4,)], 1, pool=[True])
        with pytest.raises(ValueError, match="expects 2 inputs"):
            flat(tok)

    def test_actor_starts_at_the_centre_and_stays_in_bounds(self):
        spec = Bounded(-1.0, 1.0, shape=(6,))
        actor = make_sac_actor([(3,)], [K.STATE_KEY], spec, hidden=16, depth=2)
        td = TensorDict({K.STATE_KEY: torch.randn(5, 3)}, [5])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            a = actor(td.clone()).get(K.STEERING_ACTION_KEY)
        torch.testing.assert_close(a, torch.zeros(5, 6))
        with set_exploration_type(ExplorationType.RANDOM):
            a = actor(td.clone()).get(K.STEERING_ACTION_KEY)
        assert a.abs().max() < 1.0 and a.std() > 0.1
        critic = make_sac_critic([(3,)], [K.STATE_KEY], 6, hidden=16, depth=2)
        out = critic(TensorDict({K.STATE_KEY: torch.randn(5, 3), K.STEERING_ACTION_KEY: a}, [5]))
        assert out.get("state_action_value").shape == (5, 1)
        with pytest.raises(TypeError, match="Bounded"):
            make_sac_actor([(3,)], [K.STATE_KEY], torch.zeros(3))

    def test_absorbing_success_bonus(self):
        # the discounted value of the maximal reward forever, per RL step of n env steps
        bonus = absorbing_success_bonus(reward_scale=0.5, max_step_reward=10.0, gamma_env=0.99, steps_per_action=8)
        assert math.isclose(bonus, sum(0.5 * 10.0 * 8 * (0.99**8) ** k for k in range(20_000)), rel_tol=1e-6)
        with pytest.raises(ValueError, match="gamma_env"):
            absorbing_success_bonus(reward_scale=1.0, max_step_reward=1.0, gamma_env=1.0, steps_per_action=1)


def _cut(trainer, which, monkeypatch):
    loss = trainer.loss_module
    name = {"actor": "actor_loss", "critic": "qvalue_v2_loss"}[which]
    original = getattr(loss, name)

    def detached(td):
        value, meta = original(td)
        return value.detach(), meta

    monkeypatch.setattr(loss, name, detached)


class TestLatentSACTrainer:
    @pytest.mark.parametrize("cut", [None, "actor", "critic"])
    def test_learns_the_known_noise_only_with_both_gradients(self, parts, tmp_path, cut, monkeypatch):
        policy, edar = parts
        evaluator = EpisodeEvaluator(ToyFactory(policy, edar, STAR, offset=1000), range(8), max_steps=2)
        trainer = _trainer(parts, tmp_path, evaluator=evaluator)
        if cut:
            _cut(trainer, cut, monkeypatch)
        summary = trainer.train(200, eval_every=10_000, checkpoint_every=10_000)
        start, final = summary["evals"][0], summary["evals"][-1]
        # a = 0 is the BC policy's deterministic sample: it misses (return -1.05 per episode)
        assert start["success_rate"] == 0.0 and start["return_mean"] < -1.0
        assert summary["env_steps"] == 200 and summary["updates"] == 2 * (100 - 32 + 1)
        # measured: -0.04 learning, -1.05 with the actor cut (it never moves), -0.54 with the critic cut
        if cut is None:
            assert final["return_mean"] > -0.1
        else:
            assert final["return_mean"] < -0.3

    def test_resume_after_a_kill_gives_the_same_run(self, parts, tmp_path):
        kwargs = dict(learning_starts=8, utd_ratio=1, batch_size=16)
        ref = _trainer(parts, tmp_path / "ref", **kwargs)
        ref.train(80, eval_every=10_000, checkpoint_every=20)

        killed = _trainer(parts, tmp_path / "run", **kwargs)
        original = killed.update

        def dies():
            if killed.progress["updates"] == 21:
                raise KeyboardInterrupt("killed")
            return original()

        killed.update = dies
        with pytest.raises(KeyboardInterrupt):
            killed.train(80, eval_every=10_000, checkpoint_every=20)
        assert (tmp_path / "run" / "checkpoint").exists()
        resumed = _trainer(parts, tmp_path / "run", **kwargs)
        summary = resumed.train(80, eval_every=10_000, checkpoint_every=20)
        assert summary["env_steps"] == 80 and summary["updates"] == ref.progress["updates"]
        for a, b in zip(ref.loss_module.state_dict().values(), resumed.loss_module.state_dict().values()):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(ref.buffer[:].get(K.STEERING_ACTION_KEY), resumed.buffer[:].get(K.STEERING_ACTION_KEY),
                                   rtol=0, atol=0)
        # a finished run asked again returns its summary without training
        again = _trainer(parts, tmp_path / "run", **kwargs).train(80)
        assert again["updates"] == summary["updates"]

    def test_replay_round_trip_keeps_rows_and_cursor(self, tmp_path):
        from edar_rl.finetune.latent_sac import load_replay, save_replay
        from edar_rl.finetune.rollouts import make_rollout_buffer

        rb = make_rollout_buffer(tmp_path / "a", max_size=5)
        rb.extend(TensorDict({"x": torch.arange(7.0).unsqueeze(-1)}, [7]))  # wrapped: cursor at 2
        save_replay(rb, tmp_path / "saved", max_size=5)
        assert sum(f.stat().st_size for f in (tmp_path / "saved").rglob("*") if f.is_file()) < 10_000
        back = load_replay(tmp_path / "saved", scratch_dir=tmp_path / "b", max_size=5)
        assert len(back) == 5 and torch.equal(back[:].get("x"), rb[:].get("x"))
        for buffer in (rb, back):  # the next write lands on the same slot
            buffer.extend(TensorDict({"x": torch.tensor([[9.0]])}, [1]))
        assert torch.equal(back[:].get("x"), rb[:].get("x"))
        with pytest.raises(CheckpointError, match="capacity"):
            load_replay(tmp_path / "saved", scratch_dir=tmp_path / "c", max_size=6)

    def test_resume_refuses_other_settings(self, parts, tmp_path):
        _trainer(parts, tmp_path, learning_starts=4, batch_size=8, utd_ratio=1).train(10, checkpoint_every=4)
        with pytest.raises(ValueError, match="other settings.*lr"):
            _trainer(parts, tmp_path, learning_starts=4, batch_size=8, utd_ratio=1, lr=1e-4).train(20)

    def test_saved_actor_reloads(self, parts, tmp_path):
        trainer = _trainer(parts, tmp_path, learning_starts=4, batch_size=8, utd_ratio=1)
        trainer.train(20, checkpoint_every=100)
        actor = load_sac_actor(tmp_path / "actor")
        td = TensorDict({K.STATE_KEY: torch.randn(4, 2)}, [4])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            torch.testing.assert_close(actor(td.clone()).get(K.STEERING_ACTION_KEY),
                                       trainer.actor(td.clone()).get(K.STEERING_ACTION_KEY))
        assert (tmp_path / "logs" / "scalars").exists() and (tmp_path / "summary.json").exists()
        with pytest.raises(CheckpointError):
            load_sac_actor(tmp_path / "checkpoint")

    def test_missing_observation_is_named(self, parts, tmp_path):
        with pytest.raises(KeyError, match="Observations present"):
            _trainer(parts, tmp_path, obs_keys=[K.SIM_STATE_KEY])

    @pytest.mark.slow
    def test_latent_mode_learns_the_known_latent(self, parts, tmp_path):
        # the residual box must reach flow(s, z0*) from flow(s, 0): about one latent unit here
        policy, edar = parts
        evaluator = EpisodeEvaluator(ToyFactory(policy, edar, STAR, offset=1000, mode="latent", residual_scale=1.5),
                                     range(8), max_steps=2)
        trainer = LatentSACTrainer(ToyFactory(policy, edar, STAR, mode="latent", residual_scale=1.5), out_dir=tmp_path,
                                   obs_keys=[K.STATE_KEY], hidden=64, depth=2, batch_size=64, utd_ratio=2, gamma=0.9,
                                   lr=1e-3, learning_starts=32, success_bonus=1.0, alpha_init=0.01, evaluator=evaluator)
        summary = trainer.train(400, eval_every=10_000, checkpoint_every=10_000)
        assert summary["evals"][0]["success_rate"] == 0.0 and summary["evals"][-1]["success_rate"] >= 0.75


@pytest.mark.metaworld
@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="pip install edar-rl[metaworld]")
class TestMetaWorld:
    """The factories on the real env: the agent's transform stack with steering appended, and raw actions."""

    def _agent(self):
        from edar_rl.agent import Agent
        from edar_rl.context import ContextSpec
        from edar_rl.modules import EDAR, EDARConfig
        from edar_rl.normalization import NormalizationStats
        from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy

        torch.manual_seed(0)
        edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16, context_dim=18,
                                           num_context_tokens=5))
        backbone = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=4, context_dim=18,
                                                  num_context_tokens=5, state_dim=4, instruction_dim=16)
        stats = NormalizationStats.from_data(action=torch.rand(200, 4) * 1.6 - 0.8, state=torch.randn(200, 4),
                                             sim_state=torch.randn(200, 39))
        return Agent(LatentFlowPolicy(backbone, num_inference_steps=2), edar, context=ContextSpec(),
                     normalization=stats, instruction={"kind": "hashed", "dim": 16}, n_exec=8, chunk_size=16,
                     action_dim=4)

    def test_steering_the_agent_on_metaworld(self, tmp_path):
        from edar_rl.finetune.latent_sac import AgentSteeringEnvFactory, agent_observation_keys

        agent = self._agent()
        factory = AgentSteeringEnvFactory(agent, "reach-v3", episode_offset=100, max_episode_steps=24)
        env = factory(0)
        check_env_specs(env)
        env.close()
        keys = agent_observation_keys(agent)
        assert keys == [K.VISUAL_TOKENS_KEY, K.STATE_NORM_KEY, K.INSTRUCTION_EMBEDDING_KEY]
        evaluator = EpisodeEvaluator(AgentSteeringEnvFactory(agent, "reach-v3", seed=1000, seed_per_episode=True,
                                                             max_episode_steps=24), range(2), max_steps=4)
        trainer = LatentSACTrainer(factory, out_dir=tmp_path, obs_keys=keys, hidden=32, depth=1, batch_size=8,
                                   learning_starts=4, utd_ratio=1, success_bonus=1.0, evaluator=evaluator)
        summary = trainer.train(48, eval_every=24, checkpoint_every=24)
        # 24-step episodes of 8-step chunks: 3 RL steps each
        assert summary["env_steps"] == 48 and summary["rl_steps"] == 6 and summary["episodes"] == 2
        assert [e["env_steps"] for e in summary["evals"]] == [0, 24, 48]
        assert all(e["env_steps_mean"] == 24 for e in summary["evals"])

    def test_sac_from_scratch_on_raw_actions(self, tmp_path):
        from edar_rl.finetune.latent_sac import MetaWorldRawEnvFactory

        trainer = LatentSACTrainer(MetaWorldRawEnvFactory("reach-v3", max_episode_steps=10), out_dir=tmp_path,
                                   obs_keys=[K.STATE_KEY, K.SIM_STATE_KEY], action_key=K.ACTION_KEY, hidden=32,
                                   depth=1, batch_size=8, learning_starts=4, utd_ratio=1)
        summary = trainer.train(20)
        assert summary["env_steps"] == 20 and summary["rl_steps"] == 20 and summary["updates"] == 17

    def test_train_metaworld_sac_evaluates_on_the_protocol_goals(self, tmp_path):
        from edar_rl.finetune.latent_sac import train_metaworld_sac

        summary = train_metaworld_sac("reach-v3", out_dir=tmp_path, action_space="raw", env_steps=20, eval_episodes=1,
                                      eval_every=20, max_episode_steps=10, hidden=32, depth=1, batch_size=8,
                                      learning_starts=4, utd_ratio=1)
        assert summary["action_space"] == "raw" and summary["env_steps"] == 20
        assert [e["env_steps"] for e in summary["evals"]] == [0, 20]
        assert summary["config"]["gamma"] == pytest.approx(0.99)  # one env step per raw action
        # the absorbing bonus: 10 per step forever at gamma 0.99
        assert summary["config"]["success_bonus"] == pytest.approx(10.0 / (1 - 0.99))
        with pytest.raises(ValueError, match="pass agent="):
            train_metaworld_sac("reach-v3", out_dir=tmp_path / "x", action_space="noise")
        with pytest.raises(ValueError, match="action_space"):
            train_metaworld_sac("reach-v3", out_dir=tmp_path / "x", action_space="actions")
