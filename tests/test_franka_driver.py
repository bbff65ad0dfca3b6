"""The Franka FR3 driver (hil_sim/franka_robot) against franka-sim, a server of libfranka's own protocol.

franka-sim runs in its own venv (it pins numpy 1.26, the project needs numpy 2): ``make`` builds
``.venv/franka-sim``; ``BALLPLATE_FRANKA_SIM_PYTHON`` names another interpreter. Each server binds a loopback
address of its own (libfranka's port is fixed at 1337), so parallel runs do not collide. The server enforces
the FCI's motion limits and communication constraints, as the real robot does.

What is proven here: the driver contract (the conformance suite, re-run against the FR3 but for its three
camera tests: this driver has no camera), and each safety path as the real robot would produce it: a reflex
from a commanded jump, a ``communication_constraints_violation`` from a stalled loop, a lost connection
(server killed), a measured joint beyond its limit; each ends in ``error`` naming the cause, and the robot
process run over the driver ends with exit status 1 and the cause in its lifecycle detail. And the mixed-HIL
world: the simulated plate on the measured flange pose, the ball rolling as the FR3 tilts it.
"""
from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pylibfranka", reason="pylibfranka not installed (the 'franka' extra)")

from hil_sim.driver import DriverError, LifecycleError, RobotDriver  # noqa: E402
from hil_sim.franka_robot.config import FrankaDriverConfig  # noqa: E402
from hil_sim.franka_robot.driver import FrankaDriver  # noqa: E402
from hil_sim.franka_robot.launcher import FrankaSim, franka_sim_python, start_franka_sim  # noqa: E402
from tests import test_driver_conformance as conformance  # noqa: E402

PERIOD = 0.005


def _python():
    py = franka_sim_python()
    if py is None:
        pytest.skip("franka-sim not installed: no .venv/franka-sim/bin/python (make builds it) and no "
                    "$BALLPLATE_FRANKA_SIM_PYTHON")
    return py


@pytest.fixture(scope="module")
def franka_server(tmp_path_factory) -> Iterator[FrankaSim]:
    """franka-sim checking but not enforcing the FCI's limits: on this loaded machine the sim runs at 0.4-0.8x
    real time and its own late states can make a smooth command look discontinuous (it logs that either way)."""
    sim = start_franka_sim(_python(), model_dir=str(tmp_path_factory.mktemp("fr3")), enforce=False)
    yield sim
    sim.stop()


@pytest.fixture(scope="module")
def strict_server(tmp_path_factory) -> Iterator[FrankaSim]:
    """franka-sim aborting motions on motion-limit violations (a jump), as the real FCI does. Not on lost
    cycles: on this loaded machine those come by themselves now and then, and would mask the reflex tested."""
    sim = start_franka_sim(_python(), model_dir=str(tmp_path_factory.mktemp("fr3-strict")), enforce_motion=True,
                           enforce_comm=False)
    yield sim
    sim.stop()


@pytest.fixture(scope="module")
def comm_server(tmp_path_factory) -> Iterator[FrankaSim]:
    """franka-sim aborting motions after 20 lost command cycles, as the real FCI does."""
    sim = start_franka_sim(_python(), model_dir=str(tmp_path_factory.mktemp("fr3-comm")), enforce_motion=False,
                           enforce_comm=True)
    yield sim
    sim.stop()


def _factory(server: FrankaSim) -> Iterator[Callable[..., RobotDriver]]:
    made: list[RobotDriver] = []

    def factory(**kw: Any) -> RobotDriver:
        d = FrankaDriver(FrankaDriverConfig(robot_address=server.address, **kw))
        made.append(d)
        return d

    yield factory
    for d in made:
        _cleanup(d)


@pytest.fixture
def make_strict(strict_server) -> Iterator[Callable[..., RobotDriver]]:
    yield from _factory(strict_server)


@pytest.fixture
def make_comm(comm_server) -> Iterator[Callable[..., RobotDriver]]:
    yield from _factory(comm_server)


def _cleanup(d: RobotDriver) -> None:
    if d.state == "error":
        d.on_error()
    if d.state in ("unconfigured", "inactive", "active"):
        d.shutdown()


@pytest.fixture
def make(franka_server) -> Iterator[Callable[..., RobotDriver]]:
    """The conformance suite's factory: an FR3 driver at the module's franka-sim (no camera)."""
    made: list[RobotDriver] = []

    def factory(**kw: Any) -> RobotDriver:
        kw["images"] = False
        d = FrankaDriver(FrankaDriverConfig(robot_address=franka_server.address, **kw))
        made.append(d)
        return d

    yield factory
    for d in made:
        _cleanup(d)


# the driver contract, as every driver passes it (the camera tests need a camera; error injection through
# step() needs a simulated driver: the FR3's own error paths are below)
test_legal_lifecycle_path_notifies_every_change = conformance.test_legal_lifecycle_path_notifies_every_change
test_illegal_transitions_are_refused = conformance.test_illegal_transitions_are_refused
test_interfaces_need_the_right_state = conformance.test_interfaces_need_the_right_state
test_position_beyond_the_limit_is_clamped_never_executed = \
    conformance.test_position_beyond_the_limit_is_clamped_never_executed
test_velocity_beyond_the_limit_is_clamped_and_jumps_are_rate_limited = \
    conformance.test_velocity_beyond_the_limit_is_clamped_and_jumps_are_rate_limited
test_malformed_commands_are_refused = conformance.test_malformed_commands_are_refused
test_the_arm_description_is_the_arm_the_driver_drives = conformance.test_the_arm_description_is_the_arm_the_driver_drives


def test_holds_when_commands_stop(make) -> None:
    """The conformance suite's hold test with a 0.25 s command timeout instead of 0.02 s: on the hardware's
    own clock, a loaded machine's stall between two writes of the test would itself count as commands
    stopping (the suite's simulated drivers cannot stall between steps)."""
    d = conformance.active(make, images=False, command_timeout=0.25)
    # The arm's clock runs on while this process is descheduled: a stall of the test longer than the timeout
    # is a real stop of commands, and the driver is right to hold. So the moving phase is retried until one
    # pass had no such stall (a driver that holds while commands flow fails every pass).
    for _attempt in range(10):
        holds_before = d.hold_count
        q0 = d.read().position
        v = np.zeros(d.dof)
        v[6] = 0.5 if q0[6] < 0.5 * (d.limits.lower[6] + d.limits.upper[6]) else -0.5   # away from a limit
        t0 = d.now()
        for _ in range(20):                    # 0.1 s moving joint 7 at 0.5 rad/s
            t = d.now() - t0
            d.write(q0 + v * t, v)
            conformance.advance(d, PERIOD)
        if not d.holding and d.hold_count == holds_before:
            break
    else:
        pytest.fail("the driver held in each of 10 passes of 20 commands 5 ms apart (command timeout 0.25 s)")
    last_target = d.target_at(d.now())[0]
    conformance.advance(d, 0.3)            # commands stopped: beyond command_timeout
    assert d.holding and d.hold_count == holds_before + 1
    conformance.advance(d, 1.0)            # the impedance controller settles on the hold target
    q1 = d.read()
    conformance.advance(d, 0.2)
    q2 = d.read()
    assert np.allclose(q1.position, q2.position, atol=5e-4)      # holds still (friction: a slow creep)
    assert np.max(np.abs(q2.velocity)) < 1e-2
    assert abs(q2.position[6] - last_target[6]) <= 0.5 * PERIOD + 2e-3   # where the last command was going


def _wait_for_fault(d: FrankaDriver, timeout: float = 10.0) -> DriverError:
    """Read every ~5 ms (as the robot process does) until the driver fails; the DriverError."""
    deadline = time.monotonic() + timeout
    q = None
    while time.monotonic() < deadline:
        try:
            js = d.read()
            q = js.position if q is None else q
            d.write(q)
        except DriverError as exc:
            return exc
        time.sleep(PERIOD)
    raise AssertionError(f"no fault within {timeout} s (state {d.state})")


def _moves_after_recovery(d: FrankaDriver) -> None:
    """on_error -> unconfigured; configured and activated again, the arm follows a command."""
    assert d.on_error() is True and d.state == "unconfigured"
    d.configure()
    d.activate()
    q0 = d.read().position
    target = q0.copy()
    target[6] += 0.1 if q0[6] < 0.5 * (d.limits.lower[6] + d.limits.upper[6]) else -0.1   # away from a limit
    conformance.advance(d, PERIOD)
    for _ in range(100):
        d.write(target)
        conformance.advance(d, PERIOD)
    assert d.read().position[6] == pytest.approx(target[6], abs=5e-3)


# ----------------------------------------------------------------------------------------- safety
def test_reflex_on_a_commanded_jump_is_an_error_naming_it_and_recovers(make_strict) -> None:
    d = make_strict(images=False)
    d.configure()
    d.activate()
    q = d.read().position
    jump = q.copy()
    jump[6] += 0.3                 # in one millisecond: 300 rad/s, what a buggy client would send
    d.inject("raw", list(jump))
    exc = _wait_for_fault(d)
    assert d.state == "error"
    # which motion-generator reflex depends on the cycle the jump lands in (mid-motion: a discontinuity;
    # the first cycle of a motion: start_pose_invalid): either names the motion generator that refused it
    assert "FR3 reflex" in str(exc) and re.search(r"joint(_position)?_motion_generator", d.state_detail), d.state_detail
    with pytest.raises(LifecycleError):
        d.activate()
    _moves_after_recovery(d)


def test_a_stalled_loop_is_a_communication_constraints_violation(make_comm) -> None:
    d = make_comm(images=False)
    d.configure()
    d.activate()
    assert d.loop_stats()["communication_constraints_violations"] == 0
    d.inject("stall", 0.3)         # 300 cycles without a command: the FCI allows 20
    exc = _wait_for_fault(d)
    assert "communication_constraints_violation" in str(exc) and d.state == "error"
    assert d.loop_stats()["communication_constraints_violations"] == 1
    _moves_after_recovery(d)


def test_a_measured_joint_beyond_its_limit_stops_the_arm(make) -> None:
    d = make(images=False)
    d.configure()
    d.activate()
    q = d.read().position
    lim = d.limits
    # the arm is where it is; a limit just below it stands for the arm having been pushed beyond its limit
    d._limits = type(lim)(lim.lower, np.r_[lim.upper[:6], q[6] - 0.05], lim.velocity, lim.effort)
    exc = _wait_for_fault(d)
    assert "FR3 limit violated" in str(exc) and "joint 7" in d.state_detail
    d._limits = lim
    _moves_after_recovery(d)


def test_a_lost_connection_is_an_error_naming_it(tmp_path) -> None:
    sim = start_franka_sim(_python(), model_dir=str(tmp_path))
    d = FrankaDriver(FrankaDriverConfig(robot_address=sim.address, images=False))
    try:
        d.configure()
        d.activate()
        d.read()
        sim.kill()                 # the cable pulled
        exc = _wait_for_fault(d, timeout=15.0)
        assert d.state == "error" and "FR3 connection lost" in str(exc)
        assert d.on_error() is True          # nothing to recover on the robot: configure may work again
        with pytest.raises(DriverError, match="cannot connect"):
            d.configure()                    # ... and with the server gone it fails, naming why
    finally:
        sim.stop()
        _cleanup(d)


def test_no_server_is_a_configure_error_naming_the_address() -> None:
    from hil_sim.franka_robot.launcher import free_loopback_address

    addr = free_loopback_address()
    d = FrankaDriver(FrankaDriverConfig(robot_address=addr, images=False, connect_timeout=20.0))
    with pytest.raises(DriverError, match=f"cannot connect to the FR3 at {addr}"):
        d.configure()
    assert d.state == "error"
    _cleanup(d)


def test_config_refuses_a_port_and_a_camera() -> None:
    with pytest.raises(ValueError, match="port 1337"):
        FrankaDriverConfig(robot_address="127.0.0.1:1337")
    with pytest.raises(ValueError, match="no camera"):
        FrankaDriverConfig(images=True)
    from hil_sim.driver import ConfigError
    from hil_sim.process.config import RobotProcessConfig

    with pytest.raises(ConfigError, match="no camera"):      # a robot process config says so, in one line
        RobotProcessConfig(driver="franka", driver_config={"images": True})
    assert RobotProcessConfig(driver="franka").driver_settings().images is False


# ----------------------------------------------------------------------------------------- robot process
def test_robot_process_runs_the_fr3_and_fails_naming_a_reflex(strict_server) -> None:
    """The robot process (realtime, no bus) over the FR3: a reflex mid-run ends it with exit status 1 and the
    cause in its lifecycle state, as `ballplate run` reports a robot process that failed."""
    from hil_sim.process.config import RobotProcessConfig
    from hil_sim.process.io import LoopIO
    from hil_sim.process.loop import RobotLoop

    class Capture(LoopIO):
        def __init__(self) -> None:
            self.states: list[tuple[str, str]] = []
            self.joint_states = 0

        def lifecycle(self, driver_msg, node_msg) -> None:
            self.states.append((node_msg.state, node_msg.detail))

        def joint_state(self, msg) -> None:
            self.joint_states += 1

    cfg = RobotProcessConfig(driver="franka", clock="realtime", duration=30.0, publish_images=False,
                             driver_config={"robot_address": strict_server.address})
    driver = cfg.make_driver()
    assert isinstance(driver, FrankaDriver)
    io = Capture()
    loop = RobotLoop(driver, cfg, io)

    def jump() -> None:
        while io.joint_states < 40 and driver.state != "error":
            time.sleep(0.01)
        q = driver.read().position
        q[6] += 0.3
        driver.inject("raw", list(q))

    t = threading.Thread(target=jump, daemon=True)
    t.start()
    status = loop.run()
    t.join(5)
    assert status == 1
    assert io.joint_states >= 40
    assert any(state == "error" and "FR3 reflex" in detail for state, detail in io.states), io.states
    # the recovery after it publishes the node's state again: still naming the reflex (the launcher reads it)
    assert all("FR3 reflex" in detail for state, detail in io.states if state == "error"), io.states


# ----------------------------------------------------------------------------------------- over the bus
def test_robot_process_over_the_bus_serves_the_fr3_and_fails_when_it_goes(zenoh_router, tmp_path) -> None:
    """`ballplate service robot` with "driver": "franka" (realtime): joint states of the FR3 on the bus, joint
    commands move it; the server killed, the process ends with status 1 and says why in lifecycle/robot."""
    import json
    import os
    import subprocess
    import sys

    from ballplate_common import keys
    from ballplate_common import messages as m
    from ballplate_runtime.bus import BusConfig, Node

    sim = start_franka_sim(_python(), model_dir=str(tmp_path / "fr3"), enforce=False)
    cfg = {"driver": "franka", "clock": "realtime", "publish_images": False,
           "driver_config": {"robot_address": sim.address, "command_timeout": 0.5}}
    (tmp_path / "robot.json").write_text(json.dumps(cfg))
    node = Node("observer", BusConfig.from_env()).open()
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.robot_process", "--config", str(tmp_path / "robot.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        states: list[m.JointState] = []
        lifecycle: list[m.LifecycleState] = []
        node.subscribe(keys.JOINT_STATE, lambda ev: states.append(ev.msg))
        node.subscribe(keys.NODE_LIFECYCLE, lambda ev: lifecycle.append(ev.msg), node="robot")
        cmd = node.publisher(keys.JOINT_COMMAND)
        deadline = time.monotonic() + 60
        while not states and time.monotonic() < deadline:
            time.sleep(0.05)
        assert states, "no joint state from the FR3's robot process"
        assert states[-1].name == [f"fr3_joint{i}" for i in range(1, 8)]
        q0 = list(states[-1].position)
        target = list(q0)
        target[6] += 0.1 if q0[6] < 0 else -0.1
        end = time.monotonic() + 60
        while time.monotonic() < end and abs(states[-1].position[6] - target[6]) > 5e-3:
            cmd.put(m.JointCommand(stamp=time.monotonic(), position=target, velocity=[0.0] * 7))
            time.sleep(0.005)
        assert abs(states[-1].position[6] - target[6]) <= 5e-3     # the FR3 followed the bus's command
        sim.kill()
        proc.wait(60)
        assert proc.returncode == 1
        assert any(s.state == "error" and "FR3 connection lost" in s.detail for s in lifecycle), lifecycle
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
        node.close()
        sim.stop()


# ----------------------------------------------------------------------------------------- mixed HIL
def test_mixed_hil_the_plate_follows_the_measured_flange_and_the_ball_rolls(franka_server) -> None:
    """world: true: plate, ball and stereo head simulated, the plate on the FR3's measured flange pose
    (O_T_EE). Level at Franka's usual pose (the bracket turns the plate face up), the ball stays; the arm
    tilts the plate (joint 6), the ball rolls downhill, and the rendered images show it where it is."""
    from ballplate_common.station import DEFAULT_STATION

    arm = FrankaDriver(FrankaDriverConfig(robot_address=franka_server.address))
    try:                              # first to Franka's usual pose (flange down), whatever the tests before did
        arm.configure()
        arm.activate()
        usual = np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])
        for _ in range(2000):
            arm.write(usual)
            conformance.advance(arm, PERIOD)
            if np.max(np.abs(arm.read().position - usual)) < 1e-3:
                break
        conformance.advance(arm, 0.5)
    finally:
        _cleanup(arm)
    d = FrankaDriver(FrankaDriverConfig(robot_address=franka_server.address, world=True, images=True,
                                        ball_start=(0.03, 0.0), ee_link="fr3_link7"))
    try:
        d.configure()
        d.activate()
        gt = d.ground_truth()
        assert abs(gt.plate_roll) < 2e-3 and abs(gt.plate_pitch) < 2e-3   # level at the usual pose
        # what the robot process serves the services: the FR3's chain, in the cell's frame, agrees with the
        # plate the world put on the measured flange
        from ballplate_common import messages as msgs
        from ballplate_common.arm import ArmSetup

        setup = ArmSetup.from_description(msgs.decode(msgs.ArmDescriptionMsg, msgs.encode(d.arm_description())))
        T = setup.arm.world_from_plate(d.read().position)
        assert np.allclose(T, gt.world_from_plate, atol=1e-3), (T, gt.world_from_plate)
        assert np.allclose(setup.plate_center, DEFAULT_STATION.plate_center, atol=2e-3)
        assert setup.arm.joint_names == list(d.joint_names)
        conformance.advance(d, 0.3)
        gt = d.ground_truth()
        assert np.allclose(gt.world_from_plate[:3, 3], DEFAULT_STATION.plate_center, atol=2e-3)
        assert np.allclose(gt.position[:2], (0.03, 0.0), atol=2e-3)        # a level plate: it stays
        frame = None
        while frame is None:
            conformance.advance(d, PERIOD)
            frame = d.capture()
        gt = d.ground_truth()
        calib = d.calibration()
        for img in (frame.left, frame.right):
            side = "left" if img is frame.left else "right"
            u, v = calib.project(side, gt.ball_world[None])[0]
            assert img[int(round(v)), int(round(u))] > np.percentile(img, 90)   # the ball is the bright disc
        q = d.read().position
        p0 = gt.position[:2].copy()
        target = q.copy()
        target[5] += 0.04 if q[5] < 0.5 * (d.limits.lower[5] + d.limits.upper[5]) else -0.04
        for _ in range(120):
            d.write(target)
            conformance.advance(d, PERIOD)
        gt = d.ground_truth()
        R = gt.world_from_plate[:3, :3]
        assert abs(np.arccos(R[2, 2]) - 0.04) < 5e-3          # the arm tilted it
        assert np.linalg.norm(gt.position[:2] - p0) > 5e-3     # and the ball rolled
        # on the tilted plate, held: the ball accelerates downhill (a second difference, whatever its velocity)
        p = [gt.position[:2].copy()]
        for _ in range(2):
            for _ in range(40):
                d.write(target)
                conformance.advance(d, PERIOD)
            p.append(d.ground_truth().position[:2].copy())
        acc = p[2] - 2 * p[1] + p[0]
        downhill = (R.T @ np.array([0.0, 0.0, -1.0]))[:2]      # gravity in the plate's plane
        assert acc @ downhill / (np.linalg.norm(acc) * np.linalg.norm(downhill)) > 0.9, (p, downhill)
    finally:
        _cleanup(d)


def test_fr3_kinematics_urdf_agrees_with_the_robots_own_forward_kinematics(franka_server) -> None:
    """hil_sim/franka_robot/fr3_kinematics.urdf (written from Franka's published DH parameters, for the
    project's ArmModel) against the pose the robot reports (O_T_EE; franka-sim reports link 7's frame), at
    the posture the arm is in and two more."""
    from pathlib import Path

    from ballplate_common.kinematics import ArmModel

    urdf = Path(__file__).resolve().parents[1] / "hil_sim" / "franka_robot" / "fr3_kinematics.urdf"
    link7 = ArmModel(urdf, "fr3_link7")
    assert link7.joint_names == [f"fr3_joint{i}" for i in range(1, 8)] or \
        tuple(link7.joint_names) == tuple(f"fr3_joint{i}" for i in range(1, 8))
    d = FrankaDriver(FrankaDriverConfig(robot_address=franka_server.address))
    try:
        d.configure()
        d.activate()
        q0 = d.read().position
        for dq in (np.zeros(7), np.array([0.2, -0.3, 0.25, 0.3, -0.2, 0.3, 0.1])):
            target = np.clip(q0 + dq, d.limits.lower + 0.05, d.limits.upper - 0.05)
            for _ in range(300):
                d.write(target)
                conformance.advance(d, PERIOD)
                if np.max(np.abs(d.read().position - target)) < 1e-3:
                    break
            conformance.advance(d, 0.1)
            q, T = d.read().position, d.ee_pose()
            assert np.allclose(link7.world_from_plate(q), T, atol=1e-4), (q, T)
    finally:
        _cleanup(d)


# ----------------------------------------------------------------------------------------- ballplate run
@pytest.mark.e2e
def test_ballplate_run_drives_the_fr3_cell_and_judges_it_from_the_cells_truth(tmp_path) -> None:
    """`ballplate run --driver franka --robot-address franka-sim`: the launcher starts a franka-sim of its own,
    the robot process serves the FR3's description, the servo builds its IK from it and commands the arm, the
    cell's ground truth (the ball on the plate on the measured flange) is written and the verdict comes from
    it. What it shows is the wiring, not the control: on this 2-core machine franka-sim does not keep real
    time beside the stack (docs/DRIVERS.md), so a 2 s cap ends the run before the paper's Test 1 could."""
    import csv
    import json
    import subprocess
    import sys

    _python()   # skips, saying why, without franka-sim
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "ballplate", "run", "--driver", "franka", "--robot-address",
                        "franka-sim", "--duration", "2", "--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 1, r.stdout + r.stderr          # a cap before done (or the cell failing): not success
    logs = {p.stem: p.read_text() for p in (out / "logs").glob("*.log")}
    assert "arm: franka: FR3, plate on fr3_link7" in logs["robot"], logs["robot"][-3000:]
    for service in ("servo", "high-level"):
        assert "arm from the robot: franka: FR3, plate on fr3_link7, 7 joints" in logs[service], logs[service][-3000:]
    assert "kinematics: pinocchio" in logs["servo"]
    n_commands = int(re.search(r"stopped at t=[\d.]+ s: \d+ periods, \d+ frames, (\d+) commands", logs["robot"])[1])
    assert n_commands > 0                                   # the servo's commands reached the arm
    rows = list(csv.DictReader(open(out / "ground_truth.csv")))
    assert len(rows) >= 100                                 # the cell's truth, a row per period
    report = json.loads((out / "report.json").read_text())
    goal, end = report["config"]["goal"], report["end_time"]
    # the verdict's row: the cell's truth at the run's end (the robot writes on until it is stopped)
    last = [r for r in rows if end is None or float(r["t"]) <= end + 1e-9][-1]
    truth = math.hypot(float(last["x"]) - goal[0], float(last["y"]) - goal[1])
    assert report["metrics"]["sim_time"][1] == pytest.approx(float(last["t"]), abs=1e-9)
    assert report["metrics"]["final_position_error"] == pytest.approx(truth, abs=1e-9)
    assert report["status"] != "completed"
    assert not (out / "franka-sim").exists() or "Stopping server" in (out / "franka-sim" / "franka-sim.log").read_text()
