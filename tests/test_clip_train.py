"""`pipeline clip train`: a clip:ID artefact other stages accept, cache hit, resume, captions."""

from __future__ import annotations

import csv
import itertools
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.clip import fit
from pipeline.clip import train as clip_train
from pipeline.clip.captions import FrameCaptions
from pipeline.clip.fit import warmup_cosine
from pipeline.clip.models import load_clip
from pipeline.clip.source import resolve_clip
from pipeline.clip.train import train_clip
from pipeline.clip.train_config import TrainConfig
from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.embed.readers import load_text_embeddings
from pipeline.embed.stage import embed
from pipeline.prepare import format as fmt
from tests.factories.dataset import make_dataset
from tests.factories.scenes import make_scene_dataset

runner = CliRunner()
FAST = TrainConfig(epochs=2, batch_size=8, frame_stride=1)
ONE_EPOCH = TrainConfig(epochs=1, batch_size=8, frame_stride=1)


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    return Workspace(tmp_path / "ws")


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    """One FAST training run shared by the tests that only read its artefact."""
    ws = Workspace(tmp_path_factory.mktemp("clip-train") / "ws")
    dataset_id = make_scene_dataset(ws)
    return (
        ws,
        dataset_id,
        train_clip(ws, dataset=dataset_id, config=FAST, device="cpu", name="mine"),
    )


def test_warmup_cosine_schedule():
    factor = warmup_cosine(4, 20)
    values = [factor(step) for step in range(20)]
    assert values[0] == pytest.approx(0.25) and values[3] == pytest.approx(1.0)
    assert values[4] == pytest.approx(1.0) and values[-1] < 0.05
    assert all(a >= b for a, b in itertools.pairwise(values[3:]))


def test_train_publishes_a_clip_that_other_stages_accept(trained):
    ws, dataset_id, result = trained
    assert not result.cache_hit and result.frames == {"train": 24, "validation": 24}
    assert [m["epoch"] for m in result.metrics] == [1, 2]
    for row in result.metrics:
        assert 0 <= row["val_image_to_text"] <= 1 and 0 <= row["val_text_to_image"] <= 1
        assert np.isfinite(row["train_loss"]) and np.isfinite(row["val_loss"])
    manifest = ws.manifest("clip", result.clip_id)
    extra = manifest.extra
    assert extra["clip_untrained"] is False and extra["architecture"] == "tiny"
    assert extra["init"]["spec"] == "tiny" and extra["init"]["untrained"] is True
    assert extra["weights_sha256"] == manifest.files["open_clip_model.safetensors"]["sha256"]
    metrics = pq.read_table(ws.path("clip", result.clip_id) / "metrics.parquet")
    assert metrics.num_rows == 2
    assert not list(ws.path("clip", result.clip_id).glob(".resume*"))

    source = resolve_clip(result.spec, ws=ws)
    assert not source.untrained and source.weights_hash == extra["weights_sha256"]
    assert resolve_clip("clip:mine", ws=ws).weights_hash == source.weights_hash
    trained_clip, untrained = load_clip(source, ws=ws), load_clip("tiny")
    changed = [
        not np.allclose(a.numpy(), b.numpy())
        for a, b in zip(
            trained_clip.model.state_dict().values(),
            untrained.model.state_dict().values(),
            strict=True,
        )
    ]
    assert any(changed)

    embedded = embed(ws, dataset=dataset_id, clip=result.spec, concepts=["quick"], noise=())
    assert embedded.clip == result.spec and embedded.clip_untrained is False
    text = load_text_embeddings(ws, embedded.text_ids[next(iter(embedded.text_ids))])
    assert text.shape[1] == 128
    image_manifest = ws.manifest("embeddings", embedded.image_id)
    assert image_manifest.extra["clip_untrained"] is False


def test_second_call_is_a_cache_hit(trained, monkeypatch: pytest.MonkeyPatch):
    ws, dataset_id, first = trained
    monkeypatch.setattr(clip_train, "fit", lambda *a, **k: pytest.fail("trained again"))
    again = train_clip(ws, dataset=dataset_id, config=FAST, device="cpu")
    assert again.cache_hit and again.clip_id == first.clip_id
    assert again.metrics == first.metrics


def test_interrupted_training_resumes_to_the_same_weights(
    trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    straight_ws, _, straight = trained
    resumed_ws = Workspace(tmp_path / "b")
    dataset_id = make_scene_dataset(resumed_ws)
    real_evaluate = fit.evaluate
    calls = []

    def stop_in_the_last_epoch(*args, **kwargs):
        calls.append(1)
        if len(calls) == FAST.epochs:
            raise KeyboardInterrupt
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(fit, "evaluate", stop_in_the_last_epoch)
    with pytest.raises(KeyboardInterrupt):
        train_clip(resumed_ws, dataset=dataset_id, config=FAST, device="cpu")
    assert not resumed_ws.exists("clip", straight.clip_id)
    state = resumed_ws.staging_path("clip", straight.clip_id) / ".resume" / "state.pt"
    assert state.is_file()

    monkeypatch.setattr(fit, "evaluate", real_evaluate)
    epochs_run = []
    real_for_epoch = FrameCaptions.for_epoch

    def record(self, epoch, *args, **kwargs):
        epochs_run.append(epoch)
        return real_for_epoch(self, epoch, *args, **kwargs)

    monkeypatch.setattr(FrameCaptions, "for_epoch", record)
    resumed = train_clip(resumed_ws, dataset=dataset_id, config=FAST, device="cpu")
    assert resumed.clip_id == straight.clip_id
    assert sorted({e for e in epochs_run if isinstance(e, int)}) == list(range(1, FAST.epochs))
    assert [m["epoch"] for m in resumed.metrics] == list(range(1, FAST.epochs + 1))
    weights = [
        ws.manifest("clip", straight.clip_id).extra["weights_sha256"]
        for ws in (straight_ws, resumed_ws)
    ]
    assert weights[0] == weights[1]


def _write_captions(path: Path, rows: list[tuple[str, int, str]]) -> Path:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["segment_id", "frame_index", "caption"])
        writer.writerows(rows)
    return path


def test_train_from_a_caption_file_on_a_dataset_without_scenes(ws: Workspace, tmp_path: Path):
    dataset_id = make_dataset(ws, frames_per_split=12, segments_per_split=2)
    keys = fmt.read_split(ws.path(fmt.KIND, dataset_id), "train", ["segment_id", "frame_index"])
    rows = [
        (s, f, f"a photo of road number {i}")
        for i, (s, f) in enumerate(
            zip(
                keys.column("segment_id").to_pylist(),
                keys.column("frame_index").to_pylist(),
                strict=True,
            )
        )
        if i < 10
    ]
    captions = _write_captions(tmp_path / "captions.csv", rows)
    with pytest.raises(InputDataError, match="pass --captions FILE"):
        train_clip(ws, dataset=dataset_id, config=FAST, device="cpu")
    result = train_clip(ws, dataset=dataset_id, captions=captions, config=ONE_EPOCH, device="cpu")
    assert result.frames["train"] == 10
    manifest = ws.manifest("clip", result.clip_id)
    assert manifest.extra["captions"]["source"] == "file"
    train = manifest.parameters["train"]  # a caption file has no scene views and no mirror
    assert train["views"] == ["all"] and train["mirror"] is False

    elsewhere = _write_captions(tmp_path / "other.csv", [("no|such/0", 0, "a photo of a road")])
    with pytest.raises(InputDataError, match="no frame of the train split has a caption"):
        train_clip(ws, dataset=dataset_id, captions=elsewhere, config=FAST, device="cpu")


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (TrainConfig(epochs=0), "--epochs"),
        (TrainConfig(batch_size=1), "--batch-size"),
        (TrainConfig(lr=-1.0), "--lr"),
        (TrainConfig(warmup=1.5), "--warmup"),
        (TrainConfig(frame_stride=0), "--frame-stride"),
        (TrainConfig(views=("nope",)), "--views nope: use one of all, time_of_day"),
        (TrainConfig(views=("curve", "weather@1.5")), "--views weather@1.5"),
        (TrainConfig(views=("curve", "weather@x")), "--views weather@x"),
        (TrainConfig(views=("curve@0.5",)), "at least one view must train from the start"),
        (TrainConfig(views=()), "at least one view"),
    ],
)
def test_bad_options(ws: Workspace, config: TrainConfig, message: str):
    with pytest.raises(UsageError, match=message):
        train_clip(ws, config=config)


def test_views_join_after_their_share_of_the_epochs():
    config = TrainConfig(epochs=4, views=("curve", "weather@0.5", "all@0.75"))
    assert [config.views_at(epoch) for epoch in range(4)] == [
        ["curve"],
        ["curve"],
        ["curve", "weather"],
        ["curve", "weather", "all"],
    ]


def test_views_of_attributes_with_one_value_are_left_out():
    scenes = [{"curve": c, "weather": "fog", "road_works": False} for c in ("left", "right")]
    captions = FrameCaptions([("r|s/0", 0), ("r|s/0", 1)], scenes=scenes)
    config = TrainConfig(views=("curve", "road_works", "weather@0.5"))
    assert config.for_frames(captions).views == ("curve",)
    late_only = TrainConfig(views=("road_works", "curve@0.5"))
    assert late_only.for_frames(captions).views == ("all", "curve@0.5")


def test_text_features_ignore_the_cut_padding():
    clip = load_clip(resolve_clip("tiny"), device="cpu")
    tokens = clip.tokenizer(["a photo of a highway at night", "a photo of a road"])
    assert int((tokens != 0).sum(1).max()) < tokens.shape[1] // 2
    full = clip.model.encode_text(tokens, normalize=True)
    assert torch.allclose(fit._text_features(clip, tokens), full, atol=1e-5)


def test_bad_dataset_and_init(ws: Workspace, tmp_path: Path):
    with pytest.raises(NotFoundError, match="no dataset 'nope'"):
        train_clip(ws, dataset="nope", config=FAST)
    dataset_id = make_scene_dataset(ws)
    weights = tmp_path / "weights.safetensors"
    weights.write_bytes(b"x")
    with pytest.raises(UsageError, match="give the folder"):
        train_clip(ws, dataset=dataset_id, init=str(weights), config=FAST)
    with pytest.raises(UsageError, match="unknown CLIP model"):
        train_clip(ws, dataset=dataset_id, init="NoSuchNet", config=FAST)


def test_cli_train_prints_the_clip_spec(ws: Workspace):
    dataset_id = make_scene_dataset(ws, frames_per_segment=4, segments_per_split=2)
    args = ["--workspace", str(ws.root), "clip", "train", "--dataset", dataset_id]
    fast = ["--epochs", "1", "--batch-size", "8", "--frame-stride", "1", "--device", "cpu"]
    result = runner.invoke(app, [*args, *fast])
    assert result.exit_code == 0, result.output
    clip_id = ws.manifests("clip")[-1].id
    assert f"trained: clip {clip_id}" in result.output
    assert f"--clip clip:{clip_id}" in result.output
    again = runner.invoke(app, [*args, *fast])
    assert again.exit_code == 0 and f"cache hit: clip {clip_id}" in again.output
    bad = runner.invoke(app, [*args, "--epochs", "0"])
    assert bad.exit_code == 2 and "--epochs must be >= 1" in bad.output
    assert "Traceback" not in bad.output
