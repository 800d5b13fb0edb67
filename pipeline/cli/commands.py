"""Registers every command group's module on the app (import order sets the help order)."""
from pipeline.cli import prepare  # noqa: F401
from pipeline.cli import demo  # noqa: F401
