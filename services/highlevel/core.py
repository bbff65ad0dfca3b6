"""The high level's per-frame logic (the paper's Xubuntu computer), without a bus: stereo vision, Kalman filter,
planner, IPBC/PID, allocation to plate roll/pitch, plus orientation odometry and correction maneuvers (beyond
the paper). :meth:`HighLevel.on_frame` takes one stereo pair (or None for a frame time without images) and the
joint state measured at or before it and returns the plate setpoint; :mod:`.service` puts it on Zenoh.

Phases::

    acquiring --(filter converged on a ball at rest)--> planning --> tracking --(trajectory over)--> settling
    settling --(settled, orientation error > tolerance)--> correcting --> settling --(settled)--> done
               (a correction is a straight nudge to a rest point beside the goal when that does it within
                ``nudge_limit``, else a path back to the goal planned from where the ball is)
    any active phase --(no measurement for coast_limit)--> stopped (level setpoints; the ball is held
                                                             where it is seen again)
    any active phase --(servo watchdog tripped)--> stopped (the servo is there: the ball is braked to rest
                                                   where it is seen and held, as after vision loss)
    any active phase --(servo gone)--> stopped (no setpoints at all)

(active: tracking, correcting, settling, done; acquiring only ever asks for a level plate.)

``coasting`` is reported instead of the phase while the filter runs without measurements.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ballplate_common import messages as msgs
from ballplate_common.camera import StereoCalibration
from ballplate_common.control import IPBC, PID, IPBCGains, PIDGains, allocate, force_from_tilt
from ballplate_common.arm import ArmSetup
from ballplate_common.kinematics import ArmModel
from ballplate_common.plate import roll_pitch
from ballplate_common.rotations import geodesic_distance
from ballplate_common.vision.orientation import OrientationVision

from . import checkpoint
from .config import HighLevelConfig
from .estimator import BallEstimator, Estimate, Vision
from .files import RunFiles
from .fusion import FusedOrientation
from .inputs import Refusal, calibration_refusal, images_refusal, joint_state_refusal, servo_status_refusal
from .maneuver import Maneuver
from .odometry import OrientationOdometry
from .planning import Correction, ManeuverPlanner, NoPlan, PlanRefused
from .servo_watch import ServoWatch
from .state import HighLevelState, Rebuild, StateView

log = logging.getLogger("ballplate.high-level")

ACTIVE = ("tracking", "correcting", "settling", "done")   # phases in which the ball is being controlled
MAX_RATE_FF = 2.0   # rad/s: the setpoint's rate feed-forward is clipped to this


def _default_vision(config: HighLevelConfig) -> Callable[[StereoCalibration], Vision]:
    def make(calib: StereoCalibration) -> Vision:
        from ballplate_common.vision.pipeline import StereoBallTracker, VisionConfig

        return StereoBallTracker(calib, config.params, VisionConfig.from_dict(config.vision))
    return make


class HighLevel:
    """The high level's per-frame logic. Deterministic given its inputs (no clock, no threads). What a checkpoint
    carries is :attr:`state`; the rest is this process's (the calibration, the latest outputs, counters)."""

    # the run state that readers (the service, the bench, the tests) look at, as attributes
    phase = StateView()
    detail = StateView()
    command = StateView()
    frames = StateView()
    seq = StateView()
    corrections = StateView()
    maneuver = StateView()
    odometry = StateView()
    controller = StateView()
    hold_point = StateView()
    refused = StateView()
    last_stamp = StateView("stamp")   # frame clock (bus clock; realtime: our arrival clock)

    def __init__(self, config: HighLevelConfig, vision_factory: Callable[[StereoCalibration], Vision] | None = None,
                 arm: ArmModel | None = None, setup: ArmSetup | None = None):
        """``setup``: the arm (the service passes the robot's description); else ``arm`` with the station's
        plate centre; else the station's arm."""
        self.cfg = config
        self.params = config.params
        self.M = config.params.reduced_mass
        setup = setup or ArmSetup.from_station(config.station, arm=arm)
        self.arm = setup.arm
        self.nominal_world_from_plate = np.eye(4)
        self.nominal_world_from_plate[:3, 3] = setup.plate_center
        self.vision_factory = vision_factory or _default_vision(config)
        self.calibration: StereoCalibration | None = None
        g = config.controller_gains
        self.state = HighLevelState(
            odometry=(FusedOrientation if config.ball_markers else OrientationOdometry)(
                config.initial_R, config.params.rho, config.odometry_min_step),
            controller=(IPBC(IPBCGains(**g), config.params) if config.controller == "ipbc"
                        else PID(PIDGains(**g), config.params)))
        self.orientation_vision: OrientationVision | None = None   # the marked ball's (set with the calibration)
        self.orientation_seen = False       # this frame's visual orientation was fused
        self.planner = ManeuverPlanner(config)
        self.goal = self.planner.goal
        self.goal_R = self.planner.goal_R
        self.frame_image_stamp: float | None = None  # capture stamp of this frame's pair (None: a frame without one)
        self.image_latency = 0.0                     # s from the last pair's capture to its frame time
        self.first_setpoint_stamp: float | None = None
        self.servo = ServoWatch(config.servo_trip_grace)
        self.rejected = 0
        self.reject_reasons: dict[str, int] = {}
        self.external_rejections: Callable[[], int] = lambda: 0
        self.estimate: Estimate | None = None
        self.last_estimate_msg: msgs.BallEstimate | None = None
        self.last_status: msgs.HighLevelStatus | None = None
        self.reference_point: np.ndarray | None = None
        self.tracking_error = 0.0
        self.resumed_from: float | None = None
        self._resume_candidate: dict[str, Any] | None = None
        self._started = False
        if config.run_dir and config.resume:
            try:
                self._resume_candidate = checkpoint.load(Path(config.run_dir) / "checkpoint.json")
            except checkpoint.CheckpointError as exc:
                log.error("cannot resume: %s; starting afresh", exc)
        self.files = RunFiles(config.run_dir) if config.run_dir else None

    @property
    def estimator(self) -> BallEstimator | None:
        return self.state.estimator.current

    def start(self, stamp: float) -> bool:
        """At the first frame: resume from the checkpoint if it belongs to this run (it is older than this
        frame by at most ``resume_max_gap``: a new run restarts the simulated clock, a stale file from
        yesterday is far older), else start afresh. True if resumed."""
        self._started = True
        saved, self._resume_candidate = self._resume_candidate, None
        resumed = False
        if saved is not None:
            gap = stamp - float(saved["stamp"])
            if 0.0 < gap <= self.cfg.resume_max_gap:
                self.restore(saved)
                resumed = True
            else:
                log.warning("checkpoint at t=%.3f is not from this run (first frame at t=%.3f): starting afresh",
                            float(saved["stamp"]), stamp)
        if self.files is not None:
            self.files.open_csv(append=resumed)
        return resumed

    # ------------------------------------------------------------------ bookkeeping
    def reject(self, reason: str, detail: str = "") -> None:
        self.rejected += 1
        n = self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        if n <= 5 or n % 1000 == 0:
            log.warning("rejected %s #%d %s", reason, n, detail)

    @property
    def rejected_total(self) -> int:
        return self.rejected + self.external_rejections()

    def _set_phase(self, phase: msgs.HighLevelPhase, detail: str, stamp: float) -> None:
        s = self.state
        if phase != s.phase:
            log.info("t=%.3f phase %s -> %s%s", stamp, s.phase, phase, f" ({detail})" if detail else "")
        s.phase, s.detail = phase, detail
        self.save_checkpoint()

    def stop(self, reason: str, stamp: float, command_level: bool) -> None:
        """End the maneuver: keep commanding ourselves (``command_level``: a level plate, and the ball held where
        it is seen again, see :meth:`_hold_setpoint`), or leave the plate to the servo entirely."""
        self.state.command = command_level
        self.state.hold_point = None
        self._set_phase("stopped", reason, stamp)

    # ------------------------------------------------------------------ inputs other than frames
    def set_calibration(self, msg: msgs.StereoCalibrationMsg) -> bool:
        """Accept the first plausible calibration; refuse later different ones (the vision's locks and
        geometry were built on the first)."""
        calib = StereoCalibration.from_msg(msg)
        why = calibration_refusal(calib, self.calibration)
        if why is not None:
            self.reject(why)
            return False
        if self.calibration is not None:   # the same one again
            return True
        self.calibration = calib
        self.state.estimator.attach(BallEstimator(self.vision_factory(calib),
                                                  position_std=self.cfg.acquire_position_std,
                                                  rest_speed=self.cfg.acquire_speed))
        log.info("calibration received (baseline %.3f m, %dx%d)", calib.baseline, calib.left.width,
                 calib.left.height)
        return True

    def _accepted(self, refusal: Refusal | None) -> bool:
        if refusal is not None:
            self.reject(*refusal)
        return refusal is None

    def check_joint_state(self, js: msgs.JointState) -> bool:
        return self._accepted(joint_state_refusal(js, self.arm))

    def check_images(self, img: msgs.StereoImagePair) -> bool:
        return self._accepted(images_refusal(img, self.calibration, self.state.image_stamp))

    def on_servo_status(self, st: msgs.ServoStatus, available: float) -> bool:
        """Queue a servo status; it is looked at by the first frame stamped after ``available`` (in the frame
        clock: the status's stamp, simulated time in lockstep, the monotonic clock in realtime)."""
        if not self._accepted(servo_status_refusal(st)):
            return False
        self.servo.add(st, available)
        return True

    def on_servo_alive(self, alive: bool) -> None:
        self.servo.on_alive(alive)

    # ------------------------------------------------------------------ the frame
    def world_from_plate(self, joint_state: msgs.JointState | None) -> np.ndarray:
        if joint_state is None:
            return self.nominal_world_from_plate
        return self.arm.world_from_plate(np.asarray(joint_state.position, float))

    def on_frame(self, images: msgs.StereoImagePair | None, joint_state: msgs.JointState | None,
                 stamp: float | None = None) -> msgs.PlateSetpoint | None:
        """One frame: estimate, advance the phase machine, return the setpoint (None: do not command).

        ``images`` None means a frame time passed without a stereo pair (then ``stamp`` is required);
        ``joint_state`` is the latest one stamped at or before the images (None: the nominal plate pose).
        ``stamp`` is the frame time, by default the images' capture stamp (on the bus clock: simulated time in
        lockstep, the monotonic clock in realtime); the setpoint is stamped with it.
        """
        s = self.state
        if images is not None:
            if not self.check_images(images):
                return None
            if stamp is None:
                stamp = images.stamp
        if stamp is None or not math.isfinite(stamp):
            raise ValueError("a frame without images needs a stamp")
        if not self._started:
            self.start(stamp)
        if s.stamp is not None and stamp <= s.stamp:
            self.reject("stale frame", f"{stamp:.4f}")
            return None
        if joint_state is not None and not self.check_joint_state(joint_state):
            joint_state = None
        dt = self.cfg.frame_period if s.stamp is None else stamp - s.stamp
        s.stamp = stamp
        if images is not None:
            s.image_stamp = images.stamp
        self.frame_image_stamp = images.stamp if images is not None else None
        if images is not None:   # capture -> frame time (lockstep: the image latency; realtime: 0)
            self.image_latency = min(max(stamp - images.stamp, 0.0), 0.2)
        s.frames += 1
        T_wp = self.world_from_plate(joint_state)
        tilt = roll_pitch(T_wp[:3, :3])
        u_acc = force_from_tilt(*tilt, self.params) / self.M if self.cfg.use_tilt_input else None

        est: Estimate | None = None
        estimator = self.estimator
        if estimator is not None:
            if images is not None:
                left = np.frombuffer(images.left, np.uint8).reshape(images.height, images.width)
                right = np.frombuffer(images.right, np.uint8).reshape(images.height, images.width)
                est = estimator.frame(left, right, T_wp, stamp, u_acc)
            else:
                est = estimator.blackout(stamp, u_acc)
            if est.accepted:
                s.odometry.update(est.position)
            if isinstance(s.odometry, FusedOrientation):
                self.orientation_seen = False
                s.odometry.predict_to(stamp)
                if images is not None and est.accepted and est.measured is not None:
                    self._see_orientation(left, right, T_wp, est.measured, est.position)
        self.estimate = est

        setpoint = self._advance(est, stamp, dt, images is not None)
        self._publishables(est, stamp, setpoint)
        if self.cfg.checkpoint_every and s.frames % self.cfg.checkpoint_every == 0:
            self.save_checkpoint()
        return setpoint

    def _see_orientation(self, left: np.ndarray, right: np.ndarray, T_wp: np.ndarray, measured: np.ndarray,
                         position: np.ndarray) -> None:
        """The marked ball: its orientation measured in this pair (at the vision's centre), fused when good.
        It is the orientation with the ball at the filtered ``position``, not at the odometry's last vertex (up
        to 1 mm behind): compared and fused there, the roll in between is not counted twice."""
        if self.orientation_vision is None:
            assert self.calibration is not None
            self.orientation_vision = OrientationVision(self.calibration, self.params.rho)
        odometry = self.state.odometry
        assert isinstance(odometry, FusedOrientation)
        R_wp = T_wp[:3, :3]
        c_world = R_wp @ np.asarray(measured, float) + T_wp[:3, 3]
        seen = self.orientation_vision.estimate(left, right, c_world, prior=R_wp @ odometry.at(position))
        if seen.ok and seen.R is not None:
            self.orientation_seen = odometry.correct(odometry.to_vertex(R_wp.T @ seen.R, position),
                                                     sigma=max(0.02, seen.rms_rad), confident=seen.unambiguous)

    def _advance(self, est: Estimate | None, stamp: float, dt: float, had_images: bool) -> msgs.PlateSetpoint | None:
        cfg, s = self.cfg, self.state
        why = self.servo.check(stamp, self.first_setpoint_stamp)
        if why is not None and s.phase in ACTIVE:
            # A watchdog trip means our setpoints came late, not that the servo is gone: left alone, the ball
            # would roll on the level plate and off it, so it is braked to rest where it is seen and held there
            # (the servo follows setpoints again as soon as they arrive). Servo gone: nothing to command.
            self.stop(why, stamp, command_level=self.servo.alive)
        elif why is not None and s.phase == "stopped" and s.command and not self.servo.alive:
            s.command = False   # (holding the ball after a blackout or a trip) the servo is gone
            s.detail = why
        # while acquiring we only ask for a level plate, which is what a tripped servo does: keep asking
        self.reference_point = None
        if s.phase == "stopped":
            return self._hold_setpoint(est, stamp, dt) if s.command else None

        if s.phase == "acquiring":
            if self.estimator is None:
                s.detail = "waiting for the stereo calibration"
            elif est is None or not est.valid:
                s.detail = "looking for the ball" if had_images else "no images"
            if est is not None and est.converged:
                s.acquire_streak += 1
                s.detail = f"ball at rest, converging ({s.acquire_streak}/{cfg.acquire_frames})"
            else:
                s.acquire_streak = 0
            if est is None or s.acquire_streak < max(cfg.acquire_frames, 1):
                return self._setpoint(stamp, 0.0, 0.0)
            self._set_phase("planning", "", stamp)
            if not self._plan_main(est, stamp):
                return self._setpoint(stamp, 0.0, 0.0)
        if est is None:   # resumed into an active phase before the calibration came: the servo's watchdog holds
            s.detail = "waiting for the stereo calibration"
            return None

        if est.coasting_for > cfg.coast_limit:
            self.stop(f"vision lost for {est.coasting_for:.2f} s (coast limit {cfg.coast_limit:.2f} s)", stamp,
                      command_level=True)
            return self._setpoint(stamp, 0.0, 0.0)

        m = s.maneuver
        assert m is not None
        t = stamp - m.t0
        if s.phase in ("tracking", "correcting") and not cfg.is_regulation and t >= m.reference.duration:
            self._set_phase("settling", "", stamp)
            s.settle_started, s.settled_since = stamp, None
        if s.phase in ("settling", "done") or cfg.is_regulation:
            q_d, qd_d, qdd_d = self.rest_target.copy(), np.zeros(2), np.zeros(2)
        else:
            q_d, qd_d, qdd_d = m.reference.sample(t)

        settled = self._settle_update(est, stamp)
        if s.phase == "tracking" and cfg.is_regulation and settled:
            self._set_phase("done", f"regulated to {self.goal.tolist()}", stamp)
        elif s.phase == "settling":
            timed_out = stamp - (s.settle_started or stamp) > cfg.settle_timeout
            if settled or timed_out:
                self._after_settling(est, stamp, timed_out)
                if s.phase == "correcting":
                    q_d, qd_d, qdd_d = s.maneuver.reference.sample(0.0)   # type: ignore[union-attr]

        u = s.controller.update(est.position, self.M * est.velocity, q_d, qd_d, qdd_d, max(dt, 0.0),
                                saturated=s.last_allocation_saturated)
        alloc = allocate(u, self.params, cfg.max_tilt)
        s.last_allocation_saturated = alloc.saturated
        self.reference_point = np.asarray(q_d, float)
        self.tracking_error = float(np.linalg.norm(est.position - q_d))
        return self._setpoint(stamp, alloc.roll, alloc.pitch, dt)

    def _hold_setpoint(self, est: Estimate | None, stamp: float, dt: float) -> msgs.PlateSetpoint:
        """Stopped by us (vision lost, planning failed, a servo watchdog trip): a level plate while the ball is
        not seen; once it is (a fused measurement), regulate it to rest where it was first seen again and keep
        it there, closed loop (a ball left rolling on a level plate would roll off). Level again after
        ``coast_limit`` s blind."""
        s = self.state
        if est is not None and est.accepted and s.hold_point is None:
            h = self.params.workspace_half - 0.03
            s.hold_point = np.clip(np.asarray(est.position, float), -h, h)
            s.detail = (s.detail + f"; holding the ball at ({s.hold_point[0]:.3f}, "
                        f"{s.hold_point[1]:.3f})")[:200]
            log.info("t=%.3f stopped: ball seen, holding it at %s", stamp, np.round(s.hold_point, 4).tolist())
        if s.hold_point is None or est is None or not est.valid or est.coasting_for > self.cfg.coast_limit:
            return self._setpoint(stamp, 0.0, 0.0)
        z = np.zeros(2)
        u = s.controller.update(est.position, self.M * est.velocity, s.hold_point, z, z, max(dt, 0.0),
                                saturated=s.last_allocation_saturated)
        alloc = allocate(u, self.params, self.cfg.max_tilt)
        s.last_allocation_saturated = alloc.saturated
        self.reference_point = s.hold_point.copy()
        self.tracking_error = float(np.linalg.norm(est.position - s.hold_point))
        return self._setpoint(stamp, alloc.roll, alloc.pitch, dt)

    @property
    def rest_target(self) -> np.ndarray:
        """Where the ball is to come to rest: the goal, or beside it after a nudge (the nudge's end)."""
        m = self.state.maneuver
        return np.asarray(m.waypoints[-1], float) if m is not None and m.kind == "nudge" else self.goal

    def _settle_update(self, est: Estimate, stamp: float) -> bool:
        s = self.state
        ok = (est.accepted and est.mean_speed <= self.cfg.settle_speed
              and float(np.linalg.norm(est.position - self.rest_target)) <= self.cfg.settle_tolerance)
        if not ok:
            s.settled_since = None
            return False
        if s.settled_since is None:
            s.settled_since = stamp
        return stamp - s.settled_since >= self.cfg.settle_time - 1e-9

    def _after_settling(self, est: Estimate, stamp: float, timed_out: bool) -> None:
        s = self.state
        note = f"not settled within {self.cfg.settle_timeout:.0f} s" if timed_out else "settled"
        if self.goal_R is not None and not self.cfg.is_regulation:
            err = s.odometry.error_to(self.goal_R)
            if err > self.cfg.orientation_tolerance:
                if s.corrections < self.cfg.max_corrections:
                    correction = self.planner.nudge(est.position, s.odometry, err)
                    if correction is None:
                        correction = self.planner.correction(est.position, s.odometry, stamp, err)
                    if correction is not None:
                        self._start_correction(correction, stamp)
                        return
                    note += "; correction planning failed"
                else:
                    note += f"; orientation error {err:.3f} rad after {s.corrections} correction(s)"
            else:
                note += f"; orientation error {err:.3f} rad"
        self._set_phase("done", note, stamp)

    # ------------------------------------------------------------------ maneuvers
    def _plan_main(self, est: Estimate, stamp: float) -> bool:
        s = self.state
        start = est.position.copy()
        try:
            s.maneuver, detail = self.planner.main(start, s.odometry, stamp)
        except NoPlan as exc:
            if isinstance(exc, PlanRefused):
                s.refused = str(exc)
                log.error("t=%.3f %s", stamp, s.refused)
            self.stop(str(exc), stamp, command_level=True)
            return False
        s.plan_record = self.planner.record(start, s.maneuver.waypoints, s.odometry.R, stamp)
        if self.files:
            self.files.write_plan(s.plan_record)
        self._set_phase("tracking", detail, stamp)
        return True

    def _start_correction(self, c: Correction, stamp: float) -> None:
        """Track the correction as correction N (recorded in plan.json), phase correcting."""
        s = self.state
        s.corrections += 1
        s.maneuver = Maneuver(c.kind, c.waypoints, stamp, c.reference)
        assert s.plan_record is not None
        s.plan_record["corrections"].append([[float(x), float(y)] for x, y in c.waypoints])
        if self.files:
            self.files.write_plan(s.plan_record)
        self._set_phase("correcting", f"correction {s.corrections}: {c.detail}", stamp)

    # ------------------------------------------------------------------ outputs
    def _setpoint(self, stamp: float, roll: float, pitch: float, dt: float = 0.0) -> msgs.PlateSetpoint:
        s = self.state
        rr = pr = 0.0
        if dt > 0 and self.cfg.rate_feedforward:
            rr = float(np.clip((roll - s.last_setpoint[0]) / dt, -MAX_RATE_FF, MAX_RATE_FF))
            pr = float(np.clip((pitch - s.last_setpoint[1]) / dt, -MAX_RATE_FF, MAX_RATE_FF))
        s.last_setpoint = (roll, pitch)
        s.seq += 1
        if self.first_setpoint_stamp is None:
            self.first_setpoint_stamp = stamp
        return msgs.PlateSetpoint(stamp=stamp, seq=s.seq, roll=float(roll), pitch=float(pitch),
                                  roll_rate=rr, pitch_rate=pr)

    @property
    def reported_phase(self) -> msgs.HighLevelPhase:
        e = self.estimate
        if self.state.phase in ACTIVE and e is not None and e.valid and not e.accepted:
            return "coasting"
        return self.state.phase

    def _publishables(self, est: Estimate | None, stamp: float, sp: msgs.PlateSetpoint | None) -> None:
        s = self.state
        R = s.odometry.R
        meas = est.measured if est is not None and est.measured is not None else None
        pos = est.position if est is not None else np.zeros(2)
        vel = est.velocity if est is not None else np.zeros(2)
        if isinstance(s.odometry, FusedOrientation) and est is not None and est.valid:
            # the filter's position is the ball's at the pair's capture, ``image_latency`` before this frame
            # time: the orientation reported is where the ball has rolled by now (0.045 rad at 3 rad/s, 15 ms)
            R = s.odometry.at(pos + vel * self.image_latency)
        self.last_estimate_msg = msgs.BallEstimate(
            stamp=stamp, seq=s.frames, x=float(pos[0]), y=float(pos[1]), vx=float(vel[0]), vy=float(vel[1]),
            measured=[] if meas is None else [float(v) for v in meas],
            orientation=[float(v) for v in R.ravel()], tracking=bool(est is not None and est.tracking))
        m = s.maneuver
        seg, progress = 0, 0.0
        if m is not None:
            t = stamp - m.t0
            seg = int(m.reference.segment_at(t))
            progress = 1.0 if m.reference.duration <= 0 else float(min(max(t / m.reference.duration, 0.0), 1.0))
        ref = self.reference_point
        orient_err = geodesic_distance(R, self.goal_R) if self.goal_R is not None else 0.0
        self.last_status = msgs.HighLevelStatus(
            stamp=stamp, seq=s.frames, phase=self.reported_phase, segment=seg, progress=progress,
            reference=[] if ref is None else [float(v) for v in ref],
            tracking_error=self.tracking_error if ref is not None else 0.0,
            orientation_error=float(orient_err), rejected=self.rejected_total, done=s.phase == "done",
            detail=s.detail[:200])
        if self.files:
            self.files.estimates_row(stamp, pos, vel, meas, ref, sp, orient_err if self.goal_R is not None else None,
                                     self.reported_phase, R, self.orientation_seen, self.frame_image_stamp)

    # ------------------------------------------------------------------ checkpoint
    def save_checkpoint(self) -> None:
        """Write the run state (from the first frame on: before it there is nothing to resume)."""
        if self.files is None or not self.cfg.checkpoint_every or not self._started or self.state.stamp is None:
            return
        try:
            checkpoint.save(self.files.checkpoint_path, self.state.to_dict())
        except (OSError, checkpoint.CheckpointError) as exc:
            log.error("checkpoint not written: %s", exc)

    def restore(self, d: dict[str, Any]) -> None:
        """Continue from a checkpoint: same phase, same plan and trajectory start (so the reference continues
        at the current time), same filter, odometry and controller integral; the image locks are not kept
        (the ball is re-acquired by Hough) and the servo-trip grace starts again with our first setpoint."""
        s = self.state
        s.restore(d, Rebuild(self.goal, self.planner.limits))
        if s.phase == "planning":   # killed between planning and tracking: plan again
            s.phase, s.maneuver = "acquiring", None
        self.resumed_from = s.stamp
        log.info("resumed from checkpoint at t=%.3f in phase %s", s.stamp, s.phase)

    def close(self) -> None:
        if self.files is not None:
            self.files.close()
