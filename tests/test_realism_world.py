"""The true world's robot and ball imperfections (issue 12, docs/REALISM.md), driven on the simulated drivers
directly (no bus): each key makes the truth differ from the nominal world by the amount it sets, in both the
pybullet and the kinematic driver, and the world stays deterministic for a seed with all of them on."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballplate_common.kinematics import rotation_log
from ballplate_common.plate import gravity_in_plate
from ballplate_common.station import DEFAULT_STATION
from hil_sim.kinematic_robot.driver import KinematicDriverConfig, KinematicRobotDriver

pb_driver = pytest.importorskip("hil_sim.pybullet_robot.driver")

RHO = DEFAULT_STATION.params.rho
G = DEFAULT_STATION.params.g
PERIOD = 0.005
DRIVERS = ("kinematic", "pybullet")


def make(name: str, realism: dict[str, float] | None = None, **kw):
    """A configured, active driver without images."""
    if name == "pybullet":
        d = pb_driver.PybulletRobotDriver(pb_driver.PybulletDriverConfig(images=False, realism=realism or {}, **kw))
    else:
        d = KinematicRobotDriver(KinematicDriverConfig(images=False, realism=realism or {}, **kw))
    d.configure()
    d.activate()
    return d


def hold(d, periods: int, record=None) -> list:
    """Command the initial posture for ``periods`` control periods; ``record(d)`` after each."""
    out = []
    for _ in range(periods):
        d.write(d.initial_q)
        d.step(PERIOD)
        if record is not None:
            out.append(record(d))
    return out


def roll_acceleration(d, seconds: float = 0.8) -> float:
    """Acceleration of the ball along -y on a plate held at a roll tilt (fit of y(t), from rest)."""
    rows = hold(d, round(seconds / PERIOD), lambda d: (d.ground_truth().stamp, d.ground_truth().position[1]))
    a = np.array(rows)
    return -2.0 * np.polyfit(a[:, 0], a[:, 1], 2)[0]


# ------------------------------------------------------------------------------------------ robot.joint_lag_ms
@pytest.mark.parametrize("name", DRIVERS)
def test_joint_lag_step_response_reaches_63_percent_at_tau(name) -> None:
    tau = 0.030
    d = make(name, {"robot.joint_lag_ms": 1e3 * tau})
    q0 = d.read().position.copy()
    step = np.zeros(d.dof)
    step[0] = 0.002                          # rad: small enough for every rate limit
    target = q0 + step
    frac = []
    for _ in range(40):
        d.write(target)
        d.step(PERIOD)
        frac.append((d.now(), (d.read().position[0] - q0[0]) / step[0]))
    d.shutdown()
    t, f = np.array(frac).T
    t63 = t[np.argmax(f >= 1.0 - math.exp(-1.0))]
    assert abs(t63 - tau) <= PERIOD + 1e-9, (t63, f)
    assert f[-1] == pytest.approx(1.0 - math.exp(-t[-1] / tau), abs=0.03)   # first order all the way
    if name == "kinematic":                  # ideal joints: exactly the lagged target, exactly discretised
        assert f[np.argmin(abs(t - tau))] == pytest.approx(1.0 - math.exp(-1.0), abs=1e-9)


def test_joint_lag_zero_is_todays_world_bit_for_bit() -> None:
    def run(realism):
        d = make("kinematic", realism, initial_tilt=(0.02, 0.0))
        q = d.initial_q.copy()
        rows = []
        for k in range(60):
            q[1] = d.initial_q[1] + 0.02 * math.sin(0.1 * k)
            d.write(q)
            d.step(PERIOD)
            rows.append(np.r_[d.read().position, d.ground_truth().position])
        d.shutdown()
        return np.array(rows)

    assert np.array_equal(run({}), run({"robot.joint_lag_ms": 0.0}))
    assert not np.array_equal(run({}), run({"robot.joint_lag_ms": 5.0}))


# ------------------------------------------------------------------------------------------ robot.encoder_noise
def test_encoder_noise_is_on_the_measurement_not_on_the_physics() -> None:
    sigma = 1e-4
    noisy, clean = make("kinematic", {"robot.encoder_noise_rad": sigma}, seed=3), make("kinematic", seed=3)
    err, truth, first = [], [], None
    for _ in range(200):
        for d in (noisy, clean):
            d.write(d.initial_q)
            d.step(PERIOD)
        m = noisy.read()
        first = m.position if first is None else first
        assert np.array_equal(m.position, noisy.read().position)     # one sample per instant
        err.append(m.position - noisy._measured_position())
        truth.append((noisy.ground_truth().position, clean.ground_truth().position))
    e = np.array(err)
    assert e.std() == pytest.approx(sigma, rel=0.07)                 # 1400 draws: 3.7 standard errors
    assert abs(e.mean()) < 4 * sigma / math.sqrt(e.size)
    assert np.all(np.abs(np.corrcoef(e.T)[np.triu_indices(7, 1)]) < 4 / math.sqrt(len(e)))   # independent joints
    assert all(np.array_equal(a, b) for a, b in truth)               # the world is the same
    other = make("kinematic", {"robot.encoder_noise_rad": sigma}, seed=4)
    other.write(other.initial_q)
    other.step(PERIOD)
    assert np.all(other.read().position != first)                   # the seed draws it


# ------------------------------------------------------------------------------------------ ball.rolling_friction
@pytest.mark.parametrize("name", DRIVERS)
@pytest.mark.parametrize("c", [1e-4, 3e-4])
def test_rolling_friction_reduces_the_acceleration_as_the_torque_model_says(name, c) -> None:
    """A torque c N against the rolling: a = (5/7) g (sin a - (c/rho) cos a), the same in both drivers."""
    tilt = math.radians(2.0)
    d = make(name, {"ball.rolling_friction": c}, initial_tilt=(tilt, 0.0))
    acc = roll_acceleration(d)
    d.shutdown()
    ideal = -(5.0 / 7.0) * gravity_in_plate(tilt, 0.0, 1.0, G)[1]
    assert acc / ideal == pytest.approx(1.0 - c / (RHO * math.tan(tilt)), abs=0.005)


@pytest.mark.parametrize("name", DRIVERS)
def test_rolling_friction_holds_the_ball_below_its_tilt(name) -> None:
    """Stiction: c = 1e-3 m holds the ball up to atan(c/rho) = 1.64 deg; at 1 deg it stays where a free ball
    would have rolled 15 mm in 0.5 s (pybullet's solver lets a resting ball creep by tens of um/s, FACTS.md)."""
    tilt = math.radians(1.0)
    d = make(name, {"ball.rolling_friction": 1e-3}, initial_tilt=(tilt, 0.0), ball_start=(0.02, 0.0))
    y = hold(d, 100, lambda d: d.ground_truth().position[:2].copy())
    d.shutdown()
    free = 0.5 * (5.0 / 7.0) * G * math.sin(tilt) * 0.5**2
    assert np.max(np.abs(np.array(y) - (0.02, 0.0))) < (1e-3 if name == "pybullet" else 1e-9) * free


def test_pybullet_pair_coefficients_equal_the_keys() -> None:
    d = make("pybullet", {"ball.rolling_friction": 2e-4, "ball.spinning_friction": 5e-4})
    pb, cid = d._pb, d._cid
    ball = pb.getDynamicsInfo(d._ball, -1, physicsClientId=cid)
    plate = pb.getDynamicsInfo(d._body, d._plate_link, physicsClientId=cid)
    d.shutdown()
    mu_b, mu_p = ball[1], plate[1]
    # Bullet: c_pair = c_ball mu_plate + c_plate mu_ball (rolling friction is index 6, spinning 7)
    assert ball[6] * mu_p + plate[6] * mu_b == pytest.approx(2e-4, rel=1e-12)
    assert ball[7] * mu_p + plate[7] * mu_b == pytest.approx(5e-4, rel=1e-12)


# ------------------------------------------------------------------------------------------ ball.spinning_friction
@pytest.mark.parametrize("name", DRIVERS)
def test_spinning_friction_stops_a_spin_at_c_n_over_j(name) -> None:
    """A ball spinning about the normal of a level plate decelerates at c N / j = c g / (0.4 rho^2)."""
    c, w0 = 5e-4, 4.0
    d = make(name, {"ball.spinning_friction": c})
    if name == "pybullet":
        d._pb.resetBaseVelocity(d._ball, [0, 0, 0], [0, 0, w0], physicsClientId=d._cid)

        def spin(d):
            return d.ball_velocity()[1][2]
    else:
        d._spin = w0

        def spin(d):
            return d._spin
    rows = hold(d, 20, lambda d: (d.now(), spin(d)))
    d.shutdown()
    t, w = np.array(rows).T
    decel = -np.polyfit(t, w, 1)[0]
    assert decel == pytest.approx(c * G / (0.4 * RHO**2), rel=0.01)


def _wobble(d, periods: int, amp: float = 0.02):
    """Tilt the plate about both axes (1 Hz and 0.7 Hz) while the ball rolls; per period the ball's spin about
    the plate normal relative to the plate, from ground truth (rad/s) and the ball's plate-frame xy."""
    arm, home, c = d.arm, np.array(DEFAULT_STATION.home_q), np.array(DEFAULT_STATION.plate_center)
    q, out, prev = d.initial_q.copy(), [], None
    for k in range(periods):
        t = k * PERIOD
        q = arm.solve_plate_orientation((amp * math.sin(2 * math.pi * t), amp * math.sin(1.4 * math.pi * t)),
                                        q, c, q_comfort=home).q
        d.write(q)
        d.step(PERIOD)
        gt = d.ground_truth()
        R = Rotation.from_quat(np.r_[gt.quaternion[1:], gt.quaternion[0]]).as_matrix()
        if prev is not None:       # the plate-frame angular velocity relative to the plate, its normal part
            out.append((rotation_log(R @ prev.T)[2] / PERIOD, *gt.position[:2]))
        prev = R
    d.shutdown()
    return np.array(out)


def test_free_spin_is_torque_free_rigid_body_physics() -> None:
    """FACTS.md saw the ball spin about the plate normal with spinning friction 0. No contact force then has a
    moment about the normal, so d(n . w_ball)/dt = w_ball . (w_plate x n): pybullet follows that prediction
    (integrated per physics step from its own velocities), so the spin is physics, not a solver artefact."""
    d = make("pybullet", {"ball.spinning_friction": 0.0}, ball_start=(0.03, -0.02))
    pb, cid = d._pb, d._cid
    arm, home, c = d.arm, np.array(DEFAULT_STATION.home_q), np.array(DEFAULT_STATION.plate_center)

    def plate():
        ls = pb.getLinkState(d._body, d._plate_link, computeLinkVelocity=1, computeForwardKinematics=1,
                             physicsClientId=cid)
        return np.array(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)[:, 2], np.array(ls[7])

    q, pred, meas = d.initial_q.copy(), 0.0, []
    for k in range(600):
        t = k * PERIOD
        q = arm.solve_plate_orientation((0.02 * math.sin(2 * math.pi * t), 0.02 * math.sin(1.4 * math.pi * t)),
                                        q, c, q_comfort=home).q
        d.write(q)
        for _ in range(5):
            n, w_p = plate()
            w_b = d.ball_velocity()[1]
            pred += d.physics_dt * float(w_b @ np.cross(w_p, n))
            d.step(d.physics_dt)
        n, _ = plate()
        meas.append((float(n @ d.ball_velocity()[1]), pred))
    d.shutdown()
    m, p = np.array(meas).T
    assert np.max(np.abs(m)) > 0.02
    assert np.max(np.abs(m - p)) < 0.01 * np.max(np.abs(m))


def test_without_spinning_friction_the_ball_spins_freely_alike_in_both_drivers() -> None:
    """pybullet's old default, spinning friction 0: the plate turning under the rolling ball makes it spin
    about the normal (rigid-body physics, not a solver artefact); the kinematic driver's spin model agrees.
    With the physical default (1e-3 m) the spin relative to the plate stays 0 (the model's no-twist rolling)."""
    free = {name: _wobble(make(name, {"ball.spinning_friction": 0.0}, ball_start=(0.03, -0.02)), 400)
            for name in DRIVERS}
    spin_pb, spin_k = free["pybullet"][:, 0], free["kinematic"][:, 0]
    assert np.sqrt(np.mean(spin_pb**2)) > 5e-3                    # it does spin
    assert np.max(np.abs(spin_pb - spin_k)) < 0.1 * np.max(np.abs(spin_pb))
    default = _wobble(make("pybullet", ball_start=(0.03, -0.02)), 400)
    assert np.sqrt(np.mean(default[:, 0] ** 2)) < 0.02 * np.sqrt(np.mean(spin_pb**2))
    assert np.max(np.abs(default[:, 1:] - free["pybullet"][:, 1:])) < 1e-3   # the rolling is the same


# ------------------------------------------------------------------------------------------ ball.radius_error_mm
@pytest.mark.parametrize("name", DRIVERS)
def test_radius_error_is_the_true_ball(name) -> None:
    err = 2.0
    tilt = 0.0349
    d = make(name, {"ball.radius_error_mm": err}, initial_tilt=(tilt, 0.0))
    assert d.params.rho == pytest.approx(RHO + 1e-3 * err) and d.nominal_params.rho == RHO
    z = d.ground_truth().position[2]
    acc = roll_acceleration(d)
    d.shutdown()
    assert z == pytest.approx(RHO + 1e-3 * err, abs=2e-5)          # ground truth: the true centre height
    # a solid sphere rolls at (5/7) g sin whatever its radius
    assert acc == pytest.approx((5.0 / 7.0) * G * math.sin(tilt), rel=0.01)


def test_radius_error_reaches_the_renderer() -> None:
    d = KinematicRobotDriver(KinematicDriverConfig(realism={"ball.radius_error_mm": -1.5}))
    d.configure()
    try:
        assert d._renderer.params.rho == pytest.approx(RHO - 1.5e-3)
        assert d.capture() is not None
    finally:
        d.shutdown()


# ------------------------------------------------------------------------------------------ ball.spin_drift_rad_s
def _rotations(rows) -> list[np.ndarray]:
    return [Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix() for q in rows]


@pytest.mark.parametrize("name", DRIVERS)
def test_spin_drift_turns_a_resting_ball_about_the_normal_at_the_set_rate(name) -> None:
    """Level plate, ball at rest: the true ball is the drift-free one turned about the plate normal by rate x t
    (pybullet's drift-free ball creeps by ~1e-4 rad in 1.5 s; the comparison takes that out)."""
    rate = 0.1

    def run(realism):
        d = make(name, realism)
        rows = hold(d, 300, lambda d: (d.now(), d.ground_truth().quaternion))
        d.shutdown()
        return [t for t, _ in rows], _rotations([q for _, q in rows])

    (t, R1), (_, R0) = run({"ball.spin_drift_rad_s": rate}), run({})
    for tk, a, b in zip(t, R1, R0):
        # the drift's axis is the normal in the ball's body, which the creep has tilted: a second-order error
        creep = np.linalg.norm(Rotation.from_matrix(b).as_rotvec())
        assert Rotation.from_matrix(a @ b.T).as_rotvec() == pytest.approx([0.0, 0.0, rate * tk],
                                                                           abs=1e-7 + creep * rate * tk)
    assert t[-1] == pytest.approx(1.5)


@pytest.mark.parametrize("name", DRIVERS)
def test_spin_drift_adds_its_rate_to_a_rolling_balls_spin_and_odometry_cannot_see_it(name) -> None:
    """Rolling on a tilted plate: the drifting ball's spin about the plate normal (relative to the plate, from
    successive ground-truth orientations) exceeds the drift-free ball's by the set rate; its path is the same."""
    rate = -0.2

    def run(realism):
        d = make(name, realism, initial_tilt=(0.02, -0.015), ball_start=(0.03, 0.02))
        rows = hold(d, 120, lambda d: (d.ground_truth().position.copy(), d.ground_truth().quaternion))
        d.shutdown()
        R = _rotations([q for _, q in rows])
        w = np.array([rotation_log(b @ a.T) / PERIOD for a, b in itertools.pairwise(R)])   # plate frame
        return np.array([p for p, _ in rows]), w

    (p1, w1), (p0, w0) = run({"ball.spin_drift_rad_s": rate}), run({})
    assert np.array_equal(p1, p0)
    assert np.max(np.abs(p0[-1, :2] - p0[0, :2])) > 0.01            # it did roll
    assert np.mean(w1[:, 2] - w0[:, 2]) == pytest.approx(rate, rel=0.01)
    assert np.max(np.abs(w1[:, 2] - w0[:, 2] - rate)) < 0.05 * abs(rate)


# ------------------------------------------------------------------------------------------ determinism
ALL_ON = {"robot.joint_lag_ms": 20.0, "robot.encoder_noise_rad": 1e-4, "ball.rolling_friction": 2e-4,
          "ball.spinning_friction": 5e-4, "ball.radius_error_mm": 0.5, "ball.spin_drift_rad_s": 0.05}


@pytest.mark.parametrize("name", DRIVERS)
def test_every_perturbation_on_a_moving_plate_is_deterministic_for_a_seed(name) -> None:
    """Driven directly with a moving plate (the lag, the contact and the drift all act): same seed, same
    ground truth and same measured joints, bit for bit; another seed, other encoder noise."""
    def run(seed):
        d = make(name, ALL_ON, seed=seed, ball_start=(0.03, -0.02))
        arm, home, c = d.arm, np.array(DEFAULT_STATION.home_q), np.array(DEFAULT_STATION.plate_center)
        q, rows = d.initial_q.copy(), []
        for k in range(100):
            t = k * PERIOD
            q = arm.solve_plate_orientation((0.03 * math.sin(2 * math.pi * t), 0.02 * math.sin(3 * t)), q, c,
                                            q_comfort=home).q
            d.write(q)
            d.step(PERIOD)
            gt = d.ground_truth()
            rows.append(np.r_[gt.position, gt.quaternion, d.read().position])
        d.shutdown()
        return np.array(rows)

    a, b, other = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert np.array_equal(a[:, :7], other[:, :7]) and not np.array_equal(a[:, 7:], other[:, 7:])


@pytest.mark.parametrize("name", DRIVERS)
def test_every_perturbation_on_is_deterministic_for_a_seed(name, tmp_path) -> None:
    """The robot process's own loop (no bus): two runs of the same seed write identical ground_truth.csv."""
    from hil_sim.process.config import RobotProcessConfig
    from hil_sim.robot_process import run_local

    def run(out):
        cfg = RobotProcessConfig.from_dict({"driver": name, "duration": 0.5, "out_dir": str(out), "seed": 7,
                                            "publish_images": False, "hold_tilt": [0.03, -0.02],
                                            "realism": ALL_ON})
        status, _ = run_local(cfg)
        assert status == 0
        return (out / "ground_truth.csv").read_text()

    a, b = run(tmp_path / "a"), run(tmp_path / "b")
    assert a == b and len(a.splitlines()) > 100
    ideal = RobotProcessConfig.from_dict({"driver": name, "duration": 0.5, "out_dir": str(tmp_path / "c"),
                                          "seed": 7, "publish_images": False, "hold_tilt": [0.03, -0.02]})
    run_local(ideal)
    assert (tmp_path / "c" / "ground_truth.csv").read_text() != a
