"""Dataset format: write, read, merge, and the refusals of damaged directories."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter, EdarDataset, merge_datasets
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.keys import ACTION_KEY, EPISODE_KEY, IMAGE_KEY, STATE_KEY, STEP_KEY, TASK_KEY


class TestDatasetFormat:
    def test_write_read(self, tmp_path):
        path = write_synthetic_dataset(tmp_path / "ds", episode_lengths=[5, 3, 4], num_tasks=2)
        ds = EdarDataset(path)
        assert len(ds) == 12 and ds.num_episodes == 3
        assert ds.frames[EPISODE_KEY].tolist() == [0] * 5 + [1] * 3 + [2] * 4
        assert ds.frames[STEP_KEY].tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 0, 1, 2, 3]
        assert ds.frames[TASK_KEY].tolist() == [0] * 5 + [1] * 3 + [0] * 4
        assert ds.frames[IMAGE_KEY].shape == (12, 2, 3, 16, 16) and ds.frames[IMAGE_KEY].dtype == torch.uint8
        assert ds.meta.image_size == [16, 16] and ds.meta.views == ["view0", "view1"]
        assert [e.start for e in ds.meta.episodes] == [0, 5, 8]
        stats = ds.stats.features["action"]
        torch.testing.assert_close(stats.mean, ds.frames[ACTION_KEY].mean(0))
        assert ds.episode(1)[ACTION_KEY][:, 0].tolist() == [5.0, 6.0, 7.0]
        # no temporary directory left behind
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]

    def test_atomic_and_overwrite(self, tmp_path):
        w = DatasetWriter(tmp_path / "ds")
        w.add_episode(TensorDict({ACTION_KEY: torch.zeros(3, 2), STATE_KEY: torch.zeros(3, 1)}, [3]), task_id=0, success=True)
        assert not (tmp_path / "ds").exists()  # nothing under the final name before close
        w.abort()
        assert list(tmp_path.iterdir()) == []
        write_synthetic_dataset(tmp_path / "ds", episode_lengths=[2])
        with pytest.raises(FileExistsError, match="overwrite=true"):
            write_synthetic_dataset(tmp_path / "ds", episode_lengths=[2])
        write_synthetic_dataset(tmp_path / "ds", episode_lengths=[4, 4], overwrite=True)
        assert len(EdarDataset(tmp_path / "ds")) == 8
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]

    def test_errors(self, tmp_path):
        w = DatasetWriter(tmp_path / "x")
        with pytest.raises(KeyError, match="miss"):
            w.add_episode(TensorDict({ACTION_KEY: torch.zeros(3, 2)}, [3]), task_id=0, success=True)
        w.add_episode(TensorDict({ACTION_KEY: torch.zeros(3, 2), STATE_KEY: torch.zeros(3, 1)}, [3]), task_id=1, success=True)
        with pytest.raises(ValueError, match="outside the 1 tasks"):
            w.close(tasks=["a"], instructions=["do a"])
        w.abort()
        with pytest.raises(FileNotFoundError, match="edar_rl dataset"):
            EdarDataset(tmp_path)

    def test_merge(self, tmp_path):
        a = write_synthetic_dataset(tmp_path / "a", episode_lengths=[3, 4], num_tasks=2)
        b = write_synthetic_dataset(tmp_path / "b", episode_lengths=[5], num_tasks=1)
        m = EdarDataset(merge_datasets([a, b], tmp_path / "m"))
        assert m.num_episodes == 3 and len(m) == 12
        assert m.meta.tasks == ["task-0", "task-1"]
        assert m.frames[TASK_KEY].tolist() == [0] * 3 + [1] * 4 + [0] * 5
        assert m.frames[EPISODE_KEY].tolist() == [0] * 3 + [1] * 4 + [2] * 5


class TestDamagedDatasets:
    def test_corrupted_meta_and_truncated_frames_are_refused(self, tmp_path):
        from edar_rl.data.synthetic import write_synthetic_dataset

        path = write_synthetic_dataset(tmp_path / "ds", with_images=False)
        EdarDataset(path)  # intact
        meta = path / "meta.json"
        good = meta.read_text()
        meta.write_text(good[: len(good) // 2])
        with pytest.raises(ValueError, match="meta.json is corrupted"):
            EdarDataset(path)
        meta.write_text(good)
        victim = max((p for p in (path / "frames").rglob("*.memmap")), key=lambda p: p.stat().st_size)
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
        with pytest.raises(ValueError, match="truncated or corrupted"):
            EdarDataset(path)
