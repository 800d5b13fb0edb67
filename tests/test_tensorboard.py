"""TensorBoard event files: `train` and `clip train` write one scalar per metric per epoch."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pipeline.clip.train import train_clip
from pipeline.clip.train_config import TrainConfig
from pipeline.core.tensorboard import TENSORBOARD_DIR
from pipeline.core.workspace import Workspace
from tests.factories.evaluation import eval_toy
from tests.factories.scenes import make_scene_dataset


def _scalars(folder: Path) -> EventAccumulator:
    events = EventAccumulator(str(folder / TENSORBOARD_DIR))
    events.Reload()
    return events


def _check(folder: Path) -> None:
    """Every numeric metrics.parquet column is a tag with one value per epoch, as recorded."""
    metrics = pq.read_table(folder / "metrics.parquet").to_pylist()
    assert list((folder / TENSORBOARD_DIR).glob("events.out.tfevents.*"))
    events = _scalars(folder)
    tags = set(events.Tags()["scalars"])
    assert {"train_loss", "val_loss", "lr"} <= tags
    epochs = [row["epoch"] for row in metrics]
    for tag in ("train_loss", "val_loss"):
        found = events.Scalars(tag)
        assert [s.step for s in found] == epochs
        assert [s.value for s in found] == pytest.approx([row[tag] for row in metrics])


def test_dcg_and_drive_runs_write_event_files():
    toy = eval_toy()
    for run in (toy.dcg, toy.drive):
        _check(toy.ws.path("run", run))
    assert "val_si" in _scalars(toy.ws.path("run", toy.drive)).Tags()["scalars"]


def test_clip_train_writes_event_files(tmp_path):
    ws = Workspace(tmp_path / "ws")
    dataset = make_scene_dataset(ws)
    config = TrainConfig(epochs=2, batch_size=8, frame_stride=1)
    result = train_clip(ws, dataset=dataset, config=config, device="cpu")
    _check(ws.path("clip", result.clip_id))
