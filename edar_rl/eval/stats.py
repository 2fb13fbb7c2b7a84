"""Paired statistics for policies evaluated on the same episodes.

Two rows of a comparison (two policies, or one policy under two settings) that were evaluated on
the *same* episodes — same task, same episode index (goal, initial state, seed), same training seed
— differ episode by episode, and the paired difference has far less noise than the difference of
two independent means. :func:`paired_bootstrap` gives that difference with a percentile bootstrap
confidence interval, per task, per difficulty group and for the unweighted mean of the groups
(the Meta-World headline number, :func:`~edar_rl.eval.metaworld.aggregate_metaworld`).

**Resampling unit.** A unit is one ``(training seed, episode index)`` of one task: both rows'
outcomes on it form one pair. The bootstrap resamples units *within each task* (stratified), with
replacement, the same draw for both rows, so every task keeps its weight in the group means (the
task set is fixed by design; what is uncertain is which episodes and seeds were drawn). Units of a
task are treated as exchangeable: the interval covers episode-to-episode and seed-to-seed noise
as sampled, it does not model the seeds as clusters (with few seeds, a seed-level effect shared by
all of a seed's episodes makes the interval optimistic; report the per-seed spread beside it).

**Randomness.** One :func:`numpy.random.default_rng` seeded with ``seed``; per task, in the order
of ``groups`` (then the ungrouped tasks, sorted), one ``integers(0, n, size=(num_resamples, n))``
draw. The same inputs and seed give the same interval on every machine.

Examples:
    >>> a = {(0, "reach-v3", i): float(i % 2) for i in range(10)}
    >>> b = {(0, "reach-v3", i): 0.0 for i in range(10)}
    >>> res = paired_bootstrap(a, b, groups={"easy": ["reach-v3"]}, num_resamples=2000)
    >>> res["groups_mean"]["diff"]
    0.5
    >>> 0.0 < res["groups_mean"]["low"] < 0.5 < res["groups_mean"]["high"] <= 1.0
    True
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["EpisodeKey", "episode_outcomes", "paired_bootstrap", "format_interval"]

#: ``(training seed, task, episode index)``: one evaluated episode of one trained policy.
EpisodeKey = tuple[int, str, int]


def episode_outcomes(records: Iterable[Mapping[str, Any]], *, train_seed: int) -> dict[EpisodeKey, float]:
    """Episode records of one evaluation run -> ``{(train_seed, task, episode_index): success}``.

    Args:
        records: records as written to ``episodes.jsonl`` by :func:`~edar_rl.eval.runner.run_episodes`
            (``task``, ``episode_index``, ``success``; a record with an ``error`` counts as a failure,
            as the evaluation's own aggregate counts it).
        train_seed: the training seed of the evaluated policy (the records' own ``seed`` is the
            episode's seed, the same for every policy).

    Returns:
        the success (``0.0`` or ``1.0``) of every episode, keyed for :func:`paired_bootstrap`.

    Raises:
        ValueError: if two records have the same ``(task, episode_index)``.
    """
    out: dict[EpisodeKey, float] = {}
    for r in records:
        key = (int(train_seed), str(r["task"]), int(r["episode_index"]))
        if key in out:
            raise ValueError(f"Two episode records for task {key[1]!r} episode {key[2]} (training seed {key[0]}): "
                             "pass the records of one evaluation run per training seed.")
        out[key] = float(bool(r["success"]))
    return out


def _interval(observed: float, boot: np.ndarray, confidence: float, n: int) -> dict[str, Any]:
    alpha = 1.0 - confidence
    low, high = np.quantile(boot, [alpha / 2, 1.0 - alpha / 2])
    return {"diff": float(observed), "low": float(low), "high": float(high), "n": int(n)}


def paired_bootstrap(
    a: Mapping[EpisodeKey, float],
    b: Mapping[EpisodeKey, float],
    *,
    groups: Mapping[str, Sequence[str]] | None = None,
    num_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Paired difference ``a - b`` of success rates with percentile bootstrap confidence intervals.

    Only the episodes both rows were evaluated on are compared (a row with fewer seeds is compared
    on the seeds it has). A task's rate is the mean over its units; a group's the mean over its
    evaluated tasks; the overall figure the mean over the evaluated groups — the same weights as
    :func:`~edar_rl.eval.metaworld.aggregate_metaworld` (per seed, then over seeds, gives the same
    number when every seed has the same episodes).

    Args:
        a: outcomes of the row being compared, ``{(train_seed, task, episode_index): success}``
            (:func:`episode_outcomes`); success in ``[0, 1]``.
        b: outcomes of the reference row, same keys.
        groups: ``{group: [task, ...]}`` (default: Meta-World's four difficulty groups). Tasks in no
            group get a per-task interval but stay out of the group means.
        num_resamples: bootstrap resamples.
        confidence: two-sided level of the interval, in ``(0, 1)``.
        seed: seed of the resampling.

    Returns:
        ``{"per_task": {task: iv}, "per_group": {group: iv | None}, "groups_mean": iv | None,
        "num_units": n, "confidence", "num_resamples", "seed"}`` with ``iv = {"diff", "low",
        "high", "n"}`` (observed difference, interval bounds, paired units), fractions in
        ``[-1, 1]``; a group with no paired task is ``None``.

    Raises:
        ValueError: on an empty overlap, a bad ``confidence`` or ``num_resamples``.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}.")
    if num_resamples < 1:
        raise ValueError(f"num_resamples must be >= 1, got {num_resamples}.")
    if groups is None:
        from edar_rl.envs.libs.metaworld_tasks import DIFFICULTY_GROUPS

        groups = DIFFICULTY_GROUPS
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError(f"The two rows share no evaluated episode ({len(a)} and {len(b)} episodes): a paired "
                         "comparison needs both evaluated on the same (training seed, task, episode index).")
    diffs: dict[str, list[float]] = {}
    for key in common:
        diffs.setdefault(key[1], []).append(float(a[key]) - float(b[key]))
    grouped = [t for names in groups.values() for t in names if t in diffs]
    order = list(dict.fromkeys(grouped)) + sorted(set(diffs) - set(grouped))
    rng = np.random.default_rng(seed)
    per_task: dict[str, dict[str, Any]] = {}
    boot_task: dict[str, np.ndarray] = {}
    for task in order:
        d = np.asarray(diffs[task], dtype=np.float64)  # (n,)
        idx = rng.integers(0, len(d), size=(num_resamples, len(d)))  # (R, n)
        boot_task[task] = d[idx].mean(axis=1)  # (R,)
        per_task[task] = _interval(d.mean(), boot_task[task], confidence, len(d))
    per_group: dict[str, dict[str, Any] | None] = {}
    boot_group: list[np.ndarray] = []
    observed_group: list[float] = []
    for g, names in groups.items():
        tasks = [t for t in dict.fromkeys(names) if t in diffs]
        if not tasks:
            per_group[g] = None
            continue
        boot = np.mean([boot_task[t] for t in tasks], axis=0)  # (R,)
        observed = float(np.mean([per_task[t]["diff"] for t in tasks]))
        per_group[g] = _interval(observed, boot, confidence, sum(per_task[t]["n"] for t in tasks))
        boot_group.append(boot)
        observed_group.append(observed)
    overall = None
    if boot_group:
        overall = _interval(float(np.mean(observed_group)), np.mean(boot_group, axis=0), confidence,
                            sum(iv["n"] for iv in per_group.values() if iv is not None))
    return {"per_task": per_task, "per_group": per_group, "groups_mean": overall, "num_units": len(common),
            "confidence": confidence, "num_resamples": num_resamples, "seed": seed}


def format_interval(iv: Mapping[str, Any] | None, *, scale: float = 100.0, digits: int = 1) -> str:
    """``"+3.3 [-1.2, +8.0]"`` (percentage points by default); ``"–"`` for ``None``."""
    if iv is None:
        return "–"
    f = f"{{:+.{digits}f}}"
    return f"{f.format(scale * iv['diff'])} [{f.format(scale * iv['low'])}, {f.format(scale * iv['high'])}]"
