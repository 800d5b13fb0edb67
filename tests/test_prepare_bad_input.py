"""`pipeline prepare` on hostile or broken input: every case is a rejection or a UsageError."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import struct
import zipfile
from dataclasses import fields
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import discover_dir, discover_dir_with_duplicates, discover_zip
from pipeline.core.errors import UsageError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec, dir_fingerprint
from pipeline.prepare.stage import prepare
from pipeline.synthetic.segment import save_array
from tests.factories import raw as factories
from tests.factories.prepare import prepare_with_options

SMALL = PrepareConfig(
    segment_steps=16, min_steps=4, max_no_lead_share=1.0, split_fractions=(1.0, 0.0, 0.0)
)


def _clone(segment_dir: Path, root: Path, k: int, chunk: int = 1) -> Path:
    """A copy of one segment as route k of its own (segment 0) under Chunk_<chunk>."""
    target = root / f"Chunk_{chunk}" / f"00000000000000{k:02d}|2018-01-01--00-00-{k:02d}" / "0"
    shutil.copytree(segment_dir, target)
    return target


def _good(raw_tree: Path) -> Path:
    return factories.segment_dirs(raw_tree)[0]


def _rejects(result) -> dict[str, tuple[str, str]]:
    rows = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    return {r["segment_id"]: (r["reason"], r["detail"]) for r in rows}


def _segments(result) -> list[dict]:
    return pq.read_table(result.path / fmt.SEGMENTS).to_pylist()


def _zip_members(archive: Path, members: dict[str, Path]) -> Path:
    """A zip holding each file under the exact member name given (no name clean-up)."""
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zf:
        for name, path in members.items():
            zf.writestr(zipfile.ZipInfo(name), path.read_bytes())
    return archive


def _segment_members(segment_dir: Path, prefix: str, sep: str = "/") -> dict[str, Path]:
    files = sorted(p for p in segment_dir.rglob("*") if p.is_file())
    return {prefix + sep.join(p.relative_to(segment_dir).parts): p for p in files}


def _break_crc(archive: Path, member: str) -> None:
    """Flip the CRC-32 of one member in the central directory; its data stays intact."""
    with zipfile.ZipFile(archive) as zf:
        pos = zf.start_dir
    data = bytearray(archive.read_bytes())
    while data[pos : pos + 4] == b"PK\x01\x02":
        name_len, extra_len, comment_len = struct.unpack("<HHH", data[pos + 28 : pos + 34])
        if data[pos + 46 : pos + 46 + name_len].decode() == member:
            (crc,) = struct.unpack("<I", data[pos + 16 : pos + 20])
            data[pos + 16 : pos + 20] = struct.pack("<I", crc ^ 0xFFFFFFFF)
        pos += 46 + name_len + extra_len + comment_len
    archive.write_bytes(bytes(data))


# Finding: the same segment under two chunks of one zip.


def test_a_segment_under_two_chunks_of_a_zip_is_a_duplicate_like_in_a_dir(raw_tree, tmp_path):
    root = tmp_path / "tree"
    first = _clone(_good(raw_tree), root, 0, chunk=1)
    second = _clone(_good(raw_tree), root, 0, chunk=2)
    steer = np.load(second / layout.STEERING_VALUE)
    save_array(second / layout.STEERING_VALUE, steer + 30.0)  # the copies differ
    sid = f"{first.parent.name}/0"
    archive = factories.zip_tree(root, tmp_path / "Chunk_1.zip")

    refs, rejections = discover_zip(archive)
    assert [(r.segment_id, r.chunk) for r in refs] == [(sid, 1)]
    assert [(r.segment_id, r.reason) for r in rejections] == [(sid, "duplicate_segment")]
    assert "Chunk_2/" in rejections[0].detail and "Chunk_1/" in rejections[0].detail
    dir_rejections = discover_dir_with_duplicates(root)[1]
    assert [(r.segment_id, r.reason) for r in dir_rejections] == [(sid, "duplicate_segment")]

    result = prepare(Workspace(tmp_path / "ws"), source=SourceSpec("zip", archive), config=SMALL)
    assert _rejects(result)[sid][0] == "duplicate_segment"
    assert [(s["segment_id"], s["chunk"]) for s in _segments(result)] == [(sid, 1)]


# Finding: a segment folder not named by a number was dropped without a word ("²" passed).


@pytest.mark.parametrize("source", ["dir", "zip"])
def test_a_segment_folder_not_named_by_a_number_is_a_rejection_row(raw_tree, tmp_path, source):
    root = tmp_path / "tree"
    kept = _clone(_good(raw_tree), root, 0)
    names = {"x1": _clone(_good(raw_tree), root, 1), "\u00b2": _clone(_good(raw_tree), root, 2)}
    for name, folder in names.items():
        folder.rename(folder.with_name(name))
    path = root if source == "dir" else factories.zip_tree(root, tmp_path / "Chunk_1.zip")
    result = prepare(Workspace(tmp_path / "ws"), source=SourceSpec(source, path), config=SMALL)
    assert [s["segment_id"] for s in _segments(result)] == [f"{kept.parent.name}/0"]
    rejects = _rejects(result)
    for name, folder in names.items():
        reason, detail = rejects[f"{folder.parent.name}/{name}"]
        assert reason == "bad_segment_name" and "ASCII digits" in detail
    assert result.rejected == {"bad_segment_name": 2}


# Finding: zip member names with backslash separators.


def test_backslash_member_names_are_parsed_as_paths(raw_tree, tmp_path):
    good = _good(raw_tree)
    route = good.parent.name
    members = {
        **_segment_members(good, f"Chunk_1/{route}/0/"),
        **_segment_members(good, f"Chunk_1\\{route}\\1\\", sep="\\"),  # Windows tool style
        **_segment_members(good, f"Chunk_1\\{route}/2/"),  # mixed
    }
    archive = _zip_members(tmp_path / "Chunk_1.zip", members)

    refs, rejections = discover_zip(archive)
    assert rejections == []
    assert [(r.segment_id, r.route_id, r.chunk) for r in refs] == [
        (f"{route}/{k}", route, 1) for k in range(3)
    ]
    result = prepare(Workspace(tmp_path / "ws"), source=SourceSpec("zip", archive), config=SMALL)
    assert _rejects(result) == {}
    segments = _segments(result)
    assert [(s["segment_id"], s["route_id"], s["chunk"]) for s in segments] == [
        (f"{route}/{k}", route, 1) for k in range(3)
    ]
    assert len({s["steps"] for s in segments}) == 1  # all three read the same files


def test_backslash_names_that_climb_out_are_unsafe(raw_tree, tmp_path):
    good = _good(raw_tree)
    members = {
        **_segment_members(good, f"Chunk_1/{good.parent.name}/0/"),
        **_segment_members(good, f"Chunk_1\\..\\..\\{good.parent.name}\\3\\", sep="\\"),
    }
    refs, rejections = discover_zip(_zip_members(tmp_path / "Chunk_1.zip", members))
    assert [r.segment_id for r in refs] == [f"{good.parent.name}/0"]
    assert rejections and {r.reason for r in rejections} == {"unsafe_member_name"}


# Finding: the dir fingerprint missed edits past the first 64 KiB (and then any edit that kept
# the file's size and modification time).


def test_dir_fingerprint_sees_every_byte_and_not_the_mtime(raw_tree, tmp_path):
    segment = factories.copy_segment(_good(raw_tree), tmp_path / "tree")
    video = segment / layout.VIDEO
    size = 1 << 18
    video.write_bytes(np.random.default_rng(0).bytes(size))

    def fingerprint() -> str:
        return dir_fingerprint(discover_dir(tmp_path / "tree"))

    def overwrite(offset: int) -> None:
        stat = video.stat()
        with open(video, "r+b") as fh:
            fh.seek(offset)
            fh.write(b"\x00" * 16)
        os.utime(video, ns=(stat.st_atime_ns, stat.st_mtime_ns))
        assert video.stat().st_size == size

    before = fingerprint()
    os.utime(video, ns=(1, 1))  # a copy that does not keep mtimes: same content, same id
    assert fingerprint() == before
    overwrite(size // 2)  # the middle, same size and mtime
    middle = fingerprint()
    assert middle != before
    overwrite(size - 100)
    assert fingerprint() != middle


# Finding: NaN (and infinity) passed the option checks.

FLOAT_OPTIONS = [
    "--fps",
    "--lead-lateral-m",
    "--lead-max-age-s",
    "--lead-max-distance-m",
    "--can-max-gap-s",
    "--max-frame-offset-s",
    "--max-zero-speed-share",
    "--max-no-lead-share",
    "--max-uncovered-share",
]


@pytest.mark.parametrize(
    "args, option",
    [([option, "nan"], option) for option in FLOAT_OPTIONS]
    + [
        (["--lead-lateral-m", "inf"], "--lead-lateral-m"),
        (["--split", "nan,0,0"], "--split"),
        (["--split", "0.5,nan,0.5"], "--split"),
        (["--split", "inf,0,0"], "--split"),
    ],
)
def test_non_finite_float_options_are_usage_errors(tmp_path, args, option):
    out = prepare_with_options(tmp_path, *args)
    assert out.exit_code == 2, out.output
    assert f"{option} must be a finite number" in out.output
    assert "Traceback" not in out.output


def test_every_float_field_of_the_config_must_be_finite():
    floats = [f for f in fields(PrepareConfig) if isinstance(f.default, (float, tuple))]
    assert len(floats) >= 10
    for f in floats:
        value = (math.nan, 0.5, 0.5) if isinstance(f.default, tuple) else math.nan
        problems = PrepareConfig(**{f.name: value}).problems()
        assert len(problems) == 1 and "must be a finite number" in problems[0], f.name
    assert PrepareConfig().problems() == []


# Findings: odd arrays and scene files are rejections, and the coverage reason is the true one.


def _shift_can_clock(d: Path) -> None:
    for t_name in (layout.SPEED_T, layout.STEERING_T):
        save_array(d / t_name, np.load(d / t_name) + 1000.0)


def _scene(d: Path, edit) -> None:
    scene = json.loads((d / layout.SCENE_FILE).read_text())
    (d / layout.SCENE_FILE).write_text(json.dumps(edit(scene)))


def _speed_as(dtype) -> object:
    def hurt(d: Path) -> None:
        save_array(d / layout.SPEED_VALUE, np.load(d / layout.SPEED_VALUE).astype(dtype))

    return hurt


def test_odd_dtypes_and_scene_files_are_rejections(raw_tree, tmp_path):
    damage = {
        "kept": lambda d: None,
        "kept_int_speed": _speed_as(np.int16),
        "non_numeric_array": lambda d: save_array(
            d / layout.SPEED_VALUE, np.load(d / layout.SPEED_VALUE).astype(str)
        ),
        "non_numeric_array_complex": lambda d: save_array(
            d / layout.SPEED_VALUE, np.load(d / layout.SPEED_VALUE).astype(np.complex128) + 1j
        ),
        "non_numeric_array_frame_times": lambda d: save_array(
            d / layout.FRAME_TIMES, np.load(d / layout.FRAME_TIMES).astype(str)
        ),
        "invalid_scene": lambda d: (d / layout.SCENE_FILE).write_text("[1, 2, 3]"),
        "invalid_scene_type": lambda d: _scene(
            d, lambda s: {**s, "static": {**s["static"], "lane_count": "abc"}, "per_frame": {}}
        ),
        "invalid_scene_series": lambda d: _scene(d, lambda s: {**s, "per_frame": {"curve": 1}}),
        "unreadable_scene": lambda d: (d / layout.SCENE_FILE).write_text("{not json"),
        "logs_start_after_video": _shift_can_clock,
    }
    root = tmp_path / "bad"
    expected = {}
    for k, (label, hurt) in enumerate(damage.items()):
        segment = _clone(_good(raw_tree), root, k)
        hurt(segment)
        expected[f"{segment.parent.name}/0"] = label
    result = prepare(Workspace(tmp_path / "ws"), source=SourceSpec("dir", root), config=SMALL)
    rejects = _rejects(result)
    assert {sid for sid, label in expected.items() if label.startswith("kept")} == {
        s["segment_id"] for s in _segments(result)
    }
    for sid, label in expected.items():
        if not label.startswith("kept"):
            reason, detail = rejects[sid]
            assert label.startswith(reason) and detail, (label, reason, detail)
    complex_sid = next(s for s, label in expected.items() if label.endswith("_complex"))
    assert "complex128" in rejects[complex_sid][1]


def test_zip_members_failing_their_crc_are_rejections(raw_tree, tmp_path):
    good = _good(raw_tree)
    routes = [f"00000000000000{k:02d}|2018-01-01--00-00-{k:02d}" for k in range(4)]
    members = {}
    for route in routes:
        members.update(_segment_members(good, f"Chunk_1/{route}/0/"))
    archive = _zip_members(tmp_path / "Chunk_1.zip", members)
    broken = {
        routes[1]: layout.VIDEO,
        routes[2]: layout.SCENE_FILE,
        routes[3]: layout.SPEED_T,
    }
    for route, name in broken.items():
        _break_crc(archive, f"Chunk_1/{route}/0/{name}")
    result = prepare(Workspace(tmp_path / "ws"), source=SourceSpec("zip", archive), config=SMALL)
    rejects = _rejects(result)
    assert [s["segment_id"] for s in _segments(result)] == [f"{routes[0]}/0"]
    assert {sid: reason for sid, (reason, _) in rejects.items()} == {
        f"{routes[1]}/0": "corrupt_video",
        f"{routes[2]}/0": "unreadable_scene",
        f"{routes[3]}/0": "unreadable_array",
    }
    assert all("CRC" in detail for _, detail in rejects.values()), rejects


def _damage_member_data(archive: Path, member: str) -> None:
    """Flip one byte inside a stored member's data; the central directory stays intact."""
    with zipfile.ZipFile(archive) as zf:
        info = zf.getinfo(member)
    data = bytearray(archive.read_bytes())
    name_len, extra_len = struct.unpack(
        "<HH", data[info.header_offset + 26 : info.header_offset + 30]
    )
    start = info.header_offset + 30 + name_len + extra_len
    data[start + info.file_size // 2] ^= 0xFF
    archive.write_bytes(bytes(data))


def test_a_damaged_zip_and_its_good_download_are_different_datasets(raw_tree, tmp_path):
    routes = [f"00000000000000{k:02d}|2018-01-01--00-00-{k:02d}" for k in range(2)]
    members = {}
    for route in routes:
        members.update(_segment_members(_good(raw_tree), f"Chunk_1/{route}/0/"))
    good = _zip_members(tmp_path / "good.zip", members)
    archive = tmp_path / "Chunk_1.zip"
    shutil.copy(good, archive)
    _damage_member_data(archive, f"Chunk_1/{routes[1]}/0/{layout.SPEED_T}")
    ws = Workspace(tmp_path / "ws")
    damaged = prepare(ws, source=SourceSpec("zip", archive), config=SMALL)
    assert _rejects(damaged)[f"{routes[1]}/0"][0] == "unreadable_array"
    assert damaged.read_errors == [f"{routes[1]}/0"]
    info = json.loads((damaged.path / fmt.INFO).read_text())
    assert info["read_errors"] == [f"{routes[1]}/0"]
    assert "unreadable bytes" in (damaged.path / fmt.CARD).read_text()
    assert info["source"]["sha256"] == [hashlib.sha256(archive.read_bytes()).hexdigest()]

    shutil.copy(good, archive)  # the re-download, at the same path
    fresh = prepare(ws, source=SourceSpec("zip", archive), config=SMALL)
    assert fresh.dataset_id != damaged.dataset_id and not fresh.cache_hit
    assert len(_segments(fresh)) == 2 and not fresh.read_errors
    assert prepare(ws, source=SourceSpec("zip", archive), config=SMALL).cache_hit


@pytest.mark.parametrize("name", ["../x", "", "a b", "latest"])
def test_a_bad_name_is_refused_before_any_work(raw_tree, tmp_path, name):
    ws = Workspace(tmp_path / "ws")
    source = SourceSpec(kind="dir", path=raw_tree)
    with pytest.raises(UsageError, match="bad name"):
        prepare(ws, source=source, config=SMALL, name=name)
    assert not ws.kind_dir(fmt.KIND).exists() or not list(ws.kind_dir(fmt.KIND).iterdir())


@pytest.mark.parametrize("kind", ["hub", "synthetic"])
def test_a_path_that_the_source_would_ignore_is_refused(tmp_path, kind):
    source = SourceSpec(kind=kind, path=tmp_path / "missing")
    with pytest.raises(UsageError, match=f"--source {kind} does not read one"):
        prepare(Workspace(tmp_path / "ws"), source=source, config=SMALL)


def test_a_rewritten_split_drops_the_shards_of_an_interrupted_finalize(tmp_path):
    from pipeline.prepare.shards import write_split

    data = tmp_path / fmt.DATA_DIR
    data.mkdir()
    for stale in (".train-00003.partial", "train-00002-of-00003.parquet"):
        (data / stale).write_bytes(b"torn")
    (data / "test-00000-of-00001.parquet").write_bytes(b"other split")
    assert write_split(data, "train", []) == []
    assert sorted(p.name for p in data.iterdir()) == ["test-00000-of-00001.parquet"]
