"""`pipeline concepts` commands that need no WordNet: list, show, import, export, diff, filter,
generate, and their one-line errors."""

import pytest
from typer.testing import CliRunner

from concept_sets.layout import KIND
from concept_sets.registry import load_statements, register_base_sets
from pipeline.cli import app
from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import Workspace


@pytest.fixture
def cli(tmp_path):
    runner = CliRunner()
    root = tmp_path / "ws"

    def invoke(*args):
        return runner.invoke(app, ["--workspace", str(root), "concepts", *args])

    invoke.ws = Workspace(root)
    return invoke


def test_list_shows_the_shipped_sets_with_names(cli):
    result = cli("list")
    assert result.exit_code == 0, result.output
    ids = register_base_sets(cli.ws)
    for name, artefact in ids.items():
        line = next(x for x in result.stdout.splitlines() if x.startswith(artefact))
        assert f"names {name}" in line and "shipped" in line


def test_show_prints_numbered_statements(cli):
    result = cli("show", "quick")
    assert result.exit_code == 0
    statements = load_statements(cli.ws, "quick")
    assert f"   1  {statements[0]}" in result.stdout
    assert f"{len(statements):4d}  {statements[-1]}" in result.stdout


def test_import_export_and_diff(cli, tmp_path):
    source = tmp_path / "mine.txt"
    source.write_text("a photo of a car\n\na photo of fog\n")
    imported = cli("import", str(source), "--name", "mine")
    assert imported.exit_code == 0, imported.output
    assert "2 statements, 1 warnings" in imported.stdout
    exported = cli("export", "mine")
    assert exported.stdout == "a photo of a car\na photo of fog\n"
    out = tmp_path / "out.txt"
    assert cli("export", "mine", "-o", str(out)).exit_code == 0
    assert out.read_text() == exported.stdout
    other = tmp_path / "other.txt"
    other.write_text("a photo of a truck\na photo of fog\n")
    assert cli("import", str(other), "--name", "other").exit_code == 0
    diff = cli("diff", "mine", "other")
    assert diff.exit_code == 0
    assert "~ 1 -> 1: a photo of a truck   [car -> truck]" in diff.stdout
    assert "1 changed, 0 removed, 0 added" in diff.stdout


def test_filter_and_generate_print_ids_and_drops(cli, tmp_path):
    source = tmp_path / "dups.txt"
    source.write_text("a photo of a car ahead\na photo of the car ahead\na photo of fog\n")
    assert cli("import", str(source), "--name", "dups").exit_code == 0
    filtered = cli("filter", "dups", "--name", "clean")
    assert filtered.exit_code == 0, filtered.output
    assert "near-duplicate of kept statement 1" in filtered.stdout
    assert "(2 kept, 1 dropped)" in filtered.stdout
    assert load_statements(cli.ws, "clean") == ["a photo of a car ahead", "a photo of fog"]
    generated = cli("generate", "--count", "20", "--seed", "1", "--name", "gen")
    assert generated.exit_code == 0, generated.output
    artefact = cli.ws.resolve(KIND, "gen")
    assert f"concepts {artefact} (20 statements from templates" in generated.stdout


@pytest.mark.parametrize(
    ("args", "content", "error", "message"),
    [
        (("import", "{file}"), b"a photo of \xc3\x28\n", InputDataError, "not UTF-8"),
        (("import", "{file}"), b"", InputDataError, "no statements"),
        (("import", "{file}", "--name", "base"), b"a photo of x\n", UsageError, "shipped"),
        (("show", "nope"), b"", NotFoundError, "no concepts 'nope'"),
        (("generate", "--count", "0"), b"", UsageError, "at least 1"),
        (("filter", "quick", "--overlap", "2"), b"", UsageError, "--overlap"),
    ],
)
def test_bad_input_gives_one_line_and_the_error_exit_code(
    cli, tmp_path, args, content, error, message
):
    path = tmp_path / "input.txt"
    path.write_bytes(content)
    result = cli(*(a.format(file=path) for a in args))
    assert result.exit_code == error.exit_code, result.output
    assert message in result.stderr and "Traceback" not in result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0]
