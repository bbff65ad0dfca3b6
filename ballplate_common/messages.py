"""Typed, versioned message schemas of the bus: each defined once, here.

Every message is a msgspec Struct encoded as msgpack. Its tag, ``"<Name>/<version>"``, travels with it,
so a receiver expecting ``JointCommand/1`` rejects ``JointCommand/2`` (or anything else) at decode time.
After decoding, :func:`decode` runs the message's own ``validate()`` (finite numbers, sizes, ranges);
any failure raises :class:`MessageError` with a one-line reason, never a crash.

Bump a message's version whenever its fields change meaning or layout.
"""
from __future__ import annotations

import math
from typing import Literal, TypeVar

import msgspec


class MessageError(ValueError):
    """A payload that is not a valid message of the expected schema."""


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise MessageError(f"{name} is not finite ({v!r})")


def _finite_seq(name: str, values, length: int | None = None) -> None:
    if length is not None and len(values) != length:
        raise MessageError(f"{name} has {len(values)} values, expected {length}")
    for v in values:
        if not math.isfinite(v):
            raise MessageError(f"{name} contains a non-finite value ({v!r})")


class Message(msgspec.Struct, frozen=True, tag_field="schema", kw_only=True):
    """Base of all bus messages. ``stamp`` is the capture / compute time in seconds of the bus clock
    (simulated time in lockstep, the driver's monotonic clock in realtime); ``seq`` counts per publisher."""

    stamp: float
    seq: int = 0

    def validate(self) -> None:
        _finite("stamp", self.stamp)
        if self.stamp < 0:
            raise MessageError(f"stamp is negative ({self.stamp})")
        if self.seq < 0:
            raise MessageError(f"seq is negative ({self.seq})")

    @classmethod
    def schema_name(cls) -> str:
        return cls.__struct_config__.tag  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------- clock
TickStage = Literal["all", "sense", "act"]


class ClockTick(Message, frozen=True, tag="ClockTick/2"):
    """Lockstep: simulated time ``stamp`` has been reached; participants answer with :class:`ClockAck`.

    ``stage`` (v2; ``ballplate_runtime.lockstep`` has the protocol): ``all``, one exchange per control period,
    every participant does its work for ``stamp``; ``sense`` then ``act``, one exchange per camera frame: at a
    ``sense`` tick the participants that turn the robot's state into setpoints work (the high level), at the
    ``act`` tick after it the ones that turn setpoints into commands work, one control period for each of
    ``stamps`` (the servo: ``stamps[0] == stamp``, the periods until the next exchange). A participant acks a
    tick of the other stage at once, without working."""

    period: float  # s of one control period
    stage: TickStage = "all"
    stamps: list[float] = []   # act: the control periods this exchange covers (empty: [stamp])

    def validate(self) -> None:
        super().validate()
        _finite("period", self.period)
        if not 0 < self.period <= 1.0:
            raise MessageError(f"period out of range ({self.period})")
        if len(self.stamps) > 64:
            raise MessageError(f"{len(self.stamps)} stamps in one tick (at most 64)")
        if self.stamps:
            _finite_seq("stamps", self.stamps)
            if self.stamps[0] != self.stamp or any(b <= a for a, b in zip(self.stamps, self.stamps[1:])):
                raise MessageError("stamps must start at the tick's stamp and increase")

    def periods(self) -> list[float]:
        """The control periods to work through at this tick (its stamp alone unless ``stamps`` says more)."""
        return list(self.stamps) if self.stamps else [self.stamp]


class ClockAck(Message, frozen=True, tag="ClockAck/3"):
    """Lockstep: ``participant`` has done all its work for tick ``seq`` (its outputs were published first).
    ``incarnation`` names the process instance (as in its ``clock/participant/<name>/<incarnation>`` token):
    a restarted process is a new participant, and an ack of the killed one's is not taken for it (v2).
    ``wake`` (v3): the bus time by which this participant needs its next ``sense`` tick (e.g. a frame without
    images is due), or -1 for no particular time; only a ``sense`` ack's wake shapes the exchange it ends."""

    participant: str
    incarnation: str
    wake: float = -1.0

    def validate(self) -> None:
        super().validate()
        if not self.participant or len(self.participant) > 64:
            raise MessageError("participant name empty or too long")
        if not self.incarnation or len(self.incarnation) > 64:
            raise MessageError("incarnation empty or too long")
        _finite("wake", self.wake)


# --------------------------------------------------------------------------------------------- robot
LifecycleStateName = Literal["unconfigured", "inactive", "active", "error", "finalized"]


class LifecycleState(Message, frozen=True, tag="LifecycleState/1"):
    """A node's lifecycle state (ros2_control SystemInterface states)."""

    node: str
    state: LifecycleStateName
    detail: str = ""

    def validate(self) -> None:
        super().validate()
        if not self.node or len(self.node) > 64:
            raise MessageError("node name empty or too long")
        if len(self.detail) > 4096:
            raise MessageError(f"detail too long ({len(self.detail)} characters)")


class NodeStatus(Message, frozen=True, tag="NodeStatus/1"):
    """A process's latched state, answered by its ``status/<node>`` queryable: its current lifecycle state (not
    just the change a late subscriber missed), since when, and its counters (name -> value)."""

    node: str
    state: LifecycleStateName
    detail: str = ""
    since: float = 0.0                # bus-clock stamp of the last state change
    clock: str = ""                   # "lockstep" / "realtime" / "" (not a clock follower)
    incarnation: str = ""             # its lockstep participant incarnation, if any
    counters: dict[str, float] = {}

    def validate(self) -> None:
        super().validate()
        if not self.node or len(self.node) > 64:
            raise MessageError("node name empty or too long")
        if len(self.detail) > 4096 or len(self.clock) > 16 or len(self.incarnation) > 64:
            raise MessageError("detail, clock or incarnation too long")
        _finite("since", self.since)
        if len(self.counters) > 64 or any(not k or len(k) > 64 for k in self.counters):
            raise MessageError("too many counters, or a counter name empty or too long")
        _finite_seq("counters", list(self.counters.values()))


class JointState(Message, frozen=True, tag="JointState/1"):
    """Measured joint positions (rad), velocities (rad/s) and efforts (N m) of the arm."""

    name: list[str]
    position: list[float]
    velocity: list[float]
    effort: list[float]

    def validate(self) -> None:
        super().validate()
        n = len(self.name)
        if not 1 <= n <= 32:
            raise MessageError(f"joint count out of range ({n})")
        _finite_seq("position", self.position, n)
        _finite_seq("velocity", self.velocity, n)
        _finite_seq("effort", self.effort, n)


class JointCommand(Message, frozen=True, tag="JointCommand/1"):
    """Joint position targets (rad) with velocity feed-forward (rad/s), for the arm's joint servos."""

    position: list[float]
    velocity: list[float]

    def validate(self) -> None:
        super().validate()
        n = len(self.position)
        if not 1 <= n <= 32:
            raise MessageError(f"joint count out of range ({n})")
        _finite_seq("position", self.position, n)
        _finite_seq("velocity", self.velocity, n)
        for q in self.position:
            if abs(q) > 2 * math.pi:
                raise MessageError(f"joint position out of range ({q})")
        for v in self.velocity:
            if abs(v) > 20.0:
                raise MessageError(f"joint velocity out of range ({v})")


class CameraIntrinsicsMsg(msgspec.Struct, frozen=True):
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: list[float] = []  # OpenCV order k1 k2 p1 p2 k3; empty = none


class StereoCalibrationMsg(Message, frozen=True, tag="StereoCalibration/1"):
    """Calibration of the stereo pair, as a camera driver publishes it: intrinsics, and each camera's pose
    in the world frame (4x4 row-major, camera frame = OpenCV: x right, y down, z forward)."""

    left: CameraIntrinsicsMsg
    right: CameraIntrinsicsMsg
    world_from_left: list[float]
    world_from_right: list[float]

    def validate(self) -> None:
        super().validate()
        for side in (self.left, self.right):
            if not (16 <= side.width <= 8192 and 16 <= side.height <= 8192):
                raise MessageError("image size out of range")
            _finite("intrinsics", side.fx, side.fy, side.cx, side.cy)
            if side.fx <= 0 or side.fy <= 0:
                raise MessageError("focal length must be positive")
            _finite_seq("distortion", side.distortion)
        _finite_seq("world_from_left", self.world_from_left, 16)
        _finite_seq("world_from_right", self.world_from_right, 16)


class StereoImagePair(Message, frozen=True, tag="StereoImagePair/1"):
    """A synchronized grayscale stereo pair; ``stamp`` is the capture time. Pixels row-major, mono8."""

    width: int
    height: int
    left: bytes
    right: bytes
    encoding: Literal["mono8"] = "mono8"

    def validate(self) -> None:
        super().validate()
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise MessageError(f"image size out of range ({self.width}x{self.height})")
        n = self.width * self.height
        if len(self.left) != n or len(self.right) != n:
            raise MessageError("image buffer size does not match width x height")


class GroundTruth(Message, frozen=True, tag="GroundTruth/2"):
    """Simulation only (hardware has no such thing): the true ball pose in the plate frame, for records.
    ``sim_time``: the simulated driver's time of the sample (s from the run's start, the ``t`` of
    ground_truth.csv); equal to ``stamp`` in lockstep, while in realtime ``stamp`` is the monotonic clock."""

    position: list[float]       # x, y, z in the plate frame
    quaternion: list[float]     # w, x, y, z body -> plate
    plate_roll: float
    plate_pitch: float
    sim_time: float | None = None   # None: the same as stamp

    def validate(self) -> None:
        super().validate()
        _finite_seq("position", self.position, 3)
        _finite_seq("quaternion", self.quaternion, 4)
        _finite("plate angles", self.plate_roll, self.plate_pitch)
        if self.sim_time is not None:
            _finite("sim_time", self.sim_time)
            if self.sim_time < 0:
                raise MessageError(f"sim_time is negative ({self.sim_time})")

    @property
    def driver_time(self) -> float:
        """The simulated time of the sample (``sim_time``, else ``stamp``)."""
        return self.stamp if self.sim_time is None else self.sim_time


# --------------------------------------------------------------------------------------------- servo
MAX_SETPOINT_TILT = math.radians(30.0)  # schema bound; the servo enforces its own (smaller) configured limit


class PlateSetpoint(Message, frozen=True, tag="PlateSetpoint/1"):
    """Desired plate orientation, world-frame roll (about x) and pitch (about y), rad, with rate feed-forward."""

    roll: float
    pitch: float
    roll_rate: float = 0.0
    pitch_rate: float = 0.0

    def validate(self) -> None:
        super().validate()
        _finite("plate setpoint", self.roll, self.pitch, self.roll_rate, self.pitch_rate)
        if abs(self.roll) > MAX_SETPOINT_TILT or abs(self.pitch) > MAX_SETPOINT_TILT:
            raise MessageError(f"plate tilt out of range (roll {self.roll}, pitch {self.pitch})")
        if abs(self.roll_rate) > 10.0 or abs(self.pitch_rate) > 10.0:
            raise MessageError("plate tilt rate out of range")


ServoMode = Literal["waiting", "tracking", "leveling", "level_hold"]


class ServoStatus(Message, frozen=True, tag="ServoStatus/2"):
    """The joint servo's state. ``mode`` is ``leveling``/``level_hold`` while its watchdog has taken over.
    ``setpoint_stamp`` is the stamp of the setpoint in use, i.e. the capture stamp of the stereo pair it was
    computed from; ``latency`` = the servo's clock at its first tick with that setpoint minus that stamp: the
    end-to-end latency capture -> vision -> controller -> servo (realtime: the monotonic clock throughout)."""

    mode: ServoMode
    watchdog_tripped: bool
    plate_roll: float           # commanded (after limits)
    plate_pitch: float
    setpoint_age: float         # s since the last valid setpoint (inf encoded as -1: never)
    rejected: int               # malformed or out-of-range messages rejected so far
    clamped: int                # setpoints clamped by the tilt / rate limits so far
    setpoint_stamp: float = -1.0   # stamp of the setpoint in use (-1: none yet)
    latency: float = -1.0          # s from setpoint_stamp to the first tick that used it (-1: none yet)

    def validate(self) -> None:
        super().validate()
        _finite("plate angles", self.plate_roll, self.plate_pitch)
        if abs(self.plate_roll) > MAX_SETPOINT_TILT or abs(self.plate_pitch) > MAX_SETPOINT_TILT:
            raise MessageError(f"plate tilt out of range (roll {self.plate_roll}, pitch {self.plate_pitch})")
        _finite("setpoint_age", self.setpoint_age)
        if self.setpoint_age < -1.0:
            raise MessageError(f"setpoint_age out of range ({self.setpoint_age})")
        if self.rejected < 0 or self.clamped < 0:
            raise MessageError("negative counter")
        _finite("setpoint_stamp / latency", self.setpoint_stamp, self.latency)
        if self.setpoint_stamp < -1.0 or self.latency < -1.0:
            raise MessageError(f"setpoint_stamp / latency out of range ({self.setpoint_stamp}, {self.latency})")


# --------------------------------------------------------------------------------------------- high level
HighLevelPhase = Literal["acquiring", "planning", "tracking", "correcting", "settling", "done", "stopped", "coasting"]


class BallEstimate(Message, frozen=True, tag="BallEstimate/1"):
    """Filtered ball state in the plate frame (m, m/s), the raw vision position, and the odometry orientation."""

    x: float
    y: float
    vx: float
    vy: float
    measured: list[float]        # raw triangulated x, y, z in the plate frame (empty when no measurement)
    orientation: list[float]     # 3x3 row-major body -> plate, integrated from the rolling path
    tracking: bool               # circle tracker locked on in both images

    def validate(self) -> None:
        super().validate()
        _finite("estimate", self.x, self.y, self.vx, self.vy)
        _finite_seq("orientation", self.orientation, 9)
        _finite_seq("measured", self.measured)


class HighLevelStatus(Message, frozen=True, tag="HighLevelStatus/1"):
    """What the high level is doing, and where in its plan it is."""

    phase: HighLevelPhase
    segment: int                  # index of the path segment being tracked
    progress: float               # 0..1 of the current maneuver's duration
    reference: list[float]        # q_d x, y
    tracking_error: float         # |q - q_d|, m
    orientation_error: float      # d_r of the odometry against the goal, rad
    rejected: int
    done: bool
    detail: str = ""

    def validate(self) -> None:
        super().validate()
        _finite("status", self.progress, self.tracking_error, self.orientation_error)
        _finite_seq("reference", self.reference)
        if len(self.reference) not in (0, 2):
            raise MessageError(f"reference has {len(self.reference)} values, expected 0 or 2")
        if not 0.0 <= self.progress <= 1.0:
            raise MessageError(f"progress out of range ({self.progress})")
        if self.tracking_error < 0 or not 0.0 <= self.orientation_error <= 3.2:
            raise MessageError(f"error out of range ({self.tracking_error}, {self.orientation_error})")
        if self.segment < 0 or self.rejected < 0:
            raise MessageError("negative segment or counter")
        if len(self.detail) > 4096:
            raise MessageError(f"detail too long ({len(self.detail)} characters)")


class ArmDescriptionMsg(Message, frozen=True, tag="ArmDescription/1"):
    """The arm as its robot process describes it, so that the services build their kinematics from the robot
    they are driving instead of assuming one: the URDF text of the chain (kinematics only: meshes, if any,
    are not needed), the link the plate is mounted on, the plate frame in that link (``ee_from_plate``), the
    arm's base in the world (``world_from_base``), both 4x4 row-major; the nominal plate centre in the world
    (where the servo holds it), the posture the servo starts from and pulls its nullspace towards, and the
    joint limits the driver enforces (which may be a datasheet's rather than the URDF's)."""

    robot: str                     # what is behind the driver, for logs ("pybullet: KUKA LBR iiwa 7", ...)
    urdf: str
    ee_link: str
    ee_from_plate: list[float]
    world_from_base: list[float]
    plate_center: list[float]
    home_position: list[float]
    joint_names: list[str]
    position_lower: list[float]
    position_upper: list[float]
    velocity_limit: list[float]
    effort_limit: list[float]

    def validate(self) -> None:
        super().validate()
        if not self.urdf.lstrip().startswith("<") or len(self.urdf) > 15_000:
            raise MessageError("urdf is not URDF text, or longer than 15 000 characters (kinematics only: "
                               "ballplate_common.arm.kinematic_urdf)")
        if not self.ee_link or len(self.robot) > 256:
            raise MessageError("ee_link is empty, or robot longer than 256 characters")
        _finite_seq("ee_from_plate", self.ee_from_plate, 16)
        _finite_seq("world_from_base", self.world_from_base, 16)
        _finite_seq("plate_center", self.plate_center, 3)
        n = len(self.joint_names)
        if not 1 <= n <= 32:
            raise MessageError(f"joint count out of range ({n})")
        _finite_seq("home_position", self.home_position, n)
        for name in ("position_lower", "position_upper", "velocity_limit", "effort_limit"):
            _finite_seq(name, getattr(self, name), n)   # a continuous joint: its software range, finite
        if any(lo > hi for lo, hi in zip(self.position_lower, self.position_upper)):
            raise MessageError("a joint's lower position limit is above its upper")
        if any(not v > 0 for v in self.velocity_limit):
            raise MessageError("velocity limits must be positive")


MsgT = TypeVar("MsgT", bound=Message)

ALL_MESSAGES: tuple[type[Message], ...] = (
    ClockTick, ClockAck, LifecycleState, NodeStatus, JointState, JointCommand, StereoCalibrationMsg, StereoImagePair,
    GroundTruth, PlateSetpoint, ServoStatus, BallEstimate, HighLevelStatus, ArmDescriptionMsg,
)

_encoder = msgspec.msgpack.Encoder()
_decoders: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def decode(schema: type[MsgT], payload: bytes | bytearray | memoryview) -> MsgT:
    """Decode and validate ``payload`` as ``schema``; raise :class:`MessageError` with a one-line reason."""
    dec = _decoders.get(schema)
    if dec is None:
        dec = _decoders[schema] = msgspec.msgpack.Decoder(schema)
    try:
        msg = dec.decode(payload)
    except msgspec.DecodeError as exc:  # ValidationError is a DecodeError
        raise MessageError(f"not a {schema.schema_name()}: {str(exc).splitlines()[0][:200]}") from None
    msg.validate()
    return msg
