"""What every command shares: the workspace from the context and error handling."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

import typer
from rich.console import Console

from pipeline.errors import PipelineError
from pipeline.workspace import Workspace

err_console = Console(stderr=True)
out_console = Console()


def workspace_of(ctx: typer.Context) -> Workspace:
    """The workspace chosen by the global --workspace option."""
    return ctx.find_root().obj


def parse_list(text: str, convert: Callable[[str], Any], option: str) -> list:
    """Parse a comma-separated option value, naming the option in the error."""
    try:
        return [convert(part.strip()) for part in text.split(",") if part.strip()]
    except ValueError:
        msg = f"{text!r} is not a comma-separated list"
        raise typer.BadParameter(msg, param_hint=option) from None


def handles_errors(func: Callable) -> Callable:
    """Turn project errors into one line on stderr and the error's exit code."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except PipelineError as exc:
            logging.getLogger("pipeline").debug("error detail", exc_info=True)
            err_console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None

    return wrapper
