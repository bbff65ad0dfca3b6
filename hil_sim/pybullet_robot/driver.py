"""pybullet driver: the KUKA iiwa holding the paper's plate, and the ball rolling on it (pybullet DIRECT).

* The plate is an extra link of the arm, joined to ``lbr_iiwa_link_7`` by a fixed joint in a URDF augmented
  at load time (a rigid part of the multibody, not a constraint that could stretch); its link frame is the
  plate frame (origin at the centre of the top surface), so ``getLinkState`` gives ``world_from_plate``.
* Joints are driven by pybullet's joint motors (``POSITION_CONTROL`` with the target, the velocity
  feed-forward, ``forces`` = the URDF effort limits): the plate is moved by the arm, never teleported.
* Fixed 1 kHz step, deterministic (``deterministicOverlappingPairs``; same calls, same results).
* Ball: ``linearDamping = angularDamping = 0``, combined lateral friction 0.8: with no rolling friction it
  accelerates at (5/7) g sin(tilt) and rolls without slip (tests check both).
* Contact (docs/REALISM.md): pybullet resists rolling and spinning with a torque of at most ``c N`` (``c`` a
  length, N the normal force), where for each contact ``c = c_ball mu_plate + c_plate mu_ball`` (Bullet's
  ``calculateCombinedRollingFriction``/``...SpinningFriction``, ``mu`` the lateral frictions). Both bodies get
  ``c_key / (mu_ball + mu_plate)``, so the pair's effective coefficient is exactly the realism key's
  (``ball.rolling_friction``, ``ball.spinning_friction``).
"""
from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from ballplate_common.station import StationConfig
from hil_sim.driver import FloatArray, JointStateSample
from hil_sim.simulated import SimulatedDriver

from .config import PybulletDriverConfig

PLATE_LINK = "ballplate_plate"


def augmented_urdf(station: StationConfig) -> str:
    """The station's URDF with the plate as an extra link fixed to the end effector (XML text). Mesh
    paths are made absolute so the file can live anywhere."""
    src = Path(station.urdf)
    tree = ET.parse(src)
    robot = tree.getroot()
    for mesh in robot.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn and not os.path.isabs(fn) and "://" not in fn:
            mesh.set("filename", str((src.parent / fn).resolve()))
    p = station.params
    jx, jy, jz = p.plate_inertia
    half_t = p.plate_thickness / 2.0
    link = ET.SubElement(robot, "link", name=PLATE_LINK)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=f"0 0 {-half_t}", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=repr(p.m_p))
    ET.SubElement(inertial, "inertia", ixx=repr(jx), ixy="0", ixz="0", iyy=repr(jy), iyz="0", izz=repr(jz))
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=f"0 0 {-half_t}", rpy="0 0 0")
        geom = ET.SubElement(el, "geometry")
        ET.SubElement(geom, "box", size=f"{p.plate_size} {p.plate_size} {p.plate_thickness}")
    joint = ET.SubElement(robot, "joint", name="ballplate_plate_mount", type="fixed")
    ET.SubElement(joint, "parent", link=station.ee_link)
    ET.SubElement(joint, "child", link=PLATE_LINK)
    ET.SubElement(joint, "origin", xyz=" ".join(repr(v) for v in station.tool_xyz),
                  rpy=" ".join(repr(v) for v in station.tool_rpy))
    return ET.tostring(robot, encoding="unicode")


class PybulletRobotDriver(SimulatedDriver):
    """The simulated robot of record: rigid-body physics of arm, plate and ball."""

    config_class = PybulletDriverConfig

    def __init__(self, config: PybulletDriverConfig | None = None, station: StationConfig | None = None):
        config = config or PybulletDriverConfig()
        super().__init__(config, station, physics_dt=1.0 / config.physics_hz)
        self.pcfg = config
        self._pb: Any = None
        self._cid: int | None = None
        self._body = self._ball = -1
        self._joints: list[int] = []
        self._effort = self.arm.limits.effort.tolist()
        self._vmax = self.arm.limits.velocity.tolist()
        self._plate_link = -1

    # -------------------------------------------------------------- load / unload
    def _load(self) -> None:
        import pybullet as pb

        self._pb = pb
        self._unload()
        cid = self._cid = pb.connect(pb.DIRECT)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSubSteps=0,
                                     numSolverIterations=self.pcfg.solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=cid)
        pb.setGravity(0.0, 0.0, -self.params.g, physicsClientId=cid)
        with tempfile.TemporaryDirectory(prefix="ballplate-urdf-") as tmp:
            path = os.path.join(tmp, "arm_with_plate.urdf")
            with open(path, "w") as f:
                f.write(augmented_urdf(self.station))
            self._body = pb.loadURDF(path, useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE,
                                     physicsClientId=cid)
        names = {pb.getJointInfo(self._body, i, physicsClientId=cid)[1].decode(): i
                 for i in range(pb.getNumJoints(self._body, physicsClientId=cid))}
        self._joints = [names[n] for n in self.arm.joint_names]
        self._plate_link = names["ballplate_plate_mount"]
        if self._joints[-1] != self.station.ee_link_index:
            raise RuntimeError(f"{self.station.ee_link} is link {self._joints[-1]}, station says "
                               f"{self.station.ee_link_index}")
        for j, q in zip(self._joints, self.initial_q):
            pb.resetJointState(self._body, j, float(q), 0.0, physicsClientId=cid)
        self._motors(self.initial_q, np.zeros(self.dof))
        rolling, spinning = self._contact_friction()
        pb.changeDynamics(self._body, self._plate_link, lateralFriction=self.pcfg.plate_lateral_friction,
                          rollingFriction=rolling, spinningFriction=spinning, restitution=self.pcfg.restitution,
                          physicsClientId=cid)
        # the ball, at rest on the plate at ball_start, body frame aligned with the plate frame
        p = self.params
        T = self.arm.world_from_plate(self.initial_q)
        x, y = self.config.ball_start
        centre = T[:3, :3] @ np.array([x, y, p.rho]) + T[:3, 3]
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=p.rho, physicsClientId=cid)
        self._ball = pb.createMultiBody(baseMass=p.m, baseCollisionShapeIndex=col, basePosition=centre.tolist(),
                                        baseOrientation=_quat_xyzw(T[:3, :3]), physicsClientId=cid)
        pb.changeDynamics(self._ball, -1, linearDamping=0.0, angularDamping=0.0,
                          lateralFriction=self.pcfg.ball_lateral_friction, rollingFriction=rolling,
                          spinningFriction=spinning, restitution=self.pcfg.restitution, physicsClientId=cid)
        if self.pcfg.floor:
            import pybullet_data

            floor = pb.loadURDF(os.path.join(pybullet_data.getDataPath(), "plane.urdf"), physicsClientId=cid)
            pb.changeDynamics(floor, -1, lateralFriction=0.8, restitution=0.0, physicsClientId=cid)

    def _contact_friction(self) -> tuple[float, float]:
        """(rolling, spinning) friction to give each of ball and plate so that Bullet's combination for the
        pair, ``c_ball mu_plate + c_plate mu_ball``, equals the realism keys (lengths, m)."""
        mu = self.pcfg.ball_lateral_friction + self.pcfg.plate_lateral_friction
        return (self.config.imperfection("ball.rolling_friction") / mu,
                self.config.imperfection("ball.spinning_friction") / mu)

    def _unload(self) -> None:
        if self._cid is not None and self._pb is not None:
            try:
                self._pb.disconnect(self._cid)
            except Exception:  # already gone
                pass
        self._cid = None

    # -------------------------------------------------------------- physics
    def _motors(self, q: FloatArray, v: FloatArray) -> None:
        """Joint motors: position target + velocity feed-forward, torque capped at the effort limit and the
        motor's velocity at the velocity limit (``maxVelocity`` exists only per joint, hence the loop)."""
        pb = self._pb
        for j, qj, vj, fj, vm in zip(self._joints, q.tolist(), v.tolist(), self._effort, self._vmax):
            pb.setJointMotorControl2(self._body, j, pb.POSITION_CONTROL, targetPosition=qj, targetVelocity=vj,
                                     force=fj, maxVelocity=vm, positionGain=self.pcfg.position_gain,
                                     velocityGain=self.pcfg.velocity_gain, physicsClientId=self._cid)

    def _substep(self, q_target: FloatArray, v_target: FloatArray) -> None:
        self._motors(q_target, v_target)
        self._pb.stepSimulation(physicsClientId=self._cid)

    def _scene(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        pb, cid = self._pb, self._cid
        ls = pb.getLinkState(self._body, self._plate_link, computeForwardKinematics=True, physicsClientId=cid)
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        T[:3, 3] = ls[4]
        pos, orn = pb.getBasePositionAndOrientation(self._ball, physicsClientId=cid)
        R_wb = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return T, np.array(pos), R_wb

    def _joint_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        st = self._pb.getJointStates(self._body, self._joints, physicsClientId=self._cid)
        return (np.array([s[0] for s in st]), np.array([s[1] for s in st]), np.array([s[3] for s in st]))

    def _read(self) -> JointStateSample:
        q, v, e = self._joint_arrays()
        return JointStateSample(self._now(), self.joint_names, q, v, e)

    def _measured_position(self) -> FloatArray:
        return self._joint_arrays()[0]

    def ball_velocity(self) -> tuple[FloatArray, FloatArray]:
        """Ball linear and angular velocity in the world (for rolling checks)."""
        lin, ang = self._pb.getBaseVelocity(self._ball, physicsClientId=self._cid)
        return np.array(lin), np.array(ang)


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(R).as_quat()]


__all__ = ["PybulletRobotDriver", "PybulletDriverConfig", "augmented_urdf", "PLATE_LINK"]
