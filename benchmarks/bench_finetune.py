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

``--rl`` runs the online-RL comparison of issue 17 instead, per task and seed at the same budget of
env steps: latent SAC on the flow policy's noise (DSRL) and on Z, self-imitation and AWR on rollouts
worth that budget, and SAC from scratch on raw actions; success against env steps on the same
evaluation episodes; writes ``bench_finetune_rl.{json,md,png}``::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_finetune.py --rl --work-dir /tmp/bench_ft_rl \
        --seeds 0 1 2 --env-steps 50000 --jobs 2 --workers 1   # the full run: 3 tasks x 3 seeds x 5 methods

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
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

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

    from edar_rl.cli import recipe_main

    cfg = OmegaConf.create({"agent_dir": str(agent_dir), "tasks": list(a.tasks), "episodes_per_task": a.eval_episodes,
                            "seed": 1000, "max_episode_steps": a.max_steps, "num_workers": a.workers,
                            "out_dir": str(out), "overwrite": False, "video_episodes": [], "progress": False})
    summary = recipe_main("evaluate")(cfg)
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


# ----------------------------------------------------------------------------------------------
# --rl: online RL against the rollout-buffer methods, success against env steps (issue 17)
# ----------------------------------------------------------------------------------------------
#: The rows of the --rl comparison, in table order.
RL_METHODS = {
    "latent_sac_noise": "latent SAC on the noise z0 (DSRL)",
    "latent_sac_latent": "latent SAC on Z (residual)",
    "self_imitation": "self-imitation (rollouts + demos)",
    "awr": "AWR (rollouts + demos)",
    "sac_raw": "SAC from scratch, raw actions",
}
#: How --rl picks its tasks (``--tasks auto``, the default): from the starting agent's own evaluation.
RL_TASK_BAND = (0.1, 0.6)
RL_TASK_RATIONALE = (
    "Starting agent: the comparison's EDAR cell at the reduced budget (compare_metaworld.py, sim_state, 10 MT50 "
    "tasks x 20 scripted demos, EDAR 600 steps, policy 1000 steps; trained here with the comparison's code), "
    "because it is the one with three tasks in the 10-60% band: in the stored reduced run "
    "(benchmarks/results/compare/sim_state_reduced, 2 seeds x 5 episodes) reach 60/60%, shelf-place 20/40%, push "
    "0/40%, while at the default budget only reach (30%) and shelf-place (57%) are (every other task >= 90%). "
    "The tasks are then chosen by a fixed rule on the starting agent's own 10-episode evaluation (500-step "
    "horizon), before any RL: the three whose success is in [10%, 60%], nearest to 35% (the middle of the band), "
    "ties in the order of the evaluation's per-task table (alphabetical)."
)


def pick_tasks(start: dict[str, float], *, count: int = 3, band: tuple[float, float] = RL_TASK_BAND) -> list[str]:
    """The ``count`` tasks whose starting success lies in ``band``, nearest to its middle (ties: given order)."""
    mid = sum(band) / 2
    inside = [t for t, v in start.items() if band[0] <= v <= band[1]]
    if len(inside) < count:
        raise SystemExit(f"only {len(inside)} tasks start in {band}: {start}; pass --tasks explicitly.")
    order = {t: i for i, t in enumerate(start)}
    # rounded: success rates are multiples of 1/episodes, ties must not depend on float error
    return sorted(inside, key=lambda t: (round(abs(start[t] - mid), 6), order[t]))[:count]


def comparison_agent(a: argparse.Namespace, work: Path) -> tuple[Path, Path, dict]:
    """The comparison's EDAR cell (``--agent-scale``) trained with the comparison's own code, and its evaluation."""
    from benchmarks.compare_metaworld import run_comparison

    over = {"reduced": (["optim.steps=600"], ["policy_optim.steps=1000"]), "default": ([], [])}[a.agent_scale]
    data = work / "start" / "data"
    res = run_comparison(out=work / "start", setting="sim_state", seeds=[a.agent_seed], variants=["edar"],
                         scale="default", episodes_per_task=a.eval_episodes, eval_workers=a.workers, jobs=1,
                         floor=None, edar_overrides=over[0], policy_overrides=over[1],
                         data_dir=data if (data / "meta.json").exists() else None)  # a rerun keeps its demos
    cell = work / "start" / "cells" / "edar" / f"seed{a.agent_seed}"
    return cell / "policy" / "agent", work / "start" / "data", res["cells"][0]["per_task"]


def _sac_run(a: argparse.Namespace, agent, task: str, method: str, seed: int, run: Path) -> dict:
    from edar_rl.finetune.latent_sac import train_metaworld_sac

    space = {"latent_sac_noise": "noise", "latent_sac_latent": "latent", "sac_raw": "raw"}[method]
    # SAC from scratch gets the usual one update per env step; the latent runs utd_ratio per chunk (fewer per env step)
    utd = a.raw_utd if space == "raw" else a.utd
    return train_metaworld_sac(task, out_dir=run, agent=None if space == "raw" else agent, action_space=space,
                               env_steps=a.env_steps, eval_episodes=a.eval_episodes, eval_every=a.eval_every,
                               checkpoint_every=a.eval_every, max_episode_steps=a.max_steps,
                               episode_offset=a.episode_offset, utd_ratio=utd, batch_size=a.sac_batch,
                               hidden=a.sac_hidden, seed=seed, learning_starts=a.learning_starts)


def _rollout_run(a: argparse.Namespace, agent_dir: Path, data_dir: Path, task: str, method: str, seed: int,
                 run: Path, start: float, episode_len: float) -> dict:
    """Self-imitation / AWR on rollouts worth about ``--env-steps`` env steps, one point.

    ``collect_rollouts`` stores whole episodes: as many as the budget holds at the starting policy's
    mean episode length ``episode_len`` (its deterministic evaluation); the report gives the env steps
    they really took.
    """
    import math

    from edar_rl.finetune import load_rollout_buffer

    episodes = max(1, math.ceil(a.env_steps / max(episode_len, 1.0)))
    # self-imitation and AWR of one seed share its rollouts
    rollouts = run.parent.parent / f"rollouts_seed{seed}"
    t0 = time.perf_counter()
    _run(["finetune", f"agent_dir={agent_dir}", f"data.dir={data_dir}", f"out_dir={run}", f"method={method}",
          f"seed={seed}", f"rollouts.dir={rollouts}", f"rollouts.tasks=[{task}]", f"rollouts.seed={seed}",
          f"rollouts.episodes_per_task={episodes}", f"rollouts.max_episode_steps={a.max_steps}",
          f"rollouts.episode_offset={a.episode_offset}", f"optim.steps={a.finetune_steps}",
          f"optim.batch_size={a.batch_size}", f"optim.lr={a.lr}", f"demo_ratio={a.demo_ratio}", "eval.enabled=false",
          "logger.progress=false", f"logger.log_every={max(a.finetune_steps // 10, 1)}",
          f"logger.checkpoint_every={max(a.finetune_steps // 2, 1)}"])
    buffer, _ = load_rollout_buffer(rollouts)
    env_steps = int(buffer[:].get(("next", "edar", "executed_steps")).sum())
    b = argparse.Namespace(**{**vars(a), "tasks": [task]})
    final = evaluate(run / "agent", run / "eval", b)[task]["success_rate"]
    return {"env_steps": env_steps, "rollout_episodes": episodes,
            "evals": [{"env_steps": 0, "success_rate": start}, {"env_steps": env_steps, "success_rate": final}],
            "wall_s": time.perf_counter() - t0}


def _run_dir(work: Path, task: str, method: str, seed: int) -> Path:
    return work / "rl" / task / method / f"seed{seed}"


def _depends_on(method: str, methods: Sequence[str]) -> list[str]:
    """The runs of the same task and seed that ``method`` must wait for.

    Self-imitation and AWR read the starting policy's evaluation (success, mean episode length)
    from the noise run's record at env step 0, and AWR reuses the rollouts self-imitation collects
    (one rollout folder per task and seed): run in parallel, they would race on it.
    """
    needs = {"self_imitation": ["latent_sac_noise"], "awr": ["latent_sac_noise", "self_imitation"]}
    return [m for m in needs.get(method, []) if m in methods]


def rl_run(a: argparse.Namespace, agent_dir: Path, data_dir: Path, task: str, method: str, seed: int, work: Path,
           agent=None) -> dict:
    """One (task, method, seed) run of the --rl comparison; its record is written to ``bench_run.json``.

    Top-level (picklable) so that ``--jobs`` can run it in a spawned process; a finished run is read back.
    """
    run = _run_dir(work, task, method, seed)
    done = run / "bench_run.json"
    if done.exists():
        return json.loads(done.read_text())
    if method in ("self_imitation", "awr"):
        # the starting policy's evaluation: the noise run's at env step 0 (a = 0 is z_0 = 0)
        noise = _run_dir(work, task, "latent_sac_noise", seed) / "bench_run.json"
        first = json.loads(noise.read_text())["evals"][0] if noise.exists() else {}
        start, length = first.get("success_rate"), first.get("env_steps_mean", a.max_steps)
        if start is None:
            b = argparse.Namespace(**{**vars(a), "tasks": [task]})
            start = evaluate(agent_dir, work / "rl" / task / "eval_start", b)[task]["success_rate"]
        record = _rollout_run(a, agent_dir, data_dir, task, method, seed, run, start, length)
    else:
        if agent is None and method != "sac_raw":
            from edar_rl.agent import Agent

            agent = Agent.from_pretrained(agent_dir)
        s = _sac_run(a, agent, task, method, seed, run)
        record = {"env_steps": s["env_steps"], "updates": s["updates"], "evals": s["evals"], "wall_s": s["wall_s"]}
    record["load_after"] = _load()
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps(record, indent=2))
    return record


def _run_all(a: argparse.Namespace, agent_dir: Path, data_dir: Path, work: Path) -> None:
    """Every (task, method, seed) run not finished yet: in order, or ``--jobs`` at a time in spawned processes.

    The records do not depend on the schedule: each run is seeded on its own, and the runs that
    read another's output (:func:`_depends_on`) start only once it is written.
    """
    todo = [(t, m, s) for t in a.tasks for m in a.rl_methods for s in a.seeds
            if not (_run_dir(work, t, m, s) / "bench_run.json").exists()]
    if a.jobs <= 1 or len(todo) <= 1:
        from edar_rl.agent import Agent

        agent = Agent.from_pretrained(agent_dir)
        for task, method, seed in tqdm(todo, desc="runs", unit="run", disable=not todo):
            rl_run(a, agent_dir, data_dir, task, method, seed, work, agent=agent)
        return
    from concurrent.futures import FIRST_COMPLETED, wait

    from edar_rl.child_processes import spawn_process_pool

    pending, running = list(todo), {}
    finished = {(t, m, s) for t in a.tasks for m in a.rl_methods for s in a.seeds} - set(todo)
    with spawn_process_pool(a.jobs) as pool, \
            tqdm(total=len(todo), desc=f"runs ({a.jobs} jobs)", unit="run") as bar:
        while pending or running:
            ready = [i for i in pending if all((i[0], m, i[2]) in finished for m in _depends_on(i[1], a.rl_methods))]
            for item in ready:
                if len(running) >= a.jobs:
                    break
                pending.remove(item)
                running[pool.submit(rl_run, a, agent_dir, data_dir, *item, work)] = item
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                item = running.pop(fut)
                fut.result()
                finished.add(item)
                bar.set_postfix_str("{} {} seed {}".format(*item))
                bar.update()


def _scalar_log(run: Path, name: str) -> list[tuple[int, float]]:
    """``(env step, value)`` rows of one of a SAC run's CSV scalars (``logs/scalars/train/<name>.csv``)."""
    path = run / "logs" / "scalars" / "train" / f"{name}.csv"
    if not path.exists():
        return []
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    return [(int(float(r[0])), float(r[1])) for r in rows if r[0][:1].isdigit()]


def sac_diagnostics(run: Path) -> dict:
    """What a SAC run's own logs say about where it stands at its end (read after the run, nothing re-run).

    ``alpha`` and ``entropy`` (of the stochastic actor's sampled actions, nats, against the target
    ``-A``), from the last update, say how far the temperature has come down, i.e. whether the
    actor still explores near-uniformly; ``train_success_*`` is the success of the training
    episodes (stochastic actor) in the first and last quarter of them, beside the deterministic
    evaluation.
    """
    out: dict = {}
    summary, actor = run / "summary.json", run / "actor" / "config.json"
    last = json.loads(summary.read_text()).get("train", {}) if summary.exists() else {}  # the last update's losses
    for name in ("alpha", "entropy", "loss_qvalue"):
        if name in last:
            out[f"{name}_final"] = last[name]
    episodes = [v for _, v in _scalar_log(run, "episode_success")]
    if len(episodes) >= 4:
        q = len(episodes) // 4
        out["train_episodes"] = len(episodes)
        out["train_success_first_quarter"] = sum(episodes[:q]) / q
        out["train_success_last_quarter"] = sum(episodes[-q:]) / q
    if summary.exists() and actor.exists():
        target = json.loads(summary.read_text())["config"]["target_entropy"]
        dim = len(json.loads(actor.read_text())["config"]["high"])
        out["action_dim"] = dim
        out["target_entropy"] = -float(dim) if target == "auto" else float(target)  # SACLoss's "auto": -A
    return out


def rl_comparison(a: argparse.Namespace, work: Path) -> dict:
    import statistics

    t0 = time.perf_counter()
    if a.agent_dir:
        agent_dir, data_dir, start_eval = Path(a.agent_dir), Path(a.data_dir), {}
    else:
        agent_dir, data_dir, start_eval = comparison_agent(a, work)
    if a.tasks == ["auto"]:
        if not start_eval:
            raise SystemExit("--tasks auto needs the comparison's starting agent (no --agent-dir) or explicit tasks.")
        a.tasks = pick_tasks(start_eval)
        logger.info("tasks (starting success in %s, nearest its middle): %s", RL_TASK_BAND, a.tasks)
    seconds = {"starting agent": time.perf_counter() - t0}
    _run_all(a, agent_dir, data_dir, work)
    runs: dict[str, dict[str, dict[str, dict]]] = {}
    for task in a.tasks:
        for method in a.rl_methods:
            for seed in a.seeds:
                record = json.loads((_run_dir(work, task, method, seed) / "bench_run.json").read_text())
                if method not in ("self_imitation", "awr"):
                    record["diagnostics"] = sac_diagnostics(_run_dir(work, task, method, seed))
                runs.setdefault(task, {}).setdefault(method, {})[str(seed)] = record
                logger.info("%s %s seed %d: %s -> %s (%d env steps)", task, method, seed,
                            record["evals"][0]["success_rate"], record["evals"][-1]["success_rate"],
                            record["env_steps"])
    table: dict[str, dict[str, dict]] = {}
    for task, per_method in runs.items():
        for method, per_seed in per_method.items():
            starts = [r["evals"][0]["success_rate"] for r in per_seed.values()]
            finals = [r["evals"][-1]["success_rate"] for r in per_seed.values()]
            table.setdefault(task, {})[method] = {
                "start": statistics.fmean(starts), "final": statistics.fmean(finals),
                "final_std": statistics.stdev(finals) if len(finals) > 1 else 0.0, "seeds": len(finals),
                "env_steps": statistics.fmean(r["env_steps"] for r in per_seed.values()),
                "wall_s": statistics.fmean(r["wall_s"] for r in per_seed.values()),
            }
    seconds["total"] = time.perf_counter() - t0
    return {"runs": runs, "table": table, "start_eval_500_steps": start_eval, "seconds": seconds}


def rl_markdown(result: dict) -> str:
    s = result["settings"]
    # a rerun that only reads finished runs writes the report again: its load is not the runs' load
    loads = [r["load_after"] for pm in result["runs"].values() for ps in pm.values() for r in ps.values()
             if "load_after" in r]
    run_load = f"; the runs ended at 1-min load {min(loads):.1f}-{max(loads):.1f}" if loads else ""
    lines = [
        "# Online RL in EDAR's latent space vs rollout fine-tuning vs SAC from scratch (issue 17)", "",
        f"Machine: {result['machine']}; 1-min load average {result['load_before']:.1f} before, "
        f"{result['load_after']:.1f} after this command{run_load} (shared machine: wall times are not idle-machine "
        f"numbers). Command: `{result['command']}`.", "",
        result["task_rationale"], "",
        *([f"Starting agent's success per task (its 10-episode evaluation): "
           + ", ".join(f"{t} {100 * v:.0f}%" for t, v in result["start_eval_500_steps"].items())
           + f"; tasks run: {', '.join(s['tasks'])}.", ""] if result.get("start_eval_500_steps") else []),
        f"Budget: {s['env_steps']} env steps per run, seeds {s['seeds']}. Evaluation: {s['eval_episodes']} episodes "
        f"(goals 0..{s['eval_episodes'] - 1}, seeds 1000+i, deterministic), success at any step within "
        f"{s['max_steps']} env steps (success ends an episode); training on goals {s['episode_offset']}+. "
        f"SAC: batch {s['sac_batch']}, hidden {s['sac_hidden']}x3, {s['utd']} updates per chunk (latent), "
        f"{s['raw_utd']} per env step (raw). Self-imitation / AWR: rollouts of whole episodes, as many as the budget holds "
        "at the starting policy's mean episode length, "
        f"{s['finetune_steps']} fine-tuning steps, demo_ratio {s['demo_ratio']} (one point at the rollouts' env "
        "steps).", "",
        "| task | method | start | final | env steps | wall (s) |", "|---|---|---:|---:|---:|---:|",
    ]
    means: dict[str, list[tuple[float, float]]] = {}
    for task, per_method in result["table"].items():
        for method, r in per_method.items():
            pm = f" ± {100 * r['final_std']:.0f}" if r["seeds"] > 1 else ""
            lines.append(f"| {task} | {RL_METHODS.get(method, method)} | {100 * r['start']:.0f}% | "
                         f"{100 * r['final']:.0f}%{pm} | {r['env_steps']:.0f} | {r['wall_s']:.0f} |")
            means.setdefault(method, []).append((r["start"], r["final"]))
    lines += ["", "| method | mean start | mean final | change (points) |", "|---|---:|---:|---:|"]
    for method, pairs in means.items():
        st, fi = sum(p[0] for p in pairs) / len(pairs), sum(p[1] for p in pairs) / len(pairs)
        lines.append(f"| {RL_METHODS.get(method, method)} | {100 * st:.1f}% | {100 * fi:.1f}% | {100 * (fi - st):+.1f} |")
    raw = means.get("sac_raw")
    raw_final = sum(p[1] for p in raw) / len(raw) if raw else None
    lines += ["", "Issue 17's target: +25 points of mean success over the tasks, and above SAC from scratch at the "
              "same env steps."]
    for method in ("latent_sac_noise", "latent_sac_latent"):
        if method in means:
            pairs = means[method]
            st, fi = sum(p[0] for p in pairs) / len(pairs), sum(p[1] for p in pairs) / len(pairs)
            verdict = "met" if 100 * (fi - st) >= 25 and (raw_final is None or fi > raw_final) else "not met"
            vs_raw = f", {100 * (fi - raw_final):+.1f} vs SAC from scratch" if raw_final is not None else ""
            lines.append(f"- {RL_METHODS[method]}: {100 * (fi - st):+.1f} points{vs_raw}: **{verdict}** "
                         f"at {s['env_steps']} env steps.")
    diag = [(task, m, r["diagnostics"]) for task, per_method in result["runs"].items()
            for m, per_seed in per_method.items() for r in per_seed.values() if r.get("diagnostics")]
    if diag:
        lines += ["", "Where the SAC runs stand at their end (their own logs, mean over tasks and seeds): the "
                  "temperature, the stochastic actor's entropy against SACLoss's target (-A), and the success of the training "
                  "episodes (stochastic actor) in their first and last quarter.", "",
                  "| method | A | alpha | entropy (target) | critic loss | train success, first -> last quarter |",
                  "|---|---:|---:|---:|---:|---:|"]
        for method in RL_METHODS:
            ds = [d for _, m, d in diag if m == method and "alpha_final" in d]
            if not ds:
                continue

            def mean(key, ds=ds):
                vals = [d[key] for d in ds if key in d]
                return sum(vals) / len(vals) if vals else float("nan")

            lines.append(f"| {RL_METHODS[method]} | {ds[0].get('action_dim', '?')} | {mean('alpha_final'):.3f} | "
                         f"{mean('entropy_final'):.1f} ({mean('target_entropy'):.0f}) | "
                         f"{mean('loss_qvalue_final'):.3g} | "
                         f"{100 * mean('train_success_first_quarter'):.0f}% -> "
                         f"{100 * mean('train_success_last_quarter'):.0f}% |")
    lines += ["", "Curves: `" + result["png"] + "`.", ""]
    if result.get("notes"):
        lines += [f"- {n}" for n in result["notes"]] + [""]
    return "\n".join(lines)


def rl_plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(result["runs"])
    colors = {m: f"C{i}" for i, m in enumerate(RL_METHODS)}  # one colour per method in every panel
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(7.0, 5 * len(tasks)), 4.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for method, per_seed in result["runs"][task].items():
            label, color = RL_METHODS.get(method, method), colors.get(method)
            curves = [r["evals"] for r in per_seed.values()]
            if method in ("self_imitation", "awr"):
                xs = [c[-1]["env_steps"] for c in curves]
                ys = [100 * c[-1]["success_rate"] for c in curves]
                ax.scatter(xs, ys, label=label, marker="s" if method == "awr" else "D", color=color, zorder=3)
                continue
            n = min(len(c) for c in curves)
            xs = [sum(c[i]["env_steps"] for c in curves) / len(curves) for i in range(n)]
            ys = [[100 * c[i]["success_rate"] for c in curves] for i in range(n)]
            mean = [sum(y) / len(y) for y in ys]
            ax.plot(xs, mean, label=label, marker=".", color=color)
            if len(curves) > 1:  # the band: min to max over seeds
                ax.fill_between(xs, [min(y) for y in ys], [max(y) for y in ys], alpha=0.15, color=color)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=8)
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work-dir", default="/tmp/bench_finetune")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "finetune"))
    p.add_argument("--agent-dir", default=None)
    p.add_argument("--data-dir", default=None)
    p.add_argument("--tasks", nargs="+", default=None,
                   help="default: reach-v3 button-press-topdown-v3 (with --rl: auto, see pick_tasks)")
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
    p.add_argument("--render", default=None, help="only rewrite the .md (and an --rl result's .png) of a result .json")
    rl = p.add_argument_group("--rl: online RL against the rollout methods (issue 17)")
    rl.add_argument("--rl", action="store_true", help="run the online-RL comparison (default --tasks auto)")
    rl.add_argument("--rl-methods", nargs="+", default=list(RL_METHODS), choices=list(RL_METHODS))
    rl.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    rl.add_argument("--env-steps", type=int, default=50_000, help="env steps per run (rollouts worth as much)")
    rl.add_argument("--eval-every", type=int, default=5_000)
    rl.add_argument("--agent-scale", choices=("reduced", "default"), default="reduced",
                    help="the comparison's EDAR cell the runs start from (without --agent-dir)")
    rl.add_argument("--agent-seed", type=int, default=0)
    rl.add_argument("--jobs", type=int, default=1,
                    help="runs at once (spawned processes; give each one torch thread: OMP_NUM_THREADS=1)")
    rl.add_argument("--utd", type=int, default=4, help="SAC updates per chunk (latent runs)")
    rl.add_argument("--raw-utd", type=int, default=1, help="SAC updates per env step (raw-action run)")
    rl.add_argument("--sac-batch", type=int, default=256)
    rl.add_argument("--sac-hidden", type=int, default=256)
    rl.add_argument("--learning-starts", type=int, default=256, help="transitions before the first SAC update")
    a = p.parse_args(argv)
    if a.render:
        src = Path(a.render)
        data = json.loads(src.read_text())
        if "runs" in data:  # an --rl result: the curves are redrawn too
            rl_plot(data, src.with_suffix(".png"))
        src.with_suffix(".md").write_text(rl_markdown(data) if "runs" in data else markdown(data))
        return 0
    if a.rl:
        return _main_rl(a, argv)
    a.tasks = a.tasks or ["reach-v3", "button-press-topdown-v3"]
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


def _main_rl(a: argparse.Namespace, argv: list[str] | None) -> int:
    import torch

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if a.agent_dir and not a.data_dir:
        raise SystemExit("--agent-dir needs --data-dir (the demonstrations it was trained on: SI/AWR mix them in).")
    a.tasks = a.tasks or ["auto"]
    auto = a.tasks == ["auto"]
    work, out = Path(a.work_dir), Path(a.out)
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    load_before = _load()
    result = rl_comparison(a, work)
    name = a.name if a.name != "bench_finetune" else "bench_finetune_rl"
    result.update({
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs; torch {torch.__version__}; "
                   f"{torch.get_num_threads()} torch threads",
        "command": "OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/bench_finetune.py "
                   + " ".join(argv or sys.argv[1:]),
        "task_rationale": (RL_TASK_RATIONALE if not a.agent_dir else f"Starting agent: {a.agent_dir} (given).")
        + ("" if auto else f" This run's tasks were given with --tasks: {', '.join(a.tasks)}."),
        "settings": {k: getattr(a, k) for k in ("tasks", "seeds", "env_steps", "eval_every", "eval_episodes",
                                                 "max_steps", "episode_offset", "utd", "raw_utd", "sac_batch",
                                                 "sac_hidden", "learning_starts", "finetune_steps", "batch_size",
                                                 "lr", "demo_ratio", "rl_methods", "agent_scale", "agent_seed")},
        "load_before": load_before, "load_after": _load(), "png": f"{name}.png",
    })
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    rl_plot(result, out / f"{name}.png")
    (out / f"{name}.md").write_text(rl_markdown(result))
    print(rl_markdown(result))
    return 0


if __name__ == "__main__":
    # Run through the importable module so that --jobs' spawned workers unpickle `benchmarks.bench_finetune.*`.
    from benchmarks import bench_finetune as _self

    raise SystemExit(_self.main())
