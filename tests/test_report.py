"""`pipeline report` on hand-made results: table layouts and copies, plots, clip_untrained."""

from __future__ import annotations

import csv
import io
import itertools
import json

import matplotlib.image as mpimg
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import NotFoundError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from pipeline.results.report import CONTROL_ROW, ROW_A, ablation_label, build_report
from pipeline.results.report.plots import styles
from pipeline.results.report.tables import Condition
from tests.factories.results import DCG, DRIVE, write_sample

runner = CliRunner()


def _rows(markdown: str) -> list[list[str]]:
    """The cells of a Markdown table's lines (header first, the separator left out)."""
    lines = [line for line in markdown.splitlines() if line.startswith("| ")]
    return [[c.strip() for c in line.strip("|").split(" | ")] for line in lines]


def test_table1_has_conditions_down_models_across_with_units(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    report = build_report(ws)
    assert report.runs == [DCG, DRIVE] and report.clip_untrained
    header, *rows = _rows(report.table1)
    assert header[:4] == [
        "condition",
        "DCG (a,d)-MAE angle (deg)",
        "DCG (a,d)-MAE distance (m)",
        "DCG V_10",
    ]
    assert header[4:] == [h.replace("DCG", "DRIVE") for h in header[1:4]]
    assert [r[0] for r in rows] == ["clean", "P1 σ=0.03", "P1 σ=0.08", "P3 σ=0.01"]
    assert rows[0][1:4] == ["2.000", "5.000", "–"]
    assert rows[3][4:6] == ["4.950 ± 0.636", "7.650 ± 0.636"]
    legend = report.table1.split("\n\n")[-1]
    assert "V_10: top-10 concept overlap" in legend and "over P3's 2 seeded draws" in legend
    assert "–: not evaluated" in legend and "a-MAE (deg): mean" not in legend  # unused: no line
    assert "PGD columns: embedding space, l2 step, l2 eps 0.08 (the evaluation attack)" in legend
    assert "around each frame's image embedding" in legend and "CLIP's image and text" in legend
    _, *t2_rows = _rows(report.table2)
    assert [r[0] for r in t2_rows] == [ROW_A, CONTROL_ROW, "A+Ci+Si", "A+Co+So", "all"]
    assert t2_rows[-1][1:] == ["3.600", "6.300", "0.800"] and t2_rows[1][1:] == ["–"] * 3
    # the paper's row A is the DCG baseline: its cells are DCG's Table 1 cells at P1 0.08
    assert t2_rows[0][1:] == rows[2][1:4]
    assert "A: L_init only, i.e. the DCG baseline" in report.table2


def test_protocol_section_in_markdown_and_page(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    report = build_report(ws)
    for text in ((report.path / "report.md").read_text(), report.page.read_text()):
        protocol = text.split("Protocol", 1)[1]
        assert "training PGD: pixel space, paper step, linf eps 0.08" in protocol
        assert "Ci/Si on cos (bottleneck logit)" in protocol and "P3 scope model" in protocol
        assert "epoch 1 0.5 → 0.75, epoch 2 0.25 → 0.5" in protocol
        assert "telemetry previous" in protocol
    assert "## Protocol" in (report.path / "report.md").read_text()
    assert '<h2 id="protocol">Protocol</h2>' in report.page.read_text()
    assert "PGD columns: embedding space" in (report.path / "table1.md").read_text()
    assert "PGD columns: embedding space" in report.page.read_text()


def test_table_copies_md_csv_latex_and_untrained_note(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    folder = build_report(ws).path
    text = (folder / "report.md").read_text()
    assert "clip_untrained" in text.splitlines()[2]
    assert "- DCG clean: a photo of a curve; a photo of rain" in text
    assert "### d|r/0 frame 0" in text and "P1 σ=0.08" not in text.split("## Frames")[1]
    assert "clip_untrained" in (folder / "table1.md").read_text()
    assert json.loads((folder / "report.json").read_text())["clip_untrained"] is True
    rows = list(csv.reader(io.StringIO((folder / "table1.csv").read_text())))
    std = "DCG (a,d)-MAE angle (deg) std"
    assert rows[0][:3] == ["condition", "DCG (a,d)-MAE angle (deg)", std]
    assert rows[1][:3] == ["clean", "2", ""] and rows[4][1:3] == ["5.5", "0.707107"]
    tex = (folder / "table1.tex").read_text()
    assert "\\toprule" in tex and "\\cmidrule(lr){2-4}" in tex and "\\bottomrule" in tex
    assert "\\multicolumn{3}{c}{DRIVE}" in tex and "$V_{10}$" in tex
    assert "P3 $\\sigma$=0.01 & 5.500 $\\pm$ 0.707" in tex


def test_plots_are_200dpi_png_and_svg_with_one_legend(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    report = build_report(ws)
    names = ["angle_mae.png", "distance_mae.png", "concepts_overlap10.png"]
    assert [p.name for p in report.plots] == names
    for plot in report.plots:
        image = mpimg.imread(plot)
        assert image.ndim == 3 and image.shape[0] > 600 and image.shape[1] > 1200  # 200 dpi
        svg = plot.with_suffix(".svg").read_text()
        assert svg.count('id="legend_1"') == 1 and 'id="legend_2"' not in svg
        assert "Error bars" in svg


def test_each_run_has_its_own_line_style():
    first = list(itertools.islice(styles(), 12))
    assert len({tuple(sorted((k, str(v)) for k, v in s.items())) for s in first}) == 12
    assert len({str(s["linestyle"]) for s in first[:6]}) == 6


def test_trained_clip_has_no_untrained_note_and_runs_filter(tmp_path):
    ws = Workspace(tmp_path / "ws")
    write_sample(ws, untrained=False)
    report = build_report(ws, runs=[DRIVE[:5]])
    assert report.runs == [DRIVE] and not report.clip_untrained
    assert "clip_untrained" not in (report.path / "report.md").read_text()
    assert "clip_untrained" not in report.page.read_text()
    header, *rows = _rows(report.table1)
    assert rows[0][header.index("DCG (a,d)-MAE angle (deg)")] == "–"


def test_cli_report_and_errors(tmp_path):
    ws = Workspace(tmp_path / "ws")
    empty = runner.invoke(app, ["--workspace", str(ws.root), "report"])
    assert empty.exit_code == 3 and "no evaluation results yet" in empty.output
    write_sample(ws)
    done = runner.invoke(app, ["--workspace", str(ws.root), "report"])
    assert done.exit_code == 0, done.output
    assert "clip_untrained: true" in done.output and "| clean | 2.000 | 5.000 |" in done.output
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
    assert Condition(res.P2, 0.1).label == "P2 transfer rate=0.1"
    assert Condition(res.P2_RETRAIN, 0.1).label == "P2 retrain rate=0.1"
