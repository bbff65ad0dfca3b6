"""Configuration of the 200 Hz joint servo (the paper's 5 ms low-level computer).

Loaded from JSON by ``ballplate service servo --config FILE``; unknown keys are rejected with the offending
name so that a typo in a launcher-written config cannot silently fall back to a default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from ballplate_common.kinematics import Engine
from ballplate_runtime.arm_source import ArmSource
from ballplate_runtime.bus import BusConfig, bus_from_dict  # noqa: F401  (re-exported: bus_from_dict)
from ballplate_common.config import ClockKind, ConfigError, config_from_dict, positive  # noqa: F401  (re-exported)
from ballplate_common.params import BallPlateParams
from ballplate_common.station import StationConfig

Clock = ClockKind


def dataclass_from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """The core's one loader (:func:`ballplate_common.config.config_from_dict`), under this module's old name."""
    return config_from_dict(cls, data, where)


@dataclass(frozen=True)
class ServoConfig:
    """Everything the servo needs; angles in rad, rates in rad/s, times in s (simulated in lockstep)."""

    name: str = "servo"
    clock: Clock = "lockstep"
    rate_hz: float = 200.0
    watchdog_timeout: float = 0.1          # no valid setpoint for this long -> level the plate and hold it
    max_tilt: float = math.radians(10.0)   # |roll|, |pitch| commanded at most (the high level's max too)
    reject_tilt: float = math.radians(20.0)  # setpoints beyond this are corrupt: rejected (between: clamped)
    reject_rate: float = 5.0               # |roll_rate|, |pitch_rate| beyond this: rejected
    max_tilt_rate: float = 1.5             # rad/s, norm of the commanded tilt's rate while tracking
    level_rate: float = 0.25               # rad/s while the watchdog brings the plate level (10 deg in 0.7 s)
    max_tilt_accel: float = 20.0           # rad/s^2: the plate's corners (0.28 m) stay below 0.6 g vertically
    extrapolation: float = 0.02            # s a setpoint is extrapolated with its rate feed-forward, at most
    reseed_after: float = 0.05             # s: joint states, or our own commands, older than this (the driver
                                           # held: its command_timeout) -> the next command starts from the
                                           # measured plate pose, at rest (0: never re-seed)
    max_stamp_lead: float = 0.5            # s: setpoints and joint states stamped further ahead of the clock
                                           # (lockstep: the tick; realtime: the monotonic clock) are rejected
    joint_position_margin: float = 0.05    # rad kept inside every joint's position limits
    joint_velocity_scale: float = 0.8      # fraction of the URDF velocity limit the servo commands at most
    max_joint_velocity: float = 1.5        # rad/s cap on every joint (the URDF's 10 rad/s is not an iiwa's)
    ik_iterations: int = 20
    ik_nullspace_gain: float = 0.2         # pull towards the station's home posture in the IK's nullspace
    status_every: int = 1                  # publish SERVO_STATUS every N ticks
    timing_log: str = ""                   # bench: at exit, write tick and setpoint-arrival times
                                           # (time.monotonic) to this JSON file ("": off)
    stats_file: str = ""                   # at exit, write rejection counters here (ballplate_runtime.stats; "": off)
    realtime_priority: int = 0             # realtime: the loop under SCHED_FIFO at this priority (1-99; 0: off)
    cpu_affinity: tuple[int, ...] | None = None   # realtime: pin the process to these CPUs (None: off)
    arm_source: ArmSource = "robot"        # the arm's kinematics, plate centre and home: the robot process's
                                           # description ("robot"), or `station` below ("station")
    arm_timeout: float = 60.0              # s (wall) to wait for the robot's description before giving up
    kinematics: Engine = "auto"            # the IK's pose and Jacobian: "pinocchio" (the kinematics extra),
                                           # "numpy" (this project's chain), "auto" (pinocchio when installed)
    station: StationConfig = field(default_factory=StationConfig)
    params: BallPlateParams = field(default_factory=BallPlateParams)
    bus: dict[str, Any] = field(default_factory=dict)   # BusConfig overrides (endpoints, namespace, ...)

    def __post_init__(self) -> None:
        for n in ("rate_hz", "watchdog_timeout", "max_tilt", "reject_tilt", "reject_rate", "max_tilt_rate",
                  "level_rate", "max_tilt_accel", "max_stamp_lead", "joint_velocity_scale", "max_joint_velocity",
                  "arm_timeout"):
            positive(n, getattr(self, n))
        if self.reject_tilt < self.max_tilt:
            raise ConfigError("reject_tilt must be >= max_tilt")
        if not (isinstance(self.reseed_after, (int, float)) and 0 <= self.reseed_after <= 10):
            raise ConfigError(f"reseed_after must be in [0, 10] s (got {self.reseed_after})")
        if not 0 <= self.extrapolation <= 0.1:
            raise ConfigError(f"extrapolation must be in [0, 0.1] s (got {self.extrapolation})")
        if not 0 <= self.joint_position_margin < 0.5:
            raise ConfigError("joint_position_margin must be in [0, 0.5) rad")
        if self.joint_velocity_scale > 1:
            raise ConfigError("joint_velocity_scale must be <= 1")
        if self.status_every < 1 or self.ik_iterations < 1:
            raise ConfigError("status_every and ik_iterations must be >= 1")
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority must be in [0, 99] (got {self.realtime_priority})")
        bus_from_dict(self.bus)   # the bus section too, now (one line), not when the session opens

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ServoConfig":
        return config_from_dict(cls, data)

    def bus_config(self) -> BusConfig:
        return bus_from_dict(self.bus)
