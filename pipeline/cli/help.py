"""Help texts as written: Rich markup escaped, so '[cpu]' and '[default: 24]' stay visible.

Typer renders every help text through Rich markup, where a bracketed word such as '[cpu]' is a
style tag and vanishes. `escape_help` walks the app once, after every command registered,
and escapes the help of each command, group and option, so the text a module wrote is the text
a user reads.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator

import typer
from rich.markup import escape
from typer.models import CommandInfo, ParameterInfo

_ESCAPED = "_pipeline_help_escaped"


def _callbacks(app: typer.Typer) -> Iterator[object]:
    """The command, group and root callbacks' info objects of an app and its sub-apps."""
    if app.registered_callback is not None:
        yield app.registered_callback
    yield app.info
    yield from app.registered_commands
    for group in app.registered_groups:
        yield group
        if group.typer_instance is not None:
            yield from _callbacks(group.typer_instance)


def _escape_info(info) -> None:
    """Escape one command's (or group's) own help, taken from its docstring when unset."""
    help_text = info.help if isinstance(info.help, str) else None
    callback = getattr(info, "callback", None)
    if help_text is None and isinstance(info, CommandInfo) and callable(callback):
        help_text = inspect.getdoc(callback)
    if help_text:
        info.help = escape(help_text)
    if not callable(callback):
        return
    for parameter in inspect.signature(callback).parameters.values():
        default = parameter.default
        if isinstance(default, ParameterInfo) and isinstance(default.help, str):
            default.help = escape(default.help)


def escape_help(app: typer.Typer) -> None:
    """Escape Rich markup in every help text of the app (once; a second call does nothing)."""
    if getattr(app, _ESCAPED, False):
        return
    seen: set[int] = set()
    for info in _callbacks(app):
        if id(info) not in seen:
            seen.add(id(info))
            _escape_info(info)
    setattr(app, _ESCAPED, True)
