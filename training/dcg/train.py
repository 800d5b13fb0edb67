"""DCG pretraining on cached features: `train_dcg`, and loading a trained run back.

A run's id is the content id over its input ids, its hyperparameters and seed (runs.run_id),
so the same inputs and seed give the same id: a finished run is a cache hit, and an
interrupted one (same call again, or `resume=RUN`) continues from its last finished epoch.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import torch

from pipeline.core.devices import resolve_device
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace, check_name, damaged
from training import runs
from training.checkpoints import load_checkpoint, model_from_checkpoint
from training.data import SplitData, load_split, signal_stats
from training.dcg.config import PRESETS, SEPARATE, DCGConfig, config_from_dict
from training.inputs import (
    TRAIN,
    VALIDATION,
    TrainInputs,
    dataset_path,
    resolve_inputs,
    split_images,
    text_embeddings,
)
from training.loop import fit
from training.model import DCGModel, ModelSpec
from training.predict import Predictions, predict

log = logging.getLogger(__name__)

STAGE = "dcg"
R = TypeVar("R")


@dataclass
class RunResult:
    """What train_dcg made or found, with the validation summary against the baseline."""

    run_id: str
    path: Path
    cache_hit: bool
    inputs: TrainInputs
    config: DCGConfig
    best_epoch: int
    epochs: int
    resumed_from: int
    summary: dict[str, dict[str, float]]


def model_spec(config: DCGConfig, concepts: int, embed_dim: int) -> ModelSpec:
    """The architecture a config asks for over k concepts of CLIP width d."""
    return ModelSpec(
        concepts=concepts,
        embed_dim=embed_dim,
        targets=config.targets,
        telemetry=config.telemetry == "previous",
        separate_telemetry=config.telemetry_path == SEPARATE,
        attention=config.attention_mode,
        window=config.window,
        d_model=config.d_model,
        heads=config.heads,
        layers=config.layers,
        ffn=config.ffn,
        dropout=config.dropout,
        head_hidden=config.head_hidden,
        head_dropout=config.head_dropout,
        max_steps=config.max_steps,
    ).check()


def load_data(ws: Workspace, inputs: TrainInputs, split: str, max_steps: int, sigma=None):
    """One split as SplitData over the memory-mapped cache (sigma: a noisy image variant)."""
    images, ok = split_images(ws, inputs, split, sigma)
    return load_split(dataset_path(ws, inputs), split, images, max_steps, ok)


def run_summary(history: list[dict], best_epoch: int, targets: tuple[str, ...]) -> dict:
    """Per head at the best epoch: validation MAE, RMSE, mean error, train-mean baseline MAE."""
    row = next(r for r in history if r["epoch"] == best_epoch)
    return {
        name: {
            "val_mae": row[f"val_{name}_mae"],
            "baseline_mae": row[f"baseline_{name}_mae"],
            "val_rmse": row[f"val_{name}_rmse"],
            "val_mean_error": row[f"val_{name}_mean_error"],
        }
        for name in targets
    }


@dataclass(frozen=True)
class SavedRun:
    """A run's config.json, with the inputs and DCG config it records rebuilt."""

    data: dict
    inputs: TrainInputs
    config: DCGConfig


def read_saved(run_dir: Path) -> SavedRun:
    """Read a run's config.json; one without usable inputs or config raises an InputDataError."""
    saved = runs.read_config(run_dir)
    try:
        return SavedRun(saved, TrainInputs(**saved["inputs"]), config_from_dict(saved["config"]))
    except (KeyError, TypeError, AttributeError, ValueError) as exc:
        problem = f"no usable inputs and config: {type(exc).__name__} {exc}"
        raise damaged(run_dir / runs.CONFIG_FILE, problem) from None


def _finished(ws: Workspace, run_id: str) -> RunResult:
    manifest = ws.manifest(runs.KIND, run_id)
    found = read_saved(ws.path(runs.KIND, run_id))
    extra = manifest.extra
    return RunResult(
        run_id=run_id,
        path=ws.path(runs.KIND, run_id),
        cache_hit=True,
        inputs=found.inputs,
        config=found.config,
        best_epoch=extra["best_epoch"],
        epochs=extra["epochs"],
        resumed_from=extra["epochs"],
        summary=extra["summary"],
    )


def train_dcg(
    ws: Workspace,
    *,
    dataset: str | None = None,
    embeddings: str | None = None,
    concepts: str = "base",
    config: DCGConfig | None = None,
    resume: str | None = None,
    name: str | None = None,
) -> RunResult:
    """Train DCG on cached features and publish the run; see the module docstring.

    resume: a run id (or prefix) to continue with its saved inputs and config (device and
    threads included, so the result matches an uninterrupted run); the other arguments are
    then ignored.
    """
    if name is not None:
        check_name(name)
    if resume is not None:
        found = runs.find_run(ws, resume)
        saved = read_saved(found.path)
        if saved.data.get("stage") != STAGE:
            raise UsageError(f"run {found.id} is a {saved.data.get('stage')} run, not {STAGE}")
        config = saved.config
        dataset, embeddings = saved.inputs.dataset, saved.inputs.embeddings
        concepts = saved.inputs.text_embeddings
    config = (config or PRESETS["paper"]).validate()
    inputs = resolve_inputs(ws, dataset=dataset, embeddings=embeddings, concepts=concepts)
    run_id = runs.run_id(STAGE, inputs.ids(), config.id_params())
    if resume is not None and run_id != found.id:
        raise InputDataError(f"run {found.id}'s inputs changed since it started; start a new run")
    return cached_or_trained(
        ws, run_id, name, _finished, lambda: _train(ws, run_id, inputs, config)
    )


def cached_or_trained(
    ws: Workspace,
    run_id: str,
    name: str | None,
    finished: Callable[[Workspace, str], R],
    train: Callable[[], R],
) -> R:
    """The finished run `run_id` (a cache hit) or train()'s new one; aliased as `name` if given."""
    if ws.exists(runs.KIND, run_id):
        log.info("cache hit: run %s", run_id)
        result = finished(ws, run_id)
    else:
        result = train()
    if name:
        ws.set_alias(runs.KIND, name, run_id)
    return result


@contextlib.contextmanager
def torch_threads(count: int | None) -> Iterator[None]:
    """Use `count` CPU threads inside the block (None: torch's default), then restore."""
    before = torch.get_num_threads()
    if count:
        torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train(ws: Workspace, run_id: str, inputs: TrainInputs, config: DCGConfig) -> RunResult:
    with torch_threads(config.optim.num_threads):
        return _train_here(ws, run_id, inputs, config)


def _train_here(ws: Workspace, run_id: str, inputs: TrainInputs, config: DCGConfig) -> RunResult:
    device = resolve_device(config.optim.device)
    train = load_data(ws, inputs, TRAIN, config.max_steps)
    val = load_data(ws, inputs, VALIDATION, config.max_steps)
    text = text_embeddings(ws, inputs.text_embeddings)
    spec = model_spec(config, text.shape[0], text.shape[1])
    if train.images.shape[1] != spec.embed_dim:
        raise InputDataError(
            f"image embeddings have width {train.images.shape[1]} but the concept set's text "
            f"embeddings {spec.embed_dim}; they must come from the same CLIP model"
        )
    meta = {
        "stage": STAGE,
        "run_id": run_id,
        "config": config.to_dict(),
        "inputs": inputs.to_dict(),
    }
    with ws.publishing(
        runs.KIND,
        run_id,
        inputs=inputs.ids(),
        parameters={"stage": STAGE, **config.id_params()},
        schema_version=runs.SCHEMA_VERSION,
    ) as (staging, manifest):
        runs.write_config(staging, {**meta, "model": spec.to_dict()})
        torch.manual_seed(config.optim.seed)
        model = build_model(spec, text, inputs.logit_scale, train).to(device)
        outcome = fit(
            model,
            train,
            val,
            config.optim,
            staging,
            device=device,
            meta=meta,
            weights=config.loss_weights,
        )
        summary = run_summary(outcome.history, outcome.best_epoch, spec.targets)
        manifest.extra = {
            "stage": STAGE,
            "best_epoch": outcome.best_epoch,
            "best_val_loss": outcome.best_val_loss,
            "epochs": outcome.epochs_done,
            "summary": summary,
            "clip": inputs.clip,
            "clip_untrained": inputs.clip_untrained,
        }
    return RunResult(
        run_id=run_id,
        path=ws.path(runs.KIND, run_id),
        cache_hit=False,
        inputs=inputs,
        config=config,
        best_epoch=outcome.best_epoch,
        epochs=outcome.epochs_done,
        resumed_from=outcome.resumed_from,
        summary=summary,
    )


def build_model(
    spec: ModelSpec, text: torch.Tensor, logit_scale: float, train: SplitData
) -> DCGModel:
    """A fresh model whose signal normalisation is the training split's mean and std."""
    model = DCGModel(spec, text, logit_scale)
    model.set_normalisation(*map(torch.from_numpy, signal_stats(train.signals)))
    return model


@dataclass
class TrainedModel:
    """A trained run loaded back: the model (eval mode), its config, inputs and checkpoint."""

    run_id: str
    model: DCGModel
    config: DCGConfig
    inputs: TrainInputs
    checkpoint: dict


def load_trained(
    ws: Workspace,
    run: str = "latest",
    *,
    concepts: str | None = None,
    checkpoint: str = runs.BEST_CHECKPOINT,
    device: str = "cpu",
) -> TrainedModel:
    """The model of a finished run (DCG, or DRIVE: same layout), best checkpoint, eval mode.

    concepts: another concept set (or text cache) to score with, e.g. a P2 perturbation; it
    must have the training set's size and come from the same CLIP model as the run.
    """
    found = runs.find_run(ws, run)
    if not found.finished:
        raise UsageError(f"run {found.id} has not finished; resume it with --resume {found.id}")
    saved = read_saved(found.path)
    payload = load_checkpoint(found.path / checkpoint, resolve_device(device))
    text = None
    if concepts is not None:
        other = resolve_inputs(ws, embeddings=saved.inputs.embeddings, concepts=concepts)
        text = text_embeddings(ws, other.text_embeddings)
    model = model_from_checkpoint(payload, text).to(resolve_device(device))
    return TrainedModel(found.id, model, saved.config, saved.inputs, payload)


def predict_split(
    ws: Workspace,
    trained: TrainedModel,
    split: str = "test",
    *,
    sigma: float | None = None,
    concepts: bool = False,
    batch_size: int = 4,
) -> Predictions:
    """Run a trained model over a split of its dataset (sigma: a noisy image cache variant)."""
    data = load_data(ws, trained.inputs, split, trained.model.spec.max_steps, sigma)
    device = trained.model.g.text.device
    return predict(trained.model, data, batch_size=batch_size, device=device, concepts=concepts)
