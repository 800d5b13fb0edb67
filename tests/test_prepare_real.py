"""`pipeline prepare` on segments shaped like real Comma2k19 ones (issue 16).

Real CAN and radar logs start 30-45 ms after the first video frame, the radar reports many
track addresses (empty ones at a fixed far distance), some radar logs are empty, and real trees
come as zips without an inner chunk folder or extracted with `_` for `|` in route folders.
"""

from __future__ import annotations

import dataclasses
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import discover_dir, discover_zip, zip_chunk
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from pipeline.synthetic.plan import SegmentSpec
from pipeline.synthetic.segment import save_array, segment_arrays
from tests.factories.real import (
    EXAMPLE_ROUTE,
    EXAMPLE_SEGMENT,
    NO_OBJECT_M,
    RADAR_TRACKS,
    RealSegment,
    check_example_shapes,
    write_real_segment,
)

ALL_TRAIN = PrepareConfig(split_fractions=(1.0, 0.0, 0.0))
ANY_LEAD = dataclasses.replace(ALL_TRAIN, max_no_lead_share=1.0)


def _segment_dir(root: Path, route: str = EXAMPLE_ROUTE, chunk: str = "Chunk_1") -> Path:
    return root / chunk / route / EXAMPLE_SEGMENT


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    """A tree holding one segment in the official example's shape (read-only)."""
    root = tmp_path_factory.mktemp("real")
    write_real_segment(_segment_dir(root))
    return root


def _prepare(tmp_path: Path, tree: Path, config: PrepareConfig = ALL_TRAIN):
    ws = Workspace(tmp_path / "ws")
    return prepare(ws, source=SourceSpec(kind="dir", path=tree / "Chunk_1"), config=config)


def _rows(result) -> list[dict]:
    rows = []
    for split in fmt.SPLITS:
        for shard in fmt.split_shards(result.path, split):
            rows += pq.read_table(shard).to_pylist()
    return sorted(rows, key=lambda r: (r["segment_id"], r["frame_index"]))


def _rejects(result) -> dict[str, tuple[str, str]]:
    rows = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    return {r["segment_id"]: (r["reason"], r["detail"]) for r in rows}


def test_a_real_format_segment_gives_240_full_rows_and_a_card_naming_the_radar_point(
    example, tmp_path
):
    segment = _segment_dir(example)
    check_example_shapes(segment)
    radar_t = np.load(segment / layout.RADAR_T)
    addresses = np.load(segment / layout.RADAR_VALUE)[:, layout.RADAR_ADDRESS]
    assert len(np.unique(addresses)) == RADAR_TRACKS
    first_frame = np.load(segment / layout.FRAME_TIMES)[0]
    assert np.load(segment / layout.SPEED_T)[0] - first_frame == pytest.approx(0.04, abs=0.001)
    assert radar_t[0] > first_frame

    result = _prepare(tmp_path, example)
    rows = _rows(result)
    assert len(rows) == 240
    assert all(r["steering_angle_deg"] is not None and r["speed_mps"] is not None for r in rows)
    assert all(r["can_covered"] for r in rows)
    leads = [r["lead_distance_m"] for r in rows]
    assert sum(d is not None for d in leads) / len(rows) >= 0.95
    assert all(d is None or 20.0 < d < 45.0 for d in leads)  # never the far empty tracks
    assert rows[0]["source_frame_index"] == 1  # the first frame with every log running
    card = (result.path / fmt.CARD).read_text()
    assert layout.RADAR_REFERENCE_POINT in card


def test_first_frame_grid_keeps_the_old_rule_and_its_null_first_row(example, tmp_path):
    result = _prepare(tmp_path, example, dataclasses.replace(ALL_TRAIN, grid_start="first-frame"))
    rows = _rows(result)
    assert len(rows) == 240 and rows[0]["source_frame_index"] == 0
    assert rows[0]["steering_angle_deg"] is None and rows[0]["lead_distance_m"] is None
    assert all(r["speed_mps"] is not None for r in rows[1:])


def test_without_the_distance_cap_empty_far_tracks_read_as_a_lead(example, tmp_path):
    uncapped = dataclasses.replace(ALL_TRAIN, lead_max_distance_m=1000.0)
    leads = [r["lead_distance_m"] for r in _rows(_prepare(tmp_path, example, uncapped))]
    assert NO_OBJECT_M in leads and all(d is not None for d in leads)


def test_a_synthetic_segment_whose_can_starts_40_ms_late_gives_240_finite_steps(tmp_path):
    spec = SegmentSpec(
        seed=5, route_seed=9, route_time_s=0.0, boot_start_s=812.0, frames=1200, log_delay_s=0.04
    )
    arrays, _, _ = segment_arrays(spec)
    assert arrays[layout.SPEED_T][0] - arrays[layout.FRAME_TIMES][0] == pytest.approx(0.04)
    folder = write_real_segment(_segment_dir(tmp_path / "tree"))  # its small video
    for name, array in arrays.items():
        save_array(folder / name, array)
    rows = _rows(_prepare(tmp_path, tmp_path / "tree", ANY_LEAD))
    assert len(rows) == 240
    assert np.isfinite([r["steering_angle_deg"] for r in rows]).all()
    assert np.isfinite([r["speed_mps"] for r in rows]).all()


def test_an_empty_radar_log_keeps_the_segment_with_no_lead(tmp_path):
    write_real_segment(_segment_dir(tmp_path / "tree"), RealSegment(radar_rows=False))
    rows = _rows(_prepare(tmp_path, tmp_path / "tree", ANY_LEAD))
    assert len(rows) == 240 and all(r["lead_distance_m"] is None for r in rows)
    strict = r"every segment was rejected \(1 no_lead\); no_lead: raise --max-no-lead-share"
    with pytest.raises(InputDataError, match=strict):
        _prepare(tmp_path / "strict", tmp_path / "tree")  # the no_lead filter decides


def test_bad_real_input_is_a_per_segment_outcome(example, tmp_path):
    """Short video, NaN radar distances, repeated frame times: kept or a reason, never a crash."""
    tree = tmp_path / "tree"
    routes = {}
    for k, damage in enumerate(("short_video", "short_times", "nan_radar", "repeats")):
        route = f"b0c9d2329ad1606b|2018-08-02--08-34-{k:02d}"
        routes[damage] = f"{route}/{EXAMPLE_SEGMENT}"
        segment = _segment_dir(tree, route)
        spec = RealSegment(
            video_frames=1190 if damage == "short_video" else None,
            frames=1190 if damage == "short_times" else 1200,
        )
        write_real_segment(segment, spec)
        if damage == "nan_radar":
            value = np.load(segment / layout.RADAR_VALUE)
            value[::3, layout.RADAR_FORWARD] = np.nan
            save_array(segment / layout.RADAR_VALUE, value)
        if damage == "repeats":
            times = np.load(segment / layout.FRAME_TIMES)
            times[600] = times[599]
            save_array(segment / layout.FRAME_TIMES, times)
    result = _prepare(tmp_path, tree)
    rejects = _rejects(result)
    reason, detail = rejects[routes["short_video"]]
    assert reason == "video_shorter_than_frame_times" and "assumed to be at the end" in detail
    assert rejects[routes["short_times"]][0] == "too_few_steps"
    kept = {r["segment_id"] for r in _rows(result)}
    assert kept == {routes["nan_radar"], routes["repeats"]}


def _zip_without_chunk_folder(tree: Path, archive: Path) -> Path:
    """A zip whose members start at the route folder, as some real chunk zips do."""
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zf:
        chunk = tree / "Chunk_1"
        for path in sorted(p for p in chunk.rglob("*") if p.is_file()):
            zf.write(path, path.relative_to(chunk).as_posix())
    return archive


def test_a_zip_without_a_chunk_folder_takes_its_number_from_its_name(example, tmp_path):
    archive = _zip_without_chunk_folder(example, tmp_path / "Chunk_7.zip")
    with zipfile.ZipFile(archive) as zf:
        assert not any(n.startswith("Chunk_") for n in zf.namelist())
    refs, rejections = discover_zip(archive)
    assert rejections == [] and [(r.segment_id, r.chunk) for r in refs] == [
        (f"{EXAMPLE_ROUTE}/{EXAMPLE_SEGMENT}", 7)
    ]
    ws = Workspace(tmp_path / "ws")
    result = prepare(ws, source=SourceSpec(kind="zip", path=archive), config=ALL_TRAIN)
    assert {r["chunk"] for r in _rows(result)} == {7}


def test_a_tree_with_underscore_route_folders_gives_the_zip_ids(example, tmp_path):
    """comma's unzip helper for NTFS/exFAT writes `<dongle>_<time>` for `<dongle>|<time>`."""
    msft = tmp_path / "msft"
    shutil.copytree(
        _segment_dir(example), _segment_dir(msft, EXAMPLE_ROUTE.replace("|", "_"), "Chunk_7")
    )
    archive = _zip_without_chunk_folder(example, tmp_path / "Chunk_7.zip")
    zipped = [(r.segment_id, r.route_id, r.chunk) for r in discover_zip(archive)[0]]
    extracted = [(r.segment_id, r.route_id, r.chunk) for r in discover_dir(msft / "Chunk_7")]
    assert extracted == zipped == [(f"{EXAMPLE_ROUTE}/{EXAMPLE_SEGMENT}", EXAMPLE_ROUTE, 7)]
    ws = Workspace(tmp_path / "ws")
    result = prepare(ws, source=SourceSpec(kind="dir", path=msft / "Chunk_7"), config=ALL_TRAIN)
    assert {(r["segment_id"], r["route_id"]) for r in _rows(result)} == {zipped[0][:2]}


def test_chunk_names_take_only_ascii_digits():
    """`\\d` would match "٣" (Arabic-Indic three), which int() reads as 3: no chunk name."""
    assert layout.CHUNK_DIR_RE.match("Chunk_7") and zip_chunk(Path("Chunk_7.zip")) == 7
    assert layout.CHUNK_FILE_RE.match("raw_data/Chunk_7.zip")
    assert not layout.CHUNK_DIR_RE.match("Chunk_\u0663")
    assert not layout.CHUNK_ZIP_NAME_RE.match("Chunk_\u0663.zip")
    assert not layout.CHUNK_FILE_RE.match("raw_data/Chunk_\u0663.zip")
    assert zip_chunk(Path("Chunk_\u0663.zip")) == 0
