"""The high level on the bus: :class:`HighLevelService` routes what Zenoh delivers to :class:`~.core.HighLevel`
(a lockstep participant, or image-driven in realtime) and publishes its outputs; :func:`run` is the process.
"""
from __future__ import annotations

import collections
import json
import logging
import math
import queue
import threading
import time
from pathlib import Path

import numpy as np

from ballplate_runtime.arm_source import ArmSourceError, arm_setup
from ballplate_runtime.bus import ROUTER, Event, Node, service_node
from ballplate_runtime.diskio import DISK_FULL, is_disk_full
from ballplate_runtime.lockstep import LockstepParticipant
from ballplate_runtime.status import LatchedStatus
from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_common.arm import ArmSetup
from ballplate_runtime.realtime import apply_scheduling, end_gc, gc_step, pace_gc, single_thread_opencv
from ballplate_runtime.tick_guard import TickGuard
from ballplate_runtime.timing_log import TimingLog

from .config import HighLevelConfig
from .core import HighLevel

log = logging.getLogger("ballplate.high-level")

# Realtime: capture -> arrival of a stereo pair here is ~10 ms median (render, transport) but reaches 50-100 ms
# when this 2-core machine stalls or is loaded (measured: p99 of capture -> servo ~100 ms under load)
REALTIME_IMAGE_LATENCY = 0.1


class HighLevelService:
    """:class:`HighLevel` on the bus. Lockstep: the frame for tick k uses the images stamped t_k (the robot
    published them before the tick), the latest joint state stamped at or before them, and servo statuses
    stamped before t_k; outputs are published, then the tick is acked."""

    def __init__(self, config: HighLevelConfig, node: Node, setup: ArmSetup | None = None,
                 stop: threading.Event | None = None):
        """``setup`` None: the arm from ``config.arm_source`` (the robot's description: asked for here, before
        joining the clock; raises :class:`ArmSourceError` when it does not come)."""
        self.cfg, self.node = config, node
        if setup is None:
            setup = arm_setup(node, config.arm_source, config.station, timeout=config.arm_timeout, logger=log,
                              stop=stop, engine="numpy")   # it only needs the plate's pose
        self.core = HighLevel(config, setup=setup)
        self.guard = TickGuard(logger=log)
        self.core.external_rejections = lambda: self.node.rejections.total + self.guard.rejected
        if config.calibration is None:
            node.subscribe(keys.STEREO_CALIBRATION)
        else:   # a calibration of the head as it is (ballplate calibrate): the robot's nominal one is not read
            self.core.set_calibration(config.calibration_msg())
            log.info("vision uses the configured calibration (baseline %.4f m); the published one is not read",
                     self.core.calibration.baseline if self.core.calibration is not None else float("nan"))
        node.subscribe(keys.STEREO_IMAGES)
        node.subscribe(keys.JOINT_STATE)
        node.subscribe(keys.SERVO_STATUS)
        node.watch_liveliness(keys.NODE_ALIVE)
        self.sp_pub = node.publisher(keys.PLATE_SETPOINT)
        self.est_pub = node.publisher(keys.BALL_ESTIMATE)
        self.status_pub = node.publisher(keys.HIGHLEVEL_STATUS)
        self.lifecycle_pub = node.publisher(keys.NODE_LIFECYCLE, node=config.name)
        self.joint_states: collections.deque[msgs.JointState] = collections.deque(maxlen=64)
        self.images: dict[float, msgs.StereoImagePair] = {}
        self.last_frame: float | None = None
        self.first_frame: float | None = None     # bus time of the first frame (max_duration counts from it)
        self.last_frame_had_images = False
        self.arrivals: dict[float, float] = {}   # realtime: image stamp -> our monotonic arrival time
        self.frame_times: collections.deque[float] = collections.deque(maxlen=5000)   # s of work per pair
        # bench (config.timing_log): (image stamp, monotonic at the frame's start and after its setpoint's put,
        # the setpoint's seq and stamp)
        self.timing = TimingLog(config.timing_log, config.clock, ("frames",))   # inert unless set
        node.watch_router()   # lost / back: stop / resume commanding
        self.clock = LockstepParticipant(node, config.name) if config.clock == "lockstep" else None
        self.latched = LatchedStatus(node, config.name, config.clock, self._counters)   # `ballplate status`
        self.latched.incarnation = self.clock.incarnation if self.clock is not None else ""
        self._refusal_published = False
        self.router_lost: list[float] = []   # time.time() whenever the session lost its router (stats)
        self.disk_full: str | None = None    # why the records stopped (a full disk), if they did
        self.commanding = True               # False while the router is gone: nothing to command through
        self._stop = threading.Event()
        self._calib_thread = threading.Thread(target=self._query_calibration, daemon=True)

    def lifecycle(self, state: msgs.LifecycleStateName, detail: str = "") -> None:
        self.latched.set(state, detail, max(self.core.last_stamp or 0.0, 0.0))
        self.lifecycle_pub.put(msgs.LifecycleState(stamp=max(self.core.last_stamp or 0.0, 0.0),
                                                   node=self.cfg.name, state=state, detail=detail))

    def _counters(self) -> dict[str, float]:
        c = self.core
        return {"frames": c.frames, "setpoints": c.seq, "rejected": c.rejected, "corrections": c.corrections,
                "ticks_rejected": self.guard.rejected, "time": c.last_stamp or 0.0,
                "done": float(c.phase == "done")}

    def _query_calibration(self) -> None:
        """Ask the robot's calibration queryable until a calibration is in (it may also simply be published)."""
        while not self._stop.is_set() and self.core.calibration is None:
            try:
                msg = self.node.query(keys.STEREO_CALIBRATION, timeout=self.cfg.calibration_timeout)
            except Exception as exc:   # session closing under us
                log.debug("calibration query failed: %s", exc)
                msg = None
            if msg is not None:
                self.node.events.put(Event(keys.STEREO_CALIBRATION.name, keys.STEREO_CALIBRATION.key(self.node.ns),
                                           msg))
                return
            self._stop.wait(0.2)

    def joint_state_at(self, stamp: float) -> msgs.JointState | None:
        best = None
        for js in self.joint_states:
            if js.stamp <= stamp and (best is None or js.stamp >= best.stamp):
                best = js
        return best

    def frame(self, images: msgs.StereoImagePair | None, stamp: float) -> None:
        """Run one frame at frame time ``stamp`` and publish its outputs. The joint state is paired with the
        images by their capture stamp (both on the robot's clock); a frame without images takes the latest."""
        if images is not None:
            js = self.joint_state_at(images.stamp)
        else:
            js = self.joint_states[-1] if self.joint_states else None
        t0 = time.perf_counter()
        t_start = time.monotonic()
        sp = self.core.on_frame(images, js, stamp)
        if self.core.last_stamp != stamp:   # refused (stale)
            return
        if images is not None:
            self.frame_times.append(time.perf_counter() - t0)
        self.last_frame, self.last_frame_had_images = stamp, images is not None
        if self.first_frame is None:
            self.first_frame = stamp
        if sp is not None and self.commanding:
            self.sp_pub.put(sp)
            if images is not None:
                self.timing.add("frames", images.stamp, t_start, time.monotonic(), sp.seq, sp.stamp)
        if self.core.last_estimate_msg is not None:
            self.est_pub.put(self.core.last_estimate_msg)
        if self.core.last_status is not None:
            self.status_pub.put(self.core.last_status)
        gc_step()   # the frame's outputs are out: a paced collection here delays nothing
        if self.core.refused and not self._refusal_published:
            # an error state the launcher ends the run on (the ball is held meanwhile, see HighLevel.stop)
            self._refusal_published = True
            self.lifecycle("error", self.core.refused)

    def _blackout_wait(self) -> float:
        """s after the last frame time at which a frame without images is due. Realtime adds
        ``REALTIME_IMAGE_LATENCY``: frame times are capture stamps, and a pair arrives its render and transport
        later; a frame without images stamped at the missing pair's capture time must not come before that pair
        could still arrive, or the pair would be stale when it does."""
        wait = self.cfg.frame_period * (1.5 if self.last_frame_had_images else 1.0)
        return wait + (REALTIME_IMAGE_LATENCY if self.clock is None else 0.0)

    def lockstep_wake(self, now: float, period: float) -> float:
        """A sense ack's ``wake``: the time a frame without images falls due (the next period until a first
        frame ran); stereo pairs wake us anyway, the robot knows when it publishes them."""
        if self.last_frame is None:
            return now + period
        return self.last_frame + self._blackout_wait()

    def frame_due_without_images(self, now: float) -> bool:
        if self.last_frame is None:
            return True
        return now - self.last_frame >= self._blackout_wait() - 1e-9

    def clock_now(self) -> float:
        """The bus clock as this process knows it: the latest tick (lockstep; 0 before the first), or the
        monotonic clock (realtime)."""
        if self.clock is None:
            return time.monotonic()
        return self.guard.stamp if math.isfinite(self.guard.stamp) else 0.0

    def from_the_future(self, what: str, stamp: float) -> bool:
        """True (rejected and counted) for a message stamped beyond the clock plus ``max_stamp_lead``: a forged
        far-future stamp would otherwise make every real message after it look stale."""
        now = self.clock_now()
        if stamp <= now + self.cfg.max_stamp_lead:
            return False
        self.core.reject(f"{what} from the future", f"stamp {stamp:.4f}, clock {now:.4f}")
        return True

    def on_router(self, ok: bool) -> None:
        """The session lost (False) or regained (True) its router: stop / resume commanding."""
        if ok == self.commanding:
            return
        self.commanding = ok
        if ok:
            log.warning("router back: commanding again")
        else:
            self.router_lost.append(time.time())
            lost_at = self.node.router_lost_at
            log.error("router lost: stopped commanding (%.0f ms after the session noticed)",
                      1e3 * (time.monotonic() - lost_at) if lost_at is not None else -1.0)

    def handle(self, ev: Event) -> None:
        name = ev.key_name
        if name == ROUTER:
            self.on_router(bool(ev.msg))
            return
        if name in (keys.STEREO_IMAGES.name, keys.JOINT_STATE.name) and \
                self.from_the_future(name.replace("_", " "), ev.msg.stamp):
            return
        if name == keys.STEREO_IMAGES.name:
            if self.core.check_images(ev.msg):
                self.images[ev.msg.stamp] = ev.msg
                if len(self.images) > 8:
                    for s in sorted(self.images)[:-8]:
                        del self.images[s]
                if self.clock is None:
                    self.arrivals[ev.msg.stamp] = time.monotonic()
        elif name == keys.JOINT_STATE.name:
            if self.core.check_joint_state(ev.msg):
                if self.joint_states and ev.msg.stamp < self.joint_states[-1].stamp:
                    self.core.reject("stale joint state")
                else:
                    self.joint_states.append(ev.msg)
        elif name == keys.SERVO_STATUS.name:
            # its stamp, on the bus clock like our frames (lockstep: simulated time; realtime: the monotonic clock)
            self.core.on_servo_status(ev.msg, ev.msg.stamp)
        elif name == keys.STEREO_CALIBRATION.name:
            self.core.set_calibration(ev.msg)
        elif name == keys.NODE_ALIVE.name:
            if ev.key.rsplit("/", 1)[-1] == "servo":
                self.core.on_servo_alive(bool(ev.msg))
        elif name == keys.CLOCK_TICK.name and self.clock is not None:
            if not self.guard.accept(ev.msg):
                return
            if ev.msg.stage == "act":          # the servo's stage of the exchange: nothing to do here
                self.clock.ack(ev.msg)
                return
            t = ev.msg.stamp
            due = [s for s in self.images if s <= t + 1e-9]   # the robot published these before the tick
            img = self.images[max(due)] if due else None
            for s in due:                                      # older ones were superseded
                del self.images[s]
            if img is not None:
                self.frame(img, t)
            elif self.frame_due_without_images(t):
                self.frame(None, t)
            self.clock.ack(ev.msg, wake=self.lockstep_wake(t, ev.msg.period))

    def run(self, stop: threading.Event) -> None:
        if self.cfg.calibration is None:
            self._calib_thread.start()
        self.lifecycle("active", self.cfg.clock)
        try:
            while not stop.is_set():
                timeout = 0.1
                if self.clock is None and self.last_frame is not None:
                    timeout = min(timeout, max(0.0, self.last_frame + self._blackout_wait() - time.monotonic()))
                try:
                    self.handle(self.node.events.get(timeout=timeout))
                    if self.clock is None:
                        self._realtime_frame()
                except queue.Empty:
                    if self.clock is None:
                        self._realtime_frame()
                except OSError as exc:   # the records' disk filled up: one line, lifecycle error, stop
                    if not is_disk_full(exc):
                        raise
                    msg = exc.strerror if str(exc.strerror or "").startswith(DISK_FULL) else f"{DISK_FULL}: {exc}"
                    log.error("%s; stopping", msg)
                    self.disk_full = msg
                    self.lifecycle("error", msg)
                    break
                if self.cfg.exit_when_done and self.finished():
                    break
        finally:
            self._stop.set()

    def finished(self) -> str | None:
        """Standalone end (``exit_when_done``): "done", "refused" (an unsafe plan), "max_duration" or None."""
        if self.core.phase == "done":
            return "done"
        if self.core.refused:
            return "refused"
        cap = self.cfg.max_duration
        if cap and self.first_frame is not None and self.last_frame is not None \
                and self.last_frame - self.first_frame >= cap - 1e-9:
            return "max_duration"
        return None


    def _realtime_frame(self) -> None:
        """Realtime: take everything already queued, then work on the newest pair only (a frame that waited
        behind a slower one is stale: skipping it keeps the latency at one frame); frame times without
        images still run (coasting, status)."""
        while True:
            try:
                self.handle(self.node.events.get_nowait())
            except queue.Empty:
                break
        if self.images:
            newest = max(self.images)
            img = self.images[newest]
            self.images.clear()
            self.arrivals.clear()
            # the frame time is the pair's capture stamp (the robot stamps it with the monotonic clock, ours too):
            # the setpoint carries it, so the servo can measure the latency capture -> setpoint
            self.frame(img, img.stamp)
            return
        now = time.monotonic()
        if self.frame_due_without_images(now):
            # stamped at the missing pair's expected capture time, not now: a late pair captured after that
            # instant is still used (a frame stamped now would make it stale)
            stamp = now if self.last_frame is None else min(now, self.last_frame + self.cfg.frame_period)
            self.frame(None, stamp)


def run(config: HighLevelConfig) -> int:
    with service_node(config.name, config.bus_config(), log) as (node, stop):
        single_thread_opencv(log)
        try:
            service = HighLevelService(config, node, stop=stop)
        except ArmSourceError as exc:
            if not stop.is_set():
                log.error("%s", exc)
                return 1
            # stopped before the robot described its arm: a normal end under the launcher; standalone (the
            # run's verdict is our exit status) the maneuver did not finish
            if config.exit_when_done:
                log.error("maneuver not finished (stopped by a signal, before the robot described its arm): exit 1")
                return 1
            log.info("stopped before the robot described its arm")
            return 0
        apply_scheduling(log, "high-level", priority=config.realtime_priority, cpus=config.cpu_affinity,
                         clock=config.clock)
        pace_gc(log, every=50, full_every=50 * 60)   # frames come at 50 Hz: ~1 s and ~1 min
        try:
            log.info("high level up (%s, %s%s, run dir %s)", config.clock, config.controller,
                     ", regulation" if config.is_regulation else f", {config.planner} planner",
                     config.run_dir or "-")
            service.run(stop)
            service.lifecycle("finalized", service.core.phase)
            service.timing.write()
            c = service.core
            ft = np.asarray(service.frame_times) * 1e3
            timing = (f", work per stereo pair {np.median(ft):.1f} ms median, {np.percentile(ft, 99):.1f} ms p99, "
                      f"{ft.max():.1f} ms max") if ft.size else ""
            log.info("high level stopping in phase %s: %d frames, %d rejected (own %d), %d corrections%s", c.phase,
                     c.frames, c.rejected_total, c.rejected, c.corrections, timing)
            if config.stats_file:
                from ballplate_runtime.stats import write_stats

                vis = c.estimator.vision if c.estimator is not None else None
                vision = ({k: int(getattr(vis, k, 0)) for k in ("detections", "reinitializations", "lost_frames",
                                                                  "rejected_frames")}
                          if vis is not None else None)
                write_stats(config.stats_file, node, service=c.reject_reasons, ticks_rejected=service.guard.rejected,
                            phase=c.phase, resumed_from=c.resumed_from, vision=vision,
                            router_lost=service.router_lost)
        finally:   # the checkpoint is written whatever ended the run, before the session closes
            end_gc()
            service.core.save_checkpoint()
            service.core.close()
    if config.exit_when_done and service.core.phase != "done":   # the run's verdict is our exit status
        why = {"max_duration": "max_duration reached", "refused": service.core.refused}.get(
            service.finished() or "", "stopped by a signal")
        log.error("maneuver not finished (%s, phase %s): exit 1", why, service.core.phase)
        return 1
    return 0


Config = HighLevelConfig   # the entry shape of every process (ballplate service): Config.from_dict, then run


def main(config_path: str | Path) -> int:
    """``ballplate service high-level --config FILE`` without the CLI: load the JSON config, run."""
    return run(Config.from_dict(json.loads(Path(config_path).read_text())))
