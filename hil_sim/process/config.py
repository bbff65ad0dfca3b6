"""The robot process's config: one frozen dataclass, JSON-loadable, validated on construction (the driver's name
and its ``driver_config`` included, so that a bad config fails at load, not at start-up)."""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ballplate_common.config import ClockKind
from ballplate_common.station import StationConfig
from hil_sim.driver import ConfigError, DriverConfig, RobotDriver, config_from_dict
from hil_sim.driver_loader import driver_class, make_driver

ClockMode = ClockKind   # the one definition: ballplate_common.config


@dataclass(frozen=True)
class RobotProcessConfig:
    """Everything the robot process needs. ``seed``, ``ball_start``, ``ball_orientation`` and ``hold_tilt``
    (the plate's initial and held tilt) override the driver config's fields when given."""

    name: str = "robot"                     # node name on the bus
    driver: str = "pybullet"                # pybullet | kinematic | module:Class
    driver_config: dict[str, Any] = field(default_factory=dict)
    clock: ClockMode = "lockstep"
    period: float = 0.005                   # s, control period (the paper's 5 ms)
    duration: float | None = None           # s of driver time, then stop; None: until SIGINT/SIGTERM
    seed: int | None = None
    out_dir: str | None = None              # ground_truth.csv goes here (simulated drivers); None: no file
    required_participants: list[str] = field(default_factory=list)
    participant_timeout: float = 30.0       # wall s to wait for the required participants (lockstep) or for
                                            # the start_after nodes (realtime)
    start_after: list[str] = field(default_factory=list)   # realtime: the clock starts once these nodes are
                                            # alive on the bus (a run's time starts when the stack is up, however
                                            # long a loaded machine takes to start it); [] = at once
    lockstep_exchange: Literal["frame", "period"] = "frame"   # ballplate_runtime.lockstep: one two-stage
                                            # exchange per camera frame, or one per control period (identical
                                            # trajectories; "period" is the 200 Hz-feedback pattern)
    lockstep_max_periods: int = 4           # frame exchange: at most this many periods per exchange
    stall_timeout: float = 30.0             # wall s a live participant may stay silent before it is dropped
    join_timeout: float = 1.0               # wall s a registered participant may go without its first ack
    stall_threshold: float = 0.05           # s late = a stall (realtime): log, simulate the missed periods
    max_catch_up: float = 1.0               # s of missed wall time a stall's catch-up simulates at most
    command_interpolation: bool = True      # realtime: the joint commands resampled at each period's instant
                                            # (hil_sim.process.command_stream); False: the newest as it arrives
    command_delay: float = 0.005            # realtime, interpolation: s the command curve is sampled behind the
                                            # period's instant, at least (one servo period: the next command is in)
    command_max_delay: float = 0.015        # ... and at most: in between, the 95th percentile of the commands'
                                            # age (a jitter buffer; = command_delay: fixed)
    command_extrapolation: float = 0.01     # realtime, interpolation: s the motion is carried on beyond the
                                            # newest command, then brought to rest over command_stop_time
    command_stop_time: float = 0.04         # (a controlled stop); then no target: the driver holds there
    ball_start: tuple[float, float] | None = None
    ball_orientation: tuple[float, ...] | None = None   # 9 values, body -> plate at t=0, row-major
    hold_tilt: tuple[float, float] | None = None   # (roll, pitch): the process servoes the plate there itself
    publish_images: bool = True
    timing_log: str | None = None           # bench: at exit, write per-frame times (time.monotonic) to this JSON
                                            # file: image stamp, period start, after publishing; None: off
    image_blackouts: list[tuple[float, float]] = field(default_factory=list)   # fault injection (simulation):
                                            # [start, end) s of driver time in which no stereo pair is published
    stats_file: str | None = None           # at exit, write rejection counters etc. here (ballplate_runtime.stats)
    realtime_priority: int = 0              # realtime: the loop under SCHED_FIFO at this priority (1-99; 0: off)
    cpu_affinity: tuple[int, ...] | None = None   # realtime: pin the process to these CPUs (None: off)
    station: StationConfig = field(default_factory=StationConfig)
    bus: dict[str, Any] = field(default_factory=dict)   # BusConfig overrides (connect, namespace, ...)
    realism: dict[str, float] = field(default_factory=dict)   # the true world's imperfections, resolved values
                                            # (ballplate_common.realism.KEYS); override the driver config's

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period) and 0 < self.period <= 0.1):
            raise ConfigError(f"period must be in (0, 0.1] s (got {self.period})")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"duration must be positive (got {self.duration})")
        for a, b in self.image_blackouts:
            if not (math.isfinite(a) and math.isfinite(b) and 0 <= a < b):
                raise ConfigError(f"image_blackouts: [{a}, {b}] is not an interval [start, end) of times >= 0")
        if not (isinstance(self.lockstep_max_periods, int) and 1 <= self.lockstep_max_periods <= 64):
            raise ConfigError(f"lockstep_max_periods must be in [1, 64] (got {self.lockstep_max_periods})")
        for n in ("participant_timeout", "stall_timeout", "join_timeout", "stall_threshold"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{n} must be positive")
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority must be in [0, 99] (got {self.realtime_priority})")
        for n in ("command_delay", "command_max_delay", "command_extrapolation"):
            if not (math.isfinite(getattr(self, n)) and 0 <= getattr(self, n) <= 0.05):
                raise ConfigError(f"{n} must be in [0, 0.05] s (got {getattr(self, n)})")
        if self.command_max_delay < self.command_delay:
            raise ConfigError(f"command_max_delay must be >= command_delay ({self.command_delay} s)")
        if not (math.isfinite(self.command_stop_time) and 0 < self.command_stop_time <= 0.5):
            raise ConfigError(f"command_stop_time must be in (0, 0.5] s (got {self.command_stop_time})")
        if not (math.isfinite(self.max_catch_up) and self.max_catch_up >= 0):
            raise ConfigError(f"max_catch_up must be >= 0 (got {self.max_catch_up})")
        if self.hold_tilt is not None and max(abs(v) for v in self.hold_tilt) > math.radians(20):
            raise ConfigError(f"hold_tilt {self.hold_tilt} beyond 20 deg")
        self.driver_settings()   # validates the driver name and its config now, not at start-up

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RobotProcessConfig":
        return config_from_dict(cls, data)

    @classmethod
    def load(cls, path: str | Path) -> "RobotProcessConfig":
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{path}: not JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a JSON object")
        return cls.from_dict(data)

    def driver_settings(self) -> DriverConfig:
        """The driver's typed config with this process's overrides applied."""
        base = config_from_dict(driver_class(self.driver).config_class, self.driver_config)
        over: dict[str, Any] = {}
        if self.seed is not None:
            over["seed"] = self.seed
        if self.ball_start is not None:
            over["ball_start"] = tuple(self.ball_start)
        if self.ball_orientation is not None:
            over["ball_orientation"] = tuple(self.ball_orientation)
        if self.hold_tilt is not None:
            over["initial_tilt"] = tuple(self.hold_tilt)
        over["control_period"] = self.period
        if not self.publish_images:
            over["images"] = False
        if self.realism:
            over["realism"] = {**base.realism, **self.realism}
        try:
            return dataclasses.replace(base, **over)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"driver_config: {exc}") from None

    def make_driver(self) -> RobotDriver:
        return make_driver(self.driver, self.driver_settings(), self.station)
