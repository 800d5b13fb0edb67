"""`pipeline train` through the CLI: options reach train_dcg, errors are one line."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from pipeline.cli import app
from tests.test_train_data import toy_workspace
from training import runs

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
    resume = invoke(toy.ws.root, "--stage", "drive", "--resume", "abc")
    assert resume.exit_code == 2 and "--resume continues a DCG run" in resume.output


def test_ctrl_c_is_one_line_that_says_a_rerun_resumes(tmp_path: Path, monkeypatch) -> None:
    from training.dcg import train as dcg

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(dcg, "train_dcg", interrupted)
    toy = toy_workspace(tmp_path / "ws")
    result = invoke(toy.ws.root, "--stage", "dcg", "--concepts", toy.concepts, *TINY)
    assert result.exit_code == 130
    assert result.output.strip().splitlines() == [
        "error: interrupted; finished pieces are kept, so the same command resumes"
    ]
