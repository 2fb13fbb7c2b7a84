"""MLPChunkPolicy / MLPChunkActor, the MLP peer's BCLoss against a naive masked MSE, and train_mlp."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import BCLoss

from edar_rl import keys as K
from edar_rl.policies.mlp import MLPChunkActor, MLPChunkPolicy

H, A = 6, 4


def _batch(n: int = 5, state_key=K.STATE_NORM_KEY) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    pad = torch.zeros(n, H, dtype=torch.bool)
    pad[1, 4:] = True
    pad[3, 1:] = True
    return TensorDict({K.VISUAL_TOKENS_KEY: torch.randn(n, 3, 5, generator=g), state_key: torch.randn(n, 4, generator=g),
                       K.INSTRUCTION_EMBEDDING_KEY: torch.randn(n, 8, generator=g),
                       K.ACTION_CHUNK_KEY: torch.randn(n, H, A, generator=g), K.ACTION_IS_PAD_KEY: pad}, [n])


def _loss(policy, state_key=K.STATE_NORM_KEY) -> BCLoss:
    loss = BCLoss(MLPChunkActor(policy, state_key=state_key), loss_function="mse")
    loss.set_keys(action=K.ACTION_CHUNK_KEY, pad_mask=K.ACTION_IS_PAD_KEY)
    return loss


class TestMLPChunkPolicy:
    def test_shapes_and_batch_dims(self):
        p = MLPChunkPolicy(4, (3, 5), 8, H, A, hidden_dim=16, depth=2)
        assert p(torch.randn(2, 3, 5), torch.randn(2, 4), torch.randn(2, 8)).shape == (2, H, A)
        assert p(torch.randn(2, 7, 3, 5), torch.randn(2, 7, 4), torch.randn(2, 7, 8)).shape == (2, 7, H, A)

    def test_save_load(self, tmp_path):
        p = MLPChunkPolicy(4, (3, 5), 8, H, A, hidden_dim=16, depth=0)
        p.save_pretrained(tmp_path / "p", metadata={"n_exec": 3})
        q = MLPChunkPolicy.from_pretrained(tmp_path / "p")
        assert q.config == p.config and q.metadata["n_exec"] == 3
        x = (torch.randn(2, 3, 5), torch.randn(2, 4), torch.randn(2, 8))
        torch.testing.assert_close(q(*x), p(*x))


class TestBCLossOnChunks:
    def test_masked_mse_matches_naive_reference(self):
        torch.manual_seed(0)
        policy = MLPChunkPolicy(4, (3, 5), 8, H, A, hidden_dim=16, depth=1)
        batch = _batch()
        out = _loss(policy)(batch)
        pred = policy(batch[K.VISUAL_TOKENS_KEY], batch[K.STATE_NORM_KEY], batch[K.INSTRUCTION_EMBEDDING_KEY])
        err, total, count = (pred - batch[K.ACTION_CHUNK_KEY]).pow(2), 0.0, 0
        for i in range(len(batch)):  # mean over the valid (step, action) elements only
            for t in range(H):
                if not batch[K.ACTION_IS_PAD_KEY][i, t]:
                    total, count = total + err[i, t].sum(), count + A
        torch.testing.assert_close(out["loss_bc"], total / count)

    def test_padded_targets_do_not_matter(self):
        torch.manual_seed(0)
        policy = MLPChunkPolicy(4, (3, 5), 8, H, A, hidden_dim=16, depth=1)
        batch = _batch()
        other = batch.clone()
        other[K.ACTION_CHUNK_KEY][batch[K.ACTION_IS_PAD_KEY]] = 1e6
        torch.testing.assert_close(_loss(policy)(other)["loss_bc"], _loss(policy)(batch)["loss_bc"])

    def test_nested_state_key(self):
        policy = MLPChunkPolicy(4, (3, 5), 8, H, A, hidden_dim=16, depth=1)
        key = ("obs", "deep", "state")
        assert torch.isfinite(_loss(policy, state_key=key)(_batch(state_key=key))["loss_bc"])
        with pytest.raises(KeyError, match="state_normalized"):
            _loss(policy)(_batch(state_key=key))


def test_train_mlp_fits_and_saves_an_mlp_agent(tmp_path):
    from edar_rl.agent import MLPAgent
    from edar_rl.context import ContextSpec
    from edar_rl.data.synthetic import write_synthetic_dataset
    from edar_rl.data.training_batches import make_chunk_dataset
    from edar_rl.trainer import read_scalars, seed_everything, train_mlp

    data = write_synthetic_dataset(tmp_path / "data", with_images=False)
    seed_everything(0)
    spec = ContextSpec(kind="sim_state")
    ds = make_chunk_dataset(data, spec, chunk_size=H)
    summary = train_mlp(ds, context=spec, out_dir=tmp_path / "mlp", hidden_dim=32, depth=2, steps=60,
                        batch_size=32, log_every=10, progress=False)
    losses = [v for _, v in read_scalars(tmp_path / "mlp")["train/loss_bc"]]
    assert len(losses) == 6 and losses[-1] < losses[0]
    agent = MLPAgent.from_pretrained(summary["agent_dir"])
    assert isinstance(agent.policy, MLPChunkPolicy) and agent.chunk_size == H and agent.edar is None
