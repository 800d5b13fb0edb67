"""Every CLI default is the library's: a command's option equals its dataclass field or the
stage function's keyword default of the same name (`pipeline train` has its own test)."""

from __future__ import annotations

import inspect
from dataclasses import fields, is_dataclass

import pytest
import typer

from concept_sets.generate import generate_set
from concept_sets.perturb import perturb_sets
from pipeline.cli import app
from pipeline.clip.check import check_clip
from pipeline.clip.train import train_clip
from pipeline.clip.train_config import TrainConfig
from pipeline.embed.stage import embed
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from training.evaluate.grid import DEFAULT_BATCH, DEFAULT_DEVICE, DEFAULT_SPLIT, EvalGrid

# Per command: option name -> the library's name where they differ.
RENAMED = {"prepare": {"source": "kind", "split": "split_fractions"}, "evaluate": {"k": "ks"}}


def _command(path: str):
    command = typer.main.get_command(app)
    for name in path.split():
        command = command.commands[name]
    return command


def _library_defaults(*sources) -> dict:
    """Defaults by name from dataclass instances and functions (earlier sources win)."""
    found: dict = {}
    for source in reversed(sources):
        if is_dataclass(source):
            found.update({f.name: getattr(source, f.name) for f in fields(source)})
        else:
            params = inspect.signature(source).parameters.values()
            found.update({p.name: p.default for p in params if p.default is not p.empty})
    return found


def _as_option(value):
    """A library default as the option spells it (tuples are comma-separated)."""
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    return value


COMMANDS = {
    "prepare": (SourceSpec(), PrepareConfig(), prepare),
    "embed": (embed,),
    "clip train": (TrainConfig(), train_clip),
    "clip check": (check_clip,),
    "concepts generate": (generate_set,),
    "concepts perturb": (perturb_sets,),
    "evaluate": (
        EvalGrid(),
        {"split": DEFAULT_SPLIT, "device": DEFAULT_DEVICE, "batch_size": DEFAULT_BATCH},
    ),
}


@pytest.mark.parametrize("path", sorted(COMMANDS))
def test_option_defaults_are_the_library_defaults(path: str) -> None:
    sources = COMMANDS[path]
    plain = {k: v for s in sources if isinstance(s, dict) for k, v in s.items()}
    defaults = {**_library_defaults(*(s for s in sources if not isinstance(s, dict))), **plain}
    checked = 0
    for param in _command(path).params:
        name = RENAMED.get(path, {}).get(param.name, param.name)
        if name not in defaults or param.default is None or defaults[name] is None:
            continue
        assert param.default == _as_option(defaults[name]), (path, param.name)
        checked += 1
    assert checked >= 2, path
