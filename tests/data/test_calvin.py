"""CALVIN reader on a tiny split written here in CALVIN's exact layout."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from edar_rl.data.calvin import CalvinReader, convert_calvin, load_calvin_language_annotations
from edar_rl.data.chunks import ChunkDataset
from edar_rl.data.format import EdarDataset
from edar_rl.keys import ACTION_KEY, FUTURE_IMAGE_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, TASK_KEY

FIRST, LAST = 358482, 358521  # CALVIN frame ids are global, not 0-based
WINDOWS = [(358484, 358493), (358500, 358515), (358505, 358521)]
TASKS = ["open_drawer", "push_red_block_left", "open_drawer"]
SENTENCES = ["pull the handle to open the drawer", "push the red block to the left", "open the cabinet drawer"]


def write_calvin(root):
    root.mkdir(parents=True)
    for i in range(FIRST, LAST + 1):
        k = i - FIRST
        np.savez(
            root / f"episode_{i:07d}.npz",
            rgb_static=np.full((200, 200, 3), 2 * k, dtype=np.uint8),
            rgb_gripper=np.full((84, 84, 3), 200 - 2 * k, dtype=np.uint8),
            rgb_tactile=np.zeros((160, 120, 6), dtype=np.uint8),
            depth_static=np.zeros((200, 200), dtype=np.float32),
            robot_obs=np.full(15, k, dtype=np.float64),
            scene_obs=np.full(24, -k, dtype=np.float64),
            actions=np.full(7, 1000 + k, dtype=np.float64),
            rel_actions=np.concatenate([np.full(6, k / 100), [1.0 if k % 2 else -1.0]]),
        )
    np.save(root / "ep_start_end_ids.npy", np.array([[FIRST, 358499], [358500, LAST]]))
    ann = {
        "info": {"episodes": [], "indx": [tuple(np.int64(x) for x in w) for w in WINDOWS]},
        "language": {"ann": SENTENCES, "task": TASKS, "emb": np.zeros((3, 1, 384), dtype=np.float32)},
    }
    (root / "lang_annotations").mkdir()
    np.save(root / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)


class TestCalvinReader:
    def test_language_segments(self, tmp_path):
        write_calvin(tmp_path / "training")
        out = convert_calvin(tmp_path / "training", tmp_path / "ds", image_size=32)
        ds = EdarDataset(out)
        m = ds.meta
        assert [e.length for e in m.episodes] == [e - s + 1 for s, e in WINDOWS]
        assert m.tasks == ["open_drawer", "push_red_block_left"]
        assert m.instructions == SENTENCES[:2]
        assert [m.instruction_of_episode(i) for i in range(3)] == SENTENCES
        assert ds.frames[TASK_KEY][: 10].tolist() == [0] * 10
        assert m.views == ["static", "gripper"] and m.image_size == [32, 32]
        k = torch.arange(WINDOWS[0][0] - FIRST, WINDOWS[0][1] - FIRST + 1)
        ep0 = ds.episode(0)
        assert torch.equal(ep0[IMAGE_KEY][:, 0, 0, 0, 0], (2 * k).to(torch.uint8))
        assert torch.equal(ep0[IMAGE_KEY][:, 1, 0, 5, 5], (200 - 2 * k).to(torch.uint8))
        torch.testing.assert_close(ep0[ACTION_KEY][:, 0], k / 100.0)
        assert ep0[STATE_KEY].shape == (10, 15) and ep0[SIM_STATE_KEY].shape == (10, 39)
        torch.testing.assert_close(ep0[SIM_STATE_KEY][:, -1], -k.float())
        b = ChunkDataset(out, chunk_size=8).sample(16)
        assert b[FUTURE_IMAGE_KEY].shape == (16, 2, 3, 32, 32)

    def test_play_episodes_and_absolute_actions(self, tmp_path):
        write_calvin(tmp_path / "training")
        out = convert_calvin(tmp_path / "training", tmp_path / "ds", segments="episodes", action="actions", image_size=16)
        ds = EdarDataset(out)
        assert [e.length for e in ds.meta.episodes] == [18, 22] and ds.meta.tasks == ["play"]
        assert ds.frames[ACTION_KEY][0, 0].item() == 1000.0

    def test_annotation_loader_refuses_code(self, tmp_path):
        write_calvin(tmp_path / "training")
        ann = load_calvin_language_annotations(tmp_path / "training" / "lang_annotations" / "auto_lang_ann.npy")
        assert ann["language"]["task"] == TASKS and [tuple(map(int, w)) for w in ann["info"]["indx"]] == WINDOWS
        # an object array whose pickle calls os.system must be refused, not executed
        class Evil:
            def __reduce__(self):
                import os

                return (os.system, ("echo pwned",))

        arr = np.empty((), dtype=object)
        arr[()] = {"info": Evil()}
        bad = tmp_path / "bad.npy"
        np.save(bad, arr, allow_pickle=True)
        with pytest.raises(ValueError, match="Refusing to load global") as refused:  # a damaged file, in one line
            load_calvin_language_annotations(bad)
        assert isinstance(refused.value.__cause__, pickle.UnpicklingError)

    def test_errors(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="not a CALVIN split"):
            CalvinReader(tmp_path)
        write_calvin(tmp_path / "training")
        (tmp_path / "training" / f"episode_{358490:07d}.npz").unlink()
        with pytest.raises(FileNotFoundError, match="incomplete"):
            convert_calvin(tmp_path / "training", tmp_path / "ds")
        assert not (tmp_path / "ds").exists()
