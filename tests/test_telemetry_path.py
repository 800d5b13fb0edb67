"""The telemetry path option: shared (the paper's) or separate, from the model to the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import UsageError
from pipeline.results.report.protocol import protocol_lines, telemetry_note
from tests.factories.models import D, K, random_signals, tiny_model, tiny_spec
from tests.factories.toy import toy_workspace
from training import runs
from training.checkpoints import model_from_checkpoint, model_payload
from training.dcg.config import config_from_dict, preset_config
from training.evaluate.protocol import run_protocol
from training.losses import masked_rmse
from training.model import SIGNALS, TELEMETRY_FEATURES, ModelSpec, TemporalEncoder
from training.settings import Settings, stage_configs
from training.study.config import StudyConfig
from training.study.text import telemetry_line

pytestmark = pytest.mark.usefixtures("one_thread")
ANGLE = SIGNALS.index("angle")
TINY = ["--preset", "demo", "--epochs", "1", "--d-model", "16", "--ffn", "32", "--heads", "2"]
DRIVE_TINY = ["--k1", "3", "--k2", "3", "--adapter-hidden", "8", "--pgd-steps", "1"]


def _tokens(spread: float) -> torch.Tensor:
    """Step inputs whose concepts are logits of about 25 (spread: their std in a token)."""
    torch.manual_seed(0)
    concepts = 25 + spread * torch.randn(1, 5, K)
    return torch.cat([concepts, torch.randn(1, 5, TELEMETRY_FEATURES)], dim=-1)


def test_the_separate_path_leaves_telemetry_out_of_the_concepts_layernorm() -> None:
    x = _tokens(spread=3.0)
    moved = x.clone()
    moved[..., K + ANGLE] += 1.0  # the previous angle one training std higher
    shared = TemporalEncoder(tiny_spec())
    separate = TemporalEncoder(tiny_spec(separate_telemetry=True))
    step = separate.normalised(moved) - separate.normalised(x)
    torch.testing.assert_close(step[..., K + ANGLE], torch.ones(1, 5))
    assert step[..., :K].abs().max() == 0  # the concepts' normalisation ignores telemetry
    torch.testing.assert_close(separate.normalised(x)[..., :K], separate.input_norm(x[..., :K]))
    # the shared LayerNorm divides the same step by the token's spread, and moves the concepts
    shared_step = shared.normalised(moved) - shared.normalised(x)
    assert shared_step[..., K + ANGLE].abs().max() < 0.5
    assert shared_step[..., :K].abs().max() > 0


def test_an_untrained_separate_model_predicts_persistence() -> None:
    model = tiny_model(separate_telemetry=True)
    model.set_normalisation(torch.tensor([1.0, 30.0, 20.0]), torch.tensor([4.0, 10.0, 5.0]))
    signals = random_signals(2, 9) * 5 + 20  # one step without a lead (NaN distance)
    valid = torch.ones(2, 9, dtype=torch.bool)
    out = model(torch.randn(2, 9, D), signals, valid).predictions
    previous = torch.nan_to_num(model.normalise(signals).roll(1, dims=1), nan=0.0)
    previous[:, 0] = 0.0  # no previous step: the training mean, as the persistence baseline
    for name in ("angle", "distance"):
        torch.testing.assert_close(out[name], previous[..., SIGNALS.index(name)])


def _fit_previous_value(separate: bool, steps: int = 20) -> float:
    """RMSE (normalised units) after `steps` Adam steps on target = previous value."""
    torch.manual_seed(3)
    model = tiny_model(separate_telemetry=separate).train()
    concepts = 25 + 3 * torch.randn(4, 12, K)
    signals = torch.randn(4, 12, len(SIGNALS)).cumsum(dim=1) * 0.5
    valid = torch.ones(4, 12, dtype=torch.bool)
    valid[:, 0] = False  # step 0 has no previous value to copy
    target = signals[..., ANGLE].roll(1, dims=1)
    target[:, 0] = float("nan")
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(steps):
        loss = masked_rmse(model.from_concepts(concepts, signals, valid)["angle"], target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    model.eval()
    with torch.no_grad():
        return float(masked_rmse(model.from_concepts(concepts, signals, valid)["angle"], target))


def test_the_separate_path_fits_target_equals_previous_value_far_better() -> None:
    shared, separate = _fit_previous_value(False), _fit_previous_value(True)
    assert separate < 0.05 * shared, (separate, shared)


def test_spec_and_checkpoint_round_trip() -> None:
    model = tiny_model(separate_telemetry=True)
    rebuilt = model_from_checkpoint(model_payload(model))
    assert rebuilt.spec.separate_telemetry
    assert rebuilt.f.input_norm.normalized_shape == (K,)
    image, signals = torch.randn(1, 6, D), random_signals(1, 6)
    valid = torch.ones(1, 6, dtype=torch.bool)
    before, after = model(image, signals, valid), rebuilt(image, signals, valid)
    torch.testing.assert_close(before.predictions["angle"], after.predictions["angle"])
    old = {k: v for k, v in tiny_spec().to_dict().items() if k != "separate_telemetry"}
    assert not ModelSpec.from_dict(old).separate_telemetry  # checkpoints from before: shared
    with pytest.raises(UsageError, match="needs the telemetry input"):
        tiny_spec(telemetry=False, separate_telemetry=True).check()


def test_config_default_keeps_ids_and_separate_round_trips() -> None:
    default = preset_config("demo")
    assert default.telemetry_path == "shared" and "telemetry_path" not in default.id_params()
    assert default.to_dict()["telemetry_path"] == "shared"  # recorded in config.json
    assert preset_config("demo", telemetry_path="shared").id_params() == default.id_params()
    separate = preset_config("demo", telemetry_path="separate")
    assert separate.id_params() == {**default.id_params(), "telemetry_path": "separate"}
    assert runs.run_id("dcg", {}, separate.id_params()) != runs.run_id(
        "dcg", {}, default.id_params()
    )
    for saved in (separate.to_dict(), json.loads(json.dumps(separate.id_params()))):
        again = config_from_dict(saved)
        assert again.telemetry_path == "separate" and again.id_params() == separate.id_params()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"telemetry_path": "own"}, "--telemetry-path must be shared or separate, not 'own'"),
        (
            {"telemetry_path": "separate", "telemetry": "none", "attention": "bidirectional"},
            "--telemetry-path separate needs --telemetry previous",
        ),
    ],
)
def test_bad_telemetry_paths_name_the_option(overrides: dict, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        preset_config("paper", **overrides)


def invoke(ws: Path, *args: str):
    return CliRunner().invoke(app, ["--workspace", str(ws), "train", *args])


def test_cli_and_settings_file_errors_are_one_line(tmp_path: Path) -> None:
    bad = invoke(tmp_path / "ws", "--stage", "dcg", "--telemetry-path", "own")
    assert bad.exit_code == 2 and "--telemetry-path" in bad.output and "'own'" in bad.output
    cases = {
        "value.toml": ('[dcg]\ntelemetry_path = "own"\n', "--telemetry-path must be shared"),
        "type.toml": ("telemetry_path = 3\n", "telemetry_path must be str"),
    }
    for name, (text, message) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        result = invoke(tmp_path / "ws", "--stage", "dcg", "--config", str(path))
        assert result.exit_code == 2, (name, result.output)
        assert message in result.output and len(result.output.strip().splitlines()) == 1, name


def test_separate_path_is_recorded_and_drive_inherits_it(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path / "ws")
    common = ["--embeddings", toy.embeddings, "--concepts", toy.concepts, *TINY, *DRIVE_TINY]
    result = invoke(toy.ws.root, "--telemetry-path", "separate", *common, "--name", "sep")
    assert result.exit_code == 0, result.output
    dcg_dir = toy.ws.path(runs.KIND, toy.ws.resolve(runs.KIND, "sep"))
    dcg = runs.read_config(dcg_dir)
    assert dcg["config"]["telemetry_path"] == "separate" and dcg["model"]["separate_telemetry"]
    manifest = toy.ws.manifest(runs.KIND, dcg["run_id"])
    assert manifest.parameters["telemetry_path"] == "separate"
    drive_id = toy.ws.resolve(runs.KIND, "sep-drive")
    drive = runs.read_config(toy.ws.path(runs.KIND, drive_id))
    assert drive["teacher"] == dcg["run_id"] and drive["model"]["separate_telemetry"]
    assert run_protocol(drive, {}, p3_scope=None, attack=None)["telemetry_path"] == "separate"
    again = invoke(toy.ws.root, "--stage", "dcg", "--config", str(dcg_dir / runs.CONFIG_FILE))
    assert f"cache hit: run {dcg['run_id']} (dcg)" in again.output  # config.json repeats it


def test_a_study_takes_the_path_from_its_settings_file(tmp_path: Path) -> None:
    path = tmp_path / "study.toml"
    path.write_text('[dcg]\ntelemetry_path = "separate"\n')
    study = StudyConfig().with_file(path)
    assert study.dcg == {"telemetry_path": "separate"}
    dcg, _ = stage_configs("demo", Settings(dcg=study.dcg_settings(0)), {})
    assert dcg.telemetry_path == "separate"


def _run(run_id: str, stage: str, protocol: dict) -> dict:
    row = {"run_id": run_id, "stage": stage, "train_task": "multitask", "losses": None}
    return {**row, "protocol": json.dumps(protocol)}


def test_the_report_names_each_path_beside_the_papers() -> None:
    paper = _run("aaaaaaaa11", "dcg", {"telemetry": "previous"})  # recorded before the option
    ours = _run("bbbbbbbb22", "dcg", {"telemetry": "previous", "telemetry_path": "separate"})
    lines = protocol_lines([paper, ours])
    assert "telemetry previous, shared path (the paper's design" in lines[0]
    assert "telemetry previous, separate path (departure from the paper" in lines[1]
    note = telemetry_note([paper, ours])
    assert "aaaaaaaa): previous, shared path" in note and "bbbbbbbb): previous, separate" in note
    assert telemetry_note([paper]).startswith("Telemetry: previous, shared path")
    assert "telemetry none" in protocol_lines([_run("c", "dcg", {"telemetry": "none"})])[0]


def test_the_study_report_line_names_the_path() -> None:
    assert telemetry_line({"telemetry": "previous", "telemetry_path": "separate"}) == (
        "Telemetry: the previous step's, separate path (departure from the paper)."
    )
    assert "shared path (the paper's design)" in telemetry_line({"telemetry": "previous"})
    assert "concepts alone" in telemetry_line({"telemetry": "none"})
