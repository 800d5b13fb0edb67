"""A --finetune-clip DRIVE run is evaluated through its own image tower, end to end (tiny CLIP)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from tests.factories.tiny_clip import tiny_clip_dcg
from training import runs
from training.dcg.train import load_data, load_trained
from training.drive.config import drive_config
from training.drive.train import train_drive
from training.evaluate.grid import EvalGrid
from training.evaluate.stage import evaluate_run
from training.predict import predict

pytestmark = pytest.mark.usefixtures("one_thread")

FRAMES = {"train": 8, "validation": 4, "test": 4}


def _clean_predictions(ws: Workspace, run: str) -> np.ndarray:
    table = pq.read_table(res.table_path(ws, "predictions")).to_pylist()
    rows = [r for r in table if r["run_id"] == run and r["condition"] == "clean"]
    rows.sort(key=lambda r: (r["task"], r["segment_id"], r["frame_index"]))
    return np.array([r["prediction"] for r in rows], dtype=np.float64)


def test_finetune_clip_run_evaluates_through_its_own_tower(tmp_path: Path) -> None:
    ws, teacher = tiny_clip_dcg(tmp_path / "ws", frames=FRAMES, noise=(0.08,))
    tuned = dict(pgd_space="pixel", pgd_steps=1, k1=3, k2=3, epochs=2, adapter_hidden=8)
    run = train_drive(
        ws, from_run=teacher, config=drive_config("demo", finetune_clip=True, lr=1e-2, **tuned)
    )
    history = pq.read_table(run.path / runs.METRICS_FILE).to_pylist()
    assert all(np.isfinite(r["val_loss"]) for r in history)

    grid = EvalGrid(p1=(0.08,), p2=(), p3=(0.02,), p3_draws=1, ks=(3,))
    for ref in (teacher, run.run_id):
        evaluate_run(ws, ref, grid=grid)
    rows = pq.read_table(res.table_path(ws, "metrics")).to_pylist()
    mine = {(r["perturbation"], r["metric"]) for r in rows if r["run_id"] == run.run_id}
    assert {("clean", "mae"), ("p1", "mae"), ("p3", "overlap"), ("pgd", "overlap")} <= mine
    ours, theirs = _clean_predictions(ws, run.run_id), _clean_predictions(ws, teacher)
    assert ours.shape == theirs.shape and not np.allclose(ours, theirs)
    # the clean figures come from the tuned tower, not from the cached (untuned) embeddings
    student = load_trained(ws, run.run_id)
    cached = load_data(ws, student.inputs, "test", 240)
    on_cache = predict(student.model, cached, concepts=False).values
    on_cache = np.concatenate([on_cache[t] for t in sorted(on_cache)]).astype(np.float64)
    assert not np.allclose(np.sort(ours), np.sort(on_cache))
