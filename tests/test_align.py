"""Time alignment: the frame grid, CAN interpolation with gaps, lead selection from radar."""

import numpy as np
import pytest

from pipeline.comma2k19.segment import SegmentDataError
from pipeline.prepare.align import check_signal, frame_grid, interpolate_signal, select_lead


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
        rows.append((ts, [40.0, 0.3, -1.0, np.nan, np.nan, 0x500, 0]))  # lead in lane
        rows.append((ts, [12.0, 3.6, 0.0, np.nan, np.nan, 0x501, 0]))  # nearer, next lane
        rows.append((ts, [60.0, -0.5, 2.0, np.nan, np.nan, 0x502, 0]))  # farther, in lane
    t = np.array([r[0] for r in rows])
    v = np.array([r[1] for r in rows])
    lead = select_lead(t, v, np.array([1.0, 5.0]), lateral_m=1.5, max_age_s=0.1)
    assert lead.distance_m[0] == pytest.approx(40.0)
    assert lead.rel_speed_mps[0] == pytest.approx(-1.0)
    assert np.isnan(lead.distance_m[1])  # no track updated in the last 0.1 s


def test_lead_rejects_all_nan_radar():
    t = np.arange(3.0)
    v = np.full((3, 7), np.nan)
    with pytest.raises(SegmentDataError) as err:
        select_lead(t, v, t, 1.5, 0.1)
    assert err.value.reason == "nan_in_array"
