"""`pipeline prepare` end to end on real HEVC segments from the synthetic generator."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import discover_dir, open_segment
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare import stage as prepare_module
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import merge_parts, prepare
from pipeline.synthetic.segment import save_array
from tests import factories

SMALL = PrepareConfig(
    segment_steps=16, min_steps=4, max_no_lead_share=1.0, split_fractions=(0.5, 0.25, 0.25)
)
runner = CliRunner()


def _prepare_dir(ws: Workspace, tree: Path, config: PrepareConfig = SMALL, **kw):
    return prepare(ws, source=SourceSpec(kind="dir", path=tree), config=config, **kw)


def _rows(result) -> list[dict]:
    tables = [pq.read_table(p) for s in fmt.SPLITS for p in fmt.split_shards(result.path, s)]
    rows = [r for t in tables for r in t.to_pylist()]
    return sorted(rows, key=lambda r: (r["segment_id"], r["frame_index"]))


@pytest.fixture(scope="module")
def prepared(raw_tree, tmp_path_factory):
    ws = Workspace(tmp_path_factory.mktemp("ws"))
    return _prepare_dir(ws, raw_tree), raw_tree


def test_rows_follow_the_signals_on_the_boot_clock(prepared):
    result, tree = prepared
    refs = {r.segment_id: r for r in discover_dir(tree)}
    rows = _rows(result)
    assert rows and {r["segment_id"] for r in rows} <= set(refs)
    for sid in {r["segment_id"] for r in rows}:
        with open_segment(refs[sid]) as files:
            frame_times = files.load_array(layout.FRAME_TIMES)
            steer_t = files.load_array(layout.STEERING_T)
            steer = files.load_array(layout.STEERING_VALUE)
            speed_t = files.load_array(layout.SPEED_T)
            speed = files.load_array(layout.SPEED_VALUE)[:, 0]
            truth = files.load_scene()["per_frame"]["lead_distance_m"]
        seg = [r for r in rows if r["segment_id"] == sid]
        assert [r["frame_index"] for r in seg] == list(range(len(seg)))
        for r in seg:
            grid_t = frame_times[0] + r["frame_index"] / SMALL.fps
            assert r["t_boot"] == frame_times[r["source_frame_index"]]
            assert abs(r["t_boot"] - grid_t) <= 0.5 / layout.VIDEO_FPS + 0.01
            assert r["steering_angle_deg"] == pytest.approx(
                np.interp(r["t_boot"], steer_t, steer), abs=1e-3
            )
            assert r["speed_mps"] == pytest.approx(np.interp(r["t_boot"], speed_t, speed), abs=1e-3)
            expected = truth[r["source_frame_index"]]
            if expected is None:
                assert r["lead_distance_m"] is None
            elif r["lead_distance_m"] is not None:
                assert r["lead_distance_m"] == pytest.approx(expected, abs=1.0)
            assert r["scene"]["weather"] in layout.SCENE_VALUES["weather"]
            assert r["image"][:2] == b"\xff\xd8"  # JPEG


def test_images_are_224_jpegs(prepared):
    import cv2

    row = _rows(prepared[0])[0]
    image = cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (224, 224, 3)


def test_output_layout_meta_and_card(prepared):
    result, _ = prepared
    info = json.loads((result.path / fmt.INFO).read_text())
    assert info["id"] == result.dataset_id and info["fps"] == 4.0
    assert info["frames"] == sum(result.frames.values()) > 0
    stats = json.loads((result.path / fmt.STATS).read_text())
    assert (
        stats["speed_mps"]["all"]["count"] > 0 and "0.5" in stats["speed_mps"]["all"]["quantiles"]
    )
    segments = pq.read_table(result.path / fmt.SEGMENTS).to_pylist()
    assert sum(s["steps"] for s in segments) == info["frames"]
    card = (result.path / fmt.CARD).read_text()
    header = yaml.safe_load(card.split("---")[1])
    assert header["license"] == "mit"
    listed = {f["split"] for f in header["configs"][0]["data_files"]}
    assert listed == {s for s, n in result.frames.items() if n}
    assert {f["name"] for f in header["dataset_info"]["features"]} == set(fmt.FRAME_SCHEMA.names)
    for split, n in result.frames.items():
        shards = fmt.split_shards(result.path, split)
        assert all(s.name.startswith(f"{split}-00000-of-") for s in shards[:1])
        assert sum(pq.ParquetFile(s).metadata.num_rows for s in shards) == n


def test_datasets_and_duckdb_read_the_output(prepared):
    import datasets

    result, _ = prepared
    loaded = datasets.load_dataset("parquet", data_dir=str(result.path))
    for split, n in result.frames.items():
        if n:
            assert loaded[split].num_rows == n
    query = f"select split, count(*) from read_parquet('{result.path}/data/*.parquet') group by 1"
    counts = dict(duckdb.sql(query).fetchall())
    assert counts == {s: n for s, n in result.frames.items() if n}


def test_no_route_in_two_splits(prepared):
    rows = _rows(prepared[0])
    by_route: dict[str, set] = {}
    for r in rows:
        by_route.setdefault(r["route_id"], set()).add(r["split"])
    assert all(len(s) == 1 for s in by_route.values())


def test_second_run_is_a_cache_hit_with_the_same_id(prepared, tmp_path):
    result, tree = prepared
    ws = Workspace(result.path.parents[1])
    again = _prepare_dir(ws, tree)
    assert again.cache_hit and again.dataset_id == result.dataset_id


def test_workers_and_partitions_give_the_same_dataset(prepared, tmp_path):
    result, tree = prepared
    ws = Workspace(tmp_path / "ws")
    pooled = _prepare_dir(ws, tree, workers=2)
    assert pooled.dataset_id == result.dataset_id and _rows(pooled) == _rows(result)
    ws2 = Workspace(tmp_path / "ws2")
    parts = [_prepare_dir(ws2, tree, num_shards=2, shard_index=i) for i in (0, 1)]
    assert all(p.kind == "part" for p in parts)
    merged = merge_parts(ws2, parts=[p.dataset_id for p in parts])
    assert merged.dataset_id == result.dataset_id and _rows(merged) == _rows(result)


def test_merge_refuses_incomplete_parts(prepared, tmp_path):
    ws = Workspace(tmp_path / "ws")
    part = _prepare_dir(ws, prepared[1], num_shards=2, shard_index=0)
    with pytest.raises(Exception, match="shard indices"):
        merge_parts(ws, parts=[part.dataset_id])


def test_interrupted_run_resumes_without_redoing_segments(raw_tree, tmp_path, monkeypatch):
    ws = Workspace(tmp_path / "ws")
    real = prepare_module.run_segment
    calls: list[str] = []

    def flaky(ref, *args):
        calls.append(ref.segment_id)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(ref, *args)

    monkeypatch.setattr(prepare_module, "run_segment", flaky)
    with pytest.raises(KeyboardInterrupt):
        _prepare_dir(ws, raw_tree)
    assert not list(ws.kind_dir("dataset").glob("*/manifest.json"))
    first = list(calls[:2])
    calls.clear()
    result = _prepare_dir(ws, raw_tree)
    assert set(calls).isdisjoint(first) and len(calls) == len(discover_dir(raw_tree)) - 2
    assert result.frames


def test_zip_source_matches_dir_and_rejects_unsafe_members(prepared, tmp_path):
    result, tree = prepared
    hostile = {"../evil.txt": b"x", "/etc/evil": b"x"}
    archive = factories.zip_tree(tree, tmp_path / "Chunk_1.zip", extra_members=hostile)
    ws = Workspace(tmp_path / "ws")
    zipped = prepare(ws, source=SourceSpec(kind="zip", path=archive), config=SMALL)
    strip = [{k: v for k, v in r.items() if k != "split"} for r in _rows(zipped)]
    assert strip == [{k: v for k, v in r.items() if k != "split"} for r in _rows(result)]
    rejects = pq.read_table(zipped.path / fmt.REJECTS).to_pylist()
    unsafe = {r["segment_id"] for r in rejects if r["reason"] == "unsafe_member_name"}
    assert unsafe == {"../evil.txt", "/etc/evil"}
    assert not (tmp_path / "evil.txt").exists()


def test_truncated_zip_and_non_comma_folder_are_one_line_errors(prepared, tmp_path):
    tree = prepared[1]
    archive = factories.zip_tree(tree, tmp_path / "Chunk_1.zip")
    factories.truncate_file(archive, 0.5)
    ws = tmp_path / "ws"
    out = runner.invoke(app, ["-w", str(ws), "prepare", "--source", "zip", "--path", str(archive)])
    assert out.exit_code == InputDataError.exit_code
    assert "truncated or not a zip" in out.output and str(archive) in out.output
    assert "Traceback" not in out.output
    (tmp_path / "junk" / "a").mkdir(parents=True)
    (tmp_path / "junk" / "a" / "notes.txt").write_text("hi")
    out = runner.invoke(
        app, ["-w", str(ws), "prepare", "--source", "dir", "--path", str(tmp_path / "junk")]
    )
    assert out.exit_code == InputDataError.exit_code and "not a Comma2k19 tree" in out.output


def prepare_with_options(workspace: Path, *args: str):
    """`pipeline prepare --source dir --path . ARGS` through the CLI, for option checks."""
    return runner.invoke(
        app, ["-w", str(workspace), "prepare", "--source", "dir", "--path", ".", *args]
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--fps", "0"], "--fps"),
        (["--resize", "stretch"], "--resize"),
        (["--split", "0.5,0.6,0.1"], "--split"),
        (["--workers", "0"], "--workers"),
        (["--num-shards", "2", "--shard-index", "2"], "--shard-index"),
        (["--min-steps", "500"], "--min-steps"),
        (["--source", "ftp"], "--source"),
    ],
)
def test_bad_options_are_one_line_usage_errors(tmp_path, args, message):
    out = prepare_with_options(tmp_path, *args)
    assert out.exit_code == 2, out.output
    assert message in out.output and "Traceback" not in out.output


def test_path_sources_need_a_path(tmp_path):
    out = runner.invoke(app, ["-w", str(tmp_path), "prepare", "--source", "zip"])
    assert out.exit_code == 2 and "needs a path" in out.output


def test_cli_prepares_synthetic_and_names_it(tmp_path):
    args = [
        "-w",
        str(tmp_path),
        "prepare",
        "--source",
        "synthetic",
        "--segments",
        "2",
        "--seconds",
        "2",
        "--segment-steps",
        "8",
        "--min-steps",
        "4",
        "--max-no-lead-share",
        "1",
        "--name",
        "tiny",
    ]
    out = runner.invoke(app, args)
    assert out.exit_code == 0, out.output
    ws = Workspace(tmp_path)
    dataset_id = ws.resolve("dataset", "tiny")
    assert f"prepared: dataset {dataset_id}" in out.output
    again = runner.invoke(app, args)
    assert f"cache hit: dataset {dataset_id}" in again.output


def test_hub_source_end_to_end_records_the_revision(prepared, tmp_path, monkeypatch):
    from tests.hub_server import closed_endpoint, serve_hub

    result, tree = prepared
    data = factories.zip_tree(tree, tmp_path / "Chunk_1.zip").read_bytes()
    with serve_hub({"main": {"raw_data/Chunk_1.zip": data}}) as hub:
        monkeypatch.setenv("HF_ENDPOINT", hub.endpoint)
        ws = Workspace(tmp_path / "ws")
        hubbed = prepare(ws, source=SourceSpec(kind="hub", chunks=(1,)), config=SMALL)
        sha = hub.sha("main")
    info = json.loads((hubbed.path / fmt.INFO).read_text())
    assert info["source"]["revision"] == sha
    assert info["source"]["files"] == {"1": "raw_data/Chunk_1.zip"}
    assert len(_rows(hubbed)) == len(_rows(result))
    monkeypatch.setenv("HF_ENDPOINT", closed_endpoint())
    out = runner.invoke(app, ["-w", str(tmp_path / "ws2"), "prepare", "--chunks", "1"])
    assert out.exit_code == 5 and "--source synthetic" in out.output
    assert "Traceback" not in out.output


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
        "empty_array": lambda d: factories.make_empty(d, "radar"),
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
    result = _prepare_dir(Workspace(tmp_path / "ws"), root)
    rejects = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    got = {r["segment_id"]: r["reason"] for r in rejects}
    assert all(r["detail"] for r in rejects)
    kept = {r["segment_id"] for r in _rows(result)}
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
    result = _prepare_dir(Workspace(tmp_path / "ws"), root, config=strict)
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
    result = _prepare_dir(Workspace(tmp_path / "ws"), root, workers=2)
    rejects = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    assert [(r["segment_id"], r["reason"]) for r in rejects] == [
        (f"{first.parent.name}/0", "duplicate_segment")
    ]
    assert {r["segment_id"] for r in _rows(result)} == {f"{first.parent.name}/0"}


def test_unexpected_failures_are_retried_not_published(raw_tree, tmp_path, monkeypatch):
    import pipeline.prepare.segment as worker

    ws = Workspace(tmp_path / "ws")
    real = worker.process_segment
    victim = discover_dir(raw_tree)[1].segment_id

    def flaky(ref, *args):
        if ref.segment_id == victim:
            raise MemoryError("out of memory")
        return real(ref, *args)

    monkeypatch.setattr(prepare_module, "process_segment", flaky)
    with pytest.raises(InputDataError, match=r"failed unexpectedly.*rerun to retry"):
        _prepare_dir(ws, raw_tree)
    assert not ws.manifests("dataset")
    monkeypatch.setattr(prepare_module, "process_segment", real)
    result = _prepare_dir(ws, raw_tree)
    assert victim in {r["segment_id"] for r in _rows(result)}


def test_merge_refuses_parts_of_different_partitions(prepared, tmp_path):
    ws = Workspace(tmp_path / "ws")
    two = _prepare_dir(ws, prepared[1], num_shards=2, shard_index=0)
    three = _prepare_dir(ws, prepared[1], num_shards=3, shard_index=1)
    with pytest.raises(UsageError, match="different --num-shards"):
        merge_parts(ws, parts=[two.dataset_id, three.dataset_id])


def test_upper_case_zip_names_are_read_as_zips(prepared, tmp_path):
    result, tree = prepared
    archive = factories.zip_tree(tree, tmp_path / "CHUNK_1.ZIP")
    zipped = prepare(
        Workspace(tmp_path / "ws"), source=SourceSpec(kind="zip", path=archive), config=SMALL
    )
    assert len(_rows(zipped)) == len(_rows(result))


def test_a_kept_segment_whose_rows_are_gone_is_redone(tmp_path):
    parts = tmp_path / "parts"
    parts.mkdir()
    (parts / "k1.json").write_text(json.dumps({"reason": ""}))
    (parts / "k2.json").write_text(json.dumps({"reason": "no_lead"}))
    (parts / "k3.json").write_text(json.dumps({"reason": ""}))
    (parts / "k3.parquet").write_bytes(b"rows")
    finished = {k: prepare_module._finished(parts, k) for k in ("k1", "k2", "k3", "k4")}
    assert finished == {"k1": False, "k2": True, "k3": True, "k4": False}
