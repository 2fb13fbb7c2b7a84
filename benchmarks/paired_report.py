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

Rows are paired on the (training seed, task, episode) units they share; ``--seeds 0 1`` keeps only those
training seeds (e.g. two 3-seed rows compared on the seeds a 2-seed option was run on).

A row can also come from a committed report: ``NAME=results.json:VARIANT`` reads the episode outcomes the
comparison's ``results.json`` keeps per cell (:func:`episode_table`), so a seed or option run later on
another machine pairs with a run whose cell folders are gone. A NAME given twice merges its seeds::

    .venv/bin/python benchmarks/paired_report.py --tasks ... --episodes-per-task 2 --reference raw \
        --cell raw=benchmarks/results/compare_libero/<run>/results.json:raw_chunk raw=runs/seed2/cells/raw_chunk \
        edar=benchmarks/results/compare_libero/<run>/results.json:edar edar=runs/seed2/cells/edar
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["REFERENCES", "suite_groups", "cell_outcomes", "episode_table", "paired_comparisons", "paired_markdown", "paired_rows",
           "results_outcomes", "main"]

#: Rows every other row is compared against, in the order the report prints them.
REFERENCES: tuple[str, ...] = ("raw_chunk", "action_only")


def suite_groups(tasks: Sequence[str]) -> dict[str, list[str]]:
    """LIBERO's ``suite/index`` tasks grouped by suite, in first-seen order: the groups of a LIBERO comparison.

    Examples:
        >>> suite_groups(["libero_object/0", "libero_10/1", "libero_object/3"])
        {'libero_object': ['libero_object/0', 'libero_object/3'], 'libero_10': ['libero_10/1']}
    """
    return {suite: [t for t in tasks if t.split("/")[0] == suite] for suite in dict.fromkeys(t.split("/")[0] for t in tasks)}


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


def episode_table(cell: str | Path, *, tasks: Sequence[str], episodes_per_task: int) -> list[list]:
    """``[[task, episode_index, success], ...]`` of one cell's evaluation log, sorted: the plan's tasks and
    episodes only, success 0 or 1 (an episode that ended in an error counts as a failure, as in
    :func:`edar_rl.eval.stats.episode_outcomes`).

    The comparisons keep this per cell in ``results.json`` (``cells[i]["episodes"]``): the cell folders stay
    local, and without the per-episode outcomes a later seed could not be paired with a committed run.
    Returns ``[]`` when the cell has no episode log.
    """
    outcomes = cell_outcomes(cell, seed=0, tasks=tasks, episodes_per_task=episodes_per_task)
    return [[task, index, int(ok)] for (_, task, index), ok in sorted(outcomes.items())]


def results_outcomes(results: str | Path, variant: str, *, tasks: Sequence[str], episodes_per_task: int
                     ) -> dict[int, dict]:
    """``{training seed: {(seed, task, episode_index): success}}`` of one row of a comparison's ``results.json``.

    Raises:
        SystemExit: the file lacks the row, or its cells were written without per-episode outcomes.
    """
    import json

    cells = [c for c in json.loads(Path(results).read_text()).get("cells", []) if c.get("variant") == variant]
    if not cells:
        raise SystemExit(f"{results}: no cell of row {variant!r} in it.")
    if any("episodes" not in c for c in cells):
        raise SystemExit(f"{results}: its {variant!r} cells hold no per-episode outcomes (written before "
                         "results.json kept them); pass the comparison's cells/<variant> folder instead.")
    wanted = set(tasks)
    return {int(c["seed"]): {(int(c["seed"]), t, int(i)): float(ok) for t, i, ok in c["episodes"]
                             if t in wanted and int(i) < episodes_per_task} for c in cells}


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
    rows: dict[str, dict] = {}
    for (variant, s), path in cells.items():
        rows.setdefault(variant, {}).update(cell_outcomes(path, seed=s, tasks=tasks,
                                                          episodes_per_task=episodes_per_task))
    return paired_rows(rows, references=references, groups=groups, num_resamples=num_resamples,
                       confidence=confidence, seed=seed)


def paired_rows(
    rows: Mapping[str, Mapping[tuple[int, str, int], float]],
    *,
    references: Sequence[str] = REFERENCES,
    groups: Mapping[str, Sequence[str]] | None = None,
    num_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """:func:`paired_comparisons` on outcomes already read: ``{row: {(training seed, task, episode): success}}``."""
    from edar_rl.eval.stats import paired_bootstrap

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
    p.add_argument("--cell", nargs="+", required=True, metavar="NAME=SOURCE",
                   help="a row: SOURCE is a folder of seed<k>/eval/episodes.jsonl (a comparison's cells/<variant>) "
                        "or RESULTS.json:VARIANT (a comparison's report); a NAME given twice merges its seeds")
    p.add_argument("--reference", nargs="+", required=True, help="the NAMEs every other row is compared against")
    p.add_argument("--tasks", nargs="+", required=True,
                   help="Meta-World task names or one set name (MT10, ...), or LIBERO tasks as suite/index")
    p.add_argument("--episodes-per-task", type=int, required=True)
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="only these training seeds (default: every seed each SOURCE has)")
    args = p.parse_args(argv)
    if all("/" in t for t in args.tasks):  # LIBERO's "suite/index" tasks, grouped by suite as compare_libero does
        tasks = list(dict.fromkeys(args.tasks))
        groups = suite_groups(tasks)
    else:
        tasks = resolve_tasks(args.tasks[0] if len(args.tasks) == 1 and "-v3" not in args.tasks[0] else args.tasks)
        groups = DIFFICULTY_GROUPS
    rows: dict[str, dict] = {}
    source_of: dict[tuple[str, int], str] = {}
    for spec in args.cell:
        name, sep, source = spec.partition("=")
        if not sep:
            raise SystemExit(f"--cell {spec!r}: write NAME=FOLDER or NAME=results.json:VARIANT "
                             "(e.g. default=runs/cmp/cells/edar).")
        per_seed = _source_outcomes(spec, source, tasks=tasks, episodes_per_task=args.episodes_per_task)
        if args.seeds is not None:
            per_seed = {s: o for s, o in per_seed.items() if s in args.seeds}
        for s, outcomes in sorted(per_seed.items()):
            if (name, s) in source_of:
                raise SystemExit(f"--cell {name}: seed {s} comes from both {source_of[name, s]} and {source}; "
                                 "give each seed of a row once.")
            source_of[name, s] = source
            rows.setdefault(name, {}).update(outcomes)
    for name in dict.fromkeys(n for n, _ in source_of) if args.seeds is not None else ():
        missing = sorted(set(args.seeds) - {s for n, s in source_of if n == name})
        if missing:
            raise SystemExit(f"--cell {name}: no seed {missing[0]} among its sources "
                             f"({', '.join(dict.fromkeys(v for (n, _), v in source_of.items() if n == name))}); "
                             f"drop {missing} from --seeds or evaluate that seed first.")
    unknown = [r for r in args.reference if r not in rows]
    if unknown:
        raise SystemExit(f"--reference {unknown}: not among the --cell names {sorted(rows)}.")
    paired = paired_rows(rows, references=args.reference, groups=groups)
    names = {n: n for n in rows}
    sys.stdout.write(paired_markdown(paired, labels=names, groups=list(groups), group_names={g: g for g in groups}))
    return paired


def _source_outcomes(spec: str, source: str, *, tasks: Sequence[str], episodes_per_task: int) -> dict[int, dict]:
    """``{training seed: outcomes}`` of one ``--cell`` source: a folder of ``seed<k>/`` cells or ``results.json:VARIANT``."""
    path, colon, variant = source.rpartition(":")
    if colon and path.endswith(".json"):
        if not Path(path).is_file():
            raise SystemExit(f"--cell {spec!r}: {path} does not exist.")
        return results_outcomes(path, variant, tasks=tasks, episodes_per_task=episodes_per_task)
    evals = sorted(Path(source).glob("seed*/eval"))
    if not evals:
        raise SystemExit(f"--cell {spec!r}: no seed<k>/eval folder under {source}.")
    return {int(ev.parent.name.removeprefix("seed")): cell_outcomes(
        ev.parent, seed=int(ev.parent.name.removeprefix("seed")), tasks=tasks, episodes_per_task=episodes_per_task)
        for ev in evals}


if __name__ == "__main__":
    if __package__ in (None, ""):  # run as a script: make `benchmarks.` and `edar_rl` importable from the checkout
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
