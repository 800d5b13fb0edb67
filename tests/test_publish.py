"""`pipeline publish`: datasets, CLIPs and runs to a local fake Hub; a repeat changes nothing."""

from __future__ import annotations

import huggingface_hub.constants
import pytest
import yaml
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.clip.train import train_clip
from pipeline.clip.train_config import TrainConfig
from pipeline.core.errors import NotFoundError, OfflineError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.publish.stage import publish
from tests.factories.dataset import make_dataset
from tests.factories.evaluation import eval_toy
from tests.factories.hub import closed_endpoint
from tests.factories.hub_upload import TOKEN, serve_upload_hub
from tests.factories.scenes import make_scene_dataset

runner = CliRunner()


@pytest.fixture
def hub(monkeypatch, tmp_path):
    """The fake Hub as huggingface_hub's endpoint, with HF_TOKEN set and the network on."""
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))  # no stored login
    monkeypatch.setenv("HF_TOKEN", TOKEN)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    with serve_upload_hub() as served:
        monkeypatch.setattr(huggingface_hub.constants, "ENDPOINT", served.endpoint)
        yield served


def _front_matter(text: str) -> dict:
    return yaml.safe_load(text.split("---")[1])


def test_dataset_goes_up_whole_and_a_repeat_is_a_no_op(hub, tmp_path):
    ws = Workspace(tmp_path / "ws")
    dataset = make_dataset(ws, frames_per_split=2, shards_per_split=1)
    first = publish(ws, what="dataset", ref=dataset, repo="tester/toy-data", private=True)
    stored = hub.repos[("dataset", "tester/toy-data")]
    folder = ws.path("dataset", dataset)
    local = {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }
    assert stored["files"] == local and stored["private"] is True
    assert not first.unchanged and first.commit == stored["commits"][-1]
    again = publish(ws, what="dataset", ref=dataset, repo="tester/toy-data")
    assert again.unchanged and again.commit == first.commit and len(stored["commits"]) == 2


def test_run_goes_up_with_config_best_checkpoint_and_card(hub):
    toy = eval_toy()
    result = publish(toy.ws, what="run", ref=toy.drive, repo="tester/drive-run")
    files = hub.repos[("model", "tester/drive-run")]["files"]
    assert {"config.json", "checkpoints/best.pt", "metrics.parquet", "README.md"} <= set(files)
    assert "checkpoints/last.pt" not in files
    assert any(p.startswith("tensorboard/events.out.tfevents") for p in files)
    card = files["README.md"].decode()
    assert toy.drive in card and str(toy.ws.root) not in card and not result.unchanged


def test_clip_goes_up_as_an_open_clip_model(hub, tmp_path):
    ws = Workspace(tmp_path / "ws")
    dataset = make_scene_dataset(ws)
    config = TrainConfig(epochs=1, batch_size=8, frame_stride=1)
    clip = train_clip(ws, dataset=dataset, config=config, device="cpu").clip_id
    publish(ws, what="clip", ref=clip, repo="tester/tiny-clip")
    files = hub.repos[("model", "tester/tiny-clip")]["files"]
    assert {"open_clip_config.json", "open_clip_model.safetensors"} <= set(files)
    header = _front_matter(files["README.md"].decode())
    assert header["library_name"] == "open_clip" and header["datasets"] == [dataset]


def test_bad_input_is_one_line(hub, tmp_path, monkeypatch):
    ws = Workspace(tmp_path / "ws")
    dataset = make_dataset(ws, frames_per_split=2, shards_per_split=1)
    with pytest.raises(NotFoundError):
        publish(ws, what="dataset", ref="feedfacefeedface", repo="tester/x")
    with pytest.raises(UsageError, match="ORG/NAME"):
        publish(ws, what="dataset", ref=dataset, repo="no-org")
    monkeypatch.delenv("HF_TOKEN")
    with pytest.raises(UsageError, match="HF_TOKEN"):
        publish(ws, what="dataset", ref=dataset, repo="tester/x")
    monkeypatch.setenv("HF_TOKEN", TOKEN)
    with pytest.raises(OfflineError):
        publish(ws, what="dataset", ref=dataset, repo="tester/x", endpoint=closed_endpoint())
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    result = runner.invoke(
        app, ["-w", str(ws.root), "publish", "dataset", dataset, "--repo", "tester/x"]
    )
    assert result.exit_code == OfflineError.exit_code
    assert "cannot be reached" in result.output and len(result.output.strip().splitlines()) == 1
    assert ("dataset", "tester/x") not in hub.repos


def test_cli_publishes_and_says_when_nothing_changed(hub, tmp_path):
    ws = Workspace(tmp_path / "ws")
    dataset = make_dataset(ws, frames_per_split=2, shards_per_split=1)
    args = ["-w", str(ws.root), "publish", "dataset", dataset, "--repo", "tester/cli"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert f"published: dataset {dataset}" in first.output and "commit " in first.output
    second = runner.invoke(app, args)
    assert second.exit_code == 0 and "unchanged (no new commit)" in second.output
