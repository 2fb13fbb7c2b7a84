"""Tests of edar_rl.vision.encoders: shapes, frozen-ness, loading through transformers."""

from __future__ import annotations

import json
import os

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from edar_rl.vision import (
    DINOv2Encoder,
    DINOv3Encoder,
    ImageEncoder,
    RandomConvEncoder,
    WeightsNotAvailableError,
    available_encoders,
    make_image_encoder,
)

transformers = pytest.importorskip("transformers")


def _images(batch: int, views: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, views, 3, h, w), dtype=torch.uint8, generator=gen)


def _tiny_dinov3_config(**kw):
    base = dict(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=16,
        num_register_tokens=2,
    )
    base.update(kw)
    return transformers.DINOv3ViTConfig(**base)


def _tiny_dinov2_config(**kw):
    base = dict(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=56,
    )
    base.update(kw)
    return transformers.Dinov2Config(**base)


def _assert_frozen_under_training(encoder: ImageEncoder, images: torch.Tensor) -> None:
    """An optimiser step on a downstream loss must leave the encoder untouched."""
    head = nn.Linear(encoder.embed_dim, 1)
    model = nn.ModuleDict({"encoder": encoder, "head": head})
    model.train()
    assert not encoder.training, "a parent's .train() switched the encoder to training mode"
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    head_before = head.weight.detach().clone()
    # every parameter, the encoder's included, goes to the optimiser (a common user mistake)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-1, weight_decay=0.5)
    tokens = encoder(images)
    assert not tokens.requires_grad
    loss = head(tokens).pow(2).mean()
    loss.backward()
    optim.step()
    assert all(p.grad is None for p in encoder.parameters())
    for k, v in encoder.state_dict().items():
        assert torch.equal(v, before[k]), f"encoder tensor {k} changed"
    assert not torch.equal(head.weight, head_before), "the downstream head did not train"


class TestRandomConvEncoder:
    @pytest.mark.parametrize("size", [(32, 32), (64, 64), (100, 80), (128, 128)])
    @pytest.mark.parametrize("views", [1, 2, 3])
    @pytest.mark.parametrize("token_grid", [None, 2, (2, 4)])
    def test_token_shapes(self, size, views, token_grid):
        enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=token_grid)
        tokens = enc(_images(3, views, *size))
        per_view = 16 if token_grid is None else (4 if token_grid == 2 else 8)
        assert tokens.shape == (3, views * per_view, 16)
        assert tokens.dtype == torch.float32
        assert enc.num_tokens(views) == views * per_view
        assert enc.tokens_per_view == per_view
        assert enc.embed_dim == 16

    def test_defaults_and_factory(self):
        assert available_encoders() == ["offline", "efficientnet_lite0", "dinov3", "dinov2"]
        enc = make_image_encoder()
        assert isinstance(enc, RandomConvEncoder)
        assert enc(_images(2, 2, 64, 64)).shape == (2, 2 * 64, 128)
        with pytest.raises(ValueError, match="unknown image encoder 'resnet'.*available"):
            make_image_encoder("resnet")

    def test_deterministic_weights_and_identity(self):
        a = RandomConvEncoder(token_grid=2, seed=3)
        b = RandomConvEncoder(token_grid=2, seed=3)
        c = RandomConvEncoder(token_grid=2, seed=4)
        x = _images(2, 2, 64, 64)
        assert torch.equal(a(x), b(x))
        assert a.identity == b.identity
        assert a.identity["weights_sha256"] != c.identity["weights_sha256"]
        assert a.identity["pretrained"] is False
        json.dumps(a.identity)  # the identity is a cache key: it must be JSON-able
        # resolution and pooling are part of the identity
        assert RandomConvEncoder(image_size=128).identity["image_size"] == [128, 128]
        assert RandomConvEncoder(token_grid=4).identity != RandomConvEncoder(token_grid=2).identity

    def test_views_are_encoded_independently_view_major(self):
        enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)
        x = _images(2, 3, 32, 32)
        tokens = enc(x)
        for v in range(3):
            single = enc(x[:, v : v + 1])
            assert torch.allclose(tokens[:, 4 * v : 4 * (v + 1)], single, atol=1e-5)

    def test_pooling_matches_naive_block_average(self):
        enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)
        x = _images(2, 1, 32, 32)
        grid = enc._patch_grid(enc.preprocess(x.flatten(0, 1)))  # (2, D, 4, 4)
        ref = torch.stack(
            [grid[..., 2 * r : 2 * r + 2, 2 * c : 2 * c + 2].mean((-1, -2)) for r in range(2) for c in range(2)],
            dim=1,
        )  # (2, 4, D) in row-major token order
        ref = F.layer_norm(ref, ref.shape[-1:])
        assert torch.allclose(enc(x), ref, atol=1e-5)

    def test_tokens_are_informative_and_normalised(self):
        enc = RandomConvEncoder(token_grid=2)
        x = _images(4, 2, 64, 64)
        tokens = enc(x)
        assert torch.allclose(tokens.mean(-1), torch.zeros(()), atol=1e-4)
        assert torch.allclose(tokens.std(-1, unbiased=False), torch.ones(()), atol=1e-3)
        assert not torch.allclose(tokens[0], tokens[1], atol=1e-2), "different images, same tokens"
        # a small change of the image gives a small change of the tokens (random features are smooth)
        shifted = (x.to(torch.int16) + 2).clamp(0, 255).to(torch.uint8)
        cos_small = F.cosine_similarity(enc(shifted), tokens, dim=-1).mean()
        cos_other = F.cosine_similarity(enc(x.flip(0)), tokens, dim=-1).mean()
        assert cos_small > 0.95 > cos_other

    def test_resizes_to_its_resolution(self):
        enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8)
        # one smooth scene rendered at 32 px and at 128 px must give nearly the same tokens
        coarse = torch.rand(1, 3, 6, 6, generator=torch.Generator().manual_seed(0)) * 255
        small = F.interpolate(coarse, size=32, mode="bicubic", align_corners=False)
        big = F.interpolate(coarse, size=128, mode="bicubic", align_corners=False)
        small, big = (t.clamp(0, 255).round().to(torch.uint8)[None] for t in (small, big))
        cos = F.cosine_similarity(enc(big), enc(small), dim=-1)
        assert cos.min() > 0.95
        assert F.cosine_similarity(enc(big), enc(small.flip(-1)), dim=-1).mean() < 0.9

    def test_frozen(self):
        enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)
        assert all(not p.requires_grad for p in enc.parameters())
        enc.train()
        assert not enc.training
        _assert_frozen_under_training(enc, _images(4, 2, 32, 32))

    def test_errors(self):
        enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8)
        with pytest.raises(ValueError, match="channels-last"):
            enc(torch.zeros(2, 1, 32, 32, 3, dtype=torch.uint8))
        with pytest.raises(TypeError, match=r"uint8.*\(images \* 255\)"):
            enc(torch.zeros(2, 1, 3, 32, 32))
        with pytest.raises(ValueError, match=r"\[B, M, 3, H, W\].*unsqueeze"):
            enc(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
        with pytest.raises(ValueError, match="3 \\(RGB\\) channels"):
            enc(torch.zeros(2, 1, 4, 32, 32, dtype=torch.uint8))
        with pytest.raises(ValueError, match="multiple of the patch size"):
            RandomConvEncoder(image_size=30, patch_size=8)
        with pytest.raises(ValueError, match="finer than the patch grid"):
            RandomConvEncoder(image_size=32, patch_size=8, token_grid=8)
        with pytest.raises(ValueError, match="even"):
            RandomConvEncoder(patch_size=5)


class TestDINOv3Encoder:
    @pytest.fixture(scope="class")
    def saved_dir(self, tmp_path_factory):
        path = tmp_path_factory.mktemp("dinov3-tiny")
        torch.manual_seed(0)
        model = transformers.DINOv3ViTModel(_tiny_dinov3_config())
        model.save_pretrained(path)
        return path, model

    def test_save_and_load_through_the_user_path(self, saved_dir):
        path, model = saved_dir
        assert (path / "model.safetensors").is_file()
        enc = make_image_encoder("dinov3", pretrained_path=str(path), image_size=32)
        assert isinstance(enc, DINOv3Encoder)
        x = _images(2, 2, 48, 40)
        tokens = enc(x)
        assert tokens.shape == (2, 2 * 4, 32)  # 32 px / patch 16 -> 2x2 patches per view
        # naive reference: the saved model itself on the same normalised pixels, prefix dropped
        pixels = enc.preprocess(x.flatten(0, 1))
        model.eval()
        with torch.no_grad():
            ref = model(pixel_values=pixels).last_hidden_state[:, 1 + 2 :]  # CLS + 2 registers
        assert torch.allclose(tokens, ref.reshape(2, 8, 32), atol=1e-5)
        identity = enc.identity
        assert identity["name"] == "dinov3" and identity["model_type"] == "dinov3_vit"
        assert identity["weights"].startswith("local:")
        from_config = DINOv3Encoder(model, weights_id="x", image_size=32)
        assert identity["weights_sha256"] == from_config.identity["weights_sha256"]

    @pytest.mark.parametrize("size,views,grid,expected", [(32, 1, None, 4), (64, 2, None, 32), (64, 3, 2, 12)])
    def test_token_shapes(self, saved_dir, size, views, grid, expected):
        enc = DINOv3Encoder.from_pretrained(saved_dir[0], image_size=size, token_grid=grid)
        assert enc(_images(2, views, 50, 50)).shape == (2, expected, 32)
        assert enc.num_tokens(views) == expected

    def test_preprocessor_config_is_read(self, saved_dir, tmp_path):
        path, model = saved_dir
        local = tmp_path / "with-processor"
        model.save_pretrained(local)
        (local / "preprocessor_config.json").write_text(
            json.dumps({"image_mean": [0.5, 0.5, 0.5], "image_std": [0.25, 0.25, 0.25], "size": {"height": 48, "width": 64}})
        )
        enc = DINOv3Encoder.from_pretrained(local)
        assert enc.image_size == (48, 64)
        assert enc.identity["mean"] == [0.5, 0.5, 0.5]
        assert enc(_images(1, 1, 30, 30)).shape == (1, 3 * 4, 32)

    def test_frozen(self, saved_dir):
        enc = DINOv3Encoder.from_pretrained(saved_dir[0], image_size=32, token_grid=1)
        assert all(not p.requires_grad for p in enc.parameters())
        _assert_frozen_under_training(enc, _images(2, 2, 32, 32))

    def test_from_config_random_init(self):
        enc = make_image_encoder("dinov3", config=_tiny_dinov3_config(num_register_tokens=0), image_size=48, seed=1)
        again = make_image_encoder("dinov3", config=_tiny_dinov3_config(num_register_tokens=0), image_size=48, seed=1)
        assert enc.identity == again.identity and enc.identity["weights"] == "random-init:seed=1"
        assert enc(_images(1, 2, 48, 48)).shape == (1, 18, 32)

    def test_missing_weights_say_how_to_provide_them(self, tmp_path):
        assert os.environ.get("HF_HUB_OFFLINE") == "1"
        with pytest.raises(WeightsNotAvailableError, match="huggingface-cli download.*local-dir") as info:
            make_image_encoder("dinov3")
        assert "pretrained_path=" in str(info.value) and "make_image_encoder('offline')" in str(info.value)
        with pytest.raises(WeightsNotAvailableError, match="no directory at"):
            make_image_encoder("dinov3", pretrained_path=str(tmp_path / "nowhere"))

    def test_wrong_family(self, tmp_path):
        transformers.Dinov2Model(_tiny_dinov2_config()).save_pretrained(tmp_path)
        with pytest.raises(ValueError, match="expects a model of type.*dinov3_vit.*got 'dinov2'"):
            make_image_encoder("dinov3", pretrained_path=str(tmp_path))

    def test_patch_multiple(self, saved_dir):
        with pytest.raises(ValueError, match="multiple of the patch size 16"):
            DINOv3Encoder.from_pretrained(saved_dir[0], image_size=40)


class TestDINOv2Encoder:
    @pytest.mark.parametrize(
        "model_cls,config_kw,prefix",
        [("Dinov2Model", {}, 1), ("Dinov2WithRegistersModel", {"num_register_tokens": 4}, 5)],
    )
    def test_save_and_load(self, tmp_path, model_cls, config_kw, prefix):
        if model_cls == "Dinov2Model":
            config = _tiny_dinov2_config()
        else:
            config = transformers.Dinov2WithRegistersConfig(
                **{**_tiny_dinov2_config().to_dict(), **config_kw, "model_type": "dinov2_with_registers"}
            )
        torch.manual_seed(0)
        model = getattr(transformers, model_cls)(config).eval()
        model.save_pretrained(tmp_path)
        enc = make_image_encoder("dinov2", pretrained_path=str(tmp_path), image_size=56, token_grid=2)
        assert isinstance(enc, DINOv2Encoder)
        x = _images(3, 2, 40, 40)
        tokens = enc(x)
        assert tokens.shape == (3, 8, 32)
        with torch.no_grad():
            hidden = model(pixel_values=enc.preprocess(x.flatten(0, 1))).last_hidden_state[:, prefix:]
        grid = hidden.transpose(1, 2).reshape(6, 32, 4, 4)
        ref = F.adaptive_avg_pool2d(grid, 2).flatten(2).transpose(1, 2).reshape(3, 8, 32)
        assert torch.allclose(tokens, ref, atol=1e-5)
        _assert_frozen_under_training(enc, x)


def test_identity_follows_loaded_weights():
    enc = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, seed=0)
    other = RandomConvEncoder(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, seed=1)
    before = enc.identity["weights_sha256"]
    enc.load_state_dict(other.state_dict())
    assert enc.identity["weights_sha256"] == other.identity["weights_sha256"] != before
