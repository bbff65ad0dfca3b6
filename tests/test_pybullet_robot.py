"""The pybullet driver: the plate on the arm, rolling as the model says, crisp tilt tracking, determinism,
images, agreement with the independent kinematic driver, and the ``ballplate sim`` done-check."""
from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("pybullet")

from ballplate_common.plate import gravity_in_plate, plate_rotation  # noqa: E402
from ballplate_common.station import DEFAULT_STATION  # noqa: E402
from hil_sim.ground_truth import HEADER, read_ground_truth  # noqa: E402
from hil_sim.kinematic_robot.driver import KinematicDriverConfig, KinematicRobotDriver  # noqa: E402
from hil_sim.pybullet_robot.driver import (PLATE_LINK, PybulletDriverConfig, PybulletRobotDriver,  # noqa: E402
                                           augmented_urdf)

G = DEFAULT_STATION.params.g
RHO = DEFAULT_STATION.params.rho
PERIOD = 0.005


def test_augmented_urdf_fixes_the_plate_to_the_end_effector() -> None:
    root = ET.fromstring(augmented_urdf(DEFAULT_STATION))
    joint = next(j for j in root.findall("joint") if j.find("child").get("link") == PLATE_LINK)
    assert joint.get("type") == "fixed" and joint.find("parent").get("link") == DEFAULT_STATION.ee_link
    box = root.find(f"link[@name='{PLATE_LINK}']/collision/geometry/box")
    assert [float(v) for v in box.get("size").split()] == [0.4, 0.4, 0.005]
    assert float(root.find(f"link[@name='{PLATE_LINK}']/inertial/mass").get("value")) == 1.3
    assert all(m.get("filename").startswith("/") for m in root.iter("mesh"))


def test_plate_link_is_the_plate_frame_of_the_arm_model() -> None:
    d = PybulletRobotDriver(PybulletDriverConfig(images=False, initial_tilt=(0.05, -0.08)))
    d.configure()
    try:
        T_pb, _, _ = d._scene()
        assert np.allclose(T_pb, d.arm.world_from_plate(d.read().position), atol=1e-9)
        assert np.allclose(T_pb[:3, :3], plate_rotation(0.05, -0.08), atol=1e-6)
        assert np.allclose(T_pb[:3, 3], DEFAULT_STATION.plate_center, atol=1e-6)
    finally:
        d.shutdown()


@pytest.mark.parametrize("tilt", [(0.0349, 0.0), (0.0, -0.05), (0.03, 0.04)])
def test_ball_accelerates_at_five_sevenths_g_sin_tilt_and_rolls_without_slip(tilt) -> None:
    d = PybulletRobotDriver(PybulletDriverConfig(images=False, initial_tilt=tilt, ball_start=(0.0, 0.0)))
    d.configure()
    d.activate()
    slips, speeds, rows = [], [], []
    for _ in range(161):                           # 0.8 s (the ball stays on the plate)
        gt = d.ground_truth()
        rows.append((gt.stamp, *gt.position, gt.plate_roll, gt.plate_pitch))
        v, w = d.ball_velocity()
        n = gt.world_from_plate[:3, 2]
        slips.append(np.linalg.norm(v + np.cross(w, -RHO * n)))   # contact point velocity (the plate is still)
        speeds.append(np.linalg.norm(v))
        d.write(d.initial_q)
        d.step(PERIOD)
    d.shutdown()
    a = np.array(rows)
    expected = (5.0 / 7.0) * gravity_in_plate(*tilt, 1.0, G)[:2]
    for axis in (0, 1):
        acc = 2.0 * np.polyfit(a[:, 0], a[:, 1 + axis], 2)[0]
        assert acc == pytest.approx(expected[axis], rel=0.01, abs=1e-4)
    assert max(speeds) > 0.1
    assert max(slips) < 1e-3 * max(speeds) + 1e-5   # rolls: v = omega x r at the contact
    assert np.allclose(a[:, 3], RHO, atol=2e-5)     # on the plate, not bouncing
    assert np.allclose(a[:, 4:6], tilt, atol=1e-5)  # the plate holds the tilt under the rolling ball


def test_plate_tracks_tilt_commands_crisply() -> None:
    d = PybulletRobotDriver(PybulletDriverConfig(images=False))
    d.configure()
    d.activate()
    arm, home, c = d.arm, np.array(DEFAULT_STATION.home_q), np.array(DEFAULT_STATION.plate_center)
    q, errs, centre = d.initial_q.copy(), [], []
    amp, w = 0.15, 2 * math.pi * 1.0              # 8.6 deg at 1 Hz, both axes
    for k in range(300):
        t = k * PERIOD
        roll, pitch = amp * math.sin(w * t), amp * math.sin(0.7 * w * t)
        droll, dpitch = amp * w * math.cos(w * t), amp * 0.7 * w * math.cos(0.7 * w * t)
        q = arm.solve_plate_orientation((roll, pitch), q, c, q_comfort=home).q
        omega = np.array([0.0, dpitch, 0.0]) + plate_rotation(0.0, pitch) @ np.array([droll, 0.0, 0.0])
        d.write(q, arm.joint_velocity(q, np.r_[0.0, 0.0, 0.0, omega]))
        gt = d.ground_truth()
        if k > 10:
            errs.append((gt.plate_roll - roll, gt.plate_pitch - pitch))
            centre.append(np.linalg.norm(gt.world_from_plate[:3, 3] - c))
        d.step(PERIOD)
    d.shutdown()
    assert np.max(np.abs(errs)) < 0.5e-3           # rad: the arm tracks 1 Hz tilts within 0.5 mrad
    assert max(centre) < 0.1e-3                     # the plate centre stays put


def test_deterministic_for_a_seed() -> None:
    pytest.importorskip("hil_sim.renderer")

    def run(seed: int):
        d = PybulletRobotDriver(PybulletDriverConfig(seed=seed, initial_tilt=(0.02, -0.01), ball_start=(0.03, 0.02)))
        d.configure()
        d.activate()
        for _ in range(20):
            d.write(d.initial_q)
            d.step(PERIOD)
        gt, frame = d.ground_truth(), d.capture()
        d.shutdown()
        return gt, frame

    (g1, f1), (g2, f2), (_, f3) = run(1), run(1), run(2)
    assert np.array_equal(g1.position, g2.position) and np.array_equal(g1.quaternion, g2.quaternion)
    assert g1.position[0] != 0.03                  # the ball did move
    assert np.array_equal(f1.left, f2.left) and np.array_equal(f1.right, f2.right)
    assert not np.array_equal(f1.left, f3.left)    # sensor noise follows the seed


def test_agrees_with_the_kinematic_driver_on_a_moving_plate() -> None:
    """Two independent simulations (rigid-body physics vs the core's pH model) of the same commands."""
    out = {}
    for name, drv in (("pybullet", PybulletRobotDriver(PybulletDriverConfig(images=False, ball_start=(0.05, -0.03)))),
                      ("kinematic", KinematicRobotDriver(KinematicDriverConfig(images=False,
                                                                               ball_start=(0.05, -0.03))))):
        drv.configure()
        drv.activate()
        arm, home, c = drv.arm, np.array(DEFAULT_STATION.home_q), np.array(DEFAULT_STATION.plate_center)
        q, rows = drv.initial_q.copy(), []
        for k in range(300):
            t = k * PERIOD
            tilt = (0.01 * math.sin(math.pi * t), 0.01 * (1 - math.cos(0.7 * math.pi * t)))
            q = arm.solve_plate_orientation(tilt, q, c, q_comfort=home).q
            drv.write(q)
            rows.append(drv.ground_truth().position[:2])
            drv.step(PERIOD)
        drv.shutdown()
        out[name] = np.array(rows)
    travel = np.max(np.abs(out["pybullet"] - out["pybullet"][0]))
    assert travel > 0.03
    assert np.max(np.abs(out["pybullet"] - out["kinematic"])) < 0.01 * travel + 1e-4


def test_ballplate_sim_done_check(tmp_path) -> None:
    """The issue's done-check: hold roll 0.0349 for 1 s; the ball accelerates at (5/7) g sin(0.0349) to -y."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "ballplate.cli", "sim", "--hold-tilt", "0.0349,0",
                           "--duration", "1", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    text = (out / "ground_truth.csv").read_text()
    assert text.splitlines()[0] == HEADER and text.endswith("\n")
    gt = read_ground_truth(out / "ground_truth.csv")
    assert len(gt) >= 200 and gt.t[-1] == pytest.approx(1.0)
    assert np.allclose(np.diff(gt.t), PERIOD)
    assert np.allclose(gt.quaternion[0], [1, 0, 0, 0]) and gt.position[0, 2] == pytest.approx(RHO, abs=1e-5)
    expected = -(5.0 / 7.0) * G * math.sin(0.0349)
    assert gt.acceleration(1) == pytest.approx(expected, rel=0.01)
    assert abs(gt.acceleration(0)) < 0.01 * abs(expected)
    assert np.allclose(gt.plate_roll, 0.0349, atol=1e-5)


@pytest.mark.parametrize("args,needle", [
    (["--hold-tilt", "0.03", "--duration", "1"], "--hold-tilt"),
    (["--hold-tilt", "0.03,x", "--duration", "1"], "--hold-tilt"),
    (["--hold-tilt", "0.5,0", "--duration", "1"], "10 deg"),
    (["--hold-tilt", "0,0", "--duration", "0"], "--duration"),
    (["--hold-tilt", "0,0", "--duration", "1", "--ball-start", "0.3,0"], "--ball-start"),
])
def test_ballplate_sim_bad_arguments_are_one_line_user_errors(tmp_path, args, needle) -> None:
    proc = subprocess.run([sys.executable, "-m", "ballplate.cli", "sim", "--out", str(tmp_path / "x"), *args],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    err = [ln for ln in proc.stderr.splitlines() if not ln.startswith("pybullet build time")]
    assert len(err) == 1 and needle in err[0] and "Traceback" not in proc.stderr
