"""`pipeline clip check`: AUROC, scoring per attribute, results table, CLI, and a small real run."""

from __future__ import annotations

import itertools
import logging
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.clip.check import (
    HEADLINE,
    AttributeRow,
    CheckResult,
    auroc,
    check_clip,
    example_concepts,
    score_attributes,
    store_results,
)
from pipeline.clip.train import train_clip
from pipeline.clip.train_config import TrainConfig
from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.results.query import run_query
from pipeline.results.tables import table_path
from tests.factories.dataset import make_dataset
from tests.factories.scenes import make_scene_dataset

runner = CliRunner()


def _pairwise_auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    pos, neg = scores[positive], scores[~positive]
    wins = sum((p > n) + 0.5 * (p == n) for p, n in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


def test_auroc_matches_the_pairwise_definition():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 60).astype(float)  # many ties
    positive = rng.random(60) < 0.3
    assert auroc(scores, positive) == pytest.approx(_pairwise_auroc(scores, positive))
    labels = np.array([False, False, True, True])
    assert auroc(np.array([0.1, 0.2, 0.3, 0.4]), labels) == 1.0
    assert auroc(np.array([0.4, 0.3, 0.2, 0.1]), labels) == 0.0
    assert auroc(np.ones(4), labels) == 0.5
    assert math.isnan(auroc(np.arange(4.0), np.ones(4, bool)))


def _scene(weather: str, time_of_day: str = "day") -> dict:
    return {
        "time_of_day": time_of_day,
        "weather": weather,
        "lead_vehicle": "none",
        "curve": "straight",
        "traffic": "light",
        "lane_count": 2,
        "road_works": False,
    }


def test_score_attributes_uses_the_statements_naming_each_value():
    statements = ["a photo of a highway in thick fog", "a photo of a highway in the rain"]
    text = np.eye(3)[:2]  # fog -> axis 0, rain -> axis 1
    scenes = [_scene("fog"), _scene("fog"), _scene("rain"), _scene("clear")]
    image = np.array([[1, 0, 0], [0.9, 0.1, 0], [0, 1, 0], [0, 0, 1.0]])
    routes = ["a", "b", "a", "c"]
    scored = score_attributes(image, text, statements, scenes, routes)
    rows = {f"{r.attribute}={r.value}": r for r in scored}
    assert rows["weather=fog"].auroc == 1.0 and rows["weather=rain"].auroc == 1.0
    assert (rows["weather=fog"].n_pos, rows["weather=fog"].n_neg) == (2, 2)
    assert rows["weather=fog"].statements == 1 and rows["weather=fog"].headline
    assert (rows["weather=fog"].pos_routes, rows["weather=fog"].neg_routes) == (2, 2)
    assert (rows["weather=rain"].pos_routes, rows["weather=rain"].neg_routes) == (1, 3)
    assert math.isnan(rows["weather=clear"].auroc)  # no statement names it
    assert math.isnan(rows["time_of_day=day"].auroc)  # every frame is day: one class
    assert not rows["road_works=false"].headline and rows["road_works=true"].headline
    assert math.isnan(rows["weather=clear"].top_k_share)


def test_top_k_share_counts_frames_with_a_naming_statement_in_their_own_top_k():
    statements = ["in thick fog", "a truck", "a bus", "a van", "a lorry"]
    text = np.eye(5)
    scenes = [_scene("fog"), _scene("fog"), _scene("rain")]
    image = np.array([[0.5, 0.9, 0.1, 0, 0], [0.1, 0.9, 0.8, 0.7, 0], [1.0, 0, 0, 0, 0]])
    rows = {
        f"{r.attribute}={r.value}": r for r in score_attributes(image, text, statements, scenes)
    }
    assert rows["weather=fog"].top_k_share == 0.5  # frame 0 ranks fog 2nd, frame 1 ranks it 4th


def test_example_concepts_are_the_top_statements_over_the_frames_with_the_value():
    statements = ["in thick fog", "in the rain", "at night"]
    text = np.eye(3)
    scenes = [_scene("rain"), _scene("fog"), _scene("fog")]
    image = np.array([[0, 1, 0.5], [0.9, 0, 0.4], [0.2, 0, 1.0]])
    examples = example_concepts(image, text, statements, scenes, k=2)
    assert examples["weather=fog"] == ["at night", "in thick fog"]  # means 0.7 and 0.55
    assert examples["weather=rain"] == ["in the rain", "at night"]
    assert "weather=clear" not in examples and "curve=straight" not in examples


def test_headline_mean_is_over_attributes():
    rows = [
        AttributeRow("weather", "fog", 1.0, 1, 1, 1, True),
        AttributeRow("weather", "rain", 0.6, 1, 1, 1, True),
        AttributeRow("curve", "left", 0.5, 1, 1, 1, True),
        AttributeRow("curve", "straight", 0.0, 1, 1, 1, False),
    ]
    result = CheckResult("tiny", True, "set", "ds", "test", 2, rows)
    per = result.per_attribute()
    assert per["weather"] == pytest.approx(0.8) and per["curve"] == 0.5
    assert math.isnan(per["time_of_day"]) and set(per) == set(HEADLINE)
    assert result.mean == pytest.approx(0.65)


def test_results_table_replaces_only_its_own_rows(tmp_path: Path):
    ws = Workspace(tmp_path)
    row = AttributeRow("weather", "fog", 0.7, 3, 4, 1, True)
    store_results(ws, CheckResult("tiny", True, "set", "ds", "test", 7, [row]))
    store_results(ws, CheckResult("clip:x", False, "set", "ds", "test", 7, [row]))
    better = AttributeRow("weather", "fog", 0.9, 3, 4, 1, True)
    path = store_results(ws, CheckResult("clip:x", False, "set", "ds", "test", 7, [better]))
    assert path == table_path(ws, "clip_check")
    table = pq.read_table(path).to_pylist()
    assert sorted((r["clip"], r["auroc"]) for r in table) == [("clip:x", 0.9), ("tiny", 0.7)]
    assert {k for k in table[0]} >= {"clip", "concepts", "dataset", "split", "attribute", "auroc"}
    assert all(r["n_pos"] == 3 and r["n_neg"] == 4 for r in table)


def test_results_are_queryable_and_an_old_schema_is_refused(tmp_path: Path):
    ws = Workspace(tmp_path)
    row = AttributeRow("weather", "fog", 0.7, 3, 4, 1, True, pos_routes=2, neg_routes=3)
    path = store_results(ws, CheckResult("tiny", True, "set", "ds", "test", 7, [row]))
    found = run_query(ws, "select clip, value, auroc, pos_routes from clip_check")
    assert found.rows == [("tiny", "fog", 0.7, 2)]
    pq.write_table(pq.read_table(path).drop_columns(["pos_routes", "neg_routes"]), path)
    with pytest.raises(InputDataError, match=r"another results schema.*pipeline clip check"):
        store_results(ws, CheckResult("clip:x", False, "set", "ds", "test", 7, [row]))


def test_bad_input(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    ws = Workspace(tmp_path)
    plain = make_dataset(ws, frames_per_split=4)
    with pytest.raises(InputDataError, match="no scene attributes"):
        check_clip(ws, dataset=plain, device="cpu")
    scened = make_scene_dataset(ws, frames_per_segment=2, segments_per_split=1)
    with caplog.at_level(logging.WARNING, logger="pipeline.clip.check"):
        thin = check_clip(ws, dataset=scened, device="cpu")
    left = next(r for r in thin.rows if (r.attribute, r.value) == ("curve", "left"))
    assert (left.pos_routes, left.neg_routes) == (1, 1)
    assert "curve=left" in caplog.text and "fewer than 3 routes" in caplog.text
    with pytest.raises(UsageError, match="--split 'dev'"):
        check_clip(ws, dataset=scened, split="dev")
    with pytest.raises(NotFoundError):
        check_clip(ws, dataset=scened, concepts="no-such-set")
    with pytest.raises(NotFoundError, match="no dataset"):
        check_clip(ws, dataset="missing")
    bad = runner.invoke(app, ["--workspace", str(ws.root), "clip", "check", "--dataset", plain])
    assert bad.exit_code == InputDataError.exit_code and "no scene attributes" in bad.output
    assert "Traceback" not in bad.output


# A small run: frames whose look follows time of day, weather and curve (tests/test_clip_train.py),
# 24 segments per split; the test split's frames are unseen (other noise, other segments).
SMALL_TRAIN = TrainConfig(epochs=12, batch_size=32)
MARGIN = 0.15  # measured: untrained 0.49, trained 0.68 (curve 1.0, time of day 0.55)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory):
    ws = Workspace(tmp_path_factory.mktemp("clip-check"))
    dataset = make_scene_dataset(ws, frames_per_segment=8, segments_per_split=24)
    trained = train_clip(ws, dataset=dataset, config=SMALL_TRAIN, device="cpu")
    return ws, dataset, trained


def test_trained_clip_is_clearly_better_than_untrained(small_run):
    ws, dataset, trained = small_run
    before = check_clip(ws, clip="tiny", dataset=dataset, device="cpu")
    after = check_clip(ws, clip=trained.spec, dataset=dataset, device="cpu")
    assert before.clip_untrained and not after.clip_untrained
    assert abs(before.mean - 0.5) < 0.15
    assert after.mean >= before.mean + MARGIN, (before.per_attribute(), after.per_attribute())
    assert after.per_attribute()["curve"] >= 0.9  # the mirrored pairs teach left from right
    stored = pq.read_table(table_path(ws, "clip_check")).to_pylist()
    assert {r["clip"] for r in stored} == {"tiny", trained.spec}
    # Lead and road works have one value in these frames: their views were left out.
    views = ws.manifest("clip", trained.clip_id).extra["views"]
    assert views == ["curve", "time_of_day@0.5", "weather@0.5"]


def test_cli_check_prints_the_table_and_the_mean(small_run):
    ws, dataset, trained = small_run
    args = ["--workspace", str(ws.root), "clip", "check", "--clip", trained.spec]
    result = runner.invoke(app, [*args, "--dataset", dataset, "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert "weather" in result.output and "mean AUROC:" in result.output
    assert "clip_untrained" not in result.output
    assert "clip_check.parquet" in result.output
    assert "top concepts of time_of_day=" in result.output
