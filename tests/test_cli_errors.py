"""The CLI turns operating-system errors into one line on stderr, never a traceback."""

from __future__ import annotations

from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.cli.common import OS_ERROR_EXIT

runner = CliRunner()


def test_a_workspace_that_is_a_file_is_one_line(tmp_path):
    workspace = tmp_path / "not-a-folder"
    workspace.write_text("hi")
    result = runner.invoke(app, ["--workspace", str(workspace), "concepts", "list"])
    assert result.exit_code == OS_ERROR_EXIT
    assert "Not a directory" in result.output and str(workspace) in result.output
    assert "Traceback" not in result.output


def test_exporting_onto_a_folder_is_one_line(tmp_path):
    result = runner.invoke(
        app, ["--workspace", str(tmp_path / "ws"), "concepts", "export", "base", "-o", "/tmp"]
    )
    assert result.exit_code == OS_ERROR_EXIT, result.output
    assert "Is a directory" in result.output and "/tmp" in result.output
