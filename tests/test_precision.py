"""edar_rl.precision and the paths that take a ``precision``: bf16 agrees with fp32 within tolerance."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.envs.transforms import LatentActionTransform
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.normalization import NormalizationStats
from edar_rl.objectives import EDARLoss
from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy
from edar_rl import precision
from edar_rl.precision import autocast, check_precision, module_device

H, A, N, D = 8, 3, 4, 6


def _edar() -> EDAR:
    torch.manual_seed(0)
    stats = NormalizationStats.from_data(action=torch.randn(200, A)).to_dict()
    cfg = EDARConfig.from_preset("cpu_tiny", action_dim=A, chunk_size=H, context_dim=D, num_context_tokens=N)
    return EDAR(cfg, metadata={"normalization": stats})


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm()).item()


class TestAutocast:
    def test_names_and_errors(self):
        assert check_precision("bf16") == "bf16"
        with pytest.raises(ValueError, match="precision must be one of"):
            check_precision("fp16")
        with pytest.raises(ValueError, match="autocasts on 'cpu' or 'cuda'"):
            autocast("bf16", device="meta")
        assert module_device(torch.nn.Identity()) == torch.device("cpu")

    def test_fp32_is_exact_and_bf16_keeps_fp32_weights(self):
        layer = torch.nn.Linear(16, 16)
        x = torch.randn(4, 16)
        with autocast("fp32"):
            assert torch.equal(layer(x), layer(x))
        with autocast("bf16", device=module_device(layer)):
            y = layer(x)
        assert y.dtype == torch.bfloat16 and layer.weight.dtype == torch.float32
        assert _rel(y.float(), layer(x)) < 2e-2

    @pytest.mark.parametrize("has_units", [False, True])
    def test_bf16_warns_once_on_a_cpu_without_bf16_units(self, monkeypatch, caplog, has_units):
        monkeypatch.setattr(precision, "cpu_has_bf16_matmul", lambda: has_units)
        monkeypatch.setattr(precision, "_warned_emulated_bf16", False)
        with caplog.at_level("WARNING", logger="edar_rl.precision"):
            for _ in range(3):
                with autocast("bf16", device="cpu"):
                    pass
            with autocast("fp32", device="cpu"):
                pass
        warnings = [r for r in caplog.records if "without bf16 matrix units" in r.getMessage()]
        assert len(warnings) == (0 if has_units else 1)
        if not has_units:
            assert "precision='fp32'" in warnings[0].getMessage()

    def test_bf16_capability_reads_torch_cpu_checks(self, monkeypatch):
        precision.cpu_has_bf16_matmul.cache_clear()
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
        assert precision.cpu_has_bf16_matmul()
        precision.cpu_has_bf16_matmul.cache_clear()
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
        assert not precision.cpu_has_bf16_matmul()
        precision.cpu_has_bf16_matmul.cache_clear()


class TestInference:
    def test_decoder_in_the_transform(self):
        edar = _edar()
        z = torch.randn(5, edar.config.num_latent_tokens, edar.config.latent_dim)
        out = {}
        for precision in ("fp32", "bf16"):
            t = LatentActionTransform(edar, n_exec=H, precision=precision, clip_actions=False)
            out[precision] = t.inv(TensorDict({K.LATENT_KEY: z}, batch_size=[5])).get(K.EXECUTED_CHUNK_KEY)
            assert t.clone().precision == precision
        assert out["bf16"].dtype == torch.float32
        assert not torch.equal(out["bf16"], out["fp32"])  # the decode really ran in bf16
        assert _rel(out["bf16"], out["fp32"]) < 3e-2
        with pytest.raises(ValueError, match="precision must be one of"):
            LatentActionTransform(edar, precision="half")

    def test_policy_sample(self):
        torch.manual_seed(0)
        cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=A, context_dim=D,
                                             num_context_tokens=N, state_dim=2)
        policy = LatentFlowPolicy(cfg)
        torch.nn.init.normal_(policy.net.head.weight, std=0.3)
        ctx, state, z0 = torch.randn(3, N, D), torch.randn(3, 2), torch.randn(3, 4, A)
        ref = policy.sample(ctx, state, z0=z0)
        policy.precision = "bf16"
        out = policy.sample(ctx, state, z0=z0)
        assert out.dtype == torch.float32 and not torch.equal(out, ref)
        assert _rel(out, ref) < 3e-2


def test_bf16_training_step_matches_fp32():
    """One EDARLoss forward + backward: losses and gradients of bf16 autocast near fp32, all in fp32."""
    edar = _edar()
    loss_fn = EDARLoss(edar, effect_weight=0.2)
    g = torch.Generator().manual_seed(1)
    batch = TensorDict({K.ACTION_CHUNK_KEY: torch.randn(16, H, A, generator=g),
                        K.VISUAL_TOKENS_KEY: torch.randn(16, N, D, generator=g),
                        K.FUTURE_VISUAL_TOKENS_KEY: torch.randn(16, N, D, generator=g)}, batch_size=[16])
    results = {}
    for precision in ("fp32", "bf16"):
        edar.zero_grad(set_to_none=True)
        with autocast(precision):
            out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        total.backward()
        results[precision] = (total.detach(), torch.cat([p.grad.flatten() for p in edar.parameters()]))
        assert total.dtype == torch.float32 and all(p.grad.dtype == torch.float32 for p in edar.parameters())
    (l32, g32), (l16, g16) = results["fp32"], results["bf16"]
    assert abs(l16.item() - l32.item()) / l32.item() < 2e-2
    assert torch.nn.functional.cosine_similarity(g16, g32, dim=0) > 0.99


def test_cpu_autocast_keeps_attention_in_fp32(monkeypatch):
    """CPU bf16 flash attention is several times slower than fp32 at these lengths: blocks run it in fp32."""
    from edar_rl.modules import blocks

    seen = []
    sdpa = blocks.F.scaled_dot_product_attention
    monkeypatch.setattr(blocks.F, "scaled_dot_product_attention",
                        lambda q, k, v, **kw: seen.append(q.dtype) or sdpa(q, k, v, **kw))
    attn = blocks.SelfAttention(16, 2)
    x = torch.randn(3, 5, 16)
    ref = attn(x)
    with autocast("bf16"):
        out = attn(x)
    assert seen == [torch.float32, torch.float32]
    assert out.dtype == torch.bfloat16 and _rel(out.float(), ref) < 3e-2


def test_agent_inference_options_reach_the_policy_and_the_decoder(tmp_path):
    from edar_rl.agent import Agent, load_agent_cached
    from edar_rl.context import ContextSpec

    edar = _edar()
    cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=edar.config.num_latent_tokens,
                                         token_dim=edar.config.latent_dim, state_dim=2)
    agent = Agent(LatentFlowPolicy(cfg), edar, context=ContextSpec(kind="sim_state"),
                  normalization=NormalizationStats.from_dict(edar.metadata["normalization"]),
                  instruction={"kind": "hashed", "dim": 8}, n_exec=4, chunk_size=H, action_dim=A)
    agent.save_pretrained(tmp_path / "agent")
    loaded = load_agent_cached(str(tmp_path / "agent"), None, "bf16", True)
    actor, transform = loaded.actor(), loaded.action_transform()
    assert loaded.policy.precision == "bf16" and loaded.policy.compile
    assert transform.precision == "bf16" and transform.head.compile
    assert actor.module is loaded.policy
    plain = load_agent_cached(str(tmp_path / "agent"))
    assert plain is not loaded and plain.action_transform().precision == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        Agent.from_pretrained(tmp_path / "agent", precision="int8")
