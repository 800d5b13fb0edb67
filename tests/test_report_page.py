"""`results/report/index.html` from an evaluated toy workspace: its structure, that a results
folder copied with its dataset renders the same page, and a headless chromium load.

The workspace is tests/factories/evaluation.py's evaluation toy (a tiny DCG and DRIVE on toy
frames that are real JPEGs), evaluated once per module on clean, P1 sigma 0.08, P3 (two draws)
and PGD.
"""

from __future__ import annotations

import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.results import tables as res
from pipeline.results.report import build_report
from pipeline.results.report.data import ReportData
from pipeline.results.report.frames import (
    HELD,
    LEFT,
    NEW,
    browser_conditions,
    frame_cards,
    marked,
    overlap,
)
from tests.browser import load_page
from tests.factories.evaluation import eval_toy
from training.evaluate.grid import EvalGrid
from training.evaluate.stage import evaluate

K = 3
# P3 scope head: the evaluation toy's caches come from no loadable CLIP (see FAST there)
GRID = EvalGrid(p1=(0.08,), p2=(), p3=(0.01,), p3_draws=2, ks=(K,), p3_scope="head")
runner = CliRunner()


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """A copy of the evaluation toy with DCG and DRIVE evaluated on its test split."""
    toy = eval_toy()
    root = tmp_path_factory.mktemp("report-page") / "ws"
    shutil.copytree(toy.ws.root, root)
    ws = Workspace(root)
    evaluate(ws, runs=[toy.dcg, toy.drive], split="test", grid=GRID)
    return ws


class _Outline(HTMLParser):
    """The parts of the page the tests check: ids, card images, run cells, marks, first tag."""

    def __init__(self):
        super().__init__()
        self.ids, self.images, self.cells, self.classes = [], [], [], []
        self.first_in_body = None
        self._in_body = False
        self._data_target = None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if self._in_body and self.first_in_body is None:
            self.first_in_body = (tag, attrs.get("class"))
        self._in_body = self._in_body or tag == "body"
        self.ids += [attrs["id"]] if "id" in attrs else []
        self.classes += [attrs["class"]] if "class" in attrs else []
        if tag == "img" and attrs.get("alt") == "frame":
            self.images.append(attrs["src"])
        self._data_target = self.cells if tag == "td" else None

    def handle_data(self, data):
        if self._data_target is not None:
            self._data_target.append(data.strip())


def _outline(page: Path) -> _Outline:
    parser = _Outline()
    parser.feed(page.read_text(encoding="utf-8"))
    return parser


def test_page_has_every_run_both_tables_and_n_frame_cards(evaluated):
    report = build_report(evaluated, frames=12)
    page = _outline(report.page)
    assert page.first_in_body == ("p", "warning")  # the untrained-CLIP warning comes first
    text = report.page.read_text(encoding="utf-8")
    assert not re.search(r'(src|href)="(https?:)?//', text) and "<link" not in text  # no fetches
    assert {"runs", "table1", "table2", "plots", "frames", "segments"} <= set(page.ids)
    assert all(run_id in page.cells for run_id in report.runs) and len(report.runs) == 2
    assert page.classes.count("card") == 12 == report.frames == len(page.images)
    for src in page.images:
        image = cv2.imread(str(report.path / src))
        assert image is not None and image.shape == (224, 224, 3)
    assert "left" in page.classes and "new" in page.classes  # PGD moves the tiny models' concepts
    assert (report.path / "table1.csv").read_text().startswith('condition,"DCG (a,d)-MAE angle')
    assert "\\toprule" in (report.path / "table2.tex").read_text()
    stems = ("angle_mae", "concepts_overlap3", "distance_mae")
    plots = sorted(p.name for p in (report.path / "plots").iterdir())
    assert plots == [f"{stem}.{ext}" for stem in stems for ext in ("png", "svg")]
    assert len(list((report.path / "segments").glob("segment*.svg"))) == 2  # the toy has 2


def test_frame_vk_averages_to_the_metric_and_marks_are_consistent(evaluated, tmp_path):
    data = ReportData(evaluated, None, "test")
    cards = frame_cards(data, K, 10**6, tmp_path / "frames")
    test_frames = fmt.read_split(evaluated.path(fmt.KIND, _dataset(evaluated)), "test", ["split"])
    assert len(cards) == test_frames.num_rows  # every test frame when N exceeds them
    perturbed = [c for c in browser_conditions(data) if c.perturbation != res.CLEAN]
    assert [c.perturbation for c in perturbed] == [res.P1, res.PGD]
    for model in range(2):
        run_id = cards[0].models[model].run_id
        for condition in perturbed:
            views = [card.models[model] for card in cards]
            mean = np.mean([v.overlap[condition.label] for v in views])
            metric = data.get(
                run_id, condition.perturbation, condition.level, "concepts", "overlap", K
            )
            assert mean == pytest.approx(metric.value, abs=1e-6)
            for view in views:
                states = [c.state for c in view.concepts[condition.label]]
                assert states.count(HELD) + states.count(NEW) == K
                assert states.count(LEFT) == states.count(NEW)
                assert view.overlap[condition.label] == pytest.approx(states.count(HELD) / K)


def _dataset(ws: Workspace) -> str:
    con = res.connect(ws)
    (dataset,) = con.execute("select distinct dataset from runs").fetchone()
    con.close()
    return dataset


def test_marked_and_overlap_on_a_hand_example():
    clean = [(1, "a"), (2, "b"), (3, "c")]
    perturbed = [(2, "b"), (4, "d"), (1, "a")]
    concepts = marked(clean, perturbed)
    assert [(c.statement, c.rank, c.state) for c in concepts] == [
        ("b", 1, HELD),
        ("d", 2, NEW),
        ("a", 3, HELD),
        ("c", None, LEFT),
    ]
    assert overlap(clean, perturbed, 3) == pytest.approx(2 / 3)
    assert overlap(clean, [], 3) is None


def test_copied_results_and_dataset_render_the_same_page(evaluated, tmp_path):
    first = build_report(evaluated, frames=6, segments=1).page.read_text(encoding="utf-8")
    copy = Workspace(tmp_path / "elsewhere")
    shutil.copytree(res.results_dir(evaluated), res.results_dir(copy))
    dataset = _dataset(evaluated)
    shutil.copytree(evaluated.path(fmt.KIND, dataset), copy.path(fmt.KIND, dataset))
    second = build_report(copy, frames=6, segments=1).page.read_text(encoding="utf-8")
    stamp = re.compile(r"generated \d{4}-\d\d-\d\d \d\d:\d\d UTC")
    assert stamp.sub("", first) == stamp.sub("", second)
    shutil.rmtree(copy.path(fmt.KIND, dataset))
    bare = build_report(copy, frames=6, segments=0)
    page = _outline(bare.page)
    assert page.images == [] and "is not in this workspace" in bare.page.read_text()


def test_damaged_dataset_shard_is_a_clear_error(evaluated, tmp_path):
    copy = Workspace(tmp_path / "damaged")
    shutil.copytree(res.results_dir(evaluated), res.results_dir(copy))
    dataset = _dataset(evaluated)
    shutil.copytree(evaluated.path(fmt.KIND, dataset), copy.path(fmt.KIND, dataset))
    (shard,) = fmt.split_shards(copy.path(fmt.KIND, dataset), "test")
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(InputDataError, match=r"test-00000-of-00001\.parquet"):
        build_report(copy, frames=2, segments=0)


def test_cli_report_counts_are_checked(evaluated):
    bad = runner.invoke(app, ["--workspace", str(evaluated.root), "report", "--frames", "-1"])
    assert bad.exit_code == 2 and "--frames -1: must be 0 or more" in bad.output
    bad = runner.invoke(app, ["--workspace", str(evaluated.root), "report", "--segments", "-2"])
    assert bad.exit_code == 2 and "--segments -2" in bad.output
    done = runner.invoke(app, ["--workspace", str(evaluated.root), "report", "--frames", "4"])
    assert done.exit_code == 0, done.output
    assert "index.html" in done.output


def test_page_loads_in_headless_chromium_without_console_errors(evaluated, tmp_path):
    report = build_report(evaluated, frames=8)
    loaded = load_page(report.page, tmp_path, size=(1400, 1800))
    assert loaded.console == []
    assert 'data-ready="1"' in loaded.dom and loaded.dom.count('class="card"') == 8
    image = cv2.imread(str(loaded.screenshot))
    assert image is not None and image.shape == (1800, 1400, 3)
    background = np.array([255, 255, 255])
    share = float((np.abs(image.astype(int) - background).sum(axis=2) > 30).mean())
    assert share > 0.05, f"only {share:.1%} of the screenshot is not blank"


def test_the_browser_check_sees_a_script_error(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text("<!DOCTYPE html><html><body><p>x</p><script>null.f();</script></body></html>")
    loaded = load_page(page, tmp_path, size=(200, 100))
    assert any("Uncaught TypeError" in line for line in loaded.console)
    assert 'data-ready="1"' not in loaded.dom
