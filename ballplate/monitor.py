"""What the launcher knows of a running stack, from the bus: liveliness, lifecycle, status, ground truth."""
from __future__ import annotations

import collections
import logging
import threading
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_common.params import DEFAULT_PARAMS as PARAMS
from ballplate_common.rotations import geodesic_distance

from ballplate_runtime.bus import Event, Node

log = logging.getLogger("ballplate.launcher")


# ------------------------------------------------------------------------------------------- bus watching
class Monitor:
    """What the launcher knows of the running stack, fed by Zenoh callbacks (thread-safe)."""

    def __init__(self, goal: Sequence[float] | None = None, goal_rotation: Sequence[float] | None = None) -> None:
        self._lock = threading.Lock()
        # the goal, for the true errors beside the believed ones (progress line)
        self.goal = None if goal is None else np.asarray(goal, float).reshape(2)
        self.goal_R = None if goal_rotation is None else np.asarray(goal_rotation, float).reshape(3, 3)
        # the latest second of ground truth (simulated time, message): the truth at a status's own time
        self.truth: collections.deque[tuple[float, msgs.GroundTruth]] = collections.deque(maxlen=250)
        self.alive: set[str] = set()
        self.ever_alive: set[str] = set()
        self.status: msgs.HighLevelStatus | None = None
        # the statuses by simulated time: a run is judged on the high level's status at its end, not on the
        # last that came in while the stack was being stopped (which depends on how fast that went)
        self.status_history: collections.deque[tuple[float, msgs.HighLevelStatus]] = collections.deque(maxlen=3000)
        # every phase the high level reported -> the simulated time it first did
        self._phase_first_seen: dict[str, float] = {}
        self.hl_stopped: tuple[float, str] | None = None  # (simulated time, why) the high level first stopped
        self.servo: msgs.ServoStatus | None = None
        self.lifecycle: dict[str, msgs.LifecycleState] = {}
        # Times here are the simulated driver's (``t`` of ground_truth.csv): the ground truth's sim_time. Other
        # stamps are the bus clock (realtime: the monotonic clock), mapped through the latest ground truth.
        self.first_stamp: float | None = None
        self.last_stamp: float | None = None
        self._gt_clock: tuple[float, float] | None = None   # (bus stamp, simulated time) of the latest ground truth
        self.done_at: float | None = None
        self.off_plate_at: float | None = None   # the ball fell: its centre beyond the plate edge or below the top
        self.events: list[dict[str, Any]] = []
        self._event_counts: dict[str, int] = {}
        self.stopping = False          # set while the launcher stops the stack: departures are expected then
        self._watchdog = False

    def attach(self, node: Node) -> None:
        self.node = node
        node.subscribe(keys.HIGHLEVEL_STATUS, self._on)
        node.subscribe(keys.SERVO_STATUS, self._on)
        node.subscribe(keys.GROUND_TRUTH, self._on)
        node.subscribe(keys.NODE_LIFECYCLE, self._on, wildcard=True)   # the robot's too (robot/lifecycle repeats it)
        node.watch_liveliness(keys.NODE_ALIVE, self._on_alive)

    MAX_EVENTS_PER_KIND = 200   # a flapping phase must not bloat report.json

    def _event(self, kind: str, detail: str) -> None:
        n = self._event_counts.get(kind, 0) + 1
        self._event_counts[kind] = n
        if n <= self.MAX_EVENTS_PER_KIND:
            self.events.append({"t": self.last_stamp, "kind": kind, "detail": detail})
        elif n == self.MAX_EVENTS_PER_KIND + 1:
            self.events.append({"t": self.last_stamp, "kind": kind, "detail": "(further events of this kind omitted)"})

    def _on_alive(self, ev: Event) -> None:
        name = ev.key.rsplit("/", 1)[-1]
        with self._lock:
            if ev.msg:
                self.alive.add(name)
                self.ever_alive.add(name)
            elif name in self.alive:
                self.alive.discard(name)
                if not self.stopping:
                    self._event("node_lost", f"{name} left the bus")

    def _on(self, ev: Event) -> None:
        m = ev.msg
        with self._lock:
            if isinstance(m, msgs.GroundTruth):
                t = m.driver_time
                if self.first_stamp is None:
                    self.first_stamp = t
                self.last_stamp = t
                self._gt_clock = (m.stamp, t)
                self.truth.append((t, m))
                x, y, z = m.position
                if self.off_plate_at is None and (max(abs(x), abs(y)) > PARAMS.plate_half or z < PARAMS.rho / 2):
                    self.off_plate_at = t
                    self._event("ball_off_plate", f"ball left the plate at ({x:.3f}, {y:.3f}, {z:.3f}) m")
            elif isinstance(m, msgs.HighLevelStatus):
                if self.status is None or self.status.phase != m.phase:
                    self._event("phase", m.phase + (f": {m.detail}" if m.detail else ""))
                self.status = m
                t_status = self.sim_time(m.stamp)
                self.status_history.append((t_status, m))
                self._phase_first_seen.setdefault(m.phase, t_status)
                if m.phase == "stopped" and self.hl_stopped is None:
                    self.hl_stopped = (t_status, m.detail)
                if m.done and self.done_at is None:
                    self.done_at = t_status
                    self._event("done", "high level reports the maneuver finished")
            elif isinstance(m, msgs.ServoStatus):
                if m.watchdog_tripped and not self._watchdog:
                    self._event("watchdog", f"servo watchdog tripped ({m.mode})")
                self._watchdog = m.watchdog_tripped
                self.servo = m
            elif isinstance(m, msgs.LifecycleState):
                prev = self.lifecycle.get(m.node)
                if prev is None or prev.state != m.state:
                    self._event("lifecycle", f"{m.node} {m.state}" + (f": {m.detail}" if m.detail else ""))
                self.lifecycle[m.node] = m

    def sim_time(self, stamp: float) -> float:
        """A bus stamp as simulated time (identity in lockstep; realtime: through the latest ground truth)."""
        if self._gt_clock is None:
            return stamp
        bus, sim = self._gt_clock
        return max(0.0, sim + (stamp - bus))

    @property
    def phases_seen(self) -> set[str]:
        """Every phase the high level reported."""
        with self._lock:
            return set(self._phase_first_seen)

    @property
    def acquired(self) -> bool:
        """The high level got past acquiring the ball (planned, tracked, or stopped after that)."""
        return bool(self.phases_seen - {"acquiring"})

    def status_at(self, t: float | None) -> tuple[msgs.HighLevelStatus | None, bool]:
        """(the high level's latest status stamped at or before simulated time ``t``, whether it had got past
        acquiring by then). ``t`` None: the latest status and ``acquired``. Statuses stamped after ``t`` (frames
        the high level processed while the run was being stopped) do not count: the verdict of a lockstep run
        must not depend on how fast the stack stopped."""
        if t is None:
            return self.status, self.acquired
        with self._lock:
            last = None
            for ts, m in self.status_history:
                if ts <= t + 1e-9:
                    last = m
            acquired = any(p != "acquiring" and ts <= t + 1e-9 for p, ts in self._phase_first_seen.items())
            return last, acquired

    def true_errors(self, reference: Sequence[float] | None, stamp: float | None = None
                    ) -> tuple[float | None, float | None]:
        """(distance of the true ball from ``reference``, true d_r to the goal orientation) from the ground truth
        at bus time ``stamp`` (the latest one at or before it; None: the latest); None where unknown."""
        with self._lock:
            if not self.truth:
                return None, None
            gt = self.truth[-1][1]
            if stamp is not None:
                t = self.sim_time(stamp)
                for ts, m in reversed(self.truth):
                    gt = m
                    if ts <= t + 1e-9:
                        break
        pos = None
        if reference is not None and len(reference) == 2:
            pos = float(np.hypot(gt.position[0] - reference[0], gt.position[1] - reference[1]))
        d_r = None
        if self.goal_R is not None:
            w, x, y, z = gt.quaternion
            d_r = float(geodesic_distance(Rotation.from_quat([x, y, z, w]).as_matrix(), self.goal_R))
        return pos, d_r

    def alive_nodes(self) -> set[str]:
        with self._lock:
            return set(self.alive)

    @property
    def elapsed(self) -> float:
        """Simulated (bus-clock) seconds since the first ground-truth sample."""
        with self._lock:
            if self.first_stamp is None or self.last_stamp is None:
                return 0.0
            return self.last_stamp - self.first_stamp

    def lifecycle_error(self) -> msgs.LifecycleState | None:
        with self._lock:
            for s in self.lifecycle.values():
                if s.state == "error":
                    return s
        return None

    def counters(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = {}
            if self.status is not None:
                out["high-level"] = {"rejected": self.status.rejected}
            if self.servo is not None:
                out["servo"] = {"rejected": self.servo.rejected, "clamped": self.servo.clamped}
        out["launcher"] = {"rejected": self.node.rejections.as_dict()} if hasattr(self, "node") else {}
        return out
