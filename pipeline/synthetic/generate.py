"""Procedural driving scenes written as real Comma2k19 segments (`--source synthetic`).

Each segment gets an HEVC video, boot-clock frame times with jitter, CAN speed and steering on
their own ~83 Hz clocks, a radar track list (lead, adjacent-lane traffic, roadside clutter) and
`scene.json` with the rendered scene's attributes per frame. The signals are smooth random
processes of a route's time, so consecutive segments of one route continue each other.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from pipeline.comma2k19 import layout
from pipeline.core.errors import PipelineError, UsageError
from pipeline.core.pools import run_in_pool
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.synthetic.render import (
    LANE_WIDTH_M,
    FrameState,
    Look,
    Renderer,
    Vehicle,
    encode_video,
)

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
CHUNK_DIR = "Chunk_1"
PARTIAL_DIR = ".partial"
# Upper bounds that keep a typo from planning a run of days: Comma2k19 has about 2,000
# one-minute segments.
MAX_SEGMENTS = 20_000
MAX_SECONDS = 600.0

FRAME_DT = 1.0 / layout.VIDEO_FPS
FRAME_JITTER_S = 0.002
CAN_HZ = 83.0
CAN_JITTER_S = 0.0015
SPEED_NOISE = 0.03
STEERING_NOISE = 0.05
RADAR_HZ = 20.0
RADAR_JITTER_S = 0.002
RADAR_BASE_ADDRESS = 0x200
CURVE_THRESHOLD_DEG = 5.0
NEAR_LEAD_M = 30.0
MAX_STEERING_DEG = 30.0
SPEED_MPS = (15.0, 33.0)
LEAD_DISTANCE_M = (8.0, 80.0)
LEAD_GAP_EVERY_S = 90.0
LEAD_GAP_S = (3.0, 12.0)
CLUTTER_EVERY_M = 55.0
RADAR_RANGE_M = (2.0, 150.0)
SHORT_SHARE = 0.125
SHORT_FRACTION = (0.5, 0.9)
ROUTE_SIZES = (1, 2, 3, 4)
TRAFFIC_VEHICLES = {"light": 1, "medium": 2, "heavy": 4}

TIME_OF_DAY_P = (0.5, 0.25, 0.25)
WEATHER_P = (0.55, 0.25, 0.2)
TRAFFIC_P = (0.4, 0.35, 0.25)
LANE_COUNT_P = (0.15, 0.35, 0.3, 0.2)
ROAD_WORKS_P = 0.2
FRAME_TIMES_DELTA_P = 0.3
CAR_COLOURS = ((40, 40, 170), (160, 160, 160), (150, 80, 30), (30, 30, 30), (210, 210, 215))
TRUCK = {"width_m": 2.5, "height_m": 3.2}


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


@dataclass(frozen=True)
class SyntheticResult:
    """The published raw artefact: its id, the tree root (holds Chunk_1/) and segment count."""

    raw_id: str
    root: Path
    segments: int
    cached: bool


class Smooth:
    """A smooth random process in [-1, 1]: a normalised sum of slow sinusoids."""

    def __init__(self, rng: np.random.Generator, periods_s: tuple[float, float], n: int = 3):
        weights = rng.uniform(0.3, 1.0, n)
        self.amplitudes = weights / weights.sum()
        self.omegas = 2 * np.pi / rng.uniform(*periods_s, n)
        self.phases = rng.uniform(0, 2 * np.pi, n)

    def _arg(self, t: np.ndarray) -> np.ndarray:
        return np.multiply.outer(np.asarray(t, np.float64), self.omegas) + self.phases

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.sin(self._arg(t)) @ self.amplitudes

    def rate(self, t: np.ndarray) -> np.ndarray:
        return np.cos(self._arg(t)) @ (self.amplitudes * self.omegas)

    def integral(self, t: np.ndarray) -> np.ndarray:
        return -np.cos(self._arg(t)) @ (self.amplitudes / self.omegas)


def _scaled(lo_hi: tuple[float, float]) -> tuple[float, float]:
    """Mid point and half range of an interval."""
    return (lo_hi[0] + lo_hi[1]) / 2, (lo_hi[1] - lo_hi[0]) / 2


class RouteSignals:
    """The true signals of one route as functions of route time (seconds)."""

    def __init__(self, route_seed: int, horizon_s: float) -> None:
        rng = np.random.default_rng([route_seed, 1])
        self._steer = Smooth(rng, (6.0, 40.0))
        self._speed = Smooth(rng, (25.0, 120.0))
        self._lead = Smooth(rng, (25.0, 90.0))
        self._lead_lateral = Smooth(rng, (5.0, 20.0))
        self._ego = Smooth(rng, (4.0, 15.0))
        self._traffic = [Smooth(rng, (15.0, 60.0)) for _ in range(max(TRAFFIC_VEHICLES.values()))]
        self._traffic_lateral = [Smooth(rng, (4.0, 12.0)) for _ in self._traffic]
        self.colour_offset = int(rng.integers(len(CAR_COLOURS)))
        self.gaps = self._draw_gaps(np.random.default_rng([route_seed, 2]), horizon_s)
        self._route_seed = route_seed

    @staticmethod
    def _draw_gaps(rng: np.random.Generator, horizon_s: float) -> np.ndarray:
        """Intervals without a lead, drawn sequentially so a longer horizon keeps the prefix."""
        gaps, t = [], rng.exponential(LEAD_GAP_EVERY_S)
        while t < horizon_s:
            length = rng.uniform(*LEAD_GAP_S)
            gaps.append((t, t + length))
            t += length + rng.exponential(LEAD_GAP_EVERY_S)
        return np.array(gaps, np.float64).reshape(-1, 2)

    def steering_deg(self, t: np.ndarray) -> np.ndarray:
        return MAX_STEERING_DEG * np.clip(1.25 * self._steer(t), -1.0, 1.0)

    def speed_mps(self, t: np.ndarray) -> np.ndarray:
        mid, half = _scaled(SPEED_MPS)
        return mid + half * self._speed(t)

    def travelled_m(self, t: np.ndarray) -> np.ndarray:
        mid, half = _scaled(SPEED_MPS)
        return mid * np.asarray(t) + half * self._speed.integral(t)

    def lead_distance_m(self, t: np.ndarray) -> np.ndarray:
        mid, half = _scaled(LEAD_DISTANCE_M)
        return mid + half * self._lead(t)

    def lead_rate_mps(self, t: np.ndarray) -> np.ndarray:
        return _scaled(LEAD_DISTANCE_M)[1] * self._lead.rate(t)

    def lead_present(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t)[..., None]
        return ~np.any((t >= self.gaps[:, 0]) & (t < self.gaps[:, 1]), axis=-1)

    def lead_instance(self, t: np.ndarray) -> np.ndarray:
        """Which lead it is: a new vehicle (and radar track) appears after every gap."""
        return np.searchsorted(self.gaps[:, 1], np.asarray(t), side="right")

    def lead_lateral_m(self, t: np.ndarray) -> np.ndarray:
        return 0.35 * self._lead_lateral(t)

    def ego_offset_m(self, t: np.ndarray) -> np.ndarray:
        return 0.25 * self._ego(t)

    def traffic_distance_m(self, slot: int, t: np.ndarray) -> np.ndarray:
        lo = 12.0 + 25.0 * slot
        return lo + 14.0 * (1.0 + self._traffic[slot](t))

    def traffic_rate_mps(self, slot: int, t: np.ndarray) -> np.ndarray:
        return 14.0 * self._traffic[slot].rate(t)

    def traffic_wiggle_m(self, slot: int, t: np.ndarray) -> np.ndarray:
        return 0.3 * self._traffic_lateral[slot](t)

    def clutter(self, max_travel_m: float) -> np.ndarray:
        """Road-fixed objects beside the road as rows (position along the road m, lateral m)."""
        rng = np.random.default_rng([self._route_seed, 3])
        rows, s = [], 0.0
        while s < max_travel_m + RADAR_RANGE_M[1]:
            s += rng.exponential(CLUTTER_EVERY_M)
            rows.append((s, rng.choice((-1.0, 1.0)) * rng.uniform(4.0, 12.0)))
        return np.array(rows, np.float64).reshape(-1, 2)


def traffic_lanes(spec: SegmentSpec) -> list[int]:
    """The lane of each traffic vehicle slot: other lanes, nearest to the ego lane first."""
    others = [i for i in range(spec.lane_count) if i != spec.ego_lane]
    others.sort(key=lambda i: (abs(i - spec.ego_lane), i))
    if not others:
        return []
    return [others[j % len(others)] for j in range(TRAFFIC_VEHICLES[spec.traffic])]


def lane_lateral_m(spec: SegmentSpec, lane: int) -> float:
    """Lateral offset (left +) of a lane's centre from the ego lane's; lanes count from the left."""
    return (spec.ego_lane - lane) * LANE_WIDTH_M


def _clock(rng: np.random.Generator, start: float, end: float, hz: float, jitter: float):
    """Jittered sample times from start until the first one at or past end."""
    n = math.ceil((end - start) * hz) + 8
    steps = 1.0 / hz + np.clip(rng.normal(0.0, jitter, n), -3 * jitter, 3 * jitter)
    t = start + np.concatenate([[0.0], np.cumsum(steps[:-1])])
    return t[: int(np.searchsorted(t, end)) + 1]


def _can_clock(rng: np.random.Generator, first: float, last: float) -> np.ndarray:
    """A CAN signal's own clock, starting a little before the video and ending after it."""
    return _clock(
        rng, first - rng.uniform(0.1, 0.6), last + rng.uniform(0.1, 0.6), CAN_HZ, CAN_JITTER_S
    )


def _frame_clock(rng: np.random.Generator, spec: SegmentSpec) -> np.ndarray:
    n = max(spec.frames, spec.frames + spec.frame_times_delta)
    jitter = np.clip(rng.normal(0.0, FRAME_JITTER_S, n), -3 * FRAME_JITTER_S, 3 * FRAME_JITTER_S)
    return spec.boot_start_s + np.arange(n) * FRAME_DT + jitter


def _radar_tracks(spec: SegmentSpec, sig: RouteSignals, tau: np.ndarray) -> Iterator[tuple]:
    """(visible, forward, lateral, rel speed, address) per track over the radar samples."""
    ego = sig.ego_offset_m(tau)
    always = np.ones(tau.shape, bool)
    lead_address = RADAR_BASE_ADDRESS + sig.lead_instance(tau) % 8
    yield (
        sig.lead_present(tau),
        sig.lead_distance_m(tau),
        sig.lead_lateral_m(tau) - ego,
        sig.lead_rate_mps(tau),
        lead_address,
    )
    for slot, lane in enumerate(traffic_lanes(spec)):
        lateral = lane_lateral_m(spec, lane) + sig.traffic_wiggle_m(slot, tau) - ego
        rate = sig.traffic_rate_mps(slot, tau)
        address = np.full(tau.shape, RADAR_BASE_ADDRESS + 0x10 + slot)
        yield always, sig.traffic_distance_m(slot, tau), lateral, rate, address
    travelled = sig.travelled_m(tau)
    speed = sig.speed_mps(tau)
    lo, hi = RADAR_RANGE_M
    for k, (position, lateral) in enumerate(sig.clutter(float(travelled.max()))):
        forward = position - travelled
        visible = (forward > lo) & (forward < hi)
        if visible.any():
            address = np.full(tau.shape, RADAR_BASE_ADDRESS + 0x18 + k % 8)
            yield visible, forward, lateral - ego, -speed, address


def radar_arrays(spec: SegmentSpec, sig: RouteSignals, t: np.ndarray) -> tuple:
    """Radar `t` (one per row) and `value` (rows of 7 columns), several tracks per sample."""
    tau = spec.route_time(np.concatenate([[t[0] - 1.0 / RADAR_HZ], t]))
    index = np.arange(len(t))
    times, rows = [], []
    for visible, forward, lateral, rate, address in _radar_tracks(spec, sig, tau):
        new = visible[1:] & ~visible[:-1]
        keep = visible[1:]
        block = np.full((int(keep.sum()), layout.RADAR_COLUMNS), np.nan)
        block[:, layout.RADAR_FORWARD] = forward[1:][keep]
        block[:, layout.RADAR_LATERAL] = lateral[1:][keep]
        block[:, layout.RADAR_REL_SPEED] = rate[1:][keep]
        block[:, layout.RADAR_ADDRESS] = address[1:][keep]
        block[:, layout.RADAR_NEW_TRACK] = new[keep]
        times.append(index[keep])
        rows.append(block)
    sample = np.concatenate(times)
    value = np.concatenate(rows)
    order = np.lexsort((value[:, layout.RADAR_ADDRESS], sample))
    return t[sample[order]], value[order]


def scene_record(spec: SegmentSpec, sig: RouteSignals, t_frames: np.ndarray) -> dict:
    """scene.json: static attributes and per-frame lead, curve and true lead distance."""
    tau = spec.route_time(t_frames)
    present = sig.lead_present(tau)
    distance = sig.lead_distance_m(tau)
    steering = sig.steering_deg(tau)
    lead = np.where(~present, "none", np.where(distance < NEAR_LEAD_M, "near", "far"))
    curve = np.where(
        steering > CURVE_THRESHOLD_DEG,
        "left",
        np.where(steering < -CURVE_THRESHOLD_DEG, "right", "straight"),
    )
    return {
        "static": {
            "time_of_day": spec.time_of_day,
            "weather": spec.weather,
            "traffic": spec.traffic,
            "lane_count": spec.lane_count,
            "road_works": spec.road_works,
        },
        "per_frame": {
            "lead_vehicle": lead.tolist(),
            "curve": curve.tolist(),
            "lead_distance_m": [
                round(float(d), 3) if p else None for d, p in zip(distance, present, strict=True)
            ],
        },
    }


def frame_states(spec: SegmentSpec, sig: RouteSignals, t_frames: np.ndarray) -> list[FrameState]:
    """What the renderer draws at each frame time."""
    tau = spec.route_time(t_frames)
    steering, travelled, ego = sig.steering_deg(tau), sig.travelled_m(tau), sig.ego_offset_m(tau)
    present, distance = sig.lead_present(tau), sig.lead_distance_m(tau)
    lead_lateral, instance = sig.lead_lateral_m(tau), sig.lead_instance(tau)
    traffic = [
        (
            slot,
            lane_lateral_m(spec, lane) + sig.traffic_wiggle_m(slot, tau),
            sig.traffic_distance_m(slot, tau),
        )
        for slot, lane in enumerate(traffic_lanes(spec))
    ]
    states = []
    for i in range(len(tau)):
        vehicles = []
        if present[i]:
            colour = CAR_COLOURS[(sig.colour_offset + instance[i]) % len(CAR_COLOURS)]
            vehicles.append(Vehicle(float(distance[i]), float(lead_lateral[i]), colour))
        for slot, lateral, dist in traffic:
            colour = CAR_COLOURS[(sig.colour_offset + 1 + slot) % len(CAR_COLOURS)]
            size = TRUCK if slot % 3 == 2 else {}
            vehicles.append(Vehicle(float(dist[i]), float(lateral[i]), colour, **size))
        states.append(
            FrameState(
                float(steering[i]),
                float(travelled[i]),
                float(ego[i]),
                tuple(vehicles),
                rain_seed=spec.seed * 1_000_003 + i,
            )
        )
    return states


def look_of(spec: SegmentSpec) -> Look:
    return Look(spec.time_of_day, spec.weather, spec.lane_count, spec.ego_lane, spec.road_works)


def save_array(path: Path, array: np.ndarray) -> None:
    """np.save to an extensionless file, as Comma2k19 stores every array."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        np.save(fh, array)


def render_segment(out_dir: Path, spec: SegmentSpec) -> None:
    """Write one Comma2k19 segment folder (video, frame times, CAN, radar, scene.json)."""
    rng = np.random.default_rng([spec.seed, 10])
    sig = RouteSignals(spec.route_seed, spec.route_time_s + spec.frames * FRAME_DT + 10.0)
    times = _frame_clock(rng, spec)
    t_frames = times[: spec.frames]
    first, last = float(times[0]), float(times[-1])
    speed_t, steering_t = (_can_clock(rng, first, last) for _ in range(2))
    speed = sig.speed_mps(spec.route_time(speed_t)) + rng.normal(0.0, SPEED_NOISE, len(speed_t))
    steering = sig.steering_deg(spec.route_time(steering_t))
    steering = np.round(steering + rng.normal(0.0, STEERING_NOISE, len(steering_t)), 1)
    radar_t = _clock(
        rng, first - rng.uniform(0.05, 0.3), last + rng.uniform(0.05, 0.3), RADAR_HZ, RADAR_JITTER_S
    )
    arrays = {
        layout.FRAME_TIMES: times[: spec.frames + spec.frame_times_delta],
        layout.SPEED_T: speed_t,
        layout.SPEED_VALUE: speed[:, None],
        layout.STEERING_T: steering_t,
        layout.STEERING_VALUE: steering,
    }
    arrays[layout.RADAR_T], arrays[layout.RADAR_VALUE] = radar_arrays(spec, sig, radar_t)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, array in arrays.items():
        save_array(out_dir / name, np.ascontiguousarray(array, np.float64))
    (out_dir / layout.SCENE_FILE).write_text(json.dumps(scene_record(spec, sig, t_frames)))
    renderer = Renderer(look_of(spec))
    states = frame_states(spec, sig, t_frames)
    encode_video(out_dir / layout.VIDEO, (renderer.draw(s) for s in states))


def _route_sizes(rng: np.random.Generator, segments: int) -> list[int]:
    sizes: list[int] = []
    while sum(sizes) < segments:
        sizes.append(min(int(rng.choice(ROUTE_SIZES)), segments - sum(sizes)))
    return sizes


def _choice(rng: np.random.Generator, field: str, p: tuple[float, ...]) -> str:
    return str(rng.choice(layout.SCENE_VALUES[field], p=p))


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
            spec = SegmentSpec(
                seed=int(rng.integers(2**32)),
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


def _render_planned(staging: Path, index: int, planned: PlannedSegment) -> int:
    """Render one segment into a temp folder in staging, then rename it into the tree."""
    partial = staging / PARTIAL_DIR / f"{index:06d}.tmp"
    if partial.exists():
        shutil.rmtree(partial)
    render_segment(partial, planned.spec)
    final = staging / planned.relpath
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(partial, final)
    return planned.spec.frames


def _validate(segments: int, seed: int, seconds: float, workers: int) -> None:
    if not isinstance(segments, int) or not 1 <= segments <= MAX_SEGMENTS:
        raise UsageError(
            f"--segments must be a whole number in 1..{MAX_SEGMENTS}, not {segments!r}"
        )
    if not isinstance(seed, int) or seed < 0:
        raise UsageError(f"--seed must be a whole number >= 0, got {seed!r}")
    finite = isinstance(seconds, (int, float)) and math.isfinite(seconds)
    if not (finite and 0 < seconds <= MAX_SECONDS):
        raise UsageError(f"--seconds must be a number in (0, {MAX_SECONDS:g}], got {seconds!r}")
    if not isinstance(workers, int) or workers < 1:
        raise UsageError(f"--workers must be a whole number >= 1, got {workers!r}")


def generate_synthetic(
    ws: Workspace, *, segments: int, seed: int, seconds: float = 60.0, workers: int = 1
) -> SyntheticResult:
    """The synthetic raw tree for these parameters: reused if published, else rendered."""
    _validate(segments, seed, seconds, workers)
    params = {"source": "synthetic", "segments": segments, "seed": seed, "seconds": float(seconds)}
    raw_id = artifact_id("raw", {}, params, SCHEMA_VERSION)
    root = ws.path("raw", raw_id)
    if ws.exists("raw", raw_id):
        log.info("cache hit: synthetic raw %s at %s", raw_id, root)
        return SyntheticResult(raw_id, root, segments, cached=True)
    plan = plan_segments(segments, seed, float(seconds))
    with ws.publishing(
        "raw", raw_id, inputs={}, parameters=params, schema_version=SCHEMA_VERSION
    ) as (staging, manifest):
        todo = [(i, p) for i, p in enumerate(plan) if not (staging / p.relpath).is_dir()]
        if len(todo) < len(plan):
            log.info(
                "resuming: %d of %d segments already rendered", len(plan) - len(todo), len(plan)
            )
        _render_all(staging, todo, total=len(plan), workers=workers)
        shutil.rmtree(staging / PARTIAL_DIR, ignore_errors=True)
        manifest.extra = {
            "source": "synthetic",
            "chunks": [CHUNK_DIR],
            "segments": [p.segment_id for p in plan],
            "routes": len({p.route_id for p in plan}),
        }
    log.info("synthetic raw %s: %d segments at %s", raw_id, segments, root)
    return SyntheticResult(raw_id, root, segments, cached=False)


def _render_all(
    staging: Path, todo: list[tuple[int, PlannedSegment]], *, total: int, workers: int
) -> None:
    """Render the missing segments, in this process or a pool, with a progress bar."""
    started, frames = time.monotonic(), 0
    with progress_bar("synthetic segments", total) as bar:
        bar.update(0, completed=total - len(todo))

        def done(count: int) -> None:
            nonlocal frames
            frames += count
            rate = frames / max(time.monotonic() - started, 1e-9)
            bar.update(0, advance=1, rate=f"{rate:.0f} frames/s")

        if workers == 1 or len(todo) <= 1:
            for index, planned in todo:
                done(_render_planned(staging, index, planned))
            return
        jobs = [(staging, i, p) for i, p in todo]
        try:
            run_in_pool(_render_planned, jobs, workers=min(workers, len(todo)), on_result=done)
        except BrokenProcessPool:
            raise PipelineError(
                "a synthetic render worker died (out of memory?); rerun to resume, "
                "or use fewer --workers"
            ) from None
