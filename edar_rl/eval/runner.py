"""Deterministic, resumable, fault-tolerant parallel episode runner.

Every benchmark protocol in :mod:`edar_rl.eval` reduces to a list of
:class:`~edar_rl.eval.episode.EpisodeSpec` work items — ``(task, episode_index, seed)``
plus an optional JSON payload (a CALVIN chain, say) — and an episode function that runs
one of them (:mod:`edar_rl.eval.episode`). :func:`run_episodes` runs them on
``num_workers`` spawned processes (or in-process with ``num_workers=0``, or on
Ray), and guarantees:

* **Determinism independent of scheduling.** An item's result depends only on
  the item and the policy: each worker builds a *fresh* env for every item with
  ``env_factory(task, episode_index, seed)``, re-seeds torch / numpy / random
  with the item's seed, and rolls out under
  ``set_exploration_type(ExplorationType.DETERMINISTIC)``. Which worker runs an
  item, and when other items end, cannot change it. Results are returned sorted
  by ``(task, episode_index)``.
* **Resumability.** Each finished item is appended to ``episodes.jsonl``
  (one JSON object per line, flushed and fsync'ed). A run started again on the
  same ``out_dir`` skips the items already there; a torn last line left by a
  kill is dropped; items recorded with an ``"error"`` are run again (the later
  line wins). ``run.json`` stores the protocol so that a resumed run with
  different settings fails loudly instead of mixing results.
* **No silent hang.** A worker that raises, dies (segfault, OOM kill) or exceeds
  ``episode_timeout_s`` is reported with the item's task, episode index and seed;
  the item is retried ``max_retries`` times on a fresh process, then either the
  run stops with :class:`EpisodeFailedError` (``on_error="raise"``, the default;
  finished results stay on disk, so rerunning resumes) or the failure is
  recorded in the item's line with an ``"error"`` field (``on_error="record"``).

Devices: the simulators run on the CPU; a policy factory puts its policy where it was asked to
(:class:`~edar_rl.agent.AgentPolicyFactory`'s ``device``). The workers of one GPU share it, each with
its own CUDA context (spawned processes: CUDA does not survive a fork); on several GPUs worker ``i``
uses GPU ``i % count`` (:func:`~edar_rl.devices.assign_worker_gpu`).

How policies reach workers: pass ``policy_factory``, a **picklable** callable
``policy_factory(task) -> policy`` (a module-level function, a
:func:`functools.partial`, or an instance of a module-level class — e.g. one
holding a checkpoint path and loading it with ``from_pretrained``). It is called
at most once per task in each worker; share one loaded model across tasks by
caching inside the factory. ``policy`` is any callable ``TensorDict ->
TensorDict`` (a ``TensorDictModule``, a scripted expert). The same rule applies
to ``env_factory``: the caller appends ``VisualTokens`` /
``LatentActionTransform`` etc. inside it.

The rollout itself is TorchRL's :meth:`~torchrl.envs.EnvBase.rollout` with
``break_when_any_done=True`` (:func:`~edar_rl.eval.episode.rollout_with_stats`);
nothing steps an env by hand. We do not use
:class:`torchrl.collectors.Evaluator` / ``MultiSyncDataCollector`` because they
keep one env per worker and hand out trajectories in completion order, which
ties the episode-to-initial-state assignment to scheduling — exactly what the
official protocols forbid.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import multiprocessing as mp
import os
import queue
import time
import traceback
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypedDict

import torch
from tensordict import TensorDictBase

from edar_rl.eval.episode import EpisodeFn, EpisodeSpec, rollout_episode, save_video, specs_from

if TYPE_CHECKING:
    from typing_extensions import Unpack

__all__ = [
    "EpisodeSpec",
    "EpisodeFailedError",
    "EpisodeLog",
    "EpisodeFn",
    "RunOptions",
    "run_episodes",
    "run_protocol",
    "rollout_episode",
    "save_video",
    "DETERMINISTIC_FIELDS",
    "specs_from",
    "write_results",
    "count_note",
]

logger = logging.getLogger(__name__)

_has_ray = importlib.util.find_spec("ray") is not None

#: Fields of an episode record that depend only on the item and the policy
#: (``wall_s``, ``worker`` and ``attempts`` depend on scheduling).
DETERMINISTIC_FIELDS: tuple[str, ...] = (
    "task",
    "episode_index",
    "seed",
    "success",
    "length",
    "env_steps",
    "success_step",
    "return",
)

EPISODES_FILE = "episodes.jsonl"
RUN_FILE = "run.json"


class EpisodeFailedError(RuntimeError):
    """An episode failed on every attempt (raised, crashed its worker, or timed out)."""

    def __init__(self, spec: EpisodeSpec, attempts: int, error: str):
        self.spec = spec
        self.attempts = attempts
        self.error = error
        super().__init__(
            f"Evaluation episode {spec.describe()} failed {attempts} time(s); last error:\n{error}\n"
            "Results of finished episodes are kept in episodes.jsonl: fix the cause and rerun with the "
            "same out_dir to resume, or pass on_error='record' to log the failure and continue."
        )


# ----------------------------------------------------------------------------- the JSONL log
class EpisodeLog:
    """Append-only ``episodes.jsonl`` with torn-line recovery.

    Args:
        path: the JSONL file.
        index_key: the record's field that, with ``"task"``, names an episode. Defaults to
            ``"episode_index"``.
    """

    def __init__(self, path: str | Path, *, index_key: str = "episode_index"):
        self.path = Path(path)
        self.index_key = index_key

    def _readable(self, rec: Any) -> bool:
        return isinstance(rec, dict) and "task" in rec and self.index_key in rec

    def load(self) -> dict[tuple[str, int], dict]:
        """Read the finished records, dropping a torn or unparsable line (rewritten atomically)."""
        if not self.path.exists():
            return {}
        good, bad = [], 0
        for line in self.path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                rec = None
            if self._readable(rec):
                good.append(rec)
            else:
                bad += 1
        if bad:
            logger.warning("Dropped %d unreadable line(s) from %s (a run was killed mid-write).", bad, self.path)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in good))
            os.replace(tmp, self.path)
        return {(r["task"], int(r[self.index_key])): r for r in good}

    def append(self, record: Mapping[str, Any]) -> None:
        """Append one record and make it durable before returning."""
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())


# ----------------------------------------------------------------------------- workers
@dataclasses.dataclass
class _Job:
    env_factory: Callable[..., Any]
    policy_factory: Callable[[str], Any] | None
    policy: Any
    episode_fn: EpisodeFn
    video_keys: frozenset
    video_dir: str | None


class _WorkerState:
    """Per-process cache of policies, one per task."""

    def __init__(self, job: _Job):
        self.job = job
        self.policies: dict[str, Any] = {}

    def policy_for(self, task: str):
        if self.job.policy is not None:
            return self.job.policy
        if task not in self.policies:
            self.policies[task] = self.job.policy_factory(task)
        return self.policies[task]

    def run(self, spec: EpisodeSpec) -> dict:
        video_path = None
        if spec.key in self.job.video_keys:
            safe = spec.task.replace("/", "_")
            video_path = str(Path(self.job.video_dir) / f"{safe}_{spec.episode_index:04d}")
        kwargs = {"video_path": video_path} if video_path is not None else {}
        return self.job.episode_fn(spec, self.job.env_factory, self.policy_for(spec.task), **kwargs)


def _worker_main(worker_id: int, job: _Job, inbox, outbox) -> None:
    from edar_rl.child_processes import exit_with_parent
    from edar_rl.devices import assign_worker_gpu

    exit_with_parent()  # a killed parent's workers would stay blocked on their inboxes
    torch.set_num_threads(1)  # one core per worker: N workers must not oversubscribe N cores
    assign_worker_gpu(worker_id)  # several GPUs: "cuda" in this worker is GPU worker_id % count
    state = _WorkerState(job)
    while True:
        spec = inbox.get()
        if spec is None:
            return
        outbox.put(("start", worker_id, spec.key, None, 0.0))
        t0 = time.perf_counter()
        try:
            rec = state.run(spec)
            outbox.put(("ok", worker_id, spec.key, rec, time.perf_counter() - t0))
        except BaseException:  # noqa: BLE001 - every failure must reach the parent
            outbox.put(("error", worker_id, spec.key, traceback.format_exc(), time.perf_counter() - t0))


class _Proc:
    def __init__(self, ctx, worker_id: int, job: _Job, outbox):
        self.worker_id = worker_id
        self.inbox = ctx.Queue()
        self.process = ctx.Process(
            target=_worker_main, args=(worker_id, job, self.inbox, outbox), daemon=True, name=f"edar-eval-{worker_id}"
        )
        self.process.start()
        self.item: EpisodeSpec | None = None
        self.deadline = float("inf")
        self.started = False  # has this process picked up an item yet (imports done)?

    def assign(self, spec: EpisodeSpec, timeout: float, start_timeout: float) -> None:
        self.item = spec
        # Until the worker acknowledges the item, allow for its interpreter start-up too.
        self.deadline = time.monotonic() + timeout + (0.0 if self.started else start_timeout)
        self.inbox.put(spec)

    def acknowledge(self, timeout: float) -> None:
        self.started = True
        self.deadline = time.monotonic() + timeout

    def stop(self, kill: bool = False) -> None:
        if kill:
            self.process.kill()
        else:
            try:
                self.inbox.put(None)
            except (OSError, ValueError):
                pass
            self.process.join(timeout=10)
            if self.process.is_alive():
                self.process.kill()
        self.process.join(timeout=10)
        self.inbox.close()


# ----------------------------------------------------------------------------- the driver
def _check_run_file(out_dir: Path, protocol: Mapping[str, Any] | None, overwrite: bool) -> None:
    run_file = out_dir / RUN_FILE
    episodes = out_dir / EPISODES_FILE
    if overwrite:
        for p in (run_file, episodes):
            p.unlink(missing_ok=True)
    if protocol is None:
        return
    protocol = json.loads(json.dumps(protocol))  # normalise tuples -> lists
    if run_file.exists():
        previous = json.loads(run_file.read_text())
        if previous != protocol:
            diff = sorted(k for k in set(previous) | set(protocol) if previous.get(k) != protocol.get(k))
            raise ValueError(
                f"{out_dir} holds results of a different evaluation (differs in {diff}). "
                "Use another out_dir, or pass overwrite=True to discard the old results."
            )
    else:
        run_file.write_text(json.dumps(protocol, indent=2))


def run_episodes(
    specs: Sequence[EpisodeSpec],
    env_factory: Callable[..., Any],
    *,
    policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
    policy_factory: Callable[[str], Any] | None = None,
    episode_fn: EpisodeFn = rollout_episode,
    num_workers: int = 1,
    backend: Literal["process", "ray"] = "process",
    out_dir: str | Path | None = None,
    protocol: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    episode_timeout_s: float = 1800.0,
    worker_start_timeout_s: float = 300.0,
    max_retries: int = 1,
    on_error: Literal["raise", "record"] = "raise",
    video_episodes: Collection[tuple[str, int]] = (),
    progress: bool = False,
    ray_address: str | None = None,
) -> list[dict]:
    """Run evaluation items, in parallel, resumably; return one record per item.

    Args:
        specs: the work items; ``(task, episode_index)`` must be unique.
        env_factory: picklable ``env_factory(task, episode_index, seed) ->
            EnvBase``, called once per item in the worker.
        policy: picklable policy shared by all tasks (exclusive with
            ``policy_factory``).
        policy_factory: picklable ``policy_factory(task) -> policy``, called at
            most once per task per worker.
        episode_fn: runs one item (default :func:`rollout_episode`; CALVIN
            chains use their own). Must be a module-level function.
        num_workers: worker processes; ``0`` runs in this process (no timeout
            enforcement, useful for debugging and unpicklable policies).
        backend: ``"process"`` (spawned processes) or ``"ray"`` (one Ray task per
            item, at most ``num_workers`` at once, with the same retries and records; needs
            ``pip install "torch==2.13.0" -e ".[ray]"``). Ray is started locally with ``num_workers`` CPUs
            unless it is already initialised, or ``ray_address`` / ``RAY_ADDRESS`` names a cluster.
        out_dir: where ``episodes.jsonl``, ``run.json`` and ``videos/`` go;
            ``None`` keeps results in memory only (no resume).
        protocol: JSON-able description of the evaluation, stored in
            ``run.json`` and compared on resume.
        overwrite: discard previous results in ``out_dir``.
        episode_timeout_s: wall-clock limit per item, from the moment a worker
            picks it up to its result (includes building the env, and the
            policy for the worker's first item of a task).
        worker_start_timeout_s: extra allowance for a fresh worker process to
            start (interpreter, imports) before it picks up its first item.
        max_retries: extra attempts for an item that failed.
        on_error: ``"raise"`` stops the run with :class:`EpisodeFailedError` after
            the retries; ``"record"`` writes ``success=False`` with the error and
            goes on.
        video_episodes: ``(task, episode_index)`` pairs to film (needs the env to
            render :data:`~edar_rl.keys.IMAGE_KEY`).
        progress: show a tqdm progress bar.
        ray_address: the Ray cluster to run on with ``backend="ray"`` (``"auto"``: the one
            ``ray start --head`` started on this machine; ``"ray://host:10001"``: a remote head);
            ``None``: ``RAY_ADDRESS`` or a local instance. Every node needs edar_rl installed, and
            videos are written on the node that ran the episode.

    Returns:
        Records sorted by ``(task, episode_index)``: the spec fields plus what
        ``episode_fn`` returned, ``attempts``, ``wall_s`` and ``worker``.

    Examples:
        >>> specs = [EpisodeSpec("reach-v3", i, seed=i, max_steps=500) for i in range(2)]
        >>> records = run_episodes(specs, make_env, policy_factory=make_expert, num_workers=2,
        ...                        out_dir="runs/eval")  # doctest: +SKIP
    """
    if (policy is None) == (policy_factory is None):
        raise ValueError("Pass exactly one of policy= (shared by all tasks) or policy_factory= (task -> policy).")
    if on_error not in ("raise", "record"):
        raise ValueError(f"on_error must be 'raise' or 'record', got {on_error!r}.")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}.")
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})[:5]
        raise ValueError(f"Duplicate (task, episode_index) work items: {dup}.")

    log: EpisodeLog | None = None
    done: dict[tuple[str, int], dict] = {}
    video_dir = None
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        _check_run_file(out, protocol, overwrite)
        log = EpisodeLog(out / EPISODES_FILE)
        done = log.load()
        video_dir = str(out / "videos")
    wanted = set(keys)
    # Items recorded as env errors (on_error="record") are run again: the cause may be fixed now.
    done = {k: v for k, v in done.items() if k in wanted and "error" not in v}
    video_keys = frozenset((t, int(i)) for t, i in video_episodes)
    if video_keys:
        if video_dir is None:
            raise ValueError("video_episodes needs out_dir= (videos are written to out_dir/videos).")
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    todo = [s for s in specs if s.key not in done]
    if done:
        logger.info("Resuming: %d of %d episodes already in %s.", len(done), len(specs), log.path)

    job = _Job(env_factory, policy_factory, policy, episode_fn, video_keys, video_dir)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), initial=len(done), desc="eval", unit="ep")

    results = dict(done)

    def finish(spec: EpisodeSpec, rec: dict, attempts: int, wall: float, worker: int) -> None:
        full = {
            "task": spec.task,
            "episode_index": spec.episode_index,
            "seed": spec.seed,
            **rec,
            "attempts": attempts,
            "wall_s": round(wall, 4),
            "worker": worker,
        }
        results[spec.key] = full
        if log is not None:
            log.append(full)
        if bar is not None:
            bar.update(1)
            ok = [r["success"] for r in results.values()]
            bar.set_postfix(success=f"{sum(ok) / len(ok):.2f}")

    def fail(spec: EpisodeSpec, attempts: int, error: str, worker: int) -> None:
        if on_error == "raise":
            raise EpisodeFailedError(spec, attempts, error)
        logger.error("Episode %s failed %d time(s), recorded as a failure:\n%s", spec.describe(), attempts, error)
        finish(spec, {"success": False, "error": error}, attempts, 0.0, worker)

    try:
        if not todo:
            pass
        elif backend == "ray":
            _run_ray(todo, job, num_workers, episode_timeout_s, max_retries, finish, fail, ray_address)
        elif backend != "process":
            raise ValueError(f"backend must be 'process' or 'ray', got {backend!r}.")
        elif num_workers == 0:
            _run_inline(todo, job, max_retries, finish, fail)
        else:
            _run_processes(todo, job, num_workers, episode_timeout_s, worker_start_timeout_s, max_retries, finish, fail)
    finally:
        if bar is not None:
            bar.close()
    return [results[k] for k in sorted(results, key=lambda k: (k[0], k[1]))]


def _run_inline(todo, job, max_retries, finish, fail) -> None:
    state = _WorkerState(job)
    for spec in todo:
        for attempt in range(1, max_retries + 2):
            t0 = time.perf_counter()
            try:
                rec = state.run(spec)
            except Exception:  # noqa: BLE001
                err = traceback.format_exc()
                logger.warning("Episode %s raised (attempt %d):\n%s", spec.describe(), attempt, err)
                if attempt == max_retries + 1:
                    fail(spec, attempt, err, 0)
                continue
            finish(spec, rec, attempt, time.perf_counter() - t0, 0)
            break


def _run_processes(todo, job, num_workers, timeout, start_timeout, max_retries, finish, fail) -> None:
    ctx = mp.get_context("spawn")  # fork would copy simulator/GL state and torch threads
    outbox = ctx.Queue()
    pending: list[EpisodeSpec] = list(reversed(todo))  # pop() from the end = in order
    attempts: dict[tuple[str, int], int] = {}
    n = min(num_workers, len(todo))
    procs = {i: _Proc(ctx, i, job, outbox) for i in range(n)}
    next_id = n

    def dispatch(p: _Proc) -> None:
        if pending:
            spec = pending.pop()
            attempts[spec.key] = attempts.get(spec.key, 0) + 1
            p.assign(spec, timeout, start_timeout)
        else:
            p.item = None

    def failed(p: _Proc, spec: EpisodeSpec, error: str) -> None:
        a = attempts[spec.key]
        logger.warning("Episode %s failed on worker %d (attempt %d):\n%s", spec.describe(), p.worker_id, a, error)
        if a <= max_retries:
            pending.append(spec)  # retried next, on whichever worker is free
        else:
            fail(spec, a, error, p.worker_id)

    try:
        for p in procs.values():
            dispatch(p)
        while any(p.item is not None for p in procs.values()):
            try:
                kind, wid, key, payload, wall = outbox.get(timeout=0.5)
            except queue.Empty:
                kind = None
            if kind is not None:
                p = procs.get(wid)
                if p is None or p.item is None or p.item.key != tuple(key):
                    continue  # a late message from a worker we already replaced
                if kind == "start":
                    p.acknowledge(timeout)
                    continue
                spec = p.item
                p.item = None
                if kind == "ok":
                    finish(spec, payload, attempts[spec.key], wall, wid)
                else:
                    failed(p, spec, payload)
                dispatch(p)
                continue
            # No message: look for dead or stuck workers.
            now = time.monotonic()
            for wid in list(procs):
                p = procs[wid]
                if p.item is None:
                    continue
                dead = not p.process.is_alive()
                late = now > p.deadline
                if not (dead or late):
                    continue
                spec = p.item
                if dead:
                    code = p.process.exitcode
                    why = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                    error = f"worker process {wid} died ({why}) while running the episode"
                else:
                    error = f"episode exceeded episode_timeout_s={timeout:g} s; worker {wid} was killed"
                p.item = None
                p.stop(kill=True)
                del procs[wid]
                replacement = _Proc(ctx, next_id, job, outbox)
                procs[next_id] = replacement
                next_id += 1
                failed(p, spec, error)
                dispatch(replacement)
    finally:
        for p in procs.values():
            p.stop(kill=p.item is not None)
        outbox.close()


def _init_ray(num_workers: int, address: str | None) -> None:
    import ray

    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        logger.info("Connecting to the Ray cluster at %s.", address)
        ray.init(address=address)
    else:
        # Ray starts its workers at niceness 15 (its default `worker_niceness`), so beside any other busy
        # process they get a few percent of a core: a toy Meta-World episode took 102 s instead of 5.5 s
        # beside one training job. The episodes are the work here, as the process backend's workers are: nice 0,
        # unless the user set RAY_worker_niceness. Ray reads it when it starts its raylet, inside ray.init: the
        # variable is the caller's again afterwards (processes it starts later are not made nice-0 Ray users).
        ours = "RAY_worker_niceness" not in os.environ
        if ours:
            os.environ["RAY_worker_niceness"] = "0"
        try:
            # a local instance with one CPU per worker: Ray schedules one episode per CPU
            ray.init(num_cpus=max(num_workers, 1), include_dashboard=False)
        finally:
            if ours:
                os.environ.pop("RAY_worker_niceness", None)


def _run_ray(todo, job, num_workers, timeout, max_retries, finish, fail, address=None) -> None:
    if not _has_ray:
        from edar_rl.errors import UserValueError

        raise UserValueError("backend='ray' needs Ray, which is not installed",
                             hint='pip install "torch==2.13.0" -e ".[ray]" from the edar_rl checkout (or use backend=process)')
    import ray

    _init_ray(num_workers, address)
    # Ray's own task retries are off: a failed or crashed episode is retried here, like the
    # process backend does, so that it is counted in `attempts` and reported.
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_run_one)
    job_ref = ray.put(job)
    pending = list(reversed(todo))
    attempts: dict[tuple[str, int], int] = {}
    running: dict[Any, tuple[EpisodeSpec, float]] = {}
    limit = max(num_workers, 1)
    while pending or running:
        while pending and len(running) < limit:
            spec = pending.pop()
            attempts[spec.key] = attempts.get(spec.key, 0) + 1
            running[remote.remote(job_ref, spec)] = (spec, time.monotonic())
        ready, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
        errors = []
        for ref in ready:
            spec, t0 = running.pop(ref)
            try:
                rec, wall = ray.get(ref)
                finish(spec, rec, attempts[spec.key], wall, -1)
            except Exception:  # noqa: BLE001 - a Ray task error or a dead Ray worker
                errors.append((spec, traceback.format_exc()))
        now = time.monotonic()
        for ref, (spec, t0) in list(running.items()):
            if now - t0 > timeout:
                ray.cancel(ref, force=True)
                running.pop(ref)
                errors.append((spec, f"episode exceeded episode_timeout_s={timeout:g} s; Ray task cancelled"))
        for spec, err in errors:
            logger.warning("Episode %s failed on Ray (attempt %d):\n%s", spec.describe(), attempts[spec.key], err)
            if attempts[spec.key] <= max_retries:
                pending.append(spec)
            else:
                fail(spec, attempts[spec.key], err, -1)


def _ray_run_one(job: _Job, spec: EpisodeSpec) -> tuple[dict, float]:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    return _WorkerState(job).run(spec), time.perf_counter() - t0


def write_results(out_dir: str | Path, protocol: Mapping[str, Any], summary: Mapping[str, Any],
                  records: Sequence[Mapping[str, Any]], markdown: str) -> None:
    """Write ``results.json`` (protocol, summary, every episode) and ``results.md``, each atomically.

    Shared by every benchmark protocol, so a kill while writing never leaves a half result file.
    """
    from edar_rl.checkpoint import atomic_write_bytes

    out = Path(out_dir)
    payload = {"protocol": dict(protocol), **summary, "episodes": list(records)}
    atomic_write_bytes(out / "results.json", json.dumps(payload, indent=2).encode())
    atomic_write_bytes(out / "results.md", markdown.encode())


def count_note(count: int, what: str, errors: int) -> str:
    """``"<count> <what>[, <errors> ended in an env error (counted as failures)]."``, for results.md."""
    note = f", {errors} ended in an env error (counted as failures)" if errors else ""
    return f"{count} {what}{note}."


class RunOptions(TypedDict, total=False):
    """How a protocol's episodes run: the keyword arguments of :func:`run_episodes` that every
    ``evaluate_*`` protocol passes through (see :func:`run_episodes` for each one's meaning).

    Keys: ``num_workers`` (int), ``backend`` (``"process"`` | ``"ray"``), ``overwrite`` (bool),
    ``episode_timeout_s`` (float), ``worker_start_timeout_s`` (float), ``max_retries`` (int),
    ``on_error`` (``"raise"`` | ``"record"``), ``video_episodes`` (``(task, episode_index)``
    pairs), ``progress`` (bool) and ``ray_address`` (str | None).
    """

    num_workers: int
    backend: Literal["process", "ray"]
    overwrite: bool
    episode_timeout_s: float
    worker_start_timeout_s: float
    max_retries: int
    on_error: Literal["raise", "record"]
    video_episodes: Collection[tuple[str, int]]
    progress: bool
    ray_address: str | None


def run_protocol(
    specs: Sequence[EpisodeSpec],
    env_factory: Callable[..., Any],
    *,
    protocol: Mapping[str, Any],
    aggregate: Callable[[list[dict]], dict],
    markdown: Callable[[dict], str],
    policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
    policy_factory: Callable[[str], Any] | None = None,
    episode_fn: EpisodeFn = rollout_episode,
    out_dir: str | Path | None = None,
    **run_options: Unpack[RunOptions],
) -> dict:
    """The tail every benchmark protocol shares: run the items, aggregate, write the results.

    Args:
        specs: the protocol's work items.
        env_factory: picklable ``env_factory(task, episode_index, seed)``.
        protocol: JSON-able description, stored in ``run.json`` and ``results.json``.
        aggregate: ``records -> summary`` (e.g. :func:`~edar_rl.eval.metaworld.aggregate_metaworld`).
        markdown: ``summary -> results.md`` text.
        policy: picklable policy shared by all tasks (exclusive with ``policy_factory``).
        policy_factory: picklable ``task -> policy``.
        episode_fn: runs one item (CALVIN's chains have their own).
        out_dir: where the log and the results go; ``None`` keeps them in memory.
        **run_options: how the episodes run, see :class:`RunOptions`.

    Returns:
        ``aggregate(records)`` plus ``"episodes"`` (every record); the same is written to
        ``results.json`` (and the table to ``results.md``) when ``out_dir`` is given.
    """
    records = run_episodes(
        specs, env_factory, policy=policy, policy_factory=policy_factory, episode_fn=episode_fn, out_dir=out_dir,
        protocol=protocol, **run_options,
    )
    summary = aggregate(records)
    if out_dir is not None:
        write_results(out_dir, protocol, summary, records, markdown(summary))
    return {**summary, "episodes": records}
