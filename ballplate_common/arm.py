"""The arm a service drives, as one object: its kinematics with the plate as the tool, where the plate's centre
is held, and the posture to start from. Built either from the robot's own description
(:class:`~ballplate_common.messages.ArmDescriptionMsg`, which the robot process serves: the services then
assume no particular arm) or from a :class:`~ballplate_common.station.StationConfig` (the iiwa station;
unit tests and the robot process itself).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import messages as msgs
from .kinematics import ArmModel, Engine, JointLimits, KinematicsError
from .station import StationConfig


@dataclass(frozen=True)
class ArmSetup:
    arm: ArmModel
    plate_center: np.ndarray   # m, world: where the servo holds the plate's centre
    home: np.ndarray           # rad: the posture it starts from and pulls its nullspace towards
    robot: str                 # what is behind it, for logs

    @classmethod
    def from_station(cls, station: StationConfig, robot: str = "", engine: Engine = "numpy",
                     arm: ArmModel | None = None) -> "ArmSetup":
        """The station's arm, plate centre and home (``arm`` given: that model instead of the station's)."""
        arm = arm if arm is not None else station.arm_model(engine)
        home = np.asarray(station.home_q, float)
        if len(home) != arm.dof:
            raise KinematicsError(f"station home posture has {len(home)} joints, the arm {arm.dof}")
        return cls(arm, np.asarray(station.plate_center, float), home,
                   robot or f"station {Path(station.urdf).name}:{station.ee_link}")

    @classmethod
    def from_description(cls, d: msgs.ArmDescriptionMsg, engine: Engine = "numpy") -> "ArmSetup":
        """The robot's description (a validated message) as kinematics; a chain that does not match the
        joints it lists raises :class:`KinematicsError`."""
        arm = ArmModel(f"<{d.robot}>", d.ee_link, np.reshape(d.ee_from_plate, (4, 4)),
                       np.reshape(d.world_from_base, (4, 4)), urdf_text=d.urdf, engine=engine)
        if arm.joint_names != list(d.joint_names):
            raise KinematicsError(f"{d.robot}: the URDF chain to {d.ee_link!r} has joints {arm.joint_names}, "
                                  f"the description lists {list(d.joint_names)}")
        arm.limits = JointLimits(np.array(d.position_lower, float), np.array(d.position_upper, float),
                                 np.array(d.velocity_limit, float), np.array(d.effort_limit, float))
        return cls(arm, np.array(d.plate_center, float), np.array(d.home_position, float), d.robot)

    def describe(self, urdf_text: str, stamp: float = 0.0) -> msgs.ArmDescriptionMsg:
        """This setup as the message a robot process serves (``urdf_text``: the URDF the arm was read from)."""
        a, lim = self.arm, self.arm.limits
        return msgs.ArmDescriptionMsg(
            stamp=stamp, robot=self.robot, urdf=urdf_text, ee_link=a.ee_link,
            ee_from_plate=[float(v) for v in a.tool.ravel()], world_from_base=[float(v) for v in a.base.ravel()],
            plate_center=[float(v) for v in self.plate_center], home_position=[float(v) for v in self.home],
            joint_names=list(a.joint_names), position_lower=lim.lower.tolist(), position_upper=lim.upper.tolist(),
            velocity_limit=lim.velocity.tolist(), effort_limit=lim.effort.tolist())


# what a URDF holds beyond kinematics: left out of a description (a robot's meshes and inertias are the robot's)
NON_KINEMATIC = ("visual", "collision", "inertial", "material", "gazebo", "transmission", "contact")


def kinematic_urdf(urdf_text: str) -> str:
    """The URDF with only its links' names and its joints (origins, axes, limits): what the services' kinematics
    read, a few kB for a 7-dof arm instead of the tens of kB of a full description."""
    root = ET.fromstring(urdf_text)
    for parent in list(root.iter()):
        for child in list(parent):
            if child.tag in NON_KINEMATIC:
                parent.remove(child)
    ET.indent(root, space=" ")
    return ET.tostring(root, encoding="unicode")


def station_description(station: StationConfig, robot: str, stamp: float = 0.0) -> msgs.ArmDescriptionMsg:
    """The description of a station's arm (what the simulated drivers serve)."""
    return ArmSetup.from_station(station, robot).describe(kinematic_urdf(Path(station.urdf).read_text()), stamp)
