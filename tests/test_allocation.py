"""Control allocation (Sec. V-B): the tilt delivers the commanded force, saturation keeps direction, the
reduced model gets pbar' = u."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ballplate_common import plate
from ballplate_common.control import DEFAULT_MAX_TILT, allocate, force_from_tilt, max_force
from ballplate_common.models import BallOnMovingPlate, BallState, ball_acceleration_on_tilted_plate
from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams

P = DEFAULT_PARAMS
F_MAX = max_force(P, DEFAULT_MAX_TILT)
inside = st.tuples(st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: math.hypot(*v) <= 0.999).map(
    lambda v: F_MAX * np.array(v))
anything = st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)).map(np.array)
tilts = st.floats(math.radians(0.5), math.radians(60.0))


def test_default_limit_and_force_bound():
    assert DEFAULT_MAX_TILT == pytest.approx(math.radians(10.0))
    assert F_MAX == pytest.approx(P.m * P.g * math.sin(math.radians(10.0)))


@given(inside)
def test_allocated_tilt_produces_the_commanded_gravity_force(u):
    a = allocate(u)
    assert not a.saturated
    np.testing.assert_allclose(plate.gravity_in_plate(a.roll, a.pitch, P.m, P.g)[:2], u, atol=1e-12)
    np.testing.assert_allclose(force_from_tilt(a.roll, a.pitch), u, atol=1e-12)
    np.testing.assert_array_equal(a.u_applied, u)
    assert a.tilt <= DEFAULT_MAX_TILT


@given(inside)
def test_allocation_gives_pbar_dot_equal_u_on_the_rolling_ball(u):
    """The 5/7 of rolling lives in M: with m in the allocation, M qbar'' = u exactly."""
    a = allocate(u)
    np.testing.assert_allclose(P.reduced_mass * ball_acceleration_on_tilted_plate(a.roll, a.pitch), u, atol=1e-12)


def test_allocation_drives_the_torque_models_ball_rows():
    u = np.array([0.21, -0.13])
    a = allocate(u)
    ball = BallOnMovingPlate()
    s0 = BallState(position=np.array([0.01, 0.02]), velocity=np.array([0.03, -0.01]))
    dt = 0.05
    s1 = ball.step(s0, (a.roll, a.pitch), (0.0, 0.0), None, dt)
    np.testing.assert_allclose(P.reduced_mass * (s1.velocity - s0.velocity) / dt, u, rtol=1e-9)
    wrong = allocate(u, BallPlateParams(m=P.reduced_mass))      # allocating with the reduced mass under-tilts
    s2 = ball.step(s0, (wrong.roll, wrong.pitch), (0.0, 0.0), None, dt)
    assert np.max(np.abs(P.reduced_mass * (s2.velocity - s0.velocity) / dt - u)) > 0.1 * np.max(np.abs(u))


def test_sign_conventions_follow_plate_py():
    a = allocate([0.1, 0.0])
    assert a.pitch > 0 and a.roll == 0.0                        # +u_x: lower the +x edge
    b = allocate([0.0, 0.1])
    assert b.roll < 0 and b.pitch == 0.0                        # +u_y: positive roll pushes to -y, so roll < 0
    z = allocate([0.0, 0.0])
    assert (z.roll, z.pitch, z.saturated) == (0.0, 0.0, False)


@given(anything, tilts)
def test_saturation_preserves_direction_and_never_yields_nan(u, max_tilt):
    a = allocate(u, P, max_tilt)
    f_max = max_force(P, max_tilt)
    assert math.isfinite(a.roll) and math.isfinite(a.pitch)
    assert a.tilt <= max_tilt + 1e-12
    assert abs(a.roll) <= max_tilt + 1e-12 and abs(a.pitch) <= max_tilt + 1e-12
    n = np.linalg.norm(u)
    assert a.saturated == (n > f_max)
    if a.saturated:
        assert np.linalg.norm(a.u_applied) == pytest.approx(f_max, rel=1e-12)
        np.testing.assert_allclose(a.u_applied * n, u * f_max, rtol=1e-9, atol=1e-9 * n * f_max)
    np.testing.assert_allclose(force_from_tilt(a.roll, a.pitch), a.u_applied, atol=1e-9 * max(1.0, f_max))


def test_beyond_m_g_clamps_instead_of_failing():
    mg = P.m * P.g
    for u in ([2 * mg, 0.0], [0.0, -5 * mg], [mg, mg], [1e300, -1e300]):
        a = allocate(u)
        assert a.saturated and math.isfinite(a.roll) and math.isfinite(a.pitch)
        assert a.tilt == pytest.approx(DEFAULT_MAX_TILT, rel=1e-9)
        assert np.sign(a.u_applied).tolist() == np.sign(u).tolist()


def test_invalid_inputs_raise():
    with pytest.raises(ValueError, match="finite"):
        allocate([float("nan"), 0.0])
    with pytest.raises(ValueError, match="finite"):
        allocate([float("inf"), 0.0])
    with pytest.raises(ValueError, match="2 components"):
        allocate([0.1, 0.2, 0.3])
    for bad in (0.0, -0.1, math.pi / 2, 2.0):
        with pytest.raises(ValueError, match="max_tilt"):
            allocate([0.1, 0.0], P, bad)
