"""`pipeline prepare` end to end on real HEVC segments from the synthetic generator."""

from __future__ import annotations

import json

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from pipeline.cli import app
from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import discover_dir, open_segment
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare import stage as prepare_module
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import merge_parts, prepare
from tests.factories import raw as factories
from tests.factories.prepare import SMALL, dataset_rows, prepare_dir, prepare_with_options, runner


def test_the_shared_prepared_dataset_has_rows_in_every_split(prepared):
    result, _ = prepared
    assert all(result.frames[split] > 0 for split in fmt.SPLITS), result.frames


def test_rows_follow_the_signals_on_the_boot_clock(prepared):
    result, tree = prepared
    refs = {r.segment_id: r for r in discover_dir(tree)}
    rows = dataset_rows(result)
    assert rows and {r["segment_id"] for r in rows} <= set(refs)
    for sid in {r["segment_id"] for r in rows}:
        with open_segment(refs[sid]) as files:
            frame_times = files.load_array(layout.FRAME_TIMES)
            steer_t = files.load_array(layout.STEERING_T)
            steer = files.load_array(layout.STEERING_VALUE)
            speed_t = files.load_array(layout.SPEED_T)
            speed = files.load_array(layout.SPEED_VALUE)[:, 0]
            truth = files.load_scene()["per_frame"]["lead_distance_m"]
            radar_start = files.load_array(layout.RADAR_T)[0]
        seg = [r for r in rows if r["segment_id"] == sid]
        assert [r["frame_index"] for r in seg] == list(range(len(seg)))
        log_start = max(steer_t[0], speed_t[0], radar_start)
        first = int(np.searchsorted(frame_times, log_start))  # --grid-start covered
        assert seg[0]["source_frame_index"] == first
        for r in seg:
            grid_t = frame_times[first] + r["frame_index"] / SMALL.fps
            assert r["steering_angle_deg"] is not None and r["speed_mps"] is not None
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

    row = dataset_rows(prepared[0])[0]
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
    rows = dataset_rows(prepared[0])
    by_route: dict[str, set] = {}
    for r in rows:
        by_route.setdefault(r["route_id"], set()).add(r["split"])
    assert all(len(s) == 1 for s in by_route.values())


def test_second_run_is_a_cache_hit_with_the_same_id(prepared, tmp_path):
    result, tree = prepared
    ws = Workspace(result.path.parents[1])
    again = prepare_dir(ws, tree)
    assert again.cache_hit and again.dataset_id == result.dataset_id


def test_workers_and_partitions_give_the_same_dataset(prepared, tmp_path):
    result, tree = prepared
    ws = Workspace(tmp_path / "ws")
    pooled = prepare_dir(ws, tree, workers=2)
    assert pooled.dataset_id == result.dataset_id and dataset_rows(pooled) == dataset_rows(result)
    ws2 = Workspace(tmp_path / "ws2")
    parts = [prepare_dir(ws2, tree, num_shards=2, shard_index=i) for i in (0, 1)]
    assert all(p.kind == "part" for p in parts)
    merged = merge_parts(ws2, parts=[p.dataset_id for p in parts])
    assert merged.dataset_id == result.dataset_id and dataset_rows(merged) == dataset_rows(result)


def test_merge_refuses_incomplete_parts(prepared, tmp_path):
    ws = Workspace(tmp_path / "ws")
    part = prepare_dir(ws, prepared[1], num_shards=2, shard_index=0)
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
        prepare_dir(ws, raw_tree)
    assert not list(ws.kind_dir("dataset").glob("*/manifest.json"))
    first = list(calls[:2])
    calls.clear()
    result = prepare_dir(ws, raw_tree)
    assert set(calls).isdisjoint(first) and len(calls) == len(discover_dir(raw_tree)) - 2
    assert result.frames


def test_zip_source_matches_dir_and_rejects_unsafe_members(prepared, tmp_path):
    result, tree = prepared
    hostile = {"../evil.txt": b"x", "/etc/evil": b"x"}
    archive = factories.zip_tree(tree, tmp_path / "Chunk_1.zip", extra_members=hostile)
    ws = Workspace(tmp_path / "ws")
    zipped = prepare(ws, source=SourceSpec(kind="zip", path=archive), config=SMALL)
    strip = [{k: v for k, v in r.items() if k != "split"} for r in dataset_rows(zipped)]
    assert strip == [{k: v for k, v in r.items() if k != "split"} for r in dataset_rows(result)]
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
        (["--grid-start", "last-frame"], "--grid-start must be covered or first-frame"),
        (["--lead-max-distance-m", "0"], "--lead-max-distance-m"),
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
    from tests.factories.hub import closed_endpoint, serve_hub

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
    assert len(dataset_rows(hubbed)) == len(dataset_rows(result))
    monkeypatch.setenv("HF_ENDPOINT", closed_endpoint())
    out = runner.invoke(app, ["-w", str(tmp_path / "ws2"), "prepare", "--chunks", "1"])
    assert out.exit_code == 5 and "--source synthetic" in out.output
    assert "Traceback" not in out.output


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
        prepare_dir(ws, raw_tree)
    assert not ws.manifests("dataset")
    monkeypatch.setattr(prepare_module, "process_segment", real)
    result = prepare_dir(ws, raw_tree)
    assert victim in {r["segment_id"] for r in dataset_rows(result)}


def test_merge_refuses_parts_of_different_partitions(prepared, tmp_path):
    ws = Workspace(tmp_path / "ws")
    two = prepare_dir(ws, prepared[1], num_shards=2, shard_index=0)
    three = prepare_dir(ws, prepared[1], num_shards=3, shard_index=1)
    with pytest.raises(UsageError, match="different --num-shards"):
        merge_parts(ws, parts=[two.dataset_id, three.dataset_id])


def test_upper_case_zip_names_are_read_as_zips(prepared, tmp_path):
    result, tree = prepared
    archive = factories.zip_tree(tree, tmp_path / "CHUNK_1.ZIP")
    zipped = prepare(
        Workspace(tmp_path / "ws"), source=SourceSpec(kind="zip", path=archive), config=SMALL
    )
    assert len(dataset_rows(zipped)) == len(dataset_rows(result))


def test_a_kept_segment_whose_rows_are_gone_is_redone(tmp_path):
    parts = tmp_path / "parts"
    parts.mkdir()
    (parts / "k1.json").write_text(json.dumps({"reason": ""}))
    (parts / "k2.json").write_text(json.dumps({"reason": "no_lead"}))
    (parts / "k3.json").write_text(json.dumps({"reason": ""}))
    (parts / "k3.parquet").write_bytes(b"rows")
    finished = {k: prepare_module._finished(parts, k) for k in ("k1", "k2", "k3", "k4")}
    assert finished == {"k1": False, "k2": True, "k3": True, "k4": False}
