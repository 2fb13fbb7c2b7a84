"""EDAR model: shapes, parameter count, decoder mask, context (in)variance, wrappers."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.modules import PRESETS, VARIANTS, EDAR, EDARConfig, EDARDecoderModule, EDAREncoderModule, EDARModule

A, H, D, N = 4, 16, 32, 8


def make(preset: str = "cpu_tiny", variant: str = "edar", **kw) -> EDAR:
    torch.manual_seed(0)
    cfg = EDARConfig.from_preset(preset, variant=variant, action_dim=A, chunk_size=H, context_dim=D,
                                 num_context_tokens=N, **kw)
    return EDAR(cfg).eval()


def expected_parameter_count(cfg: EDARConfig) -> int:
    """Naive count from the configuration, written independently of the model code."""
    d, r, Kt, dl = cfg.hidden_dim, cfg.ffn_ratio, cfg.num_latent_tokens, cfg.latent_dim
    attn = d + (d * 3 * d + 3 * d) + (d * d + d)  # norm + qkv + proj
    ffn = d + (d * r * d + r * d) + (r * d * d + d)  # norm + fc1 + fc2
    enc = (A * d + d) + H * d + Kt * d + (D * d + d) + N * d + cfg.encoder_layers * (attn + ffn) + d + (d * dl + dl)
    dec = (dl * d + d) + Kt * d + H * d + (D * d + d) + N * d
    dec += cfg.decoder_layers * (attn + 2 * ffn) + d + (d * A + A) + (d * D + D)
    return enc + dec


class TestEDAR:
    @pytest.mark.parametrize("variant", sorted(VARIANTS))
    @pytest.mark.parametrize("preset", sorted(PRESETS))
    def test_shapes(self, preset, variant):
        edar = make(preset, variant)
        actions, ctx = torch.randn(2, H, A), torch.randn(2, N, D)
        with torch.no_grad():
            z, a_hat, x_hat = edar(actions, ctx)
            a_only = edar.decode_actions(z, ctx)
        assert z.shape == (2, 4, A)  # latent dim = action dim by default (Appendix A)
        assert a_hat.shape == (2, H, A)
        if edar.config.predict_future:
            assert x_hat.shape == (2, N, D)
        else:
            assert x_hat is None
        torch.testing.assert_close(a_only, a_hat, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize("mask", ["appendix_a", "main_text"])
    @pytest.mark.parametrize("variant", sorted(VARIANTS))
    def test_decoding_only_the_executed_actions(self, variant, mask):
        # what LatentActionTransform asks for: the first n_exec actions, from the first n_exec queries alone
        edar = make("cpu_tiny", variant, decoder_mask=mask)
        z, ctx = torch.randn(3, 4, A), torch.randn(3, N, D)
        with torch.no_grad():
            full = edar.decode(z, ctx)[0]
            for n in (1, 8, H):
                torch.testing.assert_close(edar.decode_actions(z, ctx, num_actions=n), full[:, :n],
                                           rtol=1e-5, atol=1e-5)
        with pytest.raises(ValueError, match="num_actions must be in"):
            edar.decode_actions(z, ctx, num_actions=H + 1)

    def test_paper_parameter_count(self):
        edar = make("paper")
        cfg = edar.config
        assert (cfg.hidden_dim, cfg.num_heads, cfg.encoder_layers, cfg.decoder_layers, cfg.ffn_ratio,
                cfg.num_latent_tokens) == (512, 8, 8, 8, 4, 4)
        assert sum(p.numel() for p in edar.parameters()) == expected_parameter_count(cfg)

    def test_decoder_mask_actions_causal_and_blind_to_visual(self):
        edar = make("cpu_small")
        z, ctx = torch.randn(3, 4, A), torch.randn(3, N, D)
        queries = edar.decoder.action_queries.detach().expand(3, -1, -1).clone()
        with torch.no_grad():
            a_ref, x_ref = edar.decode(z, ctx, action_queries=queries)
            j = 6
            perturbed = queries.clone()
            perturbed[:, j:] += torch.randn_like(perturbed[:, j:])
            a_later, _ = edar.decode(z, ctx, action_queries=perturbed)
            a_vis, x_vis = edar.decode(z, ctx + torch.randn_like(ctx), action_queries=queries)
        assert torch.equal(a_later[:, :j], a_ref[:, :j]), "earlier actions must not see later action queries"
        assert not torch.allclose(a_later[:, j:], a_ref[:, j:])
        assert torch.equal(a_vis, a_ref), "action outputs must not see visual tokens under the Appendix-A mask"
        assert not torch.allclose(x_vis, x_ref), "visual outputs must depend on the visual tokens"

    def test_main_text_mask_lets_actions_see_context(self):
        edar = make("cpu_tiny", decoder_mask="main_text")
        assert edar.decode_actions_needs_context
        z, ctx = torch.randn(2, 4, A), torch.randn(2, N, D)
        with torch.no_grad():
            a1 = edar.decode_actions(z, ctx)
            a2 = edar.decode_actions(z, ctx + 1.0)
        assert not torch.allclose(a1, a2)
        with pytest.raises(ValueError, match="context tokens"):
            edar.decode_actions(z)

    def test_no_context_variant_invariant_to_context(self):
        edar = make("cpu_tiny", "no_context")
        actions = torch.randn(2, H, A)
        with torch.no_grad():
            z1 = edar.encode(actions, torch.randn(2, N, D))
            z2 = edar.encode(actions, torch.randn(2, N, D))
        assert torch.equal(z1, z2)
        full = make("cpu_tiny", "edar")
        with torch.no_grad():
            assert not torch.allclose(full.encode(actions, torch.randn(2, N, D)), full.encode(actions, torch.randn(2, N, D)))

    def test_action_only_needs_no_context(self):
        edar = make("cpu_tiny", "action_only")
        assert not edar.needs_context
        z, a_hat, x_hat = edar(torch.randn(2, H, A))
        assert x_hat is None and a_hat.shape == (2, H, A)

    @pytest.mark.parametrize(
        "bad, match",
        [(torch.randn(2, H + 1, A), "chunk_size=16"), (torch.randn(2, H, A + 3), "action_dim=4")],
    )
    def test_wrong_action_shape_is_refused(self, bad, match):
        with pytest.raises(ValueError, match=match):
            make().encode(bad, torch.randn(2, N, D))

    def test_wrong_context_shape_is_refused(self):
        with pytest.raises(ValueError, match="num_context_tokens=8"):
            make().encode(torch.randn(2, H, A), torch.randn(2, N + 2, D))
        with pytest.raises(ValueError, match="none were given"):
            make().encode(torch.randn(2, H, A), None)

    def test_unknown_preset_and_variant(self):
        with pytest.raises(ValueError, match="valid presets"):
            EDARConfig.from_preset("huge", action_dim=A, chunk_size=H, context_dim=D, num_context_tokens=N)
        with pytest.raises(ValueError, match="valid variants"):
            EDARConfig.from_preset("cpu_tiny", variant="vae", action_dim=A, chunk_size=H, context_dim=D,
                                   num_context_tokens=N)


class TestEDARModules:
    def test_wrappers_with_nested_keys(self):
        edar = make()
        td = TensorDict({("my", "chunk"): torch.randn(2, 3, H, A), ("my", "ctx"): torch.randn(2, 3, N, D)}, [2, 3])
        EDARModule(edar, action_chunk_key=("my", "chunk"), context_key=("my", "ctx"), latent_key=("my", "z"))(td)
        assert td["my", "z"].shape == (2, 3, 4, A)
        assert td[K.ACTION_CHUNK_PRED_KEY].shape == (2, 3, H, A)
        assert td[K.FUTURE_VISUAL_TOKENS_PRED_KEY].shape == (2, 3, N, D)
        z_only = EDAREncoderModule(edar, action_chunk_key=("my", "chunk"), context_key=("my", "ctx"))(td.clone())
        torch.testing.assert_close(z_only[K.LATENT_KEY], td["my", "z"])
        dec = EDARDecoderModule(edar, latent_key=("my", "z"), action_chunk_pred_key=("my", "a"))
        assert dec.in_keys == [("my", "z")]  # Appendix-A mask: decoding needs only Z
        torch.testing.assert_close(dec(td)["my", "a"], td[K.ACTION_CHUNK_PRED_KEY], rtol=1e-5, atol=1e-5)

    def test_missing_key_lists_present_keys(self):
        td = TensorDict({"foo": torch.zeros(2, 1)}, [2])
        with pytest.raises(KeyError, match=r"vla_action.*Keys present: \['foo'\]"):
            EDARModule(make())(td)
