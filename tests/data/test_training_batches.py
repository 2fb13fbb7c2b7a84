"""edar_rl.data.training_batches: batches whose context matches the env's, TargetBuilder, the latent table."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.context import ContextSpec
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.data.training_batches import (
    TargetBuilder,
    add_state_noise,
    context_shape,
    encode_latent_table,
    make_chunk_dataset,
    sample_batch,
)
from edar_rl.modules import EDAR, EDARConfig

H, A = 8, 4


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("training_batches") / "ds", image_size=16)


class TestDatasetGlue:
    def test_sim_state_batch_matches_the_env_side_tokens(self, data_dir):
        spec = ContextSpec(kind="sim_state")
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
        batch = sample_batch(ds, spec, 16, torch.Generator().manual_seed(0))
        # the same cut StateTokens makes on the env's normalised sim state
        expected = spec.state_tokens()(TensorDict({K.SIM_STATE_NORM_KEY: batch.get(K.SIM_STATE_NORM_KEY)}, [16]))
        torch.testing.assert_close(batch.get(K.VISUAL_TOKENS_KEY), expected.get(K.VISUAL_TOKENS_KEY))
        assert context_shape(ds, spec) == tuple(batch.get(K.VISUAL_TOKENS_KEY).shape[-2:])
        # raw state under STATE_KEY, normalised under STATE_NORM_KEY (what the policy reads)
        stats = ds.normalizer
        torch.testing.assert_close(batch.get(K.STATE_NORM_KEY), stats.normalize_state(batch.get(K.STATE_KEY)))

    def test_same_generator_same_batch(self, data_dir):
        spec = ContextSpec(kind="sim_state")
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
        a = sample_batch(ds, spec, 8, torch.Generator().manual_seed(3))
        b = sample_batch(ds, spec, 8, torch.Generator().manual_seed(3))
        assert (a == b).all()

    def test_state_noise_moves_the_policy_state_only(self, data_dir):
        spec = ContextSpec(kind="sim_state")
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
        clean = sample_batch(ds, spec, 512, torch.Generator().manual_seed(3))
        noisy = add_state_noise(clean.clone(), 0.5, torch.Generator().manual_seed(9))
        delta = noisy.get(K.STATE_NORM_KEY) - clean.get(K.STATE_NORM_KEY)
        assert abs(delta.std().item() - 0.5) < 0.03 and abs(delta.mean().item()) < 0.03
        for key in (K.STATE_KEY, K.VISUAL_TOKENS_KEY, K.ACTION_CHUNK_KEY):  # everything else as sampled
            torch.testing.assert_close(noisy.get(key), clean.get(key))
        again = add_state_noise(clean.clone(), 0.5, torch.Generator().manual_seed(9))
        torch.testing.assert_close(again.get(K.STATE_NORM_KEY), noisy.get(K.STATE_NORM_KEY))
        gen = torch.Generator().manual_seed(9)
        assert add_state_noise(clean, 0.0, gen) is clean and torch.equal(gen.get_state(),
                                                                          torch.Generator().manual_seed(9).get_state())
        with pytest.raises(KeyError, match="set state_noise to 0"):
            add_state_noise(clean.exclude(K.STATE_NORM_KEY), 0.1, gen)

    def test_images_use_the_feature_cache(self, data_dir, tmp_path):
        spec = ContextSpec(kind="images", camera_names=("view0", "view1"), image_size=16,
                           encoder_kwargs={"token_grid": 2})
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0, cache_dir=tmp_path / "cache", progress=False)
        assert ds.context == "tokens" and any((tmp_path / "cache").iterdir())
        batch = sample_batch(ds, spec, 4, torch.Generator().manual_seed(0))
        # a cached token equals encoding the stored frame now
        frames = ds.dataset.frames.get(K.IMAGE_KEY)[batch.get(K.INDEX_KEY)]
        with torch.no_grad():
            direct = spec.image_encoder(frames)
        torch.testing.assert_close(batch.get(K.VISUAL_TOKENS_KEY), direct, atol=1e-5, rtol=1e-4)
        assert context_shape(ds, spec) == tuple(direct.shape[-2:])


def _edar(context_tokens: tuple[int, int]) -> EDAR:
    torch.manual_seed(0)
    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=A, chunk_size=H, context_dim=context_tokens[1],
                                 num_context_tokens=context_tokens[0])
    return EDAR(cfg).eval()


class TestTargetBuilder:
    def test_latent_and_raw_targets(self, data_dir):
        spec = ContextSpec(kind="sim_state")
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
        edar = _edar(context_shape(ds, spec))
        table = torch.randn(len(ds.instructions), 6)
        batch = sample_batch(ds, spec, 5, torch.Generator().manual_seed(1))
        latent = TargetBuilder("latent", edar, table)(batch.clone())
        assert latent.get(K.LATENT_KEY).shape == (5, edar.config.num_latent_tokens, edar.config.latent_dim)
        with torch.no_grad():
            ctx = batch.get(K.VISUAL_TOKENS_KEY) if edar.config.encoder_context else None
            torch.testing.assert_close(latent.get(K.LATENT_KEY), edar.encode(batch.get(K.ACTION_CHUNK_KEY), ctx))
        torch.testing.assert_close(latent.get(K.INSTRUCTION_EMBEDDING_KEY), table[batch.get(K.TASK_KEY).long()])
        raw = TargetBuilder("raw_chunk", None, table)
        assert raw.key == K.ACTION_CHUNK_KEY and K.LATENT_KEY not in raw(batch.clone()).keys(True)

    def test_latent_table_targets_equal_encoding_every_batch(self, data_dir):
        spec = ContextSpec(kind="sim_state")
        ds = make_chunk_dataset(data_dir, spec, chunk_size=H, seed=0)
        edar = _edar(context_shape(ds, spec)).eval()
        table = torch.randn(len(ds.instructions), 6)
        latents = encode_latent_table(ds, spec, edar, block=7)  # blocks that cut episodes
        assert latents.shape == (ds.meta.num_frames, edar.config.num_latent_tokens, edar.config.latent_dim)
        torch.testing.assert_close(encode_latent_table(ds, spec, edar, block=64), latents, atol=1e-6, rtol=1e-6)
        plain = TargetBuilder("latent", edar, table)
        looked_up = TargetBuilder("latent", edar, table, latent_table=latents)
        gen = torch.Generator().manual_seed(3)
        for _ in range(3):
            batch = sample_batch(ds, spec, 32, gen)
            a, b = looked_up(batch.clone()), plain(batch.clone())
            torch.testing.assert_close(a.get(K.LATENT_KEY), b.get(K.LATENT_KEY), atol=1e-5, rtol=1e-5)
            assert torch.equal(a.get(K.INSTRUCTION_EMBEDDING_KEY), b.get(K.INSTRUCTION_EMBEDDING_KEY))
