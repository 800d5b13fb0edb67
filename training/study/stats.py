"""The statistics of a study, as pure functions over per-seed figures.

A study repeats each run over seeds, so every cell of Table 1 and 2 is a small sample: its mean
and a two-sided 95 % interval from Student's t. DRIVE against DCG is a paired comparison (the
DRIVE run of a seed starts from that seed's DCG): the per-seed difference and a percentile
bootstrap interval of its mean (seeded, 10k resamples by default, so a report is reproducible).
The relative instability reduction compares 1 - V_k (the share of top-k concepts that changed)
between the two models, and the MAE ratio compares their errors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import UsageError

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
# Student's t at 0.975 for 1..30 degrees of freedom (no scipy in the project); beyond 30 the
# Cornish-Fisher expansion around the normal quantile is exact to 1e-4.
_T975 = (
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
    2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
    2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
)  # fmt: skip
_Z975 = 1.959964
MAX_DIGITS = 8  # the most decimals a cell is printed with


@dataclass(frozen=True)
class Interval:
    """A mean with its 95 % interval and the sample size (low = high = mean for one value)."""

    mean: float
    low: float
    high: float
    n: int

    def excludes_zero(self) -> bool:
        """Whether the interval lies wholly on one side of 0 (a difference it supports)."""
        return self.n > 1 and (self.low > 0 or self.high < 0)

    def text(self, digits: int = 3) -> str:
        """'mean [low, high]' as the report prints a cell."""
        if not math.isfinite(self.mean):
            return "n/a"
        nearest = min(abs(self.low), abs(self.high))
        if self.excludes_zero() and 0 < nearest < 0.5 * 10**-digits:
            # more digits, so that an interval that excludes 0 is not printed as [-0.000, -0.000]
            digits = min(MAX_DIGITS, 1 - math.floor(math.log10(nearest)))
        return f"{self.mean:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def t_quantile_975(df: int) -> float:
    """Student's t quantile at 0.975 for df degrees of freedom (df >= 1)."""
    if df < 1:
        raise UsageError(f"a t interval needs at least 2 values, got {df + 1}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def _finite(values: Sequence[float]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    return array[np.isfinite(array)]


def mean_interval(values: Sequence[float]) -> Interval:
    """Mean over seeds and its t-based 95 % interval; non-finite values are left out."""
    array = _finite(values)
    n = len(array)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(array.mean())
    if n == 1:
        return Interval(mean, mean, mean, 1)
    half = t_quantile_975(n - 1) * float(array.std(ddof=1)) / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


def paired_differences(treated: Sequence[float], control: Sequence[float]) -> np.ndarray:
    """treated - control per seed; both in the same seed order and of the same length."""
    a, b = np.asarray(treated, np.float64), np.asarray(control, np.float64)
    if a.shape != b.shape:
        raise UsageError(f"a paired difference needs equal samples, got {len(a)} and {len(b)}")
    diff = a - b
    return diff[np.isfinite(diff)]


def bootstrap_interval(
    sample: Sequence[float],
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> Interval:
    """Percentile bootstrap 95 % interval of the sample's mean (seeded: reproducible)."""
    if resamples < 1:
        raise UsageError(f"bootstrap resamples must be at least 1, not {resamples}")
    array = _finite(sample)
    n = len(array)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n, size=(resamples, n))
    means = array[picks].mean(axis=1)
    tail = (1 - CONFIDENCE) / 2 * 100
    low, high = np.percentile(means, [tail, 100 - tail])
    return Interval(float(array.mean()), float(low), float(high), n)


def instability_reduction(v_treated: float, v_control: float) -> float:
    """Relative reduction of instability, 1 - (1 - V_treated) / (1 - V_control).

    1 - V_k is the share of top-k concepts that changed; 1 means DRIVE removed all of DCG's
    instability, 0 none, negative that it made it worse; NaN when DCG had none to remove.
    """
    control = 1.0 - v_control
    if not math.isfinite(control) or control <= 0 or not math.isfinite(v_treated):
        return math.nan
    return 1.0 - (1.0 - v_treated) / control


def mae_ratio(mae_treated: float, mae_control: float) -> float:
    """MAE of the treated model over the control's (below 1: the treated model errs less)."""
    if not (math.isfinite(mae_treated) and math.isfinite(mae_control)) or mae_control <= 0:
        return math.nan
    return mae_treated / mae_control
