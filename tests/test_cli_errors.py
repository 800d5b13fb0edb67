"""The CLI turns operating-system errors into one line on stderr, never a traceback."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from pipeline.cli import app, main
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


def _main(capsys, *argv: str) -> tuple[int, str, str]:
    """Run the console-script entry point; its exit code, stdout and stderr."""
    with pytest.raises(SystemExit) as done:
        main(list(argv))
    out, err = capsys.readouterr()
    return done.value.code, out, err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--epochs", "abc"], "Invalid value for '--epochs'"),
        (["prepare", "--bogus"], "No such option: --bogus"),
        (["nosuch"], "No such command 'nosuch'"),
        (["query", "select 1", "--format"], "requires an argument"),
        (["prepare", "--chunks", "a,b"], "--chunks"),
    ],
)
def test_a_parse_error_is_one_line_with_exit_2(tmp_path, capsys, argv, needle):
    code, out, err = _main(capsys, "--workspace", str(tmp_path / "ws"), *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err
    assert "--help" in lines[0] and "╭" not in err and not out


def test_the_entry_point_keeps_help_and_exit_codes(tmp_path, capsys):
    code, out, _ = _main(capsys, "--help")
    assert code == 0 and "prepare" in out
    code, _, err = _main(capsys, "--workspace", str(tmp_path / "ws"), "query", "select 1")
    assert code == 3 and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("source", ["zip", "dir"])
def test_a_missing_path_is_not_found_exit_3(tmp_path, source):
    missing = tmp_path / f"missing.{source}"
    args = ["--workspace", str(tmp_path / "ws"), "prepare", "--source", source]
    result = runner.invoke(app, [*args, "--path", str(missing)])
    assert result.exit_code == 3, result.output
    assert result.output.strip().splitlines() == [
        f"error: {missing}: no such " + ("file" if source == "zip" else "folder")
    ]
