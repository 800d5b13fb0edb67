"""`pipeline report`: Table 1 and Table 2 layouts, PNG plots, top concepts, clip_untrained."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import NotFoundError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from pipeline.results.report import CONTROL_ROW, ROW_A, ablation_label, build_report
from tests.factories.results import DCG, DRIVE, write_sample

runner = CliRunner()


def test_report_tables_plots_and_concepts(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    report = build_report(ws)
    assert report.runs == [DCG, DRIVE] and report.clip_untrained
    lines = report.table1.splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[:3] == ["model", "clean (a,d)-MAE", "clean V_10"]
    assert "P1 σ=0.08 V_10" in header and "P3 σ=0.01 (a,d)-MAE" in header
    dcg = [c.strip() for c in lines[2].strip("|").split("|")]
    assert dcg[0] == "DCG" and dcg[1] == "2.000 / 5.000"
    drive = [c.strip() for c in lines[3].strip("|").split("|")]
    p3 = header.index("P3 σ=0.01 (a,d)-MAE")
    assert drive[0] == "DRIVE" and drive[p3] == "4.950 ± 0.636 / 7.650 ± 0.636"
    table2 = report.table2.splitlines()
    labels = [r.split("|")[1].strip() for r in table2[2:]]
    assert labels == [ROW_A, CONTROL_ROW, "A+Ci+Si", "A+Co+So", "all"]
    assert "3.600 / 6.300" in table2[-1] and f"| {CONTROL_ROW} | – | – |" in table2[3]
    # the paper's row A is the DCG baseline: its cells are DCG's Table 1 cells at P1 0.08
    p1 = [i for i, name in enumerate(header) if name.startswith("P1 σ=0.08")]
    row_a = [c.strip() for c in table2[2].strip("|").split("|")][1:]
    assert row_a == [dcg[i] for i in p1]
    text = (report.path / "report.md").read_text()
    assert "training PGD: pixel space, paper step, linf eps 0.08" in text
    assert "Ci/Si on cos (bottleneck logit)" in text and "P3 scope model" in text
    assert "epoch 1 0.5 → 0.75, epoch 2 0.25 → 0.5" in text
    assert (
        "PGD columns: embedding space, l2 step, l2 eps 0.08"
        in report.path.joinpath("table1.md").read_text()
    )
    text = (report.path / "report.md").read_text()
    assert "clip_untrained" in text.splitlines()[2]
    assert "a photo of a curve" in text and "d\\|r/0" in text
    assert "clip_untrained" in (report.path / "table1.md").read_text()
    assert json.loads((report.path / "report.json").read_text())["clip_untrained"] is True
    assert len(report.plots) == 3
    for plot in report.plots:
        image = mpimg.imread(plot)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 300


def test_trained_clip_has_no_untrained_note_and_runs_filter(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws, untrained=False)
    report = build_report(ws, runs=[DRIVE[:5]])
    assert report.runs == [DRIVE] and not report.clip_untrained
    assert "clip_untrained" not in (report.path / "report.md").read_text()
    assert report.table1.splitlines()[2].split("|")[2].strip() == "–"


def test_cli_report_and_errors(tmp_path):
    ws = Workspace(tmp_path / "ws")
    empty = runner.invoke(app, ["--workspace", str(ws.root), "report"])
    assert empty.exit_code == 3 and "no evaluation results yet" in empty.output
    write_sample(ws)
    done = runner.invoke(app, ["--workspace", str(ws.root), "report"])
    assert done.exit_code == 0, done.output
    assert "clip_untrained: true" in done.output and "| DCG |" in done.output
    assert (res.results_dir(ws) / "report" / "plots" / "angle_mae.png").is_file()
    unknown = runner.invoke(app, ["--workspace", str(ws.root), "report", "--runs", "zzz"])
    assert unknown.exit_code == 3 and "run 'zzz' has no evaluation results" in unknown.output
    bad_k = runner.invoke(app, ["--workspace", str(ws.root), "report", "--k", "7"])
    assert bad_k.exit_code == 2 and "--k 7 was not evaluated" in bad_k.output


def test_report_of_a_split_without_metrics(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    with pytest.raises(NotFoundError, match="no metrics for split 'validation'"):
        build_report(ws, split="validation")


def test_ablation_labels():
    assert ablation_label("") == "control"
    assert ablation_label("ci,si") == "A+Ci+Si"
    assert ablation_label("ci,si,co,so") == "all"
    assert ablation_label("so") == "A+So"


def test_p2_columns_say_transfer_or_retrain():
    from pipeline.results.report import _level_name

    assert _level_name(res.P2, 0.1) == "P2 transfer rate=0.1"
    assert _level_name(res.P2_RETRAIN, 0.1) == "P2 retrain rate=0.1"
