"""Worker processes that are safe to start after torch has run, and that die with their parent.

Two rules for every process pool in wildnav and tilegen:

- Workers are started with the ``spawn`` method. A ``fork``ed child of a process whose torch (OpenMP) thread
  pool has already run deadlocks in its first torch call; a spawned child starts a fresh interpreter and loads
  its own models, once per worker.
- A worker exits within about a second when its parent dies (``kill -9``, a timeout, the OOM killer): on Linux
  through ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, everywhere through a watchdog thread that polls the parent
  pid. Without that, workers blocked on the pool's call queue outlive their parent forever.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
import threading
from multiprocessing.context import BaseContext

#: Environment variable with the CPU thread count for torch and OpenCV (read by
#: :func:`wildnav.features.configure_threads`); pool workers get their share of the cores through it.
THREADS_ENV = "WILDNAV_NUM_THREADS"

#: Seconds between two checks of the parent pid by the watchdog thread.
PARENT_POLL_S = 0.5

_PR_SET_PDEATHSIG = 1
_watching: int | None = None


def pool_context() -> BaseContext:
    """The multiprocessing context for every wildnav/tilegen pool: ``spawn`` (see the module docstring)."""
    return multiprocessing.get_context("spawn")


def die_with_parent(parent_pid: int) -> None:
    """Make this process exit as soon as the process ``parent_pid`` is gone.

    Call it first thing in a worker (a pool ``initializer``), with the pid the parent had when it started
    the pool. Idempotent.
    """
    global _watching
    if _watching == parent_pid:
        return
    _watching = parent_pid
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="wildnav-parent-watch", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    event = threading.Event()
    while not event.wait(PARENT_POLL_S):
        if os.getppid() != parent_pid:
            os._exit(1)


def threads_per_worker(workers: int) -> int:
    """CPU threads each of ``workers`` processes should use so that together they do not oversubscribe."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))
