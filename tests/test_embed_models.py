"""The CLIP factory: specs, seeded tiny model, checkpoints, local dirs, offline failures."""

from __future__ import annotations

import json

import pytest
import torch

from pipeline.clip import source as clip_source
from pipeline.clip.models import load_clip, save_clip_dir
from pipeline.clip.source import resolve_clip
from pipeline.core import devices
from pipeline.core.errors import InputDataError, OfflineError, UsageError
from pipeline.core.workspace import Workspace


@pytest.fixture(scope="module")
def tiny():
    return load_clip("tiny")


def _texts(clip) -> torch.Tensor:
    with torch.inference_mode():
        return clip.encode_texts(["a car ahead", "heavy rain"])


def test_tiny_is_seeded_untrained_and_resolves_without_building(tiny):
    source = resolve_clip("tiny")
    assert source.untrained and source.identity() == tiny.source.identity()
    again = load_clip(source)
    for key, value in tiny.model.state_dict().items():
        assert torch.equal(value, again.model.state_dict()[key]), key
    assert tiny.logit_scale == pytest.approx(1 / 0.07, rel=1e-4)
    assert tiny.model.visual.output_dim == source.model_cfg["embed_dim"]


@pytest.mark.parametrize("spec", ["tiny", "ViT-B-32"])
def test_resolved_preprocessing_matches_open_clip(spec):
    clip = load_clip(spec)
    built = clip.model.visual.preprocess_cfg
    for key in ("mean", "std", "interpolation", "resize_mode"):
        expected = list(built[key]) if isinstance(built[key], tuple) else built[key]
        assert clip.source.preprocess[key] == expected, key
    assert tuple(clip.source.preprocess["size"]) == tuple(built["size"])


def test_frame_preprocess_resizes_and_normalises(tiny):
    pixels = torch.rand(3, 120, 160)
    out = tiny.preprocess(pixels)
    assert out.shape == (3, 224, 224)
    grey = tiny.preprocess.normalise(torch.full((3, 224, 224), 0.5))
    expected = (0.5 - tiny.preprocess.mean[0]) / tiny.preprocess.std[0]
    assert grey[0, 0, 0].item() == pytest.approx(expected, rel=1e-5)
    as_bytes = torch.randint(0, 256, (3, 8, 8), dtype=torch.uint8)
    from_bytes = tiny.preprocess.normalise(as_bytes)
    assert torch.allclose(from_bytes, tiny.preprocess.normalise(as_bytes.float() / 255), atol=1e-5)


def test_checkpoint_loads_into_its_architecture(tiny, tmp_path):
    path = tmp_path / "tiny.pt"
    state = {k: v.clone() for k, v in tiny.model.state_dict().items()}
    state["text_projection"] = torch.randn_like(state["text_projection"])
    torch.save(state, path)
    loaded = load_clip("tiny", path)
    assert not loaded.untrained
    assert loaded.weights_hash != tiny.weights_hash
    assert not torch.allclose(_texts(loaded), _texts(tiny))


def test_non_clip_checkpoints_are_rejected(tiny, tmp_path):
    wrong_keys = tmp_path / "wrong.pt"
    torch.save({"weight": torch.zeros(3)}, wrong_keys)
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"not a state dict")
    tiny_weights = tmp_path / "tiny.pt"
    torch.save(tiny.model.state_dict(), tiny_weights)
    for spec, path in (("tiny", wrong_keys), ("tiny", junk), ("ViT-B-32", tiny_weights)):
        with pytest.raises(InputDataError, match="not a CLIP state dict"):
            load_clip(spec, path)


def test_unknown_models_and_tags_are_usage_errors():
    with pytest.raises(UsageError, match="unknown CLIP model 'no-such-net'"):
        resolve_clip("no-such-net")
    with pytest.raises(UsageError, match="no pretrained tag 'bogus'"):
        resolve_clip("ViT-B-32:bogus")
    with pytest.raises(UsageError, match="--clip-checkpoint goes with an architecture"):
        resolve_clip("ViT-B-32:openai", checkpoint=clip_source.CONFIG_DIR / "tiny.json")


def test_missing_pretrained_weights_offline_name_the_way_out(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(clip_source, "URL_CACHE", tmp_path / "clip-cache")
    monkeypatch.setattr(clip_source, "_cached_tag_file", lambda cfg: None)
    with pytest.raises(OfflineError) as caught:
        resolve_clip("ViT-B-32:openai")
    message = str(caught.value)
    assert "--clip tiny" in message and "hf download" in message and "\n" not in message


def test_local_dir_and_workspace_clip_artefacts_load_the_same_model(tiny, tmp_path):
    folder = save_clip_dir(tiny, tmp_path / "exported")
    local = load_clip(f"local-dir:{folder}")
    assert not local.untrained
    assert torch.allclose(_texts(local), _texts(tiny))
    ws = Workspace(tmp_path / "ws")
    with ws.publishing("clip", "abc123", inputs={}, parameters={}, schema_version=1) as (
        staging,
        _,
    ):
        save_clip_dir(tiny, staging)
    source = resolve_clip("clip:abc", ws=ws)
    recorded = ws.manifest("clip", "abc123").files[clip_source.WEIGHT_FILES[0]]["sha256"]
    assert source.name == "clip:abc123" and source.weights_hash == recorded
    assert torch.allclose(_texts(load_clip(source)), _texts(tiny))
    config = json.loads((folder / clip_source.OPEN_CLIP_CONFIG).read_text())
    assert config["model_cfg"]["embed_dim"] == tiny.source.model_cfg["embed_dim"]


@pytest.mark.parametrize(
    ("device", "needle"),
    [("tpu", "use auto, cpu, cuda or cuda:N"), ("cuda:abc", "use auto, cpu, cuda or cuda:N")],
)
def test_a_device_that_is_not_a_device_is_a_usage_error(device, needle):
    with pytest.raises(UsageError, match=needle):
        devices.resolve_device(device)


def test_every_stage_takes_the_same_device_forms(monkeypatch):
    from training.dcg.config import preset_config
    from training.drive.config import drive_config

    assert devices.resolve_device("cpu") == torch.device("cpu")
    preset_config(device="cuda:1")
    drive_config(device="cuda:1")
    with pytest.raises(UsageError, match="cuda:N"):
        preset_config(device="cuda:x")
    with pytest.raises(UsageError, match="cuda:N"):
        drive_config(device="cuda:x")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(UsageError, match="has 1 GPU"):
        devices.resolve_device("cuda:1")
    assert devices.resolve_device("cuda:0") == torch.device("cuda:0")
