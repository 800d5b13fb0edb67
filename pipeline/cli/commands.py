"""Registers every command group's module on the app (import order sets the help order)."""

# ruff: noqa: I001

from pipeline.cli import prepare  # noqa: F401
from pipeline.cli import demo  # noqa: F401
from pipeline.cli import embed  # noqa: F401
from pipeline.cli import concepts  # noqa: F401
from pipeline.cli import train  # noqa: F401
from pipeline.cli import clip  # noqa: F401
from pipeline.cli import evaluate  # noqa: F401
from pipeline.cli import publish  # noqa: F401
from pipeline.cli import study  # noqa: F401
