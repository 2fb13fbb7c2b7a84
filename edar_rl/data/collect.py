"""Collect scripted-expert demonstrations into an edar_rl dataset: Meta-World here, the shared machinery for LIBERO's
(:mod:`edar_rl.data.collect_libero`) too.

Command (the recipe ``recipes/collect.py`` behind it; ``python -m edar_rl.data.collect --tasks MT10
--episodes-per-task 50 --out DIR`` is the same without Hydra)::

    edar-rl collect tasks=MT10 episodes_per_task=50 out_dir=data/mt10_demos image_size=64 \\
        "camera_names=[corner,corner2]" num_workers=2 seed=0

What it does, per task (in parallel over processes, one task per job):

- runs Meta-World's scripted expert (:func:`edar_rl.envs.libs.metaworld_experts.run_expert_episode`) in
  :class:`~edar_rl.envs.libs.metaworld.MetaWorldEnv` until ``episodes_per_task`` episodes are
  kept, trying at most ``max_attempts_per_task`` episodes; attempt ``a`` runs Meta-World's fixed
  goal ``a % 50`` and is seeded from ``(seed, task, a)`` only, so the data does not depend on the
  number of workers or on the order tasks run in (same seed -> identical dataset);
- keeps only successful episodes unless ``keep_failed``; dropped episodes are counted per task,
  logged and stored in ``meta.json``;
- an episode ends at its first success plus ``steps_after_success`` more expert steps, so the
  last frames show the solved scene -- the effect target ``X_{t+H}`` of the final chunks;
- writes the task's frames as a shard (an edar_rl dataset, atomically) under
  ``<out>.shards/<task>``. A rerun skips the shards already written with the same
  configuration: an interrupted collection resumes at the first unfinished task (one
  collection per output directory at a time);
- merges the shards, in task order, into ``<out>`` and removes them (``keep_shards=False``);
- reports the expert's success per task (attempts, successes, rate): logged, stored in ``meta.json``
  (``collection["expert_success"]``) and written as a Markdown table, ``<out>/collection.md``.

The machinery (shards, workers, resume, merge, report: :func:`collect_sharded`, the per-task loop:
:func:`collect_shard`) is shared by the benchmarks; each brings its config dataclass, its env and
its episode runner (Meta-World's: :func:`_run_episode`).
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import queue as queue_lib
import shutil
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from edar_rl.child_processes import exit_with_parent, spawn_sync_manager
from edar_rl.data.demo_noise import TeleopNoise
from edar_rl.data.format import DatasetWriter, EdarDataset, merge_datasets
from edar_rl.errors import UserFileExistsError, UserValueError
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, SIM_STATE_KEY, STATE_KEY, SUCCESS_KEY, TRUNCATED_KEY

__all__ = [
    "CollectConfig",
    "ExpertCollection",
    "check_collection_args",
    "collect_metaworld_demos",
    "collect_shard",
    "collect_sharded",
    "expert_success",
    "expert_success_table",
    "main",
]

logger = logging.getLogger(__name__)

#: Meta-World's control frequency: frame_skip 5 x 2.5 ms.
METAWORLD_FPS = 80.0
#: The per-task report written beside the merged dataset's ``meta.json``.
REPORT_NAME = "collection.md"


class ExpertCollection:
    """What every benchmark's collection config shares (the dataclasses derive from it).

    A config has ``tasks`` (the work items, one shard each), ``episodes_per_task``,
    ``max_attempts_per_task``, ``keep_failed``, ``render`` and ``teleop_noise_scale``; every field goes
    into ``meta.json``.
    """

    tasks: list[str]
    episodes_per_task: int
    max_attempts_per_task: int | None
    keep_failed: bool
    render: bool
    teleop_noise_scale: float

    def __post_init__(self):
        self.teleop_noise  # noqa: B018 - built to check the scale before any worker starts

    @property
    def teleop_noise(self) -> TeleopNoise:
        """The expert's teleoperation-style perturbation (inactive at scale 0); the dataclass keeps only its scale."""
        return TeleopNoise(scale=self.teleop_noise_scale)

    @property
    def attempts(self) -> int:
        if self.max_attempts_per_task is not None:
            return int(self.max_attempts_per_task)
        return 2 * self.episodes_per_task

    def shard_config(self, task: str) -> dict[str, Any]:
        d = asdict(self)
        d.pop("tasks")
        d["task"] = task
        return d


@dataclass
class CollectConfig(ExpertCollection):
    """Everything that determines a Meta-World collection's data (stored in ``meta.json``)."""

    tasks: list[str]
    episodes_per_task: int
    image_size: int = 64
    camera_names: list[str] = field(default_factory=lambda: ["corner", "corner2"])
    render: bool = True
    seed: int = 0
    keep_failed: bool = False
    max_attempts_per_task: int | None = None
    steps_after_success: int = 8
    max_episode_steps: int = 500
    noise_std: float = 0.0
    teleop_noise_scale: float = 0.0
    goal_marker_size: float = 0.0


def _episode_seed(seed: int, task: str, attempt: int) -> int:
    # a LIBERO task is "<suite>/<task_id>": the seed of (seed, suite, task, attempt)
    return zlib.crc32(f"{seed}/{task}/{attempt}".encode())


def _run_episode(env, task: str, attempt: int, cfg: CollectConfig) -> tuple[TensorDict, bool]:
    """One expert episode -> (frames [L], success)."""
    from edar_rl.envs.libs.metaworld_experts import MetaWorldExpertPolicy, run_expert_episode

    ep_seed = _episode_seed(cfg.seed, task, attempt)
    env.set_seed(ep_seed)
    g = torch.Generator().manual_seed(ep_seed)
    traj = run_expert_episode(
        env, episode_index=attempt, stop_on_success=True, noise_std=cfg.noise_std, generator=g,
        teleop_noise=cfg.teleop_noise,
    )
    success = bool(traj["next", SUCCESS_KEY].any())
    keys = [STATE_KEY, SIM_STATE_KEY, ACTION_KEY, SUCCESS_KEY] + ([IMAGE_KEY] if cfg.render else [])
    parts = [traj.select(*keys)]
    if success and cfg.steps_after_success > 0 and not bool(traj["next", TRUNCATED_KEY][-1]):
        # the rollout stopped at the success step with terminated=True; carry on from its next state
        # the clean expert: the frames after success show the solved scene, not a detour away from it
        policy = MetaWorldExpertPolicy(task, noise_std=cfg.noise_std, generator=g)
        start = step_mdp(traj[-1].exclude(("next", "language_instruction")))
        start.update(env.full_done_spec.zero())
        extra = env.rollout(
            cfg.steps_after_success, policy, auto_reset=False, tensordict=start, break_when_any_done=True
        )
        parts.append(extra.select(*keys))
    frames = torch.cat(parts)
    return frames, success


def collect_shard(
    task: str,
    cfg: ExpertCollection,
    shard_dir: Path,
    progress,
    env,
    run_episode: Callable[[int], tuple[TensorDict, bool]],
    *,
    name: str,
    instruction: str,
    views: Sequence[str],
    fps: float,
    source: str,
    benchmark: str | None = None,
) -> dict[str, Any]:
    """Run the expert in ``env`` until ``cfg.episodes_per_task`` episodes are kept; write them as the shard of ``task``.

    Args:
        task: the work item (its shard, its seeds, its progress-bar label).
        cfg: the collection config.
        shard_dir: where the shard goes (written atomically).
        progress: a queue (or anything with ``put``) that receives ``(task, kept, frames)`` per
            attempt, or ``None``.
        env: the task's env, closed here at the end.
        run_episode: ``attempt -> (frames [L], success)``.
        name, instruction: the task's name and instruction in the dataset.
        views, fps, source, benchmark: the dataset's fields (:class:`~edar_rl.data.format.DatasetMeta`).

    Returns:
        ``{"task", "kept", "dropped", "attempts", "steps"}``.

    Raises:
        RuntimeError: every attempt failed and ``cfg.keep_failed`` is off (nothing to write).
    """
    writer = DatasetWriter(shard_dir, overwrite=True)
    kept = dropped = steps = attempt = 0
    try:
        while kept < cfg.episodes_per_task and attempt < cfg.attempts:
            frames, success = run_episode(attempt)
            attempt += 1
            steps += frames.shape[0]
            if success or cfg.keep_failed:
                writer.add_episode(frames, task_id=0, success=success)
                kept += 1
            else:
                dropped += 1
            if progress is not None:
                progress.put((task, int(success or cfg.keep_failed), frames.shape[0]))
        if kept == 0:
            raise RuntimeError(
                f"{task}: the scripted expert failed all {attempt} attempts, no episode to keep; pass "
                "keep_failed=True, or raise max_attempts_per_task / max_episode_steps."
            )
        if kept < cfg.episodes_per_task:
            logger.warning(
                "%s: only %d of %d episodes kept after %d attempts (%d failed); raise max_attempts_per_task "
                "or pass keep_failed=True.",
                task,
                kept,
                cfg.episodes_per_task,
                attempt,
                dropped,
            )
        writer.close(
            tasks=[name],
            instructions=[instruction],
            views=list(views) if cfg.render else [],
            fps=fps,
            source=source,
            collection=cfg.shard_config(task) | {"attempts": attempt},
            dropped_episodes=dropped,
            dropped_per_task={name: dropped},
            benchmark=benchmark,
        )
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    return {"task": task, "kept": kept, "dropped": dropped, "attempts": attempt, "steps": steps}


def _collect_task(task: str, cfg: CollectConfig, shard_dir: Path, progress) -> dict[str, Any]:
    from edar_rl.envs.libs.metaworld import MetaWorldEnv
    from edar_rl.envs.libs.metaworld_tasks import task_instruction

    env = MetaWorldEnv(
        task,
        camera_names=cfg.camera_names if cfg.render else None,
        image_size=cfg.image_size,
        render=cfg.render,
        max_episode_steps=cfg.max_episode_steps,
        goal_marker_size=cfg.goal_marker_size,
    )
    return collect_shard(
        task, cfg, shard_dir, progress, env, lambda attempt: _run_episode(env, task, attempt, cfg),
        name=task, instruction=task_instruction(task), views=cfg.camera_names, fps=METAWORLD_FPS, source="metaworld",
    )


def _shard_done(shard_dir: Path, cfg: ExpertCollection, task: str) -> bool:
    if not (shard_dir / "meta.json").exists():
        return False
    with open(shard_dir / "meta.json") as f:
        stored = json.load(f)["collection"]
    stored = {k: v for k, v in stored.items() if k != "attempts"}
    if stored != cfg.shard_config(task):
        diff = sorted(k for k in set(stored) | set(cfg.shard_config(task)) if stored.get(k) != cfg.shard_config(task).get(k))
        raise UserValueError(
            f"{shard_dir} was collected with another configuration (differs in {diff})",
            hint="delete it, or use the same settings to resume, or another output directory",
        )
    return True


def expert_success(shards: dict[str, Path]) -> dict[str, dict[str, Any]]:
    """Per task: the expert's ``attempts``, ``successes`` and success ``rate``, the episodes ``kept``, and the task's
    ``name`` and ``instruction``, read from the task shards (those of this run and of a resumed one alike)."""
    report = {}
    for task, path in shards.items():
        meta = EdarDataset(path).meta
        attempts = int(meta.collection["attempts"])
        successes = sum(e.success for e in meta.episodes)
        report[task] = {"name": meta.tasks[0], "instruction": meta.instructions[0], "attempts": attempts,
                        "successes": successes, "rate": successes / max(1, attempts), "kept": len(meta.episodes)}
    return report


def expert_success_table(report: dict[str, dict[str, Any]]) -> str:
    """The Markdown table of :func:`expert_success`'s report, with a total row.

    Examples:
        >>> print(expert_success_table({"reach-v3": {"instruction": "reach the goal position", "attempts": 4,
        ...                                          "successes": 3, "rate": 0.75, "kept": 2}}), end="")
        | task | instruction | attempts | successes | expert success | kept |
        |---|---|---|---|---|---|
        | reach-v3 | reach the goal position | 4 | 3 | 75.0% | 2 |
        | all | | 4 | 3 | 75.0% | 2 |
    """
    lines = ["| task | instruction | attempts | successes | expert success | kept |", "|---|---|---|---|---|---|"]
    for task, r in report.items():
        lines.append(f"| {task} | {r['instruction']} | {r['attempts']} | {r['successes']} | {100 * r['rate']:.1f}% "
                     f"| {r['kept']} |")
    attempts, successes = (sum(r[k] for r in report.values()) for k in ("attempts", "successes"))
    kept = sum(r["kept"] for r in report.values())
    lines.append(f"| all | | {attempts} | {successes} | {100 * successes / max(1, attempts):.1f}% | {kept} |")
    return "\n".join(lines) + "\n"


def _shard_path(root: Path, task: str) -> Path:
    # LIBERO's "<suite>/<id>" is one folder, not two
    return root / task.replace("/", "-")


def collect_sharded(
    cfg: ExpertCollection,
    collect_task: Callable[[str, Any, Path, Any], dict[str, Any]],
    out_dir: str | Path,
    *,
    fps: float,
    source: str,
    num_workers: int = 2,
    keep_shards: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Collect every task of ``cfg`` as a shard (in parallel, resumably), merge them into ``out_dir``, report.

    Args:
        cfg: the collection config; ``cfg.tasks`` are the work items, in dataset order.
        collect_task: ``(task, cfg, shard_dir, progress) -> summary`` (:func:`collect_shard` behind a
            module-level function: worker processes are spawned, so it must pickle).
        out_dir: the dataset directory to write.
        fps, source: the merged dataset's fields.
        num_workers: processes, one task per job; ``0`` or ``1`` collects in this process.
        keep_shards: keep ``<out_dir>.shards`` after the merge.
        overwrite: replace an existing ``out_dir``.
        progress: show a tqdm progress bar over kept episodes.

    Returns:
        ``out_dir``.
    """
    out_dir = Path(out_dir)
    names = list(cfg.tasks)
    shards_root = out_dir.with_name(out_dir.name + ".shards")
    shards_root.mkdir(parents=True, exist_ok=True)
    for stale in shards_root.glob(".*.tmp-*"):
        # half-written shards of a killed run (writers clean up after exceptions themselves)
        shutil.rmtree(stale, ignore_errors=True)
    shard = {t: _shard_path(shards_root, t) for t in names}
    todo = [t for t in names if not _shard_done(shard[t], cfg, t)]
    if len(todo) < len(names):
        logger.info("Resuming: %d of %d task shards already collected in %s.", len(names) - len(todo), len(names), shards_root)

    from tqdm.auto import tqdm

    bar = tqdm(
        total=len(todo) * cfg.episodes_per_task, desc="demos", unit="ep", disable=not progress, dynamic_ncols=True
    )
    results: list[dict[str, Any]] = []
    try:
        if num_workers <= 1 or len(todo) <= 1:

            class _Bar:
                def put(self, item):
                    bar.update(item[1])
                    bar.set_postfix_str(item[0])

            for t in todo:
                results.append(collect_task(t, cfg, shard[t], _Bar()))
        else:
            ctx = mp.get_context("spawn")  # MuJoCo's GL contexts do not survive fork
            with spawn_sync_manager() as manager:
                q = manager.Queue()
                with ctx.Pool(min(num_workers, len(todo)), initializer=exit_with_parent) as pool:
                    pending = [pool.apply_async(collect_task, (t, cfg, shard[t], q)) for t in todo]
                    while pending:
                        try:
                            task, kept, _ = q.get(timeout=0.5)
                            bar.update(kept)
                            bar.set_postfix_str(task)
                        except queue_lib.Empty:
                            pass
                        for r in [r for r in pending if r.ready()]:
                            results.append(r.get())  # re-raises a worker's exception
                            pending.remove(r)
    finally:
        bar.close()
    for r in results:
        logger.info("%s: kept %d, dropped %d of %d attempts (%d steps).", r["task"], r["kept"], r["dropped"], r["attempts"], r["steps"])
    report = expert_success(shard)
    merged = merge_datasets(
        [shard[t] for t in names],
        out_dir,
        overwrite=overwrite,
        source=source,
        collection=asdict(cfg) | {"fps": fps, "expert_success": report},
    )
    table = expert_success_table(report)
    tmp = merged / f".{REPORT_NAME}.tmp-{os.getpid()}"
    tmp.write_text(f"# Expert success per task ({source})\n\n{table}")
    os.replace(tmp, merged / REPORT_NAME)
    meta = EdarDataset(merged).meta
    logger.info("Expert success per task (also in %s):\n%s", merged / REPORT_NAME, table)
    logger.info(
        "Collected %d episodes (%d frames) over %d tasks into %s; dropped %d failed episodes%s.",
        len(meta.episodes),
        meta.num_frames,
        len(names),
        merged,
        meta.dropped_episodes,
        f" ({meta.dropped_per_task})" if meta.dropped_episodes else "",
    )
    if not keep_shards:
        shutil.rmtree(shards_root, ignore_errors=True)
    return merged


def collect_metaworld_demos(
    tasks: str | Sequence[str],
    episodes_per_task: int,
    out_dir: str | Path,
    *,
    image_size: int = 64,
    camera_names: Sequence[str] = ("corner", "corner2"),
    render: bool = True,
    num_workers: int = 2,
    seed: int = 0,
    keep_failed: bool = False,
    max_attempts_per_task: int | None = None,
    steps_after_success: int = 8,
    max_episode_steps: int = 500,
    noise_std: float = 0.0,
    teleop_noise_scale: float = 0.0,
    goal_marker_size: float = 0.0,
    keep_shards: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Collect scripted-expert demonstrations for a Meta-World task set (see the module docstring).

    Args:
        tasks: task names or a set name (``"MT10"``, ``"MT50"``, ``"easy"`` ...).
        episodes_per_task: episodes to keep per task.
        out_dir: the dataset directory to write.
        image_size: square render size.
        camera_names: the views, stacked in this order under ``IMAGE_KEY``.
        render: store images (``False``: state-only dataset, much faster).
        num_workers: processes, one task per job; ``0`` or ``1`` collects in this process.
        seed: the collection seed.
        keep_failed: keep episodes in which the expert failed (flagged ``success=False``).
        max_attempts_per_task: episodes tried per task at most (default ``2 * episodes_per_task``).
        steps_after_success: expert steps recorded after the first success.
        max_episode_steps: Meta-World's horizon.
        noise_std: Gaussian noise on the expert actions (diverse demonstrations).
        teleop_noise_scale: teleoperation-style perturbations of the expert (correlated drift,
            pauses, corrective detours; :class:`~edar_rl.data.demo_noise.TeleopNoise` at this scale,
            its other parameters at their defaults), a stand-in for human demonstrations. ``0``: clean.
            Only successful episodes are kept unless ``keep_failed``; noisier experts fail more, so
            raise ``max_attempts_per_task`` with it.
        goal_marker_size: radius (m) of the goal marker in the rendered views, ``0``: the benchmark's
            (a departure from the benchmark otherwise; :class:`~edar_rl.envs.MetaWorldWrapper`).
        keep_shards: keep ``<out_dir>.shards`` after the merge.
        overwrite: replace an existing ``out_dir``.
        progress: show a tqdm progress bar over kept episodes.

    Returns:
        ``out_dir``.

    Examples:
        >>> collect_metaworld_demos("MT10", 50, "data/mt10_demos", num_workers=2)  # doctest: +SKIP
    """
    from edar_rl.envs.libs.metaworld_tasks import resolve_tasks

    names = list(resolve_tasks(tasks))
    check_collection_args(episodes_per_task, out_dir, overwrite)
    cfg = CollectConfig(
        tasks=names,
        episodes_per_task=int(episodes_per_task),
        image_size=int(image_size),
        camera_names=list(camera_names),
        render=bool(render),
        seed=int(seed),
        keep_failed=bool(keep_failed),
        max_attempts_per_task=max_attempts_per_task,
        steps_after_success=int(steps_after_success),
        max_episode_steps=int(max_episode_steps),
        noise_std=float(noise_std),
        teleop_noise_scale=float(teleop_noise_scale),
        goal_marker_size=float(goal_marker_size),
    )
    return collect_sharded(cfg, _collect_task, out_dir, fps=METAWORLD_FPS, source="metaworld", num_workers=num_workers,
                           keep_shards=keep_shards, overwrite=overwrite, progress=progress)


def check_collection_args(episodes_per_task: int, out_dir: str | Path, overwrite: bool) -> None:
    """Refuse a non-positive ``episodes_per_task`` and an existing ``out_dir`` (unless ``overwrite``), before any
    work."""
    if episodes_per_task < 1:
        raise UserValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}", hint="pass a positive count")
    if Path(out_dir).exists() and not overwrite:
        raise UserFileExistsError(f"{out_dir} already exists",
                                  hint="choose another out_dir, or delete it (or pass overwrite=True) to collect again")


def main(argv: Sequence[str] | None = None) -> Path:
    """CLI: ``python -m edar_rl.data.collect --tasks MT10 --episodes-per-task 50 --out DIR``."""
    p = argparse.ArgumentParser(prog="python -m edar_rl.data.collect", description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", required=True, help="task names or a set name (MT10, MT50, easy, ...)")
    p.add_argument("--episodes-per-task", type=int, required=True)
    p.add_argument("--out", required=True, help="dataset directory to write")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--cameras", nargs="+", default=["corner", "corner2"])
    p.add_argument("--no-render", action="store_true", help="state-only dataset")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep-failed", action="store_true")
    p.add_argument("--max-attempts-per-task", type=int, default=None)
    p.add_argument("--steps-after-success", type=int, default=8)
    p.add_argument("--noise-std", type=float, default=0.0)
    p.add_argument("--teleop-noise", type=float, default=0.0,
                   help="scale of teleoperation-style perturbations (drift, pauses, detours); 0: clean")
    p.add_argument("--keep-shards", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return collect_metaworld_demos(
        args.tasks,
        args.episodes_per_task,
        args.out,
        image_size=args.image_size,
        camera_names=args.cameras,
        render=not args.no_render,
        num_workers=args.workers,
        seed=args.seed,
        keep_failed=args.keep_failed,
        max_attempts_per_task=args.max_attempts_per_task,
        steps_after_success=args.steps_after_success,
        noise_std=args.noise_std,
        teleop_noise_scale=args.teleop_noise,
        keep_shards=args.keep_shards,
        overwrite=args.overwrite,
    )


if __name__ == "__main__":
    main()
