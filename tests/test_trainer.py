"""edar_rl.trainer: the loop resumes identically, logs through TorchRL's loggers, and the stage functions."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file
from torch import nn
from torchrl.record.loggers import CSVLogger

import edar_rl.data.training_batches
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.trainer import METRICS_DIR, Trainer, read_scalars, seed_everything, train_edar, train_policy


class _Killed(Exception):
    """Stands for SIGKILL: the loop stops between two steps, nothing after it runs."""


def _run(out_dir, **kwargs) -> nn.Module:
    """A noisy regression whose every step uses the data generator and torch's global RNG (dropout)."""
    trainer = _trainer(out_dir, **kwargs)
    trainer.train()
    return trainer.model


def _trainer(out_dir, *, steps: int = 12, kill_at: int | None = None, **kwargs) -> Trainer:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 16), nn.Dropout(0.3), nn.Linear(16, 1))
    optim = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=steps, eta_min=1e-4)
    gen = torch.Generator().manual_seed(1)
    calls = [0]

    def next_batch() -> torch.Tensor:
        calls[0] += 1
        if kill_at is not None and calls[0] == kill_at:
            raise _Killed
        return torch.randn(8, 3, generator=gen)

    def loss_fn(x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"loss_mse": (model(x).squeeze(-1) - x.sum(-1)).pow(2).mean(), "x_mean": x.mean()}

    return Trainer(model=model, loss_fn=loss_fn, optimizer=optim, scheduler=sched, next_batch=next_batch, steps=steps,
                   out_dir=out_dir, generators={"data": gen}, grad_clip=1.0, progress=False, **kwargs)


class TestTrainer:
    def test_killed_and_resumed_equals_uninterrupted(self, tmp_path):
        straight = _run(tmp_path / "straight", log_every=2, checkpoint_every=4)
        with pytest.raises(_Killed):
            _run(tmp_path / "killed", log_every=2, checkpoint_every=4, kill_at=7)  # after the step-4 state
        resumed = _run(tmp_path / "killed", log_every=2, checkpoint_every=4)
        for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
            assert torch.equal(a, b), k
        # the resumed run appends to the killed run's metrics; from the resume point the rows equal the straight run's
        a, b = read_scalars(tmp_path / "straight"), read_scalars(tmp_path / "killed")
        assert [s for s, _ in a["train/loss"]] == [2, 4, 6, 8, 10, 12]
        assert [s for s, _ in b["train/loss"]] == [2, 4, 6, 6, 8, 10, 12]  # step 6 logged before the kill too
        assert b["train/loss"][3:] == a["train/loss"][2:] and b["train/lr"][3:] == a["train/lr"][2:]
        assert a["train/loss_mse"] == a["train/loss"] and len(a["train/x_mean"]) == 6

    def test_state_without_generator_state_would_diverge(self, tmp_path):
        # the check above is not vacuous: a resume that did not restore the generators ends elsewhere
        straight = _run(tmp_path / "straight", checkpoint_every=4)
        with pytest.raises(_Killed):
            _run(tmp_path / "killed", checkpoint_every=4, kill_at=7)
        state = load_file(tmp_path / "killed" / "training_state" / "state.safetensors")
        assert {"rng/torch", "rng/data"} <= set(state)
        from safetensors.torch import save_file

        state["rng/data"] = torch.Generator().manual_seed(99).get_state()
        save_file(state, str(tmp_path / "killed" / "training_state" / "state.safetensors"))
        resumed = _run(tmp_path / "killed", checkpoint_every=4)
        assert any(not torch.equal(a, b) for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()))

    def test_fresh_run_replaces_old_metrics(self, tmp_path):
        _run(tmp_path / "run", steps=4, log_every=1)
        import shutil

        shutil.rmtree(tmp_path / "run" / "training_state")  # a new run in the same folder, not a resume
        _run(tmp_path / "run", steps=2, log_every=1)
        assert [s for s, _ in read_scalars(tmp_path / "run")["train/loss"]] == [1, 2]

    def test_tensorboard_and_custom_loggers(self, tmp_path):
        _run(tmp_path / "tb", steps=2, log_every=1, tensorboard=True)
        assert any((tmp_path / "tb" / "tensorboard").glob("events.out.tfevents.*"))
        custom = CSVLogger(exp_name="mine", log_dir=str(tmp_path / "elsewhere"))
        _run(tmp_path / "custom", steps=3, log_every=3, loggers=[custom])
        assert not (tmp_path / "custom" / METRICS_DIR).exists()
        rows = (tmp_path / "elsewhere" / "mine" / "scalars" / "train" / "loss.csv").read_text().splitlines()
        assert len(rows) == 1 and rows[0].startswith("3,")

    def test_periodic_eval_in_eval_mode(self, tmp_path):
        modes = []

        def probe(step: int) -> dict[str, float]:
            modes.append((step, model_ref[0].training))
            return {"score": float(step)}

        model_ref: list[nn.Module] = []
        torch.manual_seed(0)
        model = nn.Linear(2, 1)
        model_ref.append(model)
        optim = torch.optim.SGD(model.parameters(), lr=0.1)
        last = Trainer(model=model, loss_fn=lambda x: {"loss_l2": model(x).pow(2).mean()}, optimizer=optim,
                       next_batch=lambda: torch.ones(4, 2), steps=4, out_dir=tmp_path, progress=False,
                       periodic_eval=probe, eval_every=2).train()
        assert modes == [(2, False), (4, False)] and last["eval/score"] == 4.0
        assert read_scalars(tmp_path)["eval/score"] == [(2, 2.0), (4, 4.0)]
        assert last["train/lr"] == 0.1  # no scheduler: the optimiser's rate

    def test_killed_and_resumed_average_equals_uninterrupted(self, tmp_path):
        straight = _trainer(tmp_path / "straight", checkpoint_every=4, ema_decay=0.9)
        straight.train()
        with pytest.raises(_Killed):
            _trainer(tmp_path / "killed", checkpoint_every=4, kill_at=7, ema_decay=0.9).train()
        resumed = _trainer(tmp_path / "killed", checkpoint_every=4, ema_decay=0.9)
        resumed.train()
        assert resumed.trained_model is resumed.ema.module and int(resumed.ema.n_averaged) == 12
        for (k, a), b in zip(straight.ema.state_dict().items(), resumed.ema.state_dict().values()):
            assert torch.equal(a, b), k
        assert not torch.equal(straight.trained_model[0].weight, straight.model[0].weight)  # not the last iterate
        assert not straight.trained_model.training

    def test_a_resume_with_another_ema_setting_is_refused(self, tmp_path):
        from edar_rl.checkpoint import CheckpointError

        _run(tmp_path / "with", steps=2, ema_decay=0.9)
        with pytest.raises(CheckpointError, match="saved with a weight average .* this run is without one"):
            _run(tmp_path / "with", steps=4)
        _run(tmp_path / "without", steps=2)
        with pytest.raises(CheckpointError, match="saved without a weight average .* this run is with one"):
            _run(tmp_path / "without", steps=4, ema_decay=0.9)
        with pytest.raises(CheckpointError, match=r"saved with ema_decay=0.9 and this run asks for 0.99; resume"):
            _run(tmp_path / "with", steps=4, ema_decay=0.99)
        _run(tmp_path / "with", steps=4, ema_decay=0.9)  # its own cap resumes

    def test_no_average_with_fsdp(self, tmp_path):
        from edar_rl.distributed import DistributedContext

        with pytest.raises(ValueError, match="ema_decay is not supported with distributed=fsdp"):
            _trainer(tmp_path, ema_decay=0.9, distributed=DistributedContext(strategy="fsdp"))

    def test_bad_arguments(self, tmp_path):
        with pytest.raises(ValueError, match="log_every and checkpoint_every must be >= 1"):
            Trainer(model=nn.Linear(1, 1), loss_fn=dict, optimizer=None, next_batch=list, steps=1, out_dir=tmp_path,
                    log_every=0)
        with pytest.raises(FileNotFoundError, match="No metrics in"):
            read_scalars(tmp_path / "nothing")


def _kill_at_call(monkeypatch, name: str, kill_at: int) -> None:
    """``edar_rl.data.training_batches.<name>`` raises :class:`_Killed` on its ``kill_at``-th call."""
    real, calls = getattr(edar_rl.data.training_batches, name), [0]

    def counted(*args, **kwargs):
        calls[0] += 1
        if calls[0] == kill_at:
            raise _Killed
        return real(*args, **kwargs)

    monkeypatch.setattr(edar_rl.data.training_batches, name, counted)


def _edar_run(data, out, monkeypatch=None, kill_at=None):
    from edar_rl.context import ContextSpec
    from edar_rl.data.training_batches import context_shape, make_chunk_dataset
    from edar_rl.modules import EDAR, EDARConfig

    if kill_at is not None:
        _kill_at_call(monkeypatch, "sample_batch", kill_at)
    seed_everything(0)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=4, seed=0)
    n, d = context_shape(ds, spec)
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=4, context_dim=d, num_context_tokens=n))
    try:
        return train_edar(edar, ds, context=spec, out_dir=out, steps=6, batch_size=8, log_every=3,
                          checkpoint_every=3, progress=False)
    finally:
        if monkeypatch is not None:
            monkeypatch.undo()


def test_train_edar_resumes_identically(tmp_path, monkeypatch):
    """Stage 1 through the library: killed after its step-3 state and rerun, it ends on the uninterrupted weights."""
    data = write_synthetic_dataset(tmp_path / "data", with_images=False)
    summary = _edar_run(data, tmp_path / "straight")
    assert summary["steps"] == 6 and (tmp_path / "straight" / "summary.json").exists()
    with pytest.raises(_Killed):
        _edar_run(data, tmp_path / "killed", monkeypatch, kill_at=6)  # the probe batch is call 1
    _edar_run(data, tmp_path / "killed")
    a = load_file(tmp_path / "straight" / "edar" / "model.safetensors")
    b = load_file(tmp_path / "killed" / "edar" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    from edar_rl.modules import EDAR

    meta = EDAR.from_pretrained(tmp_path / "straight" / "edar").metadata
    assert meta["context"]["kind"] == "sim_state" and "normalization" in meta and meta["steps"] == 6


@pytest.mark.parametrize("stage", ["flow", "mlp"])
def test_state_noise_reaches_the_batches_and_resumes_identically(tmp_path, monkeypatch, stage):
    """Stage 2 with ``state_noise``: other weights than without it; killed after its step-3 state and rerun,
    the noise generator saved with the state replays the noise and the run ends on the uninterrupted weights."""
    from edar_rl.context import ContextSpec
    from edar_rl.data.training_batches import make_chunk_dataset
    from edar_rl.trainer import train_mlp

    data = write_synthetic_dataset(tmp_path / "data", with_images=False)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=4, seed=0)

    def run(name, noise, kill_at=None):
        if kill_at is not None:
            _kill_at_call(monkeypatch, "add_state_noise", kill_at)
        seed_everything(0)
        kw = dict(context=spec, out_dir=tmp_path / name, steps=6, batch_size=8, progress=False, log_every=3,
                  checkpoint_every=3, state_noise=noise)
        try:
            if stage == "flow":
                train_policy(ds, interface="raw_chunk", preset="cpu_tiny", stats_samples=64, **kw)
            else:
                train_mlp(ds, hidden_dim=16, depth=1, **kw)
        finally:
            monkeypatch.undo()
        return load_file(tmp_path / name / "training_state" / "state.safetensors")

    clean, straight = run("clean", 0.0), run("straight", 0.3)
    weights = [k for k in straight if k.startswith("model/")]
    assert any(not torch.equal(clean[k], straight[k]) for k in weights)  # the option reaches the batches
    with pytest.raises(_Killed):
        run("killed", 0.3, kill_at=5)  # step 4's batch: the state of step 3 is on disk
    resumed = run("killed", 0.3)
    assert all(torch.equal(resumed[k], straight[k]) for k in weights)


def _regression(out_dir, **kwargs) -> tuple[nn.Module, dict[str, float]]:
    """A deterministic regression (no dropout: a compiled graph draws other random numbers) for precision/compile."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(8, 64), nn.GELU(), nn.Linear(64, 1))
    optim = torch.optim.SGD(model.parameters(), lr=0.05)
    gen = torch.Generator().manual_seed(1)

    def loss_fn(x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"loss_mse": (model(x).squeeze(-1) - x.sum(-1)).pow(2).mean()}

    last = Trainer(model=model, loss_fn=loss_fn, optimizer=optim, next_batch=lambda: torch.randn(32, 8, generator=gen),
                   steps=10, out_dir=out_dir, log_every=10, progress=False, **kwargs).train()
    return model, last


@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_bf16_and_compiled_steps_stay_near_fp32(tmp_path, compile):
    ref, ref_last = _regression(tmp_path / "fp32")
    model, last = _regression(tmp_path / "other", precision="bf16", compile=compile)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert not all(torch.equal(a, b) for a, b in zip(ref.parameters(), model.parameters()))  # bf16 really ran
    for a, b in zip(ref.parameters(), model.parameters(), strict=True):
        torch.testing.assert_close(b, a, atol=2e-2, rtol=2e-2)
    assert abs(last["train/loss"] - ref_last["train/loss"]) < 0.05 * ref_last["train/loss"]
    with pytest.raises(ValueError, match="precision must be one of"):
        _regression(tmp_path / "bad", precision="fp8")


@pytest.mark.parametrize("mode", ["per_dimension", "per_coordinate"])
def test_train_policy_target_statistics(tmp_path, mode):
    """Stage 2's target normalisation: pooled over the latent tokens, or one mean/std per (token, dim)."""
    from edar_rl import keys as K
    from edar_rl.agent import Agent
    from edar_rl.context import ContextSpec
    from edar_rl.data.training_batches import context_shape, make_chunk_dataset, sample_batch
    from edar_rl.modules import EDAR, EDARConfig
    from edar_rl.trainer import train_policy

    data = write_synthetic_dataset(tmp_path / "data", with_images=False)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=4, seed=0)
    n, d = context_shape(ds, spec)
    seed_everything(0)
    edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=4, context_dim=d, num_context_tokens=n))
    with torch.no_grad():  # distinct token offsets, as trained register tokens have
        edar.encoder.registers.add_(torch.arange(4.0)[:, None] * 3.0)
    summary = train_policy(ds, context=spec, out_dir=tmp_path / mode, edar=edar, preset="cpu_tiny", steps=1,
                           batch_size=8, stats_samples=256, target_statistics=mode, progress=False)
    policy = Agent.from_pretrained(summary["agent_dir"]).policy
    # the same sample the trainer fitted on (its generator: seed + 1)
    batch = sample_batch(ds, spec, 256, torch.Generator().manual_seed(1))
    with torch.no_grad():
        z = edar.encode(batch.get(K.ACTION_CHUNK_KEY), batch.get(K.VISUAL_TOKENS_KEY))
    zn = policy.normalize_target(z)
    if mode == "per_coordinate":
        torch.testing.assert_close(zn.mean(0), torch.zeros(4, 4), atol=1e-4, rtol=0)
        torch.testing.assert_close(zn.std(0, correction=0), torch.ones(4, 4), atol=1e-4, rtol=0)
    else:
        assert torch.equal(policy.target_scale, policy.target_scale[:1].expand(4, 4))  # one scale per dim
        torch.testing.assert_close(zn.mean((0, 1)), torch.zeros(4), atol=1e-4, rtol=0)
        assert zn.mean(0).abs().max() > 0.1  # the token offsets survive the pooled statistics


def test_train_policy_rejects_unknown_target_statistics(tmp_path):
    from edar_rl.context import ContextSpec
    from edar_rl.data.training_batches import make_chunk_dataset
    from edar_rl.trainer import train_policy

    data = write_synthetic_dataset(tmp_path / "data", with_images=False)
    ds = make_chunk_dataset(data, ContextSpec(kind="sim_state"), chunk_size=4, seed=0)
    with pytest.raises(ValueError, match="target_statistics must be one of"):
        train_policy(ds, context=ContextSpec(kind="sim_state"), out_dir=tmp_path / "x", interface="raw_chunk",
                     target_statistics="whitened")


def test_saved_step_reads_a_state_without_loading_it(tmp_path):
    from edar_rl.training_state import TRAINING_STATE_DIR, load_training_state, save_training_state, saved_step

    model = nn.Linear(2, 2)
    optim = torch.optim.AdamW(model.parameters())
    path = tmp_path / TRAINING_STATE_DIR
    assert saved_step(path) is None  # nothing written yet
    save_training_state(path, model=model, optimizer=optim, scheduler=None, step=1500)
    assert saved_step(path) == 1500
    assert load_training_state(path, model=model, optimizer=optim, scheduler=None)["step"] == 1500
