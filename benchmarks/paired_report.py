"""Paired differences between the rows of a ``compare_metaworld.py`` run (its report's paired tables).

Every row of the comparison is evaluated on the same episodes (episode ``i`` of a task: goal ``i``,
seed ``1000 + i``) for every training seed, so two rows can be compared episode by episode. For
each reference row (raw chunks, action-only latents) and every other row this reads the cells'
``eval/episodes.jsonl`` and computes :func:`edar_rl.eval.stats.paired_bootstrap`: the row's success
minus the reference's, per difficulty group and for the mean of groups, with a 95% percentile
bootstrap interval over (training seed, episode) units resampled within each task.

Used by :func:`benchmarks.compare_metaworld.run_comparison` (also under ``--report-only``). As a
script it compares cells of *different* comparison folders evaluated on the same episodes (an
option's cells against the default's), each named ``NAME=FOLDER`` where ``FOLDER`` holds
``seed<k>/`` cell folders (``.../cells/<variant>``)::

    .venv/bin/python benchmarks/paired_report.py --tasks reach-v3 push-v3 --episodes-per-task 10 \
        --cell default=runs/cmp/cells/edar per_coordinate=runs/cmp_pc/cells/edar --reference default
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["REFERENCES", "cell_outcomes", "paired_comparisons", "paired_markdown", "main"]

#: Rows every other row is compared against, in the order the report prints them.
REFERENCES: tuple[str, ...] = ("raw_chunk", "action_only")


def cell_outcomes(cell: str | Path, *, seed: int, tasks: Sequence[str], episodes_per_task: int) -> dict:
    """``{(seed, task, episode_index): success}`` of one cell, from its ``eval/episodes.jsonl``.

    Only the plan's tasks and episode indices are kept (an evaluation folder may hold more).
    Returns ``{}`` when the cell has no episode log (e.g. a cell evaluated before logs were kept).
    """
    from edar_rl.eval.runner import EPISODES_FILE, EpisodeLog
    from edar_rl.eval.stats import episode_outcomes

    records = EpisodeLog(Path(cell) / "eval" / EPISODES_FILE).load().values()
    wanted = set(tasks)
    return episode_outcomes([r for r in records if r["task"] in wanted and int(r["episode_index"]) < episodes_per_task],
                            train_seed=seed)


def paired_comparisons(
    cells: Mapping[tuple[str, int], str | Path],
    *,
    tasks: Sequence[str],
    episodes_per_task: int,
    references: Sequence[str] = REFERENCES,
    groups: Mapping[str, Sequence[str]] | None = None,
    num_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """Every row against every reference row present.

    Args:
        cells: ``{(variant, training seed): cell folder}`` of the finished cells.
        tasks: the run's tasks.
        episodes_per_task: the run's evaluation episodes per task.
        references: reference rows (those absent from ``cells`` are skipped).
        groups: ``{group: [task, ...]}`` of the group columns (default: Meta-World's difficulty groups;
            ``benchmarks/compare_libero.py`` passes the LIBERO suites).
        num_resamples / confidence / seed: passed to :func:`~edar_rl.eval.stats.paired_bootstrap`.

    Returns:
        ``{reference: {variant: paired_bootstrap result}}`` (``variant != reference``), empty when no
        cell has an episode log.
    """
    from edar_rl.eval.stats import paired_bootstrap

    rows: dict[str, dict] = {}
    for (variant, s), path in cells.items():
        rows.setdefault(variant, {}).update(cell_outcomes(path, seed=s, tasks=tasks,
                                                          episodes_per_task=episodes_per_task))
    out: dict[str, dict[str, Any]] = {}
    for ref in references:
        if not rows.get(ref):
            continue
        out[ref] = {}
        for variant, outcomes in rows.items():
            if variant == ref or not outcomes or not set(outcomes) & set(rows[ref]):
                continue
            out[ref][variant] = paired_bootstrap(outcomes, rows[ref], groups=groups, num_resamples=num_resamples,
                                                 confidence=confidence, seed=seed)
    return out


def paired_markdown(paired: Mapping[str, Mapping[str, Any]], *, labels: Mapping[str, str],
                    groups: Sequence[str], group_names: Mapping[str, str]) -> str:
    """One table per reference: rows = the other variants, columns = groups and the mean of groups.

    Args:
        paired: :func:`paired_comparisons`' result.
        labels: display name per variant.
        groups: group keys in column order.
        group_names: display name per group key.
    """
    from edar_rl.eval.stats import format_interval

    if not paired:
        return ""
    lines = ["## Paired differences", "",
             "Success of the row minus the reference row on the same episodes (percentage points), with a 95% "
             "percentile bootstrap interval over (training seed, episode) units resampled within each task "
             "(`edar_rl.eval.stats.paired_bootstrap`, 10 000 resamples, seed 0). An interval that excludes 0 is a "
             "difference on these episodes and seeds; the units of one seed are not treated as a cluster.", ""]
    for ref, per_variant in paired.items():
        if not per_variant:
            continue
        lines += [f"### Against {labels.get(ref, ref)}", "",
                  "| Method | " + " | ".join(group_names.get(g, g) for g in groups) + " | Avg. | paired units |",
                  "|---|" + "---:|" * (len(groups) + 2)]
        for variant, res in per_variant.items():
            cols = [format_interval(res["per_group"].get(g)) for g in groups]
            lines.append(f"| {labels.get(variant, variant)} | " + " | ".join(cols)
                         + f" | {format_interval(res['groups_mean'])} | {res['num_units']} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """Paired differences between named cell folders (see the module docstring); prints the tables."""
    from edar_rl.envs.libs.metaworld_tasks import DIFFICULTY_GROUPS, resolve_tasks

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cell", nargs="+", required=True, metavar="NAME=FOLDER",
                   help="a row: FOLDER holds seed<k>/eval/episodes.jsonl (a comparison's cells/<variant>)")
    p.add_argument("--reference", nargs="+", required=True, help="the NAMEs every other row is compared against")
    p.add_argument("--tasks", nargs="+", required=True, help="task names or one set name (MT10, ...)")
    p.add_argument("--episodes-per-task", type=int, required=True)
    args = p.parse_args(argv)
    cells: dict[tuple[str, int], Path] = {}
    for spec in args.cell:
        name, sep, folder = spec.partition("=")
        if not sep:
            raise SystemExit(f"--cell {spec!r}: write NAME=FOLDER (e.g. default=runs/cmp/cells/edar).")
        seeds = sorted(Path(folder).glob("seed*/eval"))
        if not seeds:
            raise SystemExit(f"--cell {spec!r}: no seed<k>/eval folder under {folder}.")
        for ev in seeds:
            cells[(name, int(ev.parent.name.removeprefix("seed")))] = ev.parent
    unknown = [r for r in args.reference if r not in {n for n, _ in cells}]
    if unknown:
        raise SystemExit(f"--reference {unknown}: not among the --cell names {sorted({n for n, _ in cells})}.")
    tasks = resolve_tasks(args.tasks[0] if len(args.tasks) == 1 and "-v3" not in args.tasks[0] else args.tasks)
    paired = paired_comparisons(cells, tasks=tasks, episodes_per_task=args.episodes_per_task,
                                references=args.reference)
    names = {n: n for n, _ in cells}
    sys.stdout.write(paired_markdown(paired, labels=names, groups=list(DIFFICULTY_GROUPS),
                                     group_names={g: g for g in DIFFICULTY_GROUPS}))
    return paired


if __name__ == "__main__":
    if __package__ in (None, ""):  # run as a script: make `benchmarks.` and `edar_rl` importable from the checkout
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
