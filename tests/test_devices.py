"""edar_rl.devices and the ``device`` of every entry point, checked on a CPU-only machine.

The plumbing tests run a real training step of each stage on the ``meta`` device: torch refuses any
operation that mixes a ``meta`` tensor with a CPU one, and any read of a value back to the host
(``.item()``, ``float()``, a data-dependent branch), so a step that completes there touched nothing
left on the CPU and waited on nothing. Each test also asserts the device of every parameter, buffer,
batch entry and table the step read. The ``cuda``-marked twin of these checks is ``tests/test_cuda.py``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

import edar_rl.data.training_batches as training_batches
from edar_rl import cli
from edar_rl import devices as dv
from edar_rl.compilation import resolve_training_compile
from edar_rl.config_validation import check_config
from edar_rl.context import ContextSpec
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.data.training_batches import TargetBuilder, context_shape, make_chunk_dataset
from edar_rl.distributed import init_distributed
from edar_rl.errors import ConfigError, UserValueError
from edar_rl.modules import EDAR, EDARConfig
from edar_rl.precision import resolve_precision
from edar_rl.trainer import Trainer, train_edar, train_mlp, train_policy

META = torch.device("meta")
NO_CUDA = "device=cuda but torch.cuda.is_available\\(\\) is False — install a CUDA build of torch, or use device=cpu"


@pytest.fixture
def two_gpus(monkeypatch):
    """A machine with two CUDA devices, as far as the resolver can tell."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    chosen: list[int] = []
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: chosen.append(torch.device("cuda", d).index
                                                                          if isinstance(d, int) else d.index))
    return chosen


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusals of a CPU-only machine")
class TestResolveDevice:
    def test_auto_and_cpu(self):
        assert dv.resolve_device("auto") == dv.resolve_device(None) == dv.resolve_device("cpu") == torch.device("cpu")
        assert dv.resolve_device(" CPU ") == torch.device("cpu")
        assert dv.resolve_device(META) == META  # any torch.device but CUDA is taken as given

    @pytest.mark.parametrize("name", ["cuda", "cuda:0", torch.device("cuda")])
    def test_cuda_without_cuda_is_one_line(self, name):
        with pytest.raises(UserValueError, match=NO_CUDA.replace("device=cuda", f"device={name}")):
            dv.resolve_device(name)

    @pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:x", "cuda0", "tpu", ""])
    def test_not_a_device(self, name):
        with pytest.raises(UserValueError, match="is not a device — write auto, cpu, cuda or cuda:N"):
            dv.resolve_device(name)

    def test_with_two_gpus(self, two_gpus):
        assert dv.resolve_device("auto") == torch.device("cuda", 0)  # with its index: equal to a tensor's device
        assert dv.resolve_device("cuda") == torch.device("cuda", 0)
        assert dv.resolve_device("cuda:1") == torch.device("cuda", 1)
        assert dv.resolve_device("cpu") == torch.device("cpu")
        with pytest.raises(UserValueError, match=r"device=cuda:2 but this machine has 2 CUDA device\(s\)"):
            dv.resolve_device("cuda:2")


class TestCheckDeviceName:
    @pytest.mark.parametrize("name", ["auto", "cpu", "cuda", "cuda:0", "cuda:12", "CUDA:1"])
    def test_accepted(self, name):
        assert dv.check_device_name(name) == name.lower()

    def test_refused(self):
        with pytest.raises(UserValueError, match="device='mps' is not a device"):
            dv.check_device_name("mps")


class TestToDevice:
    def test_cpu_is_no_copy(self):
        td = TensorDict({"a": torch.ones(2)}, batch_size=[2])
        x = torch.ones(3)
        assert dv.to_device(td, torch.device("cpu")) is td and dv.to_device(x, torch.device("cpu")) is x

    def test_moves_tensors_and_tensordicts(self):
        td = TensorDict({"a": torch.ones(2), ("b", "c"): torch.zeros(2, 3)}, batch_size=[2])
        out = dv.to_device(td, META)
        assert all(v.device == META for v in out.values(True, True))
        assert dv.to_device(torch.ones(3), META).device == META

    def test_other_objects_pass_through(self):
        batch = (torch.ones(1), "x")
        assert dv.to_device(batch, META) is batch


class TestOptimizerAndCollectorDevices:
    def test_fused_on_cuda_only(self):
        assert dv.fused_optimizer(torch.device("cuda", 0)) is True
        assert dv.fused_optimizer(torch.device("cpu")) is None

    def test_collector_devices(self):
        assert dv.collector_devices(torch.device("cpu")) == {}
        gpu = torch.device("cuda", 0)
        assert dv.collector_devices(gpu) == {"policy_device": gpu, "env_device": torch.device("cpu"),
                                             "storing_device": torch.device("cpu")}


class TestAssignWorkerGpu:
    def test_spreads_workers_over_gpus(self, two_gpus):
        for worker in range(5):
            dv.assign_worker_gpu(worker)
        assert two_gpus == [0, 1, 0, 1, 0]

    def test_no_op_without_cuda(self, monkeypatch):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        monkeypatch.setattr(torch.cuda, "set_device", lambda d: pytest.fail("set_device without CUDA"))
        dv.assign_worker_gpu(3)


class TestCudaFacts:
    def test_reports_versions(self):
        facts = dv.cuda_facts()
        assert facts["torch"] == torch.__version__ and facts["cuda_available"] == torch.cuda.is_available()
        assert isinstance(facts["devices"], list)


def test_auto_precision_and_compile():
    gpu, cpu = torch.device("cuda", 0), torch.device("cpu")
    assert resolve_precision("auto", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    assert resolve_training_compile("auto", cpu) is False and resolve_training_compile("auto", gpu) is True
    assert resolve_training_compile(True, cpu) is True
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp16", cpu)
    with pytest.raises(ValueError, match="compile must be false, true or 'auto'"):
        resolve_training_compile("aot", cpu)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of a CPU-only machine")
def test_init_distributed_without_torchrun_takes_the_device():
    assert init_distributed("none", device="cpu").device == torch.device("cpu")
    assert init_distributed("none").device == torch.device("cpu")  # auto without CUDA
    with pytest.raises(UserValueError, match=r"is_available\(\) is False"):
        init_distributed("none", device="cuda")


# -- every step on its device ---------------------------------------------------------------------
class _OneStep(Exception):
    """Raised by the patched ``Trainer.train`` after its one checked step."""


def _assert_on(device: torch.device, *things, where: str = "") -> None:
    for thing in things:
        if isinstance(thing, nn.Module):
            tensors = {f"{type(thing).__name__}.{n}": t for n, t in [*thing.named_parameters(),
                                                                       *thing.named_buffers()]}
        elif isinstance(thing, TensorDictBase):
            tensors = {str(k): v for k, v in thing.items(True, True)}
        elif isinstance(thing, dict):
            tensors = {str(k): v for k, v in thing.items()}
        else:
            tensors = {where: thing}
        off = {name: t.device for name, t in tensors.items() if t.device != device}
        assert not off, f"{where}: not on {device}: {off}"


@pytest.fixture
def one_step(monkeypatch):
    """``Trainer.train`` runs one step and checks model, loss, batch and metrics are all on the Trainer's device."""
    seen: dict[str, object] = {}

    def train(self: Trainer):
        batch = dv.to_device(self.next_batch(), self.device)
        _assert_on(self.device, self.model, where="model")
        if isinstance(self.loss_fn, nn.Module):
            _assert_on(self.device, self.loss_fn, where="loss")
        _assert_on(self.device, batch, where="batch")
        metrics = self.step(batch)
        _assert_on(self.device, metrics, where="metrics")
        seen.update(trainer=self, metrics=metrics)
        raise _OneStep

    monkeypatch.setattr(Trainer, "train", train)
    return seen


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data = write_synthetic_dataset(tmp_path_factory.mktemp("dev") / "data", with_images=False)
    spec = ContextSpec(kind="sim_state")
    return make_chunk_dataset(data, spec, chunk_size=4, seed=0), spec


def _edar(ds, spec) -> EDAR:
    n, d = context_shape(ds, spec)
    return EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=4, context_dim=d, num_context_tokens=n))


class TestEveryStepOnItsDevice:
    def test_trainer_moves_model_and_batches(self, tmp_path, one_step):
        model = nn.Linear(3, 1)
        optim = torch.optim.SGD(model.parameters(), lr=0.1)
        trainer = Trainer(model=model, loss_fn=lambda x: {"loss_mse": model(x).pow(2).mean()}, optimizer=optim,
                          next_batch=lambda: torch.randn(4, 3), steps=1, out_dir=tmp_path, device=META, progress=False)
        assert trainer.device == META and model.weight.device == META and trainer.precision == "fp32"
        with pytest.raises(_OneStep):
            trainer.train()

    def test_stage_one(self, tmp_path, dataset, one_step):
        ds, spec = dataset
        edar = _edar(ds, spec)
        with pytest.raises(_OneStep):
            train_edar(edar, ds, context=spec, out_dir=tmp_path, steps=2, batch_size=8, progress=False, device=META)
        assert one_step["trainer"].model is edar and set(one_step["metrics"]) >= {"loss", "loss_act", "loss_eff"}

    @pytest.mark.parametrize("interface", ["latent", "raw_chunk"])
    def test_stage_two_with_its_tables(self, tmp_path, dataset, one_step, monkeypatch, interface):
        ds, spec = dataset
        edar = _edar(ds, spec) if interface == "latent" else None
        tables: list[tuple[torch.Tensor, torch.Tensor | None]] = []
        real_call = TargetBuilder.__call__

        def call(self, batch):
            tables.append((self.table, self.latent_table))
            return real_call(self, batch)

        monkeypatch.setattr(TargetBuilder, "__call__", call)
        from edar_rl.policies import LatentFlowPolicy

        # the one data-dependent check outside the step (finite, positive statistics) reads values back
        monkeypatch.setattr(LatentFlowPolicy, "set_target_statistics", lambda self, loc, scale: None)
        with pytest.raises(_OneStep):
            # steps * batch_size >= len(dataset): the latent targets come from the table encoded once
            train_policy(ds, context=spec, out_dir=tmp_path, edar=edar, interface=interface, preset="cpu_tiny",
                         steps=20, batch_size=8, stats_samples=16, progress=False, device=META)
        table, latent_table = tables[-1]
        assert table.device == META
        if interface == "latent":
            assert latent_table is not None and latent_table.device == META
            _assert_on(META, edar, where="frozen EDAR")
        assert "loss_flow" in one_step["metrics"]

    def test_mlp_peer(self, tmp_path, dataset, one_step):
        ds, spec = dataset
        with pytest.raises(_OneStep):
            train_mlp(ds, context=spec, out_dir=tmp_path, hidden_dim=16, depth=1, steps=1, batch_size=8,
                      progress=False, device=META)
        assert "loss_bc" in one_step["metrics"]

    def test_cpu_runs_stay_where_they_were(self, tmp_path, dataset):
        ds, spec = dataset
        edar = _edar(ds, spec)
        train_edar(edar, ds, context=spec, out_dir=tmp_path, steps=1, batch_size=8, progress=False, device="cpu")
        _assert_on(torch.device("cpu"), edar, where="EDAR")


class TestInferenceDevices:
    @pytest.fixture(scope="class")
    def agent_dir(self, tmp_path_factory, dataset):
        ds, spec = dataset
        out = tmp_path_factory.mktemp("agent")
        edar = _edar(ds, spec)
        summary = train_policy(ds, context=spec, out_dir=out, edar=edar, preset="cpu_tiny", steps=1, batch_size=8,
                               n_exec=2, stats_samples=16, progress=False, device="cpu")
        return summary["agent_dir"]

    def test_agent_loads_on_the_device(self, agent_dir):
        from edar_rl.agent import Agent

        agent = Agent.from_pretrained(agent_dir, device=META)
        assert agent.device == META
        _assert_on(META, agent.policy, agent.edar, where="agent")
        transform = agent.action_transform()
        assert transform.edar is agent.edar  # the transform decodes with the agent's EDAR, where it is
        assert next(agent.actor().parameters()).device == META
        assert Agent.from_pretrained(agent_dir, device="cpu").device == torch.device("cpu")

    def test_worker_factories_take_a_device(self, agent_dir):
        from edar_rl.agent import AgentPolicyFactory, load_agent_cached

        actor = AgentPolicyFactory(agent_dir, device="cpu")("reach-v3")
        assert next(actor.parameters()).device == torch.device("cpu")
        assert load_agent_cached(agent_dir, None, "fp32", False, "cpu") is load_agent_cached(agent_dir, None, "fp32",
                                                                                             False, "cpu")
        with pytest.raises(UserValueError, match="device='gpu' is not a device"):
            AgentPolicyFactory(agent_dir, device="gpu")

    def test_transforms_move_their_frozen_modules(self, dataset):
        from edar_rl.envs.transforms import LatentActionTransform
        from edar_rl.normalization import NormalizationStats
        from edar_rl.vision import VisualTokens, make_image_encoder

        ds, spec = dataset
        edar = _edar(ds, spec)
        stats = NormalizationStats.from_data(action=torch.randn(20, 4))
        LatentActionTransform(edar, n_exec=2, normalization=stats, device=META)
        _assert_on(META, edar, where="EDAR of the transform")
        tokens = VisualTokens(make_image_encoder("offline", token_grid=2), device=META)
        _assert_on(META, tokens.encoder, where="encoder of VisualTokens")

    def test_feature_cache_encodes_on_the_device(self, tmp_path, monkeypatch):
        data = write_synthetic_dataset(tmp_path / "img", episode_lengths=(6,), image_size=16)
        spec = ContextSpec(kind="images", camera_names=("view0", "view1"), image_size=16,
                           encoder_kwargs={"token_grid": 1, "image_size": 16})
        used: list[torch.device] = []
        real = training_batches.build_feature_cache

        def build(frames, encoder, out_dir, **kwargs):
            used.append(next(encoder.parameters()).device)
            if used[-1] == META:
                raise _OneStep
            return real(frames, encoder, out_dir, **kwargs)

        monkeypatch.setattr(training_batches, "build_feature_cache", build)
        with pytest.raises(_OneStep):
            make_chunk_dataset(data, spec, chunk_size=4, cache_root=tmp_path / "c", device=META, progress=False)
        assert used == [META]
        assert next(spec.image_encoder.parameters()).device == torch.device("cpu")  # a copy moved, not the spec's
        make_chunk_dataset(data, spec, chunk_size=4, cache_root=tmp_path / "c", device="cpu", progress=False)
        assert used[-1] == torch.device("cpu")


class TestDeviceOption:
    COMMANDS = ("train_edar", "train_policy", "evaluate", "finetune", "demo")

    @pytest.mark.parametrize("name", [*COMMANDS, "train_edar_toy", "train_policy_toy", "evaluate_toy",
                                      "finetune_toy", "demo_toy"])
    def test_every_model_command_has_it(self, name):
        cfg = cli.compose_config(name, [])
        assert cfg.device == "auto"
        assert check_config(cli.compose_config(name, ["device=cuda:1"])).device == "cuda:1"  # spelling only
        with pytest.raises(ConfigError, match="device='gpu' is not a device"):
            check_config(cli.compose_config(name, ["device=gpu"]))

    def test_paper_recipes_are_auto(self):
        cfg = check_config(cli.compose_config("train_policy", ["+paper=metaworld"]))
        assert cfg.optim.precision == cfg.optim.compile == cfg.policy_optim.precision == "auto"
        assert cfg.policy_optim.compile == "auto"
        with pytest.raises(ConfigError, match="optim.compile='yes' is not one of"):
            check_config(cli.compose_config("train_edar", ["optim.compile=yes"]))

    @pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of a CPU-only machine")
    def test_cuda_on_a_cpu_machine_is_one_line(self, capsys, tmp_path):
        data = write_synthetic_dataset(tmp_path / "data", episode_lengths=(8, 6), with_images=False)
        rc = cli.main(["train-edar", "--config", "train_edar_toy", f"data.dir={data}", f"out_dir={tmp_path / 'o'}",
                       "device=cuda"])
        err = capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err
        assert "edar-rl train-edar: error: device=cuda but torch.cuda.is_available() is False — install a CUDA " \
               "build of torch, or use device=cpu" in err
        assert not (tmp_path / "o").exists()
