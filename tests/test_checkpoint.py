"""safetensors + JSON checkpoints: bit-exact round trip, refusals with clear messages."""

from __future__ import annotations

import json

import pytest
import torch

from edar_rl.checkpoint import CONFIG_NAME, WEIGHTS_NAME, CheckpointError, atomic_write_json
from edar_rl.modules import EDAR, EDARConfig


def make(**kw) -> EDAR:
    torch.manual_seed(0)
    values = dict(action_dim=4, chunk_size=8, context_dim=16, num_context_tokens=4)
    values.update(kw)
    return EDAR(EDARConfig.from_preset("cpu_tiny", **values)).eval()


class TestCheckpoint:
    def test_round_trip_bit_exact(self, tmp_path):
        edar = make()
        edar.save_pretrained(tmp_path / "ckpt", metadata={"normalization": {"action_mean": [0.0] * 4}})
        loaded = EDAR.from_pretrained(tmp_path / "ckpt").eval()
        actions, ctx = torch.randn(3, 8, 4), torch.randn(3, 4, 16)
        with torch.no_grad():
            for a, b in zip(edar(actions, ctx), loaded(actions, ctx)):
                assert torch.equal(a, b)
        assert loaded.metadata["normalization"]["action_mean"] == [0.0] * 4
        info = json.loads((tmp_path / "ckpt" / CONFIG_NAME).read_text())
        assert info["kind"] == "edar" and info["config"]["chunk_size"] == 8 and "git_revision" in info
        assert not list((tmp_path / "ckpt").glob("*.tmp")), "no temporary files left behind"

    def test_config_mismatch_is_refused(self, tmp_path):
        make().save_pretrained(tmp_path / "ckpt")
        info = json.loads((tmp_path / "ckpt" / CONFIG_NAME).read_text())
        info["config"]["hidden_dim"] = 128
        atomic_write_json(tmp_path / "ckpt" / CONFIG_NAME, info)
        with pytest.raises(CheckpointError, match="does not match.*shape mismatches"):
            EDAR.from_pretrained(tmp_path / "ckpt")

    def test_unknown_config_field_is_refused(self, tmp_path):
        make().save_pretrained(tmp_path / "ckpt")
        info = json.loads((tmp_path / "ckpt" / CONFIG_NAME).read_text())
        info["config"]["flux_capacitor"] = 1
        atomic_write_json(tmp_path / "ckpt" / CONFIG_NAME, info)
        with pytest.raises(ValueError, match="unknown fields \\['flux_capacitor'\\]"):
            EDAR.from_pretrained(tmp_path / "ckpt")

    def test_truncated_weights_are_refused(self, tmp_path):
        make().save_pretrained(tmp_path / "ckpt")
        w = tmp_path / "ckpt" / WEIGHTS_NAME
        w.write_bytes(w.read_bytes()[:100])
        with pytest.raises(CheckpointError, match="truncated, corrupted"):
            EDAR.from_pretrained(tmp_path / "ckpt")

    def test_corrupted_json_and_missing_files(self, tmp_path):
        make().save_pretrained(tmp_path / "ckpt")
        (tmp_path / "ckpt" / CONFIG_NAME).write_text("{not json")
        with pytest.raises(CheckpointError, match="not valid JSON"):
            EDAR.from_pretrained(tmp_path / "ckpt")
        (tmp_path / "ckpt" / CONFIG_NAME).unlink()
        with pytest.raises(CheckpointError, match="incomplete"):
            EDAR.from_pretrained(tmp_path / "ckpt")
        with pytest.raises(CheckpointError, match="No checkpoint directory"):
            EDAR.from_pretrained(tmp_path / "nowhere")

    def test_wrong_kind_is_refused(self, tmp_path):
        from edar_rl.checkpoint import load_checkpoint

        make().save_pretrained(tmp_path / "ckpt")
        with pytest.raises(CheckpointError, match="'edar' checkpoint, but a 'policy'"):
            load_checkpoint(tmp_path / "ckpt", kind="policy")
