"""`pipeline evaluate`: the perturbation grid on a tiny trained DCG and DRIVE, and its errors.

The workspace is tests/factories/evaluation.py's evaluation toy; each test copies it, so each
starts without results.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from tests.factories.evaluation import FAST, EvalToy, K, eval_toy
from training import runs as run_layout
from training.dcg.train import load_data, load_trained
from training.evaluate.grid import DEFAULT_P1, DEFAULT_P2, EvalGrid, check_levels
from training.evaluate.metrics import error_metrics, topk_overlap
from training.evaluate.perturbations import adversarial_images, attack_config, with_parameter_noise
from training.evaluate.stage import RunEvaluation, evaluate, evaluate_run, latest_runs

runner = CliRunner()


@pytest.fixture
def etoy(tmp_path: Path) -> EvalToy:
    """A private copy of the evaluation workspace."""
    toy = eval_toy()
    shutil.copytree(toy.ws.root, tmp_path / "ws")
    return EvalToy(Workspace(tmp_path / "ws"), *list(toy.__dict__.values())[1:])


def _metrics(ws: Workspace):
    return pq.read_table(res.table_path(ws, "metrics")).to_pylist()


def _value(rows, perturbation, task, metric, level=None, k=None, draw=0):
    found = [
        r["value"]
        for r in rows
        if r["perturbation"] == perturbation
        and r["head"] == task
        and r["metric"] == metric
        and r["k"] == k
        and r["draw"] == draw
        and (level is None or abs(r["level"] - level) < 1e-9)
    ]
    assert len(found) == 1, (perturbation, task, metric, level, k, draw, found)
    return found[0]


def test_grid_writes_every_condition_with_counts(etoy):
    result = evaluate_run(etoy.ws, etoy.dcg, grid=FAST)
    rows = _metrics(etoy.ws)
    conditions = {(r["perturbation"], r["level"], r["draw"]) for r in rows}
    expected = {("clean", 0.0, 0), ("pgd", 0.08, 0)}
    expected |= {("p1", s, 0) for s in DEFAULT_P1} | {("p2", r, 0) for r in DEFAULT_P2}
    expected |= {("p3", s, d) for s in (0.01, 0.02, 0.03) for d in range(2)}
    assert conditions == expected
    data = load_data(etoy.ws, load_trained(etoy.ws, etoy.dcg).inputs, "test", 240)
    with_lead = int(np.isfinite(data.signals[:, 1]).sum())
    clean_distance = [r for r in rows if r["perturbation"] == "clean" and r["head"] == "distance"]
    assert {r["metric"] for r in clean_distance} == {"mae", "mean_error", "abs_mean_error", "rmse"}
    assert {r["n"] for r in clean_distance} == {with_lead} and with_lead < data.rows
    assert _value(rows, "clean", "angle", "mae") == pytest.approx(
        result.summary["clean"]["angle mae"]
    )
    assert _value(rows, "p1", "concepts", "overlap", 0.1, K) < 1.0
    assert _value(rows, "p2", "concepts", "overlap", 0.15, K) < 1.0
    assert not [r for r in rows if r["metric"] == "teacher_overlap"]


def test_metrics_agree_with_stored_predictions(etoy):
    evaluate_run(etoy.ws, etoy.dcg, grid=FAST)
    from pipeline.results.query import run_query

    found = run_query(
        etoy.ws,
        "select m.value, p.mae, p.frames, m.n from metrics m join ("
        " select perturbation, level, head, avg(abs(prediction - target)) mae,"
        " count(target) frames from predictions where condition = 'p1:0.08' group by all) p"
        " using (perturbation, level, head) where m.metric = 'mae'",
    )
    assert len(found.rows) == 2
    for value, mae, frames, n in found.rows:
        assert value == pytest.approx(mae, rel=1e-5) and frames == n
    topk = run_query(etoy.ws, "select count(*), count(distinct condition) from concept_topk")
    frames = load_data(etoy.ws, load_trained(etoy.ws, etoy.dcg).inputs, "test", 240).rows
    conditions = 1 + 3 + 3 + 3 * 2 + 1
    assert topk.rows[0] == (conditions * frames * 5, conditions)


def test_reevaluation_replaces_the_runs_rows(etoy):
    # clip check and study write their own tables
    written = [n for n in res.TABLES if n not in ("clip_check", "study_summary")]
    evaluate_run(etoy.ws, etoy.dcg, grid=FAST)
    counts = {n: pq.read_metadata(res.table_path(etoy.ws, n)).num_rows for n in written}
    evaluate_run(etoy.ws, etoy.dcg, grid=FAST)
    again = {n: pq.read_metadata(res.table_path(etoy.ws, n)).num_rows for n in written}
    assert again == counts and counts["runs"] == 1


def test_drive_run_gets_teacher_overlap_and_parameter_noise_moves_its_concepts(etoy):
    evaluate_run(etoy.ws, etoy.drive, grid=FAST)
    rows = _metrics(etoy.ws)
    assert 0 <= _value(rows, "clean", "concepts", "teacher_overlap", k=K) <= 1
    assert _value(rows, "p3", "concepts", "overlap", 0.03, K, 0) < 1.0
    run = pq.read_table(res.table_path(etoy.ws, "runs")).to_pylist()[0]
    assert run["stage"] == "drive" and run["parent_run"] == etoy.dcg
    assert run["losses"] == "ci,si,co,so" and run["clip_untrained"] is True
    protocol = json.loads(run["protocol"])
    assert protocol["p3_scope"] == "head" and protocol["telemetry"] == "previous"
    assert protocol["telemetry_path"] == "shared"  # the teacher's, as recorded by DRIVE
    assert protocol["eval_pgd"]["space"] == "embedding" and protocol["concept_scale"] == "cos"
    assert protocol["train_pgd"]["step"] == "l2" and protocol["attack_objective"]


def test_bare_evaluate_takes_latest_dcg_and_drive(etoy):
    assert latest_runs(etoy.ws) == [etoy.dcg, etoy.drive]
    grid = EvalGrid(p1=(0.08,), p2=(), p3=(), pgd=False, ks=(K,))
    done = evaluate(etoy.ws, grid=grid)
    assert [d.run_id for d in done] == [etoy.dcg, etoy.drive]


def test_cli_evaluate_then_query(etoy):
    args = ["--workspace", str(etoy.ws.root), "evaluate", "--run", etoy.dcg[:6], "--p2", "none"]
    refused = runner.invoke(app, [*args, "--p3", "0.02", "--k", "3"])
    assert refused.exit_code != 0 and "pass --p3-scope head" in refused.output
    assert len(refused.output.strip().splitlines()) == 1
    p3 = ["--p3", "0.02", "--p3-draws", "2", "--p3-scope", "head"]
    result = runner.invoke(app, [*args, *p3, "--k", "3"])
    assert result.exit_code == 0, result.output
    assert f"evaluated: run {etoy.dcg}" in result.output
    query = "select count(*) as n from metrics where perturbation='p1'"
    found = runner.invoke(
        app, ["--workspace", str(etoy.ws.root), "query", query, "--format", "csv"]
    )
    assert found.exit_code == 0 and int(found.output.split()[1]) > 0


@pytest.mark.parametrize(
    ("option", "value", "needle"),
    [
        ("--p1", "1.5", "--p1 level 1.5 is out of range"),
        ("--p2", "1", "--p2 level 1 is out of range"),
        ("--p3", "0", "--p3 level 0 is out of range"),
        ("--pgd-eps", "-0.1", "--pgd-eps level -0.1 is out of range"),
        ("--k", "9", "--k 9 is outside 1..8"),
        ("--p3-draws", "0", "--p3-draws 0"),
        ("--p3-scope", "clip", "--p3-scope must be model or head, not 'clip'"),
    ],
)
def test_bad_levels_are_one_line_usage_errors(etoy, option, value, needle):
    args = ["--workspace", str(etoy.ws.root), "evaluate", "--run", etoy.dcg, option, value]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert needle in result.output and len(result.output.strip().splitlines()) == 1
    assert not res.results_dir(etoy.ws).exists()


def test_unknown_run_is_not_found(etoy):
    result = runner.invoke(app, ["--workspace", str(etoy.ws.root), "evaluate", "--run", "nope"])
    assert result.exit_code == 3 and "no run 'nope'" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_deleted_concept_set_is_a_clear_error(etoy):
    shutil.rmtree(etoy.ws.path("concepts", etoy.concepts))
    with pytest.raises(NotFoundError, match=f"concept set {etoy.concepts}, which is no longer"):
        evaluate_run(etoy.ws, etoy.dcg, grid=FAST)


def test_missing_pieces_fail_before_work_and_name_the_fix(etoy):
    with pytest.raises(NotFoundError, match=r"no noise sigma 0\.05"):
        evaluate_run(etoy.ws, etoy.dcg, grid=EvalGrid(p1=(0.05,), ks=(K,)))
    with pytest.raises(NotFoundError, match="pipeline concepts perturb --from"):
        evaluate_run(etoy.ws, etoy.dcg, grid=EvalGrid(p2=(0.2,), ks=(K,)))
    assert not res.results_dir(etoy.ws).exists()


def test_check_levels_sorts_and_dedups():
    assert check_levels("p1", [0.1, 0.03, 0.1]) == (0.03, 0.1)
    with pytest.raises(UsageError):
        check_levels("p2", [float("nan")])


def test_parameter_noise_is_seeded_per_draw_and_leaves_buffers(etoy):
    model = load_trained(etoy.ws, etoy.drive).model
    a = with_parameter_noise(model, 0.02, seed=0, draw=0)
    b = with_parameter_noise(model, 0.02, seed=0, draw=0)
    c = with_parameter_noise(model, 0.02, seed=0, draw=1)
    pa_, pb, pc = (dict(m.named_parameters()) for m in (a, b, c))
    name = "g.adapter.down.weight"
    assert torch.equal(pa_[name], pb[name]) and not torch.equal(pa_[name], pc[name])
    delta = (pa_[name] - dict(model.named_parameters())[name]).detach().std()
    assert 0.015 < float(delta) < 0.025
    assert torch.equal(a.g.text, model.g.text) and torch.equal(a.signal_std, model.signal_std)


def test_pgd_stays_in_the_ball_and_changes_concepts(etoy):
    trained = load_trained(etoy.ws, etoy.dcg)
    data = load_data(etoy.ws, trained.inputs, "test", 240)
    config = attack_config({}, 0.05, K)
    adversarial = adversarial_images(trained.model, data, config, seed=0, batch_size=4)
    norms = np.linalg.norm(adversarial - np.asarray(data.images, np.float32), axis=1)
    assert norms.max() <= 0.05 + 1e-5 and norms.min() > 0
    with torch.no_grad():
        clean = trained.model.g(torch.from_numpy(np.asarray(data.images, np.float32))).numpy()
        moved = trained.model.g(torch.from_numpy(adversarial)).numpy()
    assert topk_overlap(clean, moved, K).mean() <= 1.0
    assert np.abs(clean - moved).max() > 0


def test_attack_config_keeps_a_drive_runs_embedding_eps():
    saved = {"drive": {"pgd_eps": 0.05, "pgd_space": "embedding", "pgd_steps": 3}}
    assert attack_config(saved, None, 4).pgd_eps == 0.05
    assert attack_config(saved, None, 4).pgd_steps == 3
    assert attack_config({"drive": {"pgd_eps": 0.3, "pgd_space": "pixel"}}, None, 4).pgd_eps == 0.08


def test_error_metrics_exclude_missing_and_report_abs_mean_error():
    pred = np.array([1.0, 2.0, 5.0, 7.0])
    target = np.array([2.0, 4.0, np.nan, 6.0])
    found = error_metrics(pred, target)
    assert found["n"] == 3
    assert found["mae"] == pytest.approx(4 / 3)
    assert found["mean_error"] == pytest.approx(-2 / 3) and found[
        "abs_mean_error"
    ] == pytest.approx(2 / 3)
    assert found["rmse"] == pytest.approx(np.sqrt(6 / 3))


def test_topk_overlap_counts_shared_indices():
    a = np.array([[4.0, 3.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0]])
    b = np.array([[4.0, 1.0, 3.0, 2.0], [4.0, 3.0, 2.0, 1.0]])
    assert topk_overlap(a, a, 2).tolist() == [1.0, 1.0]
    assert topk_overlap(a, b, 2).tolist() == [0.5, 0.0]
    assert topk_overlap(a, b, 4).tolist() == [1.0, 1.0]


def test_p2_retrain_trains_a_fresh_dcg_per_perturbed_set(etoy):
    grid = EvalGrid(p1=(), p2=(0.15,), p3=(), pgd=False, ks=(K,), p2_mode="retrain")
    runs_before = {m.id for m in etoy.ws.manifests("run")}
    evaluate_run(etoy.ws, etoy.dcg, grid=grid)
    fresh = [m for m in etoy.ws.manifests("run") if m.id not in runs_before]
    assert len(fresh) == 1
    assert fresh[0].inputs["concepts"] == etoy.perturbed[0.15]
    dcg_config = load_trained(etoy.ws, etoy.dcg)
    retrained = load_trained(etoy.ws, fresh[0].id)
    assert retrained.model.spec == dcg_config.model.spec
    rows = _metrics(etoy.ws)
    perturbations = {r["perturbation"] for r in rows}
    assert perturbations == {"clean", "p2_retrain"}
    # g has no trained parameters in DCG: retraining moves the heads, not the concept vector
    retrain_mae = _value(rows, "p2_retrain", "angle", "mae", 0.15)
    evaluate_run(etoy.ws, etoy.dcg, grid=replace(grid, p2_mode="swap"))
    assert _value(_metrics(etoy.ws), "p2", "angle", "mae", 0.15) != pytest.approx(retrain_mae)


def test_p2_retrain_of_a_drive_run_retrains_dcg_then_drive(etoy):
    grid = EvalGrid(p1=(), p2=(0.15,), p3=(), pgd=False, ks=(K,), p2_mode="retrain")
    runs_before = {m.id for m in etoy.ws.manifests("run")}
    evaluate_run(etoy.ws, etoy.drive, grid=grid)
    fresh = {m.extra["stage"]: m for m in etoy.ws.manifests("run") if m.id not in runs_before}
    assert set(fresh) == {"dcg", "drive"}
    assert fresh["dcg"].inputs["concepts"] == etoy.perturbed[0.15]
    assert fresh["drive"].inputs["teacher"] == fresh["dcg"].id
    drive_saved = run_layout.read_config(etoy.ws.path("run", etoy.drive))["drive"]
    assert run_layout.read_config(etoy.ws.path("run", fresh["drive"].id))["drive"] == drive_saved
    rows = _metrics(etoy.ws)
    assert _value(rows, "p2_retrain", "concepts", "teacher_overlap", 0.15, K) >= 0


def test_p2_retrain_of_a_drive_run_whose_parent_is_gone_is_refused(etoy):
    shutil.rmtree(etoy.ws.path("run", etoy.dcg))
    grid = EvalGrid(p1=(), p2=(0.15,), p3=(), pgd=False, ks=(K,), p2_mode="retrain")
    with pytest.raises(NotFoundError, match=r"retrains its DCG parent \w+, which is gone"):
        evaluate_run(etoy.ws, etoy.drive, grid=grid)


def test_p2_unknown_modes_are_refused(etoy):
    out = CliRunner().invoke(
        app, ["-w", str(etoy.ws.root), "evaluate", "--run", etoy.dcg, "--p2", "regrow"]
    )
    assert out.exit_code == 2 and "--p2 mode 'regrow'" in out.output


def test_summary_columns_stay_apart_after_long_names():
    figures = {"overlap@10": 0.5, "teacher_overlap@10": 0.25}
    lines = RunEvaluation("r", "dcg", "test", 1.0, True, {"clean": figures}).lines()
    assert lines[0].split() == ["condition", "overlap@10", "teacher_overlap@10"]
    assert lines[1].split() == ["clean", "0.5000", "0.2500"]


def test_the_default_k_is_capped_at_the_runs_concept_count(etoy):
    evaluate_run(etoy.ws, etoy.dcg, grid=EvalGrid(p1=(0.08,), p2=(), p3=(), pgd=False))
    ks = {r["k"] for r in _metrics(etoy.ws) if r["k"] is not None}
    assert ks == {8}  # the toy set has 8 concepts, under the default 10


def test_a_k_the_runs_cannot_have_fails_before_any_model_loads(etoy, monkeypatch):
    from training.evaluate import stage

    def no_work(*args, **kwargs):
        raise AssertionError("a model was loaded before the k check")

    monkeypatch.setattr(stage, "load_run", no_work)
    with pytest.raises(UsageError, match=r"--k 9 is outside 1\.\.8"):
        evaluate(etoy.ws, runs=[etoy.dcg, etoy.drive], grid=EvalGrid(ks=(9,)))
    assert not res.results_dir(etoy.ws).exists()
