"""Interrupted writes leave nothing half-written in an artefact; short locks wait their turn."""

from __future__ import annotations

import threading
import time

import pytest

from pipeline.core.workspace import Workspace, atomic_path
from pipeline.results import tables as res


def test_a_failed_atomic_write_leaves_neither_file_nor_temporary(tmp_path):
    target = tmp_path / "last.pt"
    with pytest.raises(KeyboardInterrupt), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"whole")
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]
    assert target.read_bytes() == b"whole"


def test_a_killed_writers_temporary_is_not_published(tmp_path):
    ws = Workspace(tmp_path)
    with ws.publishing("run", "abc", inputs={}, parameters={}, schema_version=1) as (staging, _):
        (staging / "checkpoints").mkdir()
        (staging / "checkpoints" / "last.pt").write_bytes(b"ok")
        (staging / "checkpoints" / ".last.pt.tmp16968").write_bytes(b"torn")
        (staging / ".hidden-but-real").write_bytes(b"kept")
    published = ws.path("run", "abc")
    assert not (published / "checkpoints" / ".last.pt.tmp16968").exists()
    assert set(ws.manifest("run", "abc").files) == {"checkpoints/last.pt", ".hidden-but-real"}


def test_a_second_results_writer_waits_instead_of_failing(tmp_path):
    ws = Workspace(tmp_path)
    order = []

    def first():
        with res.results_lock(ws):
            order.append("first in")
            time.sleep(0.4)
            order.append("first out")

    holder = threading.Thread(target=first)
    holder.start()
    while not order:
        time.sleep(0.01)
    with res.results_lock(ws):
        order.append("second in")
    holder.join()
    assert order == ["first in", "first out", "second in"]
