"""Fine-tuning from rollouts: the on-disk buffer, the success filter, the losses, the recipe end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.cli import main
from edar_rl.finetune import (
    AdvantageWeightedFlowLoss,
    ConditionValueNet,
    MixedFinetuneLoss,
    collect_rollouts,
    episode_success,
    load_rollout_buffer,
    make_rollout_buffer,
    make_value_operator,
    rollout_summary,
    sampling_buffer,
    save_rollout_buffer,
    split_batch_size,
    successful_transitions,
)
from edar_rl.objectives.flow_matching import FlowMatchingLoss
from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy

HORIZON = 16  # env steps per rollout episode: 4 policy steps of n_exec=4 (+ the truncation)


def _transitions(episodes: list[int], success: list[bool]) -> TensorDict:
    """Synthetic stored transitions: ``episodes[i]`` is the episode of row i, ``success[i]`` its next-success."""
    n = len(episodes)
    return TensorDict(
        {
            K.EPISODE_KEY: torch.tensor(episodes),
            K.TASK_KEY: torch.zeros(n, dtype=torch.long),
            K.LATENT_KEY: torch.randn(n, 2, 3),
            K.STATE_NORM_KEY: torch.randn(n, 2),
            ("next", K.SUCCESS_KEY): torch.tensor(success).unsqueeze(-1),
        },
        batch_size=[n],
    )


def _tiny_policy() -> LatentFlowPolicy:
    cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=2, token_dim=3, state_dim=2)
    return LatentFlowPolicy(cfg)


def _rl_batch(n: int, state_key=K.STATE_NORM_KEY) -> TensorDict:
    nxt = ("next", *state_key) if isinstance(state_key, tuple) else ("next", state_key)
    return TensorDict(
        {
            K.LATENT_KEY: torch.randn(n, 2, 3),
            state_key: torch.randn(n, 2),
            nxt: torch.randn(n, 2),
            ("next", K.REWARD_KEY): torch.randn(n, 1),
            ("next", K.DONE_KEY): torch.zeros(n, 1, dtype=torch.bool),
            ("next", K.TERMINATED_KEY): torch.tensor([[i % 3 == 0] for i in range(n)]),
        },
        batch_size=[n],
    )


class TestEpisodeSuccess:
    def test_success_anywhere_marks_the_whole_episode(self):
        data = _transitions([0, 0, 0, 1, 1, 2, 2, 2], [False, True, False, False, False, False, False, True])
        assert episode_success(data).tolist() == [True, True, True, False, False, True, True, True]

    def test_order_does_not_matter(self):
        data = _transitions([3, 1, 3, 1, 7], [False, False, True, False, False])
        assert episode_success(data).tolist() == [True, False, True, False, False]

    def test_filter_keeps_only_successful_episodes(self):
        data = _transitions([0, 0, 1, 1, 1, 2], [False, False, False, True, False, False])
        kept = successful_transitions(data)
        assert kept.get(K.EPISODE_KEY).tolist() == [1, 1, 1]
        assert torch.equal(kept.get(K.LATENT_KEY), data.get(K.LATENT_KEY)[2:5])

    def test_no_success_gives_empty(self):
        assert successful_transitions(_transitions([0, 1], [False, False])).batch_size == torch.Size([0])

    def test_missing_key_is_named(self):
        data = _transitions([0], [True]).exclude(("next", K.SUCCESS_KEY))
        with pytest.raises(KeyError, match="success"):
            episode_success(data)

    def test_summary(self):
        data = _transitions([0, 0, 1, 2], [False, True, False, True])
        data.set(K.TASK_KEY, torch.tensor([0, 0, 0, 1]))
        summary = rollout_summary(data, ["a", "b"])
        assert summary["a"] == {"episodes": 2, "successes": 1, "success_rate": 0.5}
        assert summary["b"]["success_rate"] == 1.0


class TestBufferPersistence:
    def test_save_load_round_trip(self, tmp_path):
        rb = make_rollout_buffer(tmp_path / "scratch", max_size=10)
        data = _transitions([0, 0, 1], [False, True, False])
        rb.extend(data)
        save_rollout_buffer(rb, tmp_path / "rb", {"tasks": ["reach-v3"], "max_size": 10})
        assert not (tmp_path / "rb" / "buffer" / "prefetch.pkl").exists()
        loaded, manifest = load_rollout_buffer(tmp_path / "rb")
        assert len(loaded) == 3 and manifest["num_transitions"] == 3 and manifest["tasks"] == ["reach-v3"]
        assert torch.equal(loaded[:].get(K.LATENT_KEY), data.get(K.LATENT_KEY))

    def test_missing_buffer_says_what_is_needed(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="manifest.json"):
            load_rollout_buffer(tmp_path)

    def test_refuses_pickles(self, tmp_path):
        rb = make_rollout_buffer(tmp_path / "scratch", max_size=4)
        rb.extend(_transitions([0], [True]))
        save_rollout_buffer(rb, tmp_path / "rb", {"max_size": 4})
        (tmp_path / "rb" / "buffer" / "prefetch.pkl").write_bytes(b"not for us")
        with pytest.raises(ValueError, match="no pickles"):
            load_rollout_buffer(tmp_path / "rb")


class TestMixing:
    def test_split(self):
        assert split_batch_size(16, 0.25) == (12, 4)
        assert split_batch_size(16, 0.0) == (16, 0)
        assert split_batch_size(16, 0.5, rollouts_available=False) == (0, 16)
        with pytest.raises(ValueError, match="demo_fraction"):
            split_batch_size(16, 1.5)

    def test_sampling_buffer_is_reproducible(self):
        data = _transitions(list(range(10)), [False] * 10)
        a = sampling_buffer(data, torch.Generator().manual_seed(3)).sample(5).get(K.EPISODE_KEY)
        b = sampling_buffer(data, torch.Generator().manual_seed(3)).sample(5).get(K.EPISODE_KEY)
        assert torch.equal(a, b)
        with pytest.raises(ValueError, match="empty"):
            sampling_buffer(data[:0])

    def test_weights_by_counts(self):
        policy = _tiny_policy()
        roll_loss, demo_loss = FlowMatchingLoss(policy), FlowMatchingLoss(policy)
        for loss in (roll_loss, demo_loss):
            loss.set_keys(state=K.STATE_NORM_KEY)
        batch = TensorDict({"rollout": _transitions([0, 0, 1], [True] * 3), "demo": _transitions([5], [True])}, [])
        torch.manual_seed(0)
        out = MixedFinetuneLoss(roll_loss, demo_loss)(batch)
        torch.manual_seed(0)
        ref_r = roll_loss(batch["rollout"])["loss_flow"]
        ref_d = demo_loss(batch["demo"])["loss_flow"]
        torch.testing.assert_close(out["loss_rollout_flow"], 0.75 * ref_r)
        torch.testing.assert_close(out["loss_demo"], 0.25 * ref_d)
        assert float(out["rollout_fraction"]) == 0.75

    def test_empty_batch_is_an_error(self):
        policy = _tiny_policy()
        with pytest.raises(ValueError, match="no samples"):
            MixedFinetuneLoss(FlowMatchingLoss(policy), None)(TensorDict({}, []))


class TestAdvantageWeightedFlowLoss:
    def test_advantage_is_td0(self):
        """The estimator's advantage equals a naive r + gamma (1 - terminated) V(s') - V(s)."""
        policy = _tiny_policy()
        value = make_value_operator(policy, hidden=8)
        loss = AdvantageWeightedFlowLoss(policy, value, gamma=0.9, reward_scale=0.5, beta=2.0, max_weight=1e9)
        data = _rl_batch(6)
        td, adv, target = loss._estimate(data)
        v = value.module(data.get(K.STATE_NORM_KEY)).squeeze(-1)
        v_next = value.module(data.get(("next", *K.STATE_NORM_KEY))).squeeze(-1)
        not_term = (~data.get(("next", K.TERMINATED_KEY))).float().squeeze(-1)
        ref_target = 0.5 * data.get(("next", K.REWARD_KEY)).squeeze(-1) + 0.9 * not_term * v_next
        torch.testing.assert_close(target, ref_target.detach())
        torch.testing.assert_close(adv, (ref_target - v).detach())

    def test_targets_bootstrap_from_a_lagging_critic(self):
        policy = _tiny_policy()
        value = make_value_operator(policy, hidden=8)
        loss = AdvantageWeightedFlowLoss(policy, value, target_tau=0.25)
        before = [p.clone() for p in loss.target_value_network.parameters()]
        with torch.no_grad():
            for p in value.parameters():
                p.add_(1.0)
        loss.value_loss(_rl_batch(4))
        for b, t, o in zip(before, loss.target_value_network.parameters(), value.parameters()):
            torch.testing.assert_close(t, 0.75 * b + 0.25 * o)
        assert not any(p.requires_grad for p in loss.target_value_network.parameters())
        with pytest.raises(ValueError, match="target_tau"):
            AdvantageWeightedFlowLoss(policy, value, target_tau=0.0)

    def test_weights_clip_and_gradients(self):
        policy = _tiny_policy()
        value = make_value_operator(policy, hidden=8)
        loss = AdvantageWeightedFlowLoss(policy, value, beta=0.01, max_weight=3.0)
        out = loss(_rl_batch(8))
        assert float(out["weight_max"]) <= 3.0
        (out["loss_actor"] + out["loss_critic"]).backward()
        assert all(p.grad is not None for p in value.parameters())
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
        assert not out["advantage_mean"].requires_grad

    def test_value_loss_only_touches_the_critic(self):
        policy = _tiny_policy()
        loss = AdvantageWeightedFlowLoss(policy, make_value_operator(policy, hidden=8))
        out = loss.value_loss(_rl_batch(4))
        assert set(out.keys()) == {"loss_critic", "value_mean"}
        out["loss_critic"].backward()
        assert all(p.grad is None for p in policy.parameters())

    def test_nested_state_key(self):
        policy = _tiny_policy()
        key = ("obs", "deep", "state")
        value = make_value_operator(policy, hidden=8, state_key=key)
        loss = AdvantageWeightedFlowLoss(policy, value)
        loss.set_keys(state=key)
        assert math.isfinite(float(loss(_rl_batch(4, state_key=key))["loss_actor"].detach()))

    def test_missing_key_lists_present(self):
        policy = _tiny_policy()
        loss = AdvantageWeightedFlowLoss(policy, make_value_operator(policy, hidden=8))
        with pytest.raises(KeyError, match="reward"):
            loss(_rl_batch(3).exclude(("next", K.REWARD_KEY)))

    def test_other_value_estimators(self):
        policy = _tiny_policy()
        loss = AdvantageWeightedFlowLoss(policy, make_value_operator(policy, hidden=8))
        loss.make_value_estimator("gae", lmbda=0.9)
        assert math.isfinite(float(loss(_rl_batch(5))["loss_actor"].detach()))

    def test_bad_hyperparameters(self):
        policy = _tiny_policy()
        with pytest.raises(ValueError, match="beta"):
            AdvantageWeightedFlowLoss(policy, make_value_operator(policy), beta=0.0)

    def test_value_net_shapes(self):
        net = ConditionValueNet(context_dim=6, state_dim=2, instruction_dim=3, hidden=8)
        assert net(torch.zeros(4, 5, 6), torch.zeros(4, 2), torch.zeros(4, 3)).shape == (4, 1)
        with pytest.raises(ValueError, match="at least one"):
            ConditionValueNet(context_dim=0, state_dim=0, instruction_dim=0)


# -- on the simulator ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def toy_agent(tmp_path_factory):
    """One toy pipeline run (demos -> EDAR -> latent policy), shared by the simulator tests."""
    root = tmp_path_factory.mktemp("finetune")
    data, edar, pol = root / "data", root / "edar", root / "policy"
    assert main(["collect", "--config", "collect_toy", f"out_dir={data}", "num_workers=1", "render=false",
                 "progress=false"]) == 0
    assert main(["train-edar", "--config", "train_edar_toy", f"data.dir={data}", f"out_dir={edar}",
                 "optim.steps=10", "logger.progress=false"]) == 0
    assert main(["train-policy", "--config", "train_policy_toy", f"data.dir={data}", f"edar_dir={edar}/edar",
                 f"out_dir={pol}", "policy_optim.steps=10", "logger.progress=false"]) == 0
    return root


@pytest.fixture(scope="module")
def rollouts(toy_agent):
    from edar_rl.agent import Agent

    agent = Agent.from_pretrained(toy_agent / "policy" / "agent")
    out = toy_agent / "rollouts"
    buffer, manifest = collect_rollouts(agent, ["reach-v3"], episodes_per_task=2, out_dir=out,
                                        max_episode_steps=HORIZON, episode_offset=100)
    return agent, buffer, manifest, out


@pytest.mark.metaworld
@pytest.mark.slow
class TestCollectRollouts:
    def test_contents(self, rollouts):
        agent, buffer, manifest, _ = rollouts
        data = buffer[:]
        per_episode = math.ceil(HORIZON / agent.n_exec)
        assert len(buffer) == 2 * per_episode
        assert manifest["tasks"] == ["reach-v3"] and manifest["episodes"]["reach-v3"]["episodes"] == 2
        assert data.get(K.EPISODE_KEY).tolist() == [0] * per_episode + [1] * per_episode
        assert data.get(K.TASK_KEY).eq(0).all()
        assert data.get(K.EPISODE_INDEX_KEY).reshape(-1).tolist() == [100] * per_episode + [101] * per_episode
        done = data.get(("next", K.DONE_KEY)).reshape(-1)
        assert done.tolist() == ([False] * (per_episode - 1) + [True]) * 2
        cfg = agent.edar.config
        assert data.get(K.LATENT_KEY).shape == (len(buffer), cfg.num_latent_tokens, cfg.latent_dim)
        assert data.get(("next", K.EXECUTED_CHUNK_KEY)).shape == (len(buffer), agent.n_exec, agent.action_dim)
        steps = data.get(("next", K.EXECUTED_STEPS_KEY))
        assert steps.min() >= 1 and steps.max() <= agent.n_exec
        assert int(steps.sum()) == 2 * HORIZON  # every env step of both episodes ran, none twice
        for key in (K.VISUAL_TOKENS_KEY, K.STATE_NORM_KEY, K.INSTRUCTION_EMBEDDING_KEY):
            assert key in data.keys(True, True) and ("next", *key) in data.keys(True, True)
        assert K.INSTRUCTION_KEY not in data.keys()  # no non-tensor data: reloads without unpickling

    def test_latents_decode_to_the_executed_chunk(self, rollouts):
        agent, buffer, _, _ = rollouts
        data = buffer[:]
        with torch.no_grad():
            chunk = agent.edar.decode_actions(data.get(K.LATENT_KEY))[:, : agent.n_exec]
        raw = agent.normalization.unnormalize_action(chunk).clamp(-1, 1)
        torch.testing.assert_close(raw, data.get(("next", K.EXECUTED_CHUNK_KEY)), atol=1e-5, rtol=1e-4)

    def test_rerun_resumes_and_refuses_other_settings(self, rollouts):
        agent, buffer, manifest, out = rollouts
        again, manifest2 = collect_rollouts(agent, ["reach-v3"], episodes_per_task=2, out_dir=out,
                                            max_episode_steps=HORIZON, episode_offset=100)
        assert len(again) == len(buffer) and manifest2["episodes"] == manifest["episodes"]
        torch.testing.assert_close(again[:].get(K.LATENT_KEY), buffer[:].get(K.LATENT_KEY))
        with pytest.raises(ValueError, match="collected with"):
            collect_rollouts(agent, ["reach-v3"], episodes_per_task=3, out_dir=out, max_episode_steps=HORIZON,
                             episode_offset=100)


def _with_success(src: Path, dst: Path, episode: int) -> int:
    """Copy a rollout buffer marking ``episode`` successful at its last step; returns its length."""
    buffer, manifest = load_rollout_buffer(src)
    data = buffer[:].to_tensordict()
    mask = data.get(K.EPISODE_KEY) == episode
    success = data.get(("next", K.SUCCESS_KEY)).clone()
    success[mask.nonzero()[-1]] = True
    data.set(("next", K.SUCCESS_KEY), success)
    rb = make_rollout_buffer(dst / "storage", max_size=manifest["max_size"])
    rb.extend(data)
    save_rollout_buffer(rb, dst, {k: v for k, v in manifest.items() if k != "num_transitions"})
    return int(mask.sum())


def _finetune(toy_agent: Path, out: Path, rollout_dir: Path, *extra: str) -> dict:
    assert main(["finetune", "--config", "finetune_toy", f"agent_dir={toy_agent / 'policy' / 'agent'}",
                 f"data.dir={toy_agent / 'data'}", f"out_dir={out}", f"rollouts.dir={rollout_dir}",
                 "rollouts.collect=false", *extra]) == 0
    return json.loads((out / "summary.json").read_text())


def _changed(a: Path, b: Path) -> bool:
    from edar_rl.agent import Agent

    sa, sb = Agent.from_pretrained(a).policy.state_dict(), Agent.from_pretrained(b).policy.state_dict()
    return any(not torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.metaworld
@pytest.mark.slow
class TestFinetuneRecipe:
    def test_self_imitation(self, toy_agent, rollouts, tmp_path):
        length = _with_success(rollouts[3], tmp_path / "rb", episode=1)
        summary = _finetune(toy_agent, tmp_path / "si", tmp_path / "rb", "eval.episodes_per_task=1")
        assert summary["train_transitions"] == length  # only the successful episode
        assert summary["rollout_per_batch"] == summary["demo_per_batch"] == 8
        assert summary["rollouts"]["reach-v3"]["successes"] == 1
        from edar_rl.agent import Agent

        new = Agent.from_pretrained(tmp_path / "si" / "agent")
        assert new.policy.metadata["finetune"]["method"] == "self_imitation"
        assert new.edar is not None and new.n_exec == rollouts[0].n_exec
        assert _changed(toy_agent / "policy" / "agent", tmp_path / "si" / "agent")
        # the frozen parts are untouched: EDAR and the target statistics
        torch.testing.assert_close(new.policy.target_scale, rollouts[0].policy.target_scale)
        for k, v in new.edar.state_dict().items():
            assert torch.equal(v, rollouts[0].edar.state_dict()[k])
        assert set(summary["eval"]) == {"start", "finetuned"}
        assert "| finetuned |" in (tmp_path / "si" / "results.md").read_text()

    def test_awr_runs(self, toy_agent, rollouts, tmp_path):
        summary = _finetune(toy_agent, tmp_path / "awr", rollouts[3], "method=awr", "eval.enabled=false",
                            "demo_ratio=0.25")
        assert summary["rollout_per_batch"] == 12 and summary["train_transitions"] == len(rollouts[1])
        for key in ("train/loss_rollout_actor", "train/loss_critic", "train/loss_demo", "train/rollout_weight_mean"):
            assert math.isfinite(summary[key]), key
        from edar_rl.trainer import read_scalars

        assert "train/loss_critic" in read_scalars(tmp_path / "awr" / "critic_warmup")
        assert _changed(toy_agent / "policy" / "agent", tmp_path / "awr" / "agent")

    def test_latent_sac(self, toy_agent, tmp_path):
        # online SAC in the noise space of the toy agent's flow policy, on the toy config's two episodes
        args = ["finetune", "--config", "finetune_toy", "method=latent_sac",
                f"agent_dir={toy_agent / 'policy' / 'agent'}", f"out_dir={tmp_path / 'lsac'}"]
        assert main(args) == 0
        summary = json.loads((tmp_path / "lsac" / "summary.json").read_text())
        run = summary["per_task"]["reach-v3"]
        assert run["env_steps"] == 48 and run["episodes"] == 2 and run["updates"] > 0
        assert [e["env_steps"] for e in run["evals"]] == [0, 24, 48]
        task_dir = tmp_path / "lsac" / "reach-v3"
        curve = (task_dir / "eval_curve.csv").read_text().splitlines()
        assert curve[0].split(",")[:2] == ["env_steps", "env_steps_mean"] and len(curve) == 4
        assert (task_dir / "actor" / "model.safetensors").exists() and (task_dir / "checkpoint").exists()
        assert "| reach-v3 |" in (tmp_path / "lsac" / "results.md").read_text()
        # a rerun finds the finished checkpoint and trains nothing more
        assert main(args) == 0
        assert json.loads((tmp_path / "lsac" / "summary.json").read_text())["per_task"]["reach-v3"]["updates"] == \
            run["updates"]

    def test_bad_method(self, tmp_path, capsys):
        # refused with the config check, before the agent or the rollouts are read
        assert main(["finetune", "--config", "finetune_toy", "method=ppo", f"out_dir={tmp_path / 'x'}"]) == 2
        assert "error: method='ppo' is not one of ['self_imitation', 'awr', 'latent_sac']" in capsys.readouterr().err
        assert not (tmp_path / "x").exists()
