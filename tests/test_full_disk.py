"""A full disk during embed (memory-mapped arrays) and train (torch.save) is exit 8, one line."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.workspace import Workspace
from tests.factories.dataset import make_dataset
from tests.factories.disk import FullDisk
from tests.factories.toy import toy_workspace
from tests.test_train_cli import TINY

runner = CliRunner()


@pytest.fixture
def disk(request):
    """A FullDisk on the folder the test names through `disk.mount_on(folder)`, closed after."""
    made = []

    def mount_on(folder: Path) -> FullDisk:
        made.append(FullDisk(folder))
        return made[-1]

    yield mount_on
    for one in made:
        one.close()


def _one_error_line(result, code: int = 8) -> str:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    return errors[0]


def _no_space(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_embed_on_a_full_disk_is_exit_8_not_sigbus(tmp_path, monkeypatch, disk):
    ws = Workspace(tmp_path / "ws")
    make_dataset(ws, frames_per_split={"train": 64, "validation": 8, "test": 8})
    small = disk(ws.kind_dir("embeddings"))
    if small.mounted:  # room for the array's header and last byte only: the map would SIGBUS
        real_open = np.lib.format.open_memmap

        def fill_then_open(*args, **kwargs):
            small.fill(leave=2 * 4096)
            return real_open(*args, **kwargs)

        monkeypatch.setattr(np.lib.format, "open_memmap", fill_then_open)
    else:
        monkeypatch.setattr(os, "posix_fallocate", _no_space)
    args = ["--workspace", str(ws.root), "embed", "--clip", "tiny", "--workers", "0"]
    result = runner.invoke(app, [*args, "--noise", "none"])
    line = _one_error_line(result)
    assert "No space left on device" in line and "free space" in line


def test_train_on_a_full_disk_is_exit_8_not_a_torch_traceback(tmp_path, monkeypatch, disk):
    toy = toy_workspace(tmp_path / "ws")
    small = disk(toy.ws.kind_dir("run"))
    real_save = torch.save

    def full_then_save(obj, where, *args, **kwargs):
        if small.mounted:
            small.fill()
            return real_save(obj, where, *args, **kwargs)
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", full_then_save)
    args = ["--workspace", str(toy.ws.root), "train", "--stage", "dcg"]
    result = runner.invoke(app, [*args, "--concepts", toy.concepts, *TINY])
    line = _one_error_line(result)
    assert "free space" in line
    if small.mounted:
        assert "No space left on device" in line


def test_preallocation_without_fallocate_writes_the_holes_and_keeps_the_data(tmp_path, monkeypatch):
    from pipeline.core.disk import preallocate

    path = tmp_path / "a.npy"
    array = np.lib.format.open_memmap(path, mode="w+", dtype=np.float16, shape=(4096, 64))
    array[7] = 1.5
    array.flush()

    def unsupported(*_args):
        raise OSError(errno.EOPNOTSUPP, os.strerror(errno.EOPNOTSUPP))

    monkeypatch.setattr(os, "posix_fallocate", unsupported)
    preallocate(path)
    assert os.stat(path).st_blocks * 512 >= path.stat().st_size  # no holes left
    again = np.load(path, mmap_mode="r")
    assert float(again[7, 0]) == 1.5 and not again[8].any()
