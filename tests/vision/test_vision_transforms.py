"""Tests of VisualTokens and StateTokens against TorchRL's transform contract."""

from __future__ import annotations

import pytest
import torch
from _vision_standin_env import StandInImageEnv, make_visual_tokens_env
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv, check_env_specs
from torchrl.envs.transforms import RenameTransform

from edar_rl.keys import IMAGE_KEY, SIM_STATE_KEY, VISUAL_TOKENS_KEY
from edar_rl.vision import (
    AppendStateSegments,
    METAWORLD_STATE_SEGMENTS,
    RandomConvEncoder,
    StateTokens,
    VisualTokens,
)

NUM_VIEWS = 2


def _encoder() -> RandomConvEncoder:
    return RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)


class TestVisualTokens:
    @pytest.mark.parametrize("keep_images", [True, False])
    def test_single_env(self, keep_images):
        env = TransformedEnv(StandInImageEnv(num_views=NUM_VIEWS), VisualTokens(_encoder(), keep_images=keep_images))
        check_env_specs(env)
        spec = env.observation_spec[VISUAL_TOKENS_KEY]
        assert spec.shape == (NUM_VIEWS * 4, 16) and spec.dtype == torch.float32
        assert (IMAGE_KEY in env.observation_spec.keys(True, True)) == keep_images
        rollout = env.rollout(4)
        assert rollout.get(VISUAL_TOKENS_KEY).shape == (4, NUM_VIEWS * 4, 16)
        assert rollout.get(("next", *VISUAL_TOKENS_KEY)).shape == (4, NUM_VIEWS * 4, 16)
        if keep_images:
            # naive reference: the encoder applied to the images the env emitted
            images = rollout.get(("next", *IMAGE_KEY))
            assert torch.allclose(rollout.get(("next", *VISUAL_TOKENS_KEY)), _encoder()(images), atol=1e-5)
        else:
            assert IMAGE_KEY not in rollout.keys(True, True)

    def test_serial_env(self):
        env = SerialEnv(2, make_visual_tokens_env)
        check_env_specs(env)
        assert env.rollout(3).get(VISUAL_TOKENS_KEY).shape == (2, 3, NUM_VIEWS * 4, 16)
        env.close()

    def test_transform_on_batched_env(self):
        env = TransformedEnv(SerialEnv(2, lambda: StandInImageEnv(num_views=NUM_VIEWS)), VisualTokens(_encoder()))
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout.get(VISUAL_TOKENS_KEY).shape == (2, 3, NUM_VIEWS * 4, 16)
        ref = _encoder()(rollout.get(IMAGE_KEY).flatten(0, 1)).reshape(2, 3, NUM_VIEWS * 4, 16)
        assert torch.allclose(rollout.get(VISUAL_TOKENS_KEY), ref, atol=1e-5)
        env.close()

    def test_parallel_env(self):
        # fork keeps this test to ~2 s (spawn re-imports torch in each worker, ~18 s here)
        env = ParallelEnv(2, make_visual_tokens_env, mp_start_method="fork")
        try:
            check_env_specs(env)
            rollout = env.rollout(3)
            assert rollout.get(VISUAL_TOKENS_KEY).shape == (2, 3, NUM_VIEWS * 4, 16)
            ref = _encoder()(rollout.get(IMAGE_KEY).flatten(0, 1)).reshape(2, 3, NUM_VIEWS * 4, 16)
            assert torch.allclose(rollout.get(VISUAL_TOKENS_KEY), ref, atol=1e-5)
        finally:
            env.close()

    @pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
    def test_no_env(self, batch):
        t = VisualTokens(_encoder(), encode_batch_size=3)
        images = torch.randint(0, 256, (*batch, NUM_VIEWS, 3, 40, 40), dtype=torch.uint8)
        td = TensorDict({IMAGE_KEY: images, ("next", *IMAGE_KEY): images.flip(-1)}, batch_size=batch)
        out = t(td)
        assert out.get(VISUAL_TOKENS_KEY).shape == (*batch, NUM_VIEWS * 4, 16)
        flat = images.reshape(-1, NUM_VIEWS, 3, 40, 40)
        ref = _encoder()(flat).reshape(*batch, NUM_VIEWS * 4, 16)
        assert torch.allclose(out.get(VISUAL_TOKENS_KEY), ref, atol=1e-5)
        ref_next = _encoder()(flat.flip(-1)).reshape(*batch, NUM_VIEWS * 4, 16)
        assert torch.allclose(out.get(("next", *VISUAL_TOKENS_KEY)), ref_next, atol=1e-5)

    def test_replay_buffer(self):
        rb = ReplayBuffer(storage=LazyTensorStorage(20), transform=VisualTokens(_encoder(), keep_images=False), batch_size=5)
        images = torch.randint(0, 256, (12, NUM_VIEWS, 3, 32, 32), dtype=torch.uint8)
        rb.extend(TensorDict({IMAGE_KEY: images, "idx": torch.arange(12)}, batch_size=[12]))
        sample = rb.sample()
        assert IMAGE_KEY not in sample.keys(True, True)
        ref = _encoder()(images[sample["idx"]])
        assert torch.allclose(sample.get(VISUAL_TOKENS_KEY), ref, atol=1e-5)
        # the stored data keeps its images: the transform only acts on samples
        assert rb.storage[:].get(IMAGE_KEY).shape == (12, NUM_VIEWS, 3, 32, 32)

    def test_compose_and_nested_keys(self):
        image_key, tokens_key = ("obs", "cams", "rgb"), ("ctx", "tokens")
        env = TransformedEnv(
            StandInImageEnv(num_views=1),
            Compose(
                RenameTransform(in_keys=[IMAGE_KEY], out_keys=[image_key]),
                VisualTokens(_encoder(), image_key=image_key, tokens_key=tokens_key),
            ),
        )
        check_env_specs(env)
        assert env.rollout(2).get(tokens_key).shape == (2, 4, 16)

    def test_errors(self):
        t = VisualTokens(_encoder())
        td = TensorDict({"pixels": torch.zeros(2, 1, 3, 8, 8, dtype=torch.uint8)}, batch_size=[2])
        with pytest.raises(KeyError, match=r"\('observation', 'image'\) not found\. Keys present: \['pixels'\]"):
            t(td)
        channels_last = TensorDict({IMAGE_KEY: torch.zeros(2, 1, 8, 8, 3, dtype=torch.uint8)}, batch_size=[2])
        with pytest.raises(ValueError, match="channels-last"):
            t(channels_last)
        as_float = TensorDict({IMAGE_KEY: torch.zeros(2, 1, 3, 8, 8)}, batch_size=[2])
        with pytest.raises(TypeError, match="expected uint8"):
            t(as_float)
        with pytest.raises(KeyError, match="no image entry.*Keys present"):
            TransformedEnv(StandInImageEnv(), VisualTokens(_encoder(), image_key="pixels")).observation_spec
        with pytest.raises(TypeError, match="expects an ImageEncoder"):
            VisualTokens(torch.nn.Identity())


class TestStateTokens:
    def test_metaworld_split_matches_naive_loop(self):
        t = StateTokens()
        assert t.num_tokens == 5 and t.token_dim == 18
        state = torch.randn(3, 39)
        tokens = t(TensorDict({SIM_STATE_KEY: state}, batch_size=[3])).get(VISUAL_TOKENS_KEY)
        assert tokens.shape == (3, 5, 18)
        for i, (a, b) in enumerate(METAWORLD_STATE_SEGMENTS):
            assert torch.equal(tokens[:, i, : b - a], state[:, a:b])
            assert torch.equal(tokens[:, i, b - a :], torch.zeros(3, 18 - (b - a)))

    def test_custom_segments_and_ids(self):
        t = StateTokens([(0, 2), (5, 6)], segment_ids=True, state_key="s", tokens_key=("a", "b"))
        state = torch.arange(14.0).view(2, 7)
        out = t(TensorDict({"s": state}, batch_size=[2])).get(("a", "b"))
        expected = torch.tensor([[[0.0, 1.0, 1.0, 0.0], [5.0, 0.0, 0.0, 1.0]], [[7.0, 8.0, 1.0, 0.0], [12.0, 0.0, 0.0, 1.0]]])
        assert torch.equal(out, expected)

    def test_env(self):
        env = TransformedEnv(StandInImageEnv(), StateTokens(keep_state=False))
        check_env_specs(env)
        assert env.observation_spec[VISUAL_TOKENS_KEY].shape == (5, 18)
        assert SIM_STATE_KEY not in env.observation_spec.keys(True, True)
        rollout = env.rollout(3)
        assert rollout.get(("next", *VISUAL_TOKENS_KEY)).shape == (3, 5, 18)

    def test_serial_env(self):
        env = SerialEnv(2, lambda: TransformedEnv(StandInImageEnv(), StateTokens()))
        check_env_specs(env)
        env.close()

    def test_errors(self):
        with pytest.raises(ValueError, match="start < stop"):
            StateTokens([(3, 3)])
        t = StateTokens()
        with pytest.raises(ValueError, match="S >= 39"):
            t(TensorDict({SIM_STATE_KEY: torch.zeros(2, 10)}, batch_size=[2]))
        with pytest.raises(KeyError, match=r"sim_state.*not found\. Keys present"):
            t(TensorDict({"x": torch.zeros(2, 39)}, batch_size=[2]))
        with pytest.raises(ValueError, match="fewer than the largest segment stop"):
            TransformedEnv(StandInImageEnv(state_dim=20), StateTokens()).observation_spec


class TestAppendStateSegments:
    def test_nested_keys_replay_buffer_and_missing_key(self):
        t = AppendStateSegments([(1, 3), (5, 6)], state_key=("obs", "proprio"), sim_state_key=("priv", "sim"))
        td = TensorDict({("obs", "proprio"): torch.zeros(4, 2), ("priv", "sim"): torch.arange(28.0).reshape(4, 7)}, [4])
        out = t(td.clone())
        assert torch.equal(out.get(("obs", "proprio"))[1], torch.tensor([0.0, 0.0, 8.0, 9.0, 12.0]))
        rb = ReplayBuffer(storage=LazyTensorStorage(8), transform=t)
        rb.extend(td)
        assert rb.sample(3).get(("obs", "proprio")).shape == (3, 5)
        with pytest.raises(KeyError, match=r"needs \('priv', 'sim'\).*Keys present.*ObservationNorm"):
            t(td.exclude(("priv", "sim")))
        with pytest.raises(ValueError, match="0 <= start < stop"):
            AppendStateSegments([(3, 3)])
