"""Regression metrics in raw units, over the frames whose target is known.

`mean_error` is the mean signed error (prediction - target) and `abs_mean_error` its absolute
value, the figure DCG published as "MAE" (one name per meaning, everywhere).
"""

from __future__ import annotations

import numpy as np


def regression_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """MAE, RMSE, mean_error, abs_mean_error and frame count where target is finite (NaN
    metrics when none is)."""
    mask = np.isfinite(target)
    if not mask.any():
        nan = float("nan")
        return {"mae": nan, "rmse": nan, "mean_error": nan, "abs_mean_error": nan, "frames": 0}
    err = pred[mask].astype(np.float64) - target[mask].astype(np.float64)
    return {
        "mae": float(np.abs(err).mean()),
        "rmse": float(np.sqrt((err**2).mean())),
        "mean_error": float(err.mean()),
        "abs_mean_error": float(abs(err.mean())),
        "frames": int(mask.sum()),
    }


def constant_metrics(value: float, target: np.ndarray) -> dict[str, float]:
    """The metrics of predicting one constant everywhere (the train-mean baseline)."""
    return regression_metrics(np.full(target.shape, value, dtype=np.float64), target)
