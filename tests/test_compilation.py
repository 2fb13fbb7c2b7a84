"""edar_rl.compilation: compiled paths give eager's outputs, and fall back to eager without a compiler."""

from __future__ import annotations

import logging

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.compilation import CompiledFunction, maybe_compile


def _field(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.gelu(x @ w).sin() + 1.0


def test_disabled_is_the_function_itself():
    assert maybe_compile(_field, enabled=False) is _field


def test_no_cpp_compiler_falls_back_to_eager(caplog):
    import torch._inductor.config as inductor_config

    torch._dynamo.reset()
    x, w = torch.randn(3, 4), torch.randn(4, 4)
    fn = CompiledFunction(_field)
    with inductor_config.patch({"cpp.cxx": (None, "/nonexistent/g++")}), caplog.at_level(logging.WARNING):
        out = fn(x, w)
    assert not fn.compiled and "running it eagerly" in caplog.text
    assert torch.equal(out, _field(x, w))
    assert torch.equal(fn(x, w), _field(x, w))  # and stays eager


def test_a_compiler_that_cannot_be_set_up_means_eager(caplog):
    def broken(*args, **kwargs):
        raise RuntimeError("Dynamo is not supported on this Python")

    with caplog.at_level(logging.WARNING):
        fn = CompiledFunction(_field, compile_fn=broken)
    assert not fn.compiled and "not supported" in caplog.text
    x, w = torch.randn(2, 4), torch.randn(4, 4)
    assert torch.equal(fn(x, w), _field(x, w))


def test_errors_of_the_function_itself_propagate():
    fn = CompiledFunction(_field)
    with pytest.raises(RuntimeError, match="shapes cannot be multiplied|size mismatch|mat1 and mat2"):
        fn(torch.randn(3, 5), torch.randn(4, 4))


@pytest.mark.slow
def test_compiled_sampling_and_decoding_equal_eager():
    """The two inference paths with ``compile=True`` (tiny models; ~1 min of compilation on 2 cores)."""
    from edar_rl.envs.transforms import LatentActionTransform
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.normalization import NormalizationStats
    from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy

    torch.manual_seed(0)
    cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=3, context_dim=6, num_context_tokens=2,
                                         state_dim=2)
    policy = LatentFlowPolicy(cfg, num_inference_steps=4)
    torch.nn.init.normal_(policy.net.head.weight, std=0.3)
    ctx, state, z0 = torch.randn(2, 2, 6), torch.randn(2, 2), torch.randn(2, 4, 3)
    with torch.inference_mode():
        ref = policy.sample(ctx, state, z0=z0)
        policy.compile = True
        torch.testing.assert_close(policy.sample(ctx, state, z0=z0), ref, atol=1e-5, rtol=1e-5)

    stats = NormalizationStats.from_data(action=torch.randn(100, 3)).to_dict()
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=3, chunk_size=8, context_dim=6, num_context_tokens=2),
                metadata={"normalization": stats})
    td = TensorDict({K.LATENT_KEY: torch.randn(2, edar.config.num_latent_tokens, edar.config.latent_dim)}, [2])
    chunks = [LatentActionTransform(edar, n_exec=8, compile=c).inv(td.clone()).get(K.EXECUTED_CHUNK_KEY)
              for c in (False, True)]
    torch.testing.assert_close(chunks[1], chunks[0], atol=1e-5, rtol=1e-5)
