"""Print a readable summary of an edar_rl dataset.

Command::

    python -m edar_rl.data.summary data/mt10_demos

Shows episodes, frames, tasks (per-task episodes / frames / success / instruction), views,
image size, fps, dropped episodes and the action (and state) statistics stored with the data.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from edar_rl.data.format import EdarDataset

__all__ = ["summarize", "main"]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*["-" * w for w in widths])]
    lines += [fmt.format(*map(str, r)) for r in rows]
    return lines


def summarize(path: str | Path, *, max_tasks: int = 60) -> str:
    """The summary of the dataset at ``path`` as text.

    Args:
        path: the dataset directory.
        max_tasks: list at most this many tasks.

    Returns:
        the summary, several lines.

    Examples:
        >>> print(summarize("data/mt10_demos"))  # doctest: +SKIP
    """
    ds = EdarDataset(path)
    m = ds.meta
    lengths = [e.length for e in m.episodes]
    image = f"{m.image_size[0]}x{m.image_size[1]}" if m.image_size else "none"
    lines = [
        f"dataset   {ds.path}  (source: {m.source}, {m.format} v{m.version})",
        f"episodes  {len(m.episodes)}   frames {m.num_frames}   tasks {len(m.tasks)}   "
        f"episode length {min(lengths)}-{max(lengths)} (mean {sum(lengths) / len(lengths):.1f})",
        f"views     {', '.join(m.views) or 'none'}   image {image}   fps {m.fps if m.fps is not None else '?'}",
        f"features  action {m.action_dim}   state {m.state_dim}   sim_state {m.sim_state_dim or 'none'}",
        f"dropped   {m.dropped_episodes} episodes"
        + (f"  ({', '.join(f'{k}: {v}' for k, v in m.dropped_per_task.items() if v)})" if m.dropped_episodes else ""),
        "",
    ]
    rows = []
    for tid, (task, instruction) in enumerate(zip(m.tasks, m.instructions)):
        eps = [e for e in m.episodes if e.task_id == tid]
        frames = sum(e.length for e in eps)
        succ = sum(e.success for e in eps)
        rows.append([tid, task[:40], len(eps), frames, f"{succ}/{len(eps)}", instruction[:60]])
    lines += _table(["id", "task", "episodes", "frames", "success", "instruction"], rows[:max_tasks])
    if len(rows) > max_tasks:
        lines.append(f"... {len(rows) - max_tasks} more tasks")
    stats = ds.stats
    for name in ("action", "state"):
        if not stats.has(name):
            continue
        f = stats.features[name]
        lines += ["", f"{name} statistics (normalisation mode: {stats.mode})"]
        stat_rows = [
            [d, *(f"{float(getattr(f, s)[d]):+.4f}" for s in ("mean", "std", "min", "max", "q01", "q99"))]
            for d in range(f.dim)
        ]
        lines += _table(["dim", "mean", "std", "min", "max", "q01", "q99"], stat_rows)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: ``python -m edar_rl.data.summary DIR [DIR ...]``."""
    p = argparse.ArgumentParser(prog="python -m edar_rl.data.summary", description="Summarise edar_rl datasets.")
    p.add_argument("paths", nargs="+", help="dataset directories")
    args = p.parse_args(argv)
    for i, path in enumerate(args.paths):
        if i:
            sys.stdout.write("\n")
        sys.stdout.write(summarize(path) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
