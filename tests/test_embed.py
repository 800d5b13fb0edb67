"""`pipeline embed`: row alignment, noise, corrupt frames, cache hits, resume, text, bad input."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from concept_sets.layout import KIND as CONCEPTS_KIND
from concept_sets.layout import STATEMENTS_FILE
from concept_sets.registry import load_statements, resolve_set, statements_sha256
from pipeline.cli import app
from pipeline.clip.models import load_clip
from pipeline.core.errors import InputDataError, PipelineError
from pipeline.core.workspace import Workspace
from pipeline.embed import stage as embed_module
from pipeline.embed import work as embed_work
from pipeline.embed.cache import JPEG_UNDECODABLE, image_file
from pipeline.embed.frames import FrameDataset
from pipeline.embed.readers import (
    load_image_embeddings,
    load_index,
    load_text_embeddings,
    logit_scale,
    resolve_image_cache,
    text_cache_for,
)
from pipeline.embed.stage import embed, embed_images
from pipeline.prepare import format as fmt
from tests.factories.dataset import make_dataset

SIGMAS = (0.03, 0.3)
FRAMES = {"train": 9, "validation": 4, "test": 3}
CORRUPT = [("train", 4)]
runner = CliRunner()


def _args(ws: Workspace, *extra: str) -> list[str]:
    return ["--workspace", str(ws.root), "embed", "--clip", "tiny", "--workers", "0", *extra]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One workspace with a dataset (a corrupt frame included) embedded through the CLI."""
    ws = Workspace(tmp_path_factory.mktemp("embed"))
    dataset_id = make_dataset(ws, frames_per_split=FRAMES, corrupt_jpeg_rows=CORRUPT)
    result = runner.invoke(
        app, _args(ws, "--noise", ",".join(map(str, SIGMAS)), "--batch-size", "4", "--name", "e")
    )
    assert result.exit_code == 0, result.output
    return ws, dataset_id, resolve_image_cache(ws, "e")


def test_one_row_per_dataset_frame_in_dataset_order(built):
    ws, dataset_id, image_id = built
    for split, frames in FRAMES.items():
        keys = fmt.read_split(ws.path(fmt.KIND, dataset_id), split, ["segment_id", "frame_index"])
        index = load_index(ws, image_id, split)
        assert index.column("segment_id").to_pylist() == keys.column("segment_id").to_pylist()
        assert index.column("frame_index").to_pylist() == keys.column("frame_index").to_pylist()
        assert index.column("row").to_pylist() == list(range(frames))
        for sigma in (None, *SIGMAS):
            array = load_image_embeddings(ws, image_id, split, sigma)
            assert array.shape == (frames, 128) and array.dtype == torch.float16
        valid = torch.tensor(index.column("valid").to_pylist())
        norms = load_image_embeddings(ws, image_id, split)[valid].float().norm(dim=1)
        assert torch.allclose(norms, torch.ones_like(norms), atol=2e-3)


def test_loading_is_a_memory_map_not_a_copy(built):
    ws, _, image_id = built
    tensor = load_image_embeddings(ws, image_id, "train")
    path = str((ws.path("embeddings", image_id) / image_file("train")).resolve())
    mapped = []
    for line in Path("/proc/self/maps").read_text().splitlines():
        span, *rest = line.split()
        if rest and rest[-1] == path:
            mapped.append([int(x, 16) for x in span.split("-")])
    assert any(lo <= tensor.data_ptr() < hi for lo, hi in mapped)


def test_noisy_arrays_drift_from_clean_more_as_sigma_grows(built):
    ws, _, image_id = built
    clean = load_image_embeddings(ws, image_id, "validation").float()
    drift = [
        (1 - (clean * load_image_embeddings(ws, image_id, "validation", s).float()).sum(1)).mean()
        for s in SIGMAS
    ]
    assert 0 < drift[0] < drift[1]


def test_corrupt_jpeg_is_recorded_with_a_zero_vector(built):
    ws, _, image_id = built
    index = load_index(ws, image_id, "train").to_pylist()
    bad = [row for row in index if not row["valid"]]
    assert [(r["row"], r["reason"]) for r in bad] == [(4, JPEG_UNDECODABLE)]
    assert all(r["reason"] is None for r in index if r["valid"])
    array = load_image_embeddings(ws, image_id, "train", SIGMAS[0])
    assert torch.count_nonzero(array[4]) == 0 and torch.count_nonzero(array[3]) > 0
    assert ws.manifest("embeddings", image_id).extra["splits"]["train"]["invalid"] == 1


def test_repeat_is_a_fast_cache_hit_without_model_work(built, monkeypatch):
    ws, _, image_id = built

    def no_model(*args, **kwargs):
        raise AssertionError("a cache hit must not build a model")

    monkeypatch.setattr(embed_module, "load_clip", no_model)
    started = time.perf_counter()
    result = runner.invoke(app, _args(ws, "--noise", ",".join(map(str, SIGMAS))))
    assert time.perf_counter() - started < 1.0
    assert result.exit_code == 0, result.output
    assert "cache hit" in result.output and image_id in result.output


def test_text_embeddings_per_concept_set_with_logit_scale(built):
    ws, _, image_id = built
    extra = ws.manifest("embeddings", image_id).extra
    assert extra["clip_untrained"] is True and extra["logit_scale"] == pytest.approx(1 / 0.07)
    for ref in ("highway", "quick"):
        statements = load_statements(ws, ref)
        text_id = text_cache_for(ws, "e", ref)
        text = load_text_embeddings(ws, text_id)
        assert text.shape == (len(statements), 128)
        assert torch.allclose(text.float().norm(dim=1), torch.ones(len(statements)), atol=2e-3)
        stored = (ws.path("embeddings", text_id) / "statements.txt").read_text().splitlines()
        assert stored == statements
        assert logit_scale(ws, text_id) == logit_scale(ws, image_id)
    assert resolve_image_cache(ws) == image_id


def test_noise_and_results_do_not_depend_on_batch_size_or_workers(built, tmp_path):
    ws, dataset_id, image_id = built
    other = Workspace(tmp_path)
    assert make_dataset(other, frames_per_split=FRAMES, corrupt_jpeg_rows=CORRUPT) == dataset_id
    clip = load_clip("tiny")
    again = embed_images(other, dataset_id, clip, SIGMAS, batch_size=3, workers=1)
    assert again == image_id
    for sigma in SIGMAS:
        first = load_image_embeddings(ws, image_id, "train", sigma).float()
        second = load_image_embeddings(other, again, "train", sigma).float()
        assert torch.allclose(first, second, atol=1e-3)
    table = fmt.read_split(ws.path(fmt.KIND, dataset_id), "test", ["segment_id", "frame_index"])
    images = fmt.read_split(ws.path(fmt.KIND, dataset_id), "test", ["image"]).column("image")
    frames = FrameDataset(
        images.combine_chunks(),
        table.column("segment_id").to_pylist(),
        table.column("frame_index").to_pylist(),
        SIGMAS,
        clip.preprocess,
    )
    reordered = FrameDataset(
        images.combine_chunks()[::-1],
        table.column("segment_id").to_pylist()[::-1],
        table.column("frame_index").to_pylist()[::-1],
        SIGMAS,
        clip.preprocess,
    )
    assert torch.equal(frames[0]["noisy"], reordered[len(frames) - 1]["noisy"])
    assert not torch.equal(frames[0]["noisy"][0], frames[1]["noisy"][0])


def test_normalising_on_the_device_matches_normalising_in_the_workers(built, tmp_path, monkeypatch):
    """GPU models get raw uint8 frames and normalise on the device; CPU models in the workers."""
    ws, dataset_id, image_id = built
    other = Workspace(tmp_path)
    make_dataset(other, frames_per_split=FRAMES, corrupt_jpeg_rows=CORRUPT)
    rings, allocate = [], embed_work.allocate_ring  # each worker's Embedder allocates its rings

    def raw_ring(**kwargs):
        rings.append(allocate(**{**kwargs, "standardised": False}))
        return rings[-1]

    monkeypatch.setattr(embed_work, "allocate_ring", raw_ring)
    again = embed_images(other, dataset_id, load_clip("tiny"), SIGMAS, batch_size=4, workers=1)
    assert rings and all(r.clean.dtype == torch.uint8 for r in rings)
    for split in FRAMES:
        for sigma in (None, *SIGMAS):
            first = load_image_embeddings(ws, image_id, split, sigma).float()
            second = load_image_embeddings(other, again, split, sigma).float()
            assert torch.allclose(first, second, atol=1e-3)


def test_interrupted_run_resumes_from_finished_shards(built, tmp_path, monkeypatch):
    ws, dataset_id, image_id = built
    other = Workspace(tmp_path)
    make_dataset(other, frames_per_split=FRAMES, corrupt_jpeg_rows=CORRUPT)
    real = embed_module._embed_shard
    calls = []

    def interrupted(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(embed_module, "_embed_shard", interrupted)
    with pytest.raises(KeyboardInterrupt):
        embed(other, clip="tiny", concepts=[], noise=SIGMAS, workers=0)
    assert not other.exists("embeddings", image_id)

    def counted(*args, **kwargs):
        calls.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(embed_module, "_embed_shard", counted)
    result = embed(other, clip="tiny", concepts=[], noise=SIGMAS, workers=0)
    shards = [p for s in FRAMES for p in fmt.split_shards(other.path(fmt.KIND, dataset_id), s)]
    assert result.image_id == image_id and calls == shards
    for split in FRAMES:
        for sigma in (None, *SIGMAS):
            np.testing.assert_allclose(
                load_image_embeddings(ws, image_id, split, sigma).float(),
                load_image_embeddings(other, image_id, split, sigma).float(),
                atol=1e-3,
            )
    assert not any((other.path("embeddings", image_id)).rglob("*.progress*"))
    assert set(other.manifest("embeddings", image_id).files) == set(
        ws.manifest("embeddings", image_id).files
    )


def _publish_empty_set(ws: Workspace) -> str:
    params = {"statements_sha256": statements_sha256([])}
    with ws.publishing(CONCEPTS_KIND, "e0e0e0", inputs={}, parameters=params, schema_version=1) as (
        staging,
        _,
    ):
        (staging / STATEMENTS_FILE).write_text("")
    return resolve_set(ws, "e0e0e0")


@pytest.mark.parametrize(
    ("extra", "code", "needle"),
    [
        (["--dataset", "nosuchid"], 3, "no dataset 'nosuchid'"),
        (["--clip", "no-such-net"], 2, "unknown CLIP model"),
        (["--clip-checkpoint", "NONCLIP"], 4, "not a CLIP state dict"),
        (["--concepts", "EMPTY"], 2, "has 0 statements"),
        (["--clip", "ViT-B-32:openai"], 5, "--clip tiny"),
        (["--noise", "0.1,abc"], 2, "comma-separated sigmas"),
        (["--batch-size", "0"], 2, "--batch-size 0"),
    ],
)
def test_bad_input_is_a_one_line_error(tmp_path, monkeypatch, extra, code, needle):
    ws = Workspace(tmp_path / "ws")
    make_dataset(ws, frames_per_split=2)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("pipeline.clip.source._cached_tag_file", lambda cfg: None)
    checkpoint = tmp_path / "not-clip.pt"
    torch.save({"fc.weight": torch.zeros(2, 2)}, checkpoint)
    replace = {"NONCLIP": str(checkpoint)}
    if "EMPTY" in extra:
        replace["EMPTY"] = _publish_empty_set(ws)
    noise = [] if "--noise" in extra else ["--noise", "none"]
    args = _args(ws, *(replace.get(a, a) for a in extra), *noise)
    result = runner.invoke(app, args)
    assert result.exit_code == code, result.output
    assert not isinstance(result.exception, PipelineError)
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and needle in errors[0]
    assert "Traceback" not in result.output


@pytest.mark.parametrize(
    ("damage", "needle"),
    [("drop_image", "no image column"), ("truncate", "is damaged")],
)
def test_a_damaged_shard_is_one_short_error(tmp_path, damage, needle):
    ws = Workspace(tmp_path / "ws")
    dataset_id = make_dataset(ws, frames_per_split=2, shards_per_split=1)
    shard = fmt.split_shards(ws.path(fmt.KIND, dataset_id), "train")[0]
    if damage == "drop_image":
        table = pq.read_table(shard)
        pq.write_table(table.drop_columns(["image"]), shard)
    else:
        shard.write_bytes(shard.read_bytes()[:300])
    with pytest.raises(InputDataError, match=needle) as caught:
        embed_images(ws, dataset_id, load_clip("tiny"), (), batch_size=2, workers=0)
    assert "\n" not in str(caught.value)
