"""Shared fixtures: a small synthetic Comma2k19 tree, rendered once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.core.workspace import Workspace
from tests.factories import make_raw_tree


@pytest.fixture(scope="session")
def raw_tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic tree of 4 four-second segments (read-only: copy before damaging it)."""
    ws = Workspace(tmp_path_factory.mktemp("raw-ws"))
    return make_raw_tree(ws, segments=4, seconds=4.0, seed=3)
