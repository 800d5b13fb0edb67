"""Regression metrics in raw units, over the frames whose target is known.

`bias` is the mean signed error (prediction - target): what DCG published as "MAE" was the
absolute value of this mean, so `abs(bias)` reproduces their figure.
"""

from __future__ import annotations

import numpy as np


def regression_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """MAE, RMSE, bias and frame count where target is finite (NaN metrics when none is)."""
    mask = np.isfinite(target)
    if not mask.any():
        return {"mae": float("nan"), "rmse": float("nan"), "bias": float("nan"), "frames": 0}
    err = pred[mask].astype(np.float64) - target[mask].astype(np.float64)
    return {
        "mae": float(np.abs(err).mean()),
        "rmse": float(np.sqrt((err**2).mean())),
        "bias": float(err.mean()),
        "frames": int(mask.sum()),
    }


def constant_metrics(value: float, target: np.ndarray) -> dict[str, float]:
    """The metrics of predicting one constant everywhere (the train-mean baseline)."""
    return regression_metrics(np.full(target.shape, value, dtype=np.float64), target)
