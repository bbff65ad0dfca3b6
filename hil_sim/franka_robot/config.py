"""Settings of the Franka FR3 driver (JSON-loadable: ``FrankaDriverConfig.from_dict``) and the FR3's limits."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil_sim.driver import DriverConfig, config_from_dict

# Franka Robotics, "Franka Research 3: Robot and interface specifications" (FCI documentation, "Limits for
# Franka Research 3", joint space). The bundled URDF's position limits are slightly wider (e.g. A1 +-2.7501):
# the datasheet's are the ones the FCI enforces, so the driver clamps to them.
FR3_Q_MIN = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)     # rad
FR3_Q_MAX = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)          # rad
FR3_DQ_MAX = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)                        # rad/s
FR3_DDQ_MAX = (10.0,) * 7                                                       # rad/s^2
FR3_DDDQ_MAX = (5000.0,) * 7                                                    # rad/s^3
FR3_TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)                       # N m
FR3_JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))
FR3_LINKS = ("fr3_link7", "fr3_link8")    # the links an EE frame may be reported in (fr3_kinematics.urdf)
FR3_KINEMATICS_URDF = Path(__file__).with_name("fr3_kinematics.urdf")


def fr3_description(home_q: Any, tool: np.ndarray, ee_link: str = "fr3_link8",
                    world_from_base: np.ndarray | None = None, stamp: float = 0.0):
    """The FR3 as the services model it (``ArmDescription``): the checked kinematic chain, the plate on
    ``ee_link`` through ``tool``, the base in the world, the datasheet limits, and ``home_q`` as the posture
    whose plate centre the servo holds."""
    from ballplate_common.arm import ArmSetup, kinematic_urdf
    from ballplate_common.kinematics import ArmModel

    text = kinematic_urdf(FR3_KINEMATICS_URDF.read_text())
    base = np.eye(4) if world_from_base is None else np.asarray(world_from_base, float)
    arm = ArmModel(FR3_KINEMATICS_URDF, ee_link, tool, base, urdf_text=text)
    arm.limits = fr3_limits()
    home = np.asarray(home_q, float)
    setup = ArmSetup(arm, arm.world_from_plate(home)[:3, 3].copy(), home, f"franka: FR3, plate on {ee_link}")
    return setup.describe(text, stamp)


def fr3_limits():
    from ballplate_common.kinematics import JointLimits

    return JointLimits(np.array(FR3_Q_MIN), np.array(FR3_Q_MAX), np.array(FR3_DQ_MAX), np.array(FR3_TAU_MAX))


@dataclass(frozen=True)
class FrankaDriverConfig(DriverConfig):
    """How to reach the arm and how hard the 1 kHz loop may drive it.

    ``robot_address``: the FR3's (its controller's FCI address; franka-sim: the loopback address it binds).
    libfranka always uses TCP port 1337 (UDP for the 1 kHz stream on a port the client picks), so there is no
    port to set. The 1 kHz loop runs in its own process (``control.py``) and smooths the 200 Hz targets with
    ruckig within ``velocity_scale``/``acceleration_scale``/``jerk_scale`` of the datasheet limits, so that
    the FCI never sees a discontinuity (it aborts a motion on one)."""

    images: bool = False             # stereo frames: only with ``world`` (the simulated head of a mixed-HIL cell)
    world: bool = False              # mixed HIL: simulate plate, ball and stereo head on the measured flange pose
    tool_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)           # m, plate frame in the flange frame
    tool_rpy: tuple[float, float, float] = (math.pi, 0.0, 0.0)       # a bracket turning the plate over: at
                                     # Franka's usual pose (flange facing down) the plate is level, face up
    ee_link: str = "fr3_link8"       # the link of fr3_kinematics.urdf whose frame O_T_EE reports: the flange
                                     # (fr3_link8) on an FR3 whose EE frame is set to identity in Desk;
                                     # franka-sim 1.1.7 reports link 7's frame ("fr3_link7")
    robot_address: str = "127.0.0.1"
    realtime: bool = False           # True: libfranka's kEnforce (needs a PREEMPT_RT kernel); False: kIgnore
    velocity_scale: float = 0.95     # of FR3_DQ_MAX, the 1 kHz generator's velocity bound
    acceleration_scale: float = 0.5  # of FR3_DDQ_MAX
    jerk_scale: float = 0.2          # of FR3_DDDQ_MAX
    loop_priority: int = 0           # SCHED_FIFO priority of the 1 kHz process (0: off; needs the privilege)
    connect_timeout: float = 10.0    # wall s to connect / start a motion
    state_timeout: float = 1.5       # wall s without a new robot state -> the connection is lost
    limit_tolerance: float = 0.02    # rad a measured joint may be beyond its limit before it is a violation
    velocity_tolerance: float = 1.2  # measured speed beyond this x the limit is a violation

    def __post_init__(self) -> None:
        super().__post_init__()
        for n in ("velocity_scale", "acceleration_scale", "jerk_scale"):
            v = getattr(self, n)
            if not (math.isfinite(v) and 0 < v <= 1):
                raise ValueError(f"{n} must be in (0, 1] (got {v})")
        if not self.robot_address or ":" in self.robot_address:
            raise ValueError(f"robot_address must be a host name or IP address without a port "
                             f"(libfranka uses port 1337), got {self.robot_address!r}")
        if self.images and not self.world:
            raise ValueError("the franka driver has no camera: images need the simulated head (world: true)")
        if self.ee_link not in FR3_LINKS:
            raise ValueError(f"ee_link must be one of {', '.join(FR3_LINKS)} (got {self.ee_link!r})")
        if not 0 <= self.loop_priority <= 99:
            raise ValueError("loop_priority must be in [0, 99]")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "FrankaDriverConfig":
        return config_from_dict(cls, data)
