"""Micro benchmarks (pytest-benchmark): the per-call costs behind the macro throughput figures.

Not part of the test suite (``testpaths = ["tests"]``); run through the wrapper, which also writes
the Markdown table::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_micro.py

or directly, e.g. ``OMP_NUM_THREADS=1 .venv/bin/python -m pytest benchmarks/micro -k decode``.
Every benchmark records ``extra_info["items"]`` (samples, images or chunks per call) so the report
can turn seconds per call into items per second. Shapes are the 2-core defaults of the comparison
(``cpu_small`` EDAR, H = 16, A = 4, batch 64; privileged-state context 5 x 18, images context 8 x 128).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from benchmarks.bench_training import synthetic_batch
from edar_rl import keys as K
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.objectives import EDARLoss, make_edar_optimizer
from edar_rl.policies.backbone import FlowBackboneConfig
from edar_rl.policies.latent_flow import LatentFlowPolicy
from edar_rl.precision import autocast

H, A = 16, 4
CONTEXTS = {"sim_state": (5, 18), "images": (8, 128)}


@pytest.fixture(autouse=True)
def _one_thread():
    # the figures are per core: the comparison trains one cell per core
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _edar(context: str, preset: str = "cpu_small") -> EDAR:
    n, d = CONTEXTS[context]
    torch.manual_seed(0)
    return EDAR(EDARConfig.from_preset(preset, action_dim=A, chunk_size=H, context_dim=d, num_context_tokens=n))


def _batch(batch: int, context: str) -> TensorDict:
    return synthetic_batch(batch, H, A, CONTEXTS[context], torch.Generator().manual_seed(0))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("context", list(CONTEXTS))
def test_edar_train_step(benchmark, context, precision):
    """One stage-1 step (EDARLoss forward + backward + fused Adam), batch 64, in each precision: samples/s."""
    edar = _edar(context)
    loss_fn = EDARLoss(edar, effect_weight=0.2)
    optim, sched = make_edar_optimizer(edar, total_steps=10_000, lr=1e-4)
    batch = _batch(64, context)

    def step():
        with autocast(precision):
            out = loss_fn(batch)
        optim.zero_grad(set_to_none=True)
        sum(v.float() for k, v in out.items() if k.startswith("loss_")).backward()
        optim.step()
        sched.step()

    benchmark.extra_info.update(items=64, unit="samples")
    benchmark.pedantic(step, rounds=20, warmup_rounds=2)


@pytest.mark.parametrize("context", list(CONTEXTS))
def test_edar_encode(benchmark, context):
    """Encoding a batch of 256 chunks (what the latent policy's target statistics and stage 2 pay)."""
    edar = _edar(context).eval()
    batch = _batch(256, context)
    a, x = batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY)
    benchmark.extra_info.update(items=256, unit="chunks")
    with torch.inference_mode():
        benchmark(edar.encode, a, x)


@pytest.mark.parametrize("context", list(CONTEXTS))
def test_edar_decode_actions_one_chunk(benchmark, context):
    """Decoding one latent chunk, batch 1, all 16 actions: the per-chunk decode before issue 19."""
    edar = _edar(context).eval()
    batch = _batch(1, context)
    with torch.inference_mode():
        z = edar.encode(batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY))
        benchmark.extra_info.update(items=1, unit="chunks")
        benchmark(edar.decode_actions, z, batch.get(K.VISUAL_TOKENS_KEY))


@pytest.mark.parametrize("path", ["eager", "eager bf16", "compiled", "aot"])
def test_executed_actions_one_chunk(benchmark, path):
    """What LatentActionTransform's decode costs per chunk now: the 8 executed actions only (sim_state EDAR),
    eager fp32, eager bf16 autocast, compiled (``compile=True``: torch.compile, frozen weights) or compiled
    ahead of time (``compile="aot"``: AOTInductor); batch 1."""
    from edar_rl.envs.transforms import _ahead_of_time_decode, _compiled_decode, _decode_actions

    edar = _edar("sim_state").eval().requires_grad_(False)
    batch = _batch(1, "sim_state")
    precision = "bf16" if "bf16" in path else "fp32"
    with torch.inference_mode():
        z = edar.encode(batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY))

        def call():
            if path == "aot":
                return _ahead_of_time_decode(edar, z, None, 8, precision, None)[0]
            with autocast(precision):
                return (_compiled_decode() if path == "compiled" else _decode_actions)(edar, z, None, 8)

        call()  # compiles (not timed)
        benchmark.extra_info.update(items=1, unit="chunks")
        benchmark(call)


@pytest.mark.parametrize("compile", [False, True, "aot"], ids=["eager", "compiled", "aot"])
def test_transform_head_one_chunk(benchmark, compile):
    """Everything LatentActionTransform does to one latent before the simulator steps: the finite check,
    the decode of the 8 executed actions, the un-normalisation and the write (its inverse pass outside an
    env, where the executor passes through); batch 1."""
    from edar_rl.envs.transforms import LatentActionTransform
    from edar_rl.normalization import NormalizationStats

    edar = _edar("sim_state")
    edar.metadata["normalization"] = NormalizationStats.from_data(action=torch.randn(100, A)).to_dict()
    transform = LatentActionTransform(edar, n_exec=8, compile=compile)
    td = TensorDict({K.LATENT_KEY: torch.randn(1, edar.config.num_latent_tokens, edar.config.latent_dim)}, [1])
    transform.inv(td)  # compiles (not timed)
    benchmark.extra_info.update(items=1, unit="chunks")
    benchmark(transform.inv, td)


@pytest.mark.parametrize("path", ["full", "prefix", "prefix bf16", "prefix compiled"])
@pytest.mark.parametrize("interface", ["latent", "raw_chunk"])
def test_policy_sample_one_observation(benchmark, interface, path):
    """One actor call of the comparison's flow policy (64 x 3 backbone, 10 Euler steps), batch 1.

    ``full``: the bidirectional layout, the whole backbone re-run over the conditions at every step
    (before issue 19); ``prefix``: the conditions encoded once, per-step suffix only (the default);
    ``bf16``: bf16 autocast; ``compiled``: the whole integration through torch.compile.
    """
    n, d = CONTEXTS["sim_state"]
    tokens, dim = (4, A) if interface == "latent" else (H, A)
    torch.manual_seed(0)
    policy = LatentFlowPolicy(FlowBackboneConfig(num_tokens=tokens, token_dim=dim, context_dim=d,
                                                 num_context_tokens=n, state_dim=4, instruction_dim=32,
                                                 hidden_dim=64, depth=3, attention=path.split()[0]),
                              interface=interface, precision="bf16" if "bf16" in path else "fp32",
                              compile="compiled" in path).eval()
    ctx, state, instr = torch.randn(1, n, d), torch.randn(1, 4), torch.randn(1, 32)
    benchmark.extra_info.update(items=1, unit="chunks")
    with torch.inference_mode():
        policy.sample(ctx, state, instr, deterministic=True)  # compiles (not timed)
        benchmark(policy.sample, ctx, state, instr, deterministic=True)


@pytest.mark.parametrize("image_size", [64, 128])
def test_offline_encoder(benchmark, image_size):
    """The offline image encoder on 16 images (8 observations x 2 views): images/s."""
    from edar_rl.vision import make_image_encoder

    enc = make_image_encoder("offline", image_size=image_size, token_grid=2)
    images = torch.randint(0, 256, (8, 2, 3, image_size, image_size), dtype=torch.uint8)
    benchmark.extra_info.update(items=16, unit="images")
    with torch.inference_mode():
        benchmark(enc, images)


@pytest.fixture(scope="module")
def synthetic_dataset(tmp_path_factory):
    from edar_rl.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("micro_data")
    return write_synthetic_dataset(root / "ds", episode_lengths=[100] * 40, image_size=64, num_views=2)


@pytest.mark.parametrize("context", ["none", "sim_state", "images"])
def test_chunk_sampler(benchmark, synthetic_dataset, context):
    """A batch of 256 chunks (H = 16) from a memory-mapped dataset: sampler samples/s."""
    from edar_rl.data.chunks import ChunkDataset

    ds = ChunkDataset(synthetic_dataset, chunk_size=H, context=context)
    ds.sample(256)  # trajectory boundaries cached, pages touched
    benchmark.extra_info.update(items=256, unit="samples")
    benchmark(ds.sample, 256)
