"""LatentFlowPolicy, its backbone, its actor and FlowMatchingLoss."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from edar_rl.checkpoint import CheckpointError
from edar_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    INSTRUCTION_EMBEDDING_KEY,
    LATENT_KEY,
    STATE_KEY,
    VISUAL_TOKENS_KEY,
)
from edar_rl.objectives.flow_matching import FlowMatchingLoss
from edar_rl.policies import FlowBackboneConfig, FlowPolicyActor, FlowTransformer, LatentFlowPolicy
from edar_rl.policies.backbone import timestep_embedding
from edar_rl.policies.flow_matching import euler_integrate

K, D_LAT, N, D, S, E = 4, 4, 3, 8, 4, 16


def _cfg(**kw) -> FlowBackboneConfig:
    fields = dict(num_tokens=K, token_dim=D_LAT, context_dim=D, num_context_tokens=N, state_dim=S, instruction_dim=E)
    fields.update(kw)
    return FlowBackboneConfig.from_preset("cpu_tiny", **fields)


def _batch(b: int = 6) -> TensorDict:
    return TensorDict(
        {
            LATENT_KEY: torch.randn(b, K, D_LAT),
            VISUAL_TOKENS_KEY: torch.randn(b, N, D),
            STATE_KEY: torch.randn(b, S),
            INSTRUCTION_EMBEDDING_KEY: torch.randn(b, E),
        },
        batch_size=[b],
    )


def _naive_field(net: FlowTransformer, z, tau, ctx, s, e) -> torch.Tensor:
    """The whole token sequence through every block at every call (the computation before the prefix cache),
    with the layout's mask: under "prefix" the condition rows may not attend to the time/action columns."""
    cfg = net.config
    time = net.time_mlp(timestep_embedding(tau, cfg.hidden_dim))
    cond = [net.context_in(ctx) + net.context_pos, net.state_in(s)[:, None], net.instruction_in(e)[:, None]]
    x = torch.cat([*cond, time[:, None], net.action_in(z) + net.action_pos + time[:, None]], dim=1)
    p, length = sum(c.shape[1] for c in cond), x.shape[1]
    mask = None
    if cfg.attention == "prefix":
        mask = torch.ones(length, length, dtype=torch.bool)
        mask[:p, p:] = False
    for block in net.blocks:
        x = block(x, mask)
    return net.head(net.norm_out(x[:, -cfg.num_tokens:]))


def _random_net(attention: str) -> FlowTransformer:
    torch.manual_seed(0)
    net = FlowTransformer(_cfg(attention=attention))
    torch.nn.init.normal_(net.head.weight, std=0.5)  # a non-zero field
    return net


class TestFlowTransformer:
    def test_prefix_cache_equals_the_masked_full_sequence(self):
        net = _random_net("prefix")
        args = [torch.randn(3, K, D_LAT), torch.rand(3), torch.randn(3, N, D), torch.randn(3, S), torch.randn(3, E)]
        out, ref = net(*args), _naive_field(net, *args)
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
        # same function, so the same gradients (training goes through the split path too)
        g_out = torch.autograd.grad(out.square().sum(), list(net.parameters()))
        g_ref = torch.autograd.grad(ref.square().sum(), list(net.parameters()))
        for a, b in zip(g_out, g_ref, strict=True):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
        # and the layout matters: the full layout's condition tokens read the actions
        full = _random_net("full")
        assert not torch.allclose(full(*args), out, atol=1e-3)

    def test_full_layout_is_the_unchanged_computation(self):
        net = _random_net("full")
        args = [torch.randn(3, K, D_LAT), torch.rand(3), torch.randn(3, N, D), torch.randn(3, S), torch.randn(3, E)]
        assert torch.equal(net(*args), _naive_field(net, *args))

    def test_condition_cache_shapes_and_unconditional_prefix(self):
        net = _random_net("prefix")
        cache = net.encode_condition(torch.randn(2, N, D), torch.randn(2, S), torch.randn(2, E))
        assert cache.prefix is None and len(cache.kv) == net.config.depth
        heads = net.config.num_heads
        assert cache.kv[0][0].shape == (2, heads, N + 2, net.config.hidden_dim // heads)
        bare = FlowTransformer(FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=K, token_dim=D_LAT))
        assert bare.encode_condition().kv == () and bare(torch.randn(2, K, D_LAT), torch.rand(2)).shape == (2, K, D_LAT)

    def test_attention_option_and_old_configs(self):
        assert _cfg().attention == "prefix"
        with pytest.raises(ValueError, match="attention must be one of"):
            _cfg(attention="causal")
        old = {k: v for k, v in _cfg().to_dict().items() if k != "attention"}  # a config.json from before
        assert FlowBackboneConfig.from_dict(old).attention == "full"
        assert FlowBackboneConfig.from_dict(_cfg().to_dict()) == _cfg()

    def test_adaln_starts_as_the_token_field_and_conditions_the_actions(self):
        torch.manual_seed(0)
        plain = FlowTransformer(_cfg())
        torch.nn.init.normal_(plain.head.weight, std=0.5)
        ada = FlowTransformer(_cfg(conditioning="adaln"))
        missing, unexpected = ada.load_state_dict(plain.state_dict(), strict=False)
        assert not unexpected and all(k.startswith(("pool.", "modulation.", "out_modulation.")) for k in missing)
        args = [torch.randn(3, K, D_LAT), torch.rand(3), torch.randn(3, N, D), torch.randn(3, S), torch.randn(3, E)]
        # zero-initialised modulation: the untrained adaLN field is the token-prefix field
        torch.testing.assert_close(ada(*args), plain(*args))
        assert ada.pool[0].in_features == N * D + S + E
        for m in (*ada.modulation, ada.out_modulation):
            torch.nn.init.normal_(m.weight, std=0.2)
        ref = self._naive_adaln(ada, *args)
        torch.testing.assert_close(ada(*args), ref, atol=1e-5, rtol=1e-5)
        # the modulation path alone carries the observation to the action tokens
        cut = FlowTransformer(_cfg(conditioning="adaln", depth=1))
        torch.nn.init.normal_(cut.head.weight)
        for m in (*cut.modulation, cut.out_modulation):
            torch.nn.init.normal_(m.weight, std=0.2)
        with torch.no_grad():
            cut.blocks[0].attn.proj.weight.zero_()  # no information through attention
        changed = list(args)
        changed[3] = args[3] + 1.0
        assert not torch.allclose(cut(*changed), cut(*args))

    @staticmethod
    def _naive_adaln(net: FlowTransformer, z, tau, ctx, s, e) -> torch.Tensor:
        """Masked full sequence; the suffix rows modulated by ``time + Pool(obs)`` written out per block."""
        cfg = net.config
        time = net.time_mlp(timestep_embedding(tau, cfg.hidden_dim))
        c = torch.nn.functional.silu(time + net.pool(torch.cat([ctx.flatten(1), s, e], dim=-1)))
        cond = [net.context_in(ctx) + net.context_pos, net.state_in(s)[:, None], net.instruction_in(e)[:, None]]
        p = sum(t.shape[1] for t in cond)
        x = torch.cat([*cond, time[:, None], net.action_in(z) + net.action_pos + time[:, None]], dim=1)
        mask = torch.ones(x.shape[1], x.shape[1], dtype=torch.bool)
        mask[:p, p:] = False
        for block, mod in zip(net.blocks, net.modulation, strict=True):
            sh1, sc1, g1, sh2, sc2, g2 = (t[:, None] for t in mod(c).chunk(6, dim=-1))
            one = torch.ones(1, x.shape[1], 1)
            is_suffix = torch.zeros(1, x.shape[1], 1)
            is_suffix[:, p:] = 1.0
            def m(a):  # the modulation applies to the suffix rows only
                return one + is_suffix * a
            h = block.norm_attn(x) * m(sc1) + is_suffix * sh1
            x = x + m(g1) * block.attn(h, mask)
            h = block.norm_ffn(x) * m(sc2) + is_suffix * sh2
            x = x + m(g2) * block.ffn(h)
        shift, scale = net.out_modulation(c)[:, None].chunk(2, dim=-1)
        return net.head(net.norm_out(x[:, -cfg.num_tokens:]) * (1 + scale) + shift)

    def test_conditioning_option_and_old_configs(self):
        assert _cfg().conditioning == "tokens"
        with pytest.raises(ValueError, match="conditioning must be one of"):
            _cfg(conditioning="film")
        with pytest.raises(ValueError, match="use attention='prefix'"):
            _cfg(conditioning="adaln", attention="full")
        old = {k: v for k, v in _cfg().to_dict().items() if k != "conditioning"}  # a config.json from before
        assert FlowBackboneConfig.from_dict(old).conditioning == "tokens"
        unconditional = FlowTransformer(FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=K, token_dim=D_LAT,
                                                                       conditioning="adaln"))
        assert unconditional.pool is None  # time alone modulates
        assert unconditional(torch.randn(2, K, D_LAT), torch.rand(2)).shape == (2, K, D_LAT)

    def test_pool_size_option_and_old_configs(self):
        default = FlowTransformer(_cfg(conditioning="adaln"))
        # a config.json from before the fields existed builds the same two-layer pool, same keys
        old = {k: v for k, v in _cfg(conditioning="adaln").to_dict().items() if not k.startswith("pool_")}
        assert FlowBackboneConfig.from_dict(old) == _cfg(conditioning="adaln")
        assert [k for k in default.state_dict() if k.startswith("pool.")] == ["pool.0.weight", "pool.0.bias",
                                                                             "pool.2.weight", "pool.2.bias"]
        wide = FlowTransformer(_cfg(conditioning="adaln", pool_hidden_dim=48, pool_layers=4))
        linears = [m for m in wide.pool if isinstance(m, torch.nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [
            (N * D + S + E, 48), (48, 48), (48, 48), (48, wide.config.hidden_dim)]
        assert sum(isinstance(m, torch.nn.SiLU) for m in wide.pool) == 3  # none after the last layer
        args = [torch.randn(3, K, D_LAT), torch.rand(3), torch.randn(3, N, D), torch.randn(3, S), torch.randn(3, E)]
        assert wide(*args).shape == (3, K, D_LAT)
        with pytest.raises(ValueError, match="pool_layers >= 2"):
            _cfg(conditioning="adaln", pool_layers=1)
        with pytest.raises(ValueError, match="set conditioning='adaln'"):
            _cfg(pool_hidden_dim=64)

    def test_shapes_and_zero_init(self):
        net = FlowTransformer(_cfg())
        v = net(torch.randn(2, K, D_LAT), torch.rand(2), torch.randn(2, N, D), torch.randn(2, S), torch.randn(2, E))
        assert v.shape == (2, K, D_LAT)
        assert torch.equal(v, torch.zeros_like(v))  # zero-initialised head: untrained field is 0

    def test_field_depends_on_every_condition_and_time(self):
        torch.manual_seed(0)
        net = FlowTransformer(_cfg())
        torch.nn.init.normal_(net.head.weight)
        args = [torch.randn(2, K, D_LAT), torch.rand(2), torch.randn(2, N, D), torch.randn(2, S), torch.randn(2, E)]
        base = net(*args)
        for i in range(1, 5):
            changed = list(args)
            changed[i] = args[i] + 1.0
            assert not torch.allclose(net(*changed), base), f"argument {i} has no effect"

    def test_condition_mismatch_errors(self):
        net = FlowTransformer(_cfg(instruction_dim=0))
        with pytest.raises(ValueError, match="state_dim=4 but got state=None"):
            net(torch.randn(1, K, D_LAT), torch.rand(1), torch.randn(1, N, D), None)
        with pytest.raises(ValueError, match="without a instruction condition"):
            net(torch.randn(1, K, D_LAT), torch.rand(1), torch.randn(1, N, D), torch.randn(1, S), torch.randn(1, E))

    def test_presets(self):
        assert FlowBackboneConfig.from_preset("paper", num_tokens=4, token_dim=4).hidden_dim == 512
        assert FlowBackboneConfig.from_preset("cpu_small", num_tokens=4, token_dim=4).depth == 4
        with pytest.raises(ValueError, match="Unknown preset"):
            FlowBackboneConfig.from_preset("huge", num_tokens=4, token_dim=4)
        with pytest.raises(ValueError, match="both be > 0"):
            FlowBackboneConfig(num_tokens=4, token_dim=4, context_dim=8)


class TestLatentFlowPolicy:
    @pytest.mark.parametrize("attention", ["prefix", "full"])
    def test_sample_encodes_the_condition_once_and_matches_full_recomputation(self, attention, monkeypatch):
        policy = LatentFlowPolicy(_cfg(attention=attention), num_inference_steps=6)
        policy.net = _random_net(attention)
        policy.set_target_statistics(torch.full((K, D_LAT), 0.5), torch.full((K, D_LAT), 2.0))
        ctx, s, e, z0 = torch.randn(4, N, D), torch.randn(4, S), torch.randn(4, E), torch.randn(4, K, D_LAT)
        calls = []
        encode = policy.net.encode_condition
        monkeypatch.setattr(policy.net, "encode_condition", lambda *a, **kw: calls.append(1) or encode(*a, **kw))
        out = policy.sample(ctx, s, e, z0=z0)
        assert len(calls) == 1
        ref = policy.denormalize_target(
            euler_integrate(lambda z, tau: _naive_field(policy.net, z, tau, ctx, s, e), z0, steps=6))
        if attention == "full":  # existing checkpoints: bit-identical samples
            assert torch.equal(out, ref)
        else:
            torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)

    def test_sample_shapes_for_any_batch(self):
        policy = LatentFlowPolicy(_cfg())
        ctx, s, e = torch.randn(2, 3, N, D), torch.randn(2, 3, S), torch.randn(2, 3, E)
        assert policy(ctx, s, e).shape == (2, 3, K, D_LAT)
        assert policy(ctx[0, 0], s[0, 0], e[0, 0]).shape == (K, D_LAT)

    def test_exploration_type_controls_noise(self):
        torch.manual_seed(0)
        policy = LatentFlowPolicy(_cfg())
        policy.set_target_statistics(torch.full((K, D_LAT), 2.0), torch.full((K, D_LAT), 3.0))
        td = _batch(3)
        args = (td[VISUAL_TOKENS_KEY], td[STATE_KEY], td[INSTRUCTION_EMBEDDING_KEY])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            a, b = policy(*args), policy(*args)
        assert torch.equal(a, b)
        # untrained field is 0: deterministic sampling returns the mode Z0 = 0, de-normalised
        torch.testing.assert_close(a, torch.full_like(a, 2.0))
        with set_exploration_type(ExplorationType.RANDOM):
            c, d = policy(*args), policy(*args)
        assert not torch.equal(c, d)
        # the stored scale is applied to the noise as well: std ~ 3 around 2
        assert 1.5 < (c - 2.0).std().item() < 4.5

    def test_target_statistics(self):
        policy = LatentFlowPolicy(_cfg())
        targets = torch.randn(500, K, D_LAT) * torch.tensor([1.0, 2.0, 3.0, 4.0]) + 5.0
        policy.fit_target_statistics(targets)
        z = policy.normalize_target(targets)
        torch.testing.assert_close(z.mean((0, 1)), torch.zeros(D_LAT), atol=1e-4, rtol=0)
        torch.testing.assert_close(z.std((0, 1), correction=0), torch.ones(D_LAT), atol=1e-4, rtol=0)
        torch.testing.assert_close(policy.denormalize_target(z), targets, atol=1e-4, rtol=1e-5)
        policy.fit_target_statistics(targets, per_token=True)
        assert policy.target_loc.shape == (K, D_LAT)
        with pytest.raises(ValueError, match="scale > 0"):
            policy.set_target_statistics(torch.zeros(D_LAT), torch.zeros(D_LAT))
        with pytest.raises(ValueError, match="must end with"):
            policy.fit_target_statistics(torch.randn(10, K, D_LAT + 1))

    def test_checkpoint_round_trip(self, tmp_path):
        torch.manual_seed(0)
        policy = LatentFlowPolicy(_cfg(), interface="action_only_latent", num_inference_steps=4)
        torch.nn.init.normal_(policy.net.head.weight)
        policy.fit_target_statistics(torch.randn(100, K, D_LAT) * 3)
        policy.save_pretrained(tmp_path / "ckpt", metadata={"edar": "some/path"})
        loaded = LatentFlowPolicy.from_pretrained(tmp_path / "ckpt")
        assert loaded.interface == "action_only_latent" and loaded.num_inference_steps == 4
        assert loaded.backbone_config == policy.backbone_config  # the attention layout included
        assert loaded.metadata == {"edar": "some/path"}
        td = _batch(2)
        args = (td[VISUAL_TOKENS_KEY], td[STATE_KEY], td[INSTRUCTION_EMBEDDING_KEY])
        torch.testing.assert_close(loaded.sample(*args, deterministic=True), policy.sample(*args, deterministic=True))
        with pytest.raises(CheckpointError, match="no config.json"):
            LatentFlowPolicy.from_pretrained(tmp_path)

    def test_rejects_bad_arguments(self):
        with pytest.raises(ValueError, match="interface must be one of"):
            LatentFlowPolicy(_cfg(), interface="tokens")
        with pytest.raises(ValueError, match="num_inference_steps"):
            LatentFlowPolicy(_cfg(), num_inference_steps=0)

    def test_learns_a_conditional_target(self):
        # Tiny but real: the latent is a fixed function of the state; after training, the
        # deterministic sample tracks it far better than the untrained policy's (mode) guess.
        torch.manual_seed(0)
        cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=2, token_dim=2, state_dim=2, hidden_dim=64)
        policy = LatentFlowPolicy(cfg, num_inference_steps=10)
        loss_fn = FlowMatchingLoss(policy)
        opt = torch.optim.Adam(policy.parameters(), lr=3e-3)

        def make(n):
            s = torch.rand(n, 2) * 2 - 1
            z = torch.stack([s * 2.0 + 1.0, s.flip(-1) - 0.5], dim=1)  # (n, 2, 2)
            return TensorDict({STATE_KEY: s, LATENT_KEY: z}, [n])

        policy.fit_target_statistics(make(2000)[LATENT_KEY])
        test = make(64)
        with torch.no_grad():
            before = (policy.sample(state=test[STATE_KEY], deterministic=True) - test[LATENT_KEY]).pow(2).mean()
        for _ in range(300):
            out = loss_fn(make(128))
            opt.zero_grad()
            out["loss_flow"].backward()
            opt.step()
        with torch.no_grad():
            after = (policy.sample(state=test[STATE_KEY], deterministic=True) - test[LATENT_KEY]).pow(2).mean()
        assert after < 0.1 * before, (before, after)


class TestFlowPolicyActor:
    @pytest.mark.parametrize(
        "interface, key", [("latent", LATENT_KEY), ("action_only_latent", LATENT_KEY), ("raw_chunk", ACTION_CHUNK_KEY)]
    )
    def test_one_code_path_for_every_interface(self, interface, key):
        tokens, dim = (16, 4) if interface == "raw_chunk" else (K, D_LAT)
        actor = FlowPolicyActor(LatentFlowPolicy(_cfg(num_tokens=tokens, token_dim=dim), interface=interface))
        td = actor(_batch(3).exclude(LATENT_KEY))
        assert td[key].shape == (3, tokens, dim)

    def test_nested_and_custom_keys(self):
        actor = FlowPolicyActor(
            LatentFlowPolicy(_cfg(context_dim=0, num_context_tokens=0, instruction_dim=0)),
            state_key=("agent", "proprio", "state"),
            out_key=("agent", "z"),
        )
        assert actor.in_keys == [("agent", "proprio", "state")]
        td = actor(TensorDict({("agent", "proprio", "state"): torch.randn(S)}, []))
        assert td["agent", "z"].shape == (K, D_LAT)

    def test_missing_key_names_it_and_lists_present(self):
        actor = FlowPolicyActor(LatentFlowPolicy(_cfg()))
        with pytest.raises(KeyError, match=r"needs .*visual_tokens.*observation"):
            actor(_batch(2).exclude(VISUAL_TOKENS_KEY))

    def test_deterministic_under_exploration_type(self):
        actor = FlowPolicyActor(LatentFlowPolicy(_cfg()))
        torch.nn.init.normal_(actor.module.net.head.weight)
        td = _batch(2).exclude(LATENT_KEY)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            assert torch.equal(actor(td.clone())[LATENT_KEY], actor(td.clone())[LATENT_KEY])


class TestFlowMatchingLoss:
    def test_matches_naive_reference(self):
        torch.manual_seed(0)
        policy = LatentFlowPolicy(_cfg())
        torch.nn.init.normal_(policy.net.head.weight, std=0.1)
        policy.set_target_statistics(torch.full((D_LAT,), 1.0), torch.full((D_LAT,), 2.0))
        loss = FlowMatchingLoss(policy)
        td = _batch(5)
        torch.manual_seed(1)
        out = loss(td)
        # naive: same RNG order as the loss (noise then time)
        torch.manual_seed(1)
        z1 = (td[LATENT_KEY] - 1.0) / 2.0
        z0 = torch.randn_like(z1)
        tau = torch.rand(5)
        zt = (1 - tau[:, None, None]) * z0 + tau[:, None, None] * z1
        v = policy.velocity(zt, tau, td[VISUAL_TOKENS_KEY], td[STATE_KEY], td[INSTRUCTION_EMBEDDING_KEY])
        ref = ((v - (z1 - z0)) ** 2).mean()
        torch.testing.assert_close(out["loss_flow"], ref)
        assert not out["target_norm"].requires_grad and not out["velocity_rms"].requires_grad
        out["loss_flow"].backward()
        assert policy.net.head.weight.grad is not None

    def test_beta_time_sampling_draws_pi0s_times(self):
        torch.manual_seed(0)
        policy = LatentFlowPolicy(_cfg())
        torch.nn.init.normal_(policy.net.head.weight, std=0.1)
        loss = FlowMatchingLoss(policy, time_sampling="beta")
        td = _batch(5)
        torch.manual_seed(1)
        out = loss(td)
        torch.manual_seed(1)
        z1 = td[LATENT_KEY]
        z0 = torch.randn_like(z1)
        tau = 0.999 * (1 - torch.rand(5).pow(1 / 1.5))
        zt = (1 - tau[:, None, None]) * z0 + tau[:, None, None] * z1
        v = policy.velocity(zt, tau, td[VISUAL_TOKENS_KEY], td[STATE_KEY], td[INSTRUCTION_EMBEDDING_KEY])
        torch.testing.assert_close(out["loss_flow"], ((v - (z1 - z0)) ** 2).mean())
        with pytest.raises(ValueError, match="time_sampling must be one of"):
            FlowMatchingLoss(policy, time_sampling="cosine")

    def test_pad_mask_excludes_padded_chunk_steps(self):
        torch.manual_seed(0)
        cfg = _cfg(num_tokens=6, token_dim=2, context_dim=0, num_context_tokens=0, instruction_dim=0)
        policy = LatentFlowPolicy(cfg, interface="raw_chunk")
        loss = FlowMatchingLoss(policy)
        loss.set_keys(target=ACTION_CHUNK_KEY)
        chunk = torch.randn(4, 6, 2)
        pad = torch.zeros(4, 6, dtype=torch.bool)
        pad[:, 3:] = True
        td = TensorDict({ACTION_CHUNK_KEY: chunk, STATE_KEY: torch.randn(4, S), ACTION_IS_PAD_KEY: pad}, [4])
        torch.manual_seed(2)
        masked = loss(td)["loss_flow"]
        # changing the padded steps changes nothing
        td2 = td.clone()
        td2[ACTION_CHUNK_KEY][:, 3:] += 100.0
        torch.manual_seed(2)
        torch.testing.assert_close(loss(td2)["loss_flow"], masked)

    def test_set_keys_with_nested_key_and_missing_key_error(self):
        policy = LatentFlowPolicy(_cfg(context_dim=0, num_context_tokens=0, instruction_dim=0))
        loss = FlowMatchingLoss(policy)
        loss.set_keys(target=("stage2", "target"), state=("obs", "proprio"))
        assert loss.in_keys == [("stage2", "target"), ("obs", "proprio")]
        td = TensorDict({("stage2", "target"): torch.randn(3, K, D_LAT), ("obs", "proprio"): torch.randn(3, S)}, [3])
        assert torch.isfinite(loss(td)["loss_flow"])
        with pytest.raises(KeyError, match=r"needs \('obs', 'proprio'\).*stage2"):
            loss(td.exclude(("obs", "proprio")))
        with pytest.raises(ValueError, match="predicts"):
            loss(TensorDict({("stage2", "target"): torch.randn(3, K + 1, D_LAT), ("obs", "proprio"): torch.randn(3, S)}, [3]))
