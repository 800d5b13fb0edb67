"""Session fixtures: a small synthetic Comma2k19 tree and its prepared dataset, made once per
session, one local Ray instance for the `--distributor ray` tests, and one torch thread for the
tests of tiny models. Factories live in tests/factories/."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pipeline.core import ray_engine
from pipeline.core.workspace import Workspace
from pipeline.prepare.stage import PrepareResult
from tests.factories.prepare import prepare_dir
from tests.factories.raw import make_raw_tree

# 4 four-second segments on 3 routes (seed 11), so a split by route fills all three splits.
RAW_SEGMENTS, RAW_SECONDS, RAW_SEED = 4, 4.0, 11


@pytest.fixture(scope="session")
def raw_tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic raw tree (read-only: copy before damaging it)."""
    ws = Workspace(tmp_path_factory.mktemp("raw-ws"))
    return make_raw_tree(ws, segments=RAW_SEGMENTS, seconds=RAW_SECONDS, seed=RAW_SEED)


@pytest.fixture(scope="session")
def prepared(
    raw_tree: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[PrepareResult, Path]:
    """raw_tree prepared with the small config (rows in every split), and the tree."""
    ws = Workspace(tmp_path_factory.mktemp("prepared-ws"))
    return prepare_dir(ws, raw_tree), raw_tree


@pytest.fixture(scope="session")
def ray_instance():
    """One local Ray instance for the session: 2 CPUs, loopback only, dashboard off."""
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")  # the workers inherit it
    ray = ray_engine.load_ray(local=True)
    ray.init(**ray_engine.local_instance(2), logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensors: one torch thread is many times faster than several on a busy machine."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
