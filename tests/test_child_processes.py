"""Workers end with a killed parent (edar_rl.child_processes): SIGKILL the parent, the workers go too."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")

# The parent prints its workers' pids, then waits to be killed. `plain` is the pool without the request,
# the behaviour before: its worker outlives the parent (so the check below can tell the two apart).
PARENT = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing as mp
from edar_rl.child_processes import spawn_process_pool, spawn_sync_manager

if __name__ == "__main__":
    if sys.argv[1] == "manager":  # the demo collection's queue server (edar_rl.data.collect)
        manager = spawn_sync_manager()  # held: a collected manager shuts its server down
        print(manager._process.pid, flush=True)
    else:
        pool = (ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) if sys.argv[1] == "plain"
                else spawn_process_pool(1))
        print(pool.submit(os.getpid).result(), flush=True)
    time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")  # an unreaped zombie has ended


def _worker_after_parent_killed(kind: str, tmp_path, wait_s: float) -> tuple[int, bool]:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    # the killed parent's resource tracker frees the pool's semaphores and says so: expected here
    env = {**os.environ, "PYTHONWARNINGS": "ignore:resource_tracker:UserWarning"}
    parent = subprocess.Popen([sys.executable, str(script), kind], stdout=subprocess.PIPE, text=True, env=env)
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)  # no clean-up runs in the parent
        parent.wait(timeout=30)
        deadline = time.monotonic() + wait_s
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        return worker, _alive(worker)
    finally:
        parent.kill()


@pytest.mark.parametrize("kind", ["pool", "manager"])
def test_a_worker_ends_with_its_killed_parent(tmp_path, kind):
    worker, alive = _worker_after_parent_killed(kind, tmp_path, wait_s=30)
    assert not alive, f"{kind} process {worker} outlived its killed parent"


def test_a_plain_pool_worker_outlives_it(tmp_path):
    """What the request changes: without it the worker is still there 3 s after (ours end within a second)."""
    worker, alive = _worker_after_parent_killed("plain", tmp_path, wait_s=3)
    try:
        assert alive
    finally:
        if alive:
            os.kill(worker, signal.SIGKILL)
