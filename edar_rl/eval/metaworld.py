"""Meta-World evaluation protocol: per-task success, difficulty groups, mean of groups.

Protocol (the EDAR paper's Table "Comparison on Meta-World", which follows the
SmolVLA / TinyVLA MT50 setting):

* every task is evaluated on ``episodes_per_task`` episodes; episode ``i`` of a
  task uses goal/initial state index ``i`` and seed ``seed + i`` (fixed, so two
  runs — or two policies — see the same episodes);
* an episode succeeds if the env's ``success`` flag is set **at any step**
  before the 500-step truncation (build the env with ``terminate_on_success``
  so the rollout stops there);
* per-task success rate, per difficulty group the mean over its tasks, and the
  headline number is the **unweighted mean of the four group means** (not the
  mean over the 50 tasks: the easy group has 28 tasks and would dominate).

The paper does not state the number of episodes per task; pass what you report.

Examples:
    >>> from edar_rl.eval.metaworld import evaluate_metaworld
    >>> summary = evaluate_metaworld(
    ...     make_env, policy_factory=make_policy, tasks="MT50", episodes_per_task=10,
    ...     num_workers=2, out_dir="runs/eval_mt50")  # doctest: +SKIP
    >>> summary["groups_mean"]  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edar_rl.eval.episode import specs_from
from edar_rl.eval.runner import count_note, run_protocol

if TYPE_CHECKING:
    from typing_extensions import Unpack

    from edar_rl.eval.runner import RunOptions

__all__ = [
    "metaworld_specs",
    "aggregate_metaworld",
    "metaworld_markdown",
    "evaluate_metaworld",
    "MetaWorldEnvFactory",
    "expert_policy_factory",
]

logger = logging.getLogger(__name__)


def _groups(groups: Mapping[str, Sequence[str]] | None) -> Mapping[str, Sequence[str]]:
    if groups is not None:
        return groups
    from edar_rl.envs.libs.metaworld_tasks import DIFFICULTY_GROUPS

    return DIFFICULTY_GROUPS


def _resolve(tasks: str | Sequence[str]) -> tuple[str, ...]:
    from edar_rl.envs.libs.metaworld_tasks import resolve_tasks

    return resolve_tasks(tasks)


class MetaWorldEnvFactory:
    """Picklable env factory: ``(task, episode_index, seed) -> MetaWorldEnv``.

    Episode ``i`` runs the task's fixed goal ``i`` (``MetaWorldEnv(episode_index=i)``); the
    env terminates at the first successful step, so the rollout stops there.

    Args:
        transforms: optional picklable ``env -> env`` applied after construction
            (append ``VisualTokens`` / ``LatentActionTransform`` there).
        **env_kwargs: forwarded to :class:`edar_rl.envs.libs.metaworld.MetaWorldEnv`
            (e.g. ``render=False``, ``camera_names``, ``image_size``).

    Examples:
        >>> factory = MetaWorldEnvFactory(render=False)
        >>> env = factory("reach-v3", 3, seed=3)  # doctest: +SKIP
    """

    def __init__(self, transforms: Callable[[Any], Any] | None = None, **env_kwargs):
        env_kwargs.setdefault("terminate_on_success", True)
        self.transforms = transforms
        self.env_kwargs = env_kwargs

    def __call__(self, task: str, episode_index: int, seed: int):
        from edar_rl.envs.libs.metaworld import MetaWorldEnv

        env = MetaWorldEnv(task, seed=seed, episode_index=episode_index, **self.env_kwargs)
        return env if self.transforms is None else self.transforms(env)


def expert_policy_factory(task: str):
    """Picklable ``task -> MetaWorldExpertPolicy(task)``: the scripted expert as the policy."""
    from edar_rl.envs.libs.metaworld_experts import MetaWorldExpertPolicy

    return MetaWorldExpertPolicy(task)


def metaworld_specs(tasks: Sequence[str], episodes_per_task: int, *, seed: int = 0, max_steps: int = 500):
    """The work items of a Meta-World evaluation (see the module docstring).

    Args:
        tasks: task names.
        episodes_per_task: episodes per task.
        seed: seed of episode 0; episode ``i`` uses ``seed + i``.
        max_steps: policy-step cap of a rollout (the env truncates at 500 simulator steps).

    Returns:
        A list of :class:`~edar_rl.eval.runner.EpisodeSpec`.
    """
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
    return specs_from(tasks, episodes_per_task, seed=seed, max_steps=max_steps)


def aggregate_metaworld(
    records: Sequence[Mapping[str, Any]], *, groups: Mapping[str, Sequence[str]] | None = None
) -> dict:
    """Per-task, per-group and mean-of-groups success rates.

    Args:
        records: episode records (``task``, ``success``).
        groups: difficulty groups (default: :data:`~edar_rl.envs.libs.metaworld_tasks.DIFFICULTY_GROUPS`).
            Groups with no evaluated task are reported as ``None`` and left out of the mean.

    Returns:
        ``{"per_task": {task: {"success_rate", "episodes", "successes"}},
        "per_group": {group: rate | None}, "group_tasks": {group: [tasks]},
        "groups_mean": rate | None, "task_mean": rate, "num_episodes": n, "errors": n}``.
    """
    groups = _groups(groups)
    per_task: dict[str, dict] = {}
    for r in records:
        t = per_task.setdefault(r["task"], {"episodes": 0, "successes": 0})
        t["episodes"] += 1
        t["successes"] += int(bool(r["success"]))
    for t in per_task.values():
        t["success_rate"] = t["successes"] / t["episodes"]
    per_group: dict[str, float | None] = {}
    group_tasks: dict[str, list[str]] = {}
    for g, names in groups.items():
        evaluated = [n for n in names if n in per_task]
        group_tasks[g] = evaluated
        per_group[g] = sum(per_task[n]["success_rate"] for n in evaluated) / len(evaluated) if evaluated else None
    present = [v for v in per_group.values() if v is not None]
    ungrouped = sorted(set(per_task) - {n for names in groups.values() for n in names})
    if ungrouped:
        logger.warning("Tasks in no difficulty group (left out of the group means): %s", ungrouped)
    return {
        "per_task": dict(sorted(per_task.items())),
        "per_group": per_group,
        "group_tasks": group_tasks,
        "groups_mean": sum(present) / len(present) if present else None,
        "task_mean": sum(t["success_rate"] for t in per_task.values()) / len(per_task) if per_task else math.nan,
        "num_episodes": len(records),
        "errors": sum(1 for r in records if "error" in r),
    }


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def metaworld_markdown(summary: Mapping[str, Any], *, title: str = "Meta-World") -> str:
    """The paper-style table (Easy / Medium / Hard / Very Hard / Avg.) plus per-task rows."""
    groups = list(summary["per_group"])
    names = [g.replace("_", " ").title() for g in groups]
    lines = [
        f"## {title}",
        "",
        "| " + " | ".join(names + ["Avg."]) + " |",
        "|" + "---|" * (len(groups) + 1),
        "| " + " | ".join([_pct(summary["per_group"][g]) for g in groups] + [_pct(summary["groups_mean"])]) + " |",
        "",
        "Success rates (%); Avg. is the unweighted mean of the evaluated difficulty groups. "
        + count_note(summary["num_episodes"], "episodes", summary["errors"]),
        "",
        "| task | group | success (%) | episodes |",
        "|---|---|---|---|",
    ]
    group_of = {t: g for g, ts in summary["group_tasks"].items() for t in ts}
    for task, t in summary["per_task"].items():
        lines.append(f"| {task} | {group_of.get(task, '–')} | {_pct(t['success_rate'])} | {t['episodes']} |")
    return "\n".join(lines) + "\n"


def evaluate_metaworld(
    env_factory: Callable[..., Any],
    *,
    policy: Callable | None = None,
    policy_factory: Callable[[str], Any] | None = None,
    tasks: str | Sequence[str] = "MT50",
    episodes_per_task: int = 10,
    seed: int = 0,
    max_steps: int = 500,
    out_dir: str | Path | None = None,
    groups: Mapping[str, Sequence[str]] | None = None,
    **run_options: Unpack[RunOptions],
) -> dict:
    """Evaluate a policy on Meta-World under the official protocol.

    Args:
        env_factory: picklable ``env_factory(task, episode_index, seed) ->
            EnvBase``, e.g. ``MetaWorldEnv(task, episode_index=..., seed=...,
            terminate_on_success=True)`` with the policy's transforms appended.
        policy: picklable policy shared by all tasks (exclusive with ``policy_factory``).
        policy_factory: picklable ``task -> policy`` (e.g. a scripted expert per task).
        tasks: task names or a set name (``"MT10"``, ``"MT50"``, ``"easy"``, ...).
        episodes_per_task: episodes per task.
        seed: seed of episode 0 (episode ``i`` uses ``seed + i``).
        max_steps: policy-step cap per episode.
        out_dir: where ``episodes.jsonl``, ``results.json``, ``results.md`` and
            ``videos/`` are written; a rerun on it resumes.
        groups: difficulty groups (default: the paper's four).
        **run_options: workers, backend, timeouts, retries, videos, progress bar: see
            :class:`~edar_rl.eval.runner.RunOptions` (``video_episodes`` are ``(task,
            episode_index)`` pairs).

    Returns:
        :func:`aggregate_metaworld`'s summary plus ``"episodes"`` (every record); the same
        is written to ``results.json``.
    """
    task_list = _resolve(tasks)
    specs = metaworld_specs(task_list, episodes_per_task, seed=seed, max_steps=max_steps)
    protocol = {
        "benchmark": "metaworld",
        "tasks": list(task_list),
        "episodes_per_task": episodes_per_task,
        "seed": seed,
        "max_steps": max_steps,
    }
    return run_protocol(
        specs, env_factory, protocol=protocol, aggregate=lambda records: aggregate_metaworld(records, groups=groups),
        markdown=metaworld_markdown, policy=policy, policy_factory=policy_factory, out_dir=out_dir, **run_options,
    )
