"""DRIVE in pixel space: decoded frames through the tiny CLIP image encoder, optionally trained."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from pipeline.clip.models import load_clip
from tests.factories.tiny_clip import tiny_clip_dcg
from training import runs
from training.checkpoints import load_checkpoint
from training.drive.config import drive_config
from training.drive.train import CLIP_TOWER, train_drive

pytestmark = pytest.mark.usefixtures("one_thread")


def test_pixel_space_drive_trains_and_finetune_clip_moves_the_image_tower(tmp_path: Path) -> None:
    ws, teacher = tiny_clip_dcg(tmp_path / "ws")
    pixel = dict(pgd_space="pixel", pgd_steps=1, k1=3, k2=3, epochs=1, adapter_hidden=8)

    result = train_drive(ws, from_run=teacher, config=drive_config("demo", **pixel))
    assert result.dependability["pgd"] | {"student": 0, "teacher": 0} == {
        "space": "pixel",
        "norm": "linf",
        "eps": 0.08,
        "student": 0,
        "teacher": 0,
    }
    metrics = pq.read_table(result.path / runs.METRICS_FILE).to_pylist()
    assert metrics[0]["train_si"] > 0 and metrics[0]["val_si"] > 0  # the pixels were attacked

    tuned = train_drive(
        ws, from_run=teacher, config=drive_config("demo", finetune_clip=True, **pixel)
    )
    state = load_checkpoint(tuned.path / runs.LAST_CHECKPOINT)["model"]
    original = load_clip("tiny").model.visual.state_dict()
    tower = {k[len(CLIP_TOWER) + 1 :]: v for k, v in state.items() if k.startswith(CLIP_TOWER)}
    assert tower.keys() == original.keys()
    assert any(not torch.equal(tower[k], original[k]) for k in original)  # CLIP's tower trained
    assert not any(
        k.startswith(f"{CLIP_TOWER}.")
        for k in load_checkpoint(result.path / runs.LAST_CHECKPOINT)["model"]
    )  # without --finetune-clip, CLIP stays outside the student
