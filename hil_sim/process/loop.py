"""The robot loop: any :class:`~hil_sim.driver.RobotDriver` (simulated or hardware), one period at a time.

Per control period (5 ms) the loop publishes ``joint_state`` (every period), ``stereo_images`` (whenever the
driver captured a frame, 50 Hz; a simulated driver's pairs go through :class:`hil_sim.image_link.ImageLink`,
the true world's latency, jitter and loss, keeping their capture stamps), ``ground_truth`` (simulation only,
also written to ``ground_truth.csv``),
then lets the clock pass, applies the period's ``joint_command`` (the driver clamps it; realtime: the command
stream resampled at the period's instant, :mod:`hil_sim.process.command_stream`) and, for a simulated
driver, steps it by one period. ``stereo_calibration`` is published once on activation and served by a
queryable; ``robot_lifecycle`` (the driver's state) and ``lifecycle/<node>`` (this process's) on change.

Clocks:

* ``lockstep``: :class:`ballplate_runtime.lockstep.LockstepMaster` ticks after the state for t_k is out and waits for
  every live participant's ack (the required ones must register first, within ``participant_timeout``): once
  per camera frame, a ``sense`` tick then an ``act`` tick carrying the periods up to the next exchange
  (``lockstep_exchange = "frame"``, :meth:`RobotLoop._exchange_periods`), or once per period (``"period"``).
* ``realtime``: absolute-deadline pacing to the wall clock. Every sample (joint state, images, ground truth,
  calibration, lifecycle) is stamped with the monotonic clock (``time.monotonic()``, system-wide on Linux) of
  the instant it was captured, so that services compare stamps with their own clock; the simulated driver keeps
  its own time (``GroundTruth.sim_time``, ``t`` of ground_truth.csv, from 0). A period that starts more than
  ``stall_threshold`` late is a stall (this process did not get the CPU): it is logged, and the simulated world
  lives through the missed periods as the real one would (the physics is stepped silently with the latest
  command, ground_truth.csv keeps its row per period), up to ``max_catch_up`` s; beyond that the world pauses
  and the schedule re-anchors. Missed periods are never published in a burst.

Safe state: when the bus goes (:meth:`LoopIO.bus_fault <hil_sim.process.io.LoopIO.bus_fault>`), the loop
levels the plate and holds it until the bus is back (:meth:`RobotLoop._check_bus`).

The loop is transport-agnostic: everything it sends or receives goes through its :class:`~hil_sim.process.io.LoopIO`.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ballplate_common import messages as msgs
from ballplate_common.arm import ArmSetup
from ballplate_common.kinematics import KinematicsError
from ballplate_runtime.realtime import gc_step
from ballplate_runtime.timing_log import TimingLog
from hil_sim.driver import CommandError, DriverError, LifecycleError, RobotDriver, StereoFrame
from hil_sim.ground_truth import GroundTruthWriter
from hil_sim.image_link import ImageLink
from hil_sim.process.command_stream import CommandStream
from hil_sim.process.config import RobotProcessConfig
from hil_sim.process.hooks import ImageBlackouts
from hil_sim.process.io import LoopIO
from hil_sim.process.stats import LoopStats

log = logging.getLogger("ballplate.robot")


class RobotLoop:
    """One robot, one clock, one period at a time (see the module docstring)."""

    def __init__(self, driver: RobotDriver, config: RobotProcessConfig, io: LoopIO | None = None,
                 stop: threading.Event | None = None):
        self.driver, self.cfg = driver, config
        self.io = io or LoopIO()
        self.stop = stop or threading.Event()
        self.stats = LoopStats()
        self._node_state: msgs.LifecycleStateName = "unconfigured"
        self._node_detail = ""                # why the node is in its state (kept in every publication)
        self._seq_life = 0
        self._hold_q: np.ndarray | None = None
        self._writer: GroundTruthWriter | None = None
        self._last_recorded = -1.0
        self.blackouts = ImageBlackouts(config.image_blackouts)   # lab hooks (hil_sim.process.hooks): inert
        self.timing = TimingLog(config.timing_log, config.clock, ("frames",))   # unless configured
        self.monotonic: Callable[[], float] = time.monotonic      # realtime pacing clock (tests inject one)
        self._wall: float | None = None     # realtime: the bus (monotonic) time of the current driver instant
        self._schedule: tuple[float, int] | None = None   # realtime: (monotonic time, period) of the anchor
        self.clock_anchors: list[tuple[float, float]] = []   # realtime: (driver time, bus time) at each anchor
        self.sleep: Callable[[float], bool] = self.stop.wait       # sleep; True if stopped meanwhile
        # safe state (the bus is gone): the driver side owns safety, as a real robot controller does
        self._safe: dict[str, Any] | None = None
        self._arm: ArmSetup | None = None   # run(): the driver's own arm (else the station's), once configured
        self._safe_tilt: np.ndarray | None = None
        self._safe_q: np.ndarray | None = None
        self._commands: CommandStream | None = None     # realtime: the servo's commands, resampled per period
        if config.clock == "realtime" and config.command_interpolation:
            self._commands = CommandStream(config.command_delay, config.command_extrapolation,
                                           config.command_stop_time, config.command_max_delay)
        # a simulated driver's camera link (image.latency_ms/jitter_ms/drop_rate); a hardware head has its own
        self.image_link: ImageLink[StereoFrame] | None = None
        if driver.simulated:
            link: ImageLink[StereoFrame] = ImageLink(driver.config.realism, driver.config.seed)
            self.image_link = link if link.active else None
        driver.listeners.append(lambda state, detail: self._publish_lifecycle())

    # -------------------------------------------------------------- lifecycle
    def _stamp(self) -> float:
        """The bus clock now: the driver's (simulated) time in lockstep, the monotonic clock in realtime."""
        if self.cfg.clock == "realtime":
            return self.monotonic()
        return self.driver.now() if self.driver.state in ("inactive", "active") else 0.0

    def _bus_time(self, t_driver: float) -> float:
        """Bus stamp of a sample taken at driver time ``t_driver`` (realtime: mapped onto the monotonic clock
        through the current period's wall time; lockstep: unchanged)."""
        if self._wall is None:
            return t_driver
        return self._wall - (self.driver.now() - t_driver)

    def _publish_lifecycle(self) -> None:
        """The node's state with the detail it was entered with (a later publication, e.g. the driver's own
        change during error recovery, must not erase why the node is in ``error``), and the driver's."""
        self._seq_life += 1
        stamp = self._stamp()
        node_msg = msgs.LifecycleState(stamp=stamp, seq=self._seq_life, node=self.cfg.name, state=self._node_state,
                                       detail=self._node_detail[:200])
        self.io.lifecycle(self.driver.lifecycle_msg(stamp, self.cfg.name, self._seq_life), node_msg)

    def _set_node_state(self, state: msgs.LifecycleStateName, detail: str = "") -> None:
        if state != self._node_state:
            self._node_state, self._node_detail = state, detail
            self._publish_lifecycle()

    # -------------------------------------------------------------- run
    def run(self) -> int:
        """Configure, activate, loop until the duration cap or ``stop``; deactivate, shut down. Exit status."""
        d, cfg = self.driver, self.cfg
        status = 0
        t_wall0 = time.perf_counter()
        try:
            self._publish_lifecycle()
            d.configure()
            description = d.arm_description()
            try:   # the safe state's leveling and hold_tilt use the same arm
                self._arm = ArmSetup.from_description(description) if description is not None \
                    else ArmSetup.from_station(cfg.station)
            except KinematicsError as exc:
                raise DriverError(f"the driver's arm description is not usable: {exc}") from None
            self.io.arm_description(description)   # before the clock starts: the servo builds its IK on it
            self._set_node_state("inactive")
            if cfg.out_dir is not None and d.has_ground_truth:
                self._writer = GroundTruthWriter(Path(cfg.out_dir) / "ground_truth.csv")
            if cfg.hold_tilt is not None:
                self._hold_q = self._solve_hold(cfg.hold_tilt)
            self.io.start()
            d.activate()
            self.io.calibration(d.calibration().to_msg(self._stamp()))
            self._set_node_state("active")
            t_wall0 = time.perf_counter()
            if cfg.clock == "realtime":
                self._run_realtime()
            else:
                self._run_lockstep()
        except TimeoutError as exc:   # required participants missing (or a signal while waiting for them)
            if self.stop.is_set():
                log.info("stopped before the start: %s", exc)
            else:
                log.error("%s", exc)
                self._set_node_state("error", str(exc))
                status = 1
        except (DriverError, LifecycleError) as exc:
            log.error("driver failed: %s", exc)
            self._set_node_state("error", str(exc))
            status = 1
        except OSError as exc:   # the records' disk filled up: say so (one line), stop; the launcher ends the run
            from ballplate_runtime.diskio import DISK_FULL, is_disk_full

            if not is_disk_full(exc):
                raise
            msg = exc.strerror if str(exc.strerror or "").startswith(DISK_FULL) else f"{DISK_FULL}: {exc}"
            log.error("%s; stopping", msg)
            self._set_node_state("error", msg)
            status = 1
        finally:
            self.stats.wall_time = time.perf_counter() - t_wall0
            self._finish()
        return status

    def _finish(self) -> None:
        d = self.driver
        try:
            if d.state in ("inactive", "active"):
                if self._schedule is not None:
                    self._wall = self._nominal(self.stats.periods)
                self._record()        # the final state, at the end time
                self.stats.sim_time = d.now()
            if d.state == "active":
                d.deactivate()
            if d.state in ("unconfigured", "inactive"):
                d.shutdown()
            elif d.state == "error":
                d.on_error()
        except Exception as exc:   # shutting down: report, never mask the exit
            log.error("shutdown: %s", exc)
        finally:
            if self._writer is not None:
                self._writer.close()
            if self.clock_anchors and self.cfg.out_dir is not None:
                # realtime: bus stamp -> simulated time (t of ground_truth.csv) is t = sim + (stamp - bus) from
                # the latest anchor before the stamp (figures map estimates.csv onto ground_truth.csv with it)
                try:
                    from ballplate_runtime.diskio import atomic_write_text

                    atomic_write_text(Path(self.cfg.out_dir, "clock.json"), json.dumps(
                        {"clock": "realtime", "anchors": [[a, b] for a, b in self.clock_anchors]}) + "\n")
                except OSError as exc:
                    log.error("clock.json not written: %s", exc)
            if self.image_link is not None:
                s = self.image_link.summary()
                log.info("image link: %d stereo pairs captured, %d published %.1f ms after capture on average "
                         "(max %.1f ms), %d lost, %d overtaken, %d still in flight", s["captured"], s["published"],
                         s["mean_delay_ms"], s["max_delay_ms"], s["lost"], s["overtaken"], s["in_flight"])
            self.timing.write()
            if self._node_state != "error":
                self._set_node_state("finalized")
            self.io.close()

    def _solve_hold(self, tilt: tuple[float, float]) -> np.ndarray:
        a = self._arm
        assert a is not None
        res = a.arm.solve_plate_orientation(tuple(tilt), self.driver.read().position, a.plate_center,
                                            q_comfort=a.home, max_iterations=200, position_tolerance=1e-9,
                                            rotation_tolerance=1e-9)
        if res.position_error > 1e-6 or res.rotation_error > 1e-6:
            raise DriverError(f"hold_tilt {tilt} is not reachable")
        return res.q

    def _done(self) -> bool:
        if self._safe is not None and self._safe["level_at"] is None and self.driver.state == "active":
            return False     # leveling on a lost bus is finished first, SIGTERM or not (at most tilt / LEVEL_RATE)
        if self.stop.is_set():
            # told to stop just as the bus went (the launcher may notice first): the safe state comes first
            if self._safe is None and self.driver.state == "active" and self._check_bus():
                return False
            return True
        dur = self.cfg.duration
        return dur is not None and self.driver.now() >= dur - 1e-9

    def _record(self, publish: bool = True) -> None:
        gt = self.driver.ground_truth()
        if gt is not None and gt.stamp != self._last_recorded:   # one row per instant
            self._last_recorded = gt.stamp
            if self._writer is not None:
                self._writer.write(gt)
            if publish:
                self.io.ground_truth(gt.to_msg(self.stats.periods, stamp=self._bus_time(gt.stamp)))

    def _publish_state(self, k: int) -> None:
        d = self.driver
        t_period = time.monotonic()
        js = d.read()
        self.stats.track_joints(js.velocity, js.effort)      # report.json: peak joint speeds vs the limits
        self.io.joint_state(dataclasses.replace(js, stamp=self._bus_time(js.stamp)).to_msg(k))
        t0 = time.perf_counter()
        frame = d.capture()
        self.stats.capture_time += time.perf_counter() - t0
        if frame is not None and self.blackouts.withholds(frame.stamp):
            frame = None
        if frame is not None:
            t_capture = frame.stamp
            frame = dataclasses.replace(frame, stamp=self._bus_time(frame.stamp))   # stamped at capture
            if self.image_link is not None:
                self.image_link.push(t_capture, frame)
        if self.image_link is not None:     # the true world's link: latency, jitter, loss (hil_sim.image_link)
            frame = self.image_link.pop(d.now())
        if frame is not None:
            self.io.images(frame.to_msg(self.stats.frames))
            self.stats.frames += 1
            self.timing.add("frames", frame.stamp, t_period, time.monotonic())
        self._record()

    # -------------------------------------------------------------- safe state
    LEVEL_RATE = 0.25   # rad/s at which the plate is brought level (the servo watchdog's rate)

    def _check_bus(self) -> bool:
        """Enter or leave the safe state; True while in it. Entering: log, lifecycle ``inactive`` with the
        reason, then :meth:`_apply_command` levels the plate (tilt ramped to 0 at LEVEL_RATE) and holds it."""
        reason = self.io.bus_fault()
        if reason is not None and self._safe is None:
            t = self.driver.now()
            self._safe = {"t": t, "reason": reason, "wall": time.time(), "level_at": None, "left_at": None}
            self.stats.safe_states.append(self._safe)
            self.io.abandon_tick()          # an act tick's remaining acks may never come
            q = np.asarray(self.driver.read().position, float)
            from ballplate_common.plate import roll_pitch

            assert self._arm is not None
            self._safe_tilt = np.array(roll_pitch(self._arm.arm.world_from_plate(q)[:3, :3]), float)
            self._safe_q = q
            log.error("safe state at t=%.3f: %s; leveling the plate and holding it%s", t, reason,
                      ", simulated time pauses once level" if self.cfg.clock == "lockstep" else "")
            self._set_node_state("inactive", f"safe state: {reason}")
        elif reason is not None and self._safe is not None and reason != self._safe["reason"]:
            # e.g. the participants' tokens went a moment before the router's transport: the root cause wins
            log.error("safe state: %s", reason)
            self._safe["reason"] = reason
            self._set_node_state("inactive", f"safe state: {reason}")
        elif reason is None and self._safe is not None:
            self._safe["left_at"] = self.driver.now()
            log.warning("bus back at t=%.3f (%.1f s of wall time in the safe state): resuming",
                        self.driver.now(), time.time() - self._safe["wall"])
            self._safe = None
            self.io.discard_commands()      # computed before the outage (a frame exchange's later periods)
            if self._commands is not None:
                self._commands.clear()
            self._set_node_state("active", "bus back")
        return self._safe is not None

    def _level_step(self) -> None:
        """One period of the safe state: the tilt ramps to level, then the level posture is held."""
        assert self._safe is not None and self._safe_tilt is not None
        tilt = self._safe_tilt
        n = float(np.linalg.norm(tilt))
        step = self.LEVEL_RATE * self.cfg.period
        self._safe_tilt = tilt = np.zeros(2) if n <= step else tilt * (1.0 - step / n)
        if n > 0.0:
            a = self._arm
            assert a is not None
            res = a.arm.solve_plate_orientation((float(tilt[0]), float(tilt[1])), self._safe_q, a.plate_center,
                                                q_comfort=a.home, max_iterations=50)
            self._safe_q = res.q
        try:
            self.driver.write(self._safe_q, None)
        except CommandError as exc:   # never leave the arm unheld
            log.error("safe state: leveling command refused (%s): holding", exc)
            self.driver.hold()
        if not np.any(tilt) and self._safe["level_at"] is None:
            self._safe["level_at"] = self.driver.now()
            log.warning("safe state: plate level at t=%.3f, holding", self.driver.now())

    def _paused_in_safe_state(self) -> bool:
        """Lockstep: once the plate is level (and the arm there), simulated time stops until the bus is back."""
        if self._safe is None or self._safe["level_at"] is None:
            return False
        if self.driver.now() - self._safe["level_at"] < 0.05:   # let the arm settle on the level target
            return False
        while not self.stop.is_set() and self._check_bus():
            self.stop.wait(0.05)
        return True

    def _apply_command(self) -> None:
        d = self.driver
        if self._safe is not None:
            self._level_step()
            return
        if self._hold_q is not None:
            d.write(self._hold_q, None)
            return
        if self._commands is not None:      # realtime: the stream resampled at this period's instant
            target = self._interpolated()
        else:   # lockstep: this period's command (a frame exchange brings the later ones too); else the newest
            if self.cfg.clock == "lockstep" and self.io.await_command(self.driver.now()):
                self.stats.stepped_before_acks += 1
            cmd = self.io.latest_command(self.driver.now() if self.cfg.clock == "lockstep" else None)
            target = None if cmd is None else (cmd.position, cmd.velocity)
        if target is None:
            d.check_watchdog()       # commands stopped: the driver holds after its command_timeout
            return
        self.stats.commands += 1
        try:
            res = d.write(*target)
        except CommandError as exc:
            self.stats.refused += 1
            if self.stats.refused <= 5 or self.stats.refused % 1000 == 0:
                log.warning("joint command #%d refused: %s", self.stats.refused, exc)
            return
        if res.clamped and (d.clamp_count <= 5 or d.clamp_count % 1000 == 0):
            log.warning("joint command clamped (%s), %d so far", res.detail, d.clamp_count)

    def _interpolated(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Realtime: the target of this period, sampled from the command stream at its instant (``_wall``, the
        period's bus time; :mod:`hil_sim.process.command_stream` says why). Commands stamped after the instant
        wait for a later period, so a stall's catch-up replays them in order."""
        assert self._commands is not None and self._wall is not None
        for cmd in self.io.take_commands(self._wall):
            self._commands.add(cmd)
        s = self._commands.sample(self._wall)
        if s is None:
            return None
        self.stats.track_command(s.age, s.extrapolated)
        return s.position, s.velocity

    def _advance(self) -> None:
        d = self.driver
        if d.simulated:
            t0 = time.perf_counter()
            d.step(self.cfg.period)
            self.stats.step_time += time.perf_counter() - t0
        gc_step()   # the period's outputs are out: a paced collection here delays nothing

    def _run_lockstep(self) -> None:
        """One period at a time; the clock (``ballplate_runtime.lockstep``) every period (``period``) or once
        per exchange (``frame``: sense, then act with the periods up to the next exchange)."""
        k, seq, next_exchange = 0, 0, 0
        per_period = self.cfg.lockstep_exchange == "period"
        while not self._done():
            if self._check_bus() and self._paused_in_safe_state():
                continue
            self._publish_state(k)
            if self._safe is None:          # no clock without the bus: the robot steps itself while leveling
                t = self.driver.now()
                if per_period:
                    self.io.tick(k, t, self.cfg.period)
                elif k >= next_exchange:
                    wake = self.io.tick(seq, t, self.cfg.period, "sense")
                    stamps = self._exchange_periods(wake)
                    # the act tick's acks are collected period by period (_apply_command): the robot steps
                    # each period once its command is in, while the servo computes the next
                    self.io.begin_tick(seq + 1, t, self.cfg.period, "act", stamps)
                    seq += 2
                    next_exchange = k + len(stamps)
                    self.stats.exchanges += 1
            self._apply_command()
            self._advance()
            k += 1
            self.stats.periods = k

    def _exchange_periods(self, wake: float | None) -> list[float]:
        """The driver times of this exchange's periods: from now up to (not including) the first period at
        which a stereo pair may be published or a participant asked to be woken, at most
        ``lockstep_max_periods``. A driver that cannot say when it captures next gets one period."""
        d = self.driver
        nxt = d.next_capture_time()
        if nxt is None:
            return d.period_times(1, self.cfg.period)
        events = [nxt if self.image_link is None else self.image_link.earliest_publication(nxt)]
        if wake is not None:
            events.append(wake)
        due = min(events)
        times = d.period_times(self.cfg.lockstep_max_periods + 1, self.cfg.period)
        n = next((i for i in range(1, len(times)) if times[i] >= due - 1e-9), len(times) - 1)
        return times[:n]

    def _nominal(self, k: int) -> float:
        """Realtime: the monotonic time at which period ``k`` is due, i.e. the instant the simulated state of
        period ``k`` stands for (stamps from it keep a constant offset to the simulated time between anchors,
        even when a late period is run back to back with the next ones)."""
        anchor, k_anchor = self._schedule
        return anchor + (k - k_anchor) * self.cfg.period

    def _anchor(self, wall: float, k: int) -> None:
        self._schedule = (wall, k)
        self.clock_anchors.append((self.driver.now(), wall))

    def _run_realtime(self) -> None:
        period, k = self.cfg.period, 0
        self._anchor(self.monotonic(), 0)
        anchor, k_anchor = self._schedule
        while not self._done():
            deadline = anchor + (k - k_anchor) * period
            now = self.monotonic()
            if now < deadline:
                if self.sleep(deadline - now):
                    break
            elif now - deadline > self.cfg.stall_threshold:
                self.stats.stalls += 1
                late = now - deadline
                missed = int(late / period + 1e-9)          # whole periods the world lived through meanwhile
                n_max = int(self.cfg.max_catch_up / period + 1e-9)
                k = self._catch_up(k, min(missed, n_max))
                if missed > n_max:                          # too long: the world pauses for the rest
                    self._anchor(now, k)
                    anchor, k_anchor = self._schedule
                    log.warning("realtime: period %d started %.1f ms late (stall): simulated %.0f ms of it, "
                                "re-anchoring", k, late * 1e3, n_max * period * 1e3)
                else:
                    log.warning("realtime: period %d started %.1f ms late (stall): simulated the missed %d "
                                "period(s) without publishing", k, late * 1e3, missed)
                if self._done():
                    break
            self._wall = self._nominal(k)
            self._check_bus()
            self._publish_state(k)
            self._apply_command()
            self._advance()
            k += 1
            self.stats.periods = k

    def _catch_up(self, k: int, n: int) -> int:
        """Step the world through ``n`` periods a stall took from us, publishing nothing (a burst of stale
        states would only mislead the services): the latest command is applied as it arrives, the ground
        truth file keeps its row per period. Returns the new period index."""
        for _ in range(n):
            if self._done():
                break
            self._wall = self._nominal(k)      # the instant this period stands for (command interpolation)
            self._record(publish=False)
            self._apply_command()
            self._advance()
            k += 1
            self.stats.periods = k
        return k
