"""Dataset format, normalisation statistics round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from edar_rl.data.format import DatasetWriter, EdarDataset, merge_datasets
from edar_rl.normalization import FeatureStats, NormalizationStats
from edar_rl.data.synthetic import write_synthetic_dataset
from edar_rl.keys import ACTION_KEY, EPISODE_KEY, IMAGE_KEY, STATE_KEY, STEP_KEY, TASK_KEY


class TestNormalizationStats:
    def test_matches_numpy_and_round_trips(self):
        g = torch.Generator().manual_seed(0)
        a = torch.randn(500, 4, generator=g) * torch.tensor([1.0, 5.0, 0.1, 2.0]) + 3
        a[:, 3] = 0.5  # a constant dimension
        s = torch.randn(500, 6, generator=g)
        stats = NormalizationStats.from_data(action=a, state=s)
        f = stats.features["action"]
        np.testing.assert_allclose(f.mean, a.numpy().mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(f.std, a.numpy().std(0), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(f.q01, np.quantile(a.numpy(), 0.01, axis=0), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(f.q99, np.quantile(a.numpy(), 0.99, axis=0), rtol=1e-4, atol=1e-5)
        an = stats.normalize_action(a)
        torch.testing.assert_close(an[:, :3].mean(0), torch.zeros(3), atol=1e-4, rtol=0)
        torch.testing.assert_close(an[:, :3].std(0, correction=0), torch.ones(3), atol=1e-4, rtol=0)
        assert torch.isfinite(an).all() and (an[:, 3] == 0).all()  # std≈0 guarded: centred, not scaled
        # JSON round trip keeps the map exactly
        back = NormalizationStats.from_dict(json.loads(json.dumps(stats.to_dict())))
        torch.testing.assert_close(back.normalize_action(a), an)
        torch.testing.assert_close(back.unnormalize_action(an), a, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(back.unnormalize_state(back.normalize_state(s)), s, atol=1e-5, rtol=1e-5)

    def test_quantile_mode(self):
        a = torch.linspace(-10, 30, 1001).unsqueeze(-1)
        stats = NormalizationStats.from_data(action=a, mode="quantile")
        f = stats.features["action"]
        an = stats.normalize_action(torch.stack([f.q01, f.q99]))
        torch.testing.assert_close(an.flatten(), torch.tensor([-1.0, 1.0]))
        torch.testing.assert_close(stats.unnormalize_action(stats.normalize_action(a)), a, atol=1e-4, rtol=0)
        assert NormalizationStats.from_dict(stats.to_dict()).mode == "quantile"

    def test_errors(self):
        stats = NormalizationStats.from_data(action=torch.randn(10, 3))
        with pytest.raises(KeyError, match="No normalisation statistics for 'state'"):
            stats.normalize_state(torch.zeros(3))
        with pytest.raises(ValueError, match="has 4 dimensions"):
            stats.normalize_action(torch.zeros(2, 4))
        with pytest.raises(ValueError, match="Non-finite"):
            FeatureStats.from_data(torch.tensor([[1.0], [float("nan")]]))
        with pytest.raises(ValueError, match="Unknown normalisation mode"):
            stats.with_mode("minmax")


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
        with pytest.raises(FileExistsError, match="overwrite=True"):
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
