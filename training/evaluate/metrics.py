"""Evaluation metrics: per-task error figures with counts, and top-k concept overlap.

`abs_mean_error` is |mean(prediction - target)|, the figure DCG published as "MAE";
`mean_error` keeps its sign. Frames without a target (no lead, undecodable image)
are left out, and `n` counts the frames that entered each figure.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.errors import UsageError
from training.metrics import regression_metrics


def error_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """mae, mean_error, abs_mean_error, rmse and n over the frames with a target."""
    found = regression_metrics(pred, target)
    return {
        "mae": found["mae"],
        "mean_error": found["mean_error"],
        "abs_mean_error": found["abs_mean_error"],
        "rmse": found["rmse"],
        "n": found["frames"],
    }


def check_k(ks: tuple[int, ...], concepts: int) -> None:
    """Refuse a k below 1 or above the number of concepts."""
    bad = [k for k in ks if not 1 <= k <= concepts]
    if bad:
        raise UsageError(f"--k {bad[0]} is outside 1..{concepts} (the concept set's size)")


def topk_indices(scores: np.ndarray, k: int) -> np.ndarray:
    """The indices of each row's k highest scores, highest first; ties go to the lower index."""
    order = np.argsort(-scores, axis=1, kind="stable")
    return order[:, :k]


def topk_overlap(a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
    """V_k per frame: |T_k(a) & T_k(b)| / k for concept vectors a, b of shape [n, concepts]."""
    if a.shape != b.shape:
        raise ValueError(f"concept vectors differ in shape: {a.shape} vs {b.shape}")
    rows = np.arange(len(a))[:, None]
    member = np.zeros(a.shape, dtype=bool)
    member[rows, topk_indices(a, k)] = True
    return member[rows, topk_indices(b, k)].sum(axis=1) / k


def mean_overlap(a: np.ndarray, b: np.ndarray, k: int, keep: np.ndarray) -> tuple[float, int]:
    """V_k averaged over the frames in `keep`, and how many frames that was."""
    n = int(keep.sum())
    if not n:
        return float("nan"), 0
    return float(topk_overlap(a[keep], b[keep], k).mean()), n
