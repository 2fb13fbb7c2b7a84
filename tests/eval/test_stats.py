"""Paired bootstrap statistics (edar_rl.eval.stats), against a naive reference implementation."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from edar_rl.eval.stats import episode_outcomes, format_interval, paired_bootstrap

GROUPS = {"easy": ["t_easy1", "t_easy2"], "hard": ["t_hard"], "empty": ["t_missing"]}


def _rows(seed: int = 0, seeds=(0, 1, 2), episodes: int = 7):
    rnd = random.Random(seed)
    a, b = {}, {}
    for s in seeds:
        for t, pa, pb in (("t_easy1", 0.9, 0.6), ("t_easy2", 0.5, 0.5), ("t_hard", 0.3, 0.6), ("t_free", 0.5, 0.2)):
            for i in range(episodes):
                a[(s, t, i)] = float(rnd.random() < pa)
                b[(s, t, i)] = float(rnd.random() < pb)
    return a, b


def _naive(a, b, groups, num_resamples, confidence, seed):
    """Loops and dicts: the resampling the module documents, drawn with the same generator calls."""
    common = [k for k in sorted(a) if k in b]
    units: dict[str, list] = {}
    for k in common:
        units.setdefault(k[1], []).append(k)
    grouped = []
    for names in groups.values():
        for t in names:
            if t in units and t not in grouped:
                grouped.append(t)
    order = grouped + sorted(t for t in units if t not in grouped)
    rng = np.random.default_rng(seed)
    draws = {t: rng.integers(0, len(units[t]), size=(num_resamples, len(units[t]))) for t in order}

    def task_rate(row, keys):
        return sum(row[k] for k in keys) / len(keys)

    def stats(pick):  # pick(task) -> list of unit keys; returns per-task, per-group and overall differences
        task = {t: task_rate(a, pick(t)) - task_rate(b, pick(t)) for t in order}
        group = {}
        for g, names in groups.items():
            present = [t for t in names if t in task]
            if present:
                group[g] = sum(task[t] for t in present) / len(present)
        return task, group, sum(group.values()) / len(group)

    observed = stats(lambda t: units[t])
    boots = [stats(lambda t, r=r: [units[t][j] for j in draws[t][r]]) for r in range(num_resamples)]

    def quantiles(values):
        # linear interpolation between order statistics (numpy's default quantile method)
        v = sorted(values)
        out = []
        for q in ((1 - confidence) / 2, 1 - (1 - confidence) / 2):
            pos = q * (len(v) - 1)
            lo, hi = math.floor(pos), math.ceil(pos)
            out.append(v[lo] + (v[hi] - v[lo]) * (pos - lo))
        return out

    res = {"per_task": {}, "per_group": {}}
    for t in order:
        res["per_task"][t] = (observed[0][t], *quantiles([bt[0][t] for bt in boots]))
    for g in observed[1]:
        res["per_group"][g] = (observed[1][g], *quantiles([bt[1][g] for bt in boots]))
    res["groups_mean"] = (observed[2], *quantiles([bt[2] for bt in boots]))
    return res


class TestPairedBootstrap:
    def test_matches_naive_reference(self):
        a, b = _rows()
        got = paired_bootstrap(a, b, groups=GROUPS, num_resamples=300, confidence=0.9, seed=7)
        ref = _naive(a, b, GROUPS, 300, 0.9, 7)
        for t, (diff, low, high) in ref["per_task"].items():
            iv = got["per_task"][t]
            assert (iv["diff"], iv["low"], iv["high"]) == pytest.approx((diff, low, high), abs=1e-12)
        for g, (diff, low, high) in ref["per_group"].items():
            iv = got["per_group"][g]
            assert (iv["diff"], iv["low"], iv["high"]) == pytest.approx((diff, low, high), abs=1e-12)
        iv = got["groups_mean"]
        assert (iv["diff"], iv["low"], iv["high"]) == pytest.approx(ref["groups_mean"], abs=1e-12)
        assert got["per_group"]["empty"] is None
        assert got["per_task"]["t_free"]["n"] == 21 and got["per_group"]["easy"]["n"] == 42
        assert got["num_units"] == 84

    def test_observed_difference_is_the_aggregate_difference(self):
        # The point estimate equals the difference of the two rows' mean-of-groups success rates.
        a, b = _rows(seed=3)
        got = paired_bootstrap(a, b, groups=GROUPS, num_resamples=10)

        def groups_mean(row):
            rate = {t: np.mean([v for k, v in row.items() if k[1] == t]) for t in ("t_easy1", "t_easy2", "t_hard")}
            return ((rate["t_easy1"] + rate["t_easy2"]) / 2 + rate["t_hard"]) / 2

        assert got["groups_mean"]["diff"] == pytest.approx(groups_mean(a) - groups_mean(b))

    def test_identical_rows_give_a_zero_interval(self):
        a, _ = _rows()
        iv = paired_bootstrap(a, dict(a), groups=GROUPS, num_resamples=200)["groups_mean"]
        assert (iv["diff"], iv["low"], iv["high"]) == (0.0, 0.0, 0.0)

    def test_pairing_removes_shared_episode_noise(self):
        # b fails exactly where a fails, plus on every fifth success: the unpaired spread of a is
        # large, the paired difference is a constant pattern and its interval is much narrower.
        a = {(0, "t_hard", i): float(i % 2) for i in range(200)}
        b = {k: (0.0 if k[2] % 10 == 1 else v) for k, v in a.items()}
        iv = paired_bootstrap(a, b, groups={"hard": ["t_hard"]}, num_resamples=2000)["groups_mean"]
        assert iv["diff"] == pytest.approx(0.1)
        half_width_unpaired = 1.96 * math.sqrt(0.25 / 200 + 0.2 * 0.8 / 200)
        assert iv["high"] - iv["low"] < half_width_unpaired

    def test_normal_approximation_for_one_large_task(self):
        rnd = random.Random(1)
        n = 2000
        a = {(0, "t", i): float(rnd.random() < 0.6) for i in range(n)}
        b = {(0, "t", i): float(rnd.random() < 0.4) for i in range(n)}
        iv = paired_bootstrap(a, b, groups={"g": ["t"]}, num_resamples=4000, seed=0)["groups_mean"]
        d = np.array([a[k] - b[k] for k in sorted(a)])
        half = 1.959964 * d.std(ddof=1) / math.sqrt(n)
        assert iv["low"] == pytest.approx(d.mean() - half, abs=0.006)
        assert iv["high"] == pytest.approx(d.mean() + half, abs=0.006)

    def test_only_shared_episodes_are_paired(self):
        a, b = _rows(seeds=(0, 1, 2))
        b2 = {k: v for k, v in b.items() if k[0] != 2}  # the reference has two seeds only
        got = paired_bootstrap(a, b2, groups=GROUPS, num_resamples=50)
        ref = paired_bootstrap({k: v for k, v in a.items() if k[0] != 2}, b2, groups=GROUPS, num_resamples=50)
        assert got == ref and got["num_units"] == 56

    def test_seeded(self):
        a, b = _rows()
        one = paired_bootstrap(a, b, groups=GROUPS, num_resamples=500, seed=11)
        assert one == paired_bootstrap(a, b, groups=GROUPS, num_resamples=500, seed=11)
        other = paired_bootstrap(a, b, groups=GROUPS, num_resamples=500, seed=12)
        assert other["groups_mean"]["diff"] == one["groups_mean"]["diff"]
        assert other["groups_mean"]["low"] != one["groups_mean"]["low"]

    def test_errors(self):
        a, b = _rows()
        with pytest.raises(ValueError, match="share no evaluated episode"):
            paired_bootstrap(a, {(9, "x", 0): 1.0}, groups=GROUPS)
        with pytest.raises(ValueError, match="confidence must be in"):
            paired_bootstrap(a, b, groups=GROUPS, confidence=95)
        with pytest.raises(ValueError, match="num_resamples"):
            paired_bootstrap(a, b, groups=GROUPS, num_resamples=0)

    def test_default_groups_are_metaworld(self):
        a = {(0, "reach-v3", i): 1.0 for i in range(5)} | {(0, "push-v3", i): 0.0 for i in range(5)}
        b = {k: 0.0 for k in a}
        got = paired_bootstrap(a, b, num_resamples=20)
        assert got["per_group"]["easy"]["diff"] == 1.0 and got["per_group"]["hard"]["diff"] == 0.0
        assert got["per_group"]["medium"] is None and got["groups_mean"]["diff"] == 0.5


class TestEpisodeOutcomes:
    def test_records(self):
        recs = [{"task": "reach-v3", "episode_index": 0, "seed": 1000, "success": True},
                {"task": "reach-v3", "episode_index": 1, "seed": 1001, "success": False, "error": "boom"}]
        assert episode_outcomes(recs, train_seed=2) == {(2, "reach-v3", 0): 1.0, (2, "reach-v3", 1): 0.0}

    def test_duplicate_raises(self):
        rec = {"task": "reach-v3", "episode_index": 0, "success": True}
        with pytest.raises(ValueError, match="Two episode records"):
            episode_outcomes([rec, rec], train_seed=0)


def test_format_interval():
    assert format_interval({"diff": 0.033, "low": -0.0125, "high": 0.08}) == "+3.3 [-1.2, +8.0]"
    assert format_interval(None) == "–"
