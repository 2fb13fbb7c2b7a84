"""The main job: the whole EDAR pipeline end to end on an embedded Meta-World default.

Command::

    edar-rl demo                      # ./run.sh demo does the set-up first
    edar-rl demo --config demo_toy    # the same path at toy sizes (tests)

Steps, each a recipe of its own and each resumable (a rerun skips finished steps):

1. collect scripted-expert demonstrations for a few Meta-World tasks;
2. train EDAR (stage 1) on them;
3. train the latent flow-matching policy with EDAR frozen (stage 2);
4. train the raw-action baseline: same backbone, data, conditioning and budget;
5. evaluate both through the env (``LatentActionTransform`` / ``RawChunkTransform``) on
   parallel worker processes under the Meta-World protocol, and print a success table.

Everything runs offline on CPU; results go to ``out_dir/results.{json,md}``, with
``results.png`` (success per task and policy) and, with ``videos=true`` (default), one short
video per policy (``video_<policy>.mp4``: episode 0 of the first task, one frame per executed
chunk) beside them; their paths are printed with the table.
"""

from __future__ import annotations

import logging
import re
import shutil
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from . import collect, evaluate, train_edar, train_policy
from .utils import read_json, to_container, write_json

logger = logging.getLogger(__name__)


def _step_cfg(cfg: DictConfig, **sections: Any) -> DictConfig:
    base = {k: to_container(cfg)[k] for k in ("seed", "device", "logger", "context", "data", "model", "optim",
                                               "policy", "policy_optim")}
    return OmegaConf.create({**base, **sections})


def _once(marker: Path, fn, *args) -> dict[str, Any]:
    """Run a step unless its summary exists (the demo resumes step by step)."""
    if marker.exists():
        logger.info("skipping finished step %s", marker.parent)
        return read_json(marker)
    result = fn(*args)
    write_json(marker, result)
    return result


def results_table(rows: dict[str, dict[str, Any]], tasks: list[str]) -> str:
    """Markdown table: one row per policy, one column per task, then the mean."""
    head = "| policy | " + " | ".join(tasks) + " | mean |"
    sep = "|---|" + "---:|" * (len(tasks) + 1)
    lines = [head, sep]
    for name, summary in rows.items():
        per_task = summary["per_task"]
        cells = [f"{100 * per_task[t]['success_rate']:.0f}%" for t in tasks]
        mean = sum(per_task[t]["success_rate"] for t in tasks) / len(tasks)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {100 * mean:.1f}% |")
    return "\n".join(lines)


def plot_results(rows: dict[str, dict[str, Any]], tasks: list[str], path: str | Path) -> Path:
    """``results.png``: success rate per task (and their mean), one bar per policy."""
    from matplotlib.figure import Figure

    names = [*tasks, "mean"]
    width = 0.8 / max(len(rows), 1)
    fig = Figure(figsize=(max(6.0, 1.4 * len(names)), 3.6), layout="constrained")
    ax = fig.subplots()
    for k, (policy, summary) in enumerate(rows.items()):
        rates = [summary["per_task"][t]["success_rate"] for t in tasks]
        values = [100 * r for r in [*rates, sum(rates) / len(rates)]]
        xs = [i + (k - (len(rows) - 1) / 2) * width for i in range(len(names))]
        bars = ax.bar(xs, values, width, label=policy)
        ax.bar_label(bars, fmt="%.0f", fontsize=7, padding=1)
    ax.set_xticks(range(len(names)), names, rotation=15, ha="right", fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("success (%)")
    ax.set_title("Meta-World success per task (evaluation episodes)", fontsize=9)
    fig.legend(fontsize=8, loc="outside lower center", ncols=max(len(rows), 1))
    fig.savefig(path, dpi=120)
    return Path(path)


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def _policy_video(summary: dict[str, Any], name: str, out: Path) -> Path | None:
    """Copy the policy's filmed episode next to results.md (``None`` when none was written)."""
    for rec in summary.get("episodes", []):
        if rec.get("video") and Path(rec["video"]).is_file():
            target = out / f"video_{_slug(name)}{Path(rec['video']).suffix}"
            shutil.copyfile(rec["video"], target)
            return target
        if rec.get("video_error"):
            logger.warning("no video of %s: %s", name, rec["video_error"])
    return None


def main(cfg: DictConfig) -> dict[str, Any]:
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def timer() -> float:
        return time.perf_counter() - t0

    c = to_container(cfg)
    tasks = list(c["collect"]["tasks"])
    timings: dict[str, float] = {}

    data_dir = out / "data"
    collect_cfg = {**c["collect"], "out_dir": str(data_dir), "seed": c["seed"]}
    if c["context"]["kind"] == "images":
        # the image context needs the views rendered into the dataset, at the size the env will render
        collect_cfg.update(render=True, image_size=c["context"]["image_size"],
                           camera_names=c["context"]["camera_names"])
    _once(out / "collect.json", collect.main, OmegaConf.create(collect_cfg))
    timings["collect_s"] = timer()
    data = {**c["data"], "dir": str(data_dir)}

    edar_out = out / "edar"
    edar = _once(out / "train_edar.json", train_edar.main, _step_cfg(cfg, data=data, out_dir=str(edar_out)))
    timings["train_edar_s"] = timer() - timings["collect_s"]

    agents: dict[str, str] = {}
    for name, interface in (("EDAR latent policy", "latent"), ("raw-action baseline", "raw_chunk")):
        run = out / f"policy_{interface}"
        policy = {**c["policy"], "interface": interface}
        summary = _once(run / "done.json", train_policy.main,
                        _step_cfg(cfg, data=data, policy=policy, out_dir=str(run), edar_dir=edar["edar_dir"]))
        agents[name] = summary["agent_dir"]
    timings["train_policies_s"] = timer() - timings["collect_s"] - timings["train_edar_s"]

    rows: dict[str, dict[str, Any]] = {}
    videos: dict[str, Path] = {}
    for name, agent_dir in agents.items():
        ev = {**c["eval"], "agent_dir": agent_dir, "tasks": tasks, "seed": c["eval"].get("seed", 1000),
              "out_dir": str(Path(agent_dir).parent / "eval"), "device": c["device"]}
        if c.get("videos", True):
            ev["video_episodes"] = [[tasks[0], 0]]
        summary = evaluate.main(OmegaConf.create(ev))
        rows[name] = {k: v for k, v in summary.items() if k != "episodes"}
        video = _policy_video(summary, name, out)
        if video is not None:
            videos[name] = video
    timings["total_s"] = timer()

    table = results_table(rows, tasks)
    eval_cfg = c["eval"]
    text = (
        f"# edar_rl demo: Meta-World, {len(tasks)} tasks, context={c['context']['kind']}\n\n"
        f"{c['collect']['episodes_per_task']} scripted demonstrations per task; "
        f"{eval_cfg['episodes_per_task']} evaluation episodes per task (fixed goals, seeds from "
        f"{eval_cfg.get('seed', 1000)}), success at any step within {eval_cfg['max_episode_steps']} env steps; "
        f"chunks of {c['data']['chunk_size']}, {c['policy']['n_exec']} executed.\n\n{table}\n\n"
        f"Wall time: {timings['total_s'] / 60:.1f} min (collect {timings['collect_s']:.0f} s, EDAR "
        f"{timings['train_edar_s']:.0f} s, policies {timings['train_policies_s']:.0f} s).\n"
    )
    plot = plot_results(rows, tasks, out / "results.png")
    text += "\n![success per task and policy](results.png)\n"
    if videos:
        text += "\nVideos (episode 0 of " + tasks[0] + "): " + ", ".join(
            f"[{name}]({path.name})" for name, path in videos.items()) + "\n"
    (out / "results.md").write_text(text)
    write_json(out / "results.json", {"rows": rows, "timings": timings, "config": c,
                                      "videos": {k: str(v) for k, v in videos.items()}})
    # the demo's readable result (recipes may print; the library logs)
    print("\n" + text + f"\nTable: {out / 'results.md'}\nPlot: {plot}\n"
          + "".join(f"Video ({name}): {path}\n" for name, path in videos.items()))
    return {"rows": rows, "timings": timings, "table": table, "plot": str(plot),
            "videos": {k: str(v) for k, v in videos.items()}}
