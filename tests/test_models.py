"""Port-Hamiltonian models (paper Sec. IV-V, App. I-II): derived mass matrices against independent kinematics,
definiteness over the working range, energy conservation, the ball on a moving plate, controllability."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are
from scipy.spatial.transform import Rotation

from ballplate_common import plate
from ballplate_common.models import (
    RANK_RTOL, BallOnMovingPlate, BallState, ForceModel, ReducedModel, TorqueModel,
    ball_acceleration_on_tilted_plate, controllability_report, kalman_rank, linearize,
)
from ballplate_common.models.torque import euler_rates_to_body, yaw_rate
from ballplate_common.params import DEFAULT_PARAMS

P = DEFAULT_PARAMS
W = P.workspace_half                     # 0.165 m
TILT = math.radians(15.0)
YAWS = ("gimbal", "fixed")

positions = st.floats(-W, W)
tilts = st.floats(-TILT, TILT)
configs = st.tuples(positions, positions, tilts, tilts).map(np.array)
rates = st.tuples(*(st.floats(-1.0, 1.0) for _ in range(4))).map(np.array)


def vee(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def kinetic_energy_by_finite_differences(q: np.ndarray, qdot: np.ndarray, yaw: str, h: float = 1e-6) -> float:
    """Eq. (9) by a different code path: world-frame positions and orientations along ``q + s qdot`` (scipy's
    ZYX Euler angles, yaw from (6) or fixed), velocities by central differences; the ball as centre + rotation
    (its orientation relative to the plate rolls by the constraint (1)); the plate as its 8 Gauss points."""
    x, y, th, ph = q
    psi_dot = qdot[3] * math.sin(th) / (math.cos(th) * math.cos(ph)) if yaw == "gimbal" else 0.0
    w_rel = np.array([-qdot[1] / P.rho, qdot[0] / P.rho, 0.0])
    a, t = P.plate_size / (2 * math.sqrt(3)), P.plate_thickness / (2 * math.sqrt(3))
    gauss = np.array([[sx * a, sy * a, sz * t] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])

    def pose(s: float):
        qs = q + s * qdot
        R = Rotation.from_euler("ZYX", [s * psi_dot, qs[3], qs[2]]).as_matrix()   # Rz(psi) Ry(phi) Rx(theta)
        centre = R @ np.array([qs[0], qs[1], P.rho])
        ball = R @ Rotation.from_rotvec(s * w_rel).as_matrix()
        return centre, ball, gauss @ R.T

    (c1, B1, g1), (c0, B0, g0), (c_, B_, g_) = pose(h), pose(0.0), pose(-h)
    v_ball = (c1 - c_) / (2 * h)
    w_ball = vee((B1 - B_) / (2 * h) @ B0.T)
    v_plate = (g1 - g_) / (2 * h)
    return 0.5 * (P.m * v_ball @ v_ball + P.j * w_ball @ w_ball + P.m_p / 8 * np.sum(v_plate**2))


# --- force-controlled plate -------------------------------------------------------------------------------
def test_force_mass_matrix_derived_equals_printed_and_is_spd():
    fm = ForceModel()
    M = fm.mass_matrix()
    np.testing.assert_allclose(M, fm.mass_matrix_printed(), rtol=1e-14, atol=1e-16)
    assert np.allclose(M, M.T) and np.linalg.eigvalsh(M).min() > 0
    assert M[0, 0] == pytest.approx(P.m + P.j / P.rho**2)      # the reduced mass, (m + j/rho^2)


@given(rates)
def test_force_coenergy_matches_finite_difference_kinematics(qdot):
    fm = ForceModel()
    h = 1e-6
    w_rel = np.array([-qdot[1] / P.rho, qdot[0] / P.rho, 0.0])

    def pose(s):
        r_p = np.array([qdot[2] * s, qdot[3] * s, 0.0])
        return r_p + np.array([qdot[0] * s, qdot[1] * s, P.rho]), r_p, Rotation.from_rotvec(s * w_rel).as_matrix()

    (b1, p1, R1), (b_, p_, R_) = pose(h), pose(-h)
    vb, vp, wb = (b1 - b_) / (2 * h), (p1 - p_) / (2 * h), vee((R1 - R_) / (2 * h))
    T = 0.5 * (P.m * vb @ vb + P.j * wb @ wb + P.m_p * vp @ vp)
    assert 0.5 * qdot @ fm.mass_matrix() @ qdot == pytest.approx(T, rel=1e-8, abs=1e-15)


def test_force_model_energy_conserved_without_input_and_power_balance_with_input():
    fm = ForceModel()
    q0 = np.array([0.05, -0.02, 0.1, 0.3])
    p0 = fm.mass_matrix() @ np.array([0.03, -0.02, 0.01, 0.02])
    H0 = fm.hamiltonian(q0, p0)
    sol = solve_ivp(lambda t, x: fm.vector_field(x, np.zeros(2)), (0, 10), np.r_[q0, p0], method="DOP853",
                    rtol=1e-12, atol=1e-14, t_eval=np.linspace(0, 10, 101))
    drift = max(abs(fm.hamiltonian(x[:4], x[4:]) - H0) for x in sol.y.T) / H0
    assert drift < 1e-6
    q, p = q0, p0
    for _ in range(1000):                        # the exact step: 10 s at 10 ms
        q, p = fm.step(q, p, np.zeros(2), 0.01)
    assert abs(fm.hamiltonian(q, p) - H0) / H0 < 1e-6
    np.testing.assert_allclose(q, sol.y[:4, -1], rtol=1e-9, atol=1e-12)
    # with a force: dH = integral of y^T u (y = plate velocity, linear in time under a constant force)
    u, dt = np.array([0.4, -0.3]), 0.2
    q1, p1 = fm.step(q0, p0, u, dt)
    work = 0.5 * dt * (fm.output(q0, p0) + fm.output(q1, p1)) @ u
    assert fm.hamiltonian(q1, p1) - H0 == pytest.approx(work, rel=1e-12)


# --- torque-controlled plate -----------------------------------------------------------------------------
@pytest.mark.parametrize("yaw", YAWS)
@settings(max_examples=60, deadline=None)
@given(q=configs)
def test_torque_mass_matrix_spd_over_working_range(yaw, q):
    M = TorqueModel(yaw=yaw).mass_matrix(q)
    assert np.array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 1e-4                  # well away from singular


@pytest.mark.parametrize("yaw", YAWS)
def test_torque_mass_matrix_spd_at_working_range_corners(yaw):
    tm = TorqueModel(yaw=yaw)
    corners = np.array([[sx * W, sy * W, st_ * TILT, sp * TILT]
                        for sx in (-1, 1) for sy in (-1, 1) for st_ in (-1, 1) for sp in (-1, 1)])
    Ms = tm.mass_matrix(corners)                                # batched
    assert Ms.shape == (16, 4, 4)
    assert np.allclose(Ms, np.swapaxes(Ms, 1, 2), rtol=0, atol=0)
    assert np.linalg.eigvalsh(Ms).min() > 1e-4


@pytest.mark.parametrize("yaw", YAWS)
@settings(max_examples=40, deadline=None)
@given(q=configs, qdot=rates)
def test_torque_mass_matrix_matches_finite_difference_kinematics(yaw, q, qdot):
    T_model = 0.5 * qdot @ TorqueModel(yaw=yaw).mass_matrix(q) @ qdot
    T_fd = kinetic_energy_by_finite_differences(q, qdot, yaw)
    assert T_model == pytest.approx(T_fd, rel=1e-7, abs=1e-14)


@settings(max_examples=40, deadline=None)
@given(q=configs)
def test_gimbal_mass_matrix_reproduces_printed_eq10(q):
    tm = TorqueModel(yaw="gimbal")
    np.testing.assert_allclose(tm.mass_matrix(q), tm.mass_matrix_printed(q), rtol=1e-12, atol=1e-16)


def test_fixed_yaw_mass_matrix_matches_documented_closed_form_and_differs_from_eq10():
    """docs/MODELS.md: with psi = 0 only the entries coupling phi_p change."""
    tm = TorqueModel(yaw="fixed")
    m, j, rho = P.m, P.j, P.rho
    jx, jy, jz = P.plate_inertia
    b0 = (m * rho**2 + j) / rho
    for q in ([0.1, -0.07, 0.2, -0.15], [-0.16, 0.12, -0.26, 0.2]):
        x, y, th, _ = q
        ct, st_ = math.cos(th), math.sin(th)
        expected = np.array([
            [b0 / rho, 0, 0, b0 * ct + m * y * st_],
            [0, b0 / rho, -b0, -m * x * st_],
            [0, -b0, jx + b0 * rho + m * y**2, m * rho * x * st_ - m * x * y * ct],
            [b0 * ct + m * y * st_, -m * x * st_, m * rho * x * st_ - m * x * y * ct,
             m * (rho * ct + y * st_) ** 2 + m * x**2 + j + jy * ct**2 + jz * st_**2]])
        expected = np.triu(expected) + np.triu(expected, 1).T
        M = tm.mass_matrix(np.array(q))
        np.testing.assert_allclose(M, expected, rtol=1e-12, atol=1e-16)
        printed = tm.mass_matrix_printed(np.array(q))
        np.testing.assert_allclose(M[:3, :3], printed[:3, :3], rtol=1e-12, atol=1e-16)
        assert np.all(np.abs(M[:, 3] - printed[:, 3])[[0, 1, 2, 3]] > 1e-6)


def test_plate_angles_are_plate_py_roll_pitch_and_gimbal_has_no_normal_spin():
    q = np.array([0.03, -0.05, 0.12, -0.2])
    qdot = np.array([0.1, 0.2, 0.7, -0.4])
    h = 1e-6
    R = lambda s: plate.plate_rotation(roll=q[2] + s * qdot[2], pitch=q[3] + s * qdot[3])  # noqa: E731
    w_fd = vee((R(h) - R(-h)) / (2 * h) @ R(0).T)
    np.testing.assert_allclose(TorqueModel(yaw="fixed").plate_angular_velocity(q, qdot), w_fd, rtol=1e-8)
    w_g = TorqueModel(yaw="gimbal").plate_angular_velocity(q, qdot)
    assert abs(w_g @ R(0)[:, 2]) < 1e-15                           # (6): no spin about the normal
    assert abs(w_fd @ R(0)[:, 2]) > 1e-3                           # whereas Ry Rx does spin
    tm = TorqueModel()
    V_ref = P.m * P.g * ((plate.plate_rotation(q[2], q[3]) @ [q[0], q[1], P.rho])[2] - P.rho)
    assert tm.potential(q) == pytest.approx(V_ref, rel=1e-13)


@pytest.mark.parametrize("yaw", YAWS)
def test_torque_gradients_match_central_differences(yaw):
    tm = TorqueModel(yaw=yaw)
    q = np.array([0.11, -0.06, 0.15, -0.21])
    p = tm.mass_matrix(q) @ np.array([0.2, -0.1, 0.5, 0.3])
    h = 1e-6
    E = np.eye(4)
    g_fd = np.array([(tm.hamiltonian(q + h * e, p) - tm.hamiltonian(q - h * e, p)) / (2 * h) for e in E])
    np.testing.assert_allclose(tm.grad_q(q, p), g_fd, rtol=1e-6, atol=1e-10)
    gp_fd = np.array([(tm.hamiltonian(q, p + h * e) - tm.hamiltonian(q, p - h * e)) / (2 * h) for e in E])
    np.testing.assert_allclose(tm.grad_p(q, p), gp_fd, rtol=1e-6)
    dM_fd = np.array([(tm.mass_matrix(q + h * e) - tm.mass_matrix(q - h * e)) / (2 * h) for e in E])
    np.testing.assert_allclose(tm.mass_matrix_derivatives(q), dM_fd, rtol=1e-6, atol=1e-10)


def test_torque_input_matrix_is_the_virtual_power_of_world_torques():
    tm = TorqueModel()
    q = np.array([0.02, 0.04, 0.2, -0.25])
    qdot = np.array([0.1, -0.3, 0.6, 0.9])
    tau = np.array([0.7, -1.1])
    w = tm.plate_angular_velocity(q, qdot)
    assert (tm.input_matrix(q) @ tau) @ qdot == pytest.approx(tau @ w[:2], rel=1e-13)
    assert not np.allclose(tm.input_matrix(q), tm.input_matrix_printed(q))   # the printed G_r is not this map
    np.testing.assert_allclose(tm.input_matrix(np.zeros(4)), tm.input_matrix_printed(np.zeros(4)), atol=1e-15)


def _leave_working_range(t, x):
    return min(W - abs(x[0]), W - abs(x[1]), TILT - abs(x[2]), TILT - abs(x[3]))


_leave_working_range.terminal = True


@pytest.mark.parametrize("yaw", YAWS)
def test_torque_energy_conserved_without_gravity_for_10s(yaw):
    """Zero input, g = 0: the plate drifts and the ball rolls; every inertial coupling of M_r(q) is exercised."""
    tm = TorqueModel(replace(P, g=0.0), yaw=yaw)
    q0 = np.array([0.05, -0.03, 0.05, -0.04])
    p0 = tm.mass_matrix(q0) @ np.array([0.008, 0.006, 0.008, -0.006])
    sol = tm.simulate(q0, p0, (0.0, 10.0), t_eval=np.linspace(0, 10, 401), events=_leave_working_range)
    assert sol.status == 0 and sol.t[-1] == 10.0                       # stayed in the working range
    assert np.ptp(sol.y[0]) > 0.05 and np.ptp(sol.y[3]) > 0.02          # and really moved
    H = np.array([tm.hamiltonian(x[:4], x[4:]) for x in sol.y.T])
    assert np.max(np.abs(H - H[0])) / H[0] < 1e-6


@pytest.mark.parametrize("yaw", YAWS)
def test_torque_energy_conserved_with_gravity_until_the_ball_leaves(yaw):
    """Zero input with gravity is a saddle (the ball runs off in ~1 s): conserve H while in the working range."""
    tm = TorqueModel(yaw=yaw)
    q0 = np.array([0.002, -0.001, 0.0, 0.0])
    p0 = tm.mass_matrix(q0) @ np.array([0.01, 0.0, 0.0, 0.0])
    sol = tm.simulate(q0, p0, (0.0, 10.0), t_eval=np.linspace(0, 10, 4001), events=_leave_working_range)
    assert sol.status == 1 and sol.t[-1] > 0.5
    H = np.array([tm.hamiltonian(x[:4], x[4:]) for x in sol.y.T])
    KE = np.array([0.5 * x[4:] @ tm.velocity(x[:4], x[4:]) for x in sol.y.T])
    assert KE.max() > 100 * KE[0]                                      # gravity did real work
    assert np.max(np.abs(H - H[0])) / KE.max() < 1e-6


def test_torque_power_balance_under_lqr_for_10s():
    """With gravity, stabilized by an LQR on the linearization: H(t) - H(0) = integral of y^T u for 10 s."""
    tm = TorqueModel()
    A, B = linearize(tm)
    S = solve_continuous_are(A, B, np.diag([1e3, 1e3, 1e2, 1e2, 1, 1, 1, 1]), np.eye(2) * 10.0)
    K = np.linalg.solve(np.eye(2) * 10.0, B.T @ S)

    def rhs(t, z):
        x = z[:8]
        u = -K @ x
        return np.r_[tm.vector_field(x, u), tm.output(x[:4], x[4:]) @ u]

    q0 = np.array([0.08, -0.06, 0.0, 0.0])
    z0 = np.r_[q0, np.zeros(4), 0.0]
    sol = solve_ivp(rhs, (0, 10), z0, method="DOP853", rtol=1e-11, atol=1e-13, t_eval=np.linspace(0, 10, 201))
    assert sol.success
    x = sol.y[:8]
    assert np.all(np.abs(x[:2]) <= W) and np.all(np.abs(x[2:4]) <= TILT)
    H = np.array([tm.hamiltonian(v[:4], v[4:]) for v in x.T])
    scale = np.max(np.abs(H - H[0]))
    assert scale > 1e-3                                                 # energy really flowed
    assert np.max(np.abs(H - H[0] - sol.y[8])) / scale < 1e-6
    assert np.linalg.norm(x[:, -1]) < 1e-2 * np.linalg.norm(x[:, 0])   # and the LQR did stabilize


# --- reduced model and the ball on a moving plate --------------------------------------------------------
def test_reduced_model_step_is_exact_and_conserves_energy():
    red = ReducedModel()
    assert red.mass == pytest.approx(P.m + P.j / P.rho**2)
    q0, p0, u = np.array([0.1, -0.05]), np.array([0.02, 0.01]), np.array([0.3, -0.2])
    sol = solve_ivp(lambda t, x: red.vector_field(x, u), (0, 0.7), np.r_[q0, p0], rtol=1e-12, atol=1e-14)
    q1, p1 = red.step(q0, p0, u, 0.7)
    np.testing.assert_allclose(np.r_[q1, p1], sol.y[:, -1], rtol=1e-9, atol=1e-12)
    q, p = q0, p0
    for _ in range(1000):
        q, p = red.step(q, p, np.zeros(2), 0.01)
    assert red.hamiltonian(q, p) == pytest.approx(red.hamiltonian(q0, p0), rel=1e-12)
    np.testing.assert_allclose(q, q0 + p0 / red.mass * 10.0, rtol=1e-12)


@given(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_ball_acceleration_on_tilted_plate_is_five_sevenths_gravity(roll, pitch):
    a = ball_acceleration_on_tilted_plate(roll, pitch)
    expected = 5.0 / 7.0 * P.g * np.array([math.sin(pitch), -math.sin(roll) * math.cos(pitch)])
    np.testing.assert_allclose(a, expected, rtol=1e-12, atol=1e-15)
    f = plate.gravity_in_plate(roll, pitch, P.m, P.g)
    np.testing.assert_allclose(P.reduced_mass * a, f[:2], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("yaw", YAWS)
def test_ball_on_static_tilted_plate_moves_with_constant_acceleration(yaw):
    ball = BallOnMovingPlate(yaw=yaw)
    roll, pitch = math.radians(-4.0), math.radians(6.0)
    s0 = BallState(position=np.array([0.02, -0.03]), velocity=np.array([0.05, -0.01]))
    a = ball_acceleration_on_tilted_plate(roll, pitch)
    s, t = s0, 0.0
    for _ in range(40):
        s = ball.step(s, (roll, pitch), (0.0, 0.0), None, 0.005)
        t += 0.005
    np.testing.assert_allclose(s.position, s0.position + s0.velocity * t + 0.5 * a * t**2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(s.velocity, s0.velocity + a * t, rtol=1e-9, atol=1e-12)


def test_ball_rolls_with_the_documented_orientation_convention():
    ball = BallOnMovingPlate()
    s = BallState(position=np.zeros(2))
    for _ in range(50):
        s = ball.step(s, (0.0, math.radians(5.0)), (0.0, 0.0), None, 0.01)
    assert abs(s.position[1]) < 1e-15 and s.position[0] > 0.01
    expected = Rotation.from_rotvec([0.0, s.position[0] / P.rho, 0.0]).as_matrix()  # z x e_x = e_y
    np.testing.assert_allclose(s.orientation, expected, atol=1e-12)


@pytest.mark.parametrize("yaw", YAWS)
def test_ball_on_moving_plate_reproduces_the_torque_model(yaw):
    """Drive the full model (11) with an LQR plus a wobble, record the plate motion, replay it to the ball."""
    tm = TorqueModel(yaw=yaw)
    A, B = linearize(tm)
    S = solve_continuous_are(A, B, np.diag([1e3, 1e3, 1e2, 1e2, 1, 1, 1, 1]), np.eye(2) * 100.0)
    K = np.linalg.solve(np.eye(2) * 100.0, B.T @ S)
    u = lambda t, x: -K @ x + 0.02 * np.array([math.sin(3 * t), math.cos(2 * t)])  # noqa: E731
    q0 = np.array([0.06, -0.04, 0.0, 0.0])
    qd0 = np.array([0.02, 0.01, 0.0, 0.0])
    T, dt = 1.0, 1e-3
    sol = solve_ivp(lambda t, x: tm.vector_field(x, u(t, x)), (0, T), np.r_[q0, tm.mass_matrix(q0) @ qd0],
                    method="DOP853", rtol=1e-11, atol=1e-13, dense_output=True)
    assert np.max(np.abs(sol.y[2:4])) > math.radians(2.0)                    # the plate really moved

    def truth(t):
        """Plate angles, rates, accelerations (central differences of the dense rates); ball position, velocity."""
        h = 1e-5
        qd = [tm.velocity(*np.split(sol.sol(s), 2)) for s in (t - h, t, t + h)]
        return sol.sol(t)[2:4], qd[1][2:4], (qd[2][2:4] - qd[0][2:4]) / (2 * h), sol.sol(t)[:2], qd[1][:2]

    ball = BallOnMovingPlate(yaw=yaw, spin_coupling=False)                   # the rows of (11) verbatim
    _, _, _, pos, vel = truth(0.0)
    s = BallState(position=pos, velocity=vel)
    err = 0.0
    for k in range(int(round(T / dt))):
        ang, rate, acc, _, _ = truth(k * dt)
        s = ball.step(s, ang, rate, acc, dt)
        ang, rate, _, pos, vel = truth((k + 1) * dt)
        err = max(err, float(np.max(np.abs(s.position - pos))))
    assert err < 1e-6
    np.testing.assert_allclose(s.velocity, vel, atol=1e-5)
    np.testing.assert_allclose(ball.velocity(s.position, ball.momentum(s.position, s.velocity, ang, s.plate_rates),
                                             ang, rate), vel, atol=1e-6)
    coasting = q0[:2] + qd0[:2] * T                                           # a level, static plate
    assert np.max(np.abs(coasting - s.position)) > 1e-2


def newton_euler_ball(t, z, yaw, ang, rat):
    """Rolling ball (no slip, no spin relative to the plate) by Newton-Euler in the moving plate frame:
    ``m (r'' + 2 W x r' + W' x r + W x (W x r)) = F + m g_p`` and ``j (W' + w_rel' + W x w_rel) = (-rho e3) x F``
    with ``w_rel = [-y', x', 0] / rho``; eliminating the contact force ``F`` gives the two rows below."""
    x, y, xd, yd = z

    def body(s: float) -> np.ndarray:
        (th, ph), (td, pd) = ang(s), rat(s)
        return np.array(euler_rates_to_body(th, ph, td, pd, yaw_rate(th, ph, pd, yaw)), float)

    h = 1e-6
    Om, Omd = body(t), (body(t + h) - body(t - h)) / (2 * h)
    r, rd = np.array([x, y, P.rho]), np.array([xd, yd, 0.0])
    a = 2 * np.cross(Om, rd) + np.cross(Omd, r) + np.cross(Om, np.cross(Om, r))
    g = plate.plate_rotation(*ang(t)).T @ np.array([0.0, 0.0, -P.g])
    k = P.j / P.rho**2
    xdd = (P.m * (g[0] - a[0]) - P.j / P.rho * Omd[1] + k * Om[2] * yd) / (P.m + k)
    ydd = (P.m * (g[1] - a[1]) + P.j / P.rho * Omd[0] - k * Om[2] * xd) / (P.m + k)
    return [xd, yd, xdd, ydd]


@pytest.mark.parametrize("yaw", YAWS)
def test_ball_on_moving_plate_matches_newton_euler_rolling(yaw):
    """Independent physics: under (6) the folded rows of (11) are exact; with yaw held (Ry Rx) they miss the
    gyroscopic spin-coupling force, which ``spin_coupling=True`` restores."""
    A1, w1, A2, w2 = 0.06, 3.0, 0.05, 4.5
    ang = lambda t: np.array([A1 * math.sin(w1 * t), A2 * math.sin(w2 * t + 0.4)])  # noqa: E731
    rat = lambda t: np.array([A1 * w1 * math.cos(w1 * t), A2 * w2 * math.cos(w2 * t + 0.4)])  # noqa: E731
    acc = lambda t: -np.array([A1 * w1**2 * math.sin(w1 * t), A2 * w2**2 * math.sin(w2 * t + 0.4)])  # noqa: E731
    z0, T, dt = [0.02, -0.01, 0.03, 0.0], 1.5, 0.005
    ref = solve_ivp(newton_euler_ball, (0, T), z0, args=(yaw, ang, rat), method="DOP853", rtol=1e-11, atol=1e-13,
                    dense_output=True)
    errors = {}
    for coupling in (True, False):
        ball = BallOnMovingPlate(yaw=yaw, spin_coupling=coupling)
        s, err = BallState(position=np.array(z0[:2]), velocity=np.array(z0[2:])), 0.0
        for k in range(int(round(T / dt))):
            s = ball.step(s, ang(k * dt), rat(k * dt), acc(k * dt), dt)
            err = max(err, float(np.max(np.abs(s.position - ref.sol((k + 1) * dt)[:2]))))
        errors[coupling] = err
    assert errors[True] < 1e-6
    if yaw == "gimbal":
        assert errors[False] == errors[True]
    else:
        assert errors[False] > 1e-4


# --- controllability --------------------------------------------------------------------------------------
def test_kalman_rank_on_known_systems():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    assert kalman_rank(A, np.array([[0.0], [1.0]])).rank == 2
    assert kalman_rank(A, np.array([[1.0], [0.0]])).rank == 1
    A2 = np.kron(np.eye(2), A)                                   # two identical double integrators, one input
    assert kalman_rank(A2, np.array([[0.0], [1.0], [0.0], [1.0]])).rank == 2


def test_linearization_matches_the_models_structure():
    tm = TorqueModel()
    A, B = linearize(tm)
    np.testing.assert_allclose(A[:4, 4:], np.linalg.inv(tm.mass_matrix(np.zeros(4))), rtol=1e-8)
    assert np.max(np.abs(A[:4, :4])) < 1e-12 and np.max(np.abs(A[4:, 4:])) < 1e-12
    h = 1e-6
    hess = np.array([(tm.potential_gradient(h * e) - tm.potential_gradient(-h * e)) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(A[4:, :4], -hess, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(B[4:], tm.input_matrix(np.zeros(4)), atol=1e-9)


def test_controllability_ranks_match_the_paper_with_a_clear_gap():
    rep = controllability_report()
    f, t = rep["force"], rep["torque"]
    assert (f.rank, f.states) == (4, 8)                          # paper: rank(K_t) = 4 < 8
    assert (t.rank, t.states) == (8, 8)                          # paper: rank(K_r) = 8
    sf, stq = np.array(f.singular_values), np.array(t.singular_values)
    assert sf[4] < 1e-6 * RANK_RTOL * sf[0] and sf[3] > 1e6 * RANK_RTOL * sf[0]
    assert stq[-1] > 1e5 * RANK_RTOL * stq[0]


def test_cli_analyze_controllability_json():
    out = subprocess.run([sys.executable, "-m", "ballplate.cli", "analyze", "controllability", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    rep = controllability_report()
    assert data == {name: {"rank": r.rank, "states": r.states} for name, r in rep.items()}
    text = subprocess.run([sys.executable, "-m", "ballplate.cli", "analyze", "controllability"],
                          capture_output=True, text=True, timeout=120)
    assert text.returncode == 0 and "rank 4 of 8" in text.stdout and "rank 8 of 8" in text.stdout
