"""Re-splitting a prepared dataset (no video decoded) and gathering its image cache."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.workspace import Workspace
from pipeline.embed import cache, readers
from pipeline.embed.stage import embed
from pipeline.prepare import format as fmt
from pipeline.prepare.resplit import resplit
from tests.factories.dataset import make_dataset
from tests.factories.prepare import SMALL, prepare_dir

SIGMAS = (0.05, 0.1)
runner = CliRunner()


def _rows(folder: Path) -> list[dict]:
    """Every row of a dataset but its split, ordered by segment and frame."""
    rows = [
        {k: v for k, v in row.items() if k != "split"}
        for split in fmt.SPLITS
        for shard in fmt.split_shards(folder, split)
        for row in pq.read_table(shard).to_pylist()
    ]
    return sorted(rows, key=lambda r: (r["segment_id"], r["frame_index"]))


def _route_splits(folder: Path) -> dict[str, str]:
    """route -> split, asserting each route lies in one split and rows keep segment order."""
    found: dict[str, str] = {}
    for split in fmt.SPLITS:
        if not fmt.split_shards(folder, split):
            continue
        table = fmt.read_split(folder, split, ["route_id", "segment_id", "frame_index"])
        columns = (table[c].to_pylist() for c in ("segment_id", "frame_index"))
        keys = list(zip(*columns, strict=True))
        assert keys == sorted(keys)
        for route in table["route_id"].to_pylist():
            assert found.setdefault(route, split) == split
    return found


def _alone(prepared, root: Path) -> tuple[Workspace, str]:
    """A workspace holding only the prepared dataset: no raw tree to decode video from."""
    result, _ = prepared
    ws = Workspace(root)
    shutil.copytree(result.path, ws.path(fmt.KIND, result.dataset_id))
    return ws, result.dataset_id


def test_resplit_copies_every_row_once_and_matches_prepare_with_that_seed(prepared, tmp_path: Path):
    ws, source = _alone(prepared, tmp_path / "ws")
    folder = ws.path(fmt.KIND, source)
    seed = next(s for s in range(1, 20) if _assignment_differs(folder, s))
    made = resplit(ws, dataset=source, split_seed=seed)
    target = ws.path(fmt.KIND, made.dataset_id)
    assert not made.cache_hit and made.source == source and made.dataset_id != source
    assert _rows(target) == _rows(folder)
    assert _route_splits(target) != _route_splits(folder)
    # The same assignment `pipeline prepare --split-seed` gives, from the raw tree.
    again = prepare_dir(
        Workspace(tmp_path / "raw-ws"), prepared[1], replace(SMALL, split_seed=seed)
    )
    assert _route_splits(target) == _route_splits(again.path)
    info = json.loads((target / fmt.INFO).read_text())
    assert info[fmt.RESPLIT] == {
        "source": source,
        "split_seed": seed,
        "split_by": "route",
        "split_fractions": list(SMALL.split_fractions),
    }
    assert info["parameters"]["split_seed"] == seed
    assert sum(v["frames"] for v in info["splits"].values()) == len(_rows(folder))
    card = (target / fmt.CARD).read_text()
    assert f"seed {seed}" in card and f"`{source}`" in card and "## Re-split" in card
    manifest = ws.manifest(fmt.KIND, made.dataset_id)
    assert manifest.inputs == {"dataset": source} and manifest.extra["split_seed"] == seed
    segments = pq.read_table(target / fmt.SEGMENTS).to_pylist()
    by_route = _route_splits(target)
    assert all(by_route[s["route_id"]] == s["split"] for s in segments)


def _assignment_differs(folder: Path, seed: int) -> bool:
    from pipeline.prepare.shards import assign_splits

    routes = _route_splits(folder)
    assignment = assign_splits(list(routes), SMALL.split_fractions, seed)
    return assignment != routes


def test_resplit_is_deterministic_and_cached(prepared, tmp_path: Path):
    ws, source = _alone(prepared, tmp_path / "a")
    first = resplit(ws, dataset=source, split_seed=3)
    second = resplit(ws, dataset=source, split_seed=3, name="three")
    assert second.cache_hit and second.dataset_id == first.dataset_id
    assert ws.resolve(fmt.KIND, "three") == first.dataset_id
    other, _ = _alone(prepared, tmp_path / "b")
    elsewhere = resplit(other, dataset=source, split_seed=3)
    assert elsewhere.dataset_id == first.dataset_id and not elsewhere.cache_hit
    a, b = ws.path(fmt.KIND, first.dataset_id), other.path(fmt.KIND, first.dataset_id)
    for split in fmt.SPLITS:
        assert [p.name for p in fmt.split_shards(a, split)] == [
            p.name for p in fmt.split_shards(b, split)
        ]
        if fmt.split_shards(a, split):
            assert fmt.read_split(a, split, None).equals(fmt.read_split(b, split, None))
    # A re-split of the re-split copies the same rows: the same artefact as from the source.
    nested = resplit(ws, dataset=first.dataset_id, split_seed=5)
    assert nested.dataset_id == resplit(ws, dataset=source, split_seed=5).dataset_id
    assert nested.source == source


def test_gathered_cache_of_a_resplit_equals_a_fresh_embed(tmp_path: Path, monkeypatch):
    ws = Workspace(tmp_path / "ws")
    frames = {"train": 4, "validation": 2, "test": 2}
    source = make_dataset(
        ws, frames_per_split=frames, corrupt_jpeg_rows=[("train", 1)], segments_per_split=2
    )
    source_cache = embed(
        ws, dataset=source, clip="tiny", concepts=[], noise=SIGMAS, workers=0, device="cpu"
    ).image_id
    made = resplit(ws, dataset=source, split_seed=1)
    copy = Workspace(tmp_path / "fresh")
    shutil.copytree(ws.path(fmt.KIND, made.dataset_id), copy.path(fmt.KIND, made.dataset_id))
    fresh = embed(copy, dataset=made.dataset_id, clip="tiny", concepts=[], noise=SIGMAS, workers=0)

    def no_model(*args, **kw):
        raise AssertionError("a gathered cache loads no model")

    monkeypatch.setattr("pipeline.embed.stage.load_clip", no_model)
    gathered = embed(ws, dataset=made.dataset_id, clip="tiny", concepts=[], noise=SIGMAS)
    assert gathered.image_id == fresh.image_id and gathered.computed == [fresh.image_id]
    extra = ws.manifest(cache.KIND, gathered.image_id).extra
    assert extra["dataset"] == made.dataset_id and extra["gathered_from"] == source_cache
    assert extra["splits"] == copy.manifest(cache.KIND, fresh.image_id).extra["splits"]
    for split in fmt.SPLITS:
        for sigma in (None, *SIGMAS):
            mine = readers.load_image_embeddings(ws, gathered.image_id, split, sigma).float()
            theirs = readers.load_image_embeddings(copy, fresh.image_id, split, sigma).float()
            assert mine.shape == theirs.shape and mine.shape[0] > 0
            assert np.allclose(mine.numpy(), theirs.numpy(), atol=1e-3), (split, sigma)
        index = pq.read_table(ws.path(cache.KIND, gathered.image_id) / cache.index_file(split))
        expected = pq.read_table(copy.path(cache.KIND, fresh.image_id) / cache.index_file(split))
        assert index.equals(expected)
    assert sum(v["invalid"] for v in extra["splits"].values()) == 1  # the corrupt JPEG
    assert embed(ws, dataset=made.dataset_id, clip="tiny", concepts=[], noise=SIGMAS).cache_hit


def test_gather_refuses_a_cache_that_lacks_the_frames(tmp_path: Path):
    from pipeline.core.errors import InputDataError
    from pipeline.embed.gather import gather_image_cache
    from tests.factories.toy import publish_image_cache

    ws = Workspace(tmp_path)
    one = make_dataset(ws, frames_per_split=2, seed=1)
    other = make_dataset(ws, frames_per_split=2, seed=2)
    image = publish_image_cache(ws, one)
    with pytest.raises(InputDataError, match=r"lacks 2 frames of dataset .*pipeline embed"):
        gather_image_cache(ws, image, other)


def test_prepare_resplit_command(prepared, tmp_path: Path):
    ws, source = _alone(prepared, tmp_path / "ws")
    args = ["-w", str(ws.root), "prepare-resplit", "--dataset", source, "--split-seed"]
    out = runner.invoke(app, [*args, "2", "--name", "two"])
    assert out.exit_code == 0, out.output
    assert f"prepared: dataset {ws.resolve(fmt.KIND, 'two')}" in out.output
    assert f"re-split of {source}, split seed 2" in out.output
    again = runner.invoke(app, [*args, "2"])
    assert again.exit_code == 0 and "cache hit: dataset" in again.output
    bad = runner.invoke(app, [*args, "-1"])
    assert bad.exit_code == 2 and "--split-seed -1" in bad.output
    assert "Traceback" not in bad.output and len(bad.output.strip().splitlines()) == 1
