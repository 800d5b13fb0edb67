"""The training loop: epochs, validation, best checkpoint, resumable state, metrics.parquet.

`fit` works for any stage whose loss is a dict of named terms: DCG passes `supervised_loss`;
a later stage passes its own `loss_fn(model, batch) -> {term: tensor}` and term weights. The
config needs lr, weight_decay, batch_size, epochs and seed. The shuffled order of an epoch
depends only on (seed, epoch), and the torch RNG state is checkpointed, so a resumed run
matches an uninterrupted one exactly on CPU.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipeline.core.errors import PipelineError
from pipeline.core.progress import progress_bar
from pipeline.core.tensorboard import write_epochs
from pipeline.core.workspace import atomic_path
from training.checkpoints import load_checkpoint, model_payload, save_checkpoint
from training.data import Batch, SplitData, batches, epoch_order
from training.losses import supervised_terms, weighted_sum
from training.metrics import constant_metrics
from training.model import SIGNALS, DCGModel
from training.optim import OptimConfig
from training.predict import predict
from training.runs import BEST_CHECKPOINT, LAST_CHECKPOINT, METRICS_FILE

log = logging.getLogger(__name__)

LossFn = Callable[[DCGModel, Batch], dict[str, torch.Tensor]]
EpochMetricsFn = Callable[[DCGModel, dict[str, Any]], dict[str, float]]


class TrainingDivergedError(PipelineError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


def supervised_loss(model: DCGModel, batch: Batch) -> dict[str, torch.Tensor]:
    """DCG's loss terms: per-head RMSE in normalised units, missing targets masked."""
    output = model(batch.images, batch.signals, batch.valid)
    return supervised_terms(output, model.normalise(batch.targets))


@dataclass
class FitOutcome:
    """How training went: the best epoch, its validation loss, and every epoch's metrics."""

    best_epoch: int = 0
    best_val_loss: float = math.inf
    history: list[dict] = field(default_factory=list)
    resumed_from: int = 0

    @property
    def epochs_done(self) -> int:
        return len(self.history)


def _diverged(what: str, run_dir: Path, done: int) -> TrainingDivergedError:
    kept = (
        f"the last good checkpoint (epoch {done}) is kept in {run_dir / LAST_CHECKPOINT}"
        if done
        else "no epoch had finished, so there is no checkpoint yet"
    )
    return TrainingDivergedError(
        f"{what}; {kept}; lower --lr or check the inputs for NaN or extreme values"
    )


def train_epoch(
    model: DCGModel,
    optimizer: torch.optim.Optimizer,
    data: SplitData,
    order: list[int],
    *,
    batch_size: int,
    loss_fn: LossFn,
    weights: dict[str, float],
    device: torch.device,
    epoch: int,
    run_dir: Path,
) -> dict[str, float]:
    """One pass over the training segments in the given order; mean of each term and the loss."""
    model.train()
    sums: dict[str, float] = {}
    total = math.ceil(len(order) / batch_size)
    for number, batch in enumerate(batches(data, batch_size, order), start=1):
        terms = loss_fn(model, batch.to(device))
        loss = weighted_sum(terms, weights)
        if not torch.isfinite(loss):
            what = f"loss is {loss.item()} at epoch {epoch}, batch {number} of {total}"
            raise _diverged(what, run_dir, epoch - 1)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        for name, value in {"loss": loss, **terms}.items():
            sums[name] = sums.get(name, 0.0) + float(value.detach())
    return {name: value / total for name, value in sums.items()}


def validation_metrics(
    model: DCGModel, data: SplitData, weights: dict[str, float], device: torch.device
) -> dict[str, float]:
    """Validation loss (weighted normalised RMSE over all frames) and raw-unit metrics."""
    predictions = predict(model, data, device=device)
    row: dict[str, float] = {}
    loss = 0.0
    for name, metrics in predictions.metrics().items():
        std = float(model.signal_std[SIGNALS.index(name)])
        loss += weights.get(name, 0.0) * metrics["rmse"] / std
        row.update({f"val_{name}_{key}": value for key, value in metrics.items()})
    return {"val_loss": loss, **row}


def baseline_metrics(model: DCGModel, data: SplitData) -> dict[str, float]:
    """MAE of predicting the training mean on this split, per head (the bar to beat)."""
    row = {}
    for name in model.spec.targets:
        i = SIGNALS.index(name)
        target = np.where(data.image_ok, data.signals[:, i], np.nan)
        row[f"baseline_{name}_mae"] = constant_metrics(float(model.signal_mean[i]), target)["mae"]
    return row


def write_metrics(run_dir: Path, history: list[dict]) -> None:
    """Rewrite metrics.parquet from the history (small: one row per epoch)."""
    with atomic_path(run_dir / METRICS_FILE) as tmp:
        pq.write_table(pa.Table.from_pylist(history), tmp)


def _restore(model, optimizer, run_dir: Path, device) -> FitOutcome:
    """Load last.pt if an earlier, interrupted call left one; else a fresh outcome."""
    path = run_dir / LAST_CHECKPOINT
    if not path.is_file():
        return FitOutcome()
    state = load_checkpoint(path, device)
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["rng"])
    epochs = len(state["history"])
    log.info("resuming from epoch %d (%s)", epochs, path)
    return FitOutcome(state["best_epoch"], state["best_val_loss"], state["history"], epochs)


def _save_last(run_dir: Path, model: DCGModel, optimizer, outcome: FitOutcome, meta: dict) -> None:
    """Save last.pt after an epoch: model, optimiser, RNG and history, all a resume needs."""
    row = outcome.history[-1]
    save_checkpoint(
        run_dir / LAST_CHECKPOINT,
        model_payload(
            model,
            epoch=row["epoch"],
            val_loss=row["val_loss"],
            optimizer=optimizer.state_dict(),
            rng=torch.get_rng_state(),
            history=outcome.history,
            best_epoch=outcome.best_epoch,
            best_val_loss=outcome.best_val_loss,
            **meta,
        ),
    )


def fit(
    model: DCGModel,
    train: SplitData,
    val: SplitData,
    optim: OptimConfig,
    run_dir: Path,
    *,
    device: torch.device,
    meta: dict[str, Any],
    loss_fn: LossFn = supervised_loss,
    weights: dict[str, float],
    epoch_metrics: EpochMetricsFn | None = None,
) -> FitOutcome:
    """Train for optim.epochs, resuming from run_dir's last.pt; keep the best by val loss.

    With optim.patience, stop once that many epochs passed without a better val loss.
    meta goes into every checkpoint (run id, stage, config, inputs). epoch_metrics(model, row)
    adds a stage's own entries to each epoch's row after validation.
    """
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trainable, lr=optim.lr, weight_decay=optim.weight_decay)
    outcome = _restore(model, optimizer, run_dir, device)
    baseline = baseline_metrics(model, val)
    with progress_bar(f"train {meta.get('stage', '')}", optim.epochs) as bar:
        bar.update(0, completed=outcome.epochs_done)
        for epoch in range(outcome.epochs_done + 1, optim.epochs + 1):
            started = time.perf_counter()
            order = epoch_order(len(train), optim.seed, epoch)
            terms = train_epoch(
                model,
                optimizer,
                train,
                order,
                batch_size=optim.batch_size,
                loss_fn=loss_fn,
                weights=weights,
                device=device,
                epoch=epoch,
                run_dir=run_dir,
            )
            row = {"epoch": epoch, **{f"train_{k}": v for k, v in terms.items()}}
            row.update(validation_metrics(model, val, weights, device))
            if not math.isfinite(row["val_loss"]):
                what = f"validation loss is {row['val_loss']} after epoch {epoch}"
                raise _diverged(what, run_dir, epoch - 1)
            if epoch_metrics is not None:
                row.update(epoch_metrics(model, row))
            best = row["val_loss"] < outcome.best_val_loss
            row.update(baseline, lr=optim.lr, seconds=time.perf_counter() - started, best=best)
            if best:
                outcome.best_epoch, outcome.best_val_loss = epoch, row["val_loss"]
                save_checkpoint(
                    run_dir / BEST_CHECKPOINT,
                    model_payload(model, epoch=epoch, val_loss=row["val_loss"], **meta),
                )
            outcome.history.append(row)
            write_metrics(run_dir, outcome.history)
            _save_last(run_dir, model, optimizer, outcome, meta)
            write_epochs(run_dir, [row])
            bar.update(0, completed=epoch, rate=f"val loss {row['val_loss']:.4f}")
            if optim.patience is not None and epoch - outcome.best_epoch >= optim.patience:
                log.info("early stop after epoch %d (best %d)", epoch, outcome.best_epoch)
                break
    return outcome
