"""The synthetic source: real-format segments, signals in the pixels, caching, resume, errors."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import re
import shutil
import zipfile

import av
import cv2
import numpy as np
import pytest

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import SegmentDataError, discover_dir, discover_zip, open_segment
from pipeline.core.errors import UsageError
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.synthetic import generate as synthetic
from pipeline.synthetic.render import (
    DASH_PERIOD_M,
    HORIZON_ROW,
    FrameState,
    Look,
    Renderer,
    Vehicle,
)
from tests import factories

SEGMENTS, SECONDS, SEED = 4, 3.0, 7


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> tuple:
    """One rendered raw tree shared by the read-only tests, with its plan."""
    ws = Workspace(tmp_path_factory.mktemp("ws"))
    root = factories.make_raw_tree(ws, segments=SEGMENTS, seconds=SECONDS, seed=SEED)
    plan = {p.segment_id: p for p in synthetic.plan_segments(SEGMENTS, SEED, SECONDS)}
    return root, plan


def _decode(files) -> list[np.ndarray]:
    with files.open_video() as fh, av.open(fh, format="hevc") as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "hevc"
        return [f.to_ndarray(format="bgr24") for f in container.decode(stream)]


def _arrays(files) -> dict[str, np.ndarray]:
    return {name: files.load_array(name) for name in layout.REQUIRED_ARRAYS}


def test_segments_read_with_the_real_readers(tree):
    root, plan = tree
    refs = discover_dir(root)
    assert sorted(r.segment_id for r in refs) == sorted(plan)
    assert all(r.chunk == 1 and "|" in r.route_id for r in refs)
    for ref in refs:
        with open_segment(ref) as files:
            a = _arrays(files)
            frames = _decode(files)
            scene = files.load_scene()
        assert all(v.dtype == np.float64 for v in a.values())
        assert a[layout.FRAME_TIMES].ndim == 1
        assert a[layout.SPEED_VALUE].shape == (len(a[layout.SPEED_T]), 1)
        assert a[layout.STEERING_VALUE].shape == (len(a[layout.STEERING_T]),)
        assert a[layout.RADAR_VALUE].shape == (len(a[layout.RADAR_T]), layout.RADAR_COLUMNS)
        assert frames[0].shape == (layout.VIDEO_HEIGHT, layout.VIDEO_WIDTH, 3)
        assert len(frames) == plan[ref.segment_id].spec.frames
        assert abs(len(frames) - len(a[layout.FRAME_TIMES])) <= 2
        per_frame = scene["per_frame"]
        assert all(len(v) == len(frames) for v in per_frame.values())
        for field, allowed in layout.SCENE_VALUES.items():
            values = per_frame.get(field, [scene["static"].get(field)])
            assert set(values) <= set(allowed), field
        assert scene["static"]["lane_count"] in (1, 2, 3, 4)
        assert isinstance(scene["static"]["road_works"], bool)


def test_arrays_are_plain_npy_files_without_extension(tree):
    root, _ = tree
    segment = factories.segment_dirs(root)[0]
    for name in layout.REQUIRED_ARRAYS:
        path = segment / name
        assert path.is_file() and not path.with_name(path.name + ".npy").exists()
        assert path.read_bytes()[:6] == b"\x93NUMPY"


def test_clocks_are_monotonic_jittered_and_shared(tree):
    root, _ = tree
    for ref in discover_dir(root):
        with open_segment(ref) as files:
            a = _arrays(files)
        frames = a[layout.FRAME_TIMES]
        steps = np.diff(frames)
        assert np.all(steps > 0.04) and np.all(steps < 0.06)
        assert steps.std() > 0.0005  # jitter, not a perfect grid
        for t_name in (layout.SPEED_T, layout.STEERING_T):
            t = a[t_name]
            assert np.all(np.diff(t) > 0)
            assert t[0] < frames[0] < frames[-1] < t[-1] < frames[-1] + 1.0
            assert t[0] > frames[0] - 1.0
            assert 75 < 1.0 / np.median(np.diff(t)) < 90
        radar_t = np.unique(a[layout.RADAR_T])
        assert np.all(np.diff(a[layout.RADAR_T]) >= 0)
        assert radar_t[0] < frames[0] + 0.1 and radar_t[-1] > frames[-1] - 0.1
        assert 18 < 1.0 / np.median(np.diff(radar_t)) < 22


def test_consecutive_segments_continue_the_route_clock(tree):
    root, plan = tree
    by_route: dict[str, list] = {}
    for p in plan.values():
        by_route.setdefault(p.route_id, []).append(p)
    multi = [sorted(ps, key=lambda p: p.number) for ps in by_route.values() if len(ps) > 1]
    assert multi, "the plan should have a route with several segments"
    first, second = multi[0][:2]
    starts = []
    for p in (first, second):
        with open_segment(next(r for r in discover_dir(root) if r.segment_id == p.segment_id)) as f:
            starts.append(f.load_array(layout.FRAME_TIMES)[0])
    assert starts[1] - starts[0] == pytest.approx(SECONDS, abs=0.02)


def test_radar_has_several_tracks_and_the_lead_matches_the_scene(tree):
    root, _ = tree
    matched = 0
    for ref in discover_dir(root):
        with open_segment(ref) as files:
            a = _arrays(files)
            scene = files.load_scene()
        t, value = a[layout.RADAR_T], a[layout.RADAR_VALUE]
        _, counts = np.unique(t, return_counts=True)
        assert np.median(counts) >= 2
        assert set(np.unique(value[:, layout.RADAR_NEW_TRACK])) <= {0.0, 1.0}
        assert np.all(np.isnan(value[:, 3:5]))
        frame_t = a[layout.FRAME_TIMES]
        mismatched = 0
        for i, truth in enumerate(scene["per_frame"]["lead_distance_m"][: len(frame_t)]):
            sample = t[np.argmin(np.abs(t - frame_t[i]))]
            rows = value[(t == sample) & (np.abs(value[:, layout.RADAR_LATERAL]) < 1.5)]
            assert len(rows) <= 1
            if (truth is None) != (len(rows) == 0):
                mismatched += 1  # only next to the start or end of a lead gap
            elif truth is not None:
                assert rows[0, layout.RADAR_FORWARD] == pytest.approx(truth, abs=1.0)
                matched += 1
        assert mismatched <= 4
        others = value[np.abs(value[:, layout.RADAR_LATERAL]) >= 1.5]
        assert np.all(np.abs(others[:, layout.RADAR_LATERAL]) > 2.5)
    assert matched > 0


def test_scene_labels_follow_the_can_and_radar_signals(tree):
    root, _ = tree
    for ref in discover_dir(root):
        with open_segment(ref) as files:
            a = _arrays(files)
            scene = files.load_scene()
        frame_t = a[layout.FRAME_TIMES]
        n = min(len(frame_t), len(scene["per_frame"]["curve"]))
        steering = np.interp(frame_t[:n], a[layout.STEERING_T], a[layout.STEERING_VALUE])
        curve = np.array(scene["per_frame"]["curve"][:n])
        clear = np.abs(steering) > synthetic.CURVE_THRESHOLD_DEG + 0.5
        assert np.all(curve[clear & (steering > 0)] == "left")
        assert np.all(curve[clear & (steering < 0)] == "right")
        assert np.all(curve[np.abs(steering) < synthetic.CURVE_THRESHOLD_DEG - 0.5] == "straight")
        for label, distance in zip(
            scene["per_frame"]["lead_vehicle"], scene["per_frame"]["lead_distance_m"], strict=True
        ):
            expected = "none" if distance is None else "near" if distance < 30 else "far"
            assert label == expected
        speed = a[layout.SPEED_VALUE][:, 0]
        assert np.all((speed > 14) & (speed < 34))
        assert np.all(np.abs(a[layout.STEERING_VALUE]) <= 30.5)


def test_decoded_video_is_the_rendered_scene(tree):
    root, plan = tree
    ref = discover_dir(root)[0]
    with open_segment(ref) as files:
        frames = _decode(files)
        frame_t = files.load_array(layout.FRAME_TIMES)
    spec = plan[ref.segment_id].spec
    signals = synthetic.RouteSignals(spec.route_seed, spec.route_time_s + 100)
    states = synthetic.frame_states(spec, signals, frame_t[:2])
    rendered = Renderer(synthetic.look_of(spec)).draw(states[1]).astype(int)
    assert np.abs(frames[1].astype(int) - rendered).mean() < 4.0
    assert np.abs(frames[1].astype(int) - frames[0].astype(int)).mean() > 0.1  # it moves


# ---- the scene carries the signals (rendered directly, no encoding) ----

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
    base = synthetic.plan_segments(1, 0, 2.0)[0].spec
    counts = {}
    for traffic in ("light", "medium", "heavy"):
        spec = dataclasses.replace(base, traffic=traffic, lane_count=3, ego_lane=1)
        signals = synthetic.RouteSignals(spec.route_seed, 100.0)
        state = synthetic.frame_states(spec, signals, np.array([spec.boot_start_s]))[0]
        others = [v for v in state.vehicles if abs(v.lateral_m) > 2.5]
        assert all(abs(abs(v.lateral_m) - 3.6) < 0.5 for v in others)
        counts[traffic] = len(others)
    assert counts["light"] < counts["medium"] < counts["heavy"]


def test_lead_gaps_drop_the_lead_and_a_new_track_follows():
    route_seed = next(
        seed for seed in range(100) if len(synthetic.RouteSignals(seed, 300.0).gaps) > 1
    )
    signals = synthetic.RouteSignals(route_seed, 300.0)
    gap_start, gap_end = signals.gaps[0]
    spec = synthetic.SegmentSpec(
        seed=1,
        route_seed=route_seed,
        route_time_s=gap_start - 2.0,
        boot_start_s=500.0,
        frames=int((gap_end - gap_start + 4.0) * 20),
    )
    frame_t = spec.boot_start_s + np.arange(spec.frames) * 0.05
    scene = synthetic.scene_record(spec, signals, frame_t)
    lead = np.array(scene["per_frame"]["lead_vehicle"])
    in_gap = (spec.route_time(frame_t) >= gap_start) & (spec.route_time(frame_t) < gap_end)
    assert np.all(lead[in_gap] == "none") and np.all(lead[~in_gap] != "none")
    missing = np.array([d is None for d in scene["per_frame"]["lead_distance_m"]])
    assert np.array_equal(missing, in_gap)
    radar_t = spec.boot_start_s + np.arange(spec.frames) * 0.05 + 0.01
    t, value = synthetic.radar_arrays(spec, signals, radar_t)
    lead_rows = np.abs(value[:, layout.RADAR_LATERAL]) < 1.5
    tau = spec.route_time(t[lead_rows])
    assert not np.any((tau >= gap_start) & (tau < gap_end))
    before, after = value[lead_rows][tau < gap_start], value[lead_rows][tau >= gap_end]
    assert after[0, layout.RADAR_NEW_TRACK] == 1 and np.all(after[1:, layout.RADAR_NEW_TRACK] == 0)
    assert after[0, layout.RADAR_ADDRESS] != before[-1, layout.RADAR_ADDRESS]


def test_signals_cover_the_concepts_later_stages_learn():
    lead, curve, distance, speed = [], [], [], []
    for planned in synthetic.plan_segments(30, 2, 60.0):
        spec = planned.spec
        signals = synthetic.RouteSignals(spec.route_seed, spec.route_time_s + 100.0)
        frame_t = spec.boot_start_s + np.arange(spec.frames) * 0.05
        scene = synthetic.scene_record(spec, signals, frame_t)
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


# ---- the plan: routes, short segments, frame-time mismatches ----


def test_plan_groups_routes_and_varies_lengths():
    plan = synthetic.plan_segments(64, 3, 60.0)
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
    assert synthetic.plan_segments(64, 3, 60.0) == plan


def test_short_segments_scale_with_seconds():
    plan = synthetic.plan_segments(40, 1, 8.0)
    short = [p.spec.frames for p in plan if p.spec.frames < 160]
    assert short and all(0.5 * 160 <= f <= 0.9 * 160 for f in short)


# ---- the artefact: cache hit, resume, determinism, argument errors ----


def test_second_call_is_a_cache_hit(tmp_path, monkeypatch, caplog):
    ws = Workspace(tmp_path)
    first = synthetic.generate_synthetic(ws, segments=1, seed=0, seconds=0.5)
    assert not first.cached and ws.exists("raw", first.raw_id)
    assert ws.manifest("raw", first.raw_id).parameters["segments"] == 1

    def fail(*_args):
        raise AssertionError("rendered again")

    monkeypatch.setattr(synthetic, "render_segment", fail)
    with caplog.at_level(logging.INFO, logger="pipeline"):
        again = synthetic.generate_synthetic(ws, segments=1, seed=0, seconds=0.5)
    assert again.cached and again.raw_id == first.raw_id and again.root == first.root
    assert "cache hit" in caplog.text


def test_interrupted_run_resumes_without_rerendering(tmp_path, monkeypatch):
    ws = Workspace(tmp_path)
    real = synthetic.render_segment
    calls = []

    def interrupted(out_dir, spec):
        if calls:
            real(out_dir, spec)
            raise KeyboardInterrupt
        calls.append(spec)
        real(out_dir, spec)

    monkeypatch.setattr(synthetic, "render_segment", interrupted)
    with pytest.raises(KeyboardInterrupt):
        synthetic.generate_synthetic(ws, segments=3, seed=5, seconds=0.5)
    raw_id = artifact_id(
        "raw",
        {},
        {"source": "synthetic", "segments": 3, "seed": 5, "seconds": 0.5},
        synthetic.SCHEMA_VERSION,
    )
    staging = ws.staging_path("raw", raw_id)
    assert not ws.exists("raw", raw_id)
    finished = factories.segment_dirs(staging)
    assert len(finished) == 1
    kept = (finished[0] / layout.VIDEO).stat()

    resumed = []
    monkeypatch.setattr(synthetic, "render_segment", lambda o, s: (resumed.append(s), real(o, s)))
    result = synthetic.generate_synthetic(ws, segments=3, seed=5, seconds=0.5)
    assert len(resumed) == 2 and calls[0] not in resumed
    assert len(discover_dir(result.root)) == 3
    assert not (result.root / synthetic.PARTIAL_DIR).exists()
    reused = result.root / finished[0].relative_to(staging) / layout.VIDEO
    assert reused.stat().st_ino == kept.st_ino


def test_same_seed_gives_identical_arrays_in_a_pool_too(tmp_path):
    one = synthetic.generate_synthetic(
        Workspace(tmp_path / "a"), segments=2, seed=11, seconds=0.5, workers=1
    )
    two = synthetic.generate_synthetic(
        Workspace(tmp_path / "b"), segments=2, seed=11, seconds=0.5, workers=2
    )
    other = synthetic.generate_synthetic(
        Workspace(tmp_path / "c"), segments=2, seed=12, seconds=0.5
    )
    assert one.raw_id == two.raw_id != other.raw_id
    dirs_one, dirs_two = factories.segment_dirs(one.root), factories.segment_dirs(two.root)
    assert [d.relative_to(one.root) for d in dirs_one] == [
        d.relative_to(two.root) for d in dirs_two
    ]
    for a, b in zip(dirs_one, dirs_two, strict=True):
        for name in layout.REQUIRED_ARRAYS:
            assert np.array_equal(np.load(a / name), np.load(b / name), equal_nan=True), name
        assert (a / layout.SCENE_FILE).read_text() == (b / layout.SCENE_FILE).read_text()
    first_other = factories.segment_dirs(other.root)[0]
    assert not np.array_equal(
        np.load(dirs_one[0] / layout.FRAME_TIMES), np.load(first_other / layout.FRAME_TIMES)
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"segments": 0},
        {"segments": -3},
        {"seconds": 0.0},
        {"seconds": -1.0},
        {"seconds": float("nan")},
        {"seconds": 1e12},
        {"segments": 1_000_000_000},
        {"workers": 0},
        {"seed": -1},
    ],
)
def test_bad_arguments_are_usage_errors(tmp_path, kwargs):
    args = {"segments": 1, "seed": 0, "seconds": 1.0, "workers": 1, **kwargs}
    with pytest.raises(UsageError):
        synthetic.generate_synthetic(Workspace(tmp_path), **args)
    assert not (tmp_path / "raw").exists()


# ---- the factories other stages use ----


def test_damage_helpers(tree, tmp_path):
    root, _ = tree
    copy = factories.copy_tree(root, tmp_path / "copy")
    segments = factories.segment_dirs(copy)
    assert len(segments) == SEGMENTS
    first, second, third, fourth = segments

    factories.delete_array(first, layout.SPEED_VALUE)
    factories.fill_nan(second, "steering_angle")
    factories.make_empty(third, "radar")
    start, end = factories.cut_coverage_gap(fourth, 0.5, 1.5)
    refs = {r.segment_id: r for r in discover_dir(copy)}

    def ref_of(folder):
        return refs[f"{folder.parent.name}/{folder.name}"]

    with open_segment(ref_of(first)) as files, pytest.raises(SegmentDataError) as info:
        files.load_array(layout.SPEED_VALUE)
    assert info.value.reason == "missing_array"
    with open_segment(ref_of(second)) as files:
        assert np.all(np.isnan(files.load_array(layout.STEERING_VALUE)))
    with open_segment(ref_of(third)) as files:
        assert files.load_array(layout.RADAR_VALUE).shape == (0, layout.RADAR_COLUMNS)
        assert files.load_array(layout.RADAR_T).shape == (0,)
    with open_segment(ref_of(fourth)) as files:
        for name in (layout.SPEED_T, layout.STEERING_T):
            t = files.load_array(name)
            assert not np.any((t >= start) & (t <= end)) and t[0] < start and t[-1] > end
        assert len(files.load_array(layout.SPEED_VALUE)) == len(files.load_array(layout.SPEED_T))

    factories.truncate_video(first, 0.3)
    with open_segment(ref_of(first)) as files:
        assert 0 < len(_decode_tolerant(files)) < SECONDS * 20
    factories.corrupt_video(second)
    with open_segment(ref_of(second)) as files:
        assert len(_decode_tolerant(files)) < SECONDS * 20


def _decode_tolerant(files) -> list:
    """Frames that decode before the stream breaks."""
    frames = []
    with (
        files.open_video() as fh,
        av.open(fh, format="hevc") as container,
        contextlib.suppress(av.error.FFmpegError),
    ):
        frames.extend(container.decode(video=0))
    return frames


def test_zip_tree_is_a_chunk_archive(tree, tmp_path):
    root, plan = tree
    path = factories.zip_tree(root, tmp_path / "Chunk_1.zip", {"../evil": b"x"})
    refs, unsafe = discover_zip(path)
    assert sorted(r.segment_id for r in refs) == sorted(plan)
    assert [u.segment_id for u in unsafe] == ["../evil"]
    with zipfile.ZipFile(path) as archive:
        assert all(n.startswith("Chunk_1/") for n in archive.namelist() if n != "../evil")
    single = factories.copy_segment(factories.segment_dirs(root)[0], tmp_path / "one")
    assert [r.segment_id for r in discover_dir(tmp_path / "one")] == [
        f"{single.parent.name}/{single.name}"
    ]
    shutil.rmtree(tmp_path / "one")
