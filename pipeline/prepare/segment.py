"""Turn one Comma2k19 segment into 4 fps frame rows (the worker of `pipeline prepare`).

Reads the arrays and video of one segment, aligns every signal to the kept frame times on the
boot clock, applies the per-segment quality filters and returns rows or a rejection reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import pyarrow as pa

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import SegmentDataError, SegmentFiles, SegmentRef, open_segment
from pipeline.prepare import align
from pipeline.prepare import format as dataset_format
from pipeline.prepare.video import RESIZE_MODES, decode_selected

# Options whose command-line name is not the field name with dashes.
OPTION_NAMES = {"split_fractions": "--split"}


@dataclass(frozen=True)
class PrepareConfig:
    """Every parameter that shapes a prepared dataset (all of it goes into the dataset id)."""

    fps: float = 4.0
    segment_steps: int = 240
    min_steps: int = 240
    size: int = 224
    resize: str = "squash"
    jpeg_quality: int = 95
    grid_start: str = "covered"
    lead_lateral_m: float = 1.5
    lead_max_age_s: float = 0.1
    lead_max_distance_m: float = 250.0
    can_max_gap_s: float = 0.5
    max_frame_mismatch: int = 20
    max_frame_offset_s: float = 0.05
    zero_speed_mps: float = 0.5
    max_zero_speed_share: float = 0.5
    max_no_lead_share: float = 0.5
    max_uncovered_share: float = 0.05
    split_by: str = "route"
    split_fractions: tuple[float, float, float] = (0.85, 0.05, 0.10)
    split_seed: int = 0

    def problems(self) -> list[str]:
        """What is wrong with these values, as option names a user can fix."""
        bad = self._non_finite()
        if bad:  # NaN would slip through the range checks below
            return bad
        if not 0 < self.fps <= layout.VIDEO_FPS:
            bad.append(f"--fps must be in (0, {layout.VIDEO_FPS:g}], got {self.fps}")
        if self.max_frame_mismatch < 0:
            bad.append(f"--max-frame-mismatch must be >= 0, got {self.max_frame_mismatch}")
        if self.segment_steps < 1:
            bad.append(f"--segment-steps must be >= 1, got {self.segment_steps}")
        if not 1 <= self.min_steps <= self.segment_steps:
            bad.append(f"--min-steps must be in [1, --segment-steps], got {self.min_steps}")
        if not 16 <= self.size <= 1024:
            bad.append(f"--size must be in [16, 1024], got {self.size}")
        if self.resize not in RESIZE_MODES:
            bad.append(f"--resize must be one of {', '.join(RESIZE_MODES)}, got {self.resize!r}")
        if not 1 <= self.jpeg_quality <= 100:
            bad.append(f"--jpeg-quality must be in [1, 100], got {self.jpeg_quality}")
        if self.grid_start not in align.GRID_STARTS:
            choices = " or ".join(align.GRID_STARTS)
            bad.append(f"--grid-start must be {choices}, got {self.grid_start!r}")
        positive = (
            self.lead_lateral_m,
            self.lead_max_age_s,
            self.lead_max_distance_m,
            self.can_max_gap_s,
            self.max_frame_offset_s,
        )
        if min(positive) <= 0:
            bad.append(
                "--lead-lateral-m, --lead-max-age-s, --lead-max-distance-m, --can-max-gap-s "
                "and --max-frame-offset-s must be > 0"
            )
        shares = (self.max_zero_speed_share, self.max_no_lead_share, self.max_uncovered_share)
        if not all(0 <= s <= 1 for s in shares):
            bad.append("the --max-*-share filters must be in [0, 1]")
        if self.split_by not in ("route", "segment"):
            bad.append(f"--split-by must be route or segment, got {self.split_by!r}")
        fractions = self.split_fractions
        if len(fractions) != 3 or min(fractions) < 0 or abs(sum(fractions) - 1) > 1e-6:
            bad.append(f"--split must be three shares >= 0 that add up to 1, got {fractions}")
        return bad

    def _non_finite(self) -> list[str]:
        """A problem for each float option holding NaN or infinity."""
        bad = []
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                option = OPTION_NAMES.get(f.name, "--" + f.name.replace("_", "-"))
                bad.append(f"{option} must be a finite number, got {value}")
        return bad


@dataclass
class SegmentOutcome:
    """A segment's rows (without the split column) or the reason it was rejected."""

    ref: SegmentRef
    rows: pa.Table | None = None
    reason: str = ""
    detail: str = ""
    summary: dict = field(default_factory=dict)


def _scene_column(scene: dict | None, source_index: np.ndarray) -> pa.Array:
    """The scene struct of each kept frame: static attributes plus the per-frame ones.

    A value of the wrong type (a string lane count, say) is an invalid_scene SegmentDataError.
    """
    if scene is None:
        return pa.nulls(len(source_index), dataset_format.SCENE_TYPE)
    static = scene.get("static", {})
    per_frame = scene.get("per_frame", {})
    names = (*layout.SCENE_VALUES, *layout.SCENE_INT_FIELDS, *layout.SCENE_BOOL_FIELDS)
    rows = []
    for i in source_index:
        row = {}
        for name in names:
            series = per_frame.get(name)
            row[name] = series[i] if series is not None and i < len(series) else static.get(name)
        rows.append(row)
    try:
        return pa.array(rows, type=dataset_format.SCENE_TYPE)
    except (pa.ArrowException, OverflowError) as exc:
        raise SegmentDataError("invalid_scene", f"{layout.SCENE_FILE}: {exc}") from None


@dataclass(frozen=True)
class SegmentArrays:
    """One segment's checked arrays: frame times, the two CAN signals and the radar log."""

    frame_times: np.ndarray
    speed: tuple[np.ndarray, np.ndarray]
    steering: tuple[np.ndarray, np.ndarray]
    radar: align.RadarLog

    def log_starts(self) -> list[float]:
        """When the steering, speed and (if it has rows) radar logs began."""
        starts = [float(self.steering[0][0]), float(self.speed[0][0])]
        return starts if self.radar.start is None else [*starts, self.radar.start]


def _load_arrays(files: SegmentFiles) -> SegmentArrays:
    """The segment's arrays, checked; anything unusable is a SegmentDataError with its reason."""
    frame_times = align.check_clock(layout.FRAME_TIMES, files.load_array(layout.FRAME_TIMES))
    speed = align.check_signal(
        "processed_log/CAN/speed",
        files.load_array(layout.SPEED_T),
        files.load_array(layout.SPEED_VALUE),
    )
    steering = align.check_signal(
        "processed_log/CAN/steering_angle",
        files.load_array(layout.STEERING_T),
        files.load_array(layout.STEERING_VALUE),
    )
    radar = align.check_radar(
        files.load_array(layout.RADAR_T), files.load_array(layout.RADAR_VALUE)
    )
    return SegmentArrays(frame_times, speed, steering, radar)


def _filter_reason(config: PrepareConfig, steps: int, summary: dict) -> tuple[str, str]:
    """Why a readable segment is left out ("" to keep it); a short video names itself."""
    if steps < config.min_steps:
        if (
            summary["decoded_frames"] < summary["frame_times"]
            and summary["steps_if_full_video"] >= config.min_steps
        ):
            return "video_shorter_than_frame_times", (
                f"{summary['decoded_frames']} decoded frames for {summary['frame_times']} frame "
                f"times leave {steps} steps < --min-steps {config.min_steps} (missing frames "
                "are assumed to be at the end)"
            )
        return "too_few_steps", f"{steps} steps < --min-steps {config.min_steps}"
    checks = (  # coverage first: missing CAN data would read as standing still
        ("can_coverage", "uncovered_share", config.max_uncovered_share),
        ("zero_speed", "zero_speed_share", config.max_zero_speed_share),
        ("no_lead", "no_lead_share", config.max_no_lead_share),
    )
    for reason, key, limit in checks:
        if summary[key] > limit:
            return reason, f"{key} {summary[key]:.2f} > {limit:.2f}"
    return "", ""


def _kept_frames(
    arrays: SegmentArrays, decoded: int, start: int, config: PrepareConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The grid's source frame indices and times over the frames both video and times hold.

    Missing frames are assumed to be at the end of the video; more than --max-frame-mismatch
    of them, or a kept frame off its grid step by over --max-frame-offset-s, is a rejection.
    """
    frame_times = arrays.frame_times
    if decoded < len(frame_times) - config.max_frame_mismatch:
        raise SegmentDataError(
            "video_shorter_than_frame_times",
            f"{decoded} decoded frames for {len(frame_times)} frame times "
            f"(more than --max-frame-mismatch {config.max_frame_mismatch}): truncated video? "
            "(missing frames are assumed to be at the end)",
        )
    usable = min(decoded, len(frame_times))
    if start >= usable:
        raise SegmentDataError(
            "video_shorter_than_frame_times",
            f"{decoded} decoded frames end before the logs begin (frame {start})",
        )
    index, grid = align.frame_grid(frame_times[:usable], config.fps, config.segment_steps, start)
    offset = np.abs(frame_times[index] - grid)
    if len(offset) and offset.max() > config.max_frame_offset_s:
        step = int(np.argmax(offset))
        raise SegmentDataError(
            "frame_gap",
            f"no frame within --max-frame-offset-s {config.max_frame_offset_s:g} of step {step} "
            f"(nearest is {offset[step]:.3f} s away): dropped frames",
        )
    return index, frame_times[index]


def _read_segment(ref: SegmentRef, config: PrepareConfig, threads: int) -> SegmentOutcome:
    with open_segment(ref) as files:
        arrays = _load_arrays(files)
        scene = files.load_scene()
        start = align.grid_start_frame(arrays.frame_times, arrays.log_starts(), config.grid_start)
        full, _ = align.frame_grid(arrays.frame_times, config.fps, config.segment_steps, start)
        with files.open_video() as video:
            decoded = decode_selected(
                video,
                set(full.tolist()),
                size=config.size,
                mode=config.resize,
                quality=config.jpeg_quality,
                threads=threads,
            )
    index, t = _kept_frames(arrays, decoded.decoded, start, config)
    steering, steer_ok = align.interpolate_signal(*arrays.steering, t, config.can_max_gap_s)
    speed_mps, speed_ok = align.interpolate_signal(*arrays.speed, t, config.can_max_gap_s)
    lead = align.select_lead(
        arrays.radar,
        t,
        lateral_m=config.lead_lateral_m,
        max_age_s=config.lead_max_age_s,
        max_distance_m=config.lead_max_distance_m,
    )
    covered = steer_ok & speed_ok
    steps = len(index)
    summary = {
        "steps": steps,
        "steps_if_full_video": len(full),
        "decoded_frames": decoded.decoded,
        "frame_times": len(arrays.frame_times),
        "zero_speed_share": float(np.mean(speed_mps[speed_ok] < config.zero_speed_mps))
        if speed_ok.any()
        else 1.0,
        "no_lead_share": float(np.mean(np.isnan(lead.distance_m))) if steps else 1.0,
        "uncovered_share": float(np.mean(~covered)) if steps else 1.0,
    }
    reason, detail = _filter_reason(config, steps, summary)
    if reason:
        return SegmentOutcome(ref, reason=reason, detail=detail, summary=summary)
    columns = {
        "t_boot": t,
        "image": [decoded.jpegs[i] for i in index.tolist()],
        "steering_angle_deg": steering.astype(np.float32),
        "speed_mps": speed_mps.astype(np.float32),
        "lead_distance_m": lead.distance_m.astype(np.float32),
        "lead_rel_speed_mps": lead.rel_speed_mps.astype(np.float32),
        "can_covered": covered,
        "scene": _scene_column(scene, index),
    }
    return SegmentOutcome(ref, rows=_rows_table(ref, index, columns), summary=summary)


def _rows_table(ref: SegmentRef, index: np.ndarray, columns: dict) -> pa.Table:
    """The frame rows of a kept segment: its ids, step numbers and the per-step columns."""
    steps = len(index)
    rows = {
        "segment_id": [ref.segment_id] * steps,
        "route_id": [ref.route_id] * steps,
        "chunk": [ref.chunk] * steps,
        "frame_index": np.arange(steps, dtype=np.int32),
        "source_frame_index": index.astype(np.int32),
        "split": [""] * steps,
        **columns,
    }
    arrays = [
        pa.array(rows[f.name], type=f.type, from_pandas=True) for f in dataset_format.FRAME_SCHEMA
    ]
    return pa.Table.from_arrays(arrays, schema=dataset_format.FRAME_SCHEMA)


def process_segment(ref: SegmentRef, config: PrepareConfig, threads: int = 1) -> SegmentOutcome:
    """Rows for one segment, or a rejection with the reason; never raises for bad data."""
    try:
        return _read_segment(ref, config, threads)
    except SegmentDataError as exc:
        summary = {"read_error": True} if exc.read_error else {}
        return SegmentOutcome(ref, reason=exc.reason, detail=exc.detail, summary=summary)
