"""Segment pools: workers leave Ctrl-C to the main process, which cancels the queued jobs."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from pipeline.core.pools import run_in_pool


def sigint_handler() -> bool:
    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def mark(folder: Path, i: int) -> int:
    (folder / f"{i}.done").write_text("")
    time.sleep(0.3)
    return i


def test_workers_ignore_ctrl_c():
    seen = []
    run_in_pool(sigint_handler, [(), ()], workers=2, on_result=seen.append)
    assert seen == [True, True]


def test_an_interrupt_cancels_the_queued_jobs(tmp_path):
    def interrupt(result):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_in_pool(mark, [(tmp_path, i) for i in range(12)], workers=1, on_result=interrupt)
    assert 1 <= len(list(tmp_path.glob("*.done"))) < 12
