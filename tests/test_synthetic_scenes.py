"""The synthetic scenes: pixels follow the signals and attributes, routes and plans vary."""

from __future__ import annotations

import dataclasses
import re

import cv2
import numpy as np

from pipeline.comma2k19 import layout
from pipeline.synthetic.plan import SegmentSpec, plan_segments
from pipeline.synthetic.render import (
    DASH_PERIOD_M,
    HORIZON_ROW,
    FrameState,
    Look,
    Renderer,
    Vehicle,
)
from pipeline.synthetic.segment import frame_states, radar_arrays, scene_record
from pipeline.synthetic.signals import RouteSignals

LEAD_REGION = (slice(int(HORIZON_ROW) - 40, int(HORIZON_ROW) + 200), slice(380, 784))


def _draw(look: Look = Look(), **state) -> np.ndarray:
    values = {"steering_deg": 0.0, "travelled_m": 10.0, **state}
    return Renderer(look).draw(FrameState(**values)).copy()


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(float)


def test_lead_vehicle_size_follows_its_distance():
    car = (40, 40, 170)
    empty = _draw()
    near = _draw(vehicles=(Vehicle(10.0, 0.0, car),))
    far = _draw(vehicles=(Vehicle(60.0, 0.0, car),))
    changed_near = np.any(near[LEAD_REGION] != empty[LEAD_REGION], axis=-1).sum()
    changed_far = np.any(far[LEAD_REGION] != empty[LEAD_REGION], axis=-1).sum()
    assert changed_near > 10 * changed_far > 0
    rows_near = np.nonzero(np.any(near != empty, axis=-1).any(axis=1))[0]
    rows_far = np.nonzero(np.any(far != empty, axis=-1).any(axis=1))[0]
    assert rows_near.max() > rows_far.max()  # a nearer car sits lower in the image


def test_fog_washes_out_contrast():
    scene = {"vehicles": (Vehicle(25.0, 0.0, (40, 40, 170)),)}
    clear = _grey(_draw(Look(weather="clear"), **scene))
    fog = _grey(_draw(Look(weather="fog"), **scene))
    assert fog.std() < 0.6 * clear.std()
    road = slice(int(HORIZON_ROW), None)
    assert fog[road].std() < 0.8 * clear[road].std()
    far_rows = slice(int(HORIZON_ROW), int(HORIZON_ROW) + 30)
    assert fog[far_rows].std() < 0.5 * clear[far_rows].std()


def test_lane_lines_curve_with_the_steering_angle():
    row = int(HORIZON_ROW) + 25

    def yellow_column(steering: float) -> float:
        image = _draw(Look(lane_count=2), steering_deg=steering)[row].astype(int)
        return float(np.argmax(image[:, 2] - image[:, 0]))  # the yellow left edge line

    assert yellow_column(20.0) < yellow_column(0.0) - 50  # left curve moves it left
    assert yellow_column(-20.0) > yellow_column(0.0) + 50


def test_speed_moves_the_road_texture():
    look = Look(lane_count=3, ego_lane=1)
    a = _draw(look, travelled_m=0.0)
    road = slice(int(HORIZON_ROW) + 20, None)
    assert np.array_equal(a, _draw(look, travelled_m=0.0))
    assert np.any(a[road] != _draw(look, travelled_m=1.5)[road])
    assert np.array_equal(a, _draw(look, travelled_m=DASH_PERIOD_M * 100))


def test_time_of_day_weather_works_and_lanes_change_the_pixels():
    day, dusk, night = (_grey(_draw(Look(time_of_day=t))).mean() for t in ("day", "dusk", "night"))
    assert day > dusk > night
    lit = _draw(Look(time_of_day="night"), vehicles=(Vehicle(20.0, 0.0, (40, 40, 170)),))
    assert np.sum((lit[..., 2] > 200) & (lit[..., 1] < 90)) > 20  # tail lights glow

    def orange(image: np.ndarray) -> int:
        b, g, r = (image[..., i].astype(int) for i in range(3))
        return int(np.sum((r > 200) & (g > 80) & (g < 160) & (b < 80)))

    assert orange(_draw(Look(road_works=True))) > 200 > orange(_draw(Look()))
    rain = _draw(Look(weather="rain"), rain_seed=1)
    assert np.any(rain != _draw(Look(weather="rain"), rain_seed=2))
    assert np.array_equal(rain, _draw(Look(weather="rain"), rain_seed=1))

    def road_width(lanes: int) -> int:
        row = _draw(Look(lane_count=lanes, ego_lane=lanes // 2))[int(HORIZON_ROW) + 15].astype(int)
        return int(np.sum(row[:, 1] - row[:, 2] < 20))  # not green grass

    widths = [road_width(n) for n in (1, 2, 3, 4)]
    assert widths == sorted(widths) and widths[3] > 2 * widths[0]


def test_traffic_density_puts_vehicles_in_other_lanes():
    base = plan_segments(1, 0, 2.0)[0].spec
    counts = {}
    for traffic in ("light", "medium", "heavy"):
        spec = dataclasses.replace(base, traffic=traffic, lane_count=3, ego_lane=1)
        signals = RouteSignals(spec.route_seed, 100.0)
        state = frame_states(spec, signals, np.array([spec.boot_start_s]))[0]
        others = [v for v in state.vehicles if abs(v.lateral_m) > 2.5]
        assert all(abs(abs(v.lateral_m) - 3.6) < 0.5 for v in others)
        counts[traffic] = len(others)
    assert counts["light"] < counts["medium"] < counts["heavy"]


def test_lead_gaps_drop_the_lead_and_a_new_track_follows():
    route_seed = next(seed for seed in range(100) if len(RouteSignals(seed, 300.0).gaps) > 1)
    signals = RouteSignals(route_seed, 300.0)
    gap_start, gap_end = signals.gaps[0]
    spec = SegmentSpec(
        seed=1,
        route_seed=route_seed,
        route_time_s=gap_start - 2.0,
        boot_start_s=500.0,
        frames=int((gap_end - gap_start + 4.0) * 20),
    )
    frame_t = spec.boot_start_s + np.arange(spec.frames) * 0.05
    scene = scene_record(spec, signals, frame_t)
    lead = np.array(scene["per_frame"]["lead_vehicle"])
    in_gap = (spec.route_time(frame_t) >= gap_start) & (spec.route_time(frame_t) < gap_end)
    assert np.all(lead[in_gap] == "none") and np.all(lead[~in_gap] != "none")
    missing = np.array([d is None for d in scene["per_frame"]["lead_distance_m"]])
    assert np.array_equal(missing, in_gap)
    radar_t = spec.boot_start_s + np.arange(spec.frames) * 0.05 + 0.01
    t, value = radar_arrays(spec, signals, radar_t)
    lead_rows = np.abs(value[:, layout.RADAR_LATERAL]) < 1.5
    tau = spec.route_time(t[lead_rows])
    assert not np.any((tau >= gap_start) & (tau < gap_end))
    before, after = value[lead_rows][tau < gap_start], value[lead_rows][tau >= gap_end]
    assert after[0, layout.RADAR_NEW_TRACK] == 1 and np.all(after[1:, layout.RADAR_NEW_TRACK] == 0)
    assert after[0, layout.RADAR_ADDRESS] != before[-1, layout.RADAR_ADDRESS]


def test_signals_cover_the_concepts_later_stages_learn():
    lead, curve, distance, speed = [], [], [], []
    for planned in plan_segments(30, 2, 60.0):
        spec = planned.spec
        signals = RouteSignals(spec.route_seed, spec.route_time_s + 100.0)
        frame_t = spec.boot_start_s + np.arange(spec.frames) * 0.05
        scene = scene_record(spec, signals, frame_t)
        lead += scene["per_frame"]["lead_vehicle"]
        curve += scene["per_frame"]["curve"]
        distance += [d for d in scene["per_frame"]["lead_distance_m"] if d is not None]
        speed += signals.speed_mps(spec.route_time(frame_t)).tolist()
    lead, curve = np.array(lead), np.array(curve)
    assert np.mean(lead != "none") > 0.8 and np.mean(lead == "none") > 0.0
    assert np.mean(lead == "near") > 0.1 and np.mean(lead == "far") > 0.1
    assert all(np.mean(curve == c) > 0.1 for c in ("left", "right", "straight"))
    assert 8.0 <= min(distance) < 20.0 and 60.0 < max(distance) <= 80.0
    assert 15.0 <= min(speed) < 20.0 and 28.0 < max(speed) <= 33.0


def test_plan_groups_routes_and_varies_lengths():
    plan = plan_segments(64, 3, 60.0)
    assert len(plan) == 64
    by_route: dict[str, list[int]] = {}
    for p in plan:
        dongle, route = p.route_id.split("|")
        assert re.fullmatch(r"[0-9a-f]{16}", dongle)
        assert re.fullmatch(r"\d{4}-\d\d-\d\d--\d\d-\d\d-\d\d", route)
        by_route.setdefault(p.route_id, []).append(p.number)
    assert all(n == list(range(len(n))) and 1 <= len(n) <= 4 for n in by_route.values())
    assert len(by_route) > 10
    short = [p.spec.frames for p in plan if p.spec.frames < 1200]
    assert 0.09 <= len(short) / len(plan) <= 0.16
    assert all(30 * 20 <= f <= 55 * 20 for f in short)
    deltas = {p.spec.frame_times_delta for p in plan}
    assert 0 in deltas and deltas - {0} and deltas <= {-2, -1, 0, 1, 2}
    for field in ("time_of_day", "weather", "traffic"):
        assert len({getattr(p.spec, field) for p in plan}) == 3, field
    assert {p.spec.lane_count for p in plan} == {1, 2, 3, 4}
    assert {p.spec.road_works for p in plan} == {True, False}
    assert plan_segments(64, 3, 60.0) == plan


def test_short_segments_scale_with_seconds():
    plan = plan_segments(40, 1, 8.0)
    short = [p.spec.frames for p in plan if p.spec.frames < 160]
    assert short and all(0.5 * 160 <= f <= 0.9 * 160 for f in short)
