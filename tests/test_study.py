"""`pipeline study` on the toy workspace: the summary table, extending and resuming, bad input."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.results import query
from tests.factories.evaluation import eval_toy, noisy_cache
from tests.factories.toy import toy_workspace
from training.data import SplitData
from training.dcg.config import preset_config
from training.dcg.train import train_dcg
from training.evaluate.grid import EvalGrid
from training.inputs import resolve_inputs
from training.study import seeds as seed_module
from training.study import stage as stage_module
from training.study.baselines import baseline_metrics, persistence_values
from training.study.config import StudyConfig
from training.study.report import build_study_report
from training.study.splits import study_split
from training.study.stage import check_test_routes, run_study

runner = CliRunner()
SPLITS = {"train": 4, "validation": 2, "test": 3}
SWEEP = (0.0, 0.1, 0.2)
TINY_DCG = {"d_model": 16, "heads": 2, "ffn": 32, "head_hidden": 16, "layers": 1}
GRID = EvalGrid(p1=(0.1,), p2=(), p3=(), pgd=False, ks=(3,), p3_scope="head")


@pytest.fixture
def toy(tmp_path: Path):
    made = toy_workspace(tmp_path / "ws", splits=SPLITS, steps=16)
    image_id = noisy_cache(made.ws, made.embeddings, (0.03, 0.08, 0.1, 0.2))
    return made.ws, image_id, made.concepts


def _config(image_id: str, concepts: str, seeds: int, **kw) -> StudyConfig:
    kw.setdefault("sweep", SWEEP)
    return StudyConfig(
        embeddings=image_id,
        concepts=concepts,
        seeds=seeds,
        min_test_routes=3,
        dcg={**TINY_DCG, "epochs": 2, "num_threads": 1},
        drive={"epochs": 1, "adapter_hidden": 8, "k1": 3, "k2": 3, "num_threads": 1},
        **kw,
    )


def _run_dirs(ws) -> int:
    return sum(1 for p in (ws.root / "runs").iterdir() if not p.name.startswith("."))


def test_study_summary_then_one_more_seed(toy):
    ws, image_id, concepts = toy
    first = run_study(ws, _config(image_id, concepts, 2), grid=GRID)
    assert first.complete and len(first.trained) == 4 and _run_dirs(ws) == 4
    assert (ws.path("study", first.study_id) / "summary.parquet").is_file()
    table = query.run_query(ws, "select * from study_summary where kind = 'cell'")
    assert table.rows and "mean" in table.columns
    clean = [
        r
        for r in first.rows
        if r["kind"] == "cell" and r["model"] == "dcg" and r["perturbation"] == "clean"
    ]
    angle = next(r for r in clean if r["head"] == "angle" and r["metric"] == "mae")
    assert angle["n"] == 2 and angle["low"] <= angle["mean"] <= angle["high"]
    levels = {r["level"] for r in first.rows if r["perturbation"] == "p1"}
    assert levels == {0.1, 0.2}  # the sweep's sigmas beside the grid's
    kinds = {r["kind"] for r in first.rows}
    assert {"paired", "instability_reduction", "mae_ratio", "baseline"} <= kinds
    models = {r["model"] for r in first.rows if r["kind"] == "baseline"}
    assert models == {"mean", "persistence"}
    assert first.flags  # two epochs cannot beat persistence on the toy
    second = run_study(ws, _config(image_id, concepts, 3), grid=GRID)
    assert len(second.trained) == 2 and _run_dirs(ws) == 6
    assert second.study_id != first.study_id
    angle3 = next(
        r
        for r in second.rows
        if (r["kind"], r["model"], r["perturbation"], r["head"], r["metric"])
        == ("cell", "dcg", "clean", "angle", "mae")
    )
    assert angle3["n"] == 3


def test_interrupted_study_resumes(toy, monkeypatch):
    ws, image_id, concepts = toy
    real = seed_module.train_all

    def interrupted(*args, **kw):
        if kw["dcg"].optim.seed == 1:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(seed_module, "train_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_study(ws, _config(image_id, concepts, 2), grid=GRID)
    assert _run_dirs(ws) == 2
    monkeypatch.setattr(seed_module, "train_all", real)
    resumed = run_study(ws, _config(image_id, concepts, 2), grid=GRID)
    assert resumed.complete and len(resumed.trained) == 2 and _run_dirs(ws) == 4


def test_failing_seed_is_reported_and_the_study_incomplete(toy, monkeypatch):
    ws, image_id, concepts = toy
    real = seed_module.train_all

    def failing(*args, **kw):
        if kw["dcg"].optim.seed == 1:
            raise InputDataError("broken on purpose")
        return real(*args, **kw)

    monkeypatch.setattr(seed_module, "train_all", failing)
    result = run_study(ws, _config(image_id, concepts, 2), grid=GRID)
    assert not result.complete and "seed 1" in result.failed[0]
    assert "broken on purpose" in result.failed[0]
    assert not ws.exists("study", result.study_id)
    cells = [r for r in result.rows if r["kind"] == "cell" and r["model"] == "dcg"]
    assert cells and all(r["n"] == 1 for r in cells)


def test_bad_input(toy):
    ws, image_id, concepts = toy
    with pytest.raises(UsageError, match="--seeds 0"):
        run_study(ws, _config(image_id, concepts, 0))
    with pytest.raises(UsageError, match="--split-seeds 0"):
        run_study(ws, _config(image_id, concepts, 1, split_seeds=0))
    for sigma in (-0.1, math.nan):
        with pytest.raises(UsageError, match="--sweep sigma"):
            run_study(ws, StudyConfig(embeddings=image_id, seeds=1, sweep=(0.0, sigma)))
    with pytest.raises(InputDataError, match=r"test split .* has 3 routes, fewer than"):
        run_study(ws, StudyConfig(embeddings=image_id, concepts=concepts, seeds=1))
    with pytest.raises(UsageError, match=r"lacks P1 sigmas 0\.3"):
        run_study(ws, _config(image_id, concepts, 1, sweep=(0.0, 0.3)), grid=GRID)
    out = runner.invoke(
        app, ["--workspace", str(ws.root), "study", "--embeddings", image_id, "--seeds", "0"]
    )
    assert out.exit_code != 0 and "--seeds 0" in out.output and "Traceback" not in out.output


def test_persistence_is_the_previous_true_value_within_a_segment():
    signals = np.array([[1.0, 10, 0], [2, np.nan, 0], [3, 30, 0], [5, 50, 0]], np.float32)
    data = SplitData(
        "test",
        np.zeros((4, 2)),
        signals,
        ["a", "a", "a", "b"],
        np.array([0, 1, 2, 0]),
        np.array([0, 3]),
        np.array([3, 1]),
        np.ones(4, bool),
    )
    assert persistence_values(data, 0, 9.0).tolist() == [9.0, 1.0, 2.0, 9.0]
    assert persistence_values(data, 1, 9.0).tolist() == [9.0, 10.0, 9.0, 9.0]
    got = baseline_metrics(data, data, ("angle",))
    assert got["persistence"]["angle"]["mae"] == pytest.approx((1.75 + 1 + 1 + 2.25) / 4)
    assert got["mean"]["angle"]["mae"] == pytest.approx((1.75 + 0.75 + 0.25 + 2.25) / 4)
    assert json.dumps(got)  # plain floats, ready for a manifest


def test_early_stopping_stops_and_is_recorded(toy):
    ws, image_id, concepts = toy
    config = preset_config("demo", epochs=60, patience=2, lr=3e-2, num_threads=1, **TINY_DCG)
    result = train_dcg(ws, embeddings=image_id, concepts=concepts, config=config)
    assert result.epochs < 60 and result.epochs - result.best_epoch == 2
    saved = json.loads((result.path / "config.json").read_text())
    assert saved["config"]["patience"] == 2
    with pytest.raises(UsageError, match="--patience"):
        preset_config("demo", patience=0).validate()


def test_workers_run_seeds_in_processes(toy):
    ws, image_id, concepts = toy
    result = run_study(ws, _config(image_id, concepts, 2, workers=2), grid=GRID)
    assert result.complete and len(result.trained) == 4 and _run_dirs(ws) == 4
    serial = run_study(ws, _config(image_id, concepts, 2), grid=GRID)
    assert serial.study_id == result.study_id and serial.trained == []


def test_study_report_tables_curves_and_verdicts(toy):
    ws, image_id, concepts = toy
    study = run_study(ws, _config(image_id, concepts, 2), grid=GRID)
    out = runner.invoke(app, ["--workspace", str(ws.root), "report", "--study", study.study_id])
    assert out.exit_code == 0, out.output
    folder = ws.root / "results" / "report" / f"study-{study.study_id}"
    text = (folder / "table1.md").read_text()
    assert text.index("**Flags**") < text.index("## Table 1")
    assert "| dcg | clean |" in text and "baseline: persistence" in text
    assert "Telemetry: the previous step's, shared path (the paper's design)." in text
    assert re.search(r"\| drive \| p1 0\.1 \| -?\d+\.\d+ \[-?\d+\.\d+, -?\d+\.\d+\]", text)
    assert re.search(r"- p1 0\.2: DRIVE - DCG angle MAE .* \((excludes|includes) 0\)", text)
    assert (folder / "stability.png").stat().st_size > 1000


def test_study_command_prints_table1_and_query_sees_it(tmp_path):
    shutil.copytree(eval_toy().ws.root, tmp_path / "ws")
    settings = tmp_path / "tiny.toml"
    settings.write_text(
        "num_threads = 1\n[dcg]\nd_model = 16\nheads = 2\nffn = 32\nhead_hidden = 16\n"
        "layers = 1\nepochs = 2\n[drive]\nepochs = 1\nadapter_hidden = 8\nk1 = 3\nk2 = 3\n"
    )
    toy = eval_toy()
    args = ["--workspace", str(tmp_path / "ws"), "study", "--embeddings", toy.embeddings]
    args += ["--concepts", toy.concepts, "--seeds", "2", "--min-test-routes", "2", "--k", "3"]
    args += ["--sweep", "0,0.08,0.1", "--config", str(settings), "--p3-scope", "head"]
    out = runner.invoke(app, args)
    assert out.exit_code == 0, out.output
    assert "made: study" in out.output and "| dcg | clean |" in out.output
    assert "baseline: persistence" in out.output and "DRIVE - DCG" in out.output
    sql = "select count(*) from study_summary where kind = 'paired' and perturbation = 'p2'"
    got = runner.invoke(app, ["--workspace", str(tmp_path / "ws"), "query", "--format", "csv", sql])
    assert got.exit_code == 0 and int(got.output.strip().splitlines()[-1]) > 0, got.output


def test_study_command_reports_a_failing_seed_and_exits_10(toy, monkeypatch):
    ws, image_id, concepts = toy

    def failing(*args, **kw):
        raise InputDataError("broken on purpose")

    monkeypatch.setattr(seed_module, "train_all", failing)
    args = ["--workspace", str(ws.root), "study", "--embeddings", image_id, "--concepts"]
    args += [concepts, "--seeds", "1", "--min-test-routes", "3", "--sweep", "0,0.1,0.2"]
    out = runner.invoke(app, args)
    assert out.exit_code == 10
    assert "is incomplete: seed 0: run " in out.output and "broken on purpose" in out.output


def test_two_route_splits_cover_both_and_a_repeat_trains_nothing(toy):
    ws, image_id, concepts = toy
    study = run_study(ws, _config(image_id, concepts, 1, split_seeds=2), grid=GRID)
    assert study.complete and len(study.trained) == 4 and _run_dirs(ws) == 4
    assert sorted(o.replicate for o in study.seeds) == [(0, 0), (1, 0)]
    record = ws.manifest("study", study.study_id).extra["splits"]
    assert set(record) == {"0", "1"} and record["0"]["dataset"] != record["1"]["dataset"]
    info = json.loads((ws.path("dataset", record["1"]["dataset"]) / "meta/info.json").read_text())
    assert info["resplit"]["source"] == record["0"]["dataset"]
    assert info["resplit"]["split_seed"] == record["1"]["dataset_split_seed"] == 1
    folders = [ws.path("dataset", record[s]["dataset"]) for s in ("0", "1")]
    tests = [set(fmt.read_split(f, "test", ["route_id"])["route_id"].to_pylist()) for f in folders]
    assert len(tests[0]) == len(tests[1]) == 3 and tests[0] != tests[1]
    assert ws.manifest("embeddings", record["1"]["embeddings"]).extra["gathered_from"] == image_id
    cells = [r for r in study.rows if r["kind"] in ("cell", "paired")]
    assert cells and all(r["n"] == 2 for r in cells if math.isfinite(r["mean"]))
    baselines = [r for r in study.rows if r["kind"] == "baseline" and r["metric"] == "mae"]
    assert baselines and all(r["n"] == 2 and r["low"] <= r["mean"] <= r["high"] for r in baselines)
    again = run_study(ws, _config(image_id, concepts, 1, split_seeds=2), grid=GRID)
    assert again.cache_hit and again.trained == [] and _run_dirs(ws) == 4
    assert again.study_id == study.study_id
    assert "Over 2 route splits" in build_study_report(ws, study.study_id).table1


def test_too_few_test_routes_on_a_resplit_names_its_split_seed(toy):
    ws, image_id, concepts = toy
    given = resolve_inputs(ws, embeddings=image_id, concepts=concepts)
    split = study_split(ws, given, 1)
    assert split.inputs.dataset != given.dataset and split.dataset_split_seed == 1
    with pytest.raises(InputDataError) as error:
        check_test_routes(ws, split.inputs.dataset, 4, split.split_seed)
    message = str(error.value)
    assert "(split seed 1) has 3 routes, fewer than --min-test-routes 4" in message
    assert "\n" not in message


def lose_seed_one(root, config, inputs, grid, seed, split_seed=0):
    """run_seed, except that seed 1's worker dies on every try (as an out-of-memory kill would)."""
    if seed == 1:
        os._exit(1)
    return seed_module.run_seed(root, config, inputs, grid, seed, split_seed)


def _figures(rows: list[dict]) -> list[tuple]:
    """Summary rows as comparable tuples (NaN as None: an interval of one seed is NaN)."""
    return [tuple(None if v != v else v for v in row.values()) for row in rows]


def test_study_on_ray_keeps_a_lost_seed_then_matches_the_local_study(ray_instance, toy, tmp_path):
    ws, image_id, concepts = toy
    config = _config(image_id, concepts, 2)
    shutil.copytree(ws.root, tmp_path / "ray")
    local = run_study(ws, config, grid=GRID)
    on_ray = Workspace(tmp_path / "ray")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(stage_module, "run_seed", lose_seed_one)
        lost = run_study(on_ray, config, grid=GRID, distributor="ray")
    assert not lost.complete and not on_ray.exists("study", lost.study_id)
    assert len(lost.failed) == 1 and lost.failed[0].startswith("seed 1: run unknown: the engine")
    assert lost.seeds[0].runs == local.seeds[0].runs and lost.seeds[1].runs == {}
    resumed = run_study(on_ray, config, grid=GRID, distributor="ray")
    assert resumed.complete and resumed.study_id == local.study_id
    assert sorted(resumed.trained) == sorted(local.seeds[1].runs.values())
    assert [o.runs for o in resumed.seeds] == [o.runs for o in local.seeds]
    assert _figures(resumed.rows) == _figures(local.rows)


def test_study_ray_address_needs_the_ray_distributor(tmp_path):
    args = ["--workspace", str(tmp_path), "study", "--embeddings", "x", "--ray-address", "h:1"]
    out = runner.invoke(app, args)
    assert out.exit_code == 2 and "--ray-address needs --distributor ray" in out.output
