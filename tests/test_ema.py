"""edar_rl.ema and ``ema_decay``: the weight average follows its recurrence and is what is saved (the loop's
resume with it: tests/test_trainer.py)."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.ema import ema_decay_at, make_ema


def test_the_decay_warms_up_to_its_cap():
    assert ema_decay_at(0, 0.9999) == 0.0  # the first update copies the weights
    assert ema_decay_at(1000, 0.9999) == pytest.approx(1 - 1001 ** -0.75)  # 0.9944, Diffusion Policy's schedule
    assert ema_decay_at(10**7, 0.999) == 0.999
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match=r"ema_decay must be in \(0, 1\)"):
            make_ema(nn.Linear(1, 1), bad)


def test_the_average_follows_its_recurrence():
    torch.manual_seed(0)
    model = nn.Linear(2, 2)
    model.register_buffer("calls", torch.zeros((), dtype=torch.long))  # an integer buffer: copied, not averaged
    ema = make_ema(model, 0.5)
    expected = None
    for t in range(6):
        with torch.no_grad():
            model.weight.add_(torch.randn(2, 2))
            model.calls += 1
        ema.update_parameters(model)
        d = ema_decay_at(t, 0.5)
        expected = model.weight.detach().clone() if expected is None else d * expected + (1 - d) * model.weight.detach()
    torch.testing.assert_close(ema.module.weight, expected, rtol=0, atol=1e-6)
    assert not torch.equal(ema.module.weight, model.weight)  # the cap (0.5) is reached from t = 2 on
    assert int(ema.module.calls) == 6


@pytest.mark.parametrize("stage", ["flow", "mlp"])
def test_the_saved_agent_holds_the_average(tmp_path, stage):
    from edar_rl.agent import Agent, MLPAgent
    from edar_rl.context import ContextSpec
    from edar_rl.data.training_batches import make_chunk_dataset
    from edar_rl.trainer import train_mlp, train_policy

    data = write_synthetic_dataset(tmp_path / "data", with_images=False)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=4, seed=0)
    if stage == "flow":
        summary = train_policy(ds, context=spec, out_dir=tmp_path / "run", interface="raw_chunk", preset="cpu_tiny",
                               steps=6, batch_size=8, stats_samples=64, progress=False, ema_decay=0.9)
        policy = Agent.from_pretrained(summary["agent_dir"]).policy
    else:
        summary = train_mlp(ds, context=spec, out_dir=tmp_path / "run", hidden_dim=16, depth=1, steps=6,
                            batch_size=8, progress=False, ema_decay=0.9)
        policy = MLPAgent.from_pretrained(summary["agent_dir"]).policy
    assert summary["ema_decay"] == 0.9
    state = load_file(tmp_path / "run" / "training_state" / "state.safetensors")
    saved = policy.state_dict()
    averaged = {k[len("ema/module."):]: v for k, v in state.items() if k.startswith("ema/module.")}
    last = {k[len("model/"):]: v for k, v in state.items() if k.startswith("model/")}
    assert set(averaged) == set(saved)
    for k, v in saved.items():
        assert torch.equal(v, averaged[k]), k
    assert any(not torch.equal(saved[k], last[k]) for k in saved)  # the agent is not the last iterate
    cls = Agent if stage == "flow" else MLPAgent
    beside = cls.from_pretrained(tmp_path / "run" / "agent_last_iterate").policy.state_dict()
    for k, v in beside.items():
        assert torch.equal(v, last[k]), k


def test_the_config_value_is_checked():
    from omegaconf import OmegaConf

    from edar_rl.errors import ConfigError
    from edar_rl.recipes.utils import ema_decay

    assert ema_decay(OmegaConf.create({"ema_decay": None})) is None
    assert ema_decay(OmegaConf.create({})) is None
    assert ema_decay(OmegaConf.create({"ema_decay": 0.9999})) == 0.9999
    for bad in (2, True, "fast", 0):
        with pytest.raises(ConfigError, match=r"policy_optim.ema_decay=.* is not a decay"):
            ema_decay(OmegaConf.create({"ema_decay": bad}))
