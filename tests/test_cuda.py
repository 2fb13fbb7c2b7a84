"""On a CUDA GPU: each stage's step in fp32 and bf16, a compiled step, resume, evaluation, checkpoints across devices.

Marked ``cuda`` and skipped where ``torch.cuda.is_available()`` is False (every CPU machine of this project's
CI); a person with a GPU runs them with ``pytest -m cuda`` after ``benchmarks/gpu_check.py``. Their CPU-side
twin, which runs everywhere, is ``tests/test_devices.py`` (every step on the ``meta`` device).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from edar_rl.context import ContextSpec
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.data.training_batches import context_shape, make_chunk_dataset
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.trainer import read_scalars, seed_everything, train_edar, train_mlp, train_policy

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch.cuda.is_available())")]

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data = write_synthetic_dataset(tmp_path_factory.mktemp("cuda") / "data", with_images=False)
    spec = ContextSpec(kind="sim_state")
    return make_chunk_dataset(data, spec, chunk_size=4, seed=0), spec


def _edar(ds, spec) -> EDAR:
    seed_everything(0)
    n, d = context_shape(ds, spec)
    return EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=4, context_dim=d, num_context_tokens=n))


def _on_cuda(module: torch.nn.Module) -> bool:
    return all(t.device.type == "cuda" for t in (*module.parameters(), *module.buffers()))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_one_step_of_each_stage(tmp_path, dataset, precision):
    ds, spec = dataset
    edar = _edar(ds, spec)
    e = train_edar(edar, ds, context=spec, out_dir=tmp_path / "edar", steps=2, batch_size=8, log_every=1,
                   progress=False, precision=precision, device="cuda")
    assert _on_cuda(edar) and torch.isfinite(torch.tensor(e["train/loss"]))
    p = train_policy(ds, context=spec, out_dir=tmp_path / "policy", edar=edar, preset="cpu_tiny", steps=20,
                     batch_size=8, n_exec=2, stats_samples=32, log_every=10, progress=False, precision=precision,
                     device="cuda")
    assert torch.isfinite(torch.tensor(p["train/loss"]))
    m = train_mlp(ds, context=spec, out_dir=tmp_path / "mlp", hidden_dim=16, depth=1, steps=2, batch_size=8,
                  n_exec=2, log_every=1, progress=False, device="cuda")
    assert torch.isfinite(torch.tensor(m["train/loss"]))


def test_auto_uses_the_gpu_with_bf16_and_compile(tmp_path, dataset):
    ds, spec = dataset
    edar = _edar(ds, spec)
    train_edar(edar, ds, context=spec, out_dir=tmp_path, steps=3, batch_size=8, log_every=1, progress=False,
               precision="auto", compile="auto")  # device="auto"
    assert _on_cuda(edar)
    loss = [v for _, v in read_scalars(tmp_path)["train/loss"]]
    assert len(loss) == 3 and all(torch.isfinite(torch.tensor(loss)))


def test_compiled_step_stays_near_eager(tmp_path, dataset):
    ds, spec = dataset
    eager, compiled = _edar(ds, spec), _edar(ds, spec)
    a = train_edar(eager, ds, context=spec, out_dir=tmp_path / "eager", steps=4, batch_size=8, log_every=4,
                   progress=False, device="cuda")
    b = train_edar(compiled, ds, context=spec, out_dir=tmp_path / "compiled", steps=4, batch_size=8, log_every=4,
                   progress=False, device="cuda", compile=True)
    assert abs(a["train/loss"] - b["train/loss"]) < 1e-2 * abs(a["train/loss"]) + 1e-4
    for (k, x), y in zip(eager.state_dict().items(), compiled.state_dict().values(), strict=True):
        torch.testing.assert_close(y, x, atol=1e-3, rtol=1e-3, msg=k)


class _Killed(Exception):
    pass


def test_resume_on_the_gpu(tmp_path, dataset, monkeypatch):
    import edar_rl.data.training_batches as tb

    ds, spec = dataset

    def run(out, kill_at=None):
        edar = _edar(ds, spec)
        if kill_at is not None:
            real, calls = tb.sample_batch, [0]

            def sample(*args, **kwargs):
                calls[0] += 1
                if calls[0] == kill_at:
                    raise _Killed
                return real(*args, **kwargs)

            monkeypatch.setattr(tb, "sample_batch", sample)
        try:
            return train_edar(edar, ds, context=spec, out_dir=out, steps=6, batch_size=8, log_every=3,
                              checkpoint_every=3, progress=False, device="cuda")
        finally:
            monkeypatch.undo()

    run(tmp_path / "straight")
    with pytest.raises(_Killed):
        run(tmp_path / "killed", kill_at=5)  # after the step-3 state
    run(tmp_path / "killed")
    a = load_file(tmp_path / "straight" / "edar" / "model.safetensors")
    b = load_file(tmp_path / "killed" / "edar" / "model.safetensors")
    for k in a:  # the same kernels on the same device: equal up to non-deterministic reductions
        torch.testing.assert_close(b[k], a[k], atol=1e-5, rtol=1e-5, msg=k)


@pytest.fixture(scope="module")
def gpu_agent(tmp_path_factory, dataset):
    ds, spec = dataset
    out = tmp_path_factory.mktemp("gpu_agent")
    edar = _edar(ds, spec)
    train_edar(edar, ds, context=spec, out_dir=out / "edar", steps=2, batch_size=8, progress=False, device="cuda")
    summary = train_policy(ds, context=spec, out_dir=out / "policy", edar=edar, preset="cpu_tiny", steps=2,
                           batch_size=8, n_exec=2, stats_samples=32, progress=False, device="cuda")
    return summary["agent_dir"]


_LOAD_AND_ACT = """
import sys, torch
from tensordict import TensorDict
from edar_rl.agent import Agent
from edar_rl import keys as K
agent = Agent.from_pretrained(sys.argv[1], device=sys.argv[2])
assert str(agent.device).startswith(sys.argv[2]), agent.device
cfg = agent.policy.backbone_config
td = TensorDict({K.VISUAL_TOKENS_KEY: torch.zeros(1, cfg.num_context_tokens, cfg.context_dim),
                 K.STATE_NORM_KEY: torch.zeros(1, cfg.state_dim),
                 K.INSTRUCTION_EMBEDDING_KEY: torch.zeros(1, cfg.instruction_dim)}, [1]).to(agent.device)
with torch.no_grad():
    z = agent.actor()(td).get(K.LATENT_KEY)
    actions = agent.edar.decode_actions(z, None, num_actions=2)
assert torch.isfinite(actions).all()
print("ok", agent.device)
"""


def test_gpu_checkpoint_loads_on_a_cpu_only_machine(gpu_agent):
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # torch sees no GPU: a CPU-only machine
    proc = subprocess.run([sys.executable, "-c", _LOAD_AND_ACT, gpu_agent, "cpu"], env=env, capture_output=True,
                          text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0 and "ok cpu" in proc.stdout, proc.stderr[-3000:]
    auto = subprocess.run([sys.executable, "-c", _LOAD_AND_ACT.replace("startswith(sys.argv[2])", "startswith('cpu')"),
                           gpu_agent, "auto"], env=env, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert auto.returncode == 0, auto.stderr[-3000:]


def test_cpu_checkpoint_loads_on_the_gpu(tmp_path, dataset):
    ds, spec = dataset
    edar = _edar(ds, spec)
    summary = train_policy(ds, context=spec, out_dir=tmp_path, edar=edar, preset="cpu_tiny", steps=2, batch_size=8,
                           n_exec=2, stats_samples=32, progress=False, device="cpu")
    proc = subprocess.run([sys.executable, "-c", _LOAD_AND_ACT, summary["agent_dir"], "cuda"], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0 and "ok cuda" in proc.stdout, proc.stderr[-3000:]


@pytest.mark.metaworld
@pytest.mark.parametrize("workers", [0, 2])
def test_short_evaluation_with_the_policy_on_the_gpu(tmp_path, gpu_agent, workers):
    pytest.importorskip("metaworld")
    from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
    from edar_rl.eval.metaworld import evaluate_metaworld

    summary = evaluate_metaworld(AgentEnvFactory(gpu_agent, max_episode_steps=16, device="cuda"),
                                 policy_factory=AgentPolicyFactory(gpu_agent, device="cuda"), tasks=["reach-v3"],
                                 episodes_per_task=2, seed=1000, max_steps=9, num_workers=workers, out_dir=tmp_path)
    assert len(summary["episodes"]) == 2 and all("error" not in r for r in summary["episodes"])
    assert all(r["env_steps"] > 0 for r in summary["episodes"])


def test_latent_sac_update_on_the_gpu(tmp_path):
    pytest.importorskip("metaworld")
    from edar_rl.finetune.latent_sac import train_metaworld_sac

    summary = train_metaworld_sac("reach-v3", out_dir=tmp_path, action_space="raw", env_steps=48, max_episode_steps=24,
                                  eval_episodes=1, eval_every=48, checkpoint_every=48, hidden=32, depth=1, batch_size=8,
                                  utd_ratio=1, buffer_size=200, learning_starts=4, device="cuda")
    assert summary["env_steps"] >= 48 and summary["updates"] > 0
