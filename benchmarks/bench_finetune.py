"""Fine-tuning benchmark: success of the starting latent policy vs the fine-tuned ones.

One starting agent (given, or trained here at a small scale: scripted demos -> EDAR ->
latent flow policy), one rollout buffer collected from it (``ExplorationType.RANDOM``,
goals ``--episode-offset, ...``), then ``edar-rl finetune`` with ``method=self_imitation``
and ``method=awr`` on that same buffer, and every agent evaluated on the **same**
evaluation episodes (goals ``0 .. eval_episodes - 1``, seeds ``1000 + i``, deterministic
sampling: ``Z_0 = 0``). Writes ``bench_finetune.json`` and ``bench_finetune.md`` under ``--out``.

Run::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_finetune.py --work-dir /tmp/bench_ft
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_finetune.py --agent-dir runs/demo/policy_latent/agent \\
        --data-dir runs/demo/data --work-dir /tmp/bench_ft     # an existing agent and its demos
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_finetune.py --quick   # smoke run (toy sizes)

Every stage reuses its output in ``--work-dir`` (a rerun resumes); the numbers are the
evaluation's, nothing is timed except the wall clock of each stage.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edar_rl.cli import main as cli  # noqa: E402

logger = logging.getLogger("bench_finetune")


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def _run(args: list[str]) -> None:
    logger.info("edar-rl %s", " ".join(args))
    if cli(args) != 0:
        raise RuntimeError(f"edar-rl {' '.join(args)} failed")


def starting_agent(a: argparse.Namespace, work: Path) -> tuple[Path, Path]:
    """``(agent_dir, data_dir)``: the given ones, or a small pipeline trained in ``work``."""
    if a.agent_dir:
        if not a.data_dir:
            raise SystemExit("--agent-dir needs --data-dir (the demonstrations it was trained on).")
        return Path(a.agent_dir), Path(a.data_dir)
    data, edar, pol = work / "data", work / "edar", work / "policy"
    tasks = "[" + ",".join(a.tasks) + "]"
    if not (data / "meta.json").exists():
        _run(["collect", f"tasks={tasks}", f"episodes_per_task={a.demos}", f"out_dir={data}", "render=false",
              f"num_workers={a.workers}", "progress=false"])
    if not (edar / "edar" / "model.safetensors").exists():
        _run(["train-edar", f"data.dir={data}", f"out_dir={edar}", f"optim.steps={a.edar_steps}",
              f"data.chunk_size={a.chunk_size}", f"model={a.preset}", "logger.progress=false",
              "logger.tensorboard=false"])
    if not (pol / "agent" / "model.safetensors").exists():
        _run(["train-policy", f"data.dir={data}", f"edar_dir={edar}/edar", f"out_dir={pol}",
              f"policy_optim.steps={a.policy_steps}", f"data.chunk_size={a.chunk_size}", f"policy={a.preset}",
              f"policy.n_exec={a.n_exec}", "logger.progress=false", "logger.tensorboard=false"])
    return pol / "agent", data


def evaluate(agent_dir: Path, out: Path, a: argparse.Namespace) -> dict:
    from omegaconf import OmegaConf

    from edar_rl.recipes import evaluate as ev

    cfg = OmegaConf.create({"agent_dir": str(agent_dir), "tasks": list(a.tasks), "episodes_per_task": a.eval_episodes,
                            "seed": 1000, "max_episode_steps": a.max_steps, "num_workers": a.workers,
                            "out_dir": str(out), "overwrite": False, "video_episodes": [], "progress": False})
    summary = ev.main(cfg)
    return {t: v for t, v in summary["per_task"].items()}


def markdown(result: dict) -> str:
    tasks = result["tasks"]
    lines = [
        "# Fine-tuning from rollouts: starting vs fine-tuned latent policy",
        "",
        f"Machine: {result['machine']}; 1-min load average {result['load_before']:.1f} before, "
        f"{result['load_after']:.1f} after (shared machine). Command: `{result['command']}`.",
        "",
        f"Starting agent: {result['starting_agent']}. Rollouts: {result['rollout_episodes']} episodes per task "
        f"(ExplorationType.RANDOM, goals from {result['episode_offset']}), "
        f"{result['rollout_successes']} successful. Fine-tuning: {result['finetune_steps']} steps, batch "
        f"{result['batch_size']}, lr {result.get('lr', 1e-4):g}, demo_ratio {result['demo_ratio']}. "
        f"Evaluation: {result['eval_episodes']} episodes "
        f"per task (goals 0..{result['eval_episodes'] - 1}, seeds 1000+i, deterministic sampling), success at any "
        f"step within {result['max_steps']} env steps, the same episodes for every row.",
        "",
        "| agent | " + " | ".join(tasks) + " | mean |",
        "|---|" + "---:|" * (len(tasks) + 1),
    ]
    for name, per_task in result["success"].items():
        rates = [per_task[t]["success_rate"] for t in tasks]
        lines.append(f"| {name} | " + " | ".join(f"{100 * r:.0f}%" for r in rates)
                     + f" | {100 * sum(rates) / len(rates):.1f}% |")
    lines += ["", "Wall time per stage (s): " + ", ".join(f"{k} {v:.0f}" for k, v in result["seconds"].items()), ""]
    if result.get("notes"):
        lines += [f"- {n}" for n in result["notes"]] + [""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work-dir", default="/tmp/bench_finetune")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "finetune"))
    p.add_argument("--agent-dir", default=None)
    p.add_argument("--data-dir", default=None)
    p.add_argument("--tasks", nargs="+", default=["reach-v3", "button-press-topdown-v3"])
    p.add_argument("--demos", type=int, default=10, help="scripted demos per task (own agent only)")
    p.add_argument("--edar-steps", type=int, default=600)
    p.add_argument("--policy-steps", type=int, default=800)
    p.add_argument("--preset", default="cpu_small")
    p.add_argument("--chunk-size", type=int, default=16)
    p.add_argument("--n-exec", type=int, default=8)
    p.add_argument("--rollout-episodes", type=int, default=10)
    p.add_argument("--episode-offset", type=int, default=100)
    p.add_argument("--finetune-steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-4, help="fine-tuning learning rate (cosine to 1e-5)")
    p.add_argument("--demo-ratio", type=float, default=0.5)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--methods", nargs="+", default=["self_imitation", "awr"])
    p.add_argument("--name", default="bench_finetune", help="stem of the result files")
    p.add_argument("--quick", action="store_true", help="toy sizes (a smoke run: the numbers mean nothing)")
    p.add_argument("--render", default=None, help="only rewrite the .md of an existing result .json")
    a = p.parse_args(argv)
    if a.render:
        src = Path(a.render)
        src.with_suffix(".md").write_text(markdown(json.loads(src.read_text())))
        return 0
    if a.quick:
        a.tasks, a.demos, a.edar_steps, a.policy_steps = ["reach-v3"], 2, 10, 10
        a.preset, a.chunk_size, a.n_exec = "cpu_tiny", 8, 4
        a.rollout_episodes, a.finetune_steps, a.batch_size, a.eval_episodes, a.max_steps = 2, 6, 16, 2, 24
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    import torch

    work = Path(a.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    load_before = _load()
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    agent_dir, data_dir = starting_agent(a, work)
    seconds["starting agent"] = time.perf_counter() - t0

    success: dict[str, dict] = {}
    t = time.perf_counter()
    success["start"] = evaluate(agent_dir, work / "eval_start", a)
    seconds["eval start"] = time.perf_counter() - t
    rollouts = work / "rollouts"
    tasks = "[" + ",".join(a.tasks) + "]"
    summaries = {}
    for method in a.methods:
        t = time.perf_counter()
        run = work / f"finetune_{method}"
        _run(["finetune", f"agent_dir={agent_dir}", f"data.dir={data_dir}", f"out_dir={run}", f"method={method}",
              f"rollouts.dir={rollouts}", f"rollouts.tasks={tasks}", f"rollouts.episodes_per_task={a.rollout_episodes}",
              f"rollouts.max_episode_steps={a.max_steps}", f"rollouts.episode_offset={a.episode_offset}",
              f"optim.steps={a.finetune_steps}", f"optim.batch_size={a.batch_size}", f"optim.lr={a.lr}",
              f"demo_ratio={a.demo_ratio}",
              "eval.enabled=false", "logger.progress=false", f"logger.log_every={max(a.finetune_steps // 10, 1)}",
              f"logger.checkpoint_every={max(a.finetune_steps // 2, 1)}"])
        summaries[method] = json.loads((run / "summary.json").read_text())
        seconds[f"finetune {method}"] = time.perf_counter() - t
        t = time.perf_counter()
        success[method] = evaluate(run / "agent", work / f"eval_{method}", a)
        seconds[f"eval {method}"] = time.perf_counter() - t
    first = next(iter(summaries.values()))
    notes = []
    if first["train_transitions"] == 0 and "self_imitation" in summaries:
        notes.append("No rollout episode succeeded: self-imitation had nothing to imitate (demos only).")
    result = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs; torch {torch.__version__}; "
                   f"{torch.get_num_threads()} torch threads",
        "command": "MUJOCO_GL=egl .venv/bin/python benchmarks/bench_finetune.py " + " ".join(argv or sys.argv[1:]),
        "starting_agent": str(agent_dir) if a.agent_dir else
        (f"trained here: {a.demos} scripted demos/task, EDAR {a.edar_steps} steps, latent policy "
         f"{a.policy_steps} steps, preset {a.preset}, chunk {a.chunk_size}, n_exec {a.n_exec}"),
        "tasks": list(a.tasks),
        "rollout_episodes": a.rollout_episodes,
        "episode_offset": a.episode_offset,
        "rollout_successes": {t: f"{v['successes']}/{v['episodes']}" for t, v in first["rollouts"].items()},
        "finetune_steps": a.finetune_steps,
        "batch_size": a.batch_size,
        "lr": a.lr,
        "demo_ratio": a.demo_ratio,
        "eval_episodes": a.eval_episodes,
        "max_steps": a.max_steps,
        "success": success,
        "finetune_summaries": summaries,
        "seconds": seconds,
        "load_before": load_before,
        "load_after": _load(),
        "notes": notes,
    }
    name = f"{a.name}_quick" if a.quick else a.name
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    (out / f"{name}.md").write_text(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
