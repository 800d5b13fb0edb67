"""DRIVE on the toy workspace: losses, run layout, ablation, reduction to DCG, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from tests.factories.toy import TOY_CONCEPTS, Toy, toy_workspace
from training import loop, runs
from training.checkpoints import load_checkpoint, model_from_checkpoint
from training.data import batches
from training.dcg.config import preset_config
from training.dcg.train import load_data, load_trained, train_dcg
from training.drive.config import drive_config, parse_losses
from training.drive.losses import dependability_terms, divergence, topk_l1, topk_overlap
from training.drive.pgd import random_start
from training.drive.train import build_student, train_drive
from training.inputs import TRAIN, VALIDATION
from training.loop import fit

DCG_TINY = dict(d_model=16, ffn=32, heads=2, head_hidden=16, layers=2, epochs=3, lr=3e-3)
DRIVE_TINY = dict(k1=3, k2=3, adapter_hidden=8, epochs=2, lr=1e-3, pgd_steps=2)
SPLITS = {"train": 8, "validation": 2, "test": 1}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def trained_toy(one_thread, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A toy workspace with one finished tiny DCG run (copied per test)."""
    toy = toy_workspace(tmp_path_factory.mktemp("drive") / "ws", splits=SPLITS, steps=24)
    config = preset_config("demo", **DCG_TINY)
    result = train_dcg(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts, config=config)
    return toy.ws.root, result.run_id


@pytest.fixture
def ws(trained_toy: tuple[Path, str], tmp_path: Path) -> Workspace:
    return Workspace(Path(shutil.copytree(trained_toy[0], tmp_path / "ws")))


@pytest.fixture
def teacher(trained_toy: tuple[Path, str]) -> str:
    return trained_toy[1]


def drive(ws: Workspace, teacher: str, **overrides):
    return train_drive(ws, from_run=teacher, config=drive_config("demo", **DRIVE_TINY | overrides))


def test_topk_l1_sums_each_topk_set_on_its_own_over_2k() -> None:
    a = torch.tensor([[[3.0, 2.0, 1.0, 0.0]]])
    b = torch.tensor([[[0.0, 1.0, 2.0, 5.0]]])
    valid = torch.ones(1, 1, dtype=torch.bool)
    # k=1: S_a = {0}, S_b = {3}; |3 - 0| + |0 - 5| = 8, over 2k = 2
    assert float(topk_l1(a, b, 1, valid)) == pytest.approx(4.0)
    assert float(topk_l1(a, a, 2, valid)) == 0.0
    assert float(topk_overlap(a, b, 2, valid)) == 0.0
    assert float(topk_overlap(a, a + 0.1, 2, valid)) == 1.0


def test_topk_l1_matches_the_paper_by_hand_on_six_concepts() -> None:
    """S_a = {0, 1, 2}, S_b = {0, 2, 4} share 0 and 2, which count twice (not once, as a union)."""
    a = torch.tensor([[[6.0, 5.0, 4.0, 3.0, 2.0, 1.0]]])
    b = torch.tensor([[[5.0, 0.0, 4.0, 1.0, 6.0, 2.0]]])
    valid = torch.ones(1, 1, dtype=torch.bool)
    # |a - b| = 1, 5, 0, 2, 4, 1: over S_a 1 + 5 + 0 = 6, over S_b 1 + 0 + 4 = 5; (6 + 5) / 6
    assert float(topk_l1(a, b, 3, valid)) == pytest.approx(11 / 6)
    assert float(topk_l1(b, a, 3, valid)) == pytest.approx(11 / 6)


def test_cos_scale_divides_the_concept_terms_by_the_logit_scale() -> None:
    a = torch.tensor([[[6.0, 5.0, 4.0, 3.0, 2.0, 1.0]]]) * 100
    b = torch.tensor([[[5.0, 0.0, 4.0, 1.0, 6.0, 2.0]]]) * 100
    valid = torch.ones(1, 1, dtype=torch.bool)
    heads = {"angle": torch.zeros(1, 1)}
    found = dependability_terms(
        ("ci", "si", "co"),
        valid=valid,
        k1=3,
        k2=3,
        kind="l1",
        student=(b, heads),
        teacher=(a, heads),
        perturbed=(a, heads),
        divisor=100.0,
    )
    assert float(found["ci"]) == pytest.approx(11 / 6) and float(found["si"]) == pytest.approx(
        11 / 6
    )
    assert float(found["co"]) == 0.0


def test_divergences_average_heads_over_valid_frames() -> None:
    valid = torch.tensor([[True, False]])
    a = {"angle": torch.tensor([[1.0, 9.0]]), "distance": torch.tensor([[0.0, 9.0]])}
    b = {"angle": torch.tensor([[3.0, 0.0]]), "distance": torch.tensor([[1.0, 0.0]])}
    assert float(divergence(a, b, valid, "l1")) == pytest.approx((2 + 1) / 2)
    assert float(divergence(a, b, valid, "mse")) == pytest.approx((4 + 1) / 2)


def test_drive_run_layout_metrics_and_summary(ws: Workspace, teacher: str) -> None:
    result = drive(ws, teacher)
    saved = runs.read_config(result.path)
    assert saved["stage"] == "drive" and saved["teacher"] == teacher
    assert saved["config"]["losses"] == ["ci", "si", "co", "so"]
    assert saved["config"]["d_model"] == DCG_TINY["d_model"]  # the teacher's architecture
    assert saved["drive"]["k1"] == 3 and saved["model"]["adapter_hidden"] == 8
    metrics = pq.read_table(result.path / runs.METRICS_FILE).to_pylist()
    assert [row["epoch"] for row in metrics] == [1, 2]
    for term in ("ci", "si", "co", "so", "topk_teacher", "topk_pgd"):
        assert all(row[f"train_{term}"] >= 0 and row[f"val_{term}"] >= 0 for row in metrics)
    assert all(0 <= row["val_topk_teacher"] <= 1 for row in metrics)
    assert all(row["val_drive_loss"] > row["val_loss"] for row in metrics)
    extra = ws.manifest(runs.KIND, result.run_id).extra
    assert extra["stage"] == "drive" and extra["teacher"] == teacher
    assert set(result.summary) == {"angle", "distance"}
    assert 0 <= result.dependability["pgd"]["student"] <= 1
    # the attack is recorded per epoch at its start point and after its last step
    assert [row["epoch"] for row in extra["attack_objective"]] == [1, 2]
    for row, epoch in zip(extra["attack_objective"], metrics, strict=True):
        assert row["start"] == epoch["train_pgd_start"] and row["end"] >= 0
    assert saved["drive"]["concept_scale"] == "cos" and saved["bottleneck_scale"] == "logit"
    assert saved["drive"]["pgd_step"] == "l2"  # the demo preset's embedding-space step
    loaded = load_trained(ws, result.run_id)  # evaluation's loader reads a DRIVE run
    assert loaded.model.spec.adapter_hidden == 8
    assert any(k.startswith("g.adapter.") for k in loaded.model.state_dict())
    again = drive(ws, teacher)
    assert again.cache_hit and again.run_id == result.run_id
    assert any("DRIVE MAE" in line for line in again.lines())
    assert any(line.startswith("attack objective (training, epoch 2)") for line in again.lines())


def test_the_paper_preset_attacks_the_pixels_with_the_paper_step() -> None:
    paper = drive_config("paper")
    assert (paper.pgd_space, paper.pgd.form, paper.pgd.ball) == ("pixel", "paper", "linf")
    assert paper.concept_scale == "cos"
    with pytest.raises(UsageError, match="--pgd-step paper with --pgd-norm l2"):
        drive_config("paper", pgd_norm="l2")


def test_student_starts_as_the_teacher(ws: Workspace, teacher: str) -> None:
    trained = load_trained(ws, teacher)
    student = build_student(trained, drive_config("demo", **DRIVE_TINY))
    images = torch.nn.functional.normalize(torch.randn(5, 16), dim=-1)
    assert torch.allclose(student.g(images), trained.model.g(images))  # adapter = identity
    assert any(p.requires_grad for p in student.g.adapter.parameters())
    assert not any(p.requires_grad for p in trained.model.frozen_copy().parameters())


def test_loss_subsets_compute_only_their_terms(ws: Workspace, teacher: str) -> None:
    rows = {
        losses: pq.read_table(drive(ws, teacher, losses=losses, epochs=1).path / "metrics.parquet")
        for losses in ("none", "ci,si", "co,so")
    }
    assert "train_ci" not in rows["none"].column_names
    assert {"train_ci", "train_si"} <= set(rows["ci,si"].column_names)
    assert "train_co" not in rows["ci,si"].column_names
    assert {"train_co", "train_so"} <= set(rows["co,so"].column_names)
    assert "train_si" not in rows["co,so"].column_names
    assert "val_si" in rows["none"].column_names  # validation reports all four for comparison
    assert parse_losses("so, CI") == ("ci", "so")


def test_zero_lambdas_reduce_drive_to_continued_dcg_training(ws: Workspace, teacher: str) -> None:
    zero = dict(lambda_ci=0.0, lambda_si=0.0, lambda_co=0.0, lambda_so=0.0, seed=5)
    result = drive(ws, teacher, **zero)
    drive_state = load_checkpoint(result.path / runs.LAST_CHECKPOINT)
    # Continue DCG by hand: the teacher's checkpoint with the same seeded adapter, DCG's loss.
    trained = load_trained(ws, teacher)
    model = model_from_checkpoint(trained.checkpoint)
    torch.manual_seed(5)
    model.add_adapter(DRIVE_TINY["adapter_hidden"])
    model.train()
    config = preset_config("demo", **DCG_TINY | {"epochs": 2, "lr": 1e-3, "seed": 5})
    train = load_data(ws, trained.inputs, TRAIN, 240)
    val = load_data(ws, trained.inputs, VALIDATION, 240)
    outcome = fit(
        model,
        train,
        val,
        config.optim,
        ws.root / "by-hand",
        device="cpu",
        meta={},
        weights=config.loss_weights,
    )
    for name, value in model.state_dict().items():
        assert torch.equal(value, drive_state["model"][name]), name
    history = pq.read_table(result.path / runs.METRICS_FILE).to_pylist()
    assert [r["train_loss"] for r in history] == [r["train_loss"] for r in outcome.history]


def test_si_training_raises_topk_overlap_under_the_same_perturbation(
    ws: Workspace, teacher: str
) -> None:
    attack = dict(pgd_eps=0.6, pgd_alpha=0.1, pgd_steps=2)
    result = drive(ws, teacher, losses="si", epochs=6, lr=1e-2, adapter_hidden=16, **attack)
    student = load_trained(ws, result.run_id).model
    reference = load_trained(ws, teacher).model
    val = load_data(ws, load_trained(ws, teacher).inputs, VALIDATION, 240)
    batch = next(batches(val, len(val)))
    delta = random_start(tuple(batch.images.shape), 0.6, "l2", 1, torch.Generator().manual_seed(1))
    moved = batch.images + delta
    with torch.no_grad():
        before = topk_overlap(reference.g(batch.images), reference.g(moved), 3, batch.valid)
        after = topk_overlap(student.g(batch.images), student.g(moved), 3, batch.valid)
    assert float(before) < 0.95
    assert float(after) > float(before)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"k1": TOY_CONCEPTS + 1}, "cannot exceed the concept set's 8 concepts"),
        ({"k2": TOY_CONCEPTS + 1}, "cannot exceed"),
    ],
)
def test_k_larger_than_the_concept_set_is_refused(
    ws: Workspace, teacher: str, overrides: dict, message: str
) -> None:
    with pytest.raises(UsageError, match=message):
        drive(ws, teacher, **overrides)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"pgd_eps": 0.0}, "--pgd-eps must be > 0"),
        ({"pgd_alpha": 0.5, "pgd_eps": 0.1}, "larger than --pgd-eps"),
        ({"losses": "ci,sx"}, "'sx' is not one of ci, si, co, so"),
        ({"finetune_clip": True}, "--finetune-clip needs --pgd-space pixel"),
        ({"divergence": "kl"}, "--divergence"),
        ({"concept_scale": "prob"}, "--concept-scale must be cos or logit, not 'prob'"),
    ],
)
def test_bad_drive_settings_are_usage_errors(overrides: dict, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        drive_config("demo", **overrides)


def test_from_must_be_a_finished_dcg_run(ws: Workspace, teacher: str) -> None:
    with pytest.raises(NotFoundError, match="no run 'nope'"):
        drive(ws, "nope")
    first = drive(ws, teacher, losses="none", epochs=1)
    with pytest.raises(UsageError, match="is a drive run, not a finished DCG run"):
        drive(ws, first.run_id)
    staging = ws.kind_dir(runs.KIND) / ".staging" / "0123unfinished"
    runs.write_config(staging, {"stage": "dcg"})
    with pytest.raises(UsageError, match="has not finished"):
        drive(ws, "0123unfinished")
    assert drive(ws, "latest", losses="none", epochs=1).teacher == teacher  # newest DCG run


def test_empty_workspace_names_the_dcg_stage(tmp_path: Path) -> None:
    with pytest.raises(NotFoundError, match="pipeline train --stage dcg"):
        train_drive(Workspace(tmp_path), config=drive_config("demo"))


def _cli(ws: Workspace, *args: str):
    return CliRunner().invoke(app, ["--workspace", str(ws.root), "train", *args])


def test_cli_drive_stage_and_bad_input(ws: Workspace, teacher: str) -> None:
    tiny = ["--preset", "demo", "--k1", "3", "--k2", "3", "--adapter-hidden", "8", "--epochs", "1"]
    result = _cli(ws, "--stage", "drive", "--from", teacher, *tiny, "--losses", "si,so")
    assert result.exit_code == 0, result.output
    assert f"teacher dcg run {teacher}" in result.output and "DRIVE MAE" in result.output
    for bad, message in [
        (["--k1", "99"], "cannot exceed"),
        (["--pgd-eps", "0"], "--pgd-eps must be > 0"),
        (["--pgd-alpha", "0.5"], "larger than --pgd-eps"),
        (["--losses", "ci,xx"], "'xx' is not one of"),
        (["--pgd-step", "adam"], "--pgd-step must be paper, sign or l2"),
        (["--concept-scale", "prob"], "--concept-scale must be cos or logit"),
        (["--from", "nope"], "no run 'nope'"),
    ]:
        result = _cli(ws, "--stage", "drive", "--from", teacher, *tiny, *bad)
        assert result.exit_code != 0
        assert message in result.output and "Traceback" not in result.output


def test_cli_bare_train_runs_dcg_then_drive(tmp_path: Path) -> None:
    toy: Toy = toy_workspace(tmp_path / "ws", splits={"train": 4, "validation": 2}, steps=16)
    dcg = ["--preset", "demo", "--d-model", "16", "--ffn", "32", "--heads", "2", "--layers", "1"]
    drive_options = ["--k1", "3", "--k2", "3", "--adapter-hidden", "8", "--epochs", "1"]
    args = ["--embeddings", toy.embeddings, "--concepts", toy.concepts, "--name", "mine"]
    result = _cli(toy.ws, *dcg, *drive_options, *args)
    assert result.exit_code == 0, result.output
    stages = {m.extra["stage"]: m.id for m in toy.ws.manifests(runs.KIND)}
    assert set(stages) == {"dcg", "drive"}
    assert runs.read_config(toy.ws.path(runs.KIND, stages["drive"]))["teacher"] == stages["dcg"]
    assert toy.ws.resolve(runs.KIND, "mine-drive") == stages["drive"]


def test_interrupted_drive_run_resumes_and_matches_an_uninterrupted_one(
    ws: Workspace, teacher: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = Workspace(Path(shutil.copytree(ws.root, tmp_path / "other")))
    reference = drive(other, teacher, epochs=3)
    real = loop.train_epoch

    def interrupted(*args, **kwargs):
        if kwargs["epoch"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "train_epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        drive(ws, teacher, epochs=3)
    monkeypatch.setattr(loop, "train_epoch", real)
    resumed = drive(ws, teacher, epochs=3)
    assert resumed.run_id == reference.run_id and resumed.resumed_from == 1
    a = load_checkpoint(resumed.path / runs.LAST_CHECKPOINT)["model"]
    b = load_checkpoint(reference.path / runs.LAST_CHECKPOINT)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
