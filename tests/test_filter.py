"""BallFilter: convergence, control input, coasting, outlier gating, checkpoint round trip."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ballplate_common.vision import BallFilter, FilterConfig

DT = 0.02  # 50 Hz camera


def rolling(t: np.ndarray, a: float = 0.8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ball rolling back and forth: x = A sin(w t), y = A/2 cos(w t), peak acceleration ``a``."""
    w = 2.0
    A = a / w**2
    p = np.column_stack((A * np.sin(w * t), 0.5 * A * np.cos(w * t)))
    v = np.column_stack((A * w * np.cos(w * t), -0.5 * A * w * np.sin(w * t)))
    acc = np.column_stack((-A * w**2 * np.sin(w * t), -0.5 * A * w**2 * np.cos(w * t)))
    return p, v, acc


def run(f: BallFilter, t: np.ndarray, z: np.ndarray, u: np.ndarray | None = None):
    est_p, est_v = [], []
    for k, tk in enumerate(t):
        f.update(tk, z[k], u=None if u is None else u[k])
        est_p.append(f.position)
        est_v.append(f.velocity)
    return np.array(est_p), np.array(est_v)


def test_constant_velocity_converges_below_the_measurement_noise():
    rng = np.random.default_rng(0)
    t = np.arange(100) * DT
    v_true = np.array([0.12, -0.05])
    p_true = np.array([0.02, 0.01]) + t[:, None] * v_true
    z = p_true + rng.normal(0.0, 1e-3, p_true.shape)
    f = BallFilter(FilterConfig(accel_sigma=0.2, meas_sigma=1e-3))
    p, v = run(f, t, z)
    late = slice(50, None)
    assert np.sqrt(np.mean((p[late] - p_true[late]) ** 2)) < 0.6e-3       # < 1 mm measurement noise
    assert np.max(np.linalg.norm(v[late] - v_true, axis=1)) < 0.03
    assert f.n_updates == 99 and f.n_resets == 1 and f.coasting_for == 0.0


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_rolling_ball_is_tracked(model):
    rng = np.random.default_rng(1)
    t = np.arange(200) * DT
    p_true, v_true, _ = rolling(t)
    z = p_true + rng.normal(0.0, 0.5e-3, p_true.shape)
    p, v = run(BallFilter(FilterConfig(model=model, meas_sigma=0.5e-3)), t, z)
    late = slice(50, None)
    assert np.max(np.linalg.norm(p[late] - p_true[late], axis=1)) < 2.0e-3
    assert np.sqrt(np.mean(np.sum((v[late] - v_true[late]) ** 2, axis=1))) < 0.03


def test_commanded_acceleration_as_control_input_removes_the_lag():
    rng = np.random.default_rng(1)
    t = np.arange(200) * DT
    p_true, v_true, acc = rolling(t)
    z = p_true + rng.normal(0.0, 0.5e-3, p_true.shape)
    cfg = FilterConfig(meas_sigma=0.5e-3, accel_sigma=0.2)    # a model that is told what the plate does
    late = slice(50, None)
    _, v_blind = run(BallFilter(cfg), t, z)
    _, v_told = run(BallFilter(cfg), t, z, u=acc)
    rms = [np.sqrt(np.mean(np.sum((v[late] - v_true[late]) ** 2, axis=1))) for v in (v_blind, v_told)]
    assert rms[1] < 0.01 and rms[1] < 0.2 * rms[0]


def test_coasting_extrapolates_then_stops_and_reinitializes():
    f = BallFilter(FilterConfig(max_coast=0.2, accel_sigma=0.1))
    for k in range(30):                    # a steady 0.1 m/s along x
        f.update(k * DT, np.array([0.1 * k * DT, 0.0]))
    t_last = 29 * DT
    x_last = f.position[0]
    f.predict(t_last + 0.1)
    assert f.coasting_for == pytest.approx(0.1)
    assert not f.lost
    assert f.position[0] == pytest.approx(x_last + 0.01, abs=1e-3)
    P_at_coast = f.covariance[0, 0]
    f.predict(t_last + 0.5)                # past max_coast: the state is held at the horizon
    assert f.lost and f.coasting_for == pytest.approx(0.5)
    assert f.position[0] == pytest.approx(x_last + 0.02, abs=1.5e-3)
    assert f.covariance[0, 0] > P_at_coast
    assert f.predicted_position(t_last + 5.0)[0] == pytest.approx(f.position[0])
    upd = f.update(t_last + 0.52, np.array([-0.05, 0.03]))    # whatever it is, it re-initializes
    assert upd.accepted and upd.reset
    np.testing.assert_allclose(f.position, [-0.05, 0.03])
    np.testing.assert_allclose(f.velocity, [0.0, 0.0])
    assert f.coasting_for == 0.0


def test_a_measurement_after_a_long_gap_reinitializes_even_without_predict_calls():
    f = BallFilter(FilterConfig(max_coast=0.2))
    f.update(0.0, np.array([0.0, 0.0]))
    f.update(0.02, np.array([0.002, 0.0]))
    upd = f.update(0.5, np.array([0.01, 0.0]))
    assert upd.reset and f.n_resets == 2
    upd = f.update(0.6, np.array([0.012, 0.0]))
    assert upd.accepted and not upd.reset


def test_outliers_are_gated_and_a_persistent_jump_resets():
    rng = np.random.default_rng(2)
    f = BallFilter(FilterConfig(max_rejections=3, meas_sigma=1e-3))
    for k in range(40):
        f.update(k * DT, np.array([0.05, -0.02]) + rng.normal(0.0, 1e-3, 2))
    before = f.position
    upd = f.update(40 * DT, np.array([0.10, -0.02]))               # 5 cm off: a wrong lock
    assert not upd.accepted and not upd.reset and upd.mahalanobis2 > f.config.gate_chi2
    assert np.linalg.norm(f.position - before) < 1e-3
    assert f.n_rejected == 1
    assert f.update(41 * DT, np.array([0.05, -0.02])).accepted     # back to normal
    assert f.rejections == 0
    # a real jump (the ball was moved): rejected max_rejections - 1 times, then taken
    results = [f.update((42 + i) * DT, np.array([-0.1, 0.1])) for i in range(3)]
    assert [r.accepted for r in results] == [False, False, True] and results[-1].reset
    np.testing.assert_allclose(f.position, [-0.1, 0.1])


def test_state_round_trips_through_json():
    rng = np.random.default_rng(3)
    t = np.arange(60) * DT
    p_true, _, acc = rolling(t)
    z = p_true + rng.normal(0.0, 1e-3, p_true.shape)
    for model in ("cv", "ca"):
        a = BallFilter(FilterConfig(model=model))
        run(a, t[:30], z[:30])
        b = BallFilter.from_dict(json.loads(json.dumps(a.to_dict())))
        assert b.to_dict() == a.to_dict()
        assert b.config == a.config
        pa, va = run(a, t[30:], z[30:], u=acc[30:])
        pb, vb = run(b, t[30:], z[30:], u=acc[30:])
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(va, vb)


def test_from_dict_rejects_bad_state():
    d = BallFilter().to_dict()
    d["config"]["accel_sgima"] = 1.0
    with pytest.raises(ValueError, match="unknown"):
        BallFilter.from_dict(d)
    d = BallFilter().to_dict()
    d["x"][0] = math.nan
    with pytest.raises(ValueError, match="finite"):
        BallFilter.from_dict(d)


def test_uninitialized_filter_is_lost_and_first_update_initializes():
    f = BallFilter()
    assert not f.initialized and f.lost and f.coasting_for == math.inf
    f.predict(1.0)                         # nothing to predict: no-op
    assert f.time is None
    upd = f.update(1.0, np.array([0.01, 0.02]))
    assert upd.reset and f.initialized and not f.lost
    with pytest.raises(RuntimeError):
        BallFilter().predicted_position(0.0)
