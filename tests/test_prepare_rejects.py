"""Segments prepare rejects, each with its reason: broken data, quality filters, duplicates."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.cli import app
from pipeline.comma2k19 import layout
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare.segment import PrepareConfig
from pipeline.synthetic.segment import save_array
from tests.factories import raw as factories
from tests.factories.prepare import dataset_rows, prepare_dir, runner


def _drop_frames(d: Path) -> None:
    """Lose 1.5 s of frame times in the middle, as a recorder gap leaves them."""
    times = np.load(d / layout.FRAME_TIMES)
    save_array(d / layout.FRAME_TIMES, np.delete(times, np.arange(20, 50)))


def _clone(segment_dir: Path, root: Path, k: int) -> Path:
    """A copy of one segment as route k of its own, so each can carry one kind of damage."""
    target = root / "Chunk_1" / f"00000000000000{k:02d}|2018-01-01--00-00-{k:02d}" / "0"
    shutil.copytree(segment_dir, target)
    return target


def test_bad_segments_are_rejected_with_their_reason(raw_tree, tmp_path):
    good = factories.segment_dirs(raw_tree)[0]
    root = tmp_path / "bad"
    damage = {
        "kept": lambda d: None,
        "missing_array": lambda d: factories.delete_array(d, layout.SPEED_VALUE),
        "missing_video": lambda d: (d / layout.VIDEO).unlink(),
        "nan_in_array": lambda d: factories.fill_nan(d, "steering_angle", 0.2),
        "empty_array": lambda d: factories.make_empty(d, "speed"),
        "video_shorter_than_frame_times": lambda d: factories.truncate_video(d, 0.4),
        "corrupt_video": lambda d: factories.corrupt_video(d),
        "can_coverage": lambda d: factories.cut_coverage_gap(d, 1.0, 2.5),
        "frame_gap": _drop_frames,
    }
    expected = {}
    for k, (reason, hurt) in enumerate(damage.items()):
        segment = _clone(good, root, k)
        hurt(segment)
        expected[f"{segment.parent.name}/0"] = reason
    result = prepare_dir(Workspace(tmp_path / "ws"), root)
    rejects = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    got = {r["segment_id"]: r["reason"] for r in rejects}
    assert all(r["detail"] for r in rejects)
    kept = {r["segment_id"] for r in dataset_rows(result)}
    assert kept == {sid for sid, reason in expected.items() if reason == "kept"}
    assert got == {sid: reason for sid, reason in expected.items() if reason != "kept"}


def test_all_rejected_is_a_one_line_error(raw_tree, tmp_path):
    root = tmp_path / "bad"
    factories.delete_array(_clone(factories.segment_dirs(raw_tree)[0], root, 0), layout.RADAR_T)
    out = runner.invoke(
        app,
        [
            "-w",
            str(tmp_path / "ws"),
            "prepare",
            "--source",
            "dir",
            "--path",
            str(root),
            "--segment-steps",
            "16",
            "--min-steps",
            "4",
        ],
    )
    assert out.exit_code == InputDataError.exit_code
    assert "every segment was rejected (1 missing_array)" in out.output


def _cut_frame_times(d: Path) -> None:
    times = np.load(d / layout.FRAME_TIMES)
    save_array(d / layout.FRAME_TIMES, times[:40])


def _drop_lead(d: Path) -> None:
    t, value = np.load(d / layout.RADAR_T), np.load(d / layout.RADAR_VALUE)
    away = np.abs(value[:, layout.RADAR_LATERAL]) > 2.0
    save_array(d / layout.RADAR_T, t[away])
    save_array(d / layout.RADAR_VALUE, value[away])


def _stand_still(d: Path) -> None:
    save_array(d / layout.SPEED_VALUE, np.zeros_like(np.load(d / layout.SPEED_VALUE)))


def test_quality_filters_reject_short_lead_less_and_standing_segments(raw_tree, tmp_path):
    good = factories.segment_dirs(raw_tree)[0]
    root = tmp_path / "filtered"
    damage = {
        "kept": None,
        "too_few_steps": _cut_frame_times,
        "no_lead": _drop_lead,
        "zero_speed": _stand_still,
    }
    expected = {}
    for k, (reason, hurt) in enumerate(damage.items()):
        segment = _clone(good, root, k)
        if hurt:
            hurt(segment)
        expected[f"{segment.parent.name}/0"] = reason
    strict = PrepareConfig(segment_steps=16, min_steps=16, max_no_lead_share=0.5)
    result = prepare_dir(Workspace(tmp_path / "ws"), root, config=strict)
    rejects = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    assert {r["segment_id"]: r["reason"] for r in rejects} == {
        sid: reason for sid, reason in expected.items() if reason != "kept"
    }


def test_duplicate_segment_folders_are_rejected_once(raw_tree, tmp_path):
    good = factories.segment_dirs(raw_tree)[0]
    root = tmp_path / "dup"
    first = _clone(good, root, 0)
    copy = root / "Chunk_2" / first.parent.name / "0"
    shutil.copytree(first, copy)
    result = prepare_dir(Workspace(tmp_path / "ws"), root, workers=2)
    rejects = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    assert [(r["segment_id"], r["reason"]) for r in rejects] == [
        (f"{first.parent.name}/0", "duplicate_segment")
    ]
    assert {r["segment_id"] for r in dataset_rows(result)} == {f"{first.parent.name}/0"}
