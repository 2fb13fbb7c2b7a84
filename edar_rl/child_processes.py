"""Worker processes that end with the process that started them.

A killed parent (``kill``, a scheduler's time limit, an out-of-memory kill) runs no clean-up, and its
spawned workers would go on: a comparison's training workers kept writing their cells, so a rerun of the
same command trained those cells twice at once, and evaluation workers stayed blocked on their queues.
On Linux a worker asks the kernel for ``SIGTERM`` when its parent dies (``prctl(PR_SET_PDEATHSIG)``); elsewhere
nothing changes.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing as mp
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing.managers import SyncManager

__all__ = ["exit_with_parent", "spawn_process_pool", "spawn_sync_manager"]

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def exit_with_parent() -> None:
    """Have this process receive ``SIGTERM`` when its parent dies (Linux; a no-op elsewhere).

    Call it first thing in a worker (or pass it as a pool's ``initializer``). The kernel signals when the
    *thread* that started the worker ends, so start workers from a thread that outlives them (the main one).
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    except (OSError, AttributeError) as err:  # a libc without prctl: the worker simply outlives a killed parent
        logger.debug("prctl(PR_SET_PDEATHSIG) unavailable (%s): this worker will not end with its parent", err)
        return
    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # the parent died before the request was made
        os.kill(os.getpid(), signal.SIGTERM)


def spawn_process_pool(max_workers: int) -> ProcessPoolExecutor:
    """A ``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor` whose workers end with this process.

    ``spawn``, not ``fork``: MuJoCo's GL contexts and torch's thread pools do not survive a fork.
    """
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=mp.get_context("spawn"),
                               initializer=exit_with_parent)


def spawn_sync_manager() -> SyncManager:
    """A started ``spawn`` :class:`~multiprocessing.managers.SyncManager` (``ctx.Manager()``) whose server
    process ends with this process; use it as a context manager to shut it down."""
    manager = SyncManager(ctx=mp.get_context("spawn"))
    manager.start(exit_with_parent)
    return manager
