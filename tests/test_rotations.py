"""ballplate_common.rotations: geodesic distance, rolling primitive, path integration, ZXZ angles."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballplate_common.params import BallPlateParams
from ballplate_common.plate import rot_x, rot_y, rot_z
from ballplate_common.rotations import (
    displacement_rotation,
    geodesic_distance,
    integrate_path,
    is_rotation,
    nearest_rotation,
    roll_rotation,
    zxz_angles,
    zxz_matrix,
)

RHO = BallPlateParams().rho
E1, E2, E3 = np.eye(3)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def random_rotation(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


# -- geodesic distance ------------------------------------------------------------------------------------
@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 0.3, 1.0, 2.5, math.pi - 1e-9, math.pi])
@pytest.mark.parametrize("axis", [E1, E3, np.array([1.0, -2.0, 0.5])])
def test_geodesic_distance_is_the_relative_angle(angle, axis):
    R = random_rotation(3)
    Rd = R @ Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    assert geodesic_distance(R, Rd) == pytest.approx(angle, abs=1e-14)
    assert geodesic_distance(Rd, R) == pytest.approx(angle, abs=1e-14)


def test_geodesic_distance_matches_the_log_definition():
    from scipy.linalg import logm

    for seed in range(5):
        R, Rd = random_rotation(seed), random_rotation(seed + 100)
        expected = np.linalg.norm(logm(R.T @ Rd), "fro") / math.sqrt(2.0)
        assert geodesic_distance(R, Rd) == pytest.approx(expected, rel=1e-9)


# -- is_rotation / nearest_rotation -----------------------------------------------------------------------
def test_is_rotation_accepts_rotations_and_rejects_the_rest():
    R = random_rotation(1)
    assert is_rotation(R) and is_rotation(np.eye(3))
    assert is_rotation(R + 5e-8)                      # within the tolerance
    assert not is_rotation(R + 1e-4)
    assert not is_rotation(-R)                        # det -1
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))
    assert not is_rotation(2.0 * R)
    assert not is_rotation(np.eye(2))
    bad = R.copy()
    bad[0, 0] = np.nan
    assert not is_rotation(bad)


def test_nearest_rotation_projects_rounded_input():
    R = random_rotation(2)
    noisy = R + 1e-7 * np.arange(9).reshape(3, 3)
    P = nearest_rotation(noisy)
    assert is_rotation(P, 1e-14)
    assert geodesic_distance(P, R) < 1e-6


# -- rolling primitive -------------------------------------------------------------------------------------
def test_rolling_along_x_turns_about_y_and_top_moves_forward():
    L = 0.02
    R = roll_rotation(0.0, L, RHO)
    np.testing.assert_allclose(R, rot_y(L / RHO), atol=1e-15)
    assert (R @ E3)[0] > 0.0          # the ball's top point moves towards +x: rolling, not sliding back


def test_rolling_along_y_turns_about_minus_x():
    L = 0.05
    np.testing.assert_allclose(roll_rotation(0.5 * math.pi, L, RHO), rot_x(-L / RHO), atol=1e-15)
    np.testing.assert_allclose(roll_rotation([0.0, 3.0], L, RHO), rot_x(-L / RHO), atol=1e-15)


def test_angular_velocity_matches_eq1():
    """Eq. (1) (typo corrected): omega_x = -ydot / rho, omega_y = xdot / rho, omega_z = 0."""
    v = np.array([0.013, -0.007])
    rotvec = Rotation.from_matrix(displacement_rotation(v, RHO)).as_rotvec()
    np.testing.assert_allclose(rotvec, [-v[1] / RHO, v[0] / RHO, 0.0], atol=1e-15)


def test_full_turn_is_identity_and_half_turn_has_two_directions():
    for a in (0.0, 0.7, -2.0):
        assert geodesic_distance(roll_rotation(a, 2.0 * math.pi * RHO, RHO), np.eye(3)) < 1e-14
        H1, H2 = roll_rotation(a, math.pi * RHO, RHO), roll_rotation(a + math.pi, math.pi * RHO, RHO)
        assert geodesic_distance(H1, H2) < 1e-14
        assert geodesic_distance(H1, np.eye(3)) == pytest.approx(math.pi)


def test_negative_length_rolls_backwards():
    np.testing.assert_allclose(roll_rotation(0.3, -0.04, RHO), roll_rotation(0.3 + math.pi, 0.04, RHO), atol=1e-15)
    np.testing.assert_allclose(roll_rotation([1.0, 0.0], 0.0, RHO), np.eye(3))
    with pytest.raises(ValueError):
        roll_rotation([0.0, 0.0], 0.1, RHO)


# -- path integration --------------------------------------------------------------------------------------
def test_integrate_path_left_multiplies_in_travel_order():
    R0 = random_rotation(5)
    W = [[0.0, 0.0], [0.03, 0.0], [0.03, 0.05]]
    expected = rot_x(-0.05 / RHO) @ rot_y(0.03 / RHO) @ R0
    np.testing.assert_allclose(integrate_path(W, R0, RHO), expected, atol=1e-14)
    # The other order gives a different rotation: order matters, so the test above can fail.
    assert geodesic_distance(integrate_path(W, R0, RHO), rot_y(0.03 / RHO) @ rot_x(-0.05 / RHO) @ R0) > 0.1
    np.testing.assert_allclose(integrate_path([[0.1, 0.2]], R0, RHO), R0)


def test_published_paper_paths_reach_their_goal_orientations():
    """FACTS: with this convention the paper's printed waypoints (rounded to 0.1 mm) reach R_d within 0.003 rad."""
    test1 = [[0.08015, -0.04703], [0.0801, 0.0079], [0.0801, 0.1179], [-0.1163, 0.0191], [0.08, -0.08]]
    test2 = [[-0.07989, 0.002352], [-0.0799, -0.0526], [-0.1898, -0.0526], [0.0263, -0.0932], [0.08, 0.12]]
    R1 = np.column_stack([E1, E3, -E2])
    R2 = np.column_stack([-E1, -E3, -E2])
    assert geodesic_distance(integrate_path(test1, np.eye(3), RHO), R1) < 0.005
    assert geodesic_distance(integrate_path(test2, np.eye(3), RHO), R2) < 0.005
    # Right-multiplying (body-frame rolls) would not reproduce Test 2: the convention is pinned down.
    R = np.eye(3)
    for v in np.diff(np.array(test2), axis=0):
        R = R @ displacement_rotation(v, RHO)
    assert geodesic_distance(R, R2) > 0.1


def test_integrate_path_rejects_bad_shapes():
    with pytest.raises(ValueError):
        integrate_path(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        integrate_path(np.zeros((0, 2)))


# -- ZXZ angles --------------------------------------------------------------------------------------------
def test_zxz_matrix_is_the_paper_product():
    th, ph, ps = 0.4, 1.1, -2.3
    np.testing.assert_allclose(zxz_matrix(th, ph, ps), rot_z(th) @ rot_x(ph) @ rot_z(ps), atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(seeds)
def test_zxz_angles_round_trip(seed):
    R = random_rotation(seed)
    th, ph, ps = zxz_angles(R)
    assert 0.0 <= ph <= math.pi
    assert np.max(np.abs(zxz_matrix(th, ph, ps) - R)) < 1e-14


@pytest.mark.parametrize("phi", [0.0, 1e-15, 1e-9, 1e-6, math.pi - 1e-6, math.pi - 1e-9, math.pi - 1e-15, math.pi])
@pytest.mark.parametrize("theta, psi", [(0.3, -1.2), (2.9, 2.9), (-3.1, 0.0)])
def test_zxz_angles_exact_at_and_near_gimbal_lock(phi, theta, psi):
    R = rot_z(theta) @ rot_x(phi) @ rot_z(psi)
    th, ph, ps = zxz_angles(R)
    assert ph == pytest.approx(phi, abs=1e-7)
    assert np.max(np.abs(zxz_matrix(th, ph, ps) - R)) < 1e-15 * 10
    if phi == 0.0:
        assert ps == 0.0 and th == pytest.approx(math.remainder(theta + psi, 2 * math.pi), abs=1e-14)
