"""Controlled comparison on LIBERO: the paper's Table "Comparison on LIBERO" at CPU scale (issue 31, item 2).

The Meta-World harness's protocol (:mod:`benchmarks.compare_metaworld`: its rows, cells, resume, paired
intervals), on LIBERO. Every row sees the same scripted demonstrations (``edar-rl collect benchmark=libero``'s
expert, collected once, collection seed 0), the same context (``--setting``), the same policy backbone
(``policy=cpu_small``: 128 wide x 4 blocks, adaLN conditioning), the same training budget and the same
evaluation episodes: episode ``i`` of a task starts from the suite's fixed initial state ``i`` (the protocol
OpenVLA, SmolVLA and the paper report, :mod:`edar_rl.eval.libero`; 10 no-op settle steps, the suite's step
limit, the task's own success predicate). The demonstrations start from initial states
``FIRST_DEMO_INIT_STATE`` (25) onwards, so no evaluated initial state is one a demonstration started from.
Training seeds vary the initialisation and the minibatch order only.

Rows (``--variants``; default ``raw_chunk action_only edar no_future mlp``): raw action chunks (the paper's
SmolVLA row), action-only latents (its SmolVLA-VAE row), EDAR, EDAR without future prediction (lambda = 0;
the paper's ablation (b)), and the MLP chunked-BC peer (no paper row); :data:`benchmarks.compare_metaworld.VARIANTS`
has the other ablations.

**Settings** (``--setting``):

* ``sim_state`` (default): LIBERO's fixed-size privileged observation (``context=libero_state``; 50 values:
  the robot, and per BDDL goal predicate the object's pose and its target; the layout is in
  :mod:`edar_rl.envs.libs.libero_state`), collected and evaluated without rendering. **A named departure from
  the paper**, whose policies see the agentview and wrist views: on 2 CPU cores, rendering two 128-px views
  costs most of an episode (collection ~2.2 env steps/s with both views, RESULTS.md section 8b).
* ``images``: the agentview + wrist views at 128 px through the frozen ImageNet EfficientNet-Lite0
  (``context=images``, its cameras and size taken from the dataset), as the paper's setting is.

The paper's numbers are printed beside ours, labelled as theirs: SmolVLA backbone, 100k steps, the
HuggingFace LIBERO dataset of human demonstrations, all 10 tasks x 50 initial states of every suite
(:data:`PAPER_LIBERO`, from ``edar-paper.tex``'s Table "Comparison on LIBERO" and its ablation table).

Commands::

    # the default comparison (privileged state, LIBERO-Object tasks 0-3, initial states 0 and 1, 3 seeds, the five
    # rows; about 62 min on 2 idle cores: 2 seeds took 41.7 min, RESULTS.md section 8c)
    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv-libero/bin/python benchmarks/compare_libero.py \\
        --seeds 0 1 2 --out benchmarks/results/compare_libero/sim_state
    # more of the protocol: both suites the expert covers, every task, 10 initial states each
    ... compare_libero.py --suites libero_object libero_spatial --task-ids 0 1 2 3 4 5 6 7 8 9 \\
        --episodes-per-task 10 --demos-per-task 20 --out runs/compare_libero/two_suites
    # the paper's observations (two rendered views; hours on 2 cores)
    ... compare_libero.py --setting images --out benchmarks/results/compare_libero/images
    # toy scale (what tests/benchmarks/test_compare_libero.py runs, in .venv-libero)
    ... compare_libero.py --scale toy --task-ids 0 --seeds 0 --variants raw_chunk mlp --eval-workers 0 --out /tmp/cl

Resumable as the Meta-World harness is (``cells/<variant>/seed<k>/cell.json``; interrupted training from its
``training_state``, evaluation from ``episodes.jsonl``); ``--report-only`` rebuilds the reports. Writes
``results.json``, ``results.md`` (the paper-layout table per suite, paired 95% intervals, per-task success)
and ``results.png``. There is no sanity floor here (the Meta-World harness's floor is its easy group; no LIBERO
level has been measured to set one).

**Cost of the default run** (5 rows x 3 seeds, collection included; CPU seconds of this 2-core AMD EPYC, measured
2026-12-22 with ``resource.getrusage`` beside a competing benchmark, so they are what an idle core takes):

* a state-only expert collection episode (LIBERO-Object task 0, initial states 25 and 26, both successes, 182 and 179
  frames, reset and settle steps included): **7.2 and 7.5 CPU-s**; building a task's env (once per task and worker):
  9.3 CPU-s;
* a policy evaluation episode that fails (an untrained 128 x 4 adaLN raw-chunk policy, so the whole 280-step limit
  of LIBERO-Object, 35 chunks of 8; a fresh env per episode, as the protocol's runner builds it): at most 35 CPU-s
  for the first, which also paid the one-time LIBERO import; the second had taken 25 CPU-s when the measurement was
  stopped; about 30 CPU-s taken for the estimate below. A successful episode ends earlier and costs less;
* training (stage 1 3000 steps, stage 2 1500 steps at batch 64, the 128 x 4 adaLN backbone): not measured here;
  estimated from the Meta-World cells' idle figures at 6000 / 2500 steps (RESULTS.md section 7b) scaled by the
  steps, about 98 core-minutes for the 15 cells, ~49 min with ``--jobs 2``;
* **measured** (RESULTS.md section 8c, 2 seeds, idle): 41.7 min wall, 79.7 CPU-min; collection 2.3 min, per cell
  stage 1 164-225 s, stage 2 137-138 s (latent rows) / 257-260 s (raw chunks) / 7 s (MLP), evaluation 91-144 s
  (~25 CPU-s per episode); so about 62 min for the 3 seeds. The 3 seeds measured on a slow machine (RESULTS.md
  section 8g, ``torch.mm`` at a fifth of section 3.1's rate): 135.9 min, 257 CPU-min. At that budget the MLP peer gains 25 points from a
  10 000-step stage 2 (``--policy-override policy_optim.steps=10000``, about 2.5 h for the five rows x 3 seeds);
* the estimate made before it was run, kept for the record: about 85 min — collection ~3 min (4 tasks x ~11 attempts x
  7.4 CPU-s + a build per task, 2 workers), training ~49 min, evaluation ~32 min (15 cells x 8 episodes x 30 CPU-s
  + the workers' start, 2 workers). The default's 4 tasks x 2 initial states per task are what that budget
  leaves; ``--episodes-per-task`` / ``--task-ids`` / ``--suites`` widen it (every added evaluation episode costs
  about 15 x 30 CPU-s over the 15 cells).
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make `benchmarks.` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.compare_metaworld import (  # noqa: E402 - the Meta-World harness's cell machinery, shared
    DEFAULT_VARIANTS,
    VARIANTS,
    MLPAgent,
    _plot,
    _pm,
    _Plan,
    _read,
    _read_or,
    _run_cells,
    _write,
    aggregate_cells,
    per_task_markdown,
)

__all__ = [
    "PAPER_LIBERO",
    "PAPER_ROWS",
    "SUITE_COLUMNS",
    "SCALES",
    "FIRST_DEMO_INIT_STATE",
    "run_comparison",
    "paper_layout_table",
    "comparison_markdown",
    "main",
]

logger = logging.getLogger(__name__)

#: The paper's LIBERO columns, in its order (LIBERO-Long is ``libero_10``).
SUITE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("libero_spatial", "Spatial"), ("libero_object", "Object"), ("libero_goal", "Goal"), ("libero_10", "Long"),
)

#: The paper's numbers (``edar-paper.tex``: Table "Comparison on LIBERO" and Table "Ablation study of EDAR on
#: LIBERO" (b)): SmolVLA backbone, 100k steps, human demonstrations; ``None`` where the paper gives no number.
PAPER_LIBERO: dict[str, dict[str, float | None]] = {
    "SmolVLA": {"libero_spatial": 90.0, "libero_object": 96.0, "libero_goal": 92.0, "libero_10": 71.0, "avg": 87.3},
    "SmolVLA-VAE": {"libero_spatial": 90.8, "libero_object": 97.6, "libero_goal": 92.8, "libero_10": 75.0,
                    "avg": 89.1},
    "SmolVLA-EDAR": {"libero_spatial": 94.6, "libero_object": 98.0, "libero_goal": 93.8, "libero_10": 80.6,
                     "avg": 91.8},
    "SmolVLA-EDAR w/o future pred.": {"libero_spatial": None, "libero_object": None, "libero_goal": None,
                                      "libero_10": None, "avg": 90.1},
    "SmolVLA-EDAR w/o enc. env. ctx.": {"libero_spatial": None, "libero_object": None, "libero_goal": None,
                                        "libero_10": None, "avg": 90.9},
    "SmolVLA-EDAR, single decoder": {"libero_spatial": None, "libero_object": None, "libero_goal": None,
                                     "libero_10": None, "avg": 90.2},
    "SmolVLA-EDAR, two decoders": {"libero_spatial": None, "libero_object": None, "libero_goal": None,
                                   "libero_10": None, "avg": 88.7},
}
#: Our row -> the paper's row of the same interface (the MLP peer has none).
PAPER_ROWS: dict[str, str] = {
    "raw_chunk": "SmolVLA", "action_only": "SmolVLA-VAE", "edar": "SmolVLA-EDAR",
    "no_future": "SmolVLA-EDAR w/o future pred.", "no_context": "SmolVLA-EDAR w/o enc. env. ctx.",
    "single_decoder": "SmolVLA-EDAR, single decoder", "two_decoders": "SmolVLA-EDAR, two decoders",
}

#: Demonstrations start from this initial state on (attempt ``a``: state ``(25 + a) % 50``), evaluation episodes
#: from states ``0 .. episodes_per_task - 1``: disjoint while ``episodes_per_task <= 25`` and a task needs at most 25
#: attempts.
FIRST_DEMO_INIT_STATE = 25

#: Sizes: suites and task indices (of every suite), demonstrations and evaluation episodes (initial states) per
#: task, stage-1 / stage-2 overrides (Hydra syntax), the MLP peer, the env's step limit (``None``: the suite's).
#: ``default`` keeps 5 rows x 3 seeds inside ~90 min on 2 idle cores (the module docstring's figures): the Meta-World
#: defaults' backbone with half their steps (their 6000 / 2500 alone take ~90 min there, RESULTS.md section 7b).
SCALES: dict[str, dict[str, Any]] = {
    "default": dict(
        suites=("libero_object",), task_ids=(0, 1, 2, 3), demos_per_task=10, episodes_per_task=2,
        max_episode_steps=None, collect_max_episode_steps=None, keep_failed=False,
        edar=["model=cpu_small", "optim.steps=3000", "optim.batch_size=64", "data.chunk_size=16"],
        policy=["policy=cpu_small", "policy_optim.steps=1500", "policy_optim.batch_size=64", "policy.n_exec=8",
                "data.chunk_size=16"],
        mlp_hidden=256, mlp_depth=3,
    ),
    "toy": dict(
        suites=("libero_object",), task_ids=(0,), demos_per_task=1, episodes_per_task=1,
        # an untrained policy runs to the step limit, and the expert's short episodes are kept though unfinished
        max_episode_steps=16, collect_max_episode_steps=24, keep_failed=True,
        edar=["model=cpu_tiny", "optim.steps=4", "optim.batch_size=8", "data.chunk_size=8"],
        policy=["policy=cpu_tiny", "policy_optim.steps=4", "policy_optim.batch_size=8", "policy.n_exec=4",
                "+policy.stats_samples=16", "data.chunk_size=8"],
        mlp_hidden=32, mlp_depth=2,
    ),
    "paper": dict(
        suites=("libero_object", "libero_spatial"), task_ids=None, demos_per_task=50, episodes_per_task=50,
        max_episode_steps=None, collect_max_episode_steps=None, keep_failed=False,
        edar=["model=paper", "+paper=libero"], policy=["policy=paper", "+paper=libero"],
        mlp_hidden=1024, mlp_depth=4,
    ),
}
#: The ``context=`` option of each setting.
CONTEXTS = {"sim_state": "libero_state", "images": "images"}


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (workers of the collection and the evaluation)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@dataclass(frozen=True)
class _LiberoPlan(_Plan):
    """The Meta-World plan with LIBERO's sizes, context and evaluation (``tasks``: ``"<suite>/<task_id>"``)."""

    suites: tuple[str, ...] = ()
    task_ids: tuple[int, ...] | None = None
    max_episode_steps: int | None = None

    @property
    def sizes(self) -> dict[str, Any]:
        return SCALES[self.scale]

    def context_config(self) -> str:
        return CONTEXTS[self.setting]

    def common(self, seed: int) -> list[str]:
        # images: LIBERO's two views at the LIBERO datasets' size (the context option names Meta-World's cameras)
        views = ["context.camera_names=[agentview,robot0_eye_in_hand]", "context.image_size=128"] \
            if self.setting == "images" else []
        first, *rest = super().common(seed)
        return [first, *views, *rest]

    def evaluate(self, variant: str, seed: int) -> dict[str, Any]:
        return _eval_libero_cell(self, variant, seed)


def _eval_libero_cell(plan: _LiberoPlan, variant: str, seed: int) -> dict[str, Any]:
    """Evaluate one trained cell under LIBERO's protocol; writes ``cell.json`` (suites in ``per_group``)."""
    from edar_rl.agent import AgentEnvFactory, AgentPolicyFactory
    from edar_rl.eval.libero import evaluate_libero

    cell = plan.cell_dir(variant, seed)
    agent_dir = str((cell / "policy" / "agent").resolve())
    agent_cls = MLPAgent if VARIANTS[variant].interface == "mlp" else None
    env_f = AgentEnvFactory(agent_dir, benchmark="libero", max_episode_steps=plan.max_episode_steps,
                            agent_cls=agent_cls, compile=plan.eval_compile)
    pol_f = AgentPolicyFactory(agent_dir, agent_cls=agent_cls, compile=plan.eval_compile)
    t0, c0 = time.perf_counter(), _cpu_seconds()
    summary = evaluate_libero(env_f, policy_factory=pol_f, suites=list(plan.suites),
                              num_init_states=plan.episodes_per_task,
                              task_ids=None if plan.task_ids is None else list(plan.task_ids), seed=plan.eval_seed,
                              num_workers=plan.eval_workers, out_dir=cell / "eval", progress=False)
    per_task = {t: r["success_rate"] for t, r in summary["per_task"].items()}
    record = {
        "variant": variant, "seed": seed, "per_task": per_task,
        # suites as the harness's groups: aggregate_cells and the paired intervals read them there
        "per_group": summary["per_suite"], "groups_mean": summary["suites_mean"],
        "task_mean": sum(per_task.values()) / len(per_task), "num_episodes": summary["num_episodes"],
        "errors": summary["errors"],
        "timings": {**_read_or(cell / "train_timings.json"), "eval_s": time.perf_counter() - t0,
                    "eval_cpu_s": _cpu_seconds() - c0},
    }
    _write(cell / "cell.json", record)
    return record


# ----------------------------------------------------------------------------------------------
# Reports
# ----------------------------------------------------------------------------------------------
def _paper_cell(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def paper_layout_table(agg: dict[str, dict[str, Any]], *, labels: dict[str, str] | None = None) -> str:
    """The paper's LIBERO layout: one row per variant (ours, mean ± std over seeds), columns Spatial / Object /
    Goal / Long / Avg. (suites not run: ``–``; Avg. over the suites run), then the paper's rows, labelled as theirs.

    Args:
        agg: :func:`benchmarks.compare_metaworld.aggregate_cells` of LIBERO records (suites in ``per_group``).
        labels: row names (default: :data:`benchmarks.compare_metaworld.VARIANTS`' labels).
    """
    labels = labels or {v: VARIANTS[v].label if v in VARIANTS else v for v in agg}
    run = [s for s, _ in SUITE_COLUMNS if any(s in a["per_group"] for a in agg.values())]
    head = ["| Method | " + " | ".join(t for _, t in SUITE_COLUMNS) + " | Avg. | seeds |",
            "|---|" + "---:|" * (len(SUITE_COLUMNS) + 2)]
    lines = list(head)
    for variant, a in agg.items():
        cols = [_pm(a["per_group"][s]) if s in a["per_group"] else "–" for s, _ in SUITE_COLUMNS]
        lines.append(f"| {labels.get(variant, variant)} | " + " | ".join(cols)
                     + f" | {_pm(a['groups_mean'])} | {len(a['seeds'])} |")
    shown = [PAPER_ROWS[v] for v in agg if v in PAPER_ROWS]
    if shown:
        lines.append("| *The paper's (theirs: SmolVLA backbone, 100k steps, human demonstrations, all 4 suites)* |"
                     + " |" * (len(SUITE_COLUMNS) + 2))
        for row in shown:
            p = PAPER_LIBERO[row]
            lines.append(f"| {row} (paper) | " + " | ".join(_paper_cell(p[s]) for s, _ in SUITE_COLUMNS)
                         + f" | {_paper_cell(p['avg'])} | – |")
    note = (f"Ours: success (%), mean ± sample std over training seeds, on the suites run ({', '.join(run)}); "
            "Avg. is the mean over those suites (per seed, then over seeds), so it is not the paper's four-suite "
            "average. The paper's rows are its numbers, not rerun here; the paper gives only the average for its "
            "ablations.")
    return "\n".join([*lines, "", note]) + "\n"


def comparison_markdown(agg: dict[str, dict[str, Any]], *, title: str, notes: str = "",
                        paired: dict[str, dict[str, Any]] | None = None) -> str:
    """The paper-layout table, the paired differences against the reference rows, and per-task tables."""
    from benchmarks.paired_report import paired_markdown

    labels = {v: VARIANTS[v].label if v in VARIANTS else v for v in {*agg, *(paired or {})}}
    first = next(iter(agg.values()))
    suites = [s for s, _ in SUITE_COLUMNS if s in first["per_group"]]
    names = dict(SUITE_COLUMNS)
    lines = [f"# {title}", "", notes, "", paper_layout_table(agg, labels=labels), ""]
    if paired:
        lines.append(paired_markdown(paired, labels=labels, groups=suites, group_names=names))
    lines += per_task_markdown(agg)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------
def run_comparison(
    *,
    out: str | Path,
    setting: str = "sim_state",
    suites: Sequence[str] | None = None,
    task_ids: Sequence[int] | None = None,
    all_tasks: bool = False,
    seeds: Sequence[int] = (0, 1, 2),
    variants: Sequence[str] = DEFAULT_VARIANTS,
    scale: str = "default",
    episodes_per_task: int | None = None,
    demos_per_task: int | None = None,
    max_episode_steps: int | None = None,
    eval_workers: int = 2,
    jobs: int = 1,
    context_overrides: Sequence[str] = (),
    edar_overrides: Sequence[str] = (),
    policy_overrides: Sequence[str] = (),
    data_dir: str | Path | None = None,
    report_only: bool = False,
    eval_compile: bool = False,
) -> dict[str, Any]:
    """Collect once, train and evaluate every (variant, seed) cell, write the reports.

    Args:
        out: output folder (``data/``, ``cells/``, ``results.{json,md,png}``).
        setting: ``"sim_state"`` (LIBERO's privileged observation) or ``"images"`` (agentview + wrist).
        suites / task_ids: the suites and the task indices of each (default: the scale's); ``all_tasks``: every task.
        seeds: training seeds.
        variants: keys of :data:`benchmarks.compare_metaworld.VARIANTS`.
        scale: a key of :data:`SCALES`.
        episodes_per_task: evaluation episodes (initial states ``0 ..``) per task (default: the scale's).
        demos_per_task: demonstrations per task (default: the scale's).
        max_episode_steps: the evaluation env's step limit (default: the scale's; ``None`` there: the suite's).
        eval_workers: evaluation worker processes per cell (``0``: in this process).
        jobs: cells trained at once (spawned processes, one torch thread each).
        context_overrides / edar_overrides / policy_overrides: extra Hydra overrides.
        data_dir: an existing LIBERO dataset to use instead of collecting into ``out/data``.
        report_only: rebuild the reports from the finished cells among ``variants`` x ``seeds``.
        eval_compile: evaluate with the agents' sampling and decoding compiled.

    Returns:
        ``{"aggregate", "paired", "cells", "config", "timings"}`` (also ``results.json``).

    Raises:
        UserValueError: an unknown variant, scale, setting or suite, a task index out of range, more evaluation
            episodes than the 25 initial states below the demonstrations', a dataset that lacks a task.
    """
    from edar_rl.data.collect_libero import libero_tasks
    from edar_rl.errors import UserValueError

    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise UserValueError(f"unknown variants {unknown}", hint=f"choose from {list(VARIANTS)}")
    if scale not in SCALES:
        raise UserValueError(f"unknown scale {scale!r}", hint=f"choose from {list(SCALES)}")
    if setting not in CONTEXTS:
        raise UserValueError(f"setting must be 'sim_state' or 'images', got {setting!r}",
                             hint="pass --setting sim_state (privileged state) or --setting images")
    sc = SCALES[scale]
    suites = tuple(suites or sc["suites"])
    ids = None if all_tasks else tuple(int(i) for i in (task_ids if task_ids is not None else sc["task_ids"] or ()))
    ids = ids or None
    tasks = libero_tasks(list(suites), None if ids is None else list(ids))  # one-line errors before any work
    episodes = int(episodes_per_task or sc["episodes_per_task"])
    if not 1 <= episodes <= FIRST_DEMO_INIT_STATE:
        raise UserValueError(f"--episodes-per-task {episodes} is out of range",
                             hint=f"pass 1 to {FIRST_DEMO_INIT_STATE}: the initial states from {FIRST_DEMO_INIT_STATE} "
                             "on are the demonstrations'")
    demos = int(demos_per_task or sc["demos_per_task"])
    horizon = max_episode_steps if max_episode_steps is not None else sc["max_episode_steps"]
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t_start, c_start = time.perf_counter(), _cpu_seconds()
    timings: dict[str, float] = {}
    if data_dir is None and (report_only or (out / "data" / "meta.json").exists()):
        data_dir = out / "data"  # a rerun resumes on the dataset it collected (meta.json is written last)
    elif data_dir is None:
        from edar_rl.data.collect_libero import collect_libero_demos

        data_dir = out / "data"
        t0, c0 = time.perf_counter(), _cpu_seconds()
        # sim_state: no rendering at all; images: both views at 128 px, as the LIBERO datasets
        collect_libero_demos(list(suites), demos, data_dir, task_ids=None if ids is None else list(ids),
                             render=setting == "images", num_workers=max(1, eval_workers), seed=0,
                             first_init_state=FIRST_DEMO_INIT_STATE, keep_failed=bool(sc["keep_failed"]),
                             max_attempts_per_task=min(2 * demos, 50 - FIRST_DEMO_INIT_STATE),
                             max_episode_steps=sc["collect_max_episode_steps"], progress=False)
        timings["collect_s"], timings["collect_cpu_s"] = time.perf_counter() - t0, _cpu_seconds() - c0
    from edar_rl.data.format import EdarDataset

    meta = EdarDataset(data_dir).meta
    missing = [t for t in tasks if t not in meta.collection.get("tasks", [])]
    if missing:
        raise UserValueError(f"{data_dir} holds no demonstrations of {missing}",
                             hint="pass a --data-dir collected for these tasks, or leave --data-dir unset to collect")
    plan = _LiberoPlan(out=str(out), setting=setting, scale=scale, data_dir=str(Path(data_dir).resolve()),
                       tasks=tuple(tasks), episodes_per_task=episodes, eval_seed=1000, eval_workers=int(eval_workers),
                       context_overrides=tuple(context_overrides), edar_overrides=tuple(edar_overrides),
                       policy_overrides=tuple(policy_overrides), eval_compile=bool(eval_compile), suites=suites,
                       task_ids=ids, max_episode_steps=None if horizon is None else int(horizon))
    kept = {t: r.get("kept") for t, r in (meta.collection.get("expert_success") or {}).items()}
    config = {"setting": setting, "scale": scale, "suites": list(suites), "task_ids": None if ids is None else list(ids),
              "tasks": list(tasks), "seeds": list(seeds), "variants": list(variants), "demos_per_task": demos,
              "demos_kept": kept, "episodes_per_task": episodes, "first_demo_init_state": FIRST_DEMO_INIT_STATE,
              "max_episode_steps": plan.max_episode_steps, "eval_seed": plan.eval_seed, "collect_seed": 0,
              "eval_workers": eval_workers, "eval_compile": bool(eval_compile), "jobs": jobs,
              "context": CONTEXTS[setting], "context_overrides": list(context_overrides),
              "edar_overrides": list(edar_overrides), "policy_overrides": list(policy_overrides),
              "data_dir": plan.data_dir, "scale_sizes": {k: list(v) if isinstance(v, tuple) else v for k, v in sc.items()},
              # what every cell is asked for: the scale's sizes and the user's overrides composed as the cells do
              "budgets": plan.budgets()}
    ordered = [v for v in VARIANTS if v in variants]
    if report_only:
        records = [_read(plan.cell_dir(v, s) / "cell.json") for v in ordered for s in seeds
                   if (plan.cell_dir(v, s) / "cell.json").exists()]
        if not records:
            raise UserValueError(f"--report-only: no finished cell in {out / 'cells'} for {ordered} x {list(seeds)}",
                                 hint="run the comparison first, or name the variants and seeds it ran")
    else:
        if setting == "images":
            from benchmarks.compare_metaworld import _build_feature_cache

            timings["feature_cache_s"] = _build_feature_cache(plan)
        records = _run_cells(plan, [(v, s) for v in ordered for s in seeds], jobs)
    timings["total_s"], timings["total_cpu_s"] = time.perf_counter() - t_start, _cpu_seconds() - c_start
    agg = aggregate_cells(records)
    from benchmarks.paired_report import episode_table, paired_comparisons, suite_groups

    groups = suite_groups(tasks)

    paired = paired_comparisons({(r["variant"], r["seed"]): plan.cell_dir(r["variant"], r["seed"]) for r in records},
                                tasks=plan.tasks, episodes_per_task=episodes, groups=groups)
    notes = _notes(plan, config, timings, records, report_only)
    title = f"LIBERO comparison ({setting}, {scale} scale" + (", with overrides)" if (
        context_overrides or edar_overrides or policy_overrides) else ")")
    (out / "results.md").write_text(comparison_markdown(agg, title=title, notes=notes, paired=paired))
    _plot(agg, out / "results.png", title, group_names=dict(SUITE_COLUMNS))
    # each cell's episode outcomes travel with the report, so a seed run later can be paired with this run
    cells = [{**r, "episodes": episode_table(plan.cell_dir(r["variant"], r["seed"]), tasks=plan.tasks,
                                              episodes_per_task=episodes)} for r in records]
    result = {"aggregate": agg, "paired": paired, "cells": cells, "config": config, "timings": timings,
              "paper": {v: PAPER_LIBERO[PAPER_ROWS[v]] for v in agg if v in PAPER_ROWS}}
    _write(out / "results.json", result)
    return result


def _notes(plan: _LiberoPlan, config: dict[str, Any], timings: dict[str, float], records: list[dict[str, Any]],
           report_only: bool) -> str:
    setting = ("LIBERO's 50-d privileged observation (`context=libero_state`: the robot, and per goal predicate the "
               "object's pose and its target; **a departure from the paper**, whose policies see the agentview and "
               "wrist views), collected and evaluated without rendering" if plan.setting == "sim_state" else
               "the agentview and wrist views at 128 px through the frozen EfficientNet-Lite0 (the paper's setting)")
    per_suite = ", ".join(f"{s}: tasks {list(plan.task_ids) if plan.task_ids is not None else 'all 10'}"
                          for s in plan.suites)
    kept, budgets = config["demos_kept"], config["budgets"]
    cell_cpu = sum(r.get("timings", {}).get("eval_cpu_s", 0.0) for r in records)
    cells_wall = sum(sum(v for k, v in r.get("timings", {}).items() if k.endswith("_s") and "cpu" not in k)
                     for r in records)
    machine = f"{os.uname().machine}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end"
    limit = "the suite's step limit" if plan.max_episode_steps is None else f"at most {plan.max_episode_steps} steps"
    return (f"Setting `{plan.setting}`: {setting}. Scale `{plan.scale}`: {per_suite}; "
            f"{config['demos_per_task']} scripted demonstrations per task asked (kept: "
            f"{', '.join(f'{t} {n}' for t, n in kept.items())}; the expert's successes only, initial states "
            f"{FIRST_DEMO_INIT_STATE} onwards, collection seed 0, shared by every row); {plan.episodes_per_task} "
            f"evaluation episodes per task and seed (episode i: the suite's fixed initial state i, {limit}), "
            f"training seeds {config['seeds']}. Budgets: stage 1 {budgets['stage1_steps']} steps at batch "
            f"{budgets['stage1_batch']} (the latent rows), stage 2 {budgets['stage2_steps']} steps at batch "
            f"{budgets['stage2_batch']} (every row, the MLP peer included; the same backbone for every flow row). "
            f"Machine: {machine}. "
            + ("Report rebuilt from finished cells (--report-only). " if report_only else
               f"Wall time of this invocation {timings['total_s'] / 60:.1f} min, "
               f"{timings['total_cpu_s'] / 60:.1f} CPU-min of its processes (finished cells are skipped on a rerun); ")
            + f"training + evaluation summed over the cells {cells_wall / 60:.1f} min (evaluation {cell_cpu / 60:.1f} "
            "CPU-min)"
            + (f", collection {timings['collect_s'] / 60:.1f} min ({timings['collect_cpu_s'] / 60:.1f} CPU-min)."
               if "collect_s" in timings else " (dataset collected beforehand).")
            + (f" Overrides: context {list(plan.context_overrides)}, stage 1 {list(plan.edar_overrides)}, stage 2 "
               f"{list(plan.policy_overrides)}." if (plan.context_overrides or plan.edar_overrides
                                                     or plan.policy_overrides) else ""))


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--setting", choices=tuple(CONTEXTS), default="sim_state")
    p.add_argument("--suites", nargs="+", default=None, help="default: the scale's (libero_object)")
    p.add_argument("--task-ids", nargs="+", type=int, default=None,
                   help="task indices of every suite (default: the scale's, 0 1 2 3)")
    p.add_argument("--all-tasks", action="store_true", help="every task of the suites")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS),
                   help=f"rows to run (default: {' '.join(DEFAULT_VARIANTS)})")
    p.add_argument("--scale", choices=list(SCALES), default="default")
    p.add_argument("--episodes-per-task", type=int, default=None, help="initial states 0..N-1 per task")
    p.add_argument("--demos-per-task", type=int, default=None)
    p.add_argument("--max-episode-steps", type=int, default=None, help="default: the suite's step limit")
    p.add_argument("--eval-workers", type=int, default=2)
    p.add_argument("--jobs", type=int, default=min(os.cpu_count() or 1, 8),
                   help="cells trained in parallel processes, one torch thread each (default: one per core, at most 8)")
    p.add_argument("--data-dir", default=None, help="reuse an existing LIBERO dataset instead of collecting")
    p.add_argument("--report-only", action="store_true", help="only rebuild the reports from finished cells")
    p.add_argument("--context-override", nargs="*", default=[], help="Hydra overrides for both stages")
    p.add_argument("--edar-override", nargs="*", default=[], help="Hydra overrides for stage 1")
    p.add_argument("--policy-override", nargs="*", default=[], help="Hydra overrides for stage 2")
    p.add_argument("--eval-compile", action="store_true", help="evaluate with sampling and decoding compiled")
    p.add_argument("--out", default=None, help="default: benchmarks/results/compare_libero/<setting>")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    out = args.out or str(Path(__file__).resolve().parent / "results" / "compare_libero" / args.setting)
    return run_comparison(out=out, setting=args.setting, suites=args.suites, task_ids=args.task_ids,
                          all_tasks=args.all_tasks, seeds=args.seeds, variants=args.variants, scale=args.scale,
                          episodes_per_task=args.episodes_per_task, demos_per_task=args.demos_per_task,
                          max_episode_steps=args.max_episode_steps, eval_workers=args.eval_workers, jobs=args.jobs,
                          context_overrides=args.context_override, edar_overrides=args.edar_override,
                          policy_overrides=args.policy_override, data_dir=args.data_dir, report_only=args.report_only,
                          eval_compile=args.eval_compile)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    # Run through the importable module so that spawned workers unpickle `benchmarks.compare_libero.*`.
    from benchmarks import compare_libero as _self
    from edar_rl.errors import UserError

    try:
        _self.main()
    except UserError as err:
        raise SystemExit(f"compare_libero.py: error: {err}") from None
