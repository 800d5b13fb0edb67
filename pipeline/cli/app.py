"""The `pipeline` command line: a thin shell that parses options and calls one stage function.

Each command group lives in its own module and registers itself on `app`.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.logging import RichHandler
from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError

from pipeline.cli.common import INTERRUPTED, INTERRUPTED_EXIT, err_console
from pipeline.core.workspace import WORKSPACE_ENV, open_workspace

PROG = "pipeline"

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


def _error_line(message: str) -> None:
    err_console.print(f"[red]error:[/red] {message}", highlight=False, soft_wrap=True, markup=True)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: a parse error is one line on stderr and exit 2.

    Click (vendored by Typer as typer._click) runs with standalone_mode off, so its usage
    errors (bad option value, unknown option or command, missing argument) reach us instead
    of Typer's boxed message.
    """
    command = typer.main.get_command(app)
    try:
        code = command.main(args=argv, prog_name=PROG, standalone_mode=False)
    except NoArgsIsHelpError as exc:
        typer.echo(exc.ctx.get_help() if exc.ctx else exc.format_message())
        code = exc.exit_code
    except UsageError as exc:
        where = exc.ctx.command_path if exc.ctx else PROG
        message = " ".join(exc.format_message().split())
        _error_line(f"{message} (see {where} --help)")
        code = exc.exit_code
    except ClickException as exc:
        _error_line(" ".join(exc.format_message().split()))
        code = exc.exit_code
    except typer.Abort:
        _error_line(INTERRUPTED)
        code = INTERRUPTED_EXIT
    sys.exit(code if isinstance(code, int) else 0)
