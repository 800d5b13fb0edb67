"""Process pools for the per-segment stages, with a clean Ctrl-C.

Workers ignore SIGINT, so an interrupt reaches only the main process; that cancels the queued
jobs and lets the running ones finish (each writes its result atomically), instead of every
worker printing its own KeyboardInterrupt traceback.
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any


def ignore_interrupts() -> None:
    """Pool initializer: leave Ctrl-C to the main process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_in_pool(
    func: Callable[..., Any],
    jobs: Iterable[tuple],
    *,
    workers: int,
    on_result: Callable[[Any], None],
) -> None:
    """Call func(*job) for each job in `workers` spawned processes, passing results as they end."""
    pool = ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=ignore_interrupts
    )
    try:
        futures = [pool.submit(func, *job) for job in jobs]
        for future in as_completed(futures):
            on_result(future.result())
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown()
