"""When does EDAR help? Raw chunks vs action-only latents vs EDAR across budget, λ, data quality, images.

Reads finished ``compare_metaworld.py`` folders (one per condition, all on the default 10 tasks and the
same evaluation episodes) and writes one report: per condition, each row's mean-of-groups success
(mean ± std over training seeds), EDAR's paired difference against raw chunks and action-only latents
with 95% bootstrap intervals (:func:`benchmarks.paired_report.paired_comparisons`), and, for the
stage-1 conditions (λ, stage-1 steps), the environment-dependence diagnostic
(:func:`benchmarks.latent_diagnostic.run_diagnostic`, EDAR / action-only median pair distance).

The folders, under ``--root`` (``benchmarks/results/compare``), and the commands that make them
(``PY="OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/compare_metaworld.py"``,
``D=--data-dir benchmarks/results/compare/sim_state/data``)::

    sim_state                 the default comparison (stage 1 6000 steps):
                              $PY --seeds 0 1 2 --out .../sim_state (its data/ is every condition's dataset)
    sim_state_stage1_1500     the same with the earlier 1500-step stage 1, the baseline of every other axis:
                              $PY --seeds 0 1 2 $D --edar-override optim.steps=1500 --out .../sim_state_stage1_1500
    sim_state_policy<N>       stage 2 at N steps (1000, 10000) on the baseline's stage-1 checkpoints (copied into
                              cells/<variant>/seed<k>/edar first, so only stage 2 retrains):
                              $PY --seeds 0 1 2 --variants raw_chunk action_only edar --no-floor $D \\
                                  --edar-override optim.steps=1500 --policy-override policy_optim.steps=N
    sim_state_lambda<L>       $PY --seeds 0 1 2 --variants edar --no-floor $D \\
                                  --edar-override optim.steps=1500 model.effect_weight=L
                              (λ = 0 is the baseline's ``no_future`` row, λ = 0.2 its ``edar`` row)
    sim_state_stage1_10000    $PY --seeds 0 1 2 --variants edar action_only --no-floor $D --edar-override optim.steps=10000
                              (6000 is the default folder, 1500 the baseline)
    sim_state_teleop<S>       $PY --seeds 0 1 2 --variants raw_chunk action_only edar --teleop-noise S \\
                                  --edar-override optim.steps=1500 (its own data)
    images_effnet             $PY --setting images --seeds 0 1 2 --variants raw_chunk action_only edar mlp \\
                                  --edar-override optim.steps=1500

Rows a condition does not retrain come from the baseline folder (e.g. raw chunks for the λ runs: raw
chunks have no stage 1); those pairs are on the same episodes and training seeds. A folder that is
missing is reported as not run. Command::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/when_edar_helps.py --out benchmarks/results/when_edar_helps

Writes ``when_edar_helps.{json,md}``, ``budget.png``, ``stage1.png`` and ``lambda.png``; the diagnostics under
``diagnostic/`` (skipped on a rerun when present).
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make `benchmarks.` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

logger = logging.getLogger(__name__)

ROWS = ("raw_chunk", "action_only", "edar")
LABELS = {"raw_chunk": "raw chunks", "action_only": "action-only", "edar": "EDAR"}
GROUPS = ("easy", "medium", "hard", "very_hard")
#: The folder of the comparison with its earlier 1500-step stage 1 (``sim_state`` is today's default, 6000).
BASELINE = "sim_state_stage1_1500"


@dataclass
class Condition:
    """One point of one axis: where each row's cells are (``<folder>/cells/<variant>``)."""

    axis: str
    value: float | str
    label: str
    cells: dict[str, Path] = field(default_factory=dict)  # row -> cells/<variant> folder
    diagnostic: bool = False  # stage 1 differs from the default: measure its latent space


def conditions(root: Path) -> list[Condition]:
    # the baseline every axis but stage 1 varies from: the comparison as it was with the 1500-step stage 1
    default = root / BASELINE / "cells"
    base = {r: default / r for r in ROWS}
    out = [Condition("stage-2 steps", 2500, "default (2.5k)", dict(base))]
    for steps in (1000, 10000):
        f = root / f"sim_state_policy{steps}" / "cells"
        out.append(Condition("stage-2 steps", steps, f"{steps / 1000:g}k", {r: f / r for r in ROWS}))
    out.append(Condition("stage-1 steps", 1500, "1.5k (earlier default)", dict(base), diagnostic=True))
    for steps, folder, label in ((6000, "sim_state", "6k (default)"), (10000, "sim_state_stage1_10000", "10k")):
        f = root / folder / "cells"
        out.append(Condition("stage-1 steps", steps, label, {"raw_chunk": default / "raw_chunk",
                                                             "action_only": f / "action_only", "edar": f / "edar"},
                             diagnostic=True))
    for lam in (0.0, 0.05, 0.2, 1.0):
        named = [root / f"sim_state_lambda{name}" / "cells" / "edar" for name in (f"{lam:g}", f"{lam}")]  # 1 or 1.0
        edar = {0.0: default / "no_future", 0.2: default / "edar"}.get(
            lam, next((p for p in named if p.exists()), named[0]))
        out.append(Condition("λ", lam, f"λ = {lam:g}", {**base, "edar": edar}, diagnostic=True))
    out.append(Condition("demonstrations", "clean", "scripted experts (clean)", dict(base)))
    f = root / "sim_state_teleop0.5" / "cells"
    out.append(Condition("demonstrations", "teleop0.5", "teleoperation-style noise, scale 0.5",
                         {r: f / r for r in ROWS}))
    f = root / "images_effnet" / "cells"
    out.append(Condition("context", "images", "images (EfficientNet-Lite0)", {r: f / r for r in ROWS}))
    out.append(Condition("context", "sim_state", "privileged state", dict(base)))
    return out


def _seeds(folder: Path) -> dict[int, Path]:
    return {int(p.name.removeprefix("seed")): p for p in sorted(folder.glob("seed*")) if (p / "cell.json").exists()}


def _mean_std(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "n": len(values)}


def _diagnostic(cond: Condition, data_dir: Path, out: Path, seeds: list[int]) -> dict[str, Any] | None:
    from benchmarks.latent_diagnostic import run_diagnostic

    ratios, farther = [], []
    for s in seeds:
        edar_dir = cond.cells["edar"] / f"seed{s}" / "edar" / "edar"
        ao_dir = cond.cells["action_only"] / f"seed{s}" / "edar" / "edar"
        if not (edar_dir.exists() and ao_dir.exists()):
            continue
        # named by the checkpoints' run folder: conditions that share a stage 1 share its diagnostic
        run = cond.cells["edar"].parent.parent.name  # <run>/cells/<variant>
        folder = out / "diagnostic" / f"{run}_{cond.cells['edar'].name}_seed{s}"
        path = folder / "diagnostic.json"
        res = json.loads(path.read_text()) if path.exists() else run_diagnostic(
            data_dir=data_dir, edar_dir=edar_dir, action_only_dir=ao_dir, out=folder, seed=s)
        med = res["summary"]
        ratios.append(med["EDAR latent"]["median"] / med["action-only latent"]["median"])
        farther.append(res["fraction_edar_farther"])
    if not ratios:
        return None
    return {"ratio": _mean_std(ratios), "ratios": ratios, "fraction_edar_farther": _mean_std(farther)}


def evaluate_condition(cond: Condition, *, tasks: list[str], episodes_per_task: int, data_dir: Path,
                       out: Path) -> dict[str, Any]:
    """Success per row, EDAR's paired differences, the diagnostic (when asked): one report entry."""
    from benchmarks.paired_report import paired_comparisons

    seeds = {r: _seeds(f) for r, f in cond.cells.items()}
    entry: dict[str, Any] = {"axis": cond.axis, "value": cond.value, "label": cond.label,
                             "cells": {r: str(f) for r, f in cond.cells.items()}}
    if not all(seeds.values()):
        entry["missing"] = [r for r, s in seeds.items() if not s]
        return entry
    rows = {}
    for r, by_seed in seeds.items():
        recs = [json.loads((p / "cell.json").read_text()) for p in by_seed.values()]
        rows[r] = {"groups_mean": _mean_std([100 * x["groups_mean"] for x in recs]),
                   "per_group": {g: _mean_std([100 * x["per_group"][g] for x in recs if x["per_group"].get(g) is not None])
                                 for g in GROUPS},
                   "seeds": sorted(by_seed)}
    entry["rows"] = rows
    cells = {(r, s): p for r, by_seed in seeds.items() for s, p in by_seed.items()}
    paired = paired_comparisons(cells, tasks=tasks, episodes_per_task=episodes_per_task)
    entry["edar_vs"] = {ref: paired[ref]["edar"] for ref in ("raw_chunk", "action_only")
                        if ref in paired and "edar" in paired[ref]}
    if "action_only" in paired.get("raw_chunk", {}):
        entry["action_only_vs_raw"] = paired["raw_chunk"]["action_only"]
    if cond.diagnostic:
        common = sorted(set(seeds["edar"]) & set(seeds["action_only"]))
        entry["diagnostic"] = _diagnostic(cond, data_dir, out, common)
    return entry


def _fmt(ms: dict[str, Any], digits: int = 1) -> str:
    return "–" if ms["mean"] is None else f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def report_markdown(entries: list[dict[str, Any]]) -> str:
    from edar_rl.eval.stats import format_interval

    lines = ["# When does EDAR help?", "",
             "Mean-of-groups success (%, mean ± std over training seeds) of the three rows per condition, EDAR's "
             "paired difference (points, 95% bootstrap interval over (seed, episode) units within tasks) against "
             "raw chunks and action-only latents, and, where stage 1 changes, the environment-dependence "
             "diagnostic (EDAR / action-only median matched-pair distance, mean ± std over seeds; > 1: EDAR "
             "separates same-action pairs by scene). Every condition but the stage-1 axis is measured on the "
             "1.5k-step stage 1 (the comparison's default before it moved to 6k).", "",
             "| axis | condition | raw chunks | action-only | EDAR | EDAR − raw | EDAR − action-only | seeds | diagnostic |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for e in entries:
        if "missing" in e:
            lines.append(f"| {e['axis']} | {e['label']} | not run ({', '.join(e['missing'])} missing) | | | | | | |")
            continue
        r = e["rows"]
        vs = e.get("edar_vs", {})
        diag = e.get("diagnostic")
        lines.append(f"| {e['axis']} | {e['label']} | {_fmt(r['raw_chunk']['groups_mean'])} | "
                     f"{_fmt(r['action_only']['groups_mean'])} | {_fmt(r['edar']['groups_mean'])} | "
                     f"{format_interval(vs.get('raw_chunk', {}).get('groups_mean'))} | "
                     f"{format_interval(vs.get('action_only', {}).get('groups_mean'))} | "
                     f"{min(len(x['seeds']) for x in r.values())} | "
                     f"{'–' if not diag else _fmt(diag['ratio'], 2)} |")
    lines += ["", "## EDAR − raw chunks per difficulty group", "",
              "| axis | condition | " + " | ".join(GROUPS) + " |", "|---|---|" + "---:|" * len(GROUPS)]
    for e in entries:
        iv = e.get("edar_vs", {}).get("raw_chunk")
        if iv:
            lines.append(f"| {e['axis']} | {e['label']} | "
                         + " | ".join(format_interval(iv["per_group"].get(g)) for g in GROUPS) + " |")
    return "\n".join(lines) + "\n"


def _plot(entries: list[dict[str, Any]], axis: str, path: Path, *, xlabel: str, log_x: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = sorted((e for e in entries if e["axis"] == axis and "rows" in e), key=lambda e: float(e["value"]))
    if not pts:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    xs = [float(e["value"]) for e in pts]
    for k, r in enumerate(ROWS):
        m = [e["rows"][r]["groups_mean"]["mean"] for e in pts]
        s = [e["rows"][r]["groups_mean"]["std"] for e in pts]
        shift = [x * (1 + 0.03 * (k - 1)) if log_x else x + 0.01 * (k - 1) for x in xs]
        ax.errorbar(shift, m, yerr=s, marker="o", capsize=3, label=LABELS[r])
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean-of-groups success (%)")
    ax.set_title(f"Meta-World, 10 tasks, privileged state: {axis}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.compare_metaworld import DEFAULT_TASKS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default=str(Path(__file__).resolve().parent / "results" / "compare"))
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "when_edar_helps"))
    args = p.parse_args(argv)
    root, out = Path(args.root), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = root / "sim_state" / "data"
    entries = []
    done: dict[tuple, dict[str, Any]] = {}  # the baseline folder stands in several axes: bootstrap it once
    for cond in conditions(root):
        logger.info("%s: %s", cond.axis, cond.label)
        key = (tuple(sorted((r, str(f)) for r, f in cond.cells.items())), cond.diagnostic)
        if key not in done:
            done[key] = evaluate_condition(cond, tasks=list(DEFAULT_TASKS), episodes_per_task=args.episodes_per_task,
                                           data_dir=data_dir, out=out)
        entries.append({**done[key], "axis": cond.axis, "value": cond.value, "label": cond.label})
    (out / "when_edar_helps.json").write_text(json.dumps(entries, indent=2, default=str))
    (out / "when_edar_helps.md").write_text(report_markdown(entries))
    _plot(entries, "stage-2 steps", out / "budget.png", xlabel="stage-2 (policy) training steps", log_x=True)
    _plot(entries, "stage-1 steps", out / "stage1.png", xlabel="stage-1 (autoencoder) training steps; raw chunks: "
          "no stage 1", log_x=True)
    _plot(entries, "λ", out / "lambda.png", xlabel="λ (future-prediction weight; raw chunks and action-only: no λ)",
          log_x=False)
    sys.stdout.write(report_markdown(entries))
    return {"entries": entries}


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    main()
