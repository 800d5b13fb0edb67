"""`pipeline train`: DCG pretraining (`--stage dcg`), then DRIVE fine-tuning from it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import typer

from pipeline.cli.app import app
from pipeline.cli.common import handles_errors, out_console, workspace_of
from pipeline.core.errors import UsageError
from training.dcg.config import PRESETS, preset_config

if TYPE_CHECKING:
    from training.dcg.train import RunResult

STAGES = ("all", "dcg", "drive")


def print_run(result: RunResult) -> None:
    """The run id, where it is, and validation MAE against the train-mean baseline."""
    state = "cache hit" if result.cache_hit else "trained"
    if result.resumed_from and not result.cache_hit:
        state = f"resumed from epoch {result.resumed_from} and trained"
    out_console.print(f"{state}: run {result.run_id} (dcg)", highlight=False)
    out_console.print(f"path: {result.path}", highlight=False)
    inputs = result.inputs
    out_console.print(
        f"inputs: dataset {inputs.dataset}, embeddings {inputs.embeddings} ({inputs.clip}"
        f"{', untrained' if inputs.clip_untrained else ''}), concepts {inputs.concepts}",
        highlight=False,
    )
    out_console.print(f"best epoch {result.best_epoch} of {result.epochs}", highlight=False)
    out_console.print("validation      model MAE   train-mean MAE   RMSE     bias", highlight=False)
    for name, row in result.summary.items():
        out_console.print(
            f"{name:<14} {row['val_mae']:>10.3f} {row['baseline_mae']:>16.3f} "
            f"{row['val_rmse']:>8.3f} {row['val_bias']:>8.3f}",
            highlight=False,
        )


def print_lines(lines: list[str]) -> None:
    for line in lines:
        out_console.print(line, highlight=False)


@app.command("train")
@handles_errors
def train_command(
    ctx: typer.Context,
    stage: str = typer.Option("all", help="all (DCG then DRIVE) | dcg | drive."),
    dataset: str | None = typer.Option(None, help="Dataset id or name [the embeddings' one]."),
    embeddings: str | None = typer.Option(None, help="Image cache [newest of the dataset]."),
    concepts: str = typer.Option("base", help="Concept set (or its text cache id)."),
    preset: str = typer.Option("paper", help=f"{' | '.join(PRESETS)}."),
    task: str | None = typer.Option(None, help="angle | distance | multitask."),
    telemetry: str | None = typer.Option(None, help="previous (DCG) | none."),
    attention: str | None = typer.Option(None, help="auto | causal | bidirectional."),
    window: int | None = typer.Option(None, help="Sliding window (8: 4 each side)."),
    d_model: int | None = typer.Option(None, help="Project inputs to this width (0: none)."),
    heads: int | None = typer.Option(None, help="Attention heads."),
    layers: int | None = typer.Option(None, help="Encoder layers."),
    ffn: int | None = typer.Option(None, help="Encoder FFN width."),
    dropout: float | None = typer.Option(None, help="Encoder dropout."),
    angle_weight: float | None = typer.Option(None, help="Multitask weight of angle RMSE."),
    distance_weight: float | None = typer.Option(None, help="Multitask weight of distance."),
    lr: float | None = typer.Option(None, help="Adam learning rate."),
    weight_decay: float | None = typer.Option(None, help="Adam weight decay."),
    batch_size: int | None = typer.Option(None, help="Segments per batch."),
    epochs: int | None = typer.Option(None, help="Epochs."),
    seed: int | None = typer.Option(None, help="Seed (init, shuffling, dropout)."),
    device: str | None = typer.Option(None, help="cpu | cuda | auto [cpu]."),
    threads: int | None = typer.Option(None, help="CPU threads for torch."),
    resume: str | None = typer.Option(None, help="Continue an interrupted run by id."),
    from_run: str = typer.Option("latest", "--from", help="DRIVE: the DCG run to start from."),
    losses: str | None = typer.Option(None, help="DRIVE: ci,si,co,so, any subset, or none."),
    k1: int | None = typer.Option(None, help="DRIVE: top-k of Ci (teacher vs student)."),
    k2: int | None = typer.Option(None, help="DRIVE: top-k of Si (clean vs perturbed)."),
    lambda_ci: float | None = typer.Option(None, help="DRIVE: weight of Ci [1e2]."),
    lambda_si: float | None = typer.Option(None, help="DRIVE: weight of Si [1e2]."),
    lambda_co: float | None = typer.Option(None, help="DRIVE: weight of Co [1e-2]."),
    lambda_so: float | None = typer.Option(None, help="DRIVE: weight of So [1e-2]."),
    divergence: str | None = typer.Option(None, help="DRIVE: Co/So divergence, l1 | mse."),
    adapter_hidden: int | None = typer.Option(None, help="DRIVE: adapter width (0: none)."),
    finetune_clip: bool | None = typer.Option(
        None, "--finetune-clip/--no-finetune-clip", help="DRIVE: also train CLIP's image tower."
    ),
    pgd_steps: int | None = typer.Option(None, help="DRIVE: PGD steps [5]."),
    pgd_alpha: float | None = typer.Option(None, help="DRIVE: PGD step size [0.001]."),
    pgd_eps: float | None = typer.Option(None, help="DRIVE: PGD ball radius [0.08]."),
    pgd_space: str | None = typer.Option(None, help="DRIVE: embedding | pixel."),
    pgd_norm: str | None = typer.Option(None, help="DRIVE: l2 | linf (default by space)."),
    pgd_init: str | None = typer.Option(None, help="DRIVE: PGD start, random | zero."),
    name: str | None = typer.Option(None, help="Alias for the run (all: DRIVE's gets -drive)."),
) -> None:
    """Train DCG on cached CLIP features and DRIVE from it; prints the run ids.

    --lr, --weight-decay, --batch-size, --epochs, --seed, --device and --threads apply to
    every stage that runs.
    """
    if stage not in STAGES:
        raise UsageError(f"--stage must be one of {', '.join(STAGES)}, not {stage!r}")
    if resume and stage == "drive":
        raise UsageError(
            "--resume continues a DCG run; an interrupted DRIVE run resumes when you rerun the "
            "same train --stage drive command"
        )
    ws = workspace_of(ctx)
    shared = {
        "lr": lr,
        "weight_decay": weight_decay,
        "batch_size": batch_size,
        "epochs": epochs,
        "seed": seed,
        "device": device,
        "num_threads": threads,
    }
    drive = None
    if stage != "dcg":
        from training.drive.config import drive_config  # torch loads only when a command trains

        drive = drive_config(
            preset,
            losses=losses,
            k1=k1,
            k2=k2,
            lambda_ci=lambda_ci,
            lambda_si=lambda_si,
            lambda_co=lambda_co,
            lambda_so=lambda_so,
            divergence=divergence,
            adapter_hidden=adapter_hidden,
            finetune_clip=finetune_clip,
            pgd_steps=pgd_steps,
            pgd_alpha=pgd_alpha,
            pgd_eps=pgd_eps,
            pgd_space=pgd_space,
            pgd_norm=pgd_norm,
            pgd_init=pgd_init,
            **shared,
        )
    if stage == "drive":
        from training.drive.train import train_drive

        print_lines(train_drive(ws, from_run=from_run, config=drive, name=name).lines())
        return
    config = preset_config(
        preset,
        task=task,
        telemetry=telemetry,
        attention=attention,
        window=window,
        d_model=d_model,
        heads=heads,
        layers=layers,
        ffn=ffn,
        dropout=dropout,
        angle_weight=angle_weight,
        distance_weight=distance_weight,
        **shared,
    )
    from training.dcg.train import train_dcg  # torch loads only when a command trains

    result = train_dcg(
        ws,
        dataset=dataset,
        embeddings=embeddings,
        concepts=concepts,
        config=config,
        resume=resume,
        name=name,
    )
    print_run(result)
    if stage == "all":
        from training.drive.train import train_drive

        drive_name = f"{name}-drive" if name else None
        print_lines(train_drive(ws, from_run=result.run_id, config=drive, name=drive_name).lines())
