"""`--distributor ray` on the session's local Ray instance (tests/conftest.py: 2 CPUs, loopback).

The same artefacts as a local run, byte for byte; a worker killed mid-segment is retried; a
segment whose worker dies on every try is a recorded rejection; a missing package, an
unreachable address and a node that cannot see the workspace are one-line errors.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.cli.app import app, main
from pipeline.comma2k19.hub import download_chunks
from pipeline.comma2k19.segment import discover_dir
from pipeline.core import ray_engine
from pipeline.core.distribute import DistributorSpec, open_distributor
from pipeline.core.errors import ClusterError
from pipeline.core.workspace import Workspace
from pipeline.embed import work
from pipeline.embed.stage import embed
from pipeline.prepare import format as fmt
from pipeline.prepare import stage as prepare_module
from pipeline.prepare.segment import process_segment
from pipeline.prepare.stage import TASK_FAILED, run_segment
from pipeline.results import tables as res
from tests.factories.dataset import make_dataset
from tests.factories.evaluation import eval_toy
from tests.factories.hub import serve_hub, tiny_chunk_zip
from tests.factories.prepare import prepare_dir
from tests.factories.tiny_clip import tiny_clip_dcg
from training.evaluate import p3
from training.evaluate.stage import EvalGrid, evaluate

CRASH_MARKER = "_crashed"
runner = CliRunner()


def _shard_bytes(path: Path) -> dict[str, bytes]:
    return {
        p.relative_to(path).as_posix(): p.read_bytes()
        for s in fmt.SPLITS
        for p in fmt.split_shards(path, s)
    }


def crash_first_try(ref, config, parts_dir: Path, threads: int) -> dict:
    """run_segment, except that the first segment to start kills its worker mid-segment."""
    try:
        fd = os.open(parts_dir / CRASH_MARKER, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return run_segment(ref, config, parts_dir, threads)
    os.write(fd, ref.segment_id.encode())
    os.close(fd)
    process_segment(ref, config, threads)  # decode, then die before the part is written
    os._exit(1)


def crash_always(victim: str, ref, config, parts_dir: Path, threads: int) -> dict:
    """run_segment, except that the victim segment kills its worker on every try."""
    if ref.segment_id == victim:
        os._exit(1)
    return run_segment(ref, config, parts_dir, threads)


def not_mounted(token_file: str, token: str, node_id: str) -> str:
    """A probe as it runs on a node whose filesystem lacks the workspace."""
    raise FileNotFoundError(2, "No such file or directory", token_file)


@pytest.fixture(scope="module")
def local_pool_run(raw_tree, tmp_path_factory):
    ws = Workspace(tmp_path_factory.mktemp("local"))
    return prepare_dir(ws, raw_tree, workers=2)


def test_prepare_on_ray_matches_the_local_pool(ray_instance, raw_tree, local_pool_run, tmp_path):
    result = prepare_dir(Workspace(tmp_path), raw_tree, workers=2, distributor="ray")
    assert result.dataset_id == local_pool_run.dataset_id
    shards = _shard_bytes(result.path)
    assert shards and shards == _shard_bytes(local_pool_run.path)
    assert (result.path / fmt.SEGMENTS).read_bytes() == (
        local_pool_run.path / fmt.SEGMENTS
    ).read_bytes()


def test_hub_chunks_download_as_ray_tasks(ray_instance, tmp_path, monkeypatch):
    monkeypatch.delenv("HF_ENDPOINT", raising=False)
    zips = {n: tiny_chunk_zip(n, segments=1) for n in (1, 2)}
    files = {f"raw_data/Chunk_{n}.zip": data for n, data in zips.items()}
    ws = Workspace(tmp_path)
    with (
        serve_hub({"main": files}) as hub,
        open_distributor(DistributorSpec("ray"), ws.root) as engine,
    ):
        got = download_chunks(ws, chunks=[1, 2], endpoint=hub.endpoint, engine=engine)
        transfers = hub.file_gets()
    assert [z.read_bytes() for z in got.zips] == [zips[1], zips[2]]
    assert len(transfers) == 2 and all(z.is_relative_to(ws.root / "raw") for z in got.zips)


def _cache_bytes(ws: Workspace, image_id: str) -> dict[str, bytes]:
    folder = ws.path("embeddings", image_id)
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.suffix in (".npy", ".parquet")
    }


def test_row_ranges_are_whole_batches_and_a_small_split_is_shared():
    small = work.plan_chunks("train", [Path("a"), Path("b")], [300, 212], batch=16)
    assert len(small) >= work.ITEMS_PER_SPLIT  # 32 batches: several workers can share them
    assert all(c.start % 16 == 0 for c in small)  # each range starts on a batch boundary
    covered = [(c.index, row) for c in small for row in range(c.start, c.stop)]
    assert covered == [(0, r) for r in range(300)] + [(1, r) for r in range(212)]
    assert next(c.offset for c in small if c.index == 1) == 300
    big = work.plan_chunks("train", [Path("a")], [16 * 1000], batch=16)
    assert max(c.rows for c in big) == 16 * work.BATCHES_PER_ITEM


def test_embed_on_ray_gives_byte_identical_arrays(ray_instance, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(work, "BATCHES_PER_ITEM", 2)  # several row ranges per shard
    caplog.set_level(logging.INFO, logger="pipeline.core.ray_engine")
    caches = {}
    for engine in ("local", "ray"):
        ws = Workspace(tmp_path / engine)
        make_dataset(ws, frames_per_split={"train": 9, "test": 5}, corrupt_jpeg_rows=[("train", 6)])
        result = embed(
            ws, clip="tiny", concepts=[], noise=(0.05,), batch_size=2, distributor=engine
        )
        caches[engine] = (result.image_id, _cache_bytes(ws, result.image_id))
    assert caches["ray"][0] == caches["local"][0]
    files = caches["local"][1]
    assert "image/train-noise0.05.npy" in files and "index/train.parquet" in files
    assert caches["ray"][1] == files
    starts = [r for r in caplog.records if r.msg.startswith("ray: %d actor")]
    assert len(starts) == 1  # one pool of actors for both splits


def _figures(ws: Workspace) -> list[tuple]:
    rows = pq.read_table(res.table_path(ws, "metrics")).to_pylist()
    keys = ("run_id", "perturbation", "level", "draw", "head", "metric", "k", "value", "n")
    return sorted(tuple(r[k] for k in keys) for r in rows)


def test_p3_draws_and_p2_retrains_on_ray_match_a_local_evaluation(ray_instance, tmp_path):
    toy = eval_toy()
    grid = EvalGrid(p1=(), p2=(0.15,), p2_mode="retrain", p3=(0.02,), p3_draws=2, pgd=False)
    grid = replace(grid, ks=(5,), p3_scope="head")  # the toy's CLIP is a stand-in
    figures = {}
    for engine in ("local", "ray"):
        shutil.copytree(toy.ws.root, tmp_path / engine)
        ws = Workspace(tmp_path / engine)
        evaluate(ws, runs=[toy.dcg, toy.drive], grid=grid, distributor=engine)
        figures[engine] = _figures(ws)
    assert {row[0] for row in figures["local"]} == {toy.dcg, toy.drive}
    assert {row[1] for row in figures["local"]} == {"clean", "p2_retrain", "p3"}
    assert {row[3] for row in figures["local"] if row[1] == "p3"} == {0, 1}
    retrained = {row[4:6] for row in figures["local"] if row[:2] == (toy.drive, "p2_retrain")}
    assert ("concepts", "teacher_overlap") in retrained  # the DRIVE retrain's fresh DCG teacher
    assert figures["ray"] == figures["local"]


def test_p3_draws_through_a_noisy_clip_on_ray_match_a_local_evaluation(ray_instance, tmp_path):
    ws, run = tiny_clip_dcg(tmp_path / "built", frames={"train": 8, "validation": 4, "test": 4})
    grid = EvalGrid(p1=(), p2=(), p3=(0.03,), p3_draws=2, pgd=False, ks=(3,))
    figures = {}
    for engine in ("local", "ray"):
        shutil.copytree(ws.root, tmp_path / engine)
        copy = Workspace(tmp_path / engine)
        evaluate(copy, runs=[run], grid=grid, distributor=engine)
        figures[engine] = _figures(copy)
        assert len(copy.manifests(p3.KIND)) == 4  # the workers re-encoded frames and statements
    moved = [r[7] for r in figures["local"] if r[1] == "p3" and r[5] == res.OVERLAP]
    assert len(moved) == 2 and max(moved) < 1.0  # CLIP's noise moved the concepts
    assert figures["ray"] == figures["local"]


def test_a_worker_killed_mid_segment_is_retried(
    ray_instance, raw_tree, local_pool_run, tmp_path, monkeypatch
):
    monkeypatch.setattr(prepare_module, "run_segment", crash_first_try)
    ws = Workspace(tmp_path)
    result = prepare_dir(ws, raw_tree, distributor="ray")
    crashed = list((ws.root).rglob(CRASH_MARKER))
    assert result.dataset_id == local_pool_run.dataset_id
    assert _shard_bytes(result.path) == _shard_bytes(local_pool_run.path)
    assert TASK_FAILED not in result.rejected
    assert not crashed  # the staging folder (and the marker in it) is gone: the run finished


def test_a_segment_lost_on_every_try_is_a_recorded_rejection(
    ray_instance, raw_tree, tmp_path, monkeypatch
):
    victim = discover_dir(raw_tree)[0].segment_id
    monkeypatch.setattr(prepare_module, "run_segment", functools.partial(crash_always, victim))
    result = prepare_dir(Workspace(tmp_path), raw_tree, distributor="ray")
    assert result.rejected.get(TASK_FAILED) == 1
    rows = pq.read_table(result.path / fmt.REJECTS).to_pylist()
    assert [(r["segment_id"], r["reason"]) for r in rows] == [(victim, TASK_FAILED)]
    assert "Worker" in rows[0]["detail"] or "died" in rows[0]["detail"]


def _niceness() -> int:
    return os.getpriority(os.PRIO_PROCESS, 0)


def test_local_instance_workers_keep_the_drivers_priority(ray_instance, tmp_path):
    got = []  # Ray would nice them to 15: on a shared machine every other process outruns them
    with open_distributor(DistributorSpec("ray"), tmp_path) as engine:
        engine.map(_niceness, [(), ()], on_result=got.append)
    assert got == [_niceness()] * 2


def test_a_node_that_cannot_see_the_workspace_is_an_error(ray_instance, tmp_path, monkeypatch):
    monkeypatch.setattr(ray_engine, "_probe", not_mounted)
    with pytest.raises(ClusterError, match="cannot read and write the workspace"):
        ray_engine.check_workspace(ray_instance, tmp_path)
    assert not list(tmp_path.iterdir())  # no probe files left behind


def test_ray_missing_is_a_one_line_error_naming_the_extra(raw_tree, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the package were not installed
    args = ["--workspace", str(tmp_path), "prepare", "--source", "dir", "--path", str(raw_tree)]
    result = runner.invoke(app, [*args, "--distributor", "ray"])
    assert result.exit_code == 7, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "pip install -e '.[ray]'" in lines[0]


def test_bad_distributor_options_are_usage_errors(raw_tree, tmp_path, capsys):
    args = ["--workspace", str(tmp_path), "prepare", "--source", "dir", "--path", str(raw_tree)]
    with pytest.raises(SystemExit) as done:  # a typed choice: click names the bad value
        main([*args, "--distributor", "spark"])
    err = capsys.readouterr().err
    assert done.value.code == 2 and "'spark' is not one of 'local', 'ray'" in err
    assert "--distributor" in err and len(err.strip().splitlines()) == 1
    result = runner.invoke(app, [*args, "--ray-address", "127.0.0.1:1"])
    assert result.exit_code == 2 and "--ray-address needs --distributor ray" in result.output


@pytest.mark.parametrize("address", ["head:port", "head:\uff16\uff13\uff17\uff19", "head:"])
def test_an_address_without_an_ascii_port_is_a_usage_error(
    ray_instance, raw_tree, tmp_path, monkeypatch, address
):
    """Checked with the options, also while this process already holds a Ray instance."""
    args = ["--workspace", str(tmp_path), "prepare", "--source", "dir", "--path", str(raw_tree)]
    result = runner.invoke(app, [*args, "--distributor", "ray", "--ray-address", address])
    assert result.exit_code == 2, result.output
    assert "give HOST:PORT, ray://HOST:PORT or auto" in result.output
    monkeypatch.setenv("RAY_ADDRESS", address)
    result = runner.invoke(app, [*args, "--distributor", "ray"])
    assert result.exit_code == 2 and "give HOST:PORT" in result.output, result.output


def test_an_unreachable_address_fails_fast_in_one_line(raw_tree, tmp_path):
    with socket.socket() as probe:  # a loopback port nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-c", "from pipeline.cli import main; main()"]
    command += ["--workspace", str(tmp_path), "prepare"]
    command += ["--source", "dir", "--path", str(raw_tree), "--distributor", "ray"]
    env = {**os.environ, "RAY_ADDRESS": f"127.0.0.1:{port}"}
    started = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == ClusterError.exit_code, done.stderr
    assert time.monotonic() - started < 60
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"127.0.0.1:{port}" in errors[0], done.stderr
