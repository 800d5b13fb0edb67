"""Shared fixtures: a small synthetic Comma2k19 tree, made once per session and copied."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline.synthetic import generate_synthetic
from pipeline.workspace import Workspace

RAW_SEGMENTS = 4
RAW_SECONDS = 4.0


@pytest.fixture(scope="session")
def raw_tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic tree of 4 four-second segments (read-only: copy before damaging it)."""
    ws = Workspace(tmp_path_factory.mktemp("raw-ws"))
    return generate_synthetic(ws, segments=RAW_SEGMENTS, seed=3, seconds=RAW_SECONDS).root


@pytest.fixture
def tree_copy(raw_tree: Path, tmp_path: Path) -> Path:
    """A private copy of the synthetic tree that a test may damage."""
    return Path(shutil.copytree(raw_tree, tmp_path / "tree"))
