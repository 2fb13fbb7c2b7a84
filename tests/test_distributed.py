"""DDP / FSDP training: ranks stay in sync, see different data, and rank 0's checkpoint and state load.

The end-to-end tests launch ``torchrun --standalone --nproc_per_node=2`` (gloo, CPU) on
``tests/_distributed_worker.py``, which runs the recipe through ``edar_rl.cli`` and writes, per rank,
a hash of the trained module's full state and of the first batch it sampled.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from edar_rl import distributed as D

ROOT = Path(__file__).resolve().parents[1]
WORKER = ROOT / "tests" / "_distributed_worker.py"
STEPS = 6
_TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT", "GROUP_RANK")


def _hash(tensors: dict[str, torch.Tensor]) -> str:
    sys.path.insert(0, str(WORKER.parent))
    from _distributed_worker import _hash as worker_hash

    return worker_hash(tensors)


def _torchrun(*args: str, nproc: int = 2, extra_env: dict[str, str] | None = None, check: bool = True):
    env = {k: v for k, v in os.environ.items() if k not in _TORCHRUN_ENV}
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT), **(extra_env or {}))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", str(WORKER),
           *args, "logger.progress=false", "logger.log_every=3", "logger.checkpoint_every=3"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"torchrun failed ({proc.returncode}):\n{proc.stderr[-6000:]}")
    return proc


def _reports(out_dir: Path, nproc: int = 2) -> list[dict]:
    return [json.loads((out_dir / f"rank{r}.json").read_text()) for r in range(nproc)]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from edar_rl.data.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("dist") / "data", with_images=False)


@pytest.fixture(scope="module")
def ddp_edar(data) -> Path:
    out = data.parent / "edar_ddp"
    _torchrun("train-edar", "--config", "train_edar_toy", "distributed=ddp", f"data.dir={data}", f"out_dir={out}",
              f"optim.steps={STEPS}")
    return out


class TestDistributedContext:
    def test_no_torchrun_is_single_process(self, monkeypatch):
        for var in _TORCHRUN_ENV:
            monkeypatch.delenv(var, raising=False)
        ctx = D.init_distributed("ddp")
        assert (ctx.rank, ctx.world_size, ctx.is_main, ctx.is_distributed) == (0, 1, True, False)
        assert D.init_distributed("none") == D.DistributedContext()
        assert D.is_main_process()
        D.barrier()  # no-op without a group
        assert ctx.all_reduce_mean({"loss": torch.tensor(2.0)})["loss"] == 2.0

    def test_none_under_torchrun_refused(self, monkeypatch):
        monkeypatch.setenv("RANK", "0")
        monkeypatch.setenv("LOCAL_RANK", "0")
        monkeypatch.setenv("WORLD_SIZE", "2")
        with pytest.raises(ValueError, match="distributed=ddp"):
            D.init_distributed("none")

    def test_unknown_strategy(self):
        with pytest.raises(ValueError, match="none.*ddp.*fsdp"):
            D.init_distributed("zero3")
        with pytest.raises(ValueError, match="none.*ddp.*fsdp"):
            D.wrap_model(torch.nn.Linear(2, 2), "zero3")

    @pytest.mark.parametrize("strategy", ["ddp", "fsdp"])
    def test_wrap_without_process_group(self, strategy):
        if dist.is_initialized():
            pytest.skip("a process group is already running in this process")
        with pytest.raises(RuntimeError, match="torchrun --standalone --nproc_per_node"):
            D.wrap_model(torch.nn.Linear(2, 2), strategy)
        assert isinstance(D.wrap_model(torch.nn.Linear(2, 2), "none"), torch.nn.Linear)

    def test_rank_seed(self):
        assert D.rank_seed(7, 0) == 7 and len({D.rank_seed(7, r) for r in range(4)}) == 4


@pytest.fixture
def single_rank_group():
    """A 1-process gloo group (FSDP on one rank shards nothing but runs every code path)."""
    if dist.is_initialized():
        pytest.skip("a process group is already running in this process")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=0, world_size=1)
    yield D.DistributedContext(strategy="fsdp", backend="gloo")
    dist.destroy_process_group()


class TestFullState:
    def test_fsdp_state_roundtrips_in_unsharded_layout(self, single_rank_group):
        from edar_rl.modules import EDAR, EDARConfig
        from edar_rl.objectives import EDARLoss
        from edar_rl.training_state import load_training_state, save_training_state

        def build():
            torch.manual_seed(0)
            cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=8, context_dim=8, num_context_tokens=3)
            return EDAR(cfg)

        def step(wrapped, optim):
            from tensordict import TensorDict

            from edar_rl import keys as K

            g = torch.Generator().manual_seed(1)
            td = TensorDict({K.ACTION_CHUNK_KEY: torch.randn(4, 8, 4, generator=g),
                             K.VISUAL_TOKENS_KEY: torch.randn(4, 3, 8, generator=g),
                             K.FUTURE_VISUAL_TOKENS_KEY: torch.randn(4, 3, 8, generator=g)}, batch_size=[4])
            out = wrapped(td)
            optim.zero_grad()
            sum(v for k, v in out.items() if k.startswith("loss_")).backward()
            optim.step()

        edar = build()
        wrapped = D.wrap_model(EDARLoss(edar), "fsdp", context=single_rank_group)
        assert any(type(p).__name__ == "DTensor" for p in edar.parameters())
        optim = torch.optim.Adam(edar.parameters(), lr=1e-3)
        step(wrapped, optim)
        model_view, optim_view = D.training_state_views(edar, optim, single_rank_group)
        full = model_view.state_dict()
        assert set(full) == set(build().state_dict())
        assert all(type(v) is torch.Tensor for v in full.values())
        osd = optim_view.state_dict()
        assert sorted(osd["state"]) == list(range(len(list(edar.parameters()))))

        # The saved state loads into a plain (unsharded) model and optimiser: same layout.
        path = Path(save_training_state(Path(os.environ.get("TMPDIR", "/tmp")) / f"fsdp_state_{os.getpid()}",
                                        model=model_view, optimizer=optim_view, scheduler=None, step=1))
        try:
            plain = build()
            plain_optim = torch.optim.Adam(plain.parameters(), lr=1e-3)
            load_training_state(path, model=plain, optimizer=plain_optim, scheduler=None)
            assert _hash(plain.state_dict()) == _hash(full)
            # ... and back into a sharded one.
            edar2 = build()
            D.wrap_model(EDARLoss(edar2), "fsdp", context=single_rank_group)
            optim2 = torch.optim.Adam(edar2.parameters(), lr=1e-3)
            m2, o2 = D.training_state_views(edar2, optim2, single_rank_group)
            load_training_state(path, model=m2, optimizer=o2, scheduler=None)
            assert _hash(m2.state_dict()) == _hash(full)
            for a, b in zip(o2.state_dict()["state"].values(), osd["state"].values()):
                torch.testing.assert_close(a["exp_avg"], b["exp_avg"])
        finally:
            shutil.rmtree(path, ignore_errors=True)
        exported = D.export_module(edar, single_rank_group, build)
        assert exported is not edar and _hash(exported.state_dict()) == _hash(full)


class TestTorchrun:
    def test_ddp_ranks_stay_in_sync(self, ddp_edar):
        from edar_rl.modules import EDAR
        from edar_rl.training_state import TRAINING_STATE_DIR

        r0, r1 = _reports(ddp_edar)
        assert r0["params"] == r1["params"], "DDP ranks diverged"
        assert r0["first_batch"] != r1["first_batch"], "both ranks sampled the same batch"
        assert r0["loss"] == r1["loss"]  # logged loss is the mean over ranks
        edar = EDAR.from_pretrained(ddp_edar / "edar")
        assert _hash(edar.state_dict()) == r0["params"]
        state = ddp_edar / TRAINING_STATE_DIR
        assert (state / "rank1_rng.safetensors").exists() and not (state / "rank0_rng.safetensors").exists()
        from edar_rl.trainer import read_scalars

        assert len(read_scalars(ddp_edar)["train/loss"]) == STEPS // 3  # one writer

    @pytest.mark.slow
    def test_fsdp_matches_ddp_and_resumes(self, data, ddp_edar):
        from edar_rl.modules import EDAR

        out = data.parent / "edar_fsdp"
        args = ("train-edar", "--config", "train_edar_toy", "distributed=fsdp", f"data.dir={data}", f"out_dir={out}",
                f"optim.steps={STEPS}")
        # Killed after the step-3 state, then resumed: every rank restores its own generators.
        killed = _torchrun(*args, extra_env={"EDAR_TEST_STOP_AFTER_BATCHES": "4"}, check=False)
        assert killed.returncode != 0 and not (out / "edar").exists()
        resumed = _torchrun(*args)
        assert "resuming from step 3" in resumed.stderr
        r0, r1 = _reports(out)
        assert r0["sharded"] and r0["params"] == r1["params"]
        fsdp = EDAR.from_pretrained(out / "edar").state_dict()
        ddp = EDAR.from_pretrained(ddp_edar / "edar").state_dict()
        for k in ddp:  # same maths, sharded: equal up to reduction order
            torch.testing.assert_close(fsdp[k], ddp[k], atol=1e-5, rtol=1e-5)

    @pytest.mark.slow
    def test_train_policy_ddp(self, data, ddp_edar):
        from edar_rl.agent import Agent

        out = data.parent / "policy_ddp"
        _torchrun("train-policy", "--config", "train_policy_toy", "distributed=ddp", f"data.dir={data}",
                  f"edar_dir={ddp_edar / 'edar'}", f"out_dir={out}", f"policy_optim.steps={STEPS}")
        r0, r1 = _reports(out)
        assert r0["params"] == r1["params"] and r0["first_batch"] != r1["first_batch"]
        agent = Agent.from_pretrained(out / "agent")
        assert _hash(agent.policy.state_dict()) == r0["params"]
