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
from pipeline.comma2k19.segment import SegmentDataError, SegmentRef, open_segment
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
    lead_lateral_m: float = 1.5
    lead_max_age_s: float = 0.1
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
        positive = (self.lead_lateral_m, self.lead_max_age_s, self.can_max_gap_s)
        if min(positive) <= 0 or self.max_frame_offset_s <= 0:
            bad.append(
                "--lead-lateral-m, --lead-max-age-s, --can-max-gap-s and --max-frame-offset-s "
                "must be > 0"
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


def _filter_reason(config: PrepareConfig, steps: int, summary: dict) -> tuple[str, str]:
    if steps < config.min_steps:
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


def _aligned_frames(
    frame_times: np.ndarray, decoded: int, config: PrepareConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The kept frames' source indices and boot times on the fps grid, or a SegmentDataError
    when the video is shorter than its frame times or a grid step has no frame near it."""
    if decoded < len(frame_times) - config.max_frame_mismatch:
        raise SegmentDataError(
            "video_shorter_than_frame_times",
            f"{decoded} decoded frames for {len(frame_times)} frame times "
            f"(more than --max-frame-mismatch {config.max_frame_mismatch}): truncated video?",
        )
    usable = min(decoded, len(frame_times))
    index, grid = align.frame_grid(frame_times[:usable], config.fps, config.segment_steps)
    t = frame_times[index]
    offset = np.abs(t - grid)
    if len(offset) and offset.max() > config.max_frame_offset_s:
        step = int(np.argmax(offset))
        raise SegmentDataError(
            "frame_gap",
            f"no frame within --max-frame-offset-s {config.max_frame_offset_s:g} of step {step} "
            f"(nearest is {offset[step]:.3f} s away): dropped frames",
        )
    return index, t


def _read_segment(ref: SegmentRef, config: PrepareConfig, threads: int) -> SegmentOutcome:
    """Check, align and decode one segment into its frame rows, or say why it is rejected."""
    with open_segment(ref) as files:
        frame_times = align.check_clock(layout.FRAME_TIMES, files.load_array(layout.FRAME_TIMES))
        speed_t, speed = align.check_signal(
            "processed_log/CAN/speed",
            files.load_array(layout.SPEED_T),
            files.load_array(layout.SPEED_VALUE),
        )
        steer_t, steer = align.check_signal(
            "processed_log/CAN/steering_angle",
            files.load_array(layout.STEERING_T),
            files.load_array(layout.STEERING_VALUE),
        )
        radar_t = files.load_array(layout.RADAR_T)
        radar_value = files.load_array(layout.RADAR_VALUE)
        scene = files.load_scene()
        index, _ = align.frame_grid(frame_times, config.fps, config.segment_steps)
        with files.open_video() as video:
            decoded = decode_selected(
                video,
                set(index.tolist()),
                size=config.size,
                mode=config.resize,
                quality=config.jpeg_quality,
                threads=threads,
            )
    index, t = _aligned_frames(frame_times, decoded.decoded, config)
    steering, steer_ok = align.interpolate_signal(steer_t, steer, t, config.can_max_gap_s)
    speed_mps, speed_ok = align.interpolate_signal(speed_t, speed, t, config.can_max_gap_s)
    lead = align.select_lead(radar_t, radar_value, t, config.lead_lateral_m, config.lead_max_age_s)
    covered = steer_ok & speed_ok
    steps = len(index)
    summary = {
        "steps": steps,
        "decoded_frames": decoded.decoded,
        "frame_times": len(frame_times),
        "zero_speed_share": float(np.mean(speed_mps[speed_ok] < config.zero_speed_mps))
        if speed_ok.any()
        else 1.0,
        "no_lead_share": float(np.mean(np.isnan(lead.distance_m))) if steps else 1.0,
        "uncovered_share": float(np.mean(~covered)) if steps else 1.0,
    }
    reason, detail = _filter_reason(config, steps, summary)
    if reason:
        return SegmentOutcome(ref, reason=reason, detail=detail, summary=summary)
    rows = {
        "source_frame_index": index.astype(np.int32),
        "t_boot": t,
        "image": [decoded.jpegs[i] for i in index.tolist()],
        "steering_angle_deg": steering.astype(np.float32),
        "speed_mps": speed_mps.astype(np.float32),
        "lead_distance_m": lead.distance_m.astype(np.float32),
        "lead_rel_speed_mps": lead.rel_speed_mps.astype(np.float32),
        "can_covered": covered,
        "scene": _scene_column(scene, index),
    }
    return SegmentOutcome(ref, rows=_frame_table(ref, steps, rows), summary=summary)


def _frame_table(ref: SegmentRef, steps: int, columns: dict) -> pa.Table:
    """A segment's frame rows in FRAME_SCHEMA: its ids and step numbers beside the columns."""
    rows = {
        "segment_id": [ref.segment_id] * steps,
        "route_id": [ref.route_id] * steps,
        "chunk": [ref.chunk] * steps,
        "frame_index": np.arange(steps, dtype=np.int32),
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
