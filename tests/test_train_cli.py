"""`pipeline train` through the CLI: options and settings files reach the stages, defaults are
the library's, errors are one line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import typer
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.cli.train import SETTING_NAMES
from tests.factories.toy import toy_workspace
from training import runs
from training.dcg.config import SETTINGS as DCG_SETTINGS
from training.dcg.config import DCGConfig
from training.drive.config import SETTINGS as DRIVE_SETTINGS
from training.drive.config import DriveConfig
from training.optim import OPTIM_FIELDS
from training.settings import RUN_DEFAULTS

TINY = ["--preset", "demo", "--epochs", "1", "--d-model", "16", "--ffn", "32", "--heads", "2"]


def invoke(ws: Path, *args: str):
    return CliRunner().invoke(app, ["--workspace", str(ws), "train", *args])


def test_stage_dcg_trains_and_prints_model_and_baseline(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws")
    common = ["--embeddings", toy.embeddings, "--concepts", toy.concepts, *TINY]
    result = invoke(toy.ws.root, "--stage", "dcg", *common, "--name", "first")
    assert result.exit_code == 0, result.output
    run_id = toy.ws.resolve(runs.KIND, "first")
    assert f"run {run_id}" in result.output and "train-mean MAE" in result.output
    assert "angle" in result.output and "distance" in result.output
    again = invoke(toy.ws.root, "--stage", "dcg", *common)
    assert again.exit_code == 0 and "cache hit" in again.output


def test_dataset_without_validation_is_one_line_error(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws", splits={"train": 4, "validation": 0})
    result = invoke(toy.ws.root, "--stage", "dcg", "--concepts", toy.concepts, *TINY)
    assert result.exit_code == 4
    assert "no 'validation' split" in result.output and "Traceback" not in result.output


def test_bad_stage_and_option_values(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws")
    assert invoke(toy.ws.root, "--stage", "eval").exit_code == 2
    bad = invoke(toy.ws.root, "--stage", "dcg", "--telemetry", "future")
    assert bad.exit_code == 2 and "--telemetry" in bad.output
    leak = invoke(toy.ws.root, "--stage", "dcg", "--attention", "bidirectional")
    assert leak.exit_code == 2 and "use --telemetry none" in leak.output
    assert len(leak.output.strip().splitlines()) == 1
    resume = invoke(toy.ws.root, "--stage", "drive", "--resume", "abc")
    assert resume.exit_code == 2 and "--resume continues a DCG run" in resume.output


def test_ctrl_c_is_one_line_that_says_a_rerun_resumes(tmp_path: Path, monkeypatch) -> None:
    from training import stages

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(stages, "train_dcg", interrupted)
    toy = toy_workspace(tmp_path / "ws")
    result = invoke(toy.ws.root, "--stage", "dcg", "--concepts", toy.concepts, *TINY)
    assert result.exit_code == 130
    assert result.output.strip().splitlines() == [
        "error: interrupted; finished pieces are kept, so the same command resumes"
    ]


def test_option_defaults_are_the_dataclass_defaults() -> None:
    command = typer.main.get_command(app).commands["train"]
    dcg, drive = DCGConfig(), DriveConfig()
    covered = set()
    for param in command.params:
        name = SETTING_NAMES.get(param.name, param.name)
        covered.add(name)
        if name in OPTIM_FIELDS:
            mine, theirs = getattr(dcg.optim, name), getattr(drive.optim, name)
            assert param.default == (mine if mine == theirs else None), name
            if mine != theirs:
                assert f"DCG {mine}" in param.help and f"DRIVE {theirs}" in param.help
        elif name in DCG_SETTINGS:
            assert param.default == getattr(dcg, name), name
        elif name == "losses":
            assert param.default == ",".join(drive.losses)
        elif name in DRIVE_SETTINGS:
            assert param.default == getattr(drive, name), name
        elif name in RUN_DEFAULTS:
            assert param.default == RUN_DEFAULTS[name], name
    # every setting of both stages is an option (and `from` is from_run)
    assert {*DCG_SETTINGS, *DRIVE_SETTINGS} <= covered


def test_a_runs_own_config_json_reproduces_its_run_and_options_override_it(tmp_path: Path):
    toy = toy_workspace(tmp_path / "ws")
    common = ["--embeddings", toy.embeddings, "--concepts", toy.concepts, *TINY]
    first = invoke(toy.ws.root, "--stage", "dcg", *common, "--name", "first")
    assert first.exit_code == 0, first.output
    run_id = toy.ws.resolve(runs.KIND, "first")
    config_json = toy.ws.path(runs.KIND, run_id) / runs.CONFIG_FILE
    again = invoke(toy.ws.root, "--config", str(config_json))
    assert again.exit_code == 0, again.output
    assert f"cache hit: run {run_id} (dcg)" in again.output
    other = invoke(toy.ws.root, "--config", str(config_json), "--epochs", "2")
    assert other.exit_code == 0, other.output
    assert f"run {run_id}" not in other.output and "trained: run" in other.output


def test_a_toml_settings_file_sets_what_the_options_would(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws")
    common = ["--embeddings", toy.embeddings, "--concepts", toy.concepts]
    by_options = invoke(toy.ws.root, "--stage", "dcg", *common, *TINY)
    assert by_options.exit_code == 0, by_options.output
    settings = tmp_path / "dcg.toml"
    settings.write_text(
        'stage = "dcg"\npreset = "demo"\nepochs = 1\n[dcg]\nd_model = 16\nffn = 32\nheads = 2\n'
    )
    by_file = invoke(toy.ws.root, "--config", str(settings), *common)
    assert by_file.exit_code == 0, by_file.output
    run_id = re.search(r"trained: run (\w+) \(dcg\)", by_options.output).group(1)
    assert f"cache hit: run {run_id} (dcg)" in by_file.output


def test_bad_settings_files_are_one_line_errors(tmp_path: Path) -> None:
    cases = {
        "unknown.json": (json.dumps({"epochz": 3}), "unknown fields epochz"),
        "type.json": (json.dumps({"lr": "fast"}), "lr must be float"),
        "table.toml": ("[dcg]\nk1 = 3\n", "unknown settings k1"),
        "broken.toml": ("epochs = = 3\n", "not valid TOML"),
        "list.json": ("[1, 2]", "a table of settings"),
    }
    for name, (text, message) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        result = invoke(tmp_path / "ws", "--config", str(path))
        assert result.exit_code in (2, 4), (name, result.output)
        assert message in result.output and "Traceback" not in result.output, name
    missing = invoke(tmp_path / "ws", "--config", str(tmp_path / "nope.json"))
    assert missing.exit_code == 2 and "cannot read it" in missing.output


def test_stage_all_checks_drives_k_before_dcg_trains(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws")
    common = ["--embeddings", toy.embeddings, "--concepts", toy.concepts, *TINY]
    result = invoke(toy.ws.root, "--stage", "all", *common, "--k1", "20", "--k2", "5")
    assert result.exit_code == 2, result.output
    assert result.output.strip().splitlines() == [
        "error: --k1 20 / --k2 5: k cannot exceed the concept set's 8 concepts"
    ]
    assert toy.ws.manifests(runs.KIND) == []  # DCG never trained
