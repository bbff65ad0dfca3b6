"""ballplate_common.trajectory: jerk-limited time law along a polyline (stops at corners, not on straight runs)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballplate_common.planner import plan
from ballplate_common.trajectory import PathTrajectory, TrajectoryLimits

E1, E2, E3 = np.eye(3)
TEST1 = plan((0.08015, -0.04703), (0.08, -0.08), np.column_stack([E1, E3, -E2]))   # q0, q1, q2 collinear
LIMITS = TrajectoryLimits()


def distance_to_polyline(q: np.ndarray, W: np.ndarray) -> float:
    best = math.inf
    for a, b in zip(W[:-1], W[1:]):
        d = b - a
        dd = float(d @ d)   # may underflow to 0 for a segment of ~1e-200 m
        t = 0.0 if dd == 0.0 else float(np.clip((q - a) @ d / dd, 0.0, 1.0))
        best = min(best, float(np.linalg.norm(q - (a + t * d))))
    return best


def sampled(traj: PathTrajectory, n: int = 4000):
    ts = np.linspace(0.0, traj.duration, n)
    S = [traj.sample(t) for t in ts]
    return ts, np.array([s[0] for s in S]), np.array([s[1] for s in S]), np.array([s[2] for s in S])


def test_starts_and_ends_at_rest_on_the_waypoints():
    tr = PathTrajectory(TEST1.waypoints)
    for t, expected in ((0.0, TEST1.waypoints[0]), (tr.duration, TEST1.waypoints[-1])):
        q, qd, qdd = tr.sample(t)
        np.testing.assert_allclose(q, expected, atol=1e-12)
        assert np.linalg.norm(qd) < 1e-12 and np.linalg.norm(qdd) < 1e-12
    for t in (-1.0, tr.duration + 5.0):            # clamped outside [0, duration]
        q, qd, qdd = tr.sample(t)
        assert not qd.any() and not qdd.any()
    np.testing.assert_array_equal(tr.sample(-1.0)[0], TEST1.waypoints[0])
    np.testing.assert_array_equal(tr.sample(tr.duration + 5.0)[0], TEST1.waypoints[-1])


def test_stops_at_corners_but_not_at_collinear_joints():
    """Paper Sec. VI: q0, q1, q2 of Test 1 are aligned, so the ball does not stop at q1."""
    tr = PathTrajectory(TEST1.waypoints)
    assert tr.runs == [(0, 2), (2, 3), (3, 4)]
    times = tr.waypoint_times
    assert np.all(np.diff(times) > 0) and times[0] == 0.0 and times[-1] == pytest.approx(tr.duration)
    for i, t in enumerate(times):
        q, qd, _ = tr.sample(float(t))
        np.testing.assert_allclose(q, TEST1.waypoints[i], atol=1e-9)
        if i == 1:
            assert np.linalg.norm(qd) > 0.5 * LIMITS.v_max     # rolls through q1
        else:
            assert np.linalg.norm(qd) < 1e-9                   # at rest at the corners q2, q3 and the ends


def test_reversal_is_a_stop_even_though_collinear():
    W = np.array([[0.0, 0.0], [0.1, 0.0], [0.05, 0.0]])
    tr = PathTrajectory(W)
    assert tr.runs == [(0, 1), (1, 2)]
    assert np.linalg.norm(tr.sample(float(tr.waypoint_times[1]))[1]) < 1e-12


def test_limits_are_respected_and_the_path_is_followed_exactly():
    tr = PathTrajectory(TEST1.waypoints)
    ts, q, qd, qdd = sampled(tr, 6000)
    assert np.max(np.linalg.norm(qd, axis=1)) <= LIMITS.v_max * (1 + 1e-9)
    assert np.max(np.linalg.norm(qdd, axis=1)) <= LIMITS.a_max * (1 + 1e-9)
    jerk = np.linalg.norm(np.diff(qdd, axis=0), axis=1) / np.diff(ts)
    assert np.max(jerk) <= LIMITS.j_max * (1 + 1e-6)
    assert max(distance_to_polyline(p, TEST1.waypoints) for p in q) < 1e-12
    # The limits are reached (the profile is time-optimal, not timid).
    assert np.max(np.linalg.norm(qd, axis=1)) > 0.99 * LIMITS.v_max
    assert np.max(np.linalg.norm(qdd, axis=1)) > 0.99 * LIMITS.a_max


def test_velocity_and_acceleration_are_the_derivatives_of_position():
    tr = PathTrajectory(TEST1.waypoints)
    h = 1e-5
    for t in np.linspace(0.05, tr.duration - 0.05, 37):
        q0, qd, qdd = tr.sample(t)
        qp, qdp, _ = tr.sample(t + h)
        qm, qdm, _ = tr.sample(t - h)
        np.testing.assert_allclose((qp - qm) / (2 * h), qd, atol=1e-7)
        np.testing.assert_allclose((qdp - qdm) / (2 * h), qdd, atol=1e-4)


def test_duration_of_one_long_run_is_the_time_optimal_jerk_limited_profile():
    L = 0.3
    tr = PathTrajectory([[0.0, 0.0], [L * 0.6, L * 0.8]])
    v, a, j = LIMITS.v_max, LIMITS.a_max, LIMITS.j_max
    assert tr.duration == pytest.approx(L / v + v / a + a / j, rel=1e-9)   # cruise + accel ramps + jerk ramps
    slow = PathTrajectory([[0.0, 0.0], [L * 0.6, L * 0.8]], TrajectoryLimits(v_max=0.04, a_max=0.15, j_max=1.0))
    assert slow.duration == pytest.approx(L / 0.04 + 0.04 / 0.15 + 0.15 / 1.0, rel=1e-9)


def test_segment_at_follows_the_waypoints():
    tr = PathTrajectory(TEST1.waypoints)
    times = tr.waypoint_times
    for i in range(len(times) - 1):
        mid = 0.5 * (times[i] + times[i + 1])
        assert tr.segment_at(float(mid)) == i
    assert tr.segment_at(-1.0) == 0 and tr.segment_at(tr.duration + 1) == len(TEST1.waypoints) - 2


def test_single_point_and_duplicate_waypoints():
    tr = PathTrajectory([[0.02, -0.01]])
    assert tr.duration == 0.0 and tr.runs == [] and tr.segment_at(1.0) == 0
    np.testing.assert_array_equal(tr.sample(0.3)[0], [0.02, -0.01])
    W = [[0.0, 0.0], [0.0, 0.0], [0.05, 0.0], [0.05, 0.0], [0.05, 0.04]]
    tr = PathTrajectory(W)
    assert tr.runs == [(1, 2), (3, 4)]          # the zero-length segments 0 and 2 are skipped
    np.testing.assert_allclose(tr.waypoint_times[:2], 0.0)
    assert tr.waypoint_times[2] == tr.waypoint_times[3] > 0.0
    assert tr.segment_at(0.5 * tr.waypoint_times[2]) == 1


def test_bad_input_is_rejected():
    with pytest.raises(ValueError):
        PathTrajectory(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        PathTrajectory([[0.0, np.nan], [1.0, 0.0]])
    with pytest.raises(ValueError):
        TrajectoryLimits(v_max=0.0)
    with pytest.raises(ValueError):
        TrajectoryLimits(j_max=-1.0)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-0.16, 0.16), st.floats(-0.16, 0.16)), min_size=2, max_size=6),
    st.floats(0.02, 0.2), st.floats(0.05, 1.0), st.floats(0.3, 5.0),
)
def test_any_polyline_is_followed_within_limits(points, v, a, j):
    W = np.array(points)
    lim = TrajectoryLimits(v_max=v, a_max=a, j_max=j)
    tr = PathTrajectory(W, lim)
    ts, q, qd, qdd = sampled(tr, 800)
    assert np.max(np.linalg.norm(qd, axis=1)) <= v * (1 + 1e-9)
    assert np.max(np.linalg.norm(qdd, axis=1)) <= a * (1 + 1e-9)
    assert max(distance_to_polyline(p, W) for p in q) < 1e-12
    np.testing.assert_allclose(q[-1], W[-1], atol=1e-12)
    for first, last in tr.runs:                    # at rest where every run starts and ends
        for idx in (first, last):
            assert np.linalg.norm(tr.sample(float(tr.waypoint_times[idx]))[1]) < 1e-9
