"""Torch thread counts chosen from the usable cores and the processes a command starts.

PyTorch's default is one intra-op thread per visible core and OpenMP threads that
spin while they wait for work. Both go wrong on a shared CPU: beside one other
busy process a 2-thread ``cpu_small`` training step took 709 ms against 178 ms
with one thread (issue 19), because each parallel region waits for its slowest
thread and the spinning threads take the core the other process needs. So:

* :func:`usable_cores` counts the cores this process may run on (CPU affinity and a
  cgroup CPU quota, not the machine's core count);
* :func:`threads_per_process` splits them over the processes a command runs at once
  (training ranks, evaluation or collection workers), at least one each, leaving out the cores
  other jobs keep busy (the 1-minute load average when the command starts): on these 2 cores a
  2-thread step beside one busy process took 285 ms with passive waiting against 200 ms with one
  thread (``benchmarks/bench_threads.py``);
* :func:`passive_openmp_defaults` turns OpenMP's spin-waiting off
  (``OMP_WAIT_POLICY=PASSIVE``); it must run before ``torch`` is imported, since the
  OpenMP runtime reads its environment once, when it loads;
* :func:`configure_threads` applies the count (``torch.set_num_threads``) unless the user
  chose one with ``OMP_NUM_THREADS``, which always wins.

The ``edar-rl`` command calls them before running a recipe
(:func:`edar_rl.cli.main`); evaluation and collection workers pin one thread each.

Examples:
    >>> threads_per_process(processes=2, cores=2)
    1
    >>> threads_per_process(processes=1, cores=16)
    16
    >>> threads_per_process(processes=1, cores=2, busy=1.0)  # another job keeps one core busy
    1
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

__all__ = ["usable_cores", "threads_per_process", "passive_openmp_defaults", "configure_threads"]

logger = logging.getLogger(__name__)


def _cgroup_quota_cores(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    # cgroup v2: "max 100000" or "<quota> <period>"; v1: cpu.cfs_quota_us (-1: none) / cpu.cfs_period_us
    try:
        v2 = root / "cpu.max"
        if v2.exists():
            quota, period = v2.read_text().split()[:2]
            return None if quota == "max" else int(quota) / int(period)
        v1 = root / "cpu" / "cpu.cfs_quota_us"
        if v1.exists():
            quota_us = int(v1.read_text())
            period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
            return None if quota_us <= 0 else quota_us / period
    except (OSError, ValueError):
        return None
    return None


def usable_cores(*, cgroup_root: str | Path = "/sys/fs/cgroup") -> int:
    """Cores this process may use: its CPU affinity, capped by a cgroup CPU quota (at least 1).

    Args:
        cgroup_root: where the cgroup file system is mounted (a parameter for tests).

    Returns:
        The number of cores.
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cores = os.cpu_count() or 1
    quota = _cgroup_quota_cores(Path(cgroup_root))
    if quota is not None:
        cores = min(cores, max(1, math.floor(quota)))
    return max(1, cores)


def threads_per_process(*, processes: int = 1, cores: int | None = None, busy: float = 0.0) -> int:
    """Intra-op threads for each of ``processes`` processes sharing ``cores`` (at least 1).

    Args:
        processes: processes of the command that compute at the same time.
        cores: cores to share (default :func:`usable_cores`).
        busy: cores other jobs keep busy (e.g. the load average before the command starts).

    Returns:
        ``max(1, free // processes)`` with ``free = min(cores, round(cores - busy))``.

    Raises:
        ValueError: if ``processes < 1`` or ``busy < 0``.
    """
    if processes < 1 or busy < 0:
        raise ValueError(f"processes must be >= 1 and busy >= 0, got processes={processes}, busy={busy}.")
    cores = usable_cores() if cores is None else cores
    free = min(cores, math.floor(cores - busy + 0.5))
    return max(1, free // processes)


def passive_openmp_defaults() -> None:
    """Sets ``OMP_WAIT_POLICY=PASSIVE`` (threads sleep instead of spinning between parallel regions).

    Only a default: an explicit ``OMP_WAIT_POLICY`` stays. Effective for this process only
    when called before ``torch`` is imported (and for every process started after it, which
    inherits the environment).
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def configure_threads(*, processes: int = 1, cores: int | None = None, busy: float | None = None) -> int:
    """Sets torch's intra-op thread count for a command running ``processes`` processes at once.

    ``OMP_NUM_THREADS``, when set, is the user's choice and is applied as it is.

    Args:
        processes: computing processes of the command (e.g. evaluation workers, training ranks).
        cores: cores to share (default :func:`usable_cores`).
        busy: cores other jobs keep busy (default: the 1-minute load average, capped at ``cores``).

    Returns:
        The thread count now in effect.
    """
    import torch

    cores = usable_cores() if cores is None else cores
    if busy is None:
        try:
            busy = min(float(cores), os.getloadavg()[0])
        except OSError:  # no load average on this platform
            busy = 0.0
    explicit = os.environ.get("OMP_NUM_THREADS", "").strip()
    if explicit.isdigit() and int(explicit) > 0:
        threads = int(explicit)
    else:
        threads = threads_per_process(processes=processes, cores=cores, busy=busy)
    torch.set_num_threads(threads)
    logger.info("torch threads: %d (%d process(es), %d usable core(s), %.1f busy%s)", threads, processes, cores, busy,
                ", from OMP_NUM_THREADS" if explicit else "")
    return threads
