"""open_clip's name forms: hf-hub:ORG/REPO from a local HF cache, ViT-B/32, `pipeline clip list`."""

from __future__ import annotations

import huggingface_hub.constants
import huggingface_hub.utils._cache_manager as cache_manager
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.clip.models import load_clip, save_clip_dir
from pipeline.clip.source import resolve_clip
from pipeline.core.errors import OfflineError, UsageError

runner = CliRunner()
REPO = "tester/tiny-clip"
COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def hf_cache(tmp_path, monkeypatch):
    """A Hugging Face cache holding one open_clip repo (the tiny CLIP), the network off."""
    cache = tmp_path / "hub"
    repo_dir = cache / f"models--{REPO.replace('/', '--')}"
    save_clip_dir(load_clip("tiny"), repo_dir / "snapshots" / COMMIT)
    (repo_dir / "refs").mkdir()
    (repo_dir / "refs" / "main").write_text(COMMIT)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(cache_manager, "HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return cache


def test_hf_hub_resolves_from_the_local_cache(hf_cache):
    source = resolve_clip(f"hf-hub:{REPO}")
    assert source.weights is not None and str(hf_cache) in source.weights
    assert not source.untrained and source.name == f"hf-hub:{REPO}"
    clip, tiny = load_clip(source), load_clip("tiny")
    image = torch.rand(1, 3, *clip.preprocess.size)
    with torch.no_grad():
        assert torch.allclose(clip.model.encode_image(image), tiny.model.encode_image(image))


def test_hf_hub_not_cached_offline_is_the_offline_error(hf_cache):
    with pytest.raises(OfflineError, match="not in the local Hugging Face cache") as caught:
        resolve_clip("hf-hub:tester/absent")
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("spec", ["hf-hub:no-slash", "hf-hub:a/b/c", "hf-hub:"])
def test_hf_hub_needs_org_and_name(spec):
    with pytest.raises(UsageError, match="ORG/NAME"):
        resolve_clip(spec)


def test_slash_architecture_names_are_open_clips():
    slash, dash = resolve_clip("ViT-B/32"), resolve_clip("ViT-B-32")
    assert slash.identity() == dash.identity() and slash.build == "ViT-B-32"


def test_clip_list_shows_what_is_local(hf_cache, tmp_path):
    result = runner.invoke(app, ["-w", str(tmp_path / "ws"), "clip", "list"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert any(line.split()[:2] == ["tiny", "built-in"] for line in lines)
    assert any(line.split()[:3] == [f"hf-hub:{REPO}", "hf", "cache"] for line in lines)
    assert "open_clip architectures" in result.output
