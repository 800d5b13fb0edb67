"""`pipeline train`: DCG pretraining (`--stage dcg`), then DRIVE fine-tuning from it.

Every default shown comes from the library: the paper preset's DCG and DRIVE dataclasses and
training.stages.RUN_DEFAULTS. Only the options given on the command line are passed on, so a
`--preset` or a `--config` file sets the rest (the command line wins over both).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

import typer

from pipeline.cli.app import app
from pipeline.cli.common import (
    DATA_PANEL,
    DRIVE_PANEL,
    MODEL_PANEL,
    OPTIMISER_PANEL,
    OUTPUT_PANEL,
    PGD_PANEL,
    given_options,
    handles_errors,
    out_console,
    workspace_of,
)
from training.dcg.config import (
    ATTENTION,
    DCG_OPTIM,
    PRESETS,
    TASKS,
    TELEMETRY,
    TELEMETRY_PATHS,
    DCGConfig,
)
from training.drive.config import (
    CONCEPT_SCALES,
    DIVERGENCES,
    DRIVE_OPTIM,
    INITS,
    SPACES,
    DriveConfig,
)
from training.settings import RUN_DEFAULTS, RUN_FIELDS, STAGES

if TYPE_CHECKING:
    from training.dcg.train import RunResult

DCG = DCGConfig()
DRIVE = DriveConfig()
# Options that are neither run fields nor settings, and option -> setting name where they differ.
NOT_SETTINGS = ("config", "resume", "name")
SETTING_NAMES = {"threads": "num_threads"}


def _optim_help(text: str, name: str) -> str:
    """Help for an optimiser option, with DCG's and DRIVE's defaults when they differ."""
    dcg, drive = getattr(DCG_OPTIM, name), getattr(DRIVE_OPTIM, name)
    return f"{text} (default: DCG {dcg}, DRIVE {drive})" if dcg != drive else text


def _optim_default(name: str):
    """An optimiser option's default: the stages' shared default, or None when they differ."""
    dcg, drive = getattr(DCG_OPTIM, name), getattr(DRIVE_OPTIM, name)
    return dcg if dcg == drive else None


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
    out_console.print(
        "validation      model MAE   train-mean MAE   RMSE   mean error", highlight=False
    )
    for name, row in result.summary.items():
        out_console.print(
            f"{name:<14} {row['val_mae']:>10.3f} {row['baseline_mae']:>16.3f} "
            f"{row['val_rmse']:>8.3f} {row['val_mean_error']:>10.3f}",
            highlight=False,
        )


def print_lines(lines: list[str]) -> None:
    """Print lines as they are (no markup, no highlighting)."""
    for line in lines:
        out_console.print(line, highlight=False)


def _opt(default, help: str, panel: str, *names: str):
    """A typer option in a help panel (a shorthand: the command declares 40 of them)."""
    return typer.Option(default, *names, help=help, rich_help_panel=panel)


@app.command("train")
@handles_errors
def train_command(
    ctx: typer.Context,
    config: Path | None = _opt(None, "TOML or JSON settings, or a run's config.json.", DATA_PANEL),
    stage: Literal[STAGES] = _opt(
        RUN_DEFAULTS["stage"], "all: DCG, then DRIVE from it.", DATA_PANEL
    ),
    dataset: str | None = _opt(
        None, "Dataset id or name (default: the embeddings' one).", DATA_PANEL
    ),
    embeddings: str | None = _opt(None, "Image cache (default: the dataset's newest).", DATA_PANEL),
    concepts: str = _opt(
        RUN_DEFAULTS["concepts"], "Concept set (or its text cache id).", DATA_PANEL
    ),
    from_run: str = _opt(
        RUN_DEFAULTS["from_run"], "DRIVE: the DCG run to start from.", DATA_PANEL, "--from"
    ),
    resume: str | None = _opt(None, "Continue an interrupted DCG run by id.", DATA_PANEL),
    preset: str = _opt(RUN_DEFAULTS["preset"], f"{' | '.join(PRESETS)}.", MODEL_PANEL),
    task: Literal[tuple(TASKS)] = _opt(DCG.task, "What the heads predict.", MODEL_PANEL),
    telemetry: Literal[TELEMETRY] = _opt(
        DCG.telemetry, "previous: the last step's telemetry as input (DCG).", MODEL_PANEL
    ),
    telemetry_path: Literal[TELEMETRY_PATHS] = _opt(
        DCG.telemetry_path,
        "shared: under the concepts' input LayerNorm (the paper's); separate: its own path, "
        "heads predict a correction to the previous value (a departure).",
        MODEL_PANEL,
    ),
    attention: Literal[ATTENTION] = _opt(
        DCG.attention, "auto: causal when telemetry is previous.", MODEL_PANEL
    ),
    window: int = _opt(DCG.window, "Sliding window (8: 4 each side).", MODEL_PANEL),
    d_model: int | None = _opt(DCG.d_model, "Project inputs to this width (0: none).", MODEL_PANEL),
    heads: int = _opt(DCG.heads, "Attention heads.", MODEL_PANEL),
    layers: int = _opt(DCG.layers, "Encoder layers.", MODEL_PANEL),
    ffn: int = _opt(DCG.ffn, "Encoder FFN width.", MODEL_PANEL),
    dropout: float = _opt(DCG.dropout, "Encoder dropout.", MODEL_PANEL),
    head_hidden: int = _opt(DCG.head_hidden, "Hidden width of each task head.", MODEL_PANEL),
    head_dropout: float = _opt(DCG.head_dropout, "Dropout in the task heads.", MODEL_PANEL),
    max_steps: int = _opt(
        DCG.max_steps, "Longest sequence (4 fps steps) a segment gives.", MODEL_PANEL
    ),
    angle_weight: float = _opt(DCG.angle_weight, "Multitask weight of angle RMSE.", MODEL_PANEL),
    distance_weight: float = _opt(
        DCG.distance_weight, "Multitask weight of distance.", MODEL_PANEL
    ),
    lr: float = _opt(
        _optim_default("lr"), _optim_help("Adam learning rate.", "lr"), OPTIMISER_PANEL
    ),
    weight_decay: float = _opt(
        _optim_default("weight_decay"),
        _optim_help("Adam weight decay.", "weight_decay"),
        OPTIMISER_PANEL,
    ),
    batch_size: int = _opt(
        _optim_default("batch_size"),
        _optim_help("Segments per batch.", "batch_size"),
        OPTIMISER_PANEL,
    ),
    epochs: int | None = _opt(
        _optim_default("epochs"), _optim_help("Epochs.", "epochs"), OPTIMISER_PANEL
    ),
    seed: int = _opt(
        _optim_default("seed"),
        _optim_help("Seed (init, shuffling, dropout).", "seed"),
        OPTIMISER_PANEL,
    ),
    device: str = _opt(
        _optim_default("device"),
        _optim_help("auto | cpu | cuda | cuda:N.", "device"),
        OPTIMISER_PANEL,
    ),
    threads: int | None = _opt(
        _optim_default("num_threads"),
        _optim_help("CPU threads for torch.", "num_threads"),
        OPTIMISER_PANEL,
    ),
    patience: int | None = _opt(
        _optim_default("patience"),
        _optim_help("Stop after this many epochs without a better val loss.", "patience"),
        OPTIMISER_PANEL,
    ),
    losses: str = _opt(",".join(DRIVE.losses), "ci,si,co,so, any subset, or none.", DRIVE_PANEL),
    k1: int = _opt(DRIVE.k1, "Top-k of Ci (teacher vs student).", DRIVE_PANEL),
    k2: int = _opt(DRIVE.k2, "Top-k of Si (clean vs perturbed).", DRIVE_PANEL),
    lambda_ci: float = _opt(DRIVE.lambda_ci, "Weight of Ci.", DRIVE_PANEL),
    lambda_si: float = _opt(DRIVE.lambda_si, "Weight of Si.", DRIVE_PANEL),
    lambda_co: float = _opt(DRIVE.lambda_co, "Weight of Co.", DRIVE_PANEL),
    lambda_so: float = _opt(DRIVE.lambda_so, "Weight of So.", DRIVE_PANEL),
    divergence: Literal[DIVERGENCES] = _opt(DRIVE.divergence, "Co/So divergence.", DRIVE_PANEL),
    concept_scale: Literal[CONCEPT_SCALES] = _opt(
        DRIVE.concept_scale,
        "Ci/Si on the paper's cos(image, statement) (cos) or DCG's 100 x cos (logit).",
        DRIVE_PANEL,
    ),
    adapter_hidden: int = _opt(DRIVE.adapter_hidden, "Adapter width (0: none).", DRIVE_PANEL),
    finetune_clip: bool = _opt(
        DRIVE.finetune_clip,
        "Also train CLIP's image tower.",
        DRIVE_PANEL,
        "--finetune-clip/--no-finetune-clip",
    ),
    pgd_steps: int = _opt(DRIVE.pgd_steps, "PGD steps.", PGD_PANEL),
    pgd_alpha: float = _opt(DRIVE.pgd_alpha, "PGD step size.", PGD_PANEL),
    pgd_eps: float = _opt(DRIVE.pgd_eps, "PGD ball radius.", PGD_PANEL),
    pgd_space: Literal[SPACES] = _opt(
        DRIVE.pgd_space, "pixel (the paper's) | embedding (demo, CPU runs).", PGD_PANEL
    ),
    pgd_norm: str | None = _opt(DRIVE.pgd_norm, "l2 | linf (default by space).", PGD_PANEL),
    pgd_init: Literal[INITS] = _opt(DRIVE.pgd_init, "PGD start.", PGD_PANEL),
    pgd_step: str | None = _opt(
        DRIVE.pgd_step,
        "paper (one perturbation per batch, raw gradient) | sign | l2 (default by norm).",
        PGD_PANEL,
    ),
    name: str | None = _opt(
        None, "Alias for the run (all: DRIVE's gets NAME-drive).", OUTPUT_PANEL
    ),
) -> None:
    """Train DCG on cached CLIP features and DRIVE from it; prints the run ids.

    Defaults shown are the paper preset's; --preset and --config FILE set others, and the
    options given here override both. Optimiser options apply to every stage that runs.
    \f
    Long only because typer declares each option in the signature; the body sorts and forwards.
    """
    given = given_options(ctx, {k: v for k, v in locals().items() if k != "ctx"})
    from training.stages import train  # torch loads only when a command trains

    run = {k: given.pop(k) for k in RUN_FIELDS if k in given}
    settings = {SETTING_NAMES.get(k, k): v for k, v in given.items() if k not in NOT_SETTINGS}
    outcome = train(
        workspace_of(ctx),
        **run,
        config_file=config,
        settings=settings,
        resume=resume,
        name=name,
    )
    if outcome.dcg is not None:
        print_run(outcome.dcg)
    if outcome.drive is not None:
        print_lines(outcome.drive.lines())
