"""The two baselines of a study's Table 1, scored on the same frames as the models.

`mean`: the training split's mean of each target, everywhere. `persistence`: the previous
step's true value within the segment, exactly what the telemetry input hands the model (the
first step of a segment, and a step after one without a lead, get the training mean, as the
model's normalised zero). Frames count where the model's are counted: a decoded image and a
known target.
"""

from __future__ import annotations

import numpy as np

from training.data import SplitData, signal_stats
from training.metrics import regression_metrics
from training.model import SIGNALS

MEAN, PERSISTENCE = "mean", "persistence"
BASELINES = (MEAN, PERSISTENCE)


def _targets(data: SplitData, i: int) -> np.ndarray:
    return np.where(data.image_ok, data.signals[:, i], np.nan)


def persistence_values(data: SplitData, i: int, fill: float) -> np.ndarray:
    """Per row the previous row's signal i within its segment; fill where there is none."""
    previous = np.full(data.rows, fill, dtype=np.float64)
    for start, length in zip(data.starts, data.lengths, strict=True):
        start, end = int(start), int(start + length)
        previous[start + 1 : end] = data.signals[start : end - 1, i]
    return np.where(np.isfinite(previous), previous, fill)


def baseline_metrics(
    train: SplitData, split: SplitData, targets: tuple[str, ...]
) -> dict[str, dict[str, dict[str, float]]]:
    """{baseline: {task: regression metrics}} on `split`, the mean taken over `train`."""
    means, _ = signal_stats(train.signals)
    out: dict[str, dict[str, dict[str, float]]] = {MEAN: {}, PERSISTENCE: {}}
    for name in targets:
        i = SIGNALS.index(name)
        target = _targets(split, i)
        mean = float(means[i])
        out[MEAN][name] = regression_metrics(np.full(split.rows, mean), target)
        out[PERSISTENCE][name] = regression_metrics(persistence_values(split, i, mean), target)
    return out
