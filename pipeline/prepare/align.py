"""Time alignment on the boot clock: the 4 fps frame grid, CAN interpolation and lead selection.

Pure numpy over arrays already loaded; anything that would shift or invent a signal raises a
SegmentDataError with a reason instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import SegmentDataError


def real_array(name: str, array: np.ndarray) -> np.ndarray:
    """An integer or float array as float64; strings, complex, bool or records are rejected.

    np.asarray(..., float64) would parse numeric strings and drop imaginary parts silently.
    """
    array = np.asarray(array)
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise SegmentDataError(
            "non_numeric_array", f"{name} has dtype {array.dtype}, not a real number type"
        )
    return array.astype(np.float64, copy=False)


def check_clock(name: str, t: np.ndarray) -> np.ndarray:
    """A 1-D, finite, non-decreasing time array, or a SegmentDataError saying which it is not."""
    t = real_array(name, t)
    if t.ndim != 1 or t.size == 0:
        raise SegmentDataError("empty_array", f"{name} is empty or not 1-D (shape {t.shape})")
    if not np.isfinite(t).all():
        raise SegmentDataError("nan_in_array", f"{name} holds NaN or inf")
    if np.any(np.diff(t) < 0):
        raise SegmentDataError("non_monotonic_time", f"{name} goes backwards")
    return t


def check_signal(name: str, t: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A CAN signal as (t, value) 1-D float arrays of equal length, finite throughout."""
    t = check_clock(f"{name}/t", t)
    value = real_array(f"{name}/value", value)
    if value.ndim == 2 and value.shape[1] == 1:
        value = value[:, 0]
    if value.ndim != 1 or value.shape[0] != t.shape[0]:
        raise SegmentDataError(
            "shape_mismatch", f"{name}/value has shape {value.shape} for {t.shape[0]} times"
        )
    if not np.isfinite(value).all():
        raise SegmentDataError("nan_in_array", f"{name}/value holds NaN or inf")
    return t, value


def frame_grid(frame_times: np.ndarray, fps: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the frames nearest each 1/fps step from the first frame time, and the grid.

    Grid points after the last frame (beyond half a video frame) are not kept.
    """
    t = frame_times
    grid = t[0] + np.arange(steps) / fps
    half_frame = 0.5 / layout.VIDEO_FPS
    grid = grid[grid <= t[-1] + half_frame]
    if len(t) == 1:
        return np.zeros(len(grid), dtype=np.int64), grid
    right = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
    left = right - 1
    nearest = np.where(grid - t[left] <= t[right] - grid, left, right)
    return nearest.astype(np.int64), grid


def interpolate_signal(
    t: np.ndarray, value: np.ndarray, query: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation onto query times; times outside coverage or in a gap are NaN.

    A query is covered when it lies inside [t0, tN] and the samples around it are at most
    max_gap_s apart. Returns (values, covered).
    """
    right = np.searchsorted(t, query, side="left")
    inside = (query >= t[0]) & (query <= t[-1])
    left = np.clip(right - 1, 0, len(t) - 1)
    right = np.clip(right, 0, len(t) - 1)
    exact = t[right] == query
    gap = np.where(exact, 0.0, t[right] - t[left])
    covered = inside & (gap <= max_gap_s)
    values = np.interp(query, t, value)
    return np.where(covered, values, np.nan), covered


@dataclass(frozen=True)
class Lead:
    """Lead distance and relative speed per query time (NaN where there is no lead)."""

    distance_m: np.ndarray
    rel_speed_mps: np.ndarray


def select_lead(
    radar_t: np.ndarray,
    radar_value: np.ndarray,
    query: np.ndarray,
    lateral_m: float,
    max_age_s: float,
) -> Lead:
    """The nearest radar track ahead within a lane's lateral offset, updated in the last max_age_s.

    Rows whose distance fields are NaN are ignored; a track list with no usable row at all is
    an error, since it would silently read as "no lead anywhere".
    """
    radar_t = check_clock("processed_log/CAN/radar/t", radar_t)
    value = real_array("processed_log/CAN/radar/value", radar_value)
    if value.ndim != 2 or value.shape[0] != radar_t.shape[0] or value.shape[1] < 3:
        raise SegmentDataError(
            "shape_mismatch",
            f"radar/value has shape {value.shape} for {radar_t.shape[0]} times "
            f"(expected (N, {layout.RADAR_COLUMNS}))",
        )
    forward = value[:, layout.RADAR_FORWARD]
    lateral = value[:, layout.RADAR_LATERAL]
    rel_speed = value[:, layout.RADAR_REL_SPEED]
    usable = np.isfinite(forward) & np.isfinite(lateral)
    if not usable.any():
        raise SegmentDataError("nan_in_array", "radar/value has no finite track row")
    ahead = usable & (forward > 0) & (np.abs(lateral) <= lateral_m)
    candidate_forward = np.where(ahead, forward, np.inf)
    lo = np.searchsorted(radar_t, query - max_age_s, side="right")
    hi = np.searchsorted(radar_t, query, side="right")
    distance = np.full(query.shape, np.nan)
    speed = np.full(query.shape, np.nan)
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if b > a:
            j = a + int(np.argmin(candidate_forward[a:b]))
            if np.isfinite(candidate_forward[j]):
                distance[i] = forward[j]
                speed[i] = rel_speed[j]
    return Lead(distance, speed)
