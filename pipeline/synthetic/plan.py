"""Which segments a synthetic tree holds: routes, scene attributes and each segment's spec."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from pipeline.comma2k19 import layout

CHUNK_DIR = "Chunk_1"


SHORT_SHARE = 0.125


SHORT_FRACTION = (0.5, 0.9)


ROUTE_SIZES = (1, 2, 3, 4)


TIME_OF_DAY_P = (0.5, 0.25, 0.25)


WEATHER_P = (0.55, 0.25, 0.2)


TRAFFIC_P = (0.4, 0.35, 0.25)


LANE_COUNT_P = (0.15, 0.35, 0.3, 0.2)


ROAD_WORKS_P = 0.2


FRAME_TIMES_DELTA_P = 0.3
# Real CAN and radar logs start 30-45 ms after the first video frame; this share of segments
# does the same, the rest start their logs a little before the video.
LATE_LOGS_P = 0.4
LATE_LOGS_S = (0.030, 0.045)


@dataclass(frozen=True)
class SegmentSpec:
    """Everything that determines one segment; rendering it twice gives the same arrays."""

    seed: int
    route_seed: int
    route_time_s: float
    boot_start_s: float
    frames: int
    frame_times_delta: int = 0
    time_of_day: str = "day"
    weather: str = "clear"
    traffic: str = "medium"
    lane_count: int = 2
    ego_lane: int = 0
    road_works: bool = False
    log_delay_s: float = 0.0  # > 0: CAN and radar logs start this long after the first frame

    def route_time(self, t_boot: np.ndarray) -> np.ndarray:
        """Boot-clock times to the route's signal time."""
        return t_boot - self.boot_start_s + self.route_time_s


@dataclass(frozen=True)
class PlannedSegment:
    """Where a segment goes in the tree and how to render it."""

    route_id: str
    number: int
    spec: SegmentSpec

    @property
    def segment_id(self) -> str:
        return f"{self.route_id}/{self.number}"

    @property
    def relpath(self) -> Path:
        return Path(CHUNK_DIR, self.route_id, str(self.number))


def _route_sizes(rng: np.random.Generator, segments: int) -> list[int]:
    sizes: list[int] = []
    while sum(sizes) < segments:
        sizes.append(min(int(rng.choice(ROUTE_SIZES)), segments - sum(sizes)))
    return sizes


def _choice(rng: np.random.Generator, field: str, p: tuple[float, ...]) -> str:
    return str(rng.choice(layout.SCENE_VALUES[field], p=p))


def log_delay_of(segment_seed: int) -> float:
    """How long after the first frame a segment's logs start (0: before it), from its seed.

    Drawn from its own generator so the rest of the plan (route ids, seeds) stays as it was.
    """
    rng = np.random.default_rng([segment_seed, 11])
    late, delay = rng.random() < LATE_LOGS_P, rng.uniform(*LATE_LOGS_S)
    return float(delay) if late else 0.0


def plan_segments(segments: int, seed: int, seconds: float) -> list[PlannedSegment]:
    """Routes of 1-4 segments with their names, boot clocks and scene attributes."""
    rng = np.random.default_rng([seed, 0])
    sizes = _route_sizes(rng, segments)
    dongles = [rng.bytes(8).hex() for _ in range(max(1, len(sizes) // 3))]
    frames = max(1, round(seconds * layout.VIDEO_FPS))
    start = datetime(2018, 7, 1, 6, 0, 0)
    planned = []
    for size in sizes:
        start += timedelta(seconds=int(rng.integers(3_600, 3 * 86_400)))
        route_id = f"{rng.choice(dongles)}|{start:%Y-%m-%d--%H-%M-%S}"
        route_seed = int(rng.integers(2**32))
        boot_origin = float(rng.uniform(30.0, 3_000.0))
        time_of_day = _choice(rng, "time_of_day", TIME_OF_DAY_P)
        weather = _choice(rng, "weather", WEATHER_P)
        for number in range(size):
            lanes = int(rng.choice(np.arange(1, 5), p=LANE_COUNT_P))
            delta = int(rng.choice((-2, -1, 1, 2))) if rng.random() < FRAME_TIMES_DELTA_P else 0
            segment_seed = int(rng.integers(2**32))
            spec = SegmentSpec(
                seed=segment_seed,
                route_seed=route_seed,
                route_time_s=number * seconds,
                boot_start_s=boot_origin + number * seconds,
                frames=frames,
                frame_times_delta=max(delta, 1 - frames),
                time_of_day=time_of_day,
                weather=weather,
                traffic=_choice(rng, "traffic", TRAFFIC_P) if lanes > 1 else "light",
                lane_count=lanes,
                ego_lane=int(rng.integers(lanes)),
                road_works=bool(rng.random() < ROAD_WORKS_P),
                log_delay_s=log_delay_of(segment_seed),
            )
            planned.append(PlannedSegment(route_id, number, spec))
    return _shorten_some(rng, planned, frames)


def _shorten_some(
    rng: np.random.Generator, planned: list[PlannedSegment], frames: int
) -> list[PlannedSegment]:
    """Make about SHORT_SHARE of the segments shorter, preferring the last one of a route."""
    count = round(len(planned) * SHORT_SHARE)
    last = [i for i, p in enumerate(planned) if i + 1 == len(planned) or planned[i + 1].number == 0]
    rest = [i for i in range(len(planned)) if i not in last]
    order = list(rng.permutation(last)) + list(rng.permutation(rest))
    out = list(planned)
    for i in order[:count]:
        spec = out[i].spec
        short = max(1, round(frames * rng.uniform(*SHORT_FRACTION)))
        out[i] = PlannedSegment(
            out[i].route_id,
            out[i].number,
            dataclasses.replace(
                spec, frames=short, frame_times_delta=max(spec.frame_times_delta, 1 - short)
            ),
        )
    return out
