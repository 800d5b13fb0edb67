"""CLI habits: help shows bracketed text as written, choices as choices, --version, completion."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib import metadata

import pytest
from typer.testing import CliRunner

from pipeline.cli import app

runner = CliRunner()
WIDE = {"COLUMNS": "200", "TERMINAL_WIDTH": "200"}


def _help(*command: str) -> str:
    result = runner.invoke(app, [*command, "--help"], env=WIDE)
    assert result.exit_code == 0, result.output
    return result.output


def test_bracketed_defaults_survive_in_help():
    """Rich markup would eat '[default: 24]' (a tag to Rich); the help shows it as written."""
    assert "a seeded sample [default: 24]." in _help("report")
    assert "[default: table, or --output's]" in _help("query")


@pytest.mark.parametrize(
    ("command", "option", "choices"),
    [
        (("query",), "--format", "<table|csv|json>"),
        (("train",), "--task", "<angle|distance|multitask>"),
        (("train",), "--stage", "<all|dcg|drive>"),
        (("prepare",), "--source", "<hub|zip|dir|synthetic>"),
        (("prepare",), "--split-by", "<route|segment>"),
        (("embed",), "--distributor", "<local|ray>"),
    ],
)
def test_fixed_values_show_as_choices(command, option, choices):
    line = next(line for line in _help(*command).splitlines() if f" {option} " in line)
    assert choices in line, line


def test_a_value_outside_the_choices_is_a_usage_error(tmp_path):
    result = runner.invoke(app, ["-w", str(tmp_path), "train", "--task", "speed"], env=WIDE)
    assert result.exit_code == 2 and "'speed' is not one of" in result.output
    assert "Traceback" not in result.output


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"pipeline {metadata.version('pipeline')}"


def test_shell_completion_is_offered_and_prints_a_script():
    assert "--install-completion" in _help() and "--show-completion" in _help()
    env = {**os.environ, "_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "--show-completion", "bash"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "complete" in done.stdout and "_COMPLETE" in done.stdout
