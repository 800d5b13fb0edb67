"""What every command shares: the workspace from the context and error handling."""

from __future__ import annotations

import functools
import inspect
import logging
from collections.abc import Callable
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape

from pipeline.core.errors import PipelineError
from pipeline.core.workspace import Workspace

OS_ERROR_EXIT = 8
INTERRUPTED_EXIT = 130  # what shells report for a Ctrl-C
INTERRUPTED = "interrupted; finished pieces are kept, so the same command resumes"
err_console = Console(stderr=True)
out_console = Console()
# Help panels: every command groups its options under these headings.
DATA_PANEL = "Data"
MODEL_PANEL = "Model"
OPTIMISER_PANEL = "Optimiser"
DRIVE_PANEL = "DRIVE"
PGD_PANEL = "PGD"
OUTPUT_PANEL = "Output"


def workspace_of(ctx: typer.Context) -> Workspace:
    """The workspace chosen by the global --workspace option."""
    return ctx.find_root().obj


def default_of(func: Callable, name: str) -> Any:
    """A library function's default for one keyword, so an option shows and uses that value."""
    return inspect.signature(func).parameters[name].default


def given_options(ctx: typer.Context, values: dict[str, Any]) -> dict[str, Any]:
    """The options the user gave (on the command line or from the environment), not defaults."""
    given = {}
    for name, value in values.items():
        source = ctx.get_parameter_source(name)  # typer's own click: compare by name
        if source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP"):
            given[name] = value
    return given


def parse_list(text: str, convert: Callable[[str], Any], option: str) -> list:
    """Parse a comma-separated option value, naming the option in the error."""
    try:
        return [convert(part.strip()) for part in text.split(",") if part.strip()]
    except ValueError:
        msg = f"{text!r} is not a comma-separated list"
        raise typer.BadParameter(msg, param_hint=option) from None


def os_error_message(exc: OSError) -> str:
    """An operating-system error (read-only or full disk, a file where a folder should be)."""
    where = f": {exc.filename}" if exc.filename else ""
    return f"{exc.strerror or exc}{where} (check the path, its permissions and the free space)"


def _fail(message: str, code: int) -> typer.Exit:
    logging.getLogger("pipeline").debug("error detail", exc_info=True)
    err_console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def handles_errors(func: Callable) -> Callable:
    """Turn project and operating-system errors, and Ctrl-C, into one line and an exit code."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except PipelineError as exc:
            raise _fail(str(exc), exc.exit_code) from None
        except OSError as exc:
            raise _fail(os_error_message(exc), OS_ERROR_EXIT) from None
        except KeyboardInterrupt:
            raise _fail(INTERRUPTED, INTERRUPTED_EXIT) from None

    return wrapper
