"""The settings of `pipeline train`: a preset, then a TOML or JSON file, then the options.

A settings file holds the same fields as the command: `stage`, `preset`, `dataset`,
`embeddings`, `concepts`, `from_run`, and any DCG or DRIVE setting by its field name (an
optimiser setting such as `lr` at the top level applies to both stages), optionally with
`[dcg]` and `[drive]` tables for settings of one stage only. A run's own `config.json` is a
settings file too: a DCG run gives its stage, inputs and settings, a DRIVE run its stage,
teacher and DRIVE settings, so `pipeline train --config <run>/config.json` repeats that run
(same id: a cache hit while it exists). Torch-free: the CLI builds its help from it.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import LATEST
from training.dcg.config import SETTINGS as DCG_SETTINGS
from training.dcg.config import DCGConfig, preset_config
from training.dcg.config import with_settings as with_dcg_settings
from training.drive.config import SETTINGS as DRIVE_SETTINGS
from training.drive.config import DriveConfig, drive_config
from training.drive.config import with_settings as with_drive_settings
from training.optim import OptimConfig

STAGES = ("all", "dcg", "drive")
# The command's fields that are not a stage's settings, and what it uses when neither the
# options nor a settings file give one.
RUN_DEFAULTS = {
    "stage": "all",
    "preset": "paper",
    "dataset": None,
    "embeddings": None,
    "concepts": "base",
    "from_run": LATEST,
}
RUN_FIELDS = tuple(RUN_DEFAULTS)
STAGE_TABLES = ("dcg", "drive")
TOML_SUFFIX = ".toml"


@dataclass
class Settings:
    """What a settings file (or the options) give: run fields, shared and per-stage settings."""

    run: dict[str, Any] = field(default_factory=dict)
    shared: dict[str, Any] = field(default_factory=dict)
    dcg: dict[str, Any] = field(default_factory=dict)
    drive: dict[str, Any] = field(default_factory=dict)


def _annotations() -> dict[str, str]:
    """Each setting's declared type (as written in the dataclasses), by field name."""
    found = {}
    for cls in (DCGConfig, DriveConfig, OptimConfig):
        found.update({f.name: str(f.type) for f in fields(cls) if f.name != "optim"})
    return found


def _checked(where: str, name: str, value: Any, annotation: str) -> Any:
    """A file's value in the field's type (an int where a float goes becomes a float)."""
    kinds = [part.strip() for part in annotation.split("|")]
    if value is None and "None" in kinds:
        return None
    base = kinds[0]
    if base == "float" and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if base == "int" and isinstance(value, int) and not isinstance(value, bool):
        return value
    if base in ("bool", "str") and type(value).__name__ == base:
        return value
    if base.startswith("tuple") and (
        isinstance(value, str)
        or (isinstance(value, list) and all(isinstance(v, str) for v in value))
    ):
        return value
    raise UsageError(f"{where}: {name} must be {annotation}, not {value!r}")


def _stage_settings(where: str, values: dict, known: tuple[str, ...]) -> dict[str, Any]:
    """Settings of one stage's table, checked against the stage's fields and their types."""
    if not isinstance(values, dict):
        raise UsageError(f"{where}: must be a table of settings, not {values!r}")
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise UsageError(f"{where}: unknown settings {', '.join(unknown)}")
    types = _annotations()
    return {k: _checked(where, k, v, types[k]) for k, v in values.items()}


def _from_run_config(data: dict, where: str) -> Settings:
    """A run's config.json as settings: its stage, inputs or teacher, and its settings."""
    stage = data["stage"]
    if stage == "dcg":
        inputs = data.get("inputs", {})
        run = {k: inputs[k] for k in ("dataset", "embeddings", "concepts") if inputs.get(k)}
        return Settings(
            {"stage": "dcg", **run}, dcg=_stage_settings(where, data["config"], DCG_SETTINGS)
        )
    if stage == "drive":
        drive = _stage_settings(where, data.get("drive", {}), DRIVE_SETTINGS)
        return Settings({"stage": "drive", "from_run": data["teacher"]}, drive=drive)
    raise UsageError(f"{where}: a run config of stage {stage!r}; expected dcg or drive")


def _read(path: Path) -> dict:
    """The file's top-level table (TOML by suffix, else JSON); a clear error when unreadable."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    toml = path.suffix.lower() == TOML_SUFFIX
    try:
        data = _toml().loads(text) if toml else json.loads(text)
    except ValueError as exc:
        kind = "TOML" if toml else "JSON"
        raise InputDataError(f"--config {path}: not valid {kind} ({exc})") from None
    if not isinstance(data, dict):
        raise InputDataError(f"--config {path}: expected a table of settings at the top level")
    return data


def _toml():
    """The TOML reader: tomllib (Python 3.11+) or its backport tomli."""
    if sys.version_info >= (3, 11):
        import tomllib

        return tomllib
    import tomli

    return tomli


def read_settings(path: Path) -> Settings:
    """A settings file (TOML or JSON) or a run's config.json, checked field by field."""
    data = _read(path)
    where = f"--config {path}"
    if "run_id" in data and "stage" in data and isinstance(data.get("config"), dict):
        return _from_run_config(data, where)
    unknown = sorted(set(data) - {*RUN_FIELDS, *DCG_SETTINGS, *DRIVE_SETTINGS, *STAGE_TABLES})
    if unknown:
        raise UsageError(f"{where}: unknown fields {', '.join(unknown)}")
    run = {k: data[k] for k in RUN_FIELDS if k in data}
    for key, value in run.items():
        if not isinstance(value, str):
            raise UsageError(f"{where}: {key} must be a string, not {value!r}")
    flat = {k: v for k, v in data.items() if k not in (*RUN_FIELDS, *STAGE_TABLES)}
    shared = _stage_settings(where, flat, tuple({*DCG_SETTINGS, *DRIVE_SETTINGS}))
    return Settings(
        run,
        shared,
        dcg=_stage_settings(f"{where} [dcg]", data.get("dcg", {}), DCG_SETTINGS),
        drive=_stage_settings(f"{where} [drive]", data.get("drive", {}), DRIVE_SETTINGS),
    )


def _for(stage_fields: tuple[str, ...], *layers: dict[str, Any]) -> dict[str, Any]:
    """The settings of one stage from layers in rising precedence (later layers win)."""
    out: dict[str, Any] = {}
    for layer in layers:
        out.update({k: v for k, v in layer.items() if k in stage_fields})
    return out


def stage_configs(
    preset: str, file: Settings, options: dict[str, Any]
) -> tuple[DCGConfig, DriveConfig]:
    """DCG's and DRIVE's configs: the preset, then the file's settings, then the options."""
    dcg_settings = _for(DCG_SETTINGS, file.shared, file.dcg, options)
    if dcg_settings.get("d_model") == 0:
        dcg_settings["d_model"] = None  # 0 asks for no input projection
    dcg = with_dcg_settings(preset_config(preset), dcg_settings)
    drive = with_drive_settings(
        drive_config(preset), _for(DRIVE_SETTINGS, file.shared, file.drive, options)
    )
    return dcg.validate(), drive.validate()
