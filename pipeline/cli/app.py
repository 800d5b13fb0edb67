"""The `pipeline` command line: a thin shell that parses options and calls one stage function.

Each command group lives in its own module and registers itself on `app`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import typer
from rich.console import Console
from rich.logging import RichHandler

from pipeline.core.workspace import WORKSPACE_ENV, open_workspace

app = typer.Typer(
    name="pipeline",
    help="Comma2k19 to trustworthy result tables for DCG and DRIVE.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def root(
    ctx: typer.Context,
    workspace: Path | None = typer.Option(
        None, "--workspace", "-w", envvar=WORKSPACE_ENV, help="Workspace folder [./workspace]."
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging."),
) -> None:
    """Set up logging and the workspace shared by every command."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        handlers=[RichHandler(console=Console(stderr=True), show_path=False, show_time=False)],
        force=True,
    )
    ctx.obj = open_workspace(workspace)


from pipeline.cli import commands  # noqa: E402,F401  (registers the commands on app)


def main() -> None:
    """Console-script entry point."""
    app()
