"""The 200 Hz joint servo: plate setpoints in, joint commands out (the paper's 5 ms low-level computer).

Per tick: take the newest valid setpoint that may be used now, extrapolate it briefly with its rate
feed-forward, clamp the tilt and limit its rate and angular acceleration, solve the IK for that plate orientation with the plate centre
fixed (warm-started from the last solution, nullspace towards the home posture), enforce joint position and
velocity limits, and command joint positions with a velocity feed-forward. A watchdog levels the plate
smoothly and holds it when the high level falls silent.

:class:`ServoCore` is the logic without a bus (unit-testable); :func:`run` puts it on Zenoh, either as a
lockstep participant (a step per control period of each ``ClockTick`` it works at: one for a per-period tick, the
exchange's periods for a frame exchange's ``act`` tick) or on its own absolute-deadline timer (realtime).
"""
from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ballplate_runtime.arm_source import ArmSourceError, arm_setup
from ballplate_runtime.bus import ROUTER, Node, service_node
from ballplate_runtime.timing_log import TimingLog
from ballplate_runtime.lockstep import LockstepParticipant
from ballplate_runtime.status import LatchedStatus
from ballplate_runtime.realtime import apply_scheduling, end_gc, gc_step, pace_gc
from ballplate_runtime.tick_guard import TickGuard
from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_common.arm import ArmSetup
from ballplate_common.kinematics import ArmModel
from ballplate_common.plate import roll_pitch, rot_y

from .config import ServoConfig

log = logging.getLogger("ballplate.servo")


@dataclass
class _Pending:
    msg: msgs.PlateSetpoint
    available: float   # time from which it may be used: its stamp (lockstep) or its arrival (realtime)


class ServoCore:
    """Servo logic, bus-free. Feed it setpoints and joint states; call :meth:`step` once per control period.

    Time is the bus clock (simulated seconds in lockstep, the monotonic clock in realtime). Determinism in
    lockstep: a setpoint is usable at tick ``t`` only if it is stamped strictly before ``t`` (the high level's
    output for ``t`` itself races with our processing of ``t``), so the same inputs give the same commands
    whatever the arrival order.
    """

    def __init__(self, config: ServoConfig, arm: ArmModel | None = None, setup: ArmSetup | None = None):
        """``setup``: the arm to drive (the service passes the robot's description); else ``arm`` with the
        station's plate centre and home posture; else the station's arm."""
        self.cfg = config
        self.setup = setup = setup or ArmSetup.from_station(config.station, arm=arm)
        self.arm, self.center, self.home = setup.arm, setup.plate_center, setup.home
        if len(self.home) != self.arm.dof:
            raise ValueError(f"home posture has {len(self.home)} joints, the arm {self.arm.dof}")
        lim = self.arm.limits
        self.q_lo = lim.lower + config.joint_position_margin
        self.q_hi = lim.upper - config.joint_position_margin
        self.qd_max = np.minimum(lim.velocity * config.joint_velocity_scale, config.max_joint_velocity)
        self._pending: list[_Pending] = []
        self.setpoint: msgs.PlateSetpoint | None = None   # the one in use
        self._setpoint_since: float | None = None          # its availability time (watchdog reference)
        self.q_meas: np.ndarray | None = None
        self._meas_stamp = -math.inf
        self.q_cmd: np.ndarray | None = None               # last commanded joint positions
        self._q_ik: np.ndarray | None = None                # last IK solution (warm start)
        self.tilt = np.zeros(2)                             # commanded (roll, pitch) after limits
        self.tilt_rate = np.zeros(2)                        # its rate (the limiter's state, velocity ff)
        self.mode: msgs.ServoMode = "waiting"
        self.tripped = False
        self.last_step: float | None = None
        self.now = 0.0
        self.seq = 0
        # counters
        self.rejected = 0
        self.clamped = 0
        self.joint_limited = 0
        self.ik_failures = 0
        self.trips = 0
        self.trip_times: list[float] = []   # clock time of each watchdog trip
        self.reseeds = 0                    # commands re-seeded from the measured pose after a hold
        self.reseed_times: list[float] = []
        self._stale = False                 # joint states or our commands went stale since the last command
        self._last_command: float | None = None
        self.latency = -1.0                 # s from the stamp of the setpoint in use to our first tick with it
        self.max_setpoint_age = 0.0         # largest setpoint age seen while following setpoints (watchdog sizing)
        self.latencies: list[float] = []    # every setpoint's (the end-to-end latency capture -> servo)
        self.reject_reasons: dict[str, int] = {}

    # ------------------------------------------------------------------ inputs
    def _reject(self, reason: str, detail: str) -> bool:
        self.rejected += 1
        n = self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        if n <= 5 or n % 1000 == 0:
            log.warning("rejected %s #%d: %s", reason, n, detail)
        return False

    def offer_setpoint(self, sp: msgs.PlateSetpoint, available: float) -> bool:
        """Queue a (schema-valid) setpoint after the servo's own range checks; False if rejected."""
        c = self.cfg
        vals = (sp.stamp, sp.roll, sp.pitch, sp.roll_rate, sp.pitch_rate)
        if not all(math.isfinite(v) for v in vals):
            return self._reject("non-finite setpoint", repr(vals))
        if abs(sp.roll) > c.reject_tilt or abs(sp.pitch) > c.reject_tilt:
            return self._reject("setpoint tilt out of range",
                                f"roll {sp.roll:.4f}, pitch {sp.pitch:.4f} > {c.reject_tilt:.4f} rad")
        if abs(sp.roll_rate) > c.reject_rate or abs(sp.pitch_rate) > c.reject_rate:
            return self._reject("setpoint rate out of range", f"{sp.roll_rate:.3f}, {sp.pitch_rate:.3f} rad/s")
        newest = max([p.msg.stamp for p in self._pending] + [self.setpoint.stamp if self.setpoint else -math.inf])
        if sp.stamp <= newest:
            return self._reject("stale setpoint", f"stamp {sp.stamp:.4f} <= {newest:.4f}")
        clock_now = self.now if c.clock == "lockstep" else available   # realtime: its arrival (monotonic)
        if sp.stamp > clock_now + c.max_stamp_lead:
            return self._reject("setpoint from the future", f"stamp {sp.stamp:.4f}, clock {clock_now:.4f}")
        self._pending.append(_Pending(sp, available))
        return True

    def on_joint_state(self, js: msgs.JointState, now: float | None = None) -> bool:
        """Latest measured joint positions; a state for another joint set is rejected, and so is one stamped
        beyond the clock (``now``) plus ``max_stamp_lead``: a forged far-future stamp must not make every real
        state after it look stale."""
        if len(js.position) != self.arm.dof or list(js.name) != self.arm.joint_names:
            return self._reject("joint state for other joints", f"{list(js.name)[:8]}")
        q = np.asarray(js.position, float)
        if np.any(q < self.arm.limits.lower - 0.1) or np.any(q > self.arm.limits.upper + 0.1):
            return self._reject("joint state out of range", f"{np.round(q, 3).tolist()}")
        if now is not None and not js.stamp <= now + self.cfg.max_stamp_lead:
            return self._reject("joint state from the future", f"stamp {js.stamp:.4f}, clock {now:.4f}")
        if js.stamp < self._meas_stamp:
            return self._reject("stale joint state", f"stamp {js.stamp:.4f} < {self._meas_stamp:.4f}")
        self.q_meas, self._meas_stamp = q, js.stamp
        return True

    def _take_setpoints(self, now: float) -> None:
        usable = [p for p in self._pending if p.available < now]
        if usable:
            newest = max(usable, key=lambda p: p.msg.stamp)
            self.setpoint, self._setpoint_since = newest.msg, newest.available
            self.latency = max(0.0, now - newest.msg.stamp)
            if len(self.latencies) < 100_000:
                self.latencies.append(self.latency)
            self._pending = [p for p in self._pending if p.msg.stamp > newest.msg.stamp]

    def restart_after_bus_loss(self) -> None:
        """The router is back after a loss: the robot levelled the plate on its own meanwhile, so start again
        from the measured posture and wait for a setpoint stamped from now on, as at start-up (no watchdog
        trip for the outage: the high level would give up the maneuver)."""
        self._pending.clear()
        self.setpoint, self._setpoint_since = None, None
        self.tripped = False
        self.q_cmd = self._q_ik = None
        self.tilt_rate = np.zeros(2)
        self.last_step = None

    # ------------------------------------------------------------------ the tick
    def setpoint_age(self, now: float) -> float:
        return math.inf if self._setpoint_since is None else now - self._setpoint_since

    def step(self, now: float) -> msgs.JointCommand | None:
        """One control period at clock time ``now``: update mode and tilt, solve IK, return the command
        (None until a joint state has been measured)."""
        c = self.cfg
        dt = c.period if self.last_step is None else min(max(now - self.last_step, 0.0), 4 * c.period)
        self.last_step = self.now = now
        self._take_setpoints(now)
        age = self.setpoint_age(now)
        if self.setpoint is not None and not self.tripped and math.isfinite(age):
            self.max_setpoint_age = max(self.max_setpoint_age, age)

        target_rate = np.zeros(2)
        if self.setpoint is None:
            self.mode, target, rate = "waiting", np.zeros(2), c.level_rate
        elif age >= c.watchdog_timeout - 1e-9:   # (epsilon: k*dt sums must not decide the tick)
            if not self.tripped:
                self.tripped = True
                self.trips += 1
                self.trip_times.append(now)
                log.warning("watchdog tripped at t=%.3f (no valid setpoint for %.3f s): leveling",
                            now, age)
            target, rate = np.zeros(2), c.level_rate
            self.mode = "leveling"
        else:
            if self.tripped:
                log.info("setpoints back at t=%.3f, tracking again", now)
                self.tripped = False
            sp = self.setpoint
            h = max(now - sp.stamp, 0.0)
            if h < c.extrapolation:
                target_rate = np.array([sp.roll_rate, sp.pitch_rate])
            h = min(h, c.extrapolation)
            target = np.array([sp.roll + sp.roll_rate * h, sp.pitch + sp.pitch_rate * h])
            self.mode, rate = "tracking", c.max_tilt_rate
            clipped = np.clip(target, -c.max_tilt, c.max_tilt)
            if np.any(clipped != target):
                self.clamped += 1
                target_rate = np.where(clipped != target, 0.0, target_rate)
            target = clipped

        if self.q_meas is None:
            return None
        if c.reseed_after > 0:
            # The driver holds where the arm is when commands stop reaching it (its command_timeout): after a
            # stall of the robot (joint states stale) or of ours (commands stale), commanding on from our own
            # tilt would jump the plate from the held pose in one period and kick the ball.
            if now - self._meas_stamp > c.reseed_after + 1e-9 or (
                    self._last_command is not None and now - self._last_command > c.reseed_after + 1e-9):
                self._stale = True
            if self._stale and self.q_cmd is not None and now - self._meas_stamp <= c.reseed_after + 1e-9:
                self._stale = False
                self.reseeds += 1
                self.reseed_times.append(now)
                if self.reseeds <= 5 or self.reseeds % 100 == 0:
                    log.warning("t=%.3f: joint states or commands were stale (the driver held): the command "
                                "continues from the measured plate pose (#%d)", now, self.reseeds)
                self.q_cmd = None
        if self.q_cmd is None:   # first command (or after a hold): start from where the plate is, at rest
            self.q_cmd = np.clip(self.q_meas, self.q_lo, self.q_hi)
            self._q_ik = self.q_cmd.copy()
            self.tilt = np.array(roll_pitch(self.arm.world_from_plate(self.q_meas)[:3, :3]))
            self.tilt = np.clip(self.tilt, -c.max_tilt, c.max_tilt)
            self.tilt_rate = np.zeros(2)

        if self._limit_tilt(target, target_rate, rate, dt) and self.mode == "tracking":
            self.clamped += 1
        if self.mode == "leveling" and not np.any(self.tilt):
            self.mode = "level_hold"
        tilt_rate = self.tilt_rate

        res = self.arm.solve_plate_orientation(
            (float(self.tilt[0]), float(self.tilt[1])), self._q_ik, self.center, q_comfort=self.home,
            nullspace_gain=c.ik_nullspace_gain, max_iterations=c.ik_iterations,
            limit_margin=c.joint_position_margin)
        if not res.converged:
            self.ik_failures += 1
            if self.ik_failures <= 5 or self.ik_failures % 1000 == 0:
                log.warning("IK not converged (#%d) for tilt %s: %.2g m, %.2g rad", self.ik_failures,
                            np.round(self.tilt, 4).tolist(), res.position_error, res.rotation_error)
        self._q_ik = res.q
        q = np.clip(res.q, self.q_lo, self.q_hi)
        step_max = self.qd_max * max(dt, 1e-9)
        excess = float(np.max(np.abs(q - self.q_cmd) / step_max))
        if excess > 1.0:   # scale the whole step: keeps the joint-space direction (plate centre ~fixed)
            q = self.q_cmd + (q - self.q_cmd) / excess
            self.joint_limited += 1
        omega = np.array([0.0, tilt_rate[1], 0.0]) + tilt_rate[0] * (rot_y(float(self.tilt[1])) @ [1.0, 0, 0])
        qd = self.arm.joint_velocity(q, np.r_[0.0, 0.0, 0.0, omega])
        qd = np.clip(qd, -self.qd_max, self.qd_max)
        self.q_cmd = q
        self.seq += 1
        self._last_command = now
        return msgs.JointCommand(stamp=now, seq=self.seq, position=[float(v) for v in q],
                                 velocity=[float(v) for v in qd])

    def _limit_tilt(self, target: np.ndarray, target_rate: np.ndarray, max_rate: float, dt: float) -> bool:
        """Move the commanded tilt towards ``target`` with bounded rate and angular acceleration.

        Setpoints arrive as 50 Hz steps; jumping to each within one 5 ms tick gives the plate a velocity
        impulse that launches the ball (1 mrad in 5 ms at 0.1 m from the centre is ~1 g of vertical
        deceleration). Here the tilt follows the discrete braking curve towards the target (the largest
        speed from which a deceleration of ``max_tilt_accel`` still stops on it), plus the setpoint's rate
        feed-forward; speed is capped at ``max_rate``. Returns True if the rate cap acted.
        """
        a = self.cfg.max_tilt_accel
        e = target - self.tilt
        dist = float(np.linalg.norm(e))
        v_des = np.array(target_rate, float)
        if dist > 0.0 and dt > 0.0:
            n = math.sqrt(0.25 + 2.0 * dist / (a * dt * dt)) - 0.5
            v_des = v_des + e / dist * min(a * dt * n, dist / dt)
        capped = False
        speed = float(np.linalg.norm(v_des))
        if speed > max_rate:
            v_des *= max_rate / speed
            capped = True
        dv = v_des - self.tilt_rate
        dvn = float(np.linalg.norm(dv))
        if dvn > a * dt:
            dv *= a * dt / dvn
        self.tilt_rate = self.tilt_rate + dv
        self.tilt = self.tilt + self.tilt_rate * dt
        if not np.any(target_rate) and float(np.linalg.norm(target - self.tilt)) < 1e-12 \
                and float(np.linalg.norm(self.tilt_rate)) <= a * dt:
            self.tilt, self.tilt_rate = target.copy(), np.zeros(2)   # arrived: exactly, at rest
        return capped

    def status(self, extra_rejected: int = 0) -> msgs.ServoStatus:
        age = self.setpoint_age(self.now)
        return msgs.ServoStatus(
            stamp=self.now, seq=self.seq, mode=self.mode, watchdog_tripped=self.tripped,
            plate_roll=float(self.tilt[0]), plate_pitch=float(self.tilt[1]),
            setpoint_age=-1.0 if math.isinf(age) else max(0.0, float(age)),
            rejected=self.rejected + extra_rejected, clamped=self.clamped,
            setpoint_stamp=-1.0 if self.setpoint is None else float(self.setpoint.stamp),
            latency=float(self.latency))


# ---------------------------------------------------------------------------------------------- bus
class DeadlineTimer:
    """Periodic absolute deadlines (no drift from processing time) that never burst: after a stall longer
    than a period, the missed ticks are dropped and the schedule re-anchors on now (a burst of commands
    computed in a few microseconds would carry no new information and jerk the arm)."""

    def __init__(self, period: float, start: float):
        self.period = period
        self.deadline = start + period
        self.stalls = 0

    def wait(self, now: float) -> float:
        return max(0.0, self.deadline - now)

    def due(self, now: float) -> bool:
        """True if a tick is due at ``now`` (then the next deadline is set)."""
        if now < self.deadline:
            return False
        late = now - self.deadline
        if late > self.period:
            self.stalls += 1
            if self.stalls <= 5 or self.stalls % 100 == 0:
                log.warning("timer stalled %.1f ms (#%d), re-anchoring", late * 1e3, self.stalls)
            self.deadline = now
        self.deadline += self.period
        return True


class ServoService:
    """The servo on the bus: subscriptions, the tick source (lockstep or realtime timer), publications."""

    def __init__(self, config: ServoConfig, node: Node, setup: ArmSetup | None = None,
                 stop: threading.Event | None = None):
        """``setup`` None: the arm from ``config.arm_source`` (the robot's description: asked for here, before
        joining the clock; raises :class:`ArmSourceError` when it does not come)."""
        self.cfg, self.node = config, node
        if setup is None:
            setup = arm_setup(node, config.arm_source, config.station, timeout=config.arm_timeout, logger=log,
                              stop=stop, engine=config.kinematics)
        self.core = ServoCore(config, setup=setup)
        node.subscribe(keys.PLATE_SETPOINT)
        node.subscribe(keys.JOINT_STATE)
        self.cmd_pub = node.publisher(keys.JOINT_COMMAND)
        self.status_pub = node.publisher(keys.SERVO_STATUS)
        self.lifecycle_pub = node.publisher(keys.NODE_LIFECYCLE, node=config.name)
        node.watch_router()   # lost / back: stop / resume commanding
        self.clock = LockstepParticipant(node, config.name) if config.clock == "lockstep" else None
        self.ticks_guard = TickGuard(logger=log)
        self.stalls = 0
        self.ticks = 0
        self.latched = LatchedStatus(node, config.name, config.clock, self._counters)   # `ballplate status`
        self.latched.incarnation = self.clock.incarnation if self.clock is not None else ""
        self.router_lost: list[float] = []   # time.time() whenever the session lost its router (stats)
        self.commanding = True               # False while the router is gone: nothing to command through
        # bench (config.timing_log): tick times and setpoint arrivals (seq, stamp, arrival), time.monotonic()
        self.timing = TimingLog(config.timing_log, config.clock, ("ticks", "setpoints"))   # inert unless set

    @property
    def rejected_outside_core(self) -> int:
        """Messages the bus refused (schema, NaN, size) plus ticks the guard refused."""
        return self.node.rejections.total + self.ticks_guard.rejected

    def lifecycle(self, state: msgs.LifecycleStateName, detail: str = "") -> None:
        self.latched.set(state, detail, max(self.core.now, 0.0))
        self.lifecycle_pub.put(msgs.LifecycleState(stamp=max(self.core.now, 0.0), node=self.cfg.name,
                                                   state=state, detail=detail))

    def _counters(self) -> dict[str, float]:
        c = self.core
        return {"ticks": self.ticks, "commands": c.seq, "rejected": c.rejected, "clamped": c.clamped,
                "joint_limited": c.joint_limited, "ik_failures": c.ik_failures, "watchdog_trips": c.trips,
                "reseeds": c.reseeds, "ticks_rejected": self.ticks_guard.rejected, "stalls": self.stalls,
                "time": c.now}

    def handle(self, ev: Any) -> None:
        if ev.key_name == keys.PLATE_SETPOINT.name:
            available = ev.msg.stamp if self.cfg.clock == "lockstep" else time.monotonic()
            self.timing.add("setpoints", ev.msg.seq, ev.msg.stamp, time.monotonic())
            self.core.offer_setpoint(ev.msg, available)
        elif ev.key_name == keys.JOINT_STATE.name:
            self.core.on_joint_state(ev.msg, self.core.now if self.cfg.clock == "lockstep" else time.monotonic())
        elif ev.key_name == ROUTER:
            self.on_router(bool(ev.msg))
        elif ev.key_name == keys.CLOCK_TICK.name and self.clock is not None:
            if self.ticks_guard.accept(ev.msg):
                if ev.msg.stage != "sense":          # a sense tick is the high level's: acked at once
                    for t in ev.msg.periods():       # act: every control period up to the next exchange
                        self.tick(t)
                self.clock.ack(ev.msg)

    def on_router(self, ok: bool) -> None:
        """The session lost (False) or regained (True) its router: stop / resume commanding. The robot levels
        the plate on its own meanwhile; setpoints from before are stale when it comes back (the watchdog)."""
        if ok == self.commanding:
            return
        self.commanding = ok
        if ok:
            self.core.restart_after_bus_loss()
            log.warning("router back: commanding again, from the measured posture")
        else:
            self.router_lost.append(time.time())
            lost_at = self.node.router_lost_at
            log.error("router lost: stopped commanding (%.0f ms after the session noticed)",
                      1e3 * (time.monotonic() - lost_at) if lost_at is not None else -1.0)

    def tick(self, now: float) -> None:
        if not self.commanding:
            return
        if self.timing.enabled:
            self.timing.add("ticks", now if self.cfg.clock == "realtime" else time.monotonic())
        cmd = self.core.step(now)
        if cmd is not None:
            self.cmd_pub.put(cmd)
        self.ticks += 1
        if self.ticks % self.cfg.status_every == 0 or self.core.mode != "tracking":
            self.status_pub.put(self.core.status(self.rejected_outside_core))
        gc_step()   # the tick's outputs are out: a paced collection here delays nothing

    def run(self, stop) -> None:
        self.lifecycle("active", self.cfg.clock)
        if self.cfg.clock == "lockstep":
            while not stop.is_set():
                try:
                    self.handle(self.node.events.get(timeout=0.1))
                except queue.Empty:
                    pass
            return
        timer = DeadlineTimer(self.cfg.period, time.monotonic())
        while not stop.is_set():
            wait = timer.wait(time.monotonic())
            if wait > 0:
                try:
                    self.handle(self.node.events.get(timeout=wait))
                except queue.Empty:
                    pass
                continue
            now = time.monotonic()
            if timer.due(now):
                self.tick(now)
        self.stalls = timer.stalls


def run(config: ServoConfig) -> int:
    """Run the servo until SIGINT/SIGTERM; always closes the session."""
    with service_node(config.name, config.bus_config(), log) as (node, stop):
        try:
            service = ServoService(config, node, stop=stop)
        except ArmSourceError as exc:
            if stop.is_set():   # stopped before the robot described its arm: a normal stop
                log.info("stopped before the robot described its arm")
                return 0
            log.error("%s", exc)
            return 1
        log.info("servo up (%s, %.0f Hz, watchdog %.0f ms, max tilt %.1f deg)", config.clock, config.rate_hz,
                 config.watchdog_timeout * 1e3, math.degrees(config.max_tilt))
        apply_scheduling(log, "servo", priority=config.realtime_priority, cpus=config.cpu_affinity,
                         clock=config.clock)
        pace_gc(log, every=int(config.rate_hz), full_every=int(60 * config.rate_hz))
        try:
            service.run(stop)
        finally:
            end_gc()
        service.lifecycle("finalized")
        service.timing.write()
        c = service.core
        log.info("servo stopping: %d ticks, %d rejected (+%d at the bus), %d clamped, %d joint-limited, "
                 "%d IK failures, %d watchdog trips, %d stalls", service.ticks, c.rejected,
                 node.rejections.total, c.clamped, c.joint_limited, c.ik_failures, c.trips, service.stalls)
        if c.latencies:
            lat = np.asarray(c.latencies) * 1e3
            log.info("setpoint latency (image capture -> first servo tick using it): %.1f ms median, %.1f ms p99, "
                     "%.1f ms max over %d setpoints; largest setpoint age while tracking %.0f ms (watchdog %.0f ms)",
                     np.median(lat), np.percentile(lat, 99), lat.max(), lat.size, c.max_setpoint_age * 1e3,
                     config.watchdog_timeout * 1e3)
        if config.stats_file:
            from ballplate_runtime.stats import write_stats

            write_stats(config.stats_file, node, service=c.reject_reasons, ticks_rejected=service.ticks_guard.rejected,
                        clamped=c.clamped, watchdog_trips=c.trip_times, stalls=service.stalls,
                        router_lost=service.router_lost, kinematics=c.arm.engine)   # replay computes as we did
    return 0


Config = ServoConfig   # the entry shape of every process (ballplate service): Config.from_dict, then run


def main(config_path: str | Path) -> int:
    """``ballplate service servo --config FILE`` without the CLI: load the JSON config, run."""
    return run(Config.from_dict(json.loads(Path(config_path).read_text())))
