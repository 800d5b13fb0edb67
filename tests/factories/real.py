"""A real-format Comma2k19 segment for tests, shaped like the official example segment.

The arrays have the shapes and dtypes `layout.ARRAY_SHAPES` records for the example
(`b0c9d2329ad1606b|2018-08-02--08-34-47/40`); the CAN and radar logs start after the first
frame as the real ones do, and the radar reports 16 track addresses per message, most of them
empty tracks at a fixed far distance. The video is a real HEVC stream of small frames, which the
reader accepts at any size, so a 1200-frame segment takes about a second to write.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.comma2k19 import layout
from pipeline.synthetic.render import encode_video
from pipeline.synthetic.segment import save_array

EXAMPLE_ROUTE = "b0c9d2329ad1606b|2018-08-02--08-34-47"
EXAMPLE_SEGMENT = "40"
VIDEO_SIZE = (48, 64)  # height, width
CAN_HZ = 100.0
RADAR_HZ = 20.0
RADAR_TRACKS = 16
RADAR_BASE_ADDRESS = 0x210
NO_OBJECT_M = 327.0  # what an empty track reports
LEAD_GAP_S = (30.0, 31.0)  # the lead is out of sight for this second (4 of 240 steps)


@dataclass(frozen=True)
class RealSegment:
    """How to write one segment; the defaults are the official example's shape."""

    frames: int = 1200
    video_frames: int | None = None  # None: as many as frame_times
    can_delay_s: float = 0.040
    radar_delay_s: float = 0.035
    radar_rows: bool = True
    boot_start_s: float = 53_201.3
    seed: int = 0


def _clock(start: float, end: float, hz: float, rng: np.random.Generator) -> np.ndarray:
    n = int((end - start) * hz)
    return start + np.arange(n) / hz + rng.uniform(-0.0005, 0.0005, n)


def _radar(t_msg: np.ndarray, first: float) -> tuple[np.ndarray, np.ndarray]:
    """16 rows per message: a lead in lane, a car in the next lane, clutter, empty tracks."""
    rows = np.full((len(t_msg), RADAR_TRACKS, layout.RADAR_COLUMNS), np.nan)
    rows[:, :, layout.RADAR_ADDRESS] = RADAR_BASE_ADDRESS + np.arange(RADAR_TRACKS)
    rows[:, :, layout.RADAR_NEW_TRACK] = 0.0
    rows[0, :, layout.RADAR_NEW_TRACK] = 1.0
    # Empty tracks: a fixed far distance straight ahead, zero relative speed.
    rows[:, :, layout.RADAR_FORWARD] = NO_OBJECT_M
    rows[:, :, layout.RADAR_LATERAL] = 0.0
    rows[:, :, layout.RADAR_REL_SPEED] = 0.0
    since = t_msg - first
    lead = np.column_stack([32.0 + 6.0 * np.sin(since / 9.0), 0.3 * np.sin(since / 4.0)])
    rows[:, 0, :3] = np.column_stack([lead, 0.67 * np.cos(since / 9.0)])
    out_of_sight = (since >= LEAD_GAP_S[0]) & (since < LEAD_GAP_S[1])
    rows[out_of_sight, 0, :3] = (NO_OBJECT_M, 0.0, 0.0)
    rows[:, 1, layout.RADAR_FORWARD] = 18.0 + since / 10.0  # a car in the next lane
    rows[:, 1, layout.RADAR_LATERAL] = 3.6
    rows[:, 1, layout.RADAR_REL_SPEED] = -1.0
    rows[:, 2, :3] = (75.0, -6.5, -27.0)  # roadside clutter
    rows[::7, 3, :3] = np.nan  # a track row with no measurement
    t = np.repeat(t_msg, RADAR_TRACKS)
    return t, rows.reshape(-1, layout.RADAR_COLUMNS)


def _frames(count: int):
    height, width = VIDEO_SIZE
    for i in range(count):
        yield np.full((height, width, 3), 40 + (i * 3) % 180, np.uint8)


def write_real_segment(folder: Path, spec: RealSegment = RealSegment()) -> Path:
    """Write one segment folder (video, frame times, CAN, radar; no scene file); returns it."""
    rng = np.random.default_rng(spec.seed)
    frame_times = spec.boot_start_s + np.arange(spec.frames) * 0.05
    frame_times += rng.uniform(-0.001, 0.001, spec.frames)
    first, end = float(frame_times[0]), float(frame_times[-1]) + 0.3
    speed_t = _clock(first + spec.can_delay_s, end, CAN_HZ, rng)
    steer_t = _clock(first + spec.can_delay_s + 0.004, end, CAN_HZ, rng)
    radar_t, radar_value = _radar(_clock(first + spec.radar_delay_s, end, RADAR_HZ, rng), first)
    if not spec.radar_rows:
        radar_t, radar_value = np.zeros(0), np.zeros((0, layout.RADAR_COLUMNS))
    arrays = {
        layout.FRAME_TIMES: frame_times,
        layout.SPEED_T: speed_t,
        layout.SPEED_VALUE: (27.0 + np.sin((speed_t - first) / 20.0))[:, None],
        layout.STEERING_T: steer_t,
        layout.STEERING_VALUE: np.round(4.0 * np.sin((steer_t - first) / 7.0), 1),
        layout.RADAR_T: radar_t,
        layout.RADAR_VALUE: radar_value,
    }
    for name, array in arrays.items():
        save_array(folder / name, np.asarray(array, layout.ARRAY_DTYPE))
    encode_video(folder / layout.VIDEO, _frames(spec.video_frames or spec.frames))
    return folder


def check_example_shapes(folder: Path) -> None:
    """Assert the arrays have the official example's shapes and dtypes (layout.ARRAY_SHAPES)."""
    sizes: dict[str, int] = {}
    for name, shape in layout.ARRAY_SHAPES.items():
        array = np.load(folder / name)
        assert array.dtype == np.dtype(layout.ARRAY_DTYPE), name
        assert array.ndim == len(shape), name
        for size, dim in zip(array.shape, shape, strict=True):
            if isinstance(dim, int):
                assert size == dim, name
            else:
                assert sizes.setdefault(dim, size) == size, (name, dim)
