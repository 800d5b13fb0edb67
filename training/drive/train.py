"""DRIVE fine-tuning: a frozen DCG teacher, a student with an adapter on g, PGD, four terms.

The teacher is a finished DCG run (`from_run`), frozen. The student is a copy of it whose g
gains a residual adapter on the image embedding (identity at start, `adapter_hidden` wide), so
CLIP stays untouched (`finetune_clip`, pixel space only, also trains CLIP's image tower). Per
batch: PGD finds a perturbation that increases the chosen perturbation terms (Si, So; Ci and Co
do not depend on it) on the student, then one Adam step on
`L_init + l1*Ci + l2*Si + l3*Co + l4*So` (drive/losses.py; Ci/Si on `concept_scale`, the
paper's cosine by default). The student's clean and perturbed passes share one dropout mask
(drive/dropout.py), and each batch records the attack objective at its start point and after
its last step (`pgd_start`, `pgd_end`; the manifest's `attack_objective` per epoch). The
shared loop (training.loop.fit) runs the epochs, resume and checkpoints; every epoch also
records, on the validation split, all four terms under a fixed-seed attack, the
teacher-student top-k overlap and the total (`val_drive_loss`). The best checkpoint is the one
with the lowest supervised validation loss, as in DCG: the total is ~all lambda-weighted
concept terms (l1 = l2 = 1e2), so choosing by it would ignore accuracy, and a student whose
heads collapse to constants scores well on it; with --finetune-clip the validation split is
re-encoded by the student's own tower every epoch first.

Run layout: that of a DCG run (training.runs), with `config.json` holding `stage: "drive"`,
`teacher` (the DCG run id), `config` (the teacher's DCG settings overlaid with DRIVE's, so
training.dcg.train.load_trained reads a DRIVE run too), `drive` (DRIVE's settings alone) and
`teacher_config`; the manifest's `extra` adds `teacher`, the MAE summary beside the teacher's,
and `dependability` (top-k overlap under the attack and under each cached noise sigma, student
and teacher, on the validation split).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.core.devices import resolve_device
from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import LATEST, Workspace, check_name
from training import runs
from training.checkpoints import CLIP_TOWER, load_checkpoint, model_from_checkpoint
from training.dcg import train as dcg
from training.drive.config import PRESETS, DriveConfig, drive_config_from_dict
from training.drive.objective import DriveLoss
from training.drive.validation import EpochMetrics, dependability_summary
from training.drive.views import EmbeddingView, image_tower, load_view_clip, pixel_view
from training.inputs import TRAIN, VALIDATION, TrainInputs
from training.loop import fit
from training.model import DCGModel

STAGE = "drive"
# DCG's bottleneck feeds f 100 x cos (as DCG's code does); Ci/Si use config.concept_scale.
BOTTLENECK_SCALE = "logit"


def resolve_teacher(ws: Workspace, ref: str = LATEST) -> str:
    """The id of a finished DCG run (`latest`: the newest); anything else is a UsageError."""
    if ref == LATEST:
        found = [m.id for m in ws.manifests(runs.KIND) if m.extra.get("stage") == dcg.STAGE]
        if not found:
            raise NotFoundError(
                f"no finished DCG run in workspace {ws.root}; run pipeline train --stage dcg"
            )
        return found[-1]
    run = runs.find_run(ws, ref)
    stage = runs.read_config(run.path).get("stage")
    if stage != dcg.STAGE:
        raise UsageError(f"--from {ref}: run {run.id} is a {stage} run, not a finished DCG run")
    if not run.finished:
        raise UsageError(
            f"--from {ref}: DCG run {run.id} has not finished; "
            f"finish it with pipeline train --stage dcg --resume {run.id}"
        )
    return run.id


@dataclass
class DriveResult:
    """What train_drive made or found, with MAE and top-k overlap beside the teacher's."""

    run_id: str
    path: Path
    cache_hit: bool
    teacher: str
    inputs: TrainInputs
    config: DriveConfig
    best_epoch: int
    epochs: int
    resumed_from: int
    summary: dict[str, dict[str, float]]
    dependability: dict
    attack: list[dict]

    def lines(self) -> list[str]:
        """The run summary as printable lines (the CLI prints them)."""
        state = "cache hit" if self.cache_hit else "trained"
        if self.resumed_from and not self.cache_hit:
            state = f"resumed from epoch {self.resumed_from} and trained"
        dep = self.dependability
        out = [
            f"{state}: run {self.run_id} (drive, teacher dcg run {self.teacher})",
            f"path: {self.path}",
            f"losses: {','.join(self.config.losses) or 'none'}; "
            f"best epoch {self.best_epoch} of {self.epochs}",
            "validation      DRIVE MAE   DCG MAE   ratio   train-mean MAE",
        ]
        for name, row in self.summary.items():
            out.append(
                f"{name:<14} {row['val_mae']:>10.3f} {row['teacher_val_mae']:>9.3f} "
                f"{row['mae_ratio']:>7.3f} {row['baseline_mae']:>16.3f}"
            )
        pgd_row = dep["pgd"]
        out.append(
            f"top-{dep['k2']} overlap (validation)      DRIVE    DCG"
            f"\n  PGD {pgd_row['space']} {pgd_row['norm']} eps {pgd_row['eps']:<8g}"
            f"{pgd_row['student']:>9.3f} {pgd_row['teacher']:>6.3f}"
        )
        for sigma, row in dep["noise"].items():
            out.append(f"  P1 noise sigma {sigma:<14}{row['student']:>9.3f} {row['teacher']:>6.3f}")
        out.append(f"teacher-student top-{dep['k1']} overlap (clean): {dep['topk_teacher']:.3f}")
        if self.attack:
            last = self.attack[-1]
            out.append(
                f"attack objective (training, epoch {last['epoch']}): "
                f"{last['start']:.4g} at the start point, {last['end']:.4g} after the last step"
            )
        return out


def _summary(history: list[dict], best: int, teacher_summary: dict) -> dict:
    row = next(r for r in history if r["epoch"] == best)
    out = {}
    for name, theirs in teacher_summary.items():
        mae = row[f"val_{name}_mae"]
        out[name] = {
            "val_mae": mae,
            "teacher_val_mae": theirs["val_mae"],
            "mae_ratio": mae / theirs["val_mae"] if theirs["val_mae"] else float("nan"),
            "baseline_mae": row[f"baseline_{name}_mae"],
            "val_rmse": row[f"val_{name}_rmse"],
            "val_mean_error": row[f"val_{name}_mean_error"],
        }
    return out


def _finished(ws: Workspace, run_id: str) -> DriveResult:
    extra = ws.manifest(runs.KIND, run_id).extra
    saved = runs.read_config(ws.path(runs.KIND, run_id))
    return DriveResult(
        run_id=run_id,
        path=ws.path(runs.KIND, run_id),
        cache_hit=True,
        teacher=saved["teacher"],
        inputs=TrainInputs(**saved["inputs"]),
        config=drive_config_from_dict(saved["drive"]),
        best_epoch=extra["best_epoch"],
        epochs=extra["epochs"],
        resumed_from=extra["epochs"],
        summary=extra["summary"],
        dependability=extra["dependability"],
        attack=extra.get("attack_objective", []),
    )


def build_student(trained: dcg.TrainedModel, config: DriveConfig) -> DCGModel:
    """A trainable copy of the teacher's checkpoint with the adapter added (seeded init)."""
    student = model_from_checkpoint(trained.checkpoint).to(trained.model.g.text.device)
    torch.manual_seed(config.optim.seed)
    if config.adapter_hidden:
        student.add_adapter(config.adapter_hidden)
    return student.train()


def train_drive(
    ws: Workspace,
    *,
    from_run: str = LATEST,
    preset: str = "paper",
    config: DriveConfig | None = None,
    name: str | None = None,
) -> DriveResult:
    """Fine-tune DRIVE from a finished DCG run and publish it; see the module docstring.

    config: the settings (default: the preset's). The same teacher and settings give the same
    run id: a finished run is a cache hit, an interrupted one continues from its last epoch.
    """
    if name is not None:
        check_name(name)
    if config is None:
        if preset not in PRESETS:
            raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, not {preset!r}")
        config = PRESETS[preset]
    teacher_id = resolve_teacher(ws, from_run)
    trained = dcg.load_trained(ws, teacher_id, device=config.optim.device)
    config = config.validate(trained.model.spec.concepts)
    inputs = trained.inputs
    run_id = runs.run_id(STAGE, {**inputs.ids(), "teacher": teacher_id}, config.id_params())
    return dcg.cached_or_trained(
        ws, run_id, name, _finished, lambda: _train(ws, run_id, trained, config)
    )


def _views(ws: Workspace, trained: dcg.TrainedModel, config: DriveConfig, train, val):
    if config.pgd_space == "embedding":
        return EmbeddingView(), EmbeddingView(), None
    clip = load_view_clip(trained.inputs, ws, config.optim.device, config.finetune_clip)
    tower = image_tower(clip) if config.finetune_clip else None
    return (
        pixel_view(ws, trained.inputs, train, clip),
        pixel_view(ws, trained.inputs, val, clip),
        tower,
    )


def _train(ws: Workspace, run_id: str, trained: dcg.TrainedModel, config: DriveConfig):
    """Fine-tune the student from the teacher run and publish the run (resumes if interrupted)."""
    if config.optim.num_threads:
        torch.set_num_threads(config.optim.num_threads)
    device = resolve_device(config.optim.device)
    inputs = trained.inputs
    max_steps = trained.model.spec.max_steps
    train = dcg.load_data(ws, inputs, TRAIN, max_steps)
    val = dcg.load_data(ws, inputs, VALIDATION, max_steps)
    teacher = trained.model.frozen_copy()
    student = build_student(trained, config)
    train_view, val_view, tower = _views(ws, trained, config, train, val)
    if tower is not None:
        student.add_module(CLIP_TOWER, tower)  # its weights train and travel in checkpoints
    weights = {
        **trained.config.loss_weights,
        **{t: config.weight(t) for t in config.active},
    }
    meta = _run_meta(run_id, trained, config)
    teacher_extra = ws.manifest(runs.KIND, trained.run_id).extra
    with ws.publishing(
        runs.KIND,
        run_id,
        inputs={**inputs.ids(), "teacher": trained.run_id},
        parameters={"stage": STAGE, **config.id_params()},
        schema_version=runs.SCHEMA_VERSION,
    ) as (staging, manifest):
        runs.write_config(staging, {**meta, "model": student.spec.to_dict()})
        outcome = fit(
            student,
            train,
            val,
            config.optim,
            staging,
            device=device,
            meta=meta,
            loss_fn=DriveLoss(teacher, config, train_view),
            weights=weights,
            epoch_metrics=EpochMetrics(teacher, val, val_view, config, weights),
        )
        best = load_checkpoint(staging / runs.BEST_CHECKPOINT, device)
        student.load_state_dict(best["model"])
        summary = _summary(outcome.history, outcome.best_epoch, teacher_extra["summary"])
        dependability = dependability_summary(ws, inputs, student, teacher, val, val_view, config)
        manifest.extra = _manifest_extra(trained, outcome, summary, dependability)
    return DriveResult(
        run_id=run_id,
        path=ws.path(runs.KIND, run_id),
        cache_hit=False,
        teacher=trained.run_id,
        inputs=inputs,
        config=config,
        best_epoch=outcome.best_epoch,
        epochs=outcome.epochs_done,
        resumed_from=outcome.resumed_from,
        summary=summary,
        dependability=dependability,
        attack=manifest.extra["attack_objective"],
    )


def _manifest_extra(trained: dcg.TrainedModel, outcome, summary: dict, dependability: dict):
    """What the run's manifest records beside its files: the best epoch and the figures."""
    return {
        "stage": STAGE,
        "teacher": trained.run_id,
        "best_epoch": outcome.best_epoch,
        "best_val_loss": outcome.best_val_loss,
        "selected_by": "val_loss",
        "epochs": outcome.epochs_done,
        "summary": summary,
        "dependability": dependability,
        "attack_objective": attack_objective(outcome.history),
        "clip": trained.inputs.clip,
        "clip_untrained": trained.inputs.clip_untrained,
    }


def _run_meta(run_id: str, trained: dcg.TrainedModel, config: DriveConfig) -> dict:
    """The run's config.json: DRIVE's settings over the teacher's, the teacher and the inputs."""
    teacher_config = trained.checkpoint.get("config") or {}
    return {
        "stage": STAGE,
        "run_id": run_id,
        "teacher": trained.run_id,
        "config": {**teacher_config, **config.id_params()},
        "drive": config.id_params(),
        "bottleneck_scale": BOTTLENECK_SCALE,
        "teacher_config": teacher_config,
        "inputs": trained.inputs.to_dict(),
    }


def attack_objective(history: list[dict]) -> list[dict]:
    """Per epoch, the training attack's objective at its start point and after its last step
    (means over the batches), so a user sees whether the attack does anything."""
    return [
        {"epoch": row["epoch"], "start": row["train_pgd_start"], "end": row["train_pgd_end"]}
        for row in history
        if "train_pgd_start" in row
    ]
