"""Environment-dependence diagnostic: the paper's latent-space figure.

Finds matched pairs of demonstration chunks whose (normalised) action chunks are near-identical
but whose scenes differ, and measures how far apart each pair lands in the latent space of an
action-only autoencoder and of EDAR. An action-only encoder must map near-identical actions to
near-identical latents; EDAR's encoder sees the scene, so it can separate them. Distances are
divided by each space's median pairwise distance (over all sampled chunks), so the two spaces are
compared in their own units. t-SNE maps of both spaces are drawn with the pairs highlighted.

"Different scene" means: a different task, or the same task with a context (normalised simulator
state or cached visual tokens) farther apart than the ``--scene-quantile`` of all pairwise
context distances. Chunks that run past an episode end (padded) are left out.

Commands::

    # from a comparison run (uses its dataset and the edar / action_only checkpoints of one seed)
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/latent_diagnostic.py \\
        --compare-dir benchmarks/results/compare/sim_state --seed 0 --out benchmarks/results/diagnostic/sim_state
    # explicit checkpoints
    ... latent_diagnostic.py --data-dir DATA --edar-dir RUN/edar --action-only-dir RUN_AO/edar --out OUT

Writes ``diagnostic.json``, ``diagnostic.md`` and ``tsne.png`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edar_rl import keys as K  # noqa: E402

__all__ = ["sample_chunks", "matched_pairs", "median_pairwise", "run_diagnostic", "main"]

logger = logging.getLogger(__name__)


def sample_chunks(data_dir: str | Path, spec, *, chunk_size: int, num: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """``num`` unpadded chunks with their context tokens, task ids and a flat scene descriptor.

    Returns:
        ``{"actions": [M, H, A], "context": [M, N, D], "task": [M], "scene": [M, *]}`` (normalised).
    """
    from edar_rl.data.training_batches import make_chunk_dataset, sample_batch

    ds = make_chunk_dataset(data_dir, spec, chunk_size=chunk_size, seed=seed, progress=False)
    gen = torch.Generator().manual_seed(seed)
    batch = sample_batch(ds, spec, 3 * num, gen)  # oversample: padded chunks are dropped below
    keep = ~batch.get(K.ACTION_IS_PAD_KEY).any(-1)
    batch = batch[keep][:num]
    ctx = batch.get(K.VISUAL_TOKENS_KEY).float()
    return {"actions": batch.get(K.ACTION_CHUNK_KEY).float(), "context": ctx,
            "task": batch.get(K.TASK_KEY).long().reshape(-1), "scene": ctx.flatten(1),
            "task_names": list(ds.instructions)}


def median_pairwise(x: torch.Tensor) -> float:
    """Median L2 distance over all distinct pairs of rows of ``x`` ``[M, F]``."""
    d = torch.cdist(x, x)
    iu = torch.triu_indices(len(x), len(x), offset=1)
    return float(d[iu[0], iu[1]].median())


def matched_pairs(actions: torch.Tensor, task: torch.Tensor, scene: torch.Tensor, *, num_pairs: int,
                  scene_quantile: float = 0.75) -> list[tuple[int, int, float, bool]]:
    """Greedy matching: the closest action chunks whose scenes differ, each chunk used once.

    Args:
        actions: flat normalised chunks ``[M, H*A]``.
        task: task ids ``[M]``.
        scene: flat scene descriptors ``[M, F]``.
        num_pairs: pairs to return (fewer if the data has fewer candidates).
        scene_quantile: same-task pairs count as different scenes above this quantile of scene distance.

    Returns:
        ``[(i, j, action_distance, same_task)]`` sorted by action distance.
    """
    da = torch.cdist(actions, actions)
    ds = torch.cdist(scene, scene)
    m = len(actions)
    iu = torch.triu_indices(m, m, offset=1)
    thresh = torch.quantile(ds[iu[0], iu[1]], scene_quantile)
    different = (task[:, None] != task[None, :]) | (ds > thresh)
    cand = da.masked_fill(~different, float("inf"))
    cand = cand.masked_fill(torch.tril(torch.ones(m, m, dtype=torch.bool)), float("inf"))
    order = torch.argsort(cand.flatten())
    used: set[int] = set()
    pairs: list[tuple[int, int, float, bool]] = []
    for flat in order.tolist():
        i, j = divmod(flat, m)
        d = float(cand[i, j])
        if not np.isfinite(d) or len(pairs) >= num_pairs:
            break
        if i in used or j in used:
            continue
        used.update((i, j))
        pairs.append((i, j, d, bool(task[i] == task[j])))
    return pairs


@torch.no_grad()
def _encode(edar, actions: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    ctx = context if edar.config.encoder_context else None
    return edar.encode(actions, ctx).flatten(1)


def _tsne(x: np.ndarray, seed: int) -> np.ndarray:
    from sklearn.manifold import TSNE

    perplexity = float(min(30, max(2, (len(x) - 1) // 3)))
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)


def _plot(maps: dict[str, np.ndarray], task: np.ndarray, names: list[str], pairs, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(maps), figsize=(5.2 * len(maps), 4.6))
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    for ax, (title, y) in zip(np.atleast_1d(axes), maps.items()):
        for t in np.unique(task):
            sel = task == t
            ax.scatter(y[sel, 0], y[sel, 1], s=6, alpha=0.35, color=cmap(int(t) % cmap.N),
                       label=names[int(t)] if int(t) < len(names) else str(t))
        for k, (i, j, *_rest) in enumerate(pairs):
            ax.plot([y[i, 0], y[j, 0]], [y[i, 1], y[j, 1]], "-", color="k", lw=0.8, alpha=0.8)
            ax.scatter([y[i, 0], y[j, 0]], [y[i, 1], y[j, 1]], s=22, facecolors="none", edgecolors="k", lw=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    np.atleast_1d(axes)[0].legend(fontsize=5, markerscale=2, loc="best")
    fig.suptitle("t-SNE of latent chunks; black lines join matched pairs (near-identical actions, different scenes)",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def run_diagnostic(*, data_dir: str | Path, edar_dir: str | Path, action_only_dir: str | Path, out: str | Path,
                   num_chunks: int = 1500, num_pairs: int = 40, scene_quantile: float = 0.75,
                   tsne_points: int = 800, seed: int = 0) -> dict[str, Any]:
    """Pairs, normalised latent distances under both encoders, t-SNE maps; writes JSON / Markdown / PNG.

    Returns:
        The JSON written to ``out/diagnostic.json``.
    """
    from edar_rl.context import ContextSpec
    from edar_rl.modules import EDAR

    edar = EDAR.from_pretrained(edar_dir).eval()
    ao = EDAR.from_pretrained(action_only_dir).eval()
    if ao.config.encoder_context:
        logger.warning("%s reads context in its encoder: it is not an action-only encoder.", action_only_dir)
    if (edar.config.chunk_size, edar.config.action_dim) != (ao.config.chunk_size, ao.config.action_dim):
        raise ValueError(f"The two EDARs were trained on different chunks: {edar.config.chunk_size}x"
                         f"{edar.config.action_dim} vs {ao.config.chunk_size}x{ao.config.action_dim}.")
    spec = ContextSpec.from_dict(edar.metadata["context"])
    s = sample_chunks(data_dir, spec, chunk_size=edar.config.chunk_size, num=num_chunks, seed=seed)
    acts = s["actions"].flatten(1)
    pairs = matched_pairs(acts, s["task"], s["scene"], num_pairs=num_pairs, scene_quantile=scene_quantile)
    if not pairs:
        raise RuntimeError(f"No chunk pairs with different scenes in {data_dir}: collect more than one task/episode.")
    spaces = {"action chunk": acts, "action-only latent": _encode(ao, s["actions"], s["context"]),
              "EDAR latent": _encode(edar, s["actions"], s["context"]), "scene": s["scene"]}
    medians = {k: median_pairwise(v) for k, v in spaces.items()}
    rows = []
    for i, j, _d, same_task in pairs:
        rows.append({"i": i, "j": j, "same_task": same_task,
                     "task_i": s["task_names"][int(s["task"][i])], "task_j": s["task_names"][int(s["task"][j])],
                     **{k: float((v[i] - v[j]).norm()) / medians[k] for k, v in spaces.items()}})

    def summ(key: str) -> dict[str, float]:
        vals = [r[key] for r in rows]
        return {"median": statistics.median(vals), "mean": statistics.fmean(vals), "min": min(vals), "max": max(vals)}

    summary = {k: summ(k) for k in spaces}
    frac = sum(r["EDAR latent"] > r["action-only latent"] for r in rows) / len(rows)
    # t-SNE on a subsample that contains every pair member
    rng = np.random.default_rng(seed)
    members = sorted({x for r in rows for x in (r["i"], r["j"])})
    rest = [k for k in range(len(acts)) if k not in set(members)]
    extra = rng.choice(rest, size=min(len(rest), max(0, tsne_points - len(members))), replace=False).tolist()
    idx = members + sorted(extra)
    remap = {k: n for n, k in enumerate(idx)}
    maps = {f"{name} (pairs: median {summary[name]['median']:.2f} x median distance)":
            _tsne(spaces[name][idx].numpy(), seed) for name in ("action-only latent", "EDAR latent")}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    short = [n[:40] for n in s["task_names"]]
    _plot(maps, s["task"][idx].numpy(), short, [(remap[r["i"]], remap[r["j"]]) for r in rows], out / "tsne.png")
    res = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "data_dir": str(data_dir),
        "edar_dir": str(edar_dir), "action_only_dir": str(action_only_dir), "context": spec.kind,
        "edar_variant": edar.config.variant, "action_only_variant": ao.config.variant,
        "num_chunks": len(acts), "num_pairs": len(rows), "scene_quantile": scene_quantile, "seed": seed,
        "same_task_pairs": sum(r["same_task"] for r in rows), "medians": medians, "summary": summary,
        "fraction_edar_farther": frac, "pairs": rows,
        "command": "python benchmarks/latent_diagnostic.py " + " ".join(sys.argv[1:]),
    }
    (out / "diagnostic.json").write_text(json.dumps(res, indent=2))
    (out / "diagnostic.md").write_text(_markdown(res))
    return res


def _markdown(res: dict[str, Any]) -> str:
    s = res["summary"]
    lines = [
        "# Environment-dependence diagnostic", "",
        f"{res['date']}; context `{res['context']}`; {res['num_chunks']} unpadded chunks sampled from "
        f"`{res['data_dir']}`; {res['num_pairs']} matched pairs: {res['num_pairs'] - res['same_task_pairs']} across "
        f"tasks, {res['same_task_pairs']} within one task with scene distance above the {res['scene_quantile']:.2f} "
        f"quantile. EDAR (`{res['edar_variant']}`): `{res['edar_dir']}`; "
        f"action-only: `{res['action_only_dir']}`. Command: `{res['command']}`.", "",
        "Pair distance / the space's median pairwise distance (1.0 = a typical random pair):", "",
        "| space | median | mean | min | max |", "|---|---:|---:|---:|---:|",
    ]
    for k, v in s.items():
        lines.append(f"| {k} | {v['median']:.3f} | {v['mean']:.3f} | {v['min']:.3f} | {v['max']:.3f} |")
    lines += ["", f"EDAR separates the pair more than the action-only encoder in "
              f"**{100 * res['fraction_edar_farther']:.0f}%** of the pairs.", "",
              "![t-SNE](tsne.png)", ""]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--compare-dir", default=None, help="a compare_metaworld.py output folder")
    p.add_argument("--seed", type=int, default=0, help="training seed of the compare cells; also the sampling seed")
    p.add_argument("--data-dir", default=None)
    p.add_argument("--edar-dir", default=None)
    p.add_argument("--action-only-dir", default=None)
    p.add_argument("--num-chunks", type=int, default=1500)
    p.add_argument("--num-pairs", type=int, default=40)
    p.add_argument("--scene-quantile", type=float, default=0.75)
    p.add_argument("--tsne-points", type=int, default=800)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "diagnostic"))
    a = p.parse_args(argv)
    data_dir, edar_dir, ao_dir = a.data_dir, a.edar_dir, a.action_only_dir
    if a.compare_dir:
        c = Path(a.compare_dir)
        cfg = json.loads((c / "results.json").read_text())["config"] if (c / "results.json").exists() else {}
        data_dir = data_dir or cfg.get("data_dir") or str(c / "data")
        edar_dir = edar_dir or str(c / "cells" / "edar" / f"seed{a.seed}" / "edar" / "edar")
        ao_dir = ao_dir or str(c / "cells" / "action_only" / f"seed{a.seed}" / "edar" / "edar")
    missing = [n for n, v in (("--data-dir", data_dir), ("--edar-dir", edar_dir), ("--action-only-dir", ao_dir))
               if not v or not Path(v).exists()]
    if missing:
        raise SystemExit(f"Missing or non-existent {missing}: pass them, or --compare-dir of a comparison run that "
                         f"trained the 'edar' and 'action_only' variants for seed {a.seed}.")
    return run_diagnostic(data_dir=data_dir, edar_dir=edar_dir, action_only_dir=ao_dir, out=a.out,
                          num_chunks=a.num_chunks, num_pairs=a.num_pairs, scene_quantile=a.scene_quantile,
                          tsne_points=a.tsne_points, seed=a.seed)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    main()
