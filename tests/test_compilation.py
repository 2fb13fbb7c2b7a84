"""edar_rl.compilation: compiled paths give eager's outputs, and fall back to eager without a compiler."""

from __future__ import annotations

import logging

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.compilation import AheadOfTimeModule, CompiledFunction, compiled_cache, maybe_compile


def _field(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.gelu(x @ w).sin() + 1.0


def test_compile_option_is_checked():
    from edar_rl.compilation import check_compile
    from edar_rl.envs.transforms import LatentActionTransform

    assert [check_compile(c) for c in (False, True, "aot")] == [False, True, "aot"]
    with pytest.raises(ValueError, match=r"compile must be False, True \(torch.compile\) or 'aot'.*got 'fast'"):
        LatentActionTransform(torch.nn.Module(), compile="fast")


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
        policy.compile = "aot"
        torch.testing.assert_close(policy.sample(ctx, state, z0=z0), ref, atol=1e-5, rtol=1e-5)
        assert policy.training  # compiling does not switch the policy's mode
        with torch.no_grad():
            policy.net.head.weight.mul_(-0.5)  # training goes on: the ahead-of-time runner reads the live weights
        policy.compile = False
        ref = policy.sample(ctx, state, z0=z0)
        policy.compile = "aot"
        torch.testing.assert_close(policy.sample(ctx, state, z0=z0), ref, atol=1e-5, rtol=1e-5)

    stats = NormalizationStats.from_data(action=torch.randn(100, 3)).to_dict()
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=3, chunk_size=8, context_dim=6, num_context_tokens=2),
                metadata={"normalization": stats})
    td = TensorDict({K.LATENT_KEY: torch.randn(2, edar.config.num_latent_tokens, edar.config.latent_dim)}, [2])
    chunks = [LatentActionTransform(edar, n_exec=8, compile=c).inv(td.clone()).get(K.EXECUTED_CHUNK_KEY)
              for c in (False, True)]
    torch.testing.assert_close(chunks[1], chunks[0], atol=1e-5, rtol=1e-5)


def _transform_case(mask: str):
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.normalization import NormalizationStats

    torch.manual_seed(0)
    stats = NormalizationStats.from_data(action=torch.randn(100, 3)).to_dict()
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=3, chunk_size=8, context_dim=6, num_context_tokens=2,
                                       decoder_mask=mask), metadata={"normalization": stats})
    td = TensorDict({K.LATENT_KEY: torch.randn(2, edar.config.num_latent_tokens, edar.config.latent_dim),
                     K.VISUAL_TOKENS_KEY: torch.randn(2, 2, 6)}, [2])
    return edar, td


@pytest.mark.slow
@pytest.mark.parametrize("mask", ["appendix_a", "main_text"])
def test_ahead_of_time_decode_equals_eager_once_per_signature(mask):
    """compile="aot" decodes through one AOTInductor runner per input signature (the main-text mask's
    decoder also reads the visual tokens), with eager's actions."""
    from edar_rl.envs.transforms import LatentActionTransform

    edar, td = _transform_case(mask)
    eager = LatentActionTransform(edar, n_exec=5).inv(td.clone()).get(K.EXECUTED_CHUNK_KEY)
    compiled = LatentActionTransform(edar, n_exec=5, compile="aot")
    for _ in range(2):
        torch.testing.assert_close(compiled.inv(td.clone()).get(K.EXECUTED_CHUNK_KEY), eager, atol=1e-5, rtol=1e-5)
    (decode,) = compiled_cache(edar).values()
    assert len(decode._runners) == 1 and not decode.failed
    if mask == "appendix_a":  # (once: each signature is another AOTInductor build, ~40 s on 2 cores)
        one = td[:1].clone()
        torch.testing.assert_close(compiled.inv(one).get(K.EXECUTED_CHUNK_KEY), eager[:1], atol=1e-5, rtol=1e-5)
        assert len(decode._runners) == 2  # a new batch size is a new signature
    bad = td.clone()
    bad.get(K.LATENT_KEY)[1, 0, 0] = float("nan")  # the runner's own finite check refuses it
    with pytest.raises(ValueError, match="non-finite values"):
        compiled.inv(bad)


@pytest.mark.slow
def test_ahead_of_time_decode_keeps_each_transforms_statistics():
    """The runner applies the action statistics itself: transforms on one EDAR with other statistics, or
    with an un-normalisation it cannot compile in (a callable), get their own actions."""
    from edar_rl.envs.transforms import LatentActionTransform
    from edar_rl.normalization import NormalizationStats

    edar, td = _transform_case("appendix_a")
    other = NormalizationStats.from_data(action=torch.randn(100, 3) * 4.0 + 2.0)
    for normalization in (other, lambda chunk: chunk * 3.0 - 1.0):
        eager = LatentActionTransform(edar, n_exec=5, normalization=normalization).inv(td.clone())
        compiled = LatentActionTransform(edar, n_exec=5, normalization=normalization, compile="aot").inv(td.clone())
        torch.testing.assert_close(compiled.get(K.EXECUTED_CHUNK_KEY), eager.get(K.EXECUTED_CHUNK_KEY),
                                   atol=1e-5, rtol=1e-5)
    # the checkpoint's statistics, then the other ones; the callable shares the runner of raw outputs
    default = LatentActionTransform(edar, n_exec=5, compile="aot").inv(td.clone()).get(K.EXECUTED_CHUNK_KEY)
    torch.testing.assert_close(default, LatentActionTransform(edar, n_exec=5).inv(td.clone()).get(K.EXECUTED_CHUNK_KEY),
                               atol=1e-5, rtol=1e-5)
    assert len(compiled_cache(edar)) == 3


def test_ahead_of_time_failure_decodes_through_torch_compile(monkeypatch, caplog):
    from edar_rl import compilation
    from edar_rl.envs import transforms
    from edar_rl.envs.transforms import LatentActionTransform

    def no_export(*args, **kwargs):
        raise RuntimeError("export unsupported here")

    used = []
    monkeypatch.setattr(compilation, "compile_ahead_of_time", no_export)
    # the torch.compile fallback, replaced by an eager stand-in that records its use (compiling is slow)
    monkeypatch.setitem(transforms._COMPILED, "decode", lambda *a: used.append(1) or transforms._decode_actions(*a))
    edar, td = _transform_case("appendix_a")
    eager = LatentActionTransform(edar, n_exec=5).inv(td.clone()).get(K.EXECUTED_CHUNK_KEY)
    with caplog.at_level(logging.WARNING):
        out = LatentActionTransform(edar, n_exec=5, compile="aot").inv(td.clone()).get(K.EXECUTED_CHUNK_KEY)
    torch.testing.assert_close(out, eager)
    assert used == [1]
    assert ("Ahead-of-time compilation of the EDAR decode of LatentActionTransform(compile='aot') failed "
            "(RuntimeError: export unsupported here)") in caplog.text
    bad = td.clone()
    bad.get(K.LATENT_KEY)[0, 1, 0] = float("inf")
    with pytest.raises(ValueError, match="non-finite values"):  # the fallback checks as the runner does
        LatentActionTransform(edar, n_exec=5, compile="aot").inv(bad)


@pytest.mark.slow
def test_ahead_of_time_module_reads_the_live_weights():
    """In-place updates reach the runner without compiling again; replaced weights are re-bound."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.Linear(8, 3)).eval()
    aot = AheadOfTimeModule(net, fallback=net, name="a test network")
    x = torch.randn(2, 4)
    with torch.no_grad():
        torch.testing.assert_close(aot(x), net(x))
        net[0].weight.mul_(2.0)  # what an optimizer step does
        torch.testing.assert_close(aot(x), net(x))
        net[2].weight.data = torch.randn(3, 8)  # new storage, same shape
        torch.testing.assert_close(aot(x), net(x))
        torch.testing.assert_close(aot(x.t().contiguous().t()), net(x))  # a non-contiguous input
    assert len(aot._runners) == 1 and not aot.failed


def test_ahead_of_time_module_falls_back_once(monkeypatch, caplog):
    from edar_rl import compilation

    calls = []
    monkeypatch.setattr(compilation, "compile_ahead_of_time", lambda *a, **k: calls.append(1) or 1 / 0)
    net = torch.nn.Linear(3, 2)
    aot = AheadOfTimeModule(net, fallback=lambda x: net(x) + 1.0, name="a test network")
    x = torch.randn(2, 3)
    with torch.no_grad(), caplog.at_level(logging.WARNING):
        torch.testing.assert_close(aot(x), net(x) + 1.0)
        torch.testing.assert_close(aot(x), net(x) + 1.0)
    assert calls == [1] and aot.failed
    assert caplog.text.count("Ahead-of-time compilation of a test network failed (ZeroDivisionError") == 1


def test_explicit_attention_equals_sdpa():
    """What ahead-of-time tracing writes out instead of scaled_dot_product_attention: the same attention."""
    from edar_rl.modules.blocks import SelfAttention, explicit_attention

    torch.manual_seed(0)
    attn = SelfAttention(16, 4)
    x = torch.randn(2, 7, 16)
    mask = torch.tril(torch.ones(7, 7, dtype=torch.bool))
    for m in (None, mask, torch.zeros(7, 7).masked_fill(~mask, float("-inf"))):
        ref = attn(x, m)
        with explicit_attention():
            torch.testing.assert_close(attn(x, m), ref, atol=1e-6, rtol=1e-5)


def test_compiled_cache_is_not_copied():
    import copy
    import pickle

    net = torch.nn.Linear(2, 2)
    compiled_cache(net)["runner"] = object()  # not picklable as a runner would not be
    assert compiled_cache(copy.deepcopy(net)) == {}
    assert compiled_cache(pickle.loads(pickle.dumps(net))) == {}
    assert "runner" in compiled_cache(net) and "_compiled_inference" not in net.state_dict()
