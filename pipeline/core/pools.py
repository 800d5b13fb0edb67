"""Process pools for the per-segment stages, with a clean Ctrl-C.

Workers ignore SIGINT, so an interrupt reaches only the main process; that cancels the queued
jobs and lets the running ones finish (each writes its result atomically), instead of every
worker printing its own KeyboardInterrupt traceback. On Linux a worker also dies with the main
process (a `kill` of the run must not leave orphans writing into a staging folder that the
rerun resumes).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import signal
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent() -> None:
    """Ask Linux to SIGTERM this process when the process that started it exits."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def worker_init() -> None:
    """Pool initializer: leave Ctrl-C to the main process, and end with it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()


def run_in_pool(
    func: Callable[..., Any],
    jobs: Iterable[tuple],
    *,
    workers: int,
    on_result: Callable[[Any], None],
) -> None:
    """Call func(*job) for each job in `workers` spawned processes, passing results as they end."""
    pool = ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=worker_init
    )
    try:
        futures = [pool.submit(func, *job) for job in jobs]
        for future in as_completed(futures):
            on_result(future.result())
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown()
