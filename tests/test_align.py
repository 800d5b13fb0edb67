"""Time alignment: the frame grid, CAN interpolation with gaps, lead selection from radar."""

import numpy as np
import pytest

from pipeline.comma2k19 import layout
from pipeline.comma2k19.segment import SegmentDataError
from pipeline.prepare.align import (
    RadarLog,
    check_radar,
    check_signal,
    frame_grid,
    grid_start_frame,
    interpolate_signal,
    select_lead,
)

LEAD = {"lateral_m": 1.5, "max_age_s": 0.1, "max_distance_m": 250.0}


def _track(forward: float, lateral: float, rel_speed: float, address: int) -> list[float]:
    return [forward, lateral, rel_speed, np.nan, np.nan, address, 0]


def _radar(rows: list[tuple[float, list[float]]]) -> RadarLog:
    return check_radar(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))


def test_grid_takes_nearest_frame_by_time_not_index():
    rng = np.random.default_rng(0)
    times = 100 + np.arange(200) * 0.05 + rng.uniform(-0.004, 0.004, 200)
    times[50:] += 0.02  # a hiccup: index-based decimation would drift from here on
    index, grid = frame_grid(times, 4.0, 40)
    assert len(index) == 40
    expected = [int(np.argmin(np.abs(times - g))) for g in grid]
    assert index.tolist() == expected
    assert np.all(np.abs(times[index] - grid) <= 0.03)


def test_grid_stops_at_last_frame():
    times = np.arange(30) * 0.05
    index, grid = frame_grid(times, 4.0, 240)
    assert grid[-1] <= times[-1] + 0.025 and len(index) == 6


def test_interpolation_flags_outside_coverage_and_gaps():
    t = np.concatenate([np.arange(0, 1, 0.01), np.arange(2, 3, 0.01)])
    values = t * 2
    query = np.array([-0.5, 0.5, 1.5, 2.5, 3.5])
    out, covered = interpolate_signal(t, values, query, max_gap_s=0.5)
    assert covered.tolist() == [False, True, False, True, False]
    assert np.isnan(out[[0, 2, 4]]).all()
    assert out[1] == pytest.approx(1.0) and out[3] == pytest.approx(5.0)


def test_signal_checks_reject_nan_empty_and_shape():
    t = np.arange(5.0)
    assert check_signal("speed", t, np.ones((5, 1)))[1].shape == (5,)
    for values, reason in (
        (np.array([1, np.nan, 1, 1, 1.0]), "nan_in_array"),
        (np.ones(4), "shape_mismatch"),
    ):
        with pytest.raises(SegmentDataError) as err:
            check_signal("speed", t, values)
        assert err.value.reason == reason
    with pytest.raises(SegmentDataError) as err:
        check_signal("speed", np.zeros(0), np.zeros(0))
    assert err.value.reason == "empty_array"


def test_lead_is_nearest_in_lane_and_recent():
    rows = []
    for ts in np.arange(0, 2, 0.05):
        rows.append((ts, _track(40.0, 0.3, -1.0, 0x500)))  # lead in lane
        rows.append((ts, _track(12.0, 3.6, 0.0, 0x501)))  # nearer, next lane
        rows.append((ts, _track(60.0, -0.5, 2.0, 0x502)))  # farther, in lane
    lead = select_lead(_radar(rows), np.array([1.0, 5.0]), **LEAD)
    assert lead.distance_m[0] == pytest.approx(40.0)
    assert lead.rel_speed_mps[0] == pytest.approx(-1.0)
    assert np.isnan(lead.distance_m[1])  # no track updated in the last 0.1 s


def test_only_the_newest_row_of_each_track_counts():
    # Track A was at 20 m 80 ms ago and has moved out to 45 m since; track B is at 30 m.
    rows = [
        (0.92, _track(20.0, 0.2, -3.0, 0x600)),
        (0.95, _track(30.0, -0.4, 1.0, 0x601)),
        (0.98, _track(45.0, 0.1, 4.0, 0x600)),
    ]
    lead = select_lead(_radar(rows), np.array([1.0]), **LEAD)
    assert lead.distance_m[0] == pytest.approx(30.0)
    assert lead.rel_speed_mps[0] == pytest.approx(1.0)


def test_nan_relative_speed_and_far_no_object_tracks_are_no_lead():
    rows = [
        (0.99, _track(15.0, 0.0, np.nan, 0x700)),  # no relative speed
        (0.99, _track(327.0, 0.0, 0.0, 0x701)),  # a radar's "no object" far value
        (0.99, _track(np.nan, 0.0, 0.0, 0x702)),  # NaN distance
        (0.99, _track(55.0, 0.5, -2.0, 0x703)),
    ]
    lead = select_lead(_radar(rows), np.array([1.0]), **LEAD)
    assert lead.distance_m[0] == pytest.approx(55.0)
    none = select_lead(_radar(rows[:3]), np.array([1.0]), **LEAD)
    assert np.isnan(none.distance_m).all() and np.isnan(none.rel_speed_mps).all()
    capped = select_lead(_radar(rows), np.array([1.0]), **{**LEAD, "max_distance_m": 50.0})
    assert np.isnan(capped.distance_m[0])


def test_empty_or_all_nan_radar_is_no_lead_anywhere():
    query = np.arange(3.0)
    for t, value in (
        (np.zeros(0), np.zeros((0, layout.RADAR_COLUMNS))),
        (np.zeros(0), np.zeros(0)),
        (np.arange(3.0), np.full((3, layout.RADAR_COLUMNS), np.nan)),
    ):
        radar = check_radar(t, value)
        lead = select_lead(radar, query, **LEAD)
        assert np.isnan(lead.distance_m).all()
    assert check_radar(np.zeros(0), np.zeros(0)).start is None
    with pytest.raises(SegmentDataError) as err:
        check_radar(np.arange(3.0), np.zeros((3, 3)))
    assert err.value.reason == "shape_mismatch"


def test_a_step_just_past_the_last_can_sample_holds_it():
    t = np.arange(0.0, 1.0, 0.01)
    out, covered = interpolate_signal(t, t * 2, np.array([-0.1, 0.99, 1.2, 1.6]), max_gap_s=0.5)
    assert covered.tolist() == [False, True, True, False]
    assert out[2] == pytest.approx(t[-1] * 2)
    assert np.isnan(out[[0, 3]]).all()


def test_covered_grid_starts_at_the_first_frame_after_every_log_began():
    frames = 10.0 + np.arange(1200) * 0.05
    starts = [10.04, 10.031, 10.045]  # CAN and radar start 31-45 ms after the first frame
    assert grid_start_frame(frames, starts, "covered") == 1
    assert grid_start_frame(frames, starts, "first-frame") == 0
    assert grid_start_frame(frames, [9.5, 9.9], "covered") == 0
    index, grid = frame_grid(frames, 4.0, 240, start=1)
    assert len(index) == 240 and index[0] == 1 and grid[0] == frames[1]
    with pytest.raises(SegmentDataError) as err:
        grid_start_frame(frames, [frames[-1] + 1.0], "covered")
    assert err.value.reason == "logs_start_after_video"
