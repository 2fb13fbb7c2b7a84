"""The Ray backend on a local Ray instance (2 CPUs): the process backend's records and guarantees."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from edar_rl.eval.runner import DETERMINISTIC_FIELDS, EpisodeFailedError, run_episodes, specs_from

from _eval_standins import GoalSeeker, StandInFactory

ray = pytest.importorskip("ray")

pytestmark = pytest.mark.ray

SPECS = specs_from(["task-a", "task-b"], 3, seed=100, max_steps=50)


def _det(records):
    return [{k: r.get(k) for k in DETERMINISTIC_FIELDS} for r in records]


@pytest.fixture(scope="module")
def local_ray():
    # Ray workers are fresh interpreters: they find the stand-ins (a test folder) through PYTHONPATH
    path = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    mp = pytest.MonkeyPatch()
    mp.setenv("RAY_worker_niceness", "0")  # as edar_rl's own local instance (see the last test)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield
    ray.shutdown()
    mp.undo()


def test_records_identical_to_the_process_backend(local_ray, tmp_path):
    ref = run_episodes(SPECS, StandInFactory(), policy=GoalSeeker(), num_workers=1, out_dir=tmp_path / "proc")
    got = run_episodes(SPECS, StandInFactory(), policy=GoalSeeker(), num_workers=2, backend="ray",
                       out_dir=tmp_path / "ray")
    assert _det(got) == _det(ref)
    assert {r["success"] for r in got} == {True, False}  # the stand-in task is neither always solved nor never
    # resumable like the process backend: a rerun finds every episode in episodes.jsonl
    again = run_episodes(SPECS, StandInFactory(), policy=GoalSeeker(), num_workers=2, backend="ray",
                         out_dir=tmp_path / "ray")
    assert again == got


def test_killed_worker_is_retried_and_reported(local_ray, tmp_path, caplog):
    specs = specs_from(["killed_once", "task-a"], 1, seed=7, max_steps=50)
    factory = StandInFactory(marker_dir=tmp_path)
    with caplog.at_level(logging.WARNING, logger="edar_rl.eval.runner"):
        killed, other = run_episodes(specs, factory, policy=GoalSeeker(), num_workers=2, backend="ray")
    assert (killed["task"], killed["attempts"], other["attempts"]) == ("killed_once", 2, 1)
    assert "task='killed_once' episode_index=0 seed=7 failed on Ray (attempt 1)" in caplog.text
    assert "WorkerCrashedError" in caplog.text
    # the retried episode ran to its end: the record of a run in which nothing was killed
    clean = run_episodes(specs[:1], factory, policy=GoalSeeker(), num_workers=0)
    assert _det([killed]) == _det(clean)


def test_out_of_retries_is_raised_or_recorded(local_ray, tmp_path):
    specs = specs_from(["dies"], 1, seed=3, max_steps=50)
    with pytest.raises(EpisodeFailedError, match="task='dies' episode_index=0 seed=3 failed 1 time"):
        run_episodes(specs, StandInFactory(), policy=GoalSeeker(), num_workers=1, backend="ray", max_retries=0)
    (rec,) = run_episodes(specs, StandInFactory(), policy=GoalSeeker(), num_workers=1, backend="ray",
                          max_retries=0, on_error="record")
    assert rec["success"] is False and "error" in rec and rec["attempts"] == 1


_WORKER_NICENESS = """
import os, ray
from edar_rl.eval.runner import _init_ray
_init_ray(1, None)
print("niceness", ray.get(ray.remote(num_cpus=1)(lambda: os.nice(0)).remote()))
print("left in the environment:", os.environ.get("RAY_worker_niceness"))
ray.shutdown()
"""


def test_a_local_instance_runs_its_episodes_at_the_callers_priority():
    # Ray's default starts workers at niceness 15: beside any busy process they crawl (a fresh
    # interpreter, so this instance is not the module's)
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_worker_niceness")}
    proc = subprocess.run([sys.executable, "-c", _WORKER_NICENESS], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reported = [line.split()[1] for line in proc.stdout.splitlines() if line.startswith("niceness ")]
    assert reported == [str(os.nice(0))], proc.stdout[-2000:]  # whole values: "1" is no match for "15"
    assert "left in the environment: None" in proc.stdout  # the caller's environment is as it was
