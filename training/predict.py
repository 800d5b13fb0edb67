"""Run a model over a whole split: per-frame predictions (raw units), optionally concepts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch

from training.data import SplitData, batches
from training.metrics import regression_metrics
from training.model import SIGNALS, DCGModel

PREDICTION_PREFIX = "pred_"


@dataclass
class Predictions:
    """Row-aligned with the split: predictions and targets in raw units, NaN = no target."""

    split: str
    segment_ids: list[str]
    frame_index: np.ndarray
    values: dict[str, np.ndarray]
    targets: np.ndarray
    concepts: np.ndarray | None = None

    def target(self, name: str) -> np.ndarray:
        return self.targets[:, SIGNALS.index(name)]

    def metrics(self) -> dict[str, dict[str, float]]:
        """MAE, RMSE, mean_error, abs_mean_error and frame count per predicted target."""
        return {name: regression_metrics(v, self.target(name)) for name, v in self.values.items()}

    def table(self) -> pa.Table:
        """segment_id, frame_index, then pred_<target> and <target> per head."""
        columns = {"segment_id": self.segment_ids, "frame_index": self.frame_index}
        for name, values in self.values.items():
            columns[PREDICTION_PREFIX + name] = values
            columns[name] = self.target(name)
        return pa.table(columns)


@torch.no_grad()
def predict(
    model: DCGModel,
    data: SplitData,
    *,
    batch_size: int = 4,
    device: torch.device | str = "cpu",
    concepts: bool = False,
) -> Predictions:
    """Eval-mode predictions for every frame of the split, in dataset row order."""
    was_training = model.training
    model.eval()
    values = {name: np.full(data.rows, np.nan, np.float32) for name in model.spec.targets}
    targets = np.full((data.rows, len(SIGNALS)), np.nan, np.float32)
    concept_rows = np.zeros((data.rows, model.spec.concepts), np.float32) if concepts else None
    for batch in batches(data, batch_size):
        batch = batch.to(torch.device(device))
        output = model(batch.images, batch.signals, batch.valid)
        for row, index in enumerate(batch.indices):
            rows, steps = data.rows_of(index), int(data.lengths[index])
            for name, pred in output.predictions.items():
                values[name][rows] = model.denormalise(name, pred[row, :steps]).cpu().numpy()
            targets[rows] = batch.targets[row, :steps].cpu().numpy()
            if concept_rows is not None:
                concept_rows[rows] = output.concepts[row, :steps].cpu().numpy()
    model.train(was_training)
    return Predictions(
        data.split, data.segment_ids, data.frame_index, values, targets, concept_rows
    )
