"""Where things are: the arm's URDF, its end-effector link, the plate mounted on it, the nominal plate pose,
the home posture, and the stereo head looking at the plate. One place, shared by the simulated drivers, the
servo's IK and the renderer, so that sim and hardware agree on the geometry.

The arm is pybullet_data's KUKA LBR iiwa (7 dof, base at the world origin). The paper's plate is mounted
flat on the flange of ``lbr_iiwa_link_7`` (flange face 0.045 m along the link's z, plate 0.005 m thick), so
the plate frame (origin at the centre of the plate's top surface, z along the normal) is the link frame
shifted 0.05 m along z; the link's x/y are aligned with world x/y at the home posture.

The nominal plate centre (0.6, 0, 0.7) m and the home posture were chosen by a search over IK solutions
with the plate level there: every joint stays >= 0.6 rad inside its limits for tilts up to +-10 deg about
world x and y, and the arm's links stay >= 5 cm below the plate's underside (the forearm never pierces the
plate, so the ball rolling on it can touch nothing but the plate).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .camera import StereoRigConfig
from .params import DEFAULT_PARAMS, BallPlateParams

if TYPE_CHECKING:
    from .kinematics import ArmModel, Engine


def default_urdf() -> str:
    """pybullet_data's KUKA iiwa URDF (``import pybullet_data`` reads a path; it does not import pybullet).
    Without pybullet (the servo-only install, no ``sim`` extra): the same file, shipped in
    ``ballplate_common/data/`` for the kinematics (its meshes are not needed there; tests check it is identical)."""
    try:
        import pybullet_data
    except ModuleNotFoundError:
        return os.path.join(os.path.dirname(__file__), "data", "kuka_iiwa.urdf")
    return os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf")


FLANGE_OFFSET = 0.045   # m, flange face along lbr_iiwa_link_7's z (from the link's mesh)

# KUKA LBR iiwa 7 R800 axis data, per axis A1..A7: KUKA Roboter GmbH, "LBR iiwa 7 R800, LBR iiwa 14 R820
# Specification" (Spez LBR iiwa V7), chapter "Technical data", "Axis data" (range of motion, speed with rated
# payload, maximum torque). The URDF's 10 rad/s and 300 N m on every joint are placeholders; its position
# ranges are the datasheet's. See docs/DRIVERS.md ("Joint limits").
IIWA7_R800_RANGE_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)       # +- deg
IIWA7_R800_SPEED_DEG_S = (98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0)     # deg/s
IIWA7_R800_TORQUE_NM = (176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0)       # N m

HOME_Q: tuple[float, ...] = (-0.672216, 1.384142, -1.264284, 1.369192, 1.70076, -1.236982, -0.747816)
"""Joint posture (rad) that holds the plate level with its centre at :attr:`StationConfig.plate_center`."""


@dataclass(frozen=True)
class StationConfig:
    urdf: str = field(default_factory=default_urdf)
    ee_link: str = "lbr_iiwa_link_7"
    ee_link_index: int = 6                     # pybullet link index of ee_link (= its joint's index)
    tool_xyz: tuple[float, float, float] = (0.0, 0.0, FLANGE_OFFSET + DEFAULT_PARAMS.plate_thickness)
    tool_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)   # URDF rpy of the plate frame in ee_link
    plate_center: tuple[float, float, float] = (0.6, 0.0, 0.7)   # m, world, plate top-surface centre
    home_q: tuple[float, ...] = HOME_Q
    params: BallPlateParams = DEFAULT_PARAMS
    datasheet_limits: bool = True      # the arm's limits from the iiwa 7 R800 datasheet (False: the URDF's)

    @property
    def tool(self) -> np.ndarray:
        """4x4 ee_link_from_plate."""
        from .kinematics import rpy_matrix

        T = np.eye(4)
        T[:3, :3] = rpy_matrix(*self.tool_rpy)
        T[:3, 3] = self.tool_xyz
        return T

    def arm_model(self, engine: "Engine" = "numpy") -> "ArmModel":
        """The arm's kinematics (URDF chain to ``ee_link``) with the plate as its tool."""
        from .kinematics import ArmModel

        arm = ArmModel(self.urdf, self.ee_link, self.tool, engine=engine)
        if self.datasheet_limits and arm.dof == len(IIWA7_R800_SPEED_DEG_S):
            arm.limits = iiwa7_r800_limits()
        return arm

    def stereo_rig(self, **overrides: Any) -> StereoRigConfig:
        """The stereo head where a humanoid's head would be: 0.75 m from the nominal plate centre, behind
        (-x) and above it (55 deg down), 0.10 m baseline, looking at the plate centre."""
        kw: dict[str, Any] = dict(look_at=self.plate_center, distance=0.75, elevation_deg=55.0,
                                  azimuth_deg=180.0, baseline=0.10)
        kw.update(overrides)
        return StereoRigConfig(**kw)


def iiwa7_r800_limits():
    """The LBR iiwa 7 R800's joint limits (rad, rad/s, N m) from its datasheet (see IIWA7_R800_*)."""
    from .kinematics import JointLimits

    rng = np.radians(IIWA7_R800_RANGE_DEG)
    return JointLimits(-rng, rng.copy(), np.radians(IIWA7_R800_SPEED_DEG_S), np.array(IIWA7_R800_TORQUE_NM))


DEFAULT_STATION = StationConfig()
