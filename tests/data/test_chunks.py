"""ChunkDataset against a naive reference implementation of chunk windowing."""

from __future__ import annotations

import pytest
import torch

from edar_rl.data.chunks import ChunkDataset
from edar_rl.data.format import EdarDataset
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    FUTURE_IMAGE_KEY,
    FUTURE_VISUAL_TOKENS_KEY,
    IMAGE_KEY,
    INDEX_KEY,
    INSTRUCTION_INDEX_KEY,
    SIM_STATE_KEY,
    SIM_STATE_NORM_KEY,
    STATE_KEY,
    STATE_NORM_KEY,
    STEP_KEY,
    TASK_KEY,
    VISUAL_TOKENS_KEY,
)

LENGTHS = (20, 7, 33, 3, 16, 1)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("chunks") / "ds", episode_lengths=LENGTHS)


def naive_chunk(actions: torch.Tensor, episode_of_row: torch.Tensor, t: int, H: int):
    """Reference: a_t..a_{t+H-1} inside t's episode, padded by repeating its last action; future row clamped."""
    ep = episode_of_row[t]
    last = int((episode_of_row == ep).nonzero().max())
    rows = [min(t + k, last) for k in range(H)]
    pad = [t + k > last for k in range(H)]
    return actions[rows], torch.tensor(pad), min(t + H, last)


class TestChunkDataset:
    @pytest.mark.parametrize("H", [1, 4, 16, 40])
    def test_matches_naive_reference(self, dataset_dir, H):
        ds = ChunkDataset(dataset_dir, chunk_size=H, normalize=False)
        frames = EdarDataset(dataset_dir).frames
        actions, episodes = frames[ACTION_KEY].clone(), frames[EPISODE_KEY].clone()
        images = frames[IMAGE_KEY]
        batch = ds.sample(512, generator=torch.Generator().manual_seed(H))
        for i in range(512):
            t = int(batch[INDEX_KEY][i])
            chunk, pad, fut = naive_chunk(actions, episodes, t, H)
            torch.testing.assert_close(batch[ACTION_CHUNK_KEY][i], chunk)
            assert torch.equal(batch[ACTION_IS_PAD_KEY][i], pad)
            assert torch.equal(batch[IMAGE_KEY][i], images[t])
            assert torch.equal(batch[FUTURE_IMAGE_KEY][i], images[fut])
            assert int(batch[EPISODE_KEY][i]) == int(episodes[t])
            assert int(batch[STEP_KEY][i]) == int(frames[STEP_KEY][t])
            torch.testing.assert_close(batch[STATE_KEY][i], frames[STATE_KEY][t])

    @pytest.mark.parametrize("H", [1, 4, 40])
    @pytest.mark.parametrize("episodes", [None, [2, 3, 5]])
    def test_chunks_at_gives_what_sample_gives(self, dataset_dir, H, episodes):
        ds = ChunkDataset(dataset_dir, chunk_size=H, episodes=episodes)
        batch = ds.sample(256, generator=torch.Generator().manual_seed(H))
        local = torch.searchsorted(ds._rows, batch[INDEX_KEY])  # the sampler's rows are sorted dataset rows
        again = ds.chunks_at(local)
        assert set(again.keys(True, True)) == set(batch.keys(True, True))
        for key in batch.keys(True, True):
            assert torch.equal(again[key], batch[key]), key
        with pytest.raises(IndexError, match="chunk starts must be in"):
            ds.chunks_at(torch.tensor([len(ds)]))

    @pytest.mark.parametrize("episodes", [None, [2, 3, 5]])
    def test_starts_at_step_are_that_step_of_each_episode(self, dataset_dir, episodes):
        ds = ChunkDataset(dataset_dir, chunk_size=4, episodes=episodes)
        first = ds.chunks_at(ds.starts_at_step(0))
        assert first[STEP_KEY].tolist() == [0] * len(ds.episodes)
        assert first[EPISODE_KEY].tolist() == list(ds.episodes)  # one per episode, in order
        third = ds.chunks_at(ds.starts_at_step(3))  # the episodes of 3 frames and of 1 do not reach step 3
        assert third[EPISODE_KEY].tolist() == [e for e in ds.episodes if LENGTHS[e] > 3]
        assert third[STEP_KEY].tolist() == [3] * third.shape[0]
        assert ds.starts_at_step(10**6).numel() == 0  # no episode that long
        with pytest.raises(ValueError, match="step must be >= 0"):
            ds.starts_at_step(-1)

    def test_every_frame_starts_a_chunk_and_no_cross_episode(self, dataset_dir):
        H = 8
        ds = ChunkDataset(dataset_dir, chunk_size=H, normalize=False, context="sim_state")
        seen = set()
        g = torch.Generator().manual_seed(0)
        for _ in range(20):
            b = ds.sample(256, generator=g)
            seen.update(b[INDEX_KEY].tolist())
            # the chunk's actions encode their rows: every valid row belongs to the start's episode
            rows = b[ACTION_CHUNK_KEY][..., 0].long()
            ep_of = EdarDataset(dataset_dir).frames[EPISODE_KEY]
            assert (ep_of[rows] == b[EPISODE_KEY].unsqueeze(-1)).all()
            fut_rows = b[FUTURE_VISUAL_TOKENS_KEY][:, 0, 0].long()
            assert (ep_of[fut_rows] == b[EPISODE_KEY]).all()
            # padding starts exactly where the episode ends
            assert (b[ACTION_IS_PAD_KEY][:, 0] == False).all()  # noqa: E712
        assert seen == set(range(sum(LENGTHS)))

    def test_seeded(self, dataset_dir):
        a = ChunkDataset(dataset_dir, chunk_size=4, seed=3)
        b = ChunkDataset(dataset_dir, chunk_size=4, seed=3)
        for _ in range(3):
            assert (a.sample(32) == b.sample(32)).all()
        g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
        assert (a.sample(16, g1) == b.sample(16, g2)).all()
        assert not torch.equal(a.sample(64)[INDEX_KEY], a.sample(64)[INDEX_KEY])

    def test_normalised_outputs(self, dataset_dir):
        raw = ChunkDataset(dataset_dir, chunk_size=4, normalize=False, context="sim_state")
        norm = ChunkDataset(dataset_dir, chunk_size=4, normalize=True, context="sim_state")
        br = raw.sample(64, torch.Generator().manual_seed(1))
        bn = norm.sample(64, torch.Generator().manual_seed(1))
        stats = norm.normalizer
        torch.testing.assert_close(stats.unnormalize_action(bn[ACTION_CHUNK_KEY]), br[ACTION_CHUNK_KEY])
        # the normalised states have keys of their own: STATE_KEY / SIM_STATE_KEY stay raw
        torch.testing.assert_close(bn[STATE_KEY], br[STATE_KEY])
        torch.testing.assert_close(bn[SIM_STATE_KEY], br[SIM_STATE_KEY])
        torch.testing.assert_close(stats.unnormalize_state(bn[STATE_NORM_KEY]), br[STATE_KEY])
        torch.testing.assert_close(stats.unnormalize("sim_state", bn[SIM_STATE_NORM_KEY]), br[SIM_STATE_KEY])
        assert not torch.allclose(bn[STATE_NORM_KEY], br[STATE_KEY])
        # the "sim_state" context token is the normalised state
        torch.testing.assert_close(bn[VISUAL_TOKENS_KEY].squeeze(1), bn[SIM_STATE_NORM_KEY])
        assert STATE_NORM_KEY not in br.keys(True) and SIM_STATE_NORM_KEY not in br.keys(True)

    def test_tokens_context(self, dataset_dir):
        T = sum(LENGTHS)
        tokens = torch.arange(T, dtype=torch.float32).view(T, 1, 1).expand(T, 3, 5).contiguous()
        ds = ChunkDataset(dataset_dir, chunk_size=5, context="tokens", token_cache=tokens, normalize=False)
        b = ds.sample(128)
        assert b[VISUAL_TOKENS_KEY].shape == (128, 3, 5)
        assert torch.equal(b[VISUAL_TOKENS_KEY][:, 0, 0].long(), b[INDEX_KEY])
        # the future token is the last valid action's row, one step later unless clamped
        last_valid = b[ACTION_CHUNK_KEY][..., 0].max(-1).values.long()
        fut = b[FUTURE_VISUAL_TOKENS_KEY][:, 0, 0].long()
        assert ((fut == last_valid + 1) | (b[ACTION_IS_PAD_KEY].any(-1) | (fut == last_valid))).all()
        assert ds.context_shape == (3, 5)

    def test_views_resize_and_episode_subset(self, dataset_dir):
        ds = ChunkDataset(dataset_dir, chunk_size=2, views=["view1"], image_size=8, episodes=[2, 4])
        b = ds.sample(64)
        assert b[IMAGE_KEY].shape == (64, 1, 3, 8, 8)
        assert (b[IMAGE_KEY][:, 0, 2] == 1).all()  # channel 2 carries the view index
        assert set(b[EPISODE_KEY].tolist()) <= {2, 4}
        assert len(ds) == LENGTHS[2] + LENGTHS[4]
        assert ds.instructions[int(b[TASK_KEY][0])].startswith("synthetic task")

    def test_every_paraphrase_is_a_training_instruction(self, tmp_path):
        from tensordict import TensorDict

        from edar_rl.data.format import DatasetWriter
        from edar_rl.data.training_batches import TargetBuilder
        from edar_rl.policies.instruction import make_instruction_encoder

        # CALVIN-like: several sentences per task, kept per episode (None: the task's instruction)
        sentences = [None, "open it", "close the drawer", "open it", "pull the handle"]
        tasks = [0, 0, 1, 0, 0]
        writer = DatasetWriter(tmp_path / "ds")
        for n, (task, sentence) in enumerate(zip(tasks, sentences)):
            frames = TensorDict({ACTION_KEY: torch.full((6, 2), float(n)), STATE_KEY: torch.zeros(6, 3)}, [6])
            writer.add_episode(frames, task_id=task, success=True, instruction=sentence)
        writer.close(tasks=["open_drawer", "close_drawer"], instructions=["open the drawer", "close the drawer"])
        ds = ChunkDataset(tmp_path / "ds", chunk_size=2, context="none", normalize=False)
        assert ds.instructions == ["open the drawer", "close the drawer", "open it", "pull the handle"]
        expected = {0: 0, 1: 2, 2: 1, 3: 2, 4: 3}  # episode -> its sentence's index
        batch = ds.sample(200, generator=torch.Generator().manual_seed(0))
        episodes = batch[ACTION_CHUNK_KEY][:, 0, 0].long()  # the action value names the episode
        assert batch[INSTRUCTION_INDEX_KEY].tolist() == [expected[int(e)] for e in episodes]
        assert set(batch[INSTRUCTION_INDEX_KEY].tolist()) == {0, 1, 2, 3}
        # the policy's target batch embeds each sample's own sentence, not its task's first one
        encoder = make_instruction_encoder("hashed", dim=16)
        out = TargetBuilder("raw_chunk", None, encoder.encode(ds.instructions).float())(batch)
        own = encoder.encode([ds.instructions[expected[int(e)]] for e in episodes]).float()
        torch.testing.assert_close(out[("edar", "instruction_embedding")], own)

    def test_errors(self, dataset_dir, tmp_path):
        with pytest.raises(ValueError, match="needs token_cache"):
            ChunkDataset(dataset_dir, context="tokens")
        with pytest.raises(ValueError, match="aligned with the dataset"):
            ChunkDataset(dataset_dir, context="tokens", token_cache=torch.zeros(3, 2, 2))
        with pytest.raises(KeyError, match="not in the dataset"):
            ChunkDataset(dataset_dir, views=["nope"])
        with pytest.raises(ValueError, match="Unknown context"):
            ChunkDataset(dataset_dir, context="pixels")
        no_img = write_synthetic_dataset(tmp_path / "noimg", with_images=False, sim_state_dim=0)
        with pytest.raises(KeyError, match="has no"):
            ChunkDataset(no_img, context="images")
        with pytest.raises(KeyError, match="has no"):
            ChunkDataset(no_img, context="sim_state")
        b = ChunkDataset(no_img, context="none", chunk_size=3).sample(4)
        assert b[ACTION_CHUNK_KEY].shape == (4, 3, 4)
