"""LatentActionTransform / RawChunkTransform: TorchRL's transform contract plus the chunk semantics.

The contract follows ``test/transforms/_transforms_common.py::TransformBase`` of TorchRL:
single / serial / parallel env checks (transform inside and outside the batched env),
no-env use, inside a Compose, inside a model, on a replay buffer, and the inverse.
"""

from __future__ import annotations

import functools
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for the Meta-World test

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.tensor_specs import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, TransformedEnv, check_env_specs
from torchrl.envs.transforms import RewardSum, StepCounter

from edar_rl.normalization import NormalizationStats
from edar_rl.envs.transforms import LatentActionTransform, RawChunkTransform
from edar_rl.keys import (
    ACTION_CHUNK_KEY,
    EXECUTED_CHUNK_KEY,
    EXECUTED_STEPS_KEY,
    LATENT_KEY,
    STATE_KEY,
    VISUAL_TOKENS_KEY,
)
from edar_rl.modules import EDAR, EDARConfig

A, H, N, D = 4, 16, 3, 8


class ChunkStandInEnv(EnvBase):
    """Stand-in env (test only): reward = step index, done after ``horizon`` steps, raises past done.

    Like Meta-World, stepping past ``done`` raises, so a chunk executor that ignores a
    ``done`` mid-chunk fails loudly. Observations: the last action as state, a step
    counter, and constant visual tokens (so decoders that read X_t can).
    """

    def __init__(self, horizon: int = 20, action_scale: float = 1.0):
        super().__init__()
        self.horizon = horizon
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded((A,))),
            count=Unbounded((1,), dtype=torch.int64),
            edar=Composite(visual_tokens=Unbounded((N, D))),
        )
        self.action_spec = Bounded(-action_scale, action_scale, (A,))
        self.reward_spec = Unbounded((1,))
        self.t = 0
        self.tokens = torch.linspace(-1, 1, N * D).reshape(N, D)
        self.executed: list[torch.Tensor] = []

    def _obs(self, state):
        return {STATE_KEY: state, "count": torch.tensor([self.t]), VISUAL_TOKENS_KEY: self.tokens.clone()}

    def _reset(self, td=None):
        self.t = 0
        return TensorDict({**self._obs(torch.zeros(A)), "done": torch.zeros(1, dtype=torch.bool)}, [])

    def _step(self, td):
        if self.t >= self.horizon:
            raise RuntimeError("ChunkStandInEnv stepped past done (Meta-World raises here too)")
        action = td["action"].clone()
        self.executed.append(action)
        self.t += 1
        done = torch.tensor([self.t >= self.horizon])
        return TensorDict({**self._obs(action), "reward": torch.tensor([float(self.t)]), "done": done}, [])

    def _set_seed(self, seed):
        pass


def _stats(scale: float = 0.2) -> NormalizationStats:
    g = torch.Generator().manual_seed(0)
    return NormalizationStats.from_data(action=torch.randn(200, A, generator=g) * scale + 0.1)


def _edar(variant: str = "edar", **kw) -> EDAR:
    torch.manual_seed(0)
    cfg = EDARConfig.from_preset("cpu_tiny", variant=variant, action_dim=A, chunk_size=H, context_dim=D,
                                 num_context_tokens=N, **kw)
    return EDAR(cfg, metadata={"normalization": _stats().to_dict()})


@pytest.fixture(scope="module")
def edar() -> EDAR:
    return _edar()


def _make_env(edar_model, horizon=20, **kw):
    return TransformedEnv(ChunkStandInEnv(horizon), LatentActionTransform(edar_model, **kw))


def _expected_chunk(edar_model, z, context=None, n_exec=8, stats=None):
    stats = stats or _stats()
    with torch.no_grad():
        a = edar_model.decode_actions(z.reshape(-1, *z.shape[-2:]), context)
    return stats.unnormalize_action(a).clamp(-1, 1)[..., :n_exec, :].reshape(*z.shape[:-2], n_exec, A)


class TestLatentActionTransform:
    # -- TorchRL transform contract -------------------------------------------------------
    def test_single_trans_env_check(self, edar):
        env = _make_env(edar)
        check_env_specs(env)
        assert list(env.full_action_spec.keys(True, True)) == [LATENT_KEY]
        assert env.full_action_spec[LATENT_KEY].shape == (4, A)

    def test_serial_trans_env_check(self, edar):
        env = SerialEnv(2, functools.partial(_make_env, edar))
        check_env_specs(env)
        r = env.rollout(3)
        assert r["next", *EXECUTED_STEPS_KEY].squeeze(-1).tolist() == [[8, 8, 4]] * 2

    def test_parallel_trans_env_check(self, edar):
        env = ParallelEnv(2, functools.partial(_make_env, edar), mp_start_method="fork")
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_trans_serial_env_check(self, edar):
        env = TransformedEnv(SerialEnv(2, ChunkStandInEnv), LatentActionTransform(edar))
        check_env_specs(env)
        r = env.rollout(4, break_when_any_done=False)
        assert r["next", *EXECUTED_STEPS_KEY].squeeze(-1).tolist() == [[8, 8, 4, 8]] * 2
        assert r["next", "reward"].squeeze(-1).tolist() == [[36.0, 100.0, 74.0, 36.0]] * 2

    def test_trans_parallel_env_check(self, edar):
        env = TransformedEnv(ParallelEnv(2, ChunkStandInEnv, mp_start_method="fork"), LatentActionTransform(edar))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_a_batched_env_decodes_all_its_chunks_in_one_call(self, edar, monkeypatch):
        calls = []
        decode = edar.decode_actions
        monkeypatch.setattr(edar, "decode_actions", lambda z, *a, **kw: calls.append(z.shape[0]) or decode(z, *a, **kw))
        env = TransformedEnv(SerialEnv(3, ChunkStandInEnv), LatentActionTransform(edar))
        env.rollout(2, break_when_any_done=False)
        assert calls == [3, 3]

    def test_transform_no_env(self, edar):
        t = LatentActionTransform(edar)
        z = torch.randn(3, 4, A)
        out = t.inv(TensorDict({LATENT_KEY: z}, [3]))
        torch.testing.assert_close(out[EXECUTED_CHUNK_KEY], _expected_chunk(edar, z))
        # forward = data path: encode raw chunks (+ context) into the stage-2 latent targets
        chunk, ctx = torch.randn(3, H, A) * 0.2, torch.randn(3, N, D)
        enc = t(TensorDict({ACTION_CHUNK_KEY: chunk, VISUAL_TOKENS_KEY: ctx}, [3]))
        with torch.no_grad():
            ref = edar.encode(_stats().normalize_action(chunk), ctx)
        torch.testing.assert_close(enc[LATENT_KEY], ref)

    def test_transform_compose(self, edar):
        t = Compose(StepCounter(), LatentActionTransform(edar))
        env = TransformedEnv(ChunkStandInEnv(), t)
        check_env_specs(env)
        r = env.rollout(3)
        # StepCounter sits before the chunk executor: it counts base-env steps
        assert r["next", "step_count"].squeeze(-1).tolist() == [8, 16, 20]
        z = torch.randn(2, 4, A)
        out = Compose(LatentActionTransform(edar)).inv(TensorDict({LATENT_KEY: z}, [2]))
        torch.testing.assert_close(out[EXECUTED_CHUNK_KEY], _expected_chunk(edar, z))

    def test_transforms_after_it_run_once_per_chunk_and_keep_their_state(self, edar):
        env = TransformedEnv(ChunkStandInEnv(), Compose(LatentActionTransform(edar), RewardSum(), StepCounter()))
        check_env_specs(env)
        r = env.rollout(3)
        assert r["next", "episode_reward"].squeeze(-1).tolist() == [36.0, 136.0, 210.0]
        assert r["next", "step_count"].squeeze(-1).tolist() == [1, 2, 3]  # counts chunks, not env steps

    def test_transform_model(self, edar):
        t = LatentActionTransform(edar)
        model = nn.Sequential(t, nn.Identity())
        td = TensorDict({ACTION_CHUNK_KEY: torch.randn(2, H, A), VISUAL_TOKENS_KEY: torch.randn(2, N, D)}, [2])
        assert model(td)[LATENT_KEY].shape == (2, 4, A)

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, edar, rbclass):
        rb = rbclass(storage=LazyTensorStorage(10), transform=LatentActionTransform(edar), batch_size=4)
        data = TensorDict({ACTION_CHUNK_KEY: torch.randn(10, H, A), VISUAL_TOKENS_KEY: torch.randn(10, N, D)}, [10])
        rb.extend(data)  # the inverse passes raw data (no latent) through
        sample = rb.sample()
        assert sample[LATENT_KEY].shape == (4, 4, A)
        assert LATENT_KEY not in rb.storage[:].keys(True)  # stored raw, encoded on the sample path

    def test_transform_inverse(self, edar):
        t = LatentActionTransform(edar, n_exec=5, normalization=_stats(), latent_key=("agent", "z"))
        z = torch.randn(4, A)
        out = t.inv(TensorDict({("agent", "z"): z}, []))
        torch.testing.assert_close(out[EXECUTED_CHUNK_KEY], _expected_chunk(edar, z[None], n_exec=5)[0])
        assert ("agent", "z") in out.keys(True)

    # -- chunk semantics ------------------------------------------------------------------
    def test_executes_the_decoded_unnormalised_chunk(self, edar):
        env = _make_env(edar)
        td = env.reset()
        z = torch.randn(4, A)
        td.set(LATENT_KEY, z)
        out = env.step(td)
        expected = _expected_chunk(edar, z[None])[0]
        executed = torch.stack(env.base_env.executed)
        torch.testing.assert_close(executed, expected)
        torch.testing.assert_close(out["next", *EXECUTED_CHUNK_KEY], expected)
        assert out["next", *EXECUTED_STEPS_KEY].item() == 8
        assert out["next", "reward"].item() == sum(range(1, 9))  # rewards summed
        torch.testing.assert_close(out["next", *STATE_KEY], expected[-1])  # last observation
        assert torch.equal(out[LATENT_KEY], z)  # the latent stays for the replay buffer

    def test_done_mid_chunk_stops_execution(self, edar):
        env = _make_env(edar, horizon=11)
        r = env.rollout(5, policy=None)  # the env raises if stepped past done
        assert len(env.base_env.executed) == 11
        assert r["next", *EXECUTED_STEPS_KEY].squeeze(-1).tolist() == [8, 3]
        assert r["next", "reward"].squeeze(-1).tolist() == [36.0, 9.0 + 10.0 + 11.0]
        assert r["next", "done"].squeeze(-1).tolist() == [False, True]

    def test_reset_fills_executed_entries(self, edar):
        td = _make_env(edar).reset()
        assert torch.equal(td[EXECUTED_CHUNK_KEY], torch.zeros(8, A))
        assert td[EXECUTED_STEPS_KEY].item() == 0

    def test_clips_to_action_bounds(self, edar):
        env = TransformedEnv(ChunkStandInEnv(action_scale=0.05), LatentActionTransform(edar))
        td = env.reset().set(LATENT_KEY, torch.randn(4, A) * 5)
        env.step(td)
        assert torch.stack(env.base_env.executed).abs().max() <= 0.05 + 1e-7
        env = TransformedEnv(ChunkStandInEnv(action_scale=0.05), LatentActionTransform(edar, clip_actions=False))
        env.step(env.reset().set(LATENT_KEY, torch.randn(4, A) * 5))
        assert torch.stack(env.base_env.executed).abs().max() > 0.05

    @pytest.mark.parametrize("bad", [float("nan"), float("inf")])
    def test_refuses_non_finite_latents_before_the_simulator(self, edar, bad):
        env = _make_env(edar)
        z = torch.zeros(4, A)
        z[1, 2] = bad
        with pytest.raises(ValueError, match="non-finite"):
            env.step(env.reset().set(LATENT_KEY, z))
        assert env.base_env.executed == []

    def test_missing_latent_names_key_and_lists_present(self, edar):
        env = _make_env(edar)
        with pytest.raises(KeyError, match=r"must write \('edar', 'latent'\).*Keys present.*count"):
            env.step(env.reset())

    def test_main_text_mask_decodes_with_current_visual_tokens(self):
        model = _edar(decoder_mask="main_text")
        assert model.decode_actions_needs_context
        env = _make_env(model)
        td = env.reset()
        z = torch.randn(4, A)
        env.step(td.set(LATENT_KEY, z))
        ctx = env.base_env.tokens[None]
        torch.testing.assert_close(torch.stack(env.base_env.executed), _expected_chunk(model, z[None], ctx)[0])
        t = LatentActionTransform(model)
        with pytest.raises(KeyError, match="visual tokens.*VisualTokens"):
            t.inv(TensorDict({LATENT_KEY: z}, []))

    def test_action_only_variant_needs_no_context(self):
        model = _edar("action_only")
        env = TransformedEnv(ChunkStandInEnv(), LatentActionTransform(model))
        check_env_specs(env)
        out = LatentActionTransform(model)(TensorDict({ACTION_CHUNK_KEY: torch.randn(2, H, A)}, [2]))
        assert out[LATENT_KEY].shape == (2, 4, A)

    def test_collector(self, edar):
        actor = TensorDictModule(lambda s: torch.zeros(*s.shape[:-1], 4, A), in_keys=[STATE_KEY], out_keys=[LATENT_KEY])
        collector = Collector(
            functools.partial(_make_env, edar), actor, frames_per_batch=6, total_frames=12,
            auto_register_policy_transforms=False,
        )
        try:
            for batch in collector:
                assert batch["next", *EXECUTED_STEPS_KEY].flatten().tolist() == [8, 8, 4, 8, 8, 4]
                assert batch[LATENT_KEY].shape == (6, 4, A)
        finally:
            collector.shutdown()

    def test_argument_errors(self, edar):
        with pytest.raises(ValueError, match="n_exec must be in"):
            LatentActionTransform(edar, n_exec=17)
        bare = EDAR(edar.config)
        with pytest.raises(ValueError, match="No action normalisation statistics.*normalization="):
            LatentActionTransform(bare)
        t = LatentActionTransform(bare, normalization="identity")
        z = torch.randn(4, A)
        with torch.no_grad():
            ref = bare.decode_actions(z[None])[0, :8]
        torch.testing.assert_close(t.inv(TensorDict({LATENT_KEY: z}, []))[EXECUTED_CHUNK_KEY], ref)

    def test_clone_keeps_the_class(self, edar):
        t = LatentActionTransform(edar, n_exec=4)
        c = t.clone()
        assert type(c) is LatentActionTransform and c.n_exec == 4 and c.edar is edar


class TestRawChunkTransform:
    def test_env_check_and_same_execution_path(self):
        stats = _stats()
        env = TransformedEnv(ChunkStandInEnv(), RawChunkTransform(H, A, normalization=stats))
        check_env_specs(env)
        assert list(env.full_action_spec.keys(True, True)) == [ACTION_CHUNK_KEY]
        env.base_env.executed.clear()
        chunk = torch.randn(H, A)
        out = env.step(env.reset().set(ACTION_CHUNK_KEY, chunk))
        expected = stats.unnormalize_action(chunk).clamp(-1, 1)[:8]
        torch.testing.assert_close(torch.stack(env.base_env.executed), expected)
        torch.testing.assert_close(out["next", *EXECUTED_CHUNK_KEY], expected)
        assert out["next", "reward"].item() == 36.0

    def test_batched_and_done(self):
        env = TransformedEnv(SerialEnv(2, functools.partial(ChunkStandInEnv, 10)), RawChunkTransform(H, A, n_exec=6))
        check_env_specs(env)
        r = env.rollout(2)
        assert r["next", *EXECUTED_STEPS_KEY].squeeze(-1).tolist() == [[6, 4]] * 2

    def test_errors(self):
        with pytest.raises(ValueError, match="n_exec"):
            RawChunkTransform(H, A, n_exec=0)
        t = RawChunkTransform(H, A)
        with pytest.raises(ValueError, match="must end with"):
            t.inv(TensorDict({ACTION_CHUNK_KEY: torch.zeros(H + 1, A)}, []))


@pytest.mark.metaworld
def test_metaworld_latent_actions_with_visual_tokens(edar):
    pytest.importorskip("metaworld")
    from edar_rl.envs.libs.metaworld import MetaWorldEnv
    from edar_rl.vision import VisualTokens, make_image_encoder

    enc = make_image_encoder("offline", image_size=32, patch_size=8, embed_dim=D, token_grid=(1, 3))
    base = MetaWorldEnv("reach-v3", camera_names=("corner",), image_size=32, max_episode_steps=12)
    renders = []
    original = base.render_views

    def counting_render_views():
        renders.append(base._elapsed)
        return original()

    base.render_views = counting_render_views
    env = TransformedEnv(base)
    env.append_transform(LatentActionTransform(edar, n_exec=8))
    env.append_transform(VisualTokens(enc))
    check_env_specs(env)
    renders.clear()
    r = env.rollout(5)  # 12-step horizon: a full chunk, then truncation 4 steps into the second
    assert r["next", *EXECUTED_STEPS_KEY].squeeze(-1).tolist() == [8, 4]
    assert r["next", "truncated"].squeeze(-1).tolist() == [False, True]
    assert r["next", *VISUAL_TOKENS_KEY].shape == (2, 3, D)
    # pixels are rendered at reset and at the end of each chunk only, not on inner steps
    assert renders == [0, 8, 12]
    assert r["next", "observation", "image"].float().mean() > 0
    # the terminal observation (done mid-chunk) was rendered and re-encoded, not left stale
    with torch.no_grad():
        fresh = enc(r["next", "observation", "image"][-1:]).reshape(3, D)
    torch.testing.assert_close(r["next", *VISUAL_TOKENS_KEY][-1], fresh)
    assert not torch.equal(r["next", *VISUAL_TOKENS_KEY][-1], r[VISUAL_TOKENS_KEY][-1])


class _ReplayChunks(nn.Module):
    """Writes the next of a fixed list of chunks, one per call (a stand-in policy)."""

    def __init__(self, chunks):
        super().__init__()
        self.chunks, self.i = chunks, 0

    def forward(self, td):
        td.set(ACTION_CHUNK_KEY, self.chunks[self.i % len(self.chunks)])
        self.i += 1
        return td


@pytest.mark.parametrize("aggregation", ["sum", "mean", "last"])
def test_executor_gives_plain_multiaction_transitions(aggregation):
    """The executor's own inner loop (actions written in place, its reward sum) against TorchRL's
    MultiAction on the same chunks: two envs whose episodes end inside different chunks, auto-reset."""
    from torchrl.envs.transforms import MultiAction

    def rollout(transform):
        env = TransformedEnv(SerialEnv(2, [functools.partial(ChunkStandInEnv, 10), functools.partial(ChunkStandInEnv, 13)]),
                             transform)
        policy = _ReplayChunks(torch.rand(5, 2, 8, A, generator=torch.Generator().manual_seed(0)) * 2 - 1)
        td = env.rollout(5, policy, break_when_any_done=False)
        executed = [torch.stack(e.executed) for e in env._envs]
        return td, executed

    ours, ours_executed = rollout(RawChunkTransform(8, A, reward_aggregation=aggregation, clip_actions=False))
    plain, plain_executed = rollout(MultiAction(action_key="action", chunk_key=ACTION_CHUNK_KEY,
                                                reward_aggregation=aggregation))
    for key in [("next", "reward"), ("next", "done"), ("next", *STATE_KEY), ("next", "count"), "count"]:
        torch.testing.assert_close(ours[key], plain[key], msg=f"{key}")
    for a, b in zip(ours_executed, plain_executed):
        torch.testing.assert_close(a, b)
    assert ours["next", *EXECUTED_STEPS_KEY][:, 1].squeeze(-1).tolist() == [2, 5]  # both episodes end in chunk 2
