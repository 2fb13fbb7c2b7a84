"""The figure of benchmarks/RESULTS.md's first page: paired differences per condition, from the results files.

For each comparison folder under ``benchmarks/results/compare/`` that answers one of the page's questions, the
paired difference of the mean of difficulty groups (points, 95% bootstrap interval over the same (seed, episode)
units) of EDAR and of action-only latents against raw chunks, and of EDAR against action-only latents, as written
by ``compare_metaworld.py`` in its ``results.json``. Nothing is recomputed.

Command (seconds, no simulator)::

    .venv/bin/python benchmarks/results_at_a_glance.py            # -> benchmarks/results/at_a_glance.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COMPARE = Path(__file__).resolve().parent / "results" / "compare"

#: (folder, label) in the page's order
CONDITIONS = [
    ("sim_state_128x4_adaln", "clean demos, state (default)"),
    ("images_128x4_adaln_policy10000", "images (default: stage 2 10k)"),
    ("images_128x4_adaln", "images, stage 2 2.5k"),
    ("sim_state", "state, earlier 64×3 backbone"),
    ("sim_state_teleop0.5", "noisy demos, state, 64×3 (stage 1 1.5k)"),
    ("images_effnet", "images, 64×3 (stage 1 1.5k)"),
    ("sim_state_policy1000", "stage 2 1k steps, 64×3 (stage 1 1.5k)"),
    ("sim_state_stage1_10000", "stage 1 10k steps, 64×3"),
]
#: (method, baseline, label): paired[baseline][method] is method - baseline
PAIRS = [
    ("edar", "raw_chunk", "EDAR − raw chunks"),
    ("action_only", "raw_chunk", "action-only − raw chunks"),
    ("edar", "action_only", "EDAR − action-only"),
]


def paired_rows(compare: Path = COMPARE) -> list[tuple[str, str, float, float, float]]:
    """``(condition, pair, diff, low, high)`` in points, for every pair a folder's ``results.json`` holds."""
    rows = []
    for folder, label in CONDITIONS:
        paired = json.loads((compare / folder / "results.json").read_text())["paired"]
        for method, base, pair in PAIRS:
            entry = paired.get(base, {}).get(method)
            if entry is not None:
                g = entry["groups_mean"]
                rows.append((label, pair, 100 * g["diff"], 100 * g["low"], 100 * g["high"]))
    return rows


def plot(rows, out: Path) -> None:
    colours = {"EDAR − raw chunks": "tab:blue", "action-only − raw chunks": "tab:orange", "EDAR − action-only": "tab:green"}
    fig, ax = plt.subplots(figsize=(8.5, 5.5))
    labels = [label for _, label in CONDITIONS]
    offsets = {pair: 0.22 * (1 - i) for i, (_, _, pair) in enumerate(PAIRS)}
    for label, pair, diff, low, high in rows:
        y = len(labels) - 1 - labels.index(label) + offsets[pair]
        ax.errorbar(diff, y, xerr=[[diff - low], [high - diff]], fmt="o", color=colours[pair], capsize=3, ms=4)
    for pair, colour in colours.items():
        ax.plot([], [], "o", color=colour, label=pair)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_yticks(range(len(labels)), labels[::-1])
    ax.set_xlabel("paired difference in success, points (mean of difficulty groups, 95% interval)")
    ax.set_title("Meta-World, 10 MT50 tasks, 3 seeds (2 where labelled) × 100 episodes (2-core CPU)", fontsize=10)
    fig.legend(fontsize=8, loc="lower center", ncol=3, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=COMPARE.parent / "at_a_glance.png")
    args = parser.parse_args()
    rows = paired_rows()
    for row in rows:
        print(f"{row[0]:32s} {row[1]:26s} {row[2]:+5.1f} [{row[3]:+5.1f}, {row[4]:+5.1f}]")
    plot(rows, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
