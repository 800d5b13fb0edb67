"""One synthetic segment on disk: jittered clocks, CAN and radar arrays, scene.json, video."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.comma2k19 import layout
from pipeline.synthetic.plan import SegmentSpec
from pipeline.synthetic.render import (
    LANE_WIDTH_M,
    FrameState,
    Look,
    Renderer,
    Vehicle,
    encode_video,
)
from pipeline.synthetic.signals import CAR_COLOURS, RADAR_RANGE_M, TRAFFIC_VEHICLES, RouteSignals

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


TRUCK = {"width_m": 2.5, "height_m": 3.2}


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


def _log_clock(
    rng: np.random.Generator,
    span: tuple[float, float],
    lead_s: tuple[float, float],
    delay_s: float,
    hz_jitter: tuple[float, float],
) -> np.ndarray:
    """A log's own clock around the video span (first, last frame time).

    It starts lead_s (drawn) before the first frame, or delay_s after it when delay_s > 0, and
    ends lead_s after the last frame; both draws are made either way, so a segment's other
    arrays do not depend on the delay.
    """
    first, last = span
    before, after = rng.uniform(*lead_s), rng.uniform(*lead_s)
    start = first + delay_s if delay_s > 0 else first - before
    return _clock(rng, start, last + after, *hz_jitter)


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
        # Radar convention: lead_distance_m = RADAR_FORWARD + LEAD_DISTANCE_OFFSET_M.
        block[:, layout.RADAR_FORWARD] = forward[1:][keep] - layout.LEAD_DISTANCE_OFFSET_M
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
    """How a segment's scene attributes look when rendered."""
    return Look(spec.time_of_day, spec.weather, spec.lane_count, spec.ego_lane, spec.road_works)


def save_array(path: Path, array: np.ndarray) -> None:
    """np.save to an extensionless file, as Comma2k19 stores every array."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        np.save(fh, array)


def segment_arrays(spec: SegmentSpec) -> tuple[dict[str, np.ndarray], RouteSignals, np.ndarray]:
    """A segment's arrays by layout name, its route's signals and its video frame times."""
    rng = np.random.default_rng([spec.seed, 10])
    sig = RouteSignals(spec.route_seed, spec.route_time_s + spec.frames * FRAME_DT + 10.0)
    times = _frame_clock(rng, spec)
    span = (float(times[0]), float(times[-1]))
    can = (CAN_HZ, CAN_JITTER_S)
    speed_t, steering_t = (
        _log_clock(rng, span, (0.1, 0.6), spec.log_delay_s, can) for _ in range(2)
    )
    speed = sig.speed_mps(spec.route_time(speed_t)) + rng.normal(0.0, SPEED_NOISE, len(speed_t))
    steering = sig.steering_deg(spec.route_time(steering_t))
    steering = np.round(steering + rng.normal(0.0, STEERING_NOISE, len(steering_t)), 1)
    radar_clock = (RADAR_HZ, RADAR_JITTER_S)
    radar_t = _log_clock(rng, span, (0.05, 0.3), spec.log_delay_s, radar_clock)
    arrays = {
        layout.FRAME_TIMES: times[: spec.frames + spec.frame_times_delta],
        layout.SPEED_T: speed_t,
        layout.SPEED_VALUE: speed[:, None],
        layout.STEERING_T: steering_t,
        layout.STEERING_VALUE: steering,
    }
    arrays[layout.RADAR_T], arrays[layout.RADAR_VALUE] = radar_arrays(spec, sig, radar_t)
    arrays = {k: np.ascontiguousarray(v, np.float64) for k, v in arrays.items()}
    return arrays, sig, times[: spec.frames]


def render_segment(out_dir: Path, spec: SegmentSpec) -> None:
    """Write one Comma2k19 segment folder (video, frame times, CAN, radar, scene.json)."""
    arrays, sig, t_frames = segment_arrays(spec)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, array in arrays.items():
        save_array(out_dir / name, array)
    (out_dir / layout.SCENE_FILE).write_text(json.dumps(scene_record(spec, sig, t_frames)))
    renderer = Renderer(look_of(spec))
    states = frame_states(spec, sig, t_frames)
    encode_video(out_dir / layout.VIDEO, (renderer.draw(s) for s in states))
