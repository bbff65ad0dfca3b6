"""The high level's run state: what a restarted process needs to continue where a killed one stopped, in one
object that turns itself into plain JSON and back (:mod:`.checkpoint` writes that atomically).

Each field is one key of checkpoint.json, converted by its :class:`Codec` (a plain JSON value needs none):
a field added here is checkpointed, there is no list of keys to keep in step with it. A key missing from an
older checkpoint leaves its field at the fresh start's value.
"""
from __future__ import annotations

from dataclasses import Field, dataclass, field, fields
from typing import Any, Callable

import numpy as np

from ballplate_common import messages as msgs
from ballplate_common.control import IPBC, PID
from ballplate_common.trajectory import TrajectoryLimits

from .checkpoint import CheckpointError
from .estimator import BallEstimator
from .fusion import FusedOrientation
from .maneuver import Maneuver
from .odometry import OrientationOdometry


@dataclass(frozen=True)
class Rebuild:
    """What restoring takes from the config, not the checkpoint: a maneuver's time law is rebuilt from its
    waypoints with the configured limits (regulation's: the configured goal)."""

    goal: np.ndarray
    limits: TrajectoryLimits


@dataclass(frozen=True)
class Codec:
    """How one field becomes plain JSON and back. ``load(value, now, rebuild)`` gets the saved value, the field's
    value now (an object built from the config is restored in place) and :class:`Rebuild`."""

    dump: Callable[[Any], Any]
    load: Callable[[Any, Any, Rebuild], Any]


def _same(value: Any) -> Any:
    return value


def _optional(convert: Callable[[Any], Any]) -> Callable[[Any, Any, Rebuild], Any]:
    return lambda d, now, rebuild: None if d is None else convert(d)


PLAIN = Codec(_same, lambda d, now, rebuild: d)                   # str, dict: as saved
INT = Codec(_same, lambda d, now, rebuild: int(d))
BOOL = Codec(_same, lambda d, now, rebuild: bool(d))
TIME = Codec(_same, _optional(float))                            # a stamp, or None
PAIR = Codec(list, lambda d, now, rebuild: (float(d[0]), float(d[1])))
POINT = Codec(lambda v: None if v is None else [float(x) for x in v],
              _optional(lambda d: np.asarray(d, float).reshape(2)))
MANEUVER = Codec(lambda v: None if v is None else v.to_dict(),
                 lambda d, now, rebuild: None if d is None else Maneuver.from_dict(d, rebuild.goal, rebuild.limits))
# the objects built from the config: the odometry is replaced by the saved one (of the configured kind), the
# controller and the estimator take their saved state in place
ODOMETRY = Codec(lambda v: v.to_dict(), lambda d, now, rebuild: type(now).from_dict(d))


def _controller_state(ctrl: IPBC | PID) -> dict[str, Any]:
    if isinstance(ctrl, IPBC):
        return {"kind": "ipbc", "zeta": [float(v) for v in ctrl.zeta]}
    return {"kind": "pid", "integral": [float(v) for v in ctrl.integral]}


def _restore_controller(d: dict[str, Any], ctrl: IPBC | PID, rebuild: Rebuild) -> IPBC | PID:
    """The configured controller with the saved integral state (another kind of controller: CheckpointError)."""
    if isinstance(ctrl, IPBC) and d.get("kind") == "ipbc":
        ctrl.reset(np.asarray(d["zeta"], float))
    elif isinstance(ctrl, PID) and d.get("kind") == "pid":
        ctrl.reset()
        ctrl._integral = np.asarray(d["integral"], float).reshape(2)   # PID has no public setter
    else:
        raise CheckpointError(f"checkpoint holds a {d.get('kind')} controller state")
    return ctrl


CONTROLLER = Codec(_controller_state, _restore_controller)


class EstimatorSlot:
    """The ball estimator, made when the stereo calibration comes; until then the saved state it is to start
    from (a resumed process can run frames, and checkpoint, before its calibration is in)."""

    def __init__(self) -> None:
        self.current: BallEstimator | None = None
        self.pending: dict[str, Any] | None = None

    def attach(self, estimator: BallEstimator) -> None:
        self.current = estimator
        if self.pending is not None:
            estimator.restore(self.pending)
            self.pending = None

    def to_dict(self) -> dict[str, Any] | None:
        return self.current.to_dict() if self.current is not None else self.pending

    def restore(self, d: dict[str, Any] | None) -> EstimatorSlot:
        self.pending = d
        if self.current is not None and d is not None:
            self.current.restore(d)
            self.pending = None
        return self


ESTIMATOR = Codec(lambda v: v.to_dict(), lambda d, now, rebuild: now.restore(d))


def _saved(codec: Codec = PLAIN, **kw: Any) -> Any:
    return field(metadata={"codec": codec}, **kw)


def _codec(f: Field[Any]) -> Codec:
    return f.metadata.get("codec", PLAIN)


@dataclass(kw_only=True, eq=False)
class HighLevelState:
    """Every field is checkpointed (in this order, under its name); times on the bus clock."""

    stamp: float | None = _saved(TIME, default=None)           # frame time of the last frame
    image_stamp: float | None = _saved(TIME, default=None)     # capture stamp of the last stereo pair used
    phase: msgs.HighLevelPhase = "acquiring"
    detail: str = ""
    command: bool = _saved(BOOL, default=True)                  # False: publish no setpoints (the servo took over)
    seq: int = _saved(INT, default=0)                           # of the last setpoint
    frames: int = _saved(INT, default=0)
    corrections: int = _saved(INT, default=0)
    acquire_streak: int = _saved(INT, default=0)                # frames the ball has been seen converged at rest
    settle_started: float | None = _saved(TIME, default=None)  # when the settling phase began
    settled_since: float | None = _saved(TIME, default=None)   # since when the settle criterion holds
    last_setpoint: tuple[float, float] = _saved(PAIR, default=(0.0, 0.0))
    last_allocation_saturated: bool = _saved(BOOL, default=False)
    estimator: EstimatorSlot = _saved(ESTIMATOR, default_factory=EstimatorSlot)
    odometry: OrientationOdometry | FusedOrientation = _saved(ODOMETRY)
    maneuver: Maneuver | None = _saved(MANEUVER, default=None)
    plan_record: dict[str, Any] | None = None                   # plan.json's content
    controller: IPBC | PID = _saved(CONTROLLER)
    hold_point: np.ndarray | None = _saved(POINT, default=None)   # stopped: where the ball is held (None: level)
    refused: str | None = None                                   # why the main plan was refused (an error state)

    def to_dict(self) -> dict[str, Any]:
        """The checkpoint's content: plain JSON values."""
        return {f.name: _codec(f).dump(getattr(self, f.name)) for f in fields(self)}

    def restore(self, d: dict[str, Any], rebuild: Rebuild) -> None:
        """Take back what :meth:`to_dict` saved (CheckpointError: a state this configuration cannot continue)."""
        for f in fields(self):
            if f.name in d:
                setattr(self, f.name, _codec(f).load(d[f.name], getattr(self, f.name), rebuild))


class StateView:
    """A run-state field read as an attribute of :class:`~.core.HighLevel` (``hl.phase``); it is written only through
    ``hl.state``, so that the checkpointed state has one home."""

    def __init__(self, name: str | None = None):
        self.name = name

    def __set_name__(self, owner: type, attr: str) -> None:
        self.name = self.name or attr

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        return self if obj is None else getattr(obj.state, self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self.name} is run state: set it on HighLevel.state")
