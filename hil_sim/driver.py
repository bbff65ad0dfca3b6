"""The driver contract: what a robot (simulated or real) offers the robot process, whatever is behind it.

Modelled on ros2_control's ``SystemInterface`` (lifecycle states and transitions, state and command
interfaces, ``read()``/``write()``) and Drake's ``ManipulationStation``/``HardwareStationInterface`` (the
same ports in simulation and on hardware). The robot process (:mod:`hil_sim.robot_process`) only talks to
:class:`RobotDriver`; a hardware driver for a real arm and stereo head implements the same class and plugs
in unchanged (docs/DRIVERS.md). The simulated drivers share :class:`hil_sim.simulated.SimulatedDriver`;
:mod:`hil_sim.driver_loader` turns a driver's name or ``module:Class`` path into its class.

Lifecycle (``messages.LifecycleStateName``)::

    unconfigured --configure--> inactive --activate--> active
    unconfigured <--cleanup---- inactive <-deactivate-- active
    unconfigured | inactive | active --shutdown--> finalized
    a failing transition or interface call --> error --on_error--> unconfigured (recovered) | finalized

Anything else raises :class:`LifecycleError` and leaves the state unchanged.

Safety is in this base class, not in each driver: :meth:`RobotDriver.write` refuses malformed commands
(:class:`CommandError`), clamps position targets into the joint limits and velocity feed-forward to the
velocity limits, and rate-limits the target so that it never moves faster than the velocity limits; when
commands stop arriving for ``command_timeout`` of driver time it :meth:`holds <RobotDriver.hold>` the last
safe target with zero velocity, as a braking real arm would.
"""
from __future__ import annotations

import abc
import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballplate_common import messages as msgs
from ballplate_common.camera import StereoCalibration
from ballplate_common.config import ConfigError, config_from_dict  # noqa: F401  (re-exported)
from ballplate_common.kinematics import JointLimits
from ballplate_common.messages import LifecycleStateName

log = logging.getLogger("hil_sim.driver")

FloatArray = NDArray[np.float64]


# ----------------------------------------------------------------------------------------- errors
class LifecycleError(RuntimeError):
    """A transition that is not legal from the current state, or an interface used in the wrong state."""


class CommandError(ValueError):
    """A command the driver refuses (wrong size, not finite): nothing of it is executed."""


class DriverError(RuntimeError):
    """A failure inside the driver; the driver is now in the ``error`` state."""


# ConfigError and config_from_dict live in ballplate_common.config (one of each for every process); drivers
# and tests import them from here too (imported above)


@dataclass(frozen=True)
class DriverConfig:
    """Settings every driver understands. Times are driver time (simulated time for simulated drivers)."""

    seed: int = 0
    control_period: float = 0.005          # s between write() calls the driver expects (the 200 Hz servo)
    command_timeout: float = 0.05          # s without write() -> hold()
    position_margin: float = 0.01          # rad kept inside the URDF position limits when clamping
    images: bool = True                    # False: capture() always returns None (no renderer needed)
    frame_period: float = 0.02             # s between stereo frames (50 Hz)
    image_noise_sigma: float = 2.0         # gray levels of sensor noise
    ball_start: tuple[float, float] = (0.0, 0.0)      # m, plate frame, at rest (simulated drivers)
    initial_tilt: tuple[float, float] = (0.0, 0.0)    # rad (roll, pitch) of the plate at t=0 (simulated)
    ball_orientation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    """ball body -> plate at t=0, 3x3 row-major (identity: the body frame is the plate frame at t=0)"""
    ball_pattern: str = "axes"
    """the rendered ball's dots (hil_sim.renderer.Appearance.marker_pattern): "axes" six alike (the plain ball),
    "coded" the marked ball whose orientation the vision can read"""
    realism: dict[str, float] = dataclasses.field(default_factory=dict)
    """the true world's imperfections (keys of ballplate_common.realism.KEYS; a missing key takes its ideal
    default); simulated drivers apply them, a hardware driver has the real ones"""

    def __post_init__(self) -> None:
        for name in ("control_period", "command_timeout", "frame_period"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive (got {v})")
        if not 0 <= self.position_margin < 0.5:
            raise ValueError(f"position_margin must be in [0, 0.5) rad (got {self.position_margin})")
        if self.image_noise_sigma < 0:
            raise ValueError("image_noise_sigma must be >= 0")
        if self.ball_pattern not in ("axes", "coded"):
            raise ValueError(f"ball_pattern must be 'axes' or 'coded' (got {self.ball_pattern!r})")
        from ballplate_common.realism import KEYS, RealismError

        for k, v in self.realism.items():
            if k not in KEYS:
                raise ValueError(f"realism: unknown key {k!r}")
            try:
                KEYS[k].check(v)
            except RealismError as exc:
                raise ValueError(f"realism: {exc}") from None
        R0 = np.array(self.ball_orientation, float)
        if R0.shape != (9,) or not np.allclose(R0.reshape(3, 3) @ R0.reshape(3, 3).T, np.eye(3), atol=1e-6) \
                or np.linalg.det(R0.reshape(3, 3)) < 0:
            raise ValueError("ball_orientation must be a 3x3 rotation matrix, 9 values row-major")

    def imperfection(self, key: str) -> float:
        """The true world's value of one realism key (its ideal default when not set)."""
        from ballplate_common.realism import KEYS

        return float(self.realism.get(key, KEYS[key].default))

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "DriverConfig":
        return config_from_dict(cls, data)


# ----------------------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class JointStateSample:
    stamp: float
    names: tuple[str, ...]
    position: FloatArray
    velocity: FloatArray
    effort: FloatArray

    def to_msg(self, seq: int = 0) -> msgs.JointState:
        return msgs.JointState(stamp=self.stamp, seq=seq, name=list(self.names),
                               position=[float(v) for v in self.position],
                               velocity=[float(v) for v in self.velocity],
                               effort=[float(v) for v in self.effort])


@dataclass(frozen=True)
class StereoFrame:
    """A synchronized mono8 pair; ``stamp`` is the capture time on the driver's clock."""

    stamp: float
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]

    def to_msg(self, seq: int = 0) -> msgs.StereoImagePair:
        h, w = self.left.shape
        return msgs.StereoImagePair(stamp=self.stamp, seq=seq, width=w, height=h,
                                    left=np.ascontiguousarray(self.left).tobytes(),
                                    right=np.ascontiguousarray(self.right).tobytes())


@dataclass(frozen=True)
class GroundTruthSample:
    """Simulation only: the true ball pose in the plate frame (body frame = plate frame at t=0)."""

    stamp: float
    position: FloatArray            # x, y, z of the ball centre, plate frame (z ~ rho on the plate)
    quaternion: FloatArray          # w, x, y, z, ball body -> plate
    plate_roll: float
    plate_pitch: float
    world_from_plate: FloatArray    # 4x4
    ball_world: FloatArray          # ball centre, world

    def to_msg(self, seq: int = 0, stamp: float | None = None) -> msgs.GroundTruth:
        """``stamp``: the bus clock's time of the sample (realtime: monotonic); ``sim_time`` is always ours."""
        return msgs.GroundTruth(stamp=self.stamp if stamp is None else stamp, seq=seq,
                                position=[float(v) for v in self.position],
                                quaternion=[float(v) for v in self.quaternion],
                                plate_roll=float(self.plate_roll), plate_pitch=float(self.plate_pitch),
                                sim_time=float(self.stamp))


@dataclass(frozen=True)
class CommandResult:
    """What :meth:`RobotDriver.write` did with a command."""

    position: FloatArray        # the target actually applied
    velocity: FloatArray        # the velocity feed-forward actually applied
    clamped: bool               # some value was beyond a limit and was clamped
    detail: str = ""


# ----------------------------------------------------------------------------------------- the contract
_TRANSITIONS: dict[str, tuple[tuple[str, ...], str]] = {
    # transition: (legal from, resting state on success)
    "configure": (("unconfigured",), "inactive"),
    "cleanup": (("inactive",), "unconfigured"),
    "activate": (("inactive",), "active"),
    "deactivate": (("active",), "inactive"),
    "shutdown": (("unconfigured", "inactive", "active"), "finalized"),
}

CONFIGURED_STATES = ("inactive", "active")
"""The states in which the state interfaces (now, read, capture, ...) work."""


class RobotDriver(abc.ABC):
    """Abstract robot: lifecycle + state interfaces (joint state, stereo frames, calibration, clock) +
    command interface (joint position targets with velocity feed-forward).

    Subclasses implement the ``_on_*`` hooks and the ``_read``/``_capture``/... primitives; the public
    methods here enforce the lifecycle, the limits and the hold behaviour, identically for every driver.
    """

    name: str = "robot"
    simulated: bool = False       # True: time advances only through step() (lockstep-capable)
    config_class: type[DriverConfig] = DriverConfig   # what RobotProcessConfig.driver_config is parsed into

    def __init__(self, config: DriverConfig):
        self.config = config
        self._state: LifecycleStateName = "unconfigured"
        self._detail = ""
        self.listeners: list[Callable[[LifecycleStateName, str], None]] = []
        self.clamp_count = 0          # commands that had some value clamped
        self.refused_count = 0        # commands refused (CommandError)
        self.hold_count = 0           # times the driver fell back to hold()
        self._cmd_q: FloatArray | None = None
        self._cmd_v: FloatArray | None = None
        self._cmd_t = 0.0
        self._holding = True

    # ------------------------------------------------------------------ lifecycle
    @property
    def state(self) -> LifecycleStateName:
        return self._state

    @property
    def state_detail(self) -> str:
        return self._detail

    def lifecycle_msg(self, stamp: float, node: str | None = None, seq: int = 0) -> msgs.LifecycleState:
        return msgs.LifecycleState(stamp=max(0.0, stamp), seq=seq, node=node or self.name, state=self._state,
                                   detail=self._detail[:200])

    def _set_state(self, state: LifecycleStateName, detail: str = "") -> None:
        if state == self._state and detail == self._detail:
            return
        self._state, self._detail = state, detail
        for cb in list(self.listeners):
            cb(state, detail)

    def _fail(self, what: str, exc: BaseException) -> DriverError:
        reason = f"{what} failed: {type(exc).__name__}: {exc}"
        log.error("driver %s: %s", self.name, reason)
        self._set_state("error", reason)
        return DriverError(reason)

    def _transition(self, name: str, hooks: tuple[Callable[[], None], ...]) -> None:
        legal, target = _TRANSITIONS[name]
        if self._state not in legal:
            raise LifecycleError(f"{name}() is not legal in state {self._state!r} (legal from: {', '.join(legal)})")
        try:
            for hook in hooks:
                hook()
        except Exception as exc:
            raise self._fail(name, exc) from exc
        self._set_state(target)  # type: ignore[arg-type]

    def configure(self) -> None:
        """Load the model / connect to the hardware; afterwards the state interfaces work (brakes on)."""
        self._transition("configure", (self._on_configure, self._reset_hold))

    def cleanup(self) -> None:
        self._transition("cleanup", (self._on_cleanup,))

    def activate(self) -> None:
        """Start accepting commands: the target starts at the measured posture (no jump on activation)."""
        self._transition("activate", (self._on_activate, self._reset_hold))

    def deactivate(self) -> None:
        """Stop accepting commands and hold (brake) where the arm is."""
        self._transition("deactivate", (self.hold, self._on_deactivate))

    def shutdown(self) -> None:
        hooks: tuple[Callable[[], None], ...] = (self._on_shutdown,)
        if self._state == "active":
            hooks = (self.hold, self._on_deactivate, self._on_shutdown)
        self._transition("shutdown", hooks)

    def on_error(self) -> bool:
        """Error processing (ros2_control ``on_error``): True if the driver recovered to ``unconfigured``,
        False if it could not and is ``finalized``."""
        if self._state != "error":
            raise LifecycleError(f"on_error() is only legal in state 'error' (state is {self._state!r})")
        try:
            ok = bool(self._on_error(self._detail))
        except Exception as exc:  # a failing recovery finalizes
            log.error("driver %s: on_error failed: %s", self.name, exc)
            ok = False
        self._set_state("unconfigured" if ok else "finalized")
        return ok

    def _require(self, what: str, states: tuple[str, ...]) -> None:
        if self._state not in states:
            raise LifecycleError(f"{what} needs state {' or '.join(states)} (state is {self._state!r})")

    # hooks: raise to fail the transition
    @abc.abstractmethod
    def _on_configure(self) -> None: ...

    def _on_cleanup(self) -> None:
        pass

    def _on_activate(self) -> None:
        pass

    def _on_deactivate(self) -> None:
        pass

    def _on_shutdown(self) -> None:
        pass

    def _on_error(self, reason: str) -> bool:
        """Release what the failed driver holds; True if it may be configured again."""
        return True

    # ------------------------------------------------------------------ description
    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]: ...

    @property
    @abc.abstractmethod
    def limits(self) -> JointLimits: ...

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    # ------------------------------------------------------------------ state interfaces
    def now(self) -> float:
        """The driver's clock, s: simulated time, or the hardware's monotonic clock. Every stamp uses it."""
        self._require("now()", CONFIGURED_STATES)
        return self._now()

    def read(self) -> JointStateSample:
        """Measured joint positions, velocities, efforts at :meth:`now`."""
        self._require("read()", CONFIGURED_STATES)
        try:
            return self._read()
        except Exception as exc:
            raise self._fail("read()", exc) from exc

    def capture(self) -> StereoFrame | None:
        """The newest stereo pair captured since the last call (stamped at its capture time), or None."""
        self._require("capture()", CONFIGURED_STATES)
        if not self.config.images:
            return None
        try:
            return self._capture()
        except Exception as exc:
            raise self._fail("capture()", exc) from exc

    def calibration(self) -> StereoCalibration:
        self._require("calibration()", CONFIGURED_STATES)
        return self._calibration()

    def arm_description(self) -> msgs.ArmDescriptionMsg | None:
        """The arm as the services should model it (its URDF chain, base, the plate on it, home posture and
        the limits this driver enforces); the robot process serves it, and the servo and the high level build
        their kinematics from it (``arm_source: "robot"``). None: this driver cannot describe its arm, and
        the services need ``arm_source: "station"``."""
        self._require("arm_description()", CONFIGURED_STATES)
        try:
            return self._arm_description()
        except Exception as exc:
            raise self._fail("arm_description()", exc) from exc

    def _arm_description(self) -> msgs.ArmDescriptionMsg | None:
        return None

    @property
    def has_ground_truth(self) -> bool:
        """:meth:`ground_truth` gives samples (a simulated world, or a hardware arm in a simulated cell): the
        robot process then writes ground_truth.csv, from which a run is judged."""
        return self.simulated

    def ground_truth(self) -> GroundTruthSample | None:
        """Simulation only: the true ball pose. Hardware returns None."""
        self._require("ground_truth()", CONFIGURED_STATES)
        return None

    @abc.abstractmethod
    def _now(self) -> float: ...

    @abc.abstractmethod
    def _read(self) -> JointStateSample: ...

    @abc.abstractmethod
    def _capture(self) -> StereoFrame | None: ...

    @abc.abstractmethod
    def _calibration(self) -> StereoCalibration: ...

    # ------------------------------------------------------------------ command interface
    def write(self, position: Any, velocity: Any | None = None) -> CommandResult:
        """Command joint position targets (rad) with velocity feed-forward (rad/s).

        Refused (``CommandError``, nothing executed): wrong length, non-finite values. Clamped: targets
        beyond the position limits (less ``position_margin``), feed-forward beyond the velocity limits, and
        a target further from the last applied one than the velocity limits allow in the time since.
        """
        self._require("write()", ("active",))
        n = self.dof
        try:
            q = np.array(position, dtype=float).reshape(-1)
            v = np.zeros(n) if velocity is None else np.array(velocity, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            self.refused_count += 1
            raise CommandError(f"command not numeric: {exc}") from None
        if q.shape != (n,) or v.shape != (n,):
            self.refused_count += 1
            raise CommandError(f"command has {q.size} positions / {v.size} velocities, expected {n}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            self.refused_count += 1
            raise CommandError("command contains non-finite values")
        lim = self.limits
        m = self.config.position_margin
        lo, hi, vmax = lim.lower + m, lim.upper - m, lim.velocity
        t = self._now()
        notes = []
        qc = np.clip(q, lo, hi)
        if np.any(qc != q):
            notes.append("position limit")
        vc = np.clip(v, -vmax, vmax)
        if np.any(vc != v):
            notes.append("velocity limit")
        # Rate limit against the target currently applied (the hold target or the extrapolated command).
        q_prev, _ = self.target_at(t)
        dt = min(max(t - self._cmd_t, 0.0), self.config.control_period) if not self._holding \
            else self.config.control_period
        step = vmax * dt
        qr = np.clip(qc, q_prev - step, q_prev + step)
        if np.any(qr != qc):
            notes.append("target rate")
        if notes:
            self.clamp_count += 1
        self._cmd_q, self._cmd_v, self._cmd_t, self._holding = qr, vc, t, False
        try:
            self._on_write(qr, vc)
        except Exception as exc:
            raise self._fail("write()", exc) from exc
        return CommandResult(qr.copy(), vc.copy(), bool(notes), ", ".join(notes))

    def hold(self) -> None:
        """Hold the current (safe) target with zero velocity: what the arm does when commands stop."""
        self._require("hold()", CONFIGURED_STATES)
        if self._cmd_q is None:
            self._reset_hold()
            return
        if not self._holding:
            q, _ = self.target_at(self._now())
            self._cmd_q, self._cmd_v, self._holding = q, np.zeros(self.dof), True
            self.hold_count += 1
            try:
                self._on_hold(q)
            except Exception as exc:
                raise self._fail("hold()", exc) from exc

    @property
    def holding(self) -> bool:
        return self._holding

    def target_at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """The joint target applied at driver time ``t``: the last command extrapolated with its velocity
        feed-forward for at most one control period (first-order hold), clipped into the limits; or the
        hold target with zero velocity."""
        assert self._cmd_q is not None and self._cmd_v is not None
        if self._holding:
            return self._cmd_q, self._cmd_v
        s = min(max(t - self._cmd_t, 0.0), self.config.control_period)
        m, lim = self.config.position_margin, self.limits
        # np.clip's values at half its per-call cost: simulated drivers call this every physics step
        q = np.minimum(np.maximum(self._cmd_q + self._cmd_v * s, lim.lower + m), lim.upper - m)
        return q, self._cmd_v

    def check_watchdog(self) -> bool:
        """Hold if no command arrived for ``command_timeout``; True if holding (drivers call it per step)."""
        if not self._holding and self._now() - self._cmd_t > self.config.command_timeout + 1e-9:
            log.info("driver %s: no command for %.3f s, holding", self.name, self._now() - self._cmd_t)
            self.hold()
        return self._holding

    def _reset_hold(self) -> None:
        """Target := measured posture, zero velocity (on configure and activate: no jump)."""
        q = np.clip(self._measured_position(), self.limits.lower, self.limits.upper)
        self._cmd_q, self._cmd_v, self._holding = q, np.zeros(self.dof), True
        self._cmd_t = self._now()
        self._on_hold(q)

    @abc.abstractmethod
    def _measured_position(self) -> FloatArray: ...

    def _on_write(self, q: FloatArray, v: FloatArray) -> None:
        """Send the (already clamped) command to the hardware. Simulated drivers read :meth:`target_at`."""

    def _on_hold(self, q: FloatArray) -> None:
        """Tell the hardware to hold ``q`` (brake). Simulated drivers read :meth:`target_at`."""

    # ------------------------------------------------------------------ time
    def step(self, dt: float) -> None:
        """Advance a simulated driver by ``dt`` (a multiple of its physics step). Hardware: not supported."""
        self._require("step()", CONFIGURED_STATES)
        if not self.simulated:
            raise LifecycleError(f"{type(self).__name__} runs on its own clock: step() is for simulated drivers")
        try:
            self._step(dt)
        except Exception as exc:
            raise self._fail("step()", exc) from exc

    def _step(self, dt: float) -> None:
        raise NotImplementedError

    def period_times(self, n: int, dt: float) -> list[float]:
        """Simulated drivers: the clock at the next ``n`` steps of ``dt`` from now (``now()`` first), exactly as
        :meth:`now` will read then (a lockstep exchange announces them). The default adds ``dt``."""
        t = self.now()
        return [t + i * dt for i in range(n)]

    def next_capture_time(self) -> float | None:
        """Simulated drivers: the driver time of the next stereo pair after the current one (``math.inf``: no
        images); None when the driver cannot say (every lockstep period is then an exchange)."""
        return None
