"""The arm the services drive comes from the robot (issue 18, item 2): the robot process serves its driver's
arm description (``robot/arm/description``), and the servo and the high level build their kinematics, plate
centre and home posture from it, so the same servo drives the iiwa in pybullet and an FR3."""
from __future__ import annotations

import math
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from ballplate_common import keys
from ballplate_common import messages as m
from ballplate_common.arm import ArmSetup, kinematic_urdf, station_description
from ballplate_common.kinematics import KinematicsError, rpy_matrix
from ballplate_common.plate import roll_pitch
from ballplate_common.station import StationConfig
from ballplate_runtime.arm_source import ArmSourceError, arm_setup
from ballplate_runtime.memory_bus import MemoryBus, MemoryNode
from hil_sim.franka_robot.config import FR3_JOINT_NAMES, fr3_description, fr3_limits
from services.servo.config import ServoConfig
from services.servo.service import ServoCore, ServoService

DT = 0.005
FR3_HOME = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, 0.0)   # Franka's usual pose, q7 at 0


def fr3_tool() -> np.ndarray:
    tool = np.eye(4)
    tool[:3, :3] = rpy_matrix(math.pi, 0.0, 0.0)   # the bracket turning the plate face up (FrankaDriverConfig)
    return tool


def test_the_station_description_is_the_station_arm_in_a_few_kilobytes():
    st = StationConfig()
    d = m.decode(m.ArmDescriptionMsg, m.encode(station_description(st, "test")))
    setup, arm = ArmSetup.from_description(d), st.arm_model()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.asarray(st.home_q) + rng.uniform(-0.5, 0.5, arm.dof)
        assert np.array_equal(setup.arm.world_from_plate(q), arm.world_from_plate(q))
        assert np.array_equal(setup.arm.jacobian(q), arm.jacobian(q))
    assert np.array_equal(setup.arm.limits.velocity, arm.limits.velocity)     # the datasheet's, not the URDF's
    assert np.array_equal(setup.plate_center, st.plate_center) and np.array_equal(setup.home, st.home_q)
    assert len(m.encode(d)) <= keys.ARM_DESCRIPTION.max_payload
    assert "<visual" not in d.urdf and "<inertial" not in d.urdf and "<limit" in d.urdf


@pytest.mark.parametrize("field,value,reason", [
    ("urdf", "not xml", "not URDF text"),
    ("urdf", "<robot>" + " " * 20000 + "</robot>", "longer than"),
    ("ee_from_plate", [0.0] * 15, "ee_from_plate has 15 values"),
    ("world_from_base", [math.nan] + [0.0] * 15, "non-finite"),
    ("home_position", [0.0] * 6, "home_position has 6 values"),
    ("position_lower", [5.0] * 7, "lower position limit is above"),
    ("velocity_limit", [0.0] * 7, "velocity limits must be positive"),
    ("joint_names", [], "joint count"),
])
def test_a_malformed_description_is_rejected_with_its_reason(field, value, reason):
    good = msgspec.to_builtins(station_description(StationConfig(), "test"))
    good[field] = value
    with pytest.raises(m.MessageError, match=reason):
        m.decode(m.ArmDescriptionMsg, msgspec.msgpack.encode(good))


def test_a_description_whose_chain_is_not_its_joints_is_refused():
    d = station_description(StationConfig(), "test")
    wrong = msgspec.structs.replace(d, joint_names=[f"j{i}" for i in range(7)])
    with pytest.raises(KinematicsError, match="the description lists"):
        ArmSetup.from_description(wrong)
    with pytest.raises(KinematicsError, match="not valid URDF XML"):
        ArmSetup.from_description(msgspec.structs.replace(d, urdf="<robot><link></robot>"))


def test_kinematic_urdf_keeps_the_chain_and_drops_the_rest():
    text = "<robot name='r'><link name='a'><visual/><inertial/></link><link name='b'/><joint name='j' " \
           "type='revolute'><parent link='a'/><child link='b'/><axis xyz='0 0 1'/><limit lower='-1' upper='1' " \
           "velocity='2' effort='3'/></joint><transmission name='t'/></robot>"
    out = kinematic_urdf(text)
    assert "visual" not in out and "inertial" not in out and "transmission" not in out
    assert "<limit" in out and "<axis" in out and 'name="b"' in out


# ----------------------------------------------------------------------------------- the servo, on an FR3
def fr3_core() -> tuple[ServoCore, ArmSetup]:
    setup = ArmSetup.from_description(fr3_description(FR3_HOME, fr3_tool()))
    core = ServoCore(ServoConfig(), setup=setup)
    core.on_joint_state(m.JointState(stamp=0.0, name=list(FR3_JOINT_NAMES), position=list(FR3_HOME),
                                     velocity=[0.0] * 7, effort=[0.0] * 7))
    return core, setup


@pytest.mark.parametrize("roll,pitch", [(0.05, -0.08), (-0.17, 0.17), (0.17, 0.17), (0.0, -0.17)])
def test_the_same_servo_tilts_an_fr3_from_its_description(roll, pitch):
    """The servo that drives the iiwa, given the FR3's description: the plate at the commanded tilt, its centre
    held where the home posture put it, yaw held at zero, every joint inside the FR3's datasheet limits."""
    core, setup = fr3_core()
    arm = setup.arm
    assert arm.joint_names == list(FR3_JOINT_NAMES) and arm.ee_link == "fr3_link8"
    lim = fr3_limits()
    cmds = []
    for k in range(1, 241):
        t = k * DT
        if k % 4 == 1:
            core.offer_setpoint(m.PlateSetpoint(stamp=t - 1e-4, roll=roll, pitch=pitch), t - 1e-4)
        cmd = core.step(t)
        assert cmd is not None
        cmds.append(cmd)
        core.on_joint_state(m.JointState(stamp=t, name=list(FR3_JOINT_NAMES), position=cmd.position,
                                         velocity=[0.0] * 7, effort=[0.0] * 7))
    T = arm.world_from_plate(np.asarray(cmds[-1].position))
    assert core.mode == "tracking" and core.ik_failures == 0
    assert np.max(np.abs(np.array(roll_pitch(T[:3, :3])) - [roll, pitch])) < 2e-4
    assert abs(T[1, 0]) < 2e-4
    centres = np.array([arm.world_from_plate(np.asarray(c.position))[:3, 3] for c in cmds])
    assert np.max(np.linalg.norm(centres - setup.plate_center, axis=1)) < 1e-4
    q = np.array([c.position for c in cmds])
    assert np.all(q >= lim.lower) and np.all(q <= lim.upper)
    assert np.max(np.abs(np.diff(q, axis=0))) / DT <= ServoConfig().max_joint_velocity + 1e-9


# ----------------------------------------------------------------------------------- over a bus
def test_the_servo_service_builds_its_arm_from_what_the_robot_serves():
    bus = MemoryBus()
    robot = MemoryNode("robot", bus).open()
    description = fr3_description(FR3_HOME, fr3_tool())
    robot.serve(keys.ARM_DESCRIPTION, lambda: description)
    service = ServoService(ServoConfig(), MemoryNode("servo", bus).open())   # the station config says iiwa
    assert service.core.arm.joint_names == list(FR3_JOINT_NAMES)
    assert np.array_equal(service.core.center, description.plate_center)
    assert np.array_equal(service.core.home, FR3_HOME)


def test_no_description_or_a_malformed_one_ends_the_wait_with_the_reason():
    import logging

    log = logging.getLogger("test")
    bus = MemoryBus()
    node = MemoryNode("servo", bus).open()
    with pytest.raises(ArmSourceError, match="no arm description from the robot within 0.5 s"):
        arm_setup(node, "robot", StationConfig(), timeout=0.5, logger=log)
    robot = MemoryNode("robot", bus).open()
    robot.memory_bus.serve(keys.ARM_DESCRIPTION.key(robot.ns), lambda: b"\x81\xa6schema\xa5bogus")
    with pytest.raises(ArmSourceError):
        arm_setup(node, "robot", StationConfig(), timeout=0.5, logger=log)
    assert node.rejections.as_dict().get(keys.ARM_DESCRIPTION.name, 0) >= 1     # counted, not crashed on
    # "station": no robot needed
    assert arm_setup(node, "station", StationConfig(), timeout=0.5, logger=log).arm.dof == 7


def test_a_servo_process_without_a_robot_exits_1_naming_why(zenoh_router, tmp_path):
    import json

    path = tmp_path / "servo.json"
    path.write_text(json.dumps({"clock": "lockstep", "arm_timeout": 1.0}))
    res = subprocess.run([sys.executable, "-m", "ballplate.cli", "service", "servo", "--config", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr[-2000:]
    assert "no arm description from the robot within 1 s" in res.stdout + res.stderr


# ----------------------------------------------------------------------------------- the kinematics engines
# (Pinocchio is imported per test: the rest of this file needs none)
def _descriptions():
    st = StationConfig()
    base = np.eye(4)
    base[:3, :3] = rpy_matrix(0.1, -0.2, 0.7)
    base[:3, 3] = (0.3, -0.1, 0.2)
    return {"iiwa": station_description(st, "iiwa"),
            "fr3 in a cell": fr3_description(FR3_HOME, fr3_tool(), "fr3_link7", base)}


@pytest.mark.parametrize("name", ["iiwa", "fr3 in a cell"])
def test_pinocchio_and_the_numpy_chain_agree_on_pose_jacobian_and_ik(name):
    pytest.importorskip("pinocchio", reason="the kinematics extra (pin) is not installed")
    d = _descriptions()[name]
    a, b = (ArmSetup.from_description(d, e) for e in ("numpy", "pinocchio"))
    assert a.arm.engine == "numpy" and b.arm.engine == "pinocchio" and b.arm.engine_note.startswith("pinocchio ")
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = a.home + rng.uniform(-0.4, 0.4, 7)
        Ta, Ja = a.arm.pose_and_jacobian(q)
        Tb, Jb = b.arm.pose_and_jacobian(q)
        assert np.max(np.abs(Ta - Tb)) < 1e-12 and np.max(np.abs(Ja - Jb)) < 1e-12
        assert np.max(np.abs(b.arm.world_from_plate(q) - Tb)) < 1e-12
    from ballplate_common.plate import plate_rotation

    qa, qb = a.home.copy(), b.home.copy()
    for k in range(50):   # the servo's warm-started solves along a tilt sequence: the same joints
        R = plate_rotation(0.15 * math.sin(0.1 * k), 0.12 * math.cos(0.07 * k))
        ra = a.arm.solve_pose(R, a.plate_center, qa, q_comfort=a.home, nullspace_gain=0.2, max_iterations=20)
        rb = b.arm.solve_pose(R, b.plate_center, qb, q_comfort=b.home, nullspace_gain=0.2, max_iterations=20)
        assert ra.converged and rb.converged and ra.iterations == rb.iterations
        qa, qb = ra.q, rb.q
        assert np.max(np.abs(qa - qb)) < 1e-9


def test_pinocchio_locks_the_joints_off_the_chain():
    pytest.importorskip("pinocchio", reason="the kinematics extra (pin) is not installed")
    d = station_description(StationConfig(), "iiwa")
    finger = ('<link name="finger"/><joint name="finger_joint" type="revolute"><parent link="lbr_iiwa_link_3"/>'
              '<child link="finger"/><origin xyz="0 0.1 0"/><axis xyz="1 0 0"/>'
              '<limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>')
    branched = msgspec.structs.replace(d, urdf=d.urdf.replace("</robot>", finger))
    a, b = (ArmSetup.from_description(branched, e) for e in ("numpy", "pinocchio"))
    q = a.home + 0.1
    assert b.arm.engine == "pinocchio" and np.max(np.abs(a.arm.jacobian(q) - b.arm.jacobian(q))) < 1e-12


def test_auto_falls_back_to_numpy_and_says_why(monkeypatch):
    d = station_description(StationConfig(), "iiwa")
    monkeypatch.setitem(sys.modules, "pinocchio", None)        # as if the kinematics extra were not installed
    auto = ArmSetup.from_description(d, "auto")
    assert auto.arm.engine == "numpy" and "pinocchio not usable" in auto.arm.engine_note
    with pytest.raises(KinematicsError, match="engine 'pinocchio'"):
        ArmSetup.from_description(d, "pinocchio")
    with pytest.raises(KinematicsError, match="engine must be"):
        ArmSetup.from_description(d, "fast")   # type: ignore[arg-type]


def test_a_continuous_joint_keeps_the_numpy_chain_under_auto():
    """Pinocchio models a continuous joint with two coordinates (cos, sin); the servo's q is one angle: auto
    keeps the numpy chain rather than mapping them."""
    pytest.importorskip("pinocchio", reason="the kinematics extra (pin) is not installed")
    d = station_description(StationConfig(), "iiwa")
    i = d.urdf.index('name="lbr_iiwa_joint_7" type="revolute"')
    urdf = d.urdf[:i] + d.urdf[i:].replace('type="revolute"', 'type="continuous"', 1)
    setup = ArmSetup.from_description(msgspec.structs.replace(d, urdf=urdf), "auto")
    assert setup.arm.engine == "numpy" and "one coordinate each" in setup.arm.engine_note
