"""DCG training end to end on the toy workspace: learning, run layout, resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from tests.factories.toy import TOY_CONCEPTS, TOY_SPLITS, Toy, publish_concepts, toy_workspace
from training import loop, losses, runs
from training.checkpoints import load_checkpoint
from training.dcg.config import preset_config
from training.dcg.train import load_trained, predict_split, train_dcg
from training.loop import TrainingDivergedError

TRAIN_BATCHES = TOY_SPLITS["train"] // 4


def tiny_config(**overrides):
    values = dict(d_model=16, ffn=32, heads=2, head_hidden=16, layers=2, epochs=3, lr=3e-3)
    return preset_config("demo", **{**values, **overrides})


def train(toy: Toy, **overrides):
    config = tiny_config(**overrides)
    return train_dcg(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts, config=config)


@pytest.fixture
def toy(tmp_path: Path) -> Toy:
    return toy_workspace(tmp_path / "ws")


def test_dcg_beats_the_train_mean_baseline(toy: Toy) -> None:
    result = train(toy, d_model=32, ffn=64, head_hidden=32, epochs=12)
    for name in ("angle", "distance"):
        row = result.summary[name]
        assert row["val_mae"] < 0.5 * row["baseline_mae"], (name, row)


def test_run_layout_config_metrics_and_checkpoints(toy: Toy) -> None:
    result = train(toy)
    path = toy.ws.path(runs.KIND, result.run_id)
    assert result.path == path and not result.cache_hit
    config = json.loads((path / runs.CONFIG_FILE).read_text())
    assert config["stage"] == "dcg" and config["run_id"] == result.run_id
    assert config["inputs"]["dataset"] == toy.dataset
    assert config["inputs"]["text_embeddings"] == toy.text
    assert config["config"]["attention"] == "causal" and config["model"]["concepts"] == 8
    metrics = pq.read_table(path / runs.METRICS_FILE).to_pylist()
    assert [m["epoch"] for m in metrics] == [1, 2, 3]
    for column in (
        "train_loss",
        "train_angle",
        "val_loss",
        "val_distance_mae",
        "baseline_angle_mae",
    ):
        assert all(np.isfinite(m[column]) for m in metrics), column
    best = load_checkpoint(path / runs.BEST_CHECKPOINT)
    assert best["epoch"] == result.best_epoch
    assert best["val_loss"] == min(m["val_loss"] for m in metrics)
    assert "g.text" in best["model"] and "signal_mean" in best["model"]
    last = load_checkpoint(path / runs.LAST_CHECKPOINT)
    group = last["optimizer"]["param_groups"][0]
    assert (group["lr"], group["weight_decay"]) == (
        result.config.optim.lr,
        result.config.optim.weight_decay,
    )
    assert "exp_avg_sq" in next(iter(last["optimizer"]["state"].values()))  # Adam's state
    manifest = toy.ws.manifest(runs.KIND, result.run_id)
    assert manifest.inputs["embeddings"] == toy.embeddings
    assert manifest.extra["summary"] == result.summary


def test_same_inputs_and_seed_reproduce_the_run(tmp_path: Path) -> None:
    first = train(toy_workspace(tmp_path / "a"))
    second = train(toy_workspace(tmp_path / "b"))
    assert first.run_id == second.run_id
    a = load_checkpoint(first.path / runs.BEST_CHECKPOINT)["model"]
    b = load_checkpoint(second.path / runs.BEST_CHECKPOINT)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    other_seed = train(toy_workspace(tmp_path / "c"), seed=1)
    assert other_seed.run_id != first.run_id


def test_second_call_is_a_cache_hit(toy: Toy, monkeypatch: pytest.MonkeyPatch) -> None:
    first = train(toy, epochs=1)
    monkeypatch.setattr(loop, "train_epoch", lambda *a, **k: pytest.fail("trained again"))
    again = train(toy, epochs=1)
    assert again.cache_hit and again.run_id == first.run_id and again.summary == first.summary


def test_interrupted_run_resumes_from_the_last_finished_epoch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reference = train(toy_workspace(tmp_path / "ref"), epochs=4)
    toy = toy_workspace(tmp_path / "ws")
    real = loop.train_epoch

    def interrupted(*args, **kwargs):
        if kwargs["epoch"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "train_epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(toy, epochs=4)
    assert not toy.ws.exists(runs.KIND, reference.run_id)
    monkeypatch.setattr(loop, "train_epoch", real)
    resumed = train_dcg(toy.ws, resume=reference.run_id[:8])
    assert resumed.run_id == reference.run_id and resumed.resumed_from == 2
    done = pq.read_table(resumed.path / runs.METRICS_FILE).to_pylist()
    expected = pq.read_table(reference.path / runs.METRICS_FILE).to_pylist()
    drop = {"seconds"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in done] == [
        {k: v for k, v in r.items() if k not in drop} for r in expected
    ]
    a = load_checkpoint(resumed.path / runs.LAST_CHECKPOINT)["model"]
    b = load_checkpoint(reference.path / runs.LAST_CHECKPOINT)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_nan_loss_stops_naming_epoch_and_batch(toy: Toy, monkeypatch: pytest.MonkeyPatch) -> None:
    real = losses.masked_rmse
    calls = {"n": 0}

    def poisoned(pred, target):
        calls["n"] += 1
        value = real(pred, target)
        return value * float("nan") if calls["n"] == 2 * TRAIN_BATCHES + 3 else value

    monkeypatch.setattr(losses, "masked_rmse", poisoned)
    with pytest.raises(TrainingDivergedError, match=r"epoch 2, batch 2 of 3.*epoch 1\)"):
        train(toy)
    staging = runs.find_run(toy.ws, "")
    assert not staging.finished
    kept = load_checkpoint(staging.path / runs.LAST_CHECKPOINT)
    assert kept["epoch"] == 1 and len(kept["history"]) == 1
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())


def test_single_tasks_and_no_telemetry(toy: Toy) -> None:
    angle = train(toy, task="angle", telemetry="none", epochs=1)
    assert set(angle.summary) == {"angle"}
    config = json.loads((angle.path / runs.CONFIG_FILE).read_text())
    assert (
        config["model"]["telemetry"] is False and config["config"]["attention"] == "bidirectional"
    )
    distance = train(toy, task="distance", epochs=1)
    assert set(distance.summary) == {"distance"}
    assert distance.run_id != angle.run_id


def test_trained_model_loads_and_predicts_a_split(toy: Toy) -> None:
    result = train(toy, epochs=1)
    trained = load_trained(toy.ws, result.run_id)
    assert not trained.model.training and trained.config.optim.epochs == 1
    predictions = predict_split(toy.ws, trained, "test", concepts=True)
    rows = TOY_SPLITS["test"] * 40
    assert predictions.values["angle"].shape == (rows,)
    assert np.isfinite(predictions.values["distance"]).all()
    assert predictions.concepts.shape == (rows, TOY_CONCEPTS)
    no_lead = np.isnan(predictions.target("distance"))
    assert no_lead.any() and predictions.metrics()["distance"]["frames"] == rows - no_lead.sum()
    table = predictions.table()
    assert table.column_names[:4] == ["segment_id", "frame_index", "pred_angle", "angle"]


def test_concept_set_size_must_match_the_checkpoint(toy: Toy) -> None:
    result = train(toy, epochs=1)
    smaller, _ = publish_concepts(toy.ws, size=5)
    with pytest.raises(InputDataError, match="trained on 8"):
        load_trained(toy.ws, result.run_id, concepts=smaller)
    same_size = load_trained(toy.ws, result.run_id, concepts=toy.concepts)
    assert same_size.model.g.concepts == TOY_CONCEPTS


def test_resume_of_an_unknown_run_and_bad_settings(toy: Toy) -> None:
    with pytest.raises(NotFoundError, match="no run"):
        train_dcg(toy.ws, resume="deadbeef")
    with pytest.raises(UsageError, match="--task"):
        tiny_config(task="speed")
    with pytest.raises(UsageError, match="--window"):
        tiny_config(window=3)
    with pytest.raises(UsageError, match="--d-model"):
        train(toy, d_model=0, heads=3)  # 8 concepts + 5 telemetry features = 13
