"""The synthetic source: real-format segments, signals in the pixels, caching, resume, errors."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
import zipfile

import av
import numpy as np
import pytest

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import SegmentDataError, discover_dir, discover_zip, open_segment
from pipeline.core.errors import UsageError
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.synthetic import generate as synthetic
from pipeline.synthetic.plan import plan_segments
from pipeline.synthetic.render import Renderer
from pipeline.synthetic.segment import (
    CURVE_THRESHOLD_DEG,
    frame_states,
    look_of,
    render_segment,
    segment_arrays,
)
from pipeline.synthetic.signals import RouteSignals
from tests.factories import raw as factories

SEGMENTS, SECONDS, SEED = 4, 3.0, 7


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> tuple:
    """One rendered raw tree shared by the read-only tests, with its plan."""
    ws = Workspace(tmp_path_factory.mktemp("ws"))
    root = factories.make_raw_tree(ws, segments=SEGMENTS, seconds=SECONDS, seed=SEED)
    plan = {p.segment_id: p for p in plan_segments(SEGMENTS, SEED, SECONDS)}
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
    root, plan = tree
    late = 0
    for ref in discover_dir(root):
        with open_segment(ref) as files:
            a = _arrays(files)
        delay = plan[ref.segment_id].spec.log_delay_s
        frames = a[layout.FRAME_TIMES]
        steps = np.diff(frames)
        assert np.all(steps > 0.04) and np.all(steps < 0.06)
        assert steps.std() > 0.0005  # jitter, not a perfect grid
        radar_t = np.unique(a[layout.RADAR_T])
        for t in (a[layout.SPEED_T], a[layout.STEERING_T], radar_t):
            if delay:  # as in real logs: 30-45 ms after the first frame
                assert t[0] == pytest.approx(frames[0] + delay, abs=1e-9)
            else:
                assert frames[0] - 1.0 < t[0] < frames[0]
            assert frames[-1] < t[-1] < frames[-1] + 1.0
        late += bool(delay)
        for t_name in (layout.SPEED_T, layout.STEERING_T):
            t = a[t_name]
            assert np.all(np.diff(t) > 0)
            assert 75 < 1.0 / np.median(np.diff(t)) < 90
        assert np.all(np.diff(a[layout.RADAR_T]) >= 0)
        assert 18 < 1.0 / np.median(np.diff(radar_t)) < 22
    assert 0 < late < len(plan)  # the fixture tree has both kinds


def test_some_segments_start_their_logs_after_the_first_frame():
    plan = plan_segments(64, 3, 60.0)
    delays = np.array([p.spec.log_delay_s for p in plan])
    late = delays[delays > 0]
    assert 0.2 < len(late) / len(plan) < 0.6
    assert np.all((late >= 0.030) & (late <= 0.045))
    spec = dataclasses.replace(plan[0].spec, frames=40, log_delay_s=0.0)
    early, _, _ = segment_arrays(spec)
    delayed, _, _ = segment_arrays(dataclasses.replace(spec, log_delay_s=0.04))
    assert np.array_equal(early[layout.FRAME_TIMES], delayed[layout.FRAME_TIMES])
    assert delayed[layout.SPEED_T][0] > early[layout.FRAME_TIMES][0] > early[layout.SPEED_T][0]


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
        clear = np.abs(steering) > CURVE_THRESHOLD_DEG + 0.5
        assert np.all(curve[clear & (steering > 0)] == "left")
        assert np.all(curve[clear & (steering < 0)] == "right")
        assert np.all(curve[np.abs(steering) < CURVE_THRESHOLD_DEG - 0.5] == "straight")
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
    signals = RouteSignals(spec.route_seed, spec.route_time_s + 100)
    states = frame_states(spec, signals, frame_t[:2])
    rendered = Renderer(look_of(spec)).draw(states[1]).astype(int)
    assert np.abs(frames[1].astype(int) - rendered).mean() < 4.0
    assert np.abs(frames[1].astype(int) - frames[0].astype(int)).mean() > 0.1  # it moves


# ---- the scene carries the signals (rendered directly, no encoding) ----


# ---- the plan: routes, short segments, frame-time mismatches ----


# ---- the artefact: cache hit, resume, determinism, argument errors ----


def test_second_call_is_a_cache_hit(tmp_path, monkeypatch, caplog):
    ws = Workspace(tmp_path)
    first = synthetic.generate_synthetic(ws, segments=1, seed=0, seconds=0.5)
    assert not first.cache_hit and ws.exists("raw", first.raw_id)
    assert ws.manifest("raw", first.raw_id).parameters["segments"] == 1

    def fail(*_args):
        raise AssertionError("rendered again")

    monkeypatch.setattr(synthetic, "render_segment", fail)
    with caplog.at_level(logging.INFO, logger="pipeline"):
        again = synthetic.generate_synthetic(ws, segments=1, seed=0, seconds=0.5)
    assert again.cache_hit and again.raw_id == first.raw_id and again.root == first.root
    assert "cache hit" in caplog.text


def test_interrupted_run_resumes_without_rerendering(tmp_path, monkeypatch):
    ws = Workspace(tmp_path)
    real = render_segment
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
