"""`pipeline demo` end to end at a small size: every stage runs and the tables are real."""

import json

from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from pipeline.results.query import run_query
from pipeline.results.report import CONTROL_ROW, ROW_A

SMALL_CLIP = ["--scene-segments", "12", "--clip-epochs", "1"]


def test_demo_runs_every_stage_and_prints_both_tables(tmp_path):
    out = CliRunner().invoke(
        app,
        ["-w", str(tmp_path), "demo", "--segments", "6", "--seconds", "6", *SMALL_CLIP],
    )
    assert out.exit_code == 0, out.output
    ws = Workspace(tmp_path)
    for kind in ("dataset", "clip", "concepts", "embeddings", "run"):
        assert ws.manifests(kind), kind
    runs = {
        m.id: json.loads((ws.path("run", m.id) / "config.json").read_text())
        for m in ws.manifests("run")
    }
    assert len(runs) == 5  # DCG, DRIVE and the three ablation rows
    assert "DCG (a,d)-MAE angle (deg)" in out.stdout and "DRIVE V_10" in out.stdout
    for row in (ROW_A, CONTROL_ROW, "A+Ci+Si", "A+Co+So", "all"):
        assert f"| {row} |" in out.stdout
    # P3 perturbs CLIP too, so even the DCG's concepts move (the paper's 0.301 / 0.325)
    found = run_query(
        ws,
        "select max(m.value) from metrics m join runs r using (run_id) where r.stage = 'dcg' "
        "and m.perturbation = 'p3' and m.metric = 'overlap'",
    )
    assert found.rows[0][0] < 1.0
    report_md = (tmp_path / "results" / "report" / "report.md").read_text(encoding="utf-8")
    assert "## Protocol" in report_md and "training PGD: " in report_md
    assert "PGD columns: " in report_md
    checks = [line for line in out.stdout.splitlines() if line.startswith("clip check ")]
    assert len(checks) == 2 and "mean AUROC" in checks[1], out.stdout
    assert "(clip_untrained: true)" in checks[0] and "clip_untrained" not in checks[1]
    caches = ws.manifests("embeddings")  # image and text caches: all made with the trained CLIP
    assert caches and all(m.extra["clip_untrained"] is False for m in caches)
    assert res.table_path(ws, "clip_check").is_file()
    assert "p1" in out.stdout.split("pipeline query")[1]
    assert (tmp_path / "results" / "report" / "report.md").is_file()
    page = (tmp_path / "results" / "report" / "index.html").read_text(encoding="utf-8")
    shown = json.loads((tmp_path / "results" / "report" / "report.json").read_text())
    assert 0 < len(shown["frames"]) <= 24 and 0 < len(shown["segments"]) <= 3
    assert page.count('class="card"') == len(shown["frames"]) == page.count('alt="frame"')
    assert page.count('alt="segment"') == len(shown["segments"])
    assert '<h2 id="protocol">Protocol</h2>' in page and "PGD columns: " in page
