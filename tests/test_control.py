"""IPBC (eq. 12-15) and the PID baseline on the reduced model: closed-loop energy, stability with the paper's
gains, anti-windup, the shared controller interface."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from ballplate_common.control import (
    IPBC, PAPER_PID_GAINS, PID, REGULATION_GAINS, TRACKING_GAINS, Controller, IPBCGains, PIDGains, allocate,
)
from ballplate_common.models import ReducedModel
from ballplate_common.params import DEFAULT_PARAMS

red = ReducedModel()
M = red.mass
vec2 = st.tuples(st.floats(-1, 1), st.floats(-1, 1)).map(np.array)


def reference(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth figure-of-eight: q_d, q_d', q_d''."""
    w = 1.3
    q = np.array([0.08 * math.sin(w * t), 0.05 * math.sin(2 * w * t)])
    qd = np.array([0.08 * w * math.cos(w * t), 0.1 * w * math.cos(2 * w * t)])
    qdd = np.array([-0.08 * w**2 * math.sin(w * t), -0.2 * w**2 * math.sin(2 * w * t)])
    return q, qd, qdd


def ipbc_closed_loop(ctrl: IPBC):
    """The continuous closed loop: reduced plant ``q' = p/M, p' = u`` with (12)-(14), state ``[q, p, zeta]``."""
    def rhs(t, z):
        q, p, zeta = z[:2], z[2:4], z[4:]
        q_d, qd_d, qdd_d = reference(t)
        u, zeta_dot = ctrl.law(*ctrl.errors(q, p, q_d, qd_d), zeta, qdd_d)
        return np.r_[red.vector_field(np.r_[q, p], u), zeta_dot]
    return rhs


@pytest.mark.parametrize("gains", [TRACKING_GAINS, REGULATION_GAINS], ids=["tracking", "regulation"])
def test_ipbc_closed_loop_energy_is_non_increasing_with_the_derived_rate(gains):
    ctrl = IPBC(gains)
    rhs = ipbc_closed_loop(ctrl)
    z0 = np.array([-0.09, 0.06, 0.03, -0.02, 0.05, 0.01])
    t = np.linspace(0, 15, 3001)
    sol = solve_ivp(rhs, (0, 15), z0, method="DOP853", rtol=1e-12, atol=1e-14, t_eval=t)
    H, rate, printed = [], [], []
    for tk, z in zip(sol.t, sol.y.T):
        q_d, qd_d, _ = reference(tk)
        q_t, p_t = ctrl.errors(z[:2], z[2:4], q_d, qd_d)
        H.append(ctrl.energy(q_t, p_t, z[4:]))
        # dH_cl/dt along the trajectory: grad H_cl . (q~', p~', zeta')
        zdot = rhs(tk, z)
        qdd_d = reference(tk)[2]
        gq, gp, gz = ctrl.energy_gradients(q_t, p_t, z[4:])
        exact = gq @ (zdot[:2] - qd_d) + gp @ (zdot[2:4] - M * qdd_d) + gz @ zdot[4:]
        assert exact == pytest.approx(ctrl.energy_rate(q_t, p_t, z[4:]), rel=1e-9, abs=1e-14)
        rate.append(exact)
        printed.append(ctrl.energy_rate_printed(q_t, p_t, z[4:]))
    H, rate, printed = np.array(H), np.array(rate), np.array(printed)
    assert np.all(np.diff(H) <= 1e-12 * H[0])                    # non-increasing
    assert np.all(rate <= 1e-15)
    assert H[-1] < 1e-3 * H[0]                                   # and it does dissipate
    assert np.max(np.abs(printed - rate)) > 0.1 * np.max(np.abs(rate))   # the printed form is not dH/dt


@settings(max_examples=50, deadline=None)
@given(q_t=vec2, p_t=vec2, zeta=vec2)
def test_ipbc_closed_loop_is_eq15_with_k_id_equal_to_k_di(q_t, p_t, zeta):
    ctrl = IPBC(TRACKING_GAINS)
    g = TRACKING_GAINS
    u, zeta_dot = ctrl.law(q_t * 0.1, p_t * 0.05, zeta * 0.05, np.zeros(2))   # q_d'' = 0: p~' = u
    gq, gp, gz = ctrl.energy_gradients(q_t * 0.1, p_t * 0.05, zeta * 0.05)
    np.testing.assert_allclose(p_t * 0.05 / M, gp + gz, rtol=1e-12, atol=1e-15)          # q~' row
    np.testing.assert_allclose(u, -gq - (g.kd + g.kdi) * gp - g.kdi * gz, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(zeta_dot, -gq - g.kdi * gp - g.kdi * gz, rtol=1e-10, atol=1e-14)


def _linear_closed_loop(ctrl) -> np.ndarray:
    """Per-axis closed-loop matrix of (error, error rate, integral state) by differentiating the controller."""
    if isinstance(ctrl, IPBC):
        def f(z):
            u, zd = ctrl.law(np.array([z[0], 0.0]), np.array([z[1], 0.0]), np.array([z[2], 0.0]), np.zeros(2))
            return np.array([z[1] / M, u[0], zd[0]])
    else:
        def f(z):
            u = ctrl.law(np.array([z[0], 0.0]), np.array([z[1], 0.0]), np.array([z[2], 0.0]), np.zeros(2))
            return np.array([z[1], u[0] / M, z[0]])
    return np.column_stack([(f(e) - f(-e)) / 2.0 for e in np.eye(3)])   # f is linear: exact


@pytest.mark.parametrize("ctrl", [IPBC(TRACKING_GAINS), IPBC(REGULATION_GAINS), PID(PAPER_PID_GAINS)],
                         ids=["ipbc-tracking", "ipbc-regulation", "pid"])
def test_paper_gains_give_a_stable_well_damped_loop(ctrl):
    ev = np.linalg.eigvals(_linear_closed_loop(ctrl))
    assert np.all(ev.real < -0.3)
    damping = -ev.real / np.abs(ev)
    assert damping.min() > 0.3
    if isinstance(ctrl, IPBC):
        assert damping.min() > 0.45                              # the IPBC is the better damped of the two


def _regulate(ctrl, q0, T=20.0, dt=0.02, max_tilt=math.radians(10.0), anti_windup=True):
    q, p, sat, Q = np.asarray(q0, float), np.zeros(2), False, []
    for _ in range(int(round(T / dt))):
        u = ctrl.update(q, p, np.zeros(2), np.zeros(2), np.zeros(2), dt, saturated=sat and anti_windup)
        a = allocate(u, DEFAULT_PARAMS, max_tilt)
        sat = a.saturated
        q, p = red.step(q, p, a.u_applied, dt)
        Q.append(q)
    return np.array(Q)


def test_regulation_test_of_sec_VI_A_on_the_reduced_model():
    """The paper's comparison: similar settling, smaller overshoot with the IPBC (50 Hz, 10 deg limit)."""
    qi = _regulate(IPBC(REGULATION_GAINS), [-0.09906, -0.06283])
    qp = _regulate(PID(PAPER_PID_GAINS), [-0.09762, -0.05354])
    for Q in (qi, qp):
        assert np.linalg.norm(Q[-1]) < 1e-4
    settle = [np.nonzero(np.linalg.norm(Q, axis=1) > 5e-3)[0][-1] * 0.02 for Q in (qi, qp)]
    assert 0.5 < settle[0] / settle[1] < 2.0
    overshoot = [np.max(np.maximum(Q[:, 0], 0.0)) / 0.099 for Q in (qi, qp)]
    assert overshoot[0] < overshoot[1] < 0.6


def test_ipbc_tracks_exactly_from_the_reference_and_converges_from_off_it():
    ctrl = IPBC(TRACKING_GAINS)
    dt = 1e-3
    q_d, qd_d, _ = reference(0.0)
    q, p = q_d.copy(), M * qd_d
    for k in range(3000):
        q_d, qd_d, qdd_d = reference(k * dt)
        u = ctrl.update(q, p, q_d, qd_d, qdd_d, dt)
        q, p = red.step(q, p, u, dt)
    assert np.max(np.abs(q - reference(3.0)[0])) < 1e-4          # ZOH of the feed-forward only
    np.testing.assert_allclose(ctrl.zeta, 0.0, atol=1e-3)


def test_discrete_ipbc_follows_the_continuous_closed_loop():
    ctrl = IPBC(TRACKING_GAINS)
    z0 = np.array([-0.05, 0.04, 0.0, 0.0, 0.0, 0.0])
    T = 6.0
    sol = solve_ivp(ipbc_closed_loop(IPBC(TRACKING_GAINS)), (0, T), z0, rtol=1e-10, atol=1e-12)
    dt = 1e-3
    q, p = z0[:2], z0[2:4]
    for k in range(int(round(T / dt))):
        q_d, qd_d, qdd_d = reference(k * dt)
        q, p = red.step(q, p, ctrl.update(q, p, q_d, qd_d, qdd_d, dt), dt)
    np.testing.assert_allclose(q, sol.y[:2, -1], atol=2e-4)
    np.testing.assert_allclose(ctrl.zeta, sol.y[4:, -1], atol=2e-4)


@pytest.mark.parametrize("make", [lambda: IPBC(REGULATION_GAINS), lambda: PID(PAPER_PID_GAINS)], ids=["ipbc", "pid"])
def test_anti_windup_holds_the_integral_and_reduces_overshoot(make):
    ctrl = make()
    assert isinstance(ctrl, Controller)
    args = (np.array([0.1, -0.05]), np.array([0.01, 0.0]), np.zeros(2), np.zeros(2), np.zeros(2), 0.02)
    state = lambda c: c.zeta if isinstance(c, IPBC) else c.integral  # noqa: E731
    ctrl.update(*args, saturated=True)
    np.testing.assert_array_equal(state(ctrl), 0.0)
    ctrl.update(*args, saturated=np.array([True, False]))
    s = state(ctrl)
    assert s[0] == 0.0 and s[1] != 0.0
    ctrl.freeze_integral = True
    ctrl.update(*args)
    np.testing.assert_array_equal(state(ctrl), s)
    ctrl.freeze_integral = False
    ctrl.update(*args)
    assert np.all(state(ctrl) != 0.0)
    ctrl.reset()
    np.testing.assert_array_equal(state(ctrl), 0.0)
    # a far step with a 1 deg tilt limit: the command saturates for seconds
    with_aw = _regulate(make(), [-0.15, 0.0], T=30.0, max_tilt=math.radians(1.0), anti_windup=True)
    without = _regulate(make(), [-0.15, 0.0], T=30.0, max_tilt=math.radians(1.0), anti_windup=False)
    assert np.max(with_aw[:, 0]) < 0.6 * np.max(without[:, 0])
    assert np.linalg.norm(with_aw[-1]) < 1e-4


def test_controllers_share_the_interface_and_start_identically():
    """Both compute the same PD-with-feed-forward force when their integrals are empty and gains match."""
    ipbc = IPBC(IPBCGains(kp=2.0, kd=0.9, ki=0.0, kdi=0.0))
    pid = PID(PIDGains(kp=2.0 / M, kd=0.9 / M, ki=0.0))
    args = (np.array([0.03, -0.02]), np.array([0.01, 0.02]), np.array([0.0, 0.01]), np.array([0.05, 0.0]),
            np.array([0.2, -0.1]), 0.02)
    np.testing.assert_allclose(ipbc.update(*args), pid.update(*args), rtol=1e-12)


def test_gain_validation():
    with pytest.raises(ValueError, match=r"kp\*kd > ki"):
        PIDGains(kp=1.0, kd=1.0, ki=1.5)
    PIDGains(kp=1.0, kd=1.6, ki=1.5)
    with pytest.raises(ValueError, match="kp > 0"):
        PIDGains(kp=-1.0, kd=1.0, ki=0.1)
    with pytest.raises(ValueError, match="kp > 0 and kd > 0"):
        IPBCGains(kp=1.0, kd=0.0, ki=0.1, kdi=0.1)
    with pytest.raises(ValueError, match="ki >= 0"):
        IPBCGains(kp=1.0, kd=0.5, ki=-0.1, kdi=0.1)
    with pytest.raises(ValueError, match="finite"):
        IPBCGains(kp=float("nan"), kd=0.5, ki=0.1, kdi=0.1)
    with pytest.raises(ValueError, match="2 components"):
        IPBC(TRACKING_GAINS).update([0.0], [0.0, 0.0], [0, 0], [0, 0], [0, 0], 0.02)
