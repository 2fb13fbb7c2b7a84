"""LIBERO evaluation protocol: per suite, 10 tasks x 50 fixed initial states.

The protocol OpenVLA, SmolVLA and the EDAR paper report: for every suite of
:data:`~edar_rl.envs.libs.libero.LIBERO_SUITES`, every task is run from each of
its 50 fixed initial states (episode ``i`` uses initial state ``i``), for at most
the suite's step limit (:data:`~edar_rl.envs.libs.libero.LIBERO_MAX_STEPS`, after
the env's settle steps); an episode succeeds if the task's success predicate
holds at any step. Reported: the success rate per suite (all 500 episodes of the
suite) and the mean over suites.

Work items are named ``"<suite>/<task_id>"`` (``"libero_spatial/3"``), with
``episode_index`` the initial-state index; :func:`parse_libero_task` splits the
name back for the env factory.

Examples:
    >>> from edar_rl.eval.libero import evaluate_libero, LiberoEnvFactory
    >>> summary = evaluate_libero(LiberoEnvFactory(image_size=128), policy_factory=make_policy,
    ...                           suites=["libero_spatial"], num_workers=2, out_dir="runs/libero")  # doctest: +SKIP
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edar_rl.envs.libs.libero import (
    LIBERO_MAX_STEPS,
    LIBERO_NUM_INIT_STATES,
    LIBERO_NUM_TASKS,
    LIBERO_SUITES,
)
from edar_rl.errors import UserValueError
from edar_rl.eval.episode import EpisodeSpec
from edar_rl.eval.runner import count_note, run_protocol

if TYPE_CHECKING:
    from typing_extensions import Unpack

    from edar_rl.eval.runner import RunOptions

__all__ = [
    "libero_task_name",
    "parse_libero_task",
    "libero_specs",
    "aggregate_libero",
    "libero_markdown",
    "LiberoEnvFactory",
    "evaluate_libero",
]

#: Tasks per suite when the suite is not one of the four 10-task suites.
_NUM_TASKS = {"libero_90": 90}


def libero_task_name(suite: str, task_id: int) -> str:
    """``"<suite>/<task_id>"``, the task name of a LIBERO work item."""
    return f"{suite}/{int(task_id)}"


def parse_libero_task(task: str) -> tuple[str, int]:
    """Inverse of :func:`libero_task_name`.

    Raises:
        UserValueError: ``task`` is not ``"<suite>/<int>"`` with a known suite.
    """
    suite, sep, tid = task.partition("/")
    if not sep or not tid.isdigit() or suite not in LIBERO_MAX_STEPS:
        raise UserValueError(f"LIBERO work item task {task!r} is not '<suite>/<task_id>' with a known suite",
                             hint=f"write e.g. libero_spatial/3; the suites: {sorted(LIBERO_MAX_STEPS)}")
    return suite, int(tid)


def _unknown_suite(suite: Any, known: Sequence[str]) -> UserValueError:
    close = difflib.get_close_matches(str(suite), list(known), n=1)
    guess = f"did you mean {close[0]!r}? " if close else ""
    return UserValueError(f"unknown LIBERO suite {suite!r} in libero.suites",
                          hint=f"{guess}the suites: {sorted(known)}")


def libero_specs(
    suites: Sequence[str] = LIBERO_SUITES,
    *,
    num_init_states: int = LIBERO_NUM_INIT_STATES,
    task_ids: Sequence[int] | None = None,
    seed: int = 0,
    max_steps: Mapping[str, int] | None = None,
) -> list[EpisodeSpec]:
    """Work items: every task of every suite from each of its fixed initial states.

    Args:
        suites: suite names.
        num_init_states: initial states per task (50 in the protocol; fewer for a smoke run).
        task_ids: restrict to these task indices (default: all tasks of the suite).
        seed: seed of initial state 0 (state ``i`` uses ``seed + i``, for the policy's RNG).
        max_steps: per-suite policy-step caps (default :data:`LIBERO_MAX_STEPS`; the env
            truncates at its own limit in simulator steps).

    Returns:
        A list of :class:`~edar_rl.eval.runner.EpisodeSpec`.

    Raises:
        UserValueError: an unknown suite (the closest one suggested), a task id or a number of
            initial states out of range, or no suite at all: a one-line error of ``edar-rl evaluate``,
            before any episode.
    """
    limits = dict(LIBERO_MAX_STEPS if max_steps is None else max_steps)
    if not 1 <= num_init_states <= LIBERO_NUM_INIT_STATES:
        raise UserValueError(f"libero.num_init_states={num_init_states} is out of range",
                             hint=f"pass a number in [1, {LIBERO_NUM_INIT_STATES}] (the protocol's {LIBERO_NUM_INIT_STATES})")
    if not list(suites):
        raise UserValueError("libero.suites is empty", hint=f"name one or more of {sorted(limits)}")
    specs = []
    for suite in suites:
        if suite not in limits:
            raise _unknown_suite(suite, list(limits))
        n_tasks = _NUM_TASKS.get(suite, LIBERO_NUM_TASKS)
        for tid in range(n_tasks) if task_ids is None else task_ids:
            if not 0 <= tid < n_tasks:
                raise UserValueError(f"libero.task_ids: task {tid} is out of range for {suite}",
                                     hint=f"pass task ids in [0, {n_tasks - 1}], or leave libero.task_ids unset")
            specs.extend(
                EpisodeSpec(libero_task_name(suite, tid), i, seed + i, limits[suite]) for i in range(num_init_states)
            )
    return specs


def aggregate_libero(records: Sequence[Mapping[str, Any]]) -> dict:
    """Per-task and per-suite success, and the mean over suites.

    Returns:
        ``{"per_task": {task: {"success_rate", "episodes", "successes"}}, "per_suite":
        {suite: rate}, "suites_mean": rate, "num_episodes": n, "errors": n}``.
    """
    per_task: dict[str, dict] = {}
    per_suite_counts: dict[str, list[int]] = {}
    for r in records:
        suite, _ = parse_libero_task(r["task"])
        t = per_task.setdefault(r["task"], {"episodes": 0, "successes": 0})
        t["episodes"] += 1
        t["successes"] += int(bool(r["success"]))
        c = per_suite_counts.setdefault(suite, [0, 0])
        c[0] += int(bool(r["success"]))
        c[1] += 1
    for t in per_task.values():
        t["success_rate"] = t["successes"] / t["episodes"]
    per_suite = {s: ok / n for s, (ok, n) in per_suite_counts.items()}
    order = {s: i for i, s in enumerate(LIBERO_MAX_STEPS)}
    per_suite = dict(sorted(per_suite.items(), key=lambda kv: order.get(kv[0], len(order))))
    return {
        "per_task": dict(sorted(per_task.items(), key=lambda kv: (parse_libero_task(kv[0])[0], parse_libero_task(kv[0])[1]))),
        "per_suite": per_suite,
        "suites_mean": sum(per_suite.values()) / len(per_suite) if per_suite else float("nan"),
        "num_episodes": len(records),
        "errors": sum(1 for r in records if "error" in r),
    }


_SUITE_TITLES = {
    "libero_spatial": "Spatial",
    "libero_object": "Object",
    "libero_goal": "Goal",
    "libero_10": "Long",
    "libero_90": "LIBERO-90",
}


def libero_markdown(summary: Mapping[str, Any], *, title: str = "LIBERO") -> str:
    """The paper-style row (Spatial / Object / Goal / Long / Avg.) plus per-task rows."""
    suites = list(summary["per_suite"])
    lines = [
        f"## {title}",
        "",
        "| " + " | ".join([_SUITE_TITLES.get(s, s) for s in suites] + ["Avg."]) + " |",
        "|" + "---|" * (len(suites) + 1),
        "| "
        + " | ".join([f"{100 * summary['per_suite'][s]:.1f}" for s in suites] + [f"{100 * summary['suites_mean']:.1f}"])
        + " |",
        "",
        "Success rates (%); " + count_note(summary["num_episodes"], "episodes", summary["errors"]),
        "",
        "| task | success (%) | episodes |",
        "|---|---|---|",
    ]
    for task, t in summary["per_task"].items():
        lines.append(f"| {task} | {100 * t['success_rate']:.1f} | {t['episodes']} |")
    return "\n".join(lines) + "\n"


class LiberoEnvFactory:
    """Picklable env factory: ``(task "<suite>/<id>", episode_index, seed) -> LiberoEnv``.

    Args:
        transforms: optional picklable ``env -> env`` applied after construction
            (append ``VisualTokens`` / ``LatentActionTransform`` there).
        **env_kwargs: forwarded to :class:`edar_rl.envs.libs.libero.LiberoEnv`.
    """

    def __init__(self, transforms: Callable[[Any], Any] | None = None, **env_kwargs):
        self.transforms = transforms
        self.env_kwargs = env_kwargs

    def __call__(self, task: str, episode_index: int, seed: int):
        from edar_rl.envs.libs.libero import LiberoEnv

        suite, tid = parse_libero_task(task)
        env = LiberoEnv(suite, tid, episode_index=episode_index, **self.env_kwargs)
        env.set_seed(seed)
        return env if self.transforms is None else self.transforms(env)


def evaluate_libero(
    env_factory: Callable[..., Any],
    *,
    policy: Callable | None = None,
    policy_factory: Callable[[str], Any] | None = None,
    suites: Sequence[str] = LIBERO_SUITES,
    num_init_states: int = LIBERO_NUM_INIT_STATES,
    task_ids: Sequence[int] | None = None,
    seed: int = 0,
    out_dir: str | Path | None = None,
    **run_options: Unpack[RunOptions],
) -> dict:
    """Evaluate a policy on LIBERO suites under the standard protocol.

    Args:
        env_factory: picklable ``env_factory(task, episode_index, seed)`` (e.g.
            :class:`LiberoEnvFactory`); ``task`` is ``"<suite>/<task_id>"``.
        policy: picklable policy (exclusive with ``policy_factory``).
        policy_factory: picklable ``task -> policy``.
        suites: suites to evaluate.
        num_init_states: initial states per task (50 in the protocol).
        task_ids: restrict to these task indices.
        seed: seed of initial state 0.
        out_dir: ``episodes.jsonl``, ``results.json``, ``results.md``, ``videos/``; a rerun resumes.
        **run_options: workers (one simulator each), backend, timeouts, retries, videos, progress
            bar: see :class:`~edar_rl.eval.runner.RunOptions`. The default ``episode_timeout_s``
            (1800 s) includes building the env, which alone takes 7-25 s for LIBERO on CPU.

    Returns:
        :func:`aggregate_libero`'s summary plus ``"episodes"`` (every record).
    """
    specs = libero_specs(suites, num_init_states=num_init_states, task_ids=task_ids, seed=seed)
    protocol = {
        "benchmark": "libero",
        "suites": list(suites),
        "num_init_states": num_init_states,
        "task_ids": None if task_ids is None else list(task_ids),
        "seed": seed,
    }
    return run_protocol(
        specs, env_factory, protocol=protocol, aggregate=aggregate_libero, markdown=libero_markdown,
        policy=policy, policy_factory=policy_factory, out_dir=out_dir, **run_options,
    )
