"""NormalizationStats and FeatureStats: statistics against numpy, the map against a naive
per-element reference, JSON save/load round trips and the error paths."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import edar_rl.normalization as normalization
from edar_rl.normalization import FeatureStats, NormalizationStats


def _naive_normalize(x: torch.Tensor, center: list[float], spread: list[float], eps: float) -> torch.Tensor:
    """Element by element, in Python floats: ``(x - center) / spread``, spread <= eps -> 1."""
    out = torch.empty_like(x)
    for i in range(x.shape[0]):
        for d in range(x.shape[1]):
            scale = spread[d] if spread[d] > eps else 1.0
            out[i, d] = (float(x[i, d]) - center[d]) / scale
    return out


def _data(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(500, 4, generator=g) * torch.tensor([1.0, 5.0, 0.1, 2.0]) + 3
    a[:, 3] = 0.5  # a constant dimension
    return a, torch.randn(500, 6, generator=g)


class TestFeatureStats:
    def test_matches_numpy(self):
        a, _ = _data()
        f = FeatureStats.from_data(a)
        np.testing.assert_allclose(f.mean, a.numpy().mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(f.std, a.numpy().std(0), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(f.min, a.numpy().min(0))
        np.testing.assert_allclose(f.max, a.numpy().max(0))
        np.testing.assert_allclose(f.q01, np.quantile(a.numpy(), 0.01, axis=0), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(f.q99, np.quantile(a.numpy(), 0.99, axis=0), rtol=1e-4, atol=1e-5)
        assert f.count == 500 and f.dim == 4

    def test_one_dimensional_data_is_one_feature_dimension(self):
        f = FeatureStats.from_data(np.array([0.0, 2.0, 4.0]))
        assert f.dim == 1 and f.count == 3
        torch.testing.assert_close(f.mean, torch.tensor([2.0]))

    def test_quantiles_on_a_strided_subset_beyond_the_row_cap(self, monkeypatch):
        monkeypatch.setattr(normalization, "_MAX_QUANTILE_ROWS", 1000)
        x = torch.linspace(0, 1, 10_001).unsqueeze(-1)
        f = FeatureStats.from_data(x)
        assert f.count == 10_001  # mean/std/count still use every row
        torch.testing.assert_close(f.q01, torch.tensor([0.01]), atol=2e-3, rtol=0)
        torch.testing.assert_close(f.q99, torch.tensor([0.99]), atol=2e-3, rtol=0)

    def test_dict_round_trip(self):
        f = FeatureStats.from_data(_data()[0])
        back = FeatureStats.from_dict(json.loads(json.dumps(f.to_dict())))
        for name in ("mean", "std", "min", "max", "q01", "q99"):
            torch.testing.assert_close(getattr(back, name), getattr(f, name))
        assert back.count == f.count

    def test_errors(self):
        with pytest.raises(ValueError, match="Non-finite values in dimensions \\[1\\]"):
            FeatureStats.from_data(torch.tensor([[1.0, 1.0], [0.0, float("nan")]]))
        with pytest.raises(ValueError, match="non-empty \\[T, D\\] array, got shape \\(0, 3\\)"):
            FeatureStats.from_data(torch.zeros(0, 3))
        with pytest.raises(ValueError, match="got shape \\(2, 3, 4\\)"):
            FeatureStats.from_data(torch.zeros(2, 3, 4))
        d = FeatureStats.from_data(torch.randn(5, 2)).to_dict()
        del d["q99"], d["count"]
        with pytest.raises(KeyError, match="q99.*count"):
            FeatureStats.from_dict(d)


class TestNormalizationStats:
    @pytest.mark.parametrize("mode", ["mean_std", "quantile"])
    def test_matches_naive_reference(self, mode):
        a, s = _data()
        stats = NormalizationStats.from_data(action=a, state=s, mode=mode)
        for name, x in (("action", a), ("state", s)):
            f = stats.features[name]
            if mode == "mean_std":
                center, spread = f.mean.tolist(), f.std.tolist()
            else:
                center = [(hi + lo) / 2 for lo, hi in zip(f.q01.tolist(), f.q99.tolist())]
                spread = [(hi - lo) / 2 for lo, hi in zip(f.q01.tolist(), f.q99.tolist())]
            ref = _naive_normalize(x[:50], center, spread, stats.eps)
            torch.testing.assert_close(stats.normalize(name, x[:50]), ref, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(stats.unnormalize(name, ref), x[:50], atol=1e-4, rtol=1e-5)
        an = stats.normalize_action(a)
        assert (an[:, 3] == 0).all()  # the constant dimension is centred, not blown up

    def test_mean_std_gives_unit_scale_and_quantile_maps_q01_q99_to_pm1(self):
        a, _ = _data()
        an = NormalizationStats.from_data(action=a).normalize_action(a)
        torch.testing.assert_close(an[:, :3].mean(0), torch.zeros(3), atol=1e-4, rtol=0)
        torch.testing.assert_close(an[:, :3].std(0, correction=0), torch.ones(3), atol=1e-4, rtol=0)
        q = NormalizationStats.from_data(action=a, mode="quantile")
        f = q.features["action"]
        ends = q.normalize_action(torch.stack([f.q01, f.q99]))
        torch.testing.assert_close(ends[:, :3], torch.tensor([[-1.0] * 3, [1.0] * 3]))

    def test_keeps_the_input_dtype_and_batch_shape(self):
        a, _ = _data()
        stats = NormalizationStats.from_data(action=a)
        x = a[:12].double().reshape(3, 4, 4)
        y = stats.normalize_action(x)
        assert y.dtype == torch.float64 and y.shape == (3, 4, 4)
        torch.testing.assert_close(y.reshape(12, 4).float(), stats.normalize_action(a[:12]))

    def test_affine_is_the_map_and_a_copy(self):
        a, _ = _data()
        stats = NormalizationStats.from_data(action=a)
        center, scale = stats.affine("action")
        torch.testing.assert_close((a - center) / scale, stats.normalize_action(a))
        center.add_(100.0)  # mutating the copy leaves the statistics alone
        torch.testing.assert_close(stats.affine("action")[0], stats.features["action"].mean)

    @pytest.mark.parametrize("mode", ["mean_std", "quantile"])
    def test_save_load_round_trip(self, tmp_path, mode):
        a, s = _data()
        stats = NormalizationStats.from_data(action=a, state=s, sim_state=s[:, :2], mode=mode, eps=1e-3)
        path = tmp_path / "stats.json"
        path.write_text(json.dumps(stats.to_dict()))
        back = NormalizationStats.from_dict(json.loads(path.read_text()))
        assert back.mode == mode and back.eps == 1e-3
        assert sorted(back.features) == ["action", "sim_state", "state"]
        assert back.has("sim_state") and not back.has("image")
        torch.testing.assert_close(back.normalize_action(a), stats.normalize_action(a))
        torch.testing.assert_close(back.normalize_state(s), stats.normalize_state(s))
        torch.testing.assert_close(back.unnormalize_action(back.normalize_action(a)), a, atol=1e-4, rtol=1e-5)
        assert repr(back) == f"NormalizationStats(mode={mode!r}, dims={{'action': 4, 'state': 6, 'sim_state': 2}})"

    def test_with_mode_keeps_the_statistics(self):
        a, _ = _data()
        stats = NormalizationStats.from_data(action=a)
        q = stats.with_mode("quantile")
        assert q.mode == "quantile" and q.features["action"] is stats.features["action"]
        torch.testing.assert_close(
            q.normalize_action(a), NormalizationStats.from_data(action=a, mode="quantile").normalize_action(a)
        )

    def test_errors(self):
        stats = NormalizationStats.from_data(action=torch.randn(10, 3))
        with pytest.raises(KeyError, match="No normalisation statistics for 'state'.*action"):
            stats.normalize_state(torch.zeros(3))
        with pytest.raises(KeyError, match="No normalisation statistics for 'image'"):
            stats.affine("image")
        with pytest.raises(ValueError, match="has 4 dimensions but its statistics have 3"):
            stats.normalize_action(torch.zeros(2, 4))
        with pytest.raises(ValueError, match="Unknown normalisation mode 'minmax'"):
            stats.with_mode("minmax")
        with pytest.raises(KeyError, match="needs 'action' statistics.*state"):
            NormalizationStats({"state": stats.features["action"]})
        with pytest.raises(KeyError, match="no 'features' entry.*mode"):
            NormalizationStats.from_dict({"mode": "mean_std"})
