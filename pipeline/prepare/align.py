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


GRID_STARTS = ("covered", "first-frame")


def grid_start_frame(frame_times: np.ndarray, log_starts: list[float], mode: str) -> int:
    """Index of the frame the 4 fps grid starts at.

    "covered": the first frame at or after the latest log start, so no step asks for data from
    before a log began (real CAN and radar logs start 30-45 ms after the first frame);
    "first-frame": frame 0. A log starting after the last frame is a SegmentDataError.
    """
    if mode == "first-frame" or not log_starts:
        return 0
    latest = max(log_starts)
    first = int(np.searchsorted(frame_times, latest, side="left"))
    if first >= len(frame_times):
        raise SegmentDataError(
            "logs_start_after_video",
            f"a CAN or radar log starts at {latest:.3f} s, after the last frame "
            f"({frame_times[-1]:.3f} s)",
        )
    return first


def frame_grid(
    frame_times: np.ndarray, fps: float, steps: int, start: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the frames nearest each 1/fps step from frame `start`'s time, and the grid.

    Grid points after the last frame (beyond half a video frame) are not kept.
    """
    t = frame_times
    grid = t[start] + np.arange(steps) / fps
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
    max_gap_s apart, or when it is at most max_gap_s past tN: the last sample is held there,
    as a log's end is no gap. Before t0 nothing is extrapolated. Returns (values, covered).
    """
    right = np.searchsorted(t, query, side="left")
    inside = (query >= t[0]) & (query <= t[-1])
    left = np.clip(right - 1, 0, len(t) - 1)
    right = np.clip(right, 0, len(t) - 1)
    exact = t[right] == query
    gap = np.where(exact, 0.0, t[right] - t[left])
    held = (query > t[-1]) & (query - t[-1] <= max_gap_s)
    covered = (inside & (gap <= max_gap_s)) | held
    values = np.interp(query, t, value)  # np.interp holds value[-1] past tN
    return np.where(covered, values, np.nan), covered


@dataclass(frozen=True)
class Lead:
    """Lead distance and relative speed per query time (NaN where there is no lead)."""

    distance_m: np.ndarray
    rel_speed_mps: np.ndarray


@dataclass(frozen=True)
class RadarLog:
    """The radar track list: one row per track and message, possibly with no rows at all."""

    t: np.ndarray
    value: np.ndarray

    @property
    def start(self) -> float | None:
        """When the log began, or None for a log of zero rows."""
        return float(self.t[0]) if len(self.t) else None


def check_radar(t: np.ndarray, value: np.ndarray) -> RadarLog:
    """A radar log with finite, non-decreasing times and RADAR_COLUMNS-wide rows.

    Zero rows is a valid log (no track on any frame), not an empty_array rejection.
    """
    t = real_array(layout.RADAR_T, t)
    value = real_array(layout.RADAR_VALUE, value)
    if t.size == 0 and value.size == 0:
        return RadarLog(np.zeros(0), np.zeros((0, layout.RADAR_COLUMNS)))
    t = check_clock(layout.RADAR_T, t)
    if value.ndim != 2 or value.shape[0] != t.shape[0] or value.shape[1] < layout.RADAR_COLUMNS:
        raise SegmentDataError(
            "shape_mismatch",
            f"radar/value has shape {value.shape} for {t.shape[0]} times "
            f"(expected (N, {layout.RADAR_COLUMNS}))",
        )
    return RadarLog(t, value)


def _lead_candidates(radar: RadarLog, max_distance_m: float, lateral_m: float) -> np.ndarray:
    """Per row, its forward distance if it can be a lead, else inf.

    A row can be a lead when its distance, lateral offset and relative speed are finite, it is
    ahead, within the lane's lateral offset and not farther than max_distance_m (radars report
    tracks without an object as fixed far values).
    """
    forward = radar.value[:, layout.RADAR_FORWARD]
    lateral = radar.value[:, layout.RADAR_LATERAL]
    rel_speed = radar.value[:, layout.RADAR_REL_SPEED]
    with np.errstate(invalid="ignore"):
        ok = (
            np.isfinite(forward)
            & np.isfinite(lateral)
            & np.isfinite(rel_speed)
            & (forward > 0)
            & (forward <= max_distance_m)
            & (np.abs(lateral) <= lateral_m)
        )
    return np.where(ok, forward, np.inf)


def _track_ids(radar: RadarLog) -> np.ndarray:
    """Each row's track address; a row without one (NaN) counts as a track of its own."""
    address = radar.value[:, layout.RADAR_ADDRESS]
    missing = ~np.isfinite(address)
    own = -1.0 - np.arange(len(address), dtype=np.float64)  # never a real (>= 0) address
    return np.where(missing, own, address)


def select_lead(
    radar: RadarLog,
    query: np.ndarray,
    *,
    lateral_m: float,
    max_age_s: float,
    max_distance_m: float,
) -> Lead:
    """Per query time, the nearest track ahead in the lane among tracks seen in the last max_age_s.

    Within the age window only the newest row of each track address counts, so an older,
    nearer sample of one track never beats the newest sample of another. A log with no rows
    or no usable row gives no lead anywhere; the no_lead filter decides about the segment.
    """
    distance = np.full(query.shape, np.nan)
    speed = np.full(query.shape, np.nan)
    if not len(radar.t):
        return Lead(distance, speed)
    candidate = _lead_candidates(radar, max_distance_m, lateral_m)
    tracks = _track_ids(radar)
    rel_speed = radar.value[:, layout.RADAR_REL_SPEED]
    lo = np.searchsorted(radar.t, query - max_age_s, side="right")
    hi = np.searchsorted(radar.t, query, side="right")
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if b <= a:
            continue
        _, last_in_reverse = np.unique(tracks[a:b][::-1], return_index=True)
        newest = b - 1 - last_in_reverse
        j = newest[int(np.argmin(candidate[newest]))]
        if np.isfinite(candidate[j]):
            distance[i] = candidate[j] + layout.LEAD_DISTANCE_OFFSET_M
            speed[i] = rel_speed[j]
    return Lead(distance, speed)
