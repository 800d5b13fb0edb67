"""Segment pools: workers leave Ctrl-C to the main process, which cancels the queued jobs, and
die with it when it is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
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


def _children(pid: int) -> list[int]:
    """The processes whose parent is pid (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_killed_main_process_leaves_no_worker_behind(tmp_path):
    code = (
        "import time\n"
        "from pipeline.core.pools import run_in_pool\n"
        "run_in_pool(time.sleep, [(120,)], workers=1, on_result=print)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    main = subprocess.Popen([sys.executable, "-c", code], env=env)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            # the spawn start method runs a resource tracker too: wait for the sleeping worker
            workers = [p for p in _children(main.pid) if "spawn_main" in _cmdline(p)]
            if workers and all("pipe_handle" in _cmdline(p) for p in workers):
                break
            time.sleep(0.2)
        assert workers, "the pool started no worker"
        time.sleep(1.0)  # the worker has run its initializer once it is sleeping in the job
        main.kill()
        main.wait(10)
        deadline = time.monotonic() + 15
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(p) for p in workers)
    finally:
        main.kill()
        for pid in filter(_alive, workers):
            os.kill(pid, signal.SIGKILL)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""
