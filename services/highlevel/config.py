"""Configuration of the high-level service (the paper's Xubuntu computer): vision, filter, planner, controller.

The launcher (``ballplate.scenarios.RunConfig.highlevel_config``) writes the scenario keys (clock, run_dir,
controller, gains, planner, goal, goal_rotation, initial_rotation, seed); everything else has a default.
Unknown keys are rejected with their name.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from ballplate_runtime.bus import BusConfig, bus_from_dict
from ballplate_common.config import ClockKind, ConfigError, config_from_dict, positive
from ballplate_common.control import PAPER_PID_GAINS, TRACKING_GAINS
from ballplate_common.params import BallPlateParams
from ballplate_common.rotations import rotation_from_row_major
from ballplate_common.station import StationConfig
from ballplate_runtime.arm_source import ArmSource

IDENTITY9: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

# the paper's gains, from the core (the one definition): IPBC of Sec. VI-B (tracking tests), PID of Sec. VI-A
DEFAULT_GAINS: dict[str, dict[str, float]] = {"ipbc": asdict(TRACKING_GAINS), "pid": asdict(PAPER_PID_GAINS)}


def _rotation(vals: tuple[float, ...], name: str) -> np.ndarray:
    try:
        return rotation_from_row_major(vals, name)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


@dataclass(frozen=True)
class HighLevelConfig:
    """Times in s (simulated in lockstep), lengths in m, angles in rad."""

    name: str = "high-level"
    clock: ClockKind = "lockstep"
    run_dir: str = ""                     # plan.json, estimates.csv, checkpoint.json ("" : write nothing)
    seed: int = 0                         # accepted from the launcher; the high level draws no random numbers
    # ---- scenario
    start: tuple[float, float] | None = None   # nominal start, only compared with the measured one (logged)
    goal: tuple[float, float] = (0.0, 0.0)
    goal_rotation: tuple[float, ...] | None = None      # body -> plate, row-major; None: position only
    initial_rotation: tuple[float, ...] = IDENTITY9     # the ball's orientation at t = 0 (odometry start)
    planner: Literal["paper", "shortest"] | None = "paper"   # None: regulation (no planning)
    regulation: bool | None = None        # None: regulation iff there is no goal rotation or no planner
    controller: Literal["ipbc", "pid"] = "ipbc"
    gains: dict[str, float] = field(default_factory=dict)   # empty: the paper's gains for the controller
    trajectory: dict[str, Any] = field(default_factory=dict)  # limits of the time law (trajectory module)
    max_tilt: float = math.radians(10.0)  # allocation limit (the servo clamps to its own too)
    rate_feedforward: bool = False        # send the setpoint's rate (last change / frame period) for the servo.
    # Off by default: that rate is a backward difference of the controller's output, i.e. of the filtered
    # velocity's noise times the velocity gain, and the servo extrapolates it up to a frame ahead. With the
    # IPBC's regulation gains (velocity gain ~1.9x the PID's) it sustained a ~3.3 Hz plate limit cycle
    # (+-2 deg) in the full stack, where the ball on a rotating plate is non-minimum phase above ~14 rad/s
    # (x'' = 5/7 g pitch - rho pitch''): regulation steady state 2.2 mm instead of 0.16 mm (pybullet). Without
    # it Test 1/2 track no worse (path deviation 0.5-0.9 mm either way).
    plan_bound: float | None = None       # m: every plan (and its trajectory) must keep the ball centre within
                                          # |x|, |y| <= this or it is refused (None: params.workspace_half)
    # ---- orientation correction (beyond the paper)
    orientation_tolerance: float = 0.15   # d_r above which a settled ball gets a correction maneuver
    correction_planner: Literal["paper", "shortest"] = "shortest"
    max_corrections: int = 2
    # m: a correction may instead be a straight nudge of the ball, if that leaves it within this of the goal.
    # Rolling d turns the ball by z x d / rho, so a mostly horizontal residual (0.05 rad: 1.75 mm of rolling) is
    # taken out by rolling that far (a rest target beside the goal) rather than by a 6-10 cm four-segment path,
    # whose own execution error was of the same 0.05 rad (campaigns under `paper`). 0: never.
    nudge_limit: float = 0.0
    odometry_min_step: float = 1.0e-3     # m between odometry polyline vertices (deadband against jitter)
    ball_markers: bool = False            # the ball is marked (`run --ball marked`): its orientation is also
                                          # seen (ballplate_common.vision.orientation) and fused with odometry
    # ---- estimation
    vision: dict[str, Any] = field(default_factory=dict)   # ballplate_common.vision.pipeline.VisionConfig
    use_tilt_input: bool = True           # feed the measured plate tilt's acceleration to the filter
    frame_period: float = 0.02            # s between stereo pairs (50 Hz)
    coast_limit: float = 0.25             # s without a measurement before the maneuver is stopped
    acquire_frames: int = 25              # consecutive converged, at-rest frames before planning
    acquire_speed: float = 0.005          # m/s: "at rest" (mean over 0.25 s of filtered positions)
    acquire_position_std: float = 0.003   # m: filter position standard deviation when "converged"
    # ---- settling / done
    settle_time: float = 1.0              # s the ball must stay slow and close to the goal
    settle_speed: float = 0.01            # m/s (mean over 0.25 s of filtered positions)
    settle_tolerance: float = 0.01        # m from the goal
    settle_timeout: float = 20.0          # s in settling before giving up on it (done, detail says so)
    # ---- safety
    servo_trip_grace: float = 0.1         # s after our first setpoint in which a tripped servo status is old news
    calibration_timeout: float = 1.0      # s per calibration query attempt (retried until it arrives)
    calibration: dict[str, Any] | None = None   # a StereoCalibration message as a dict (`run --calibration FILE`):
                                          # the vision uses it and never reads the robot's published (nominal) one
    # ---- persistence
    checkpoint_every: int = 25            # frames between checkpoints (0: never)
    resume: bool = True                   # resume from <run_dir>/checkpoint.json if it is from this run
    resume_max_gap: float = 60.0          # s between the checkpoint and our first frame, at most, to resume
    timing_log: str = ""                  # bench: at exit, write per-frame times (time.monotonic) to this JSON
                                          # file: image stamp, frame start, setpoint published, its seq ("": off)
    stats_file: str = ""                  # at exit, write rejection counters here (ballplate_runtime.stats; "": off)
    realtime_priority: int = 0            # realtime: the frame loop under SCHED_FIFO at this priority (1-99; 0:
                                          # off); below the servo's and the robot's, as their consumer
    cpu_affinity: tuple[int, ...] | None = None   # realtime: pin the process to these CPUs (None: off)
    max_stamp_lead: float = 0.5           # s: images and joint states stamped further ahead of the clock
                                          # (lockstep: the tick; realtime: the monotonic clock) are rejected
    # ---- standalone (a container without the launcher): the service itself ends the run
    exit_when_done: bool = False          # leave when the maneuver is done: exit 0; stopped (SIGTERM) earlier or
                                          # max_duration reached first: exit 1 (compose's --exit-code-from sees it)
    max_duration: float = 0.0             # s of bus time after the first frame to give up (0: no cap)
    arm_source: ArmSource = "robot"       # the arm's kinematics and plate centre: the robot process's
                                          # description ("robot"), or `station` below ("station")
    arm_timeout: float = 60.0             # s (wall) to wait for the robot's description before giving up
    station: StationConfig = field(default_factory=StationConfig)
    params: BallPlateParams = field(default_factory=BallPlateParams)
    bus: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for n in ("max_tilt", "orientation_tolerance", "frame_period", "coast_limit", "acquire_speed",
                  "acquire_position_std", "settle_time", "settle_speed", "settle_tolerance", "settle_timeout",
                  "calibration_timeout", "resume_max_gap", "arm_timeout"):
            positive(n, getattr(self, n))
        if self.max_tilt > math.radians(30):
            raise ConfigError("max_tilt must be <= 30 deg")
        half = self.params.workspace_half
        if not all(math.isfinite(v) and abs(v) <= half for v in self.goal):
            raise ConfigError(f"goal {self.goal} is off the workspace (|x|, |y| <= {half:.3f} m)")
        if self.plan_bound is not None and not (math.isfinite(self.plan_bound)
                                                and 0 < self.plan_bound <= self.params.plate_half):
            raise ConfigError(f"plan_bound must be in (0, {self.params.plate_half:g}] m (the plate's half-width)")
        if self.goal_rotation is not None:
            _rotation(self.goal_rotation, "goal_rotation")
        _rotation(self.initial_rotation, "initial_rotation")
        if not self.is_regulation and self.goal_rotation is None:
            raise ConfigError("a re-orientation (regulation false) needs goal_rotation")
        if not self.is_regulation and self.planner is None:
            raise ConfigError("a re-orientation (regulation false) needs a planner")
        needed = set(DEFAULT_GAINS[self.controller])
        if self.gains and set(self.gains) != needed:
            raise ConfigError(f"gains for {self.controller} must be exactly {sorted(needed)} (got {sorted(self.gains)})")
        for k, v in self.gains.items():
            positive(f"gains.{k}", v)
        for n in ("acquire_frames", "max_corrections", "checkpoint_every"):
            if getattr(self, n) < 0:
                raise ConfigError(f"{n} must be >= 0")
        if self.odometry_min_step < 0:
            raise ConfigError("odometry_min_step must be >= 0")
        if not (math.isfinite(self.nudge_limit) and 0.0 <= self.nudge_limit <= 0.02):
            raise ConfigError(f"nudge_limit must be in [0, 0.02] m (got {self.nudge_limit})")
        positive("max_stamp_lead", self.max_stamp_lead)
        if not (isinstance(self.realtime_priority, int) and 0 <= self.realtime_priority <= 99):
            raise ConfigError(f"realtime_priority must be in [0, 99] (got {self.realtime_priority})")
        bus_from_dict(self.bus)   # the bus section too, now (one line), not when the session opens
        if self.calibration is not None:
            self.calibration_msg()
        if not (math.isfinite(self.max_duration) and self.max_duration >= 0):
            raise ConfigError("max_duration must be >= 0 (0: no cap)")
        # the sub-configurations of other modules: build them once here so a bad value fails at load time
        from ballplate_common.control import IPBCGains, PIDGains
        from ballplate_common.trajectory import TrajectoryLimits
        from ballplate_common.vision.pipeline import VisionConfig

        for what, build in (("gains", lambda: (IPBCGains if self.controller == "ipbc" else PIDGains)(
                                **self.controller_gains)),
                            ("trajectory", lambda: TrajectoryLimits(**self.trajectory)),
                            ("vision", lambda: VisionConfig.from_dict(self.vision))):
            try:
                build()
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{what}: {exc}") from None

    def calibration_msg(self) -> Any:
        """The configured calibration as a validated StereoCalibrationMsg (ConfigError if it is not one)."""
        import msgspec

        from ballplate_common import messages as msgs

        try:
            m = msgspec.convert(self.calibration, msgs.StereoCalibrationMsg)
            m.validate()
        except (msgspec.ValidationError, msgs.MessageError) as exc:
            raise ConfigError(f"calibration: {exc}") from None
        return m

    @property
    def is_regulation(self) -> bool:
        if self.regulation is not None:
            return self.regulation
        return self.goal_rotation is None or self.planner is None

    @property
    def safe_half(self) -> float:
        """|x|, |y| bound (m) of the ball centre along any plan the high level executes."""
        return self.params.workspace_half if self.plan_bound is None else float(self.plan_bound)

    @property
    def controller_gains(self) -> dict[str, float]:
        return dict(self.gains) if self.gains else dict(DEFAULT_GAINS[self.controller])

    @property
    def goal_R(self) -> np.ndarray | None:
        return None if self.goal_rotation is None else _rotation(self.goal_rotation, "goal_rotation")

    @property
    def initial_R(self) -> np.ndarray:
        return _rotation(self.initial_rotation, "initial_rotation")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "HighLevelConfig":
        return config_from_dict(cls, data)

    def bus_config(self) -> BusConfig:
        return bus_from_dict(self.bus)
