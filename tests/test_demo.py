"""`pipeline demo` end to end at a small size: every stage runs and the tables are real."""

import json

from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.workspace import Workspace


def test_demo_runs_every_stage_and_prints_both_tables(tmp_path):
    out = CliRunner().invoke(
        app, ["-w", str(tmp_path), "demo", "--segments", "6", "--seconds", "6"]
    )
    assert out.exit_code == 0, out.output
    ws = Workspace(tmp_path)
    for kind in ("dataset", "concepts", "embeddings", "run"):
        assert ws.manifests(kind), kind
    runs = {
        m.id: json.loads((ws.path("run", m.id) / "config.json").read_text())
        for m in ws.manifests("run")
    }
    assert len(runs) == 5  # DCG, DRIVE and the three ablation rows
    assert "| DCG |" in out.stdout and "| DRIVE |" in out.stdout
    for row in ("| A |", "| A+Ci+Si |", "| A+Co+So |", "| all |"):
        assert row in out.stdout
    assert "clip_untrained: true" in out.stdout
    assert "p1" in out.stdout.split("pipeline query")[1]
    assert (tmp_path / "results" / "report" / "report.md").is_file()
