"""EDAR loss: masking, stop-gradient, λ, diagnostics, and a real learning check."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.objectives import EDARLoss, effect_cosine_loss, make_edar_optimizer, masked_action_mse

A, H, D, N = 3, 8, 16, 4


def make(variant: str = "edar", seed: int = 0, **kw) -> EDAR:
    torch.manual_seed(seed)
    return EDAR(EDARConfig.from_preset("cpu_tiny", variant=variant, action_dim=A, chunk_size=H, context_dim=D,
                                       num_context_tokens=N, **kw))


def batch(b: int = 6) -> TensorDict:
    is_pad = torch.zeros(b, H, dtype=torch.bool)
    is_pad[0, 5:] = True
    return TensorDict({
        K.ACTION_CHUNK_KEY: torch.randn(b, H, A),
        K.ACTION_IS_PAD_KEY: is_pad,
        K.VISUAL_TOKENS_KEY: torch.randn(b, N, D),
        K.FUTURE_VISUAL_TOKENS_KEY: torch.randn(b, N, D),
    }, [b])


class TestLossFunctions:
    def test_masked_mse_matches_naive_reference(self):
        pred, target = torch.randn(4, H, A), torch.randn(4, H, A)
        is_pad = torch.rand(4, H) > 0.6
        naive = [((pred[i, h] - target[i, h]) ** 2).tolist() for i in range(4) for h in range(H) if not is_pad[i, h]]
        ref = sum(sum(v) for v in naive) / (len(naive) * A)
        assert math.isclose(masked_action_mse(pred, target, is_pad).item(), ref, rel_tol=1e-5)

    def test_padded_steps_do_not_count(self):
        pred, target = torch.zeros(1, H, A), torch.zeros(1, H, A)
        target[0, -2:] = 100.0
        is_pad = torch.zeros(1, H, dtype=torch.bool)
        is_pad[0, -2:] = True
        assert masked_action_mse(pred, target, is_pad).item() == 0.0
        assert masked_action_mse(pred, target, torch.ones(1, H, dtype=torch.bool)).item() == 0.0  # no NaN

    def test_cosine_loss_per_token_mean(self):
        pred, target = torch.randn(2, N, D), torch.randn(2, N, D)
        ref = torch.stack([1 - torch.dot(pred[b, n], target[b, n]) / (pred[b, n].norm() * target[b, n].norm())
                           for b in range(2) for n in range(N)]).mean()
        torch.testing.assert_close(effect_cosine_loss(pred, target), ref)
        assert effect_cosine_loss(target, target).abs().item() < 1e-5


class TestEDARLoss:
    def test_outputs_and_lambda(self):
        td = batch()
        out = EDARLoss(make(), effect_weight=0.3)(td)
        torch.testing.assert_close(out["loss_eff"], 0.3 * out["eff_cosine_distance"])
        for k in ("act_mse", "eff_cosine_distance", "latent_std"):
            assert not out[k].requires_grad
        assert out["loss_act"].requires_grad

    def test_no_gradient_reaches_target_features(self):
        td = batch()
        target = td[K.FUTURE_VISUAL_TOKENS_KEY].clone().requires_grad_(True)
        td[K.FUTURE_VISUAL_TOKENS_KEY] = target
        out = EDARLoss(make())(td)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        assert target.grad is None

    def test_variants_without_future_have_no_effect_term(self):
        out = EDARLoss(make("action_only"))(batch().exclude(K.VISUAL_TOKENS_KEY, K.FUTURE_VISUAL_TOKENS_KEY))
        assert "loss_eff" not in out.keys() and "loss_act" in out.keys()

    def test_set_keys_nested(self):
        td = batch().rename_key_(K.ACTION_CHUNK_KEY, ("data", "chunk"))
        loss = EDARLoss(make())
        with pytest.raises(KeyError, match="vla_action"):
            loss(td)
        loss.set_keys(action_chunk=("data", "chunk"))
        assert ("data", "chunk") in loss.in_keys
        assert torch.isfinite(loss(td)["loss_act"])

    def test_optimizer_recipe(self):
        model = make()
        optim, sched = make_edar_optimizer(model, total_steps=10)
        assert optim.param_groups[0]["betas"] == (0.9, 0.99) and optim.param_groups[0]["lr"] == 1e-4
        for _ in range(10):
            optim.step()
            sched.step()
        assert math.isclose(optim.param_groups[0]["lr"], 1e-5, rel_tol=1e-6)

    def test_fused_adam_is_the_loop_update(self):
        torch.manual_seed(0)
        fused_model, loop_model = make(), make()
        loop_model.load_state_dict(fused_model.state_dict())
        fused, _ = make_edar_optimizer(fused_model, total_steps=10, lr=1e-2)
        loop, _ = make_edar_optimizer(loop_model, total_steps=10, lr=1e-2, fused=False)
        assert fused.defaults["fused"] and not loop.defaults["fused"]
        for _ in range(5):
            grads = [torch.randn_like(p) for p in fused_model.parameters()]
            for model, opt in ((fused_model, fused), (loop_model, loop)):
                for p, g in zip(model.parameters(), grads, strict=True):
                    p.grad = g.clone()
                opt.step()
        for a, b in zip(fused_model.parameters(), loop_model.parameters(), strict=True):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


class TestLatentNoise:
    """``latent_noise``: the decoder reads a noisy latent (off by default, a departure from the paper)."""

    def test_off_is_the_plain_objective(self):
        model, data = make(), batch()
        plain = EDARLoss(model)(data)
        z, a_hat, x_hat = model(data[K.ACTION_CHUNK_KEY], data[K.VISUAL_TOKENS_KEY])
        assert plain["loss_act"] == masked_action_mse(a_hat, data[K.ACTION_CHUNK_KEY], data[K.ACTION_IS_PAD_KEY])
        assert EDARLoss(model, latent_noise=0.0)(data)["loss_act"] == plain["loss_act"]

    def test_noise_reaches_the_decoder_and_is_relative_to_the_latent_spread(self):
        data = batch(16)
        model = make()
        torch.manual_seed(5)
        noisy = EDARLoss(model, latent_noise=0.3)(data)
        assert noisy["loss_act"] != EDARLoss(model)(data)["loss_act"]
        # the same function with a latent 10x larger (encoder output x10, decoder input /10): a noise of
        # fixed size would matter 10x less; relative noise gives the very same loss
        scaled = make()
        with torch.no_grad():
            scaled.encoder.latent_out.weight.mul_(10.0)
            scaled.encoder.latent_out.bias.mul_(10.0)
            scaled.decoder.latent_in.weight.div_(10.0)
        torch.manual_seed(5)
        again = EDARLoss(scaled, latent_noise=0.3)(data)
        torch.testing.assert_close(again["loss_act"], noisy["loss_act"], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(again["loss_eff"], noisy["loss_eff"], rtol=1e-4, atol=1e-6)

    def test_gradient_still_reaches_the_encoder(self):
        model = make()
        EDARLoss(model, latent_noise=0.5)(batch())["loss_act"].backward()
        assert model.encoder.latent_out.weight.grad.abs().sum() > 0

    def test_negative_is_refused(self):
        with pytest.raises(ValueError, match="latent_noise must be >= 0"):
            EDARLoss(make(), latent_noise=-0.1)


def _synthetic_effect_task(gen: torch.Generator, b: int, scenes: torch.Tensor, chunks: torch.Tensor,
                           effects: torch.Tensor) -> TensorDict:
    """Same chunks, scene-dependent consequences: X_{t+H} = effects[scene, chunk]."""
    s = torch.randint(0, scenes.shape[0], (b,), generator=gen)
    c = torch.randint(0, chunks.shape[0], (b,), generator=gen)
    return TensorDict({
        K.ACTION_CHUNK_KEY: chunks[c] + 0.05 * torch.randn(b, H, A, generator=gen),
        K.ACTION_IS_PAD_KEY: torch.zeros(b, H, dtype=torch.bool),
        K.VISUAL_TOKENS_KEY: scenes[s],
        K.FUTURE_VISUAL_TOKENS_KEY: effects[s, c],
    }, [b])


@pytest.mark.slow
def test_context_lets_edar_explain_effects_an_action_only_latent_cannot():
    """A real learning check: the effect of a chunk depends on the scene.

    The action-only probe (no visual tokens anywhere, future predicted from the
    latent through learned visual queries) can at best predict the average
    consequence of a chunk; EDAR sees the scene and should explain it.
    """
    gen = torch.Generator().manual_seed(0)
    scenes = torch.randn(4, N, D, generator=gen)
    chunks = torch.randn(4, H, A, generator=gen)
    effects = torch.randn(4, 4, N, D, generator=gen)

    def train(variant: str, **kw) -> float:
        model = make(variant, seed=1, **kw)
        loss_fn = EDARLoss(model, effect_weight=1.0)
        optim = torch.optim.Adam(model.parameters(), lr=3e-3)
        g = torch.Generator().manual_seed(2)
        for _ in range(150):
            out = loss_fn(_synthetic_effect_task(g, 32, scenes, chunks, effects))
            optim.zero_grad()
            (out["loss_act"] + out["loss_eff"]).backward()
            optim.step()
        with torch.no_grad():
            return loss_fn(_synthetic_effect_task(torch.Generator().manual_seed(3), 512, scenes, chunks, effects))[
                "eff_cosine_distance"].item()

    edar_eff = train("edar")
    action_only_eff = train("action_only", predict_future=True)
    assert edar_eff < 0.5 * action_only_eff, (edar_eff, action_only_eff)
