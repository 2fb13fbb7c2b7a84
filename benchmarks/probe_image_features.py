"""Offline probe: how much of the privileged Meta-World state can be read off frozen image tokens?

Chooses the image encoder's feature stage, resolution and tokens per view by measurement. On
scripted demonstrations of a few comparison tasks rendered from the two corner views, every
encoder configuration turns each frame's views into tokens, and two regressions are fitted from
the (standardised, flattened) tokens to the privileged state on the training episodes and scored
on held-out episodes:

* **ridge** (linear; the policy reads context tokens through a linear projection), its penalty
  chosen by 3-fold cross-validation grouped by episode;
* **MLP** (two hidden layers of 256, ReLU) on the top principal components of the tokens (at most
  256, scaled together, not whitened), early-stopped on held-out training episodes.

Targets: the object position (obs 4:7), the goal position (obs 36:39) and, as a control the arm
makes easy, the hand position (obs 0:3). Scores: **within-task R²** (variance-weighted over x, y,
z, averaged over the tasks in which the target moves, so that telling tasks apart earns nothing)
and the RMSE in cm over all held-out frames. Encode speed is the images/s of the configuration's
real :class:`~edar_rl.vision.ImageEncoder` on one thread (batch 16 frames x 2 views).

Configurations: the offline random-conv encoder (the old default), and ImageNet EfficientNet-Lite0
cut after blocks 4, 10, 15 or the head, at 64 px (rendered at 64) and 96 / 128 px (rendered at
128; 96 resized by the encoder), pooled to 1x1, 2x2 or 4x4 tokens per view; then 64-px encoder
inputs resized from 128-px renders (the env renders without MSAA, so a native 64-px frame is
aliased), and the per-token LayerNorm. The two-view render time at 64 / 96 / 128 px is measured too.

Command (collection ~4 min on 2 idle cores, reused on a rerun; the 43 configurations ~8 min idle)::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/probe_image_features.py \\
        --out benchmarks/results/vision/probe_image_features

Writes ``probe_image_features.json`` and ``.md`` in ``--out``; the datasets go to ``--data-dir``
(reused on a rerun). ``--quick`` is a smoke run (one task, few episodes, few configurations).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edar_rl import keys as K  # noqa: E402
from edar_rl.vision import EfficientNetLite0, ImageEncoder, make_image_encoder  # noqa: E402

__all__ = ["PROBE_TASKS", "TARGETS", "EncoderConfig", "default_configs", "ridge_path", "probe", "main"]

logger = logging.getLogger("probe_image_features")

#: Comparison tasks (benchmarks/compare_metaworld.py DEFAULT_TASKS) whose object and/or goal
#: positions are randomised per episode, one or two per difficulty group.
PROBE_TASKS: tuple[str, ...] = (
    "reach-v3", "window-open-v3", "sweep-into-v3", "coffee-push-v3", "push-v3", "pick-place-v3", "shelf-place-v3",
)
#: name: slice of Meta-World's 39-d observation.
TARGETS: dict[str, tuple[int, int]] = {"object": (4, 7), "goal": (36, 39), "hand": (0, 3)}
_TARGET_NAMES = list(TARGETS)
_MIN_STD_M = 0.005  # a target moving less than 5 mm within a task is not scored there


@dataclass(frozen=True)
class EncoderConfig:
    """One row of the probe.

    Args:
        encoder: ``"offline"`` or ``"efficientnet_lite0"``.
        render: the rendered size the frames come from (64 or 128).
        image_size: the encoder's input resolution.
        token_grid: tokens per view side after pooling (``None``: the whole feature map).
        stage: EfficientNet block to cut after, or ``"head"``.
        token_norm: EfficientNet's per-token normalisation.
    """

    encoder: str
    render: int
    image_size: int
    token_grid: int | None
    stage: int | str | None = None
    token_norm: str = "none"

    @property
    def label(self) -> str:
        grid = "full" if self.token_grid is None else f"{self.token_grid}x{self.token_grid}"
        what = "random-conv" if self.encoder == "offline" else f"EffNet-L0 {self.stage}"
        norm = ", LN" if self.token_norm == "layer" else ""
        src = "" if self.render == self.image_size else f" (from {self.render})"
        return f"{what} @{self.image_size}{src}, {grid}{norm}"

    def kwargs(self) -> dict[str, Any]:
        if self.encoder == "offline":
            return {"image_size": self.image_size, "token_grid": self.token_grid}
        return {"stage": self.stage, "image_size": self.image_size, "token_grid": self.token_grid,
                "token_norm": self.token_norm}

    def build(self) -> ImageEncoder:
        return make_image_encoder(self.encoder, **self.kwargs())


def default_configs(quick: bool = False) -> list[EncoderConfig]:
    """The configurations the probe compares."""
    if quick:
        return [EncoderConfig("offline", 64, 64, 2), EncoderConfig("efficientnet_lite0", 64, 64, 2, stage=10),
                EncoderConfig("efficientnet_lite0", 128, 128, 2, stage=10)]
    configs = [EncoderConfig("offline", 64, 64, 2), EncoderConfig("offline", 64, 64, 4),
               EncoderConfig("offline", 128, 128, 4)]
    for render, size in ((64, 64), (128, 96), (128, 128)):
        for stage in (4, 10, 15, "head"):
            side = size // EfficientNetLite0.stage_stride(stage)
            for grid in (1, 2, 4) if stage != 4 else (2, 4):  # an early stage pooled to one token: colour only
                if grid <= side:
                    configs.append(EncoderConfig("efficientnet_lite0", render, size, grid, stage=stage))
    # the render question: 64-px encoder input rendered at 64 (aliased: MSAA is off) or at 128 and resized
    configs.append(EncoderConfig("offline", 128, 64, 2))
    for stage, grid in ((4, 2), (4, 4), (10, 1), (10, 2), (10, 4), (15, 2)):
        configs.append(EncoderConfig("efficientnet_lite0", 128, 64, grid, stage=stage))
    # the per-token LayerNorm the offline encoder applies
    configs.append(EncoderConfig("efficientnet_lite0", 128, 64, 2, stage=10, token_norm="layer"))
    return configs


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------
def _collect(tasks: Sequence[str], episodes: int, size: int, out: Path, workers: int) -> Path:
    from edar_rl.data.collect import collect_metaworld_demos

    if (out / "meta.json").exists():
        logger.info("dataset %s exists, reused", out)
        return out
    t0 = time.perf_counter()
    collect_metaworld_demos(list(tasks), episodes, out, image_size=size, camera_names=("corner", "corner2"),
                            num_workers=workers, seed=0, progress=False, overwrite=True)
    logger.info("collected %s in %.0f s", out, time.perf_counter() - t0)
    return out


def _frames(path: Path, every: int) -> dict[str, torch.Tensor]:
    """Every ``every``-th frame of each episode: images, state, episode and task ids."""
    from edar_rl.data.format import EdarDataset

    frames = EdarDataset(path).frames
    step = frames.get(K.STEP_KEY)
    keep = torch.nonzero(step % every == 0).squeeze(-1)
    return {"images": frames.get(K.IMAGE_KEY)[keep].clone(), "state": frames.get(K.SIM_STATE_KEY)[keep].clone(),
            "episode": frames.get(K.EPISODE_KEY)[keep].clone(), "task": frames.get(K.TASK_KEY)[keep].clone()}


# ------------------------------------------------------------------------------------------------
# Features
# ------------------------------------------------------------------------------------------------
def _pool(grid: torch.Tensor, token_grid: int | None) -> torch.Tensor:
    """``(N, C, h, w)`` -> ``(N, P, C)`` as :class:`ImageEncoder` pools."""
    if token_grid is not None and tuple(grid.shape[-2:]) != (token_grid, token_grid):
        grid = F.adaptive_avg_pool2d(grid, token_grid)
    return grid.flatten(2).transpose(1, 2)


@torch.no_grad()
def _effnet_maps(images: torch.Tensor, size: int, stages: Sequence[int | str], batch: int) -> dict[Any, torch.Tensor]:
    """Feature maps after every stage in ``stages`` from one pass per batch: ``{stage: (N * M, C, h, w)}``."""
    enc = make_image_encoder("efficientnet_lite0", stage="head", image_size=size, token_grid=None)
    model = enc.model
    out: dict[Any, list[torch.Tensor]] = {s: [] for s in stages}
    flat = images.flatten(0, 1)
    for i in range(0, flat.shape[0], batch):
        h = F.relu6(model._bn0(model._conv_stem(enc.preprocess(flat[i : i + batch]))))
        for b, block in enumerate(model._blocks):
            h = block(h)
            if b in out:
                out[b].append(h.clone())
        if "head" in out:
            out["head"].append(F.relu6(model._bn1(model._conv_head(h))))
    return {s: torch.cat(v) for s, v in out.items()}


def _tokens(maps: torch.Tensor, cfg: EncoderConfig, views: int) -> torch.Tensor:
    tokens = _pool(maps, cfg.token_grid)  # (N * M, P, C)
    if cfg.token_norm == "layer":
        tokens = F.layer_norm(tokens, tokens.shape[-1:])
    return tokens.reshape(-1, views * tokens.shape[1], tokens.shape[-1])


def _render_ms(sizes: Sequence[int], task: str = "push-v3", renders: int = 20) -> dict[int, float]:
    """Milliseconds per render of the two corner views (the env's default fast quality), best of three."""
    from edar_rl.envs import MetaWorldEnv

    out = {}
    for size in sizes:
        env = MetaWorldEnv(task, camera_names=("corner", "corner2"), image_size=size)
        env.reset()
        env.render_views()  # builds the renderer
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(renders):
                env.render_views()
            best = min(best, (time.perf_counter() - t0) / renders * 1000)
        out[int(size)] = best  # wall clock: Mesa's renderer runs threads of its own
        env.close()
    return out


@torch.no_grad()
def _encode_speed(enc: ImageEncoder, images: torch.Tensor, min_s: float) -> tuple[float, float]:
    """Images (views) per wall-clock second and per CPU-second of this process, best of three windows.

    The CPU-second rate does not count the time other jobs hold the cores, so it compares
    configurations fairly on a shared machine; the wall-clock rate is what a run sees.
    """
    enc(images)  # warm-up
    wall, cpu = 0.0, 0.0
    for _ in range(3):
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < min_s:
            enc(images)
            n += images.shape[0] * images.shape[1]
        wall = max(wall, n / (time.perf_counter() - t0))
        cpu = max(cpu, n / max(time.process_time() - c0, 1e-9))
    return wall, cpu


# ------------------------------------------------------------------------------------------------
# Regressions
# ------------------------------------------------------------------------------------------------
def ridge_path(x: torch.Tensor, y: torch.Tensor, x_test: torch.Tensor, alphas: Sequence[float]) -> torch.Tensor:
    """Ridge predictions for every penalty at once (primal or dual eigendecomposition, whichever is smaller).

    Args:
        x: centred training features ``(n, d)``.
        y: centred training targets ``(n, k)``.
        x_test: test features ``(m, d)``, centred with the training mean.
        alphas: penalties, relative to the mean eigenvalue of the (Gram or covariance) matrix.

    Returns:
        ``(len(alphas), m, k)`` predictions (add the training target mean back).
    """
    n, d = x.shape
    # the big products in float32 (standardised features), the eigendecomposition in float64
    if d <= n:
        evals, evecs = torch.linalg.eigh((x.T @ x).double())  # (d,), (d, d)
        proj_y = evecs.T @ (x.T @ y).double()  # (d, k)
        proj_test = x_test.double() @ evecs  # (m, d)
    else:
        evals, evecs = torch.linalg.eigh((x @ x.T).double())  # (n,), (n, n)
        proj_y = evecs.T @ y.double()  # (n, k)
        proj_test = (x_test @ x.T).double() @ evecs  # (m, n)
    evals = evals.clamp_min(0)
    scale = float(evals.mean())
    preds = [proj_test @ (proj_y / (evals + a * scale).unsqueeze(-1)) for a in alphas]
    return torch.stack(preds).float()


def _standardise(train: torch.Tensor, *others: torch.Tensor) -> list[torch.Tensor]:
    mean, std = train.mean(0), train.std(0).clamp_min(1e-6)
    return [(t - mean) / std for t in (train, *others)]


def _folds(groups: torch.Tensor, k: int) -> list[torch.Tensor]:
    """``k`` validation masks, whole groups (episodes) each."""
    ids = torch.unique(groups)
    return [torch.isin(groups, ids[i::k]) for i in range(k)]


def _fit_ridge(x, y, x_test, groups, alphas) -> tuple[torch.Tensor, float]:
    """Test predictions with the penalty chosen by grouped 3-fold CV on the training set."""
    errors = torch.zeros(len(alphas))
    for val in _folds(groups, 3):
        xt, xv = _standardise(x[~val], x[val])
        ym = y[~val].mean(0)
        errors += ((ridge_path(xt, y[~val] - ym, xv, alphas) + ym - y[val]) ** 2).mean(dim=(1, 2))
    best = int(errors.argmin())
    xt, xs = _standardise(x, x_test)
    ym = y.mean(0)
    return ridge_path(xt, y - ym, xs, [alphas[best]])[0] + ym, float(alphas[best])


def _pca(x: torch.Tensor, *others: torch.Tensor, dims: int) -> list[torch.Tensor]:
    """Projects standardised features on the training set's top ``dims`` principal components."""
    x, *others = _standardise(x, *others)
    n, d = x.shape
    if d <= n:
        evals, evecs = torch.linalg.eigh((x.T @ x).double())
        comps = evecs[:, -dims:].float()  # (d, dims)
    else:
        evals, evecs = torch.linalg.eigh((x @ x.T).double())
        comps = x.T @ (evecs[:, -dims:] / evals[-dims:].clamp_min(1e-9).sqrt()).float()  # (d, dims)
    # one scale for all components, not whitening: a whitened tail of noise components weighs as much
    # as the leading ones and the MLP fits it
    scale = (x @ comps).std().clamp_min(1e-6)
    return [(t @ comps) / scale for t in (x, *others)]


def _fit_mlp(x, y, x_test, groups, *, seed: int, dims: int = 256, steps: int = 400) -> torch.Tensor:
    """Test predictions of an MLP on the top PCs, early-stopped on a quarter of the training episodes."""
    val = _folds(groups, 4)[0]
    xt, xv, xs = _pca(x[~val], x[val], x_test, dims=min(dims, int((~val).sum()) - 1, x.shape[1]))
    ym, ys = y[~val].mean(0), y[~val].std(0).clamp_min(1e-6)
    yt, yv = (y[~val] - ym) / ys, (y[val] - ym) / ys
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                  torch.nn.ReLU(), torch.nn.Linear(256, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-2)
    best, best_state = math.inf, None
    for step in range(steps):
        idx = torch.randint(0, xt.shape[0], (256,), generator=gen)
        loss = F.mse_loss(net(xt[idx]), yt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 20 == 19:
            with torch.no_grad():
                v = float(F.mse_loss(net(xv), yv))
            if v < best:
                best, best_state = v, {k: t.clone() for k, t in net.state_dict().items()}
    net.load_state_dict(best_state)
    with torch.no_grad():
        return net(xs) * ys + ym


def _scores(pred: torch.Tensor, y: torch.Tensor, task: torch.Tensor) -> dict[str, dict[str, float | None]]:
    """Within-task R² (variance-weighted over xyz, mean over tasks where the target moves) and RMSE in cm."""
    out = {}
    for name, (a, b) in TARGETS.items():
        cols = [3 * _TARGET_NAMES.index(name) + i for i in range(b - a)]
        p, t = pred[:, cols], y[:, cols]
        r2s = []
        for k in torch.unique(task):
            m = task == k
            tk = t[m]
            if tk.std(0).max() < _MIN_STD_M or m.sum() < 3:
                continue
            sst = ((tk - tk.mean(0)) ** 2).sum()
            r2s.append(float(1 - ((p[m] - tk) ** 2).sum() / sst))
        out[name] = {"r2": sum(r2s) / len(r2s) if r2s else None, "tasks": len(r2s),
                     "rmse_cm": float(((p - t) ** 2).sum(-1).mean().sqrt() * 100)}
    return out



def _targets(state: torch.Tensor) -> torch.Tensor:
    return torch.cat([state[:, a:b] for a, b in TARGETS.values()], dim=-1)


# ------------------------------------------------------------------------------------------------
# Driver
# ------------------------------------------------------------------------------------------------
def probe(
    *,
    out: Path,
    data_dir: Path,
    tasks: Sequence[str] = PROBE_TASKS,
    episodes: int = 10,
    test_episodes: int = 3,
    every: int = 3,
    configs: Sequence[EncoderConfig] | None = None,
    workers: int = 2,
    speed_s: float = 0.3,
    seed: int = 0,
) -> dict[str, Any]:
    """Runs the probe (see the module docstring) and writes its JSON and Markdown reports."""
    t_start = time.perf_counter()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    configs = list(configs or default_configs())
    renders = sorted({c.render for c in configs})
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    # the folder names what was collected, so a run with other tasks or episodes never reuses it
    tag = hashlib.sha256(json.dumps([list(tasks), episodes]).encode()).hexdigest()[:8]
    data = {r: _frames(_collect(tasks, episodes, r, data_dir / f"{tag}-{episodes}ep-render{r}", workers), every)
            for r in renders}
    timings["collect_s"] = time.perf_counter() - t0
    ref = data[renders[0]]
    for r in renders[1:]:  # the same seeded expert episodes at every render size
        if not torch.allclose(data[r]["state"], ref["state"], atol=1e-5):
            raise RuntimeError(f"render {r}: the episodes differ from render {renders[0]}'s; delete {data_dir}")
    episode, task, y = ref["episode"], ref["task"], _targets(ref["state"])
    test_ids = torch.cat([torch.unique(episode[task == k])[-test_episodes:] for k in torch.unique(task)])
    test = torch.isin(episode, test_ids)
    logger.info("%d frames (%d test, %d episodes held out), targets %s", len(y), int(test.sum()), len(test_ids),
                _TARGET_NAMES)
    alphas = [10.0 ** e for e in range(-4, 3)]
    rows = []
    maps_cache: dict[tuple[int, int], dict[Any, torch.Tensor]] = {}
    for i, cfg in enumerate(configs):
        t_cfg = time.perf_counter()
        images = data[cfg.render]["images"]
        views = images.shape[1]
        enc = cfg.build()
        if cfg.encoder == "offline":  # cheap: through the encoder itself
            tokens = torch.cat([enc(images[j : j + 256]) for j in range(0, len(images), 256)])
        else:
            key = (cfg.render, cfg.image_size)
            if key not in maps_cache:
                stages = sorted({c.stage for c in configs if c.encoder != "offline" and (c.render, c.image_size) == key},
                                key=lambda s: 99 if s == "head" else s)
                maps_cache[key] = _effnet_maps(images, cfg.image_size, stages, batch=128)
            tokens = _tokens(maps_cache[key][cfg.stage], cfg, views)
        sample = images[:16]
        # the probe's shortcut (one pass, all stages) must give the real encoder's tokens
        torch.testing.assert_close(tokens[:16], enc(sample), rtol=1e-3, atol=1e-3)
        speed, speed_cpu = _encode_speed(enc, sample, speed_s)
        x = tokens.flatten(1)
        ridge_pred, alpha = _fit_ridge(x[~test], y[~test], x[test], episode[~test], alphas)
        mlp_pred = _fit_mlp(x[~test], y[~test], x[test], episode[~test], seed=seed)
        row = {**asdict(cfg), "label": cfg.label, "tokens_per_view": enc.tokens_per_view, "embed_dim": enc.embed_dim,
               "features": int(x.shape[1]), "images_per_s": speed, "images_per_cpu_s": speed_cpu, "ridge_alpha": alpha,
               "ridge": _scores(ridge_pred, y[test], task[test]), "mlp": _scores(mlp_pred, y[test], task[test]),
               "seconds": time.perf_counter() - t_cfg}
        rows.append(row)
        logger.info("[%d/%d] %-42s ridge R2 obj %.2f goal %.2f hand %.2f | mlp obj %.2f goal %.2f | %.0f img/s "
                    "(%.0f per CPU-s; %.0f s)", i + 1, len(configs), cfg.label,
                    *(row["ridge"][t]["r2"] or float("nan") for t in TARGETS),
                    *(row["mlp"][t]["r2"] or float("nan") for t in ("object", "goal")), speed, speed_cpu,
                    row["seconds"])
    render_ms = _render_ms(sorted({*renders, 96}))
    logger.info("render ms per frame (2 views, wall clock): %s", {k: round(v, 1) for k, v in render_ms.items()})
    timings["total_s"] = time.perf_counter() - t_start
    result = {
        "rows": rows, "timings": timings, "render_ms_two_views": render_ms,
        "config": {"tasks": list(tasks), "episodes_per_task": episodes, "test_episodes_per_task": test_episodes,
                   "frame_every": every, "frames": len(y), "test_frames": int(test.sum()), "targets": TARGETS,
                   "ridge_alphas_relative": alphas, "seed": seed, "collect_seed": 0},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_average_end": os.getloadavg()},
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "probe_image_features.json").write_text(json.dumps(result, indent=1))
    (out / "probe_image_features.md").write_text(markdown(result))
    return result


def _f(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def markdown(result: dict[str, Any]) -> str:
    """The probe table: one row per configuration."""
    c = result["config"]
    lines = [
        "# Image-feature probe: privileged state from frozen tokens",
        "",
        f"{len(c['tasks'])} tasks ({', '.join(c['tasks'])}), {c['episodes_per_task']} scripted episodes each "
        f"(collection seed 0), one frame in {c['frame_every']}: {c['frames']} frames, the last "
        f"{c['test_episodes_per_task']} episodes of each task held out ({c['test_frames']} frames). Within-task R² "
        "on held-out episodes (1 = perfect, 0 = the task mean), RMSE in cm; ridge on the standardised tokens "
        "(penalty by grouped 3-fold CV), MLP 256-256 on the top PCs. images/s: the real encoder, one thread, "
        f"batch 16 x 2 views, per wall-clock second and (in brackets) per CPU-second of the process. Wall time {result['timings']['total_s'] / 60:.1f} min, load average at the end "
        f"{result['machine']['load_average_end'][0]:.1f} on {result['machine']['cpus']} CPUs.",
        "",
        "| encoder | tokens/view x dim | ridge R² object | goal | hand | MLP R² object | goal | hand "
        "| ridge RMSE object / goal (cm) | images/s (per CPU-s) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        rg, ml = r["ridge"], r["mlp"]
        lines.append(
            f"| {r['label']} | {r['tokens_per_view']} x {r['embed_dim']} | {_f(rg['object']['r2'])} | "
            f"{_f(rg['goal']['r2'])} | {_f(rg['hand']['r2'])} | {_f(ml['object']['r2'])} | {_f(ml['goal']['r2'])} | "
            f"{_f(ml['hand']['r2'])} | {_f(rg['object']['rmse_cm'], 1)} / {_f(rg['goal']['rmse_cm'], 1)} | "
            f"{r['images_per_s']:.0f} ({r.get('images_per_cpu_s', float('nan')):.0f}) |")
    lines += ["", "Rendering the two views (wall-clock ms per frame, MSAA off, best of 3 x 20, same load): "
              + ", ".join(f"{k} px {v:.1f}" for k, v in sorted(result["render_ms_two_views"].items(),
                                                          key=lambda kv: int(kv[0]))) + ".", ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/vision/probe_image_features"))
    p.add_argument("--data-dir", type=Path, default=Path("runs/probe_image_features"))
    p.add_argument("--tasks", nargs="+", default=list(PROBE_TASKS))
    p.add_argument("--episodes", type=int, default=10, help="scripted episodes per task")
    p.add_argument("--test-episodes", type=int, default=3, help="held-out episodes per task")
    p.add_argument("--every", type=int, default=3, help="keep every k-th frame of an episode")
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    p.add_argument("--quick", action="store_true", help="smoke run: one task, 4 episodes, 3 configurations")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stdout)
    if args.quick:
        return probe(out=args.out, data_dir=args.data_dir, tasks=["push-v3"], episodes=4, test_episodes=1,
                     every=args.every, configs=default_configs(quick=True), workers=args.workers, speed_s=0.1)
    return probe(out=args.out, data_dir=args.data_dir, tasks=args.tasks, episodes=args.episodes,
                 test_episodes=args.test_episodes, every=args.every, workers=args.workers)


if __name__ == "__main__":
    main()
