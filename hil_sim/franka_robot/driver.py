"""A Franka Research 3 behind the driver contract, over libfranka's own protocol (``pylibfranka``).

Lifecycle, mapped onto libfranka:

============  ==================================================================================================
configure     start the 1 kHz process (``control.py``) and connect ``franka::Robot`` (TCP 1337 + the UDP stream);
              the state interfaces work (``read_once`` in the idle loop), brakes as the robot has them
activate      ``start_joint_position_control`` (joint impedance): the loop streams the smoothed 200 Hz targets
deactivate    the loop brings the reference to rest (ruckig, within the limits) and finishes the motion
cleanup,      the loop disconnects and the process exits
shutdown
error         a reflex (libfranka ``ControlException``: collision, a limit, ``communication_constraints_
              violation``...), a lost connection (``NetworkException``, or no state for ``state_timeout``), a
              measured joint beyond its limit, the loop process dying. The robot stops itself on a reflex; on a
              violation the driver detects, it tells the loop to stop (the arm still obeys). ``state_detail``
              names the cause, with libfranka's error flags.
on_error      ``automatic_error_recovery`` after a reflex, then disconnect: ``True`` (configure again) unless
              the recovery failed
============  ==================================================================================================

Clock: the robot's own (``RobotState.time``, 1 ms resolution), from 0 at configure. By itself no camera and no
ground truth; with ``world`` (mixed HIL, ``world.py``) the plate, the ball and the stereo head are simulated on
the measured flange pose, and ``capture()``/``ground_truth()``/``calibration()`` are the world's.
"""
from __future__ import annotations

import logging
import math
import multiprocessing as mp
import time
from typing import Any

import numpy as np

from ballplate_common.camera import StereoCalibration
from ballplate_common.kinematics import JointLimits
from hil_sim.driver import DriverConfig, FloatArray, JointStateSample, RobotDriver, StereoFrame

from . import control as C
from .config import FR3_DDDQ_MAX, FR3_DDQ_MAX, FR3_JOINT_NAMES, FrankaDriverConfig, fr3_limits

log = logging.getLogger("hil_sim.franka")


class FrankaFault(RuntimeError):
    """The robot or its connection failed; the message names the cause (the driver is then in ``error``)."""

    def __init__(self, kind: str, text: str, errors: list[str] | None = None):
        self.kind, self.errors = kind, list(errors or [])
        what = {"reflex": "FR3 reflex", "connection": "FR3 connection lost", "limit": "FR3 limit violated",
                "process": "FR3 1 kHz loop died"}.get(kind, "FR3 error")
        super().__init__(f"{what}: {text}" + (f" [{', '.join(self.errors)}]" if self.errors else ""))


_CTX: Any = None


def _context() -> Any:
    """One forkserver for the process: children start in ~0.1 s with the heavy modules already imported."""
    global _CTX
    if _CTX is None:
        _CTX = mp.get_context("forkserver")
        _CTX.set_forkserver_preload(["numpy", "ruckig", "pylibfranka", "hil_sim.franka_robot.control"])
    return _CTX


class FrankaDriver(RobotDriver):
    """The FR3 (or franka-sim) at ``config.robot_address``."""

    name = "franka"
    simulated = False
    config_class = FrankaDriverConfig

    def __init__(self, config: FrankaDriverConfig):
        super().__init__(config)
        self.config: FrankaDriverConfig = config
        self._limits = fr3_limits()
        self._proc: Any = None
        self._conn: Any = None
        self._shm: Any = None
        self._cmdbuf: Any = None
        self._lock: Any = None
        self._rid = 0
        self._replies: dict[int, tuple[bool, str]] = {}
        self._fault: FrankaFault | None = None
        self._t0 = 0.0
        self._seen = (-1.0, 0.0)     # (state seq, wall time it was first seen): staleness of the stream
        self._calib: StereoCalibration | None = None
        self._in_watchdog = False
        self.world: Any = None        # mixed HIL (config.world): the simulated plate, ball and head
        self._flange: Any = None

    # ------------------------------------------------------------------ description
    @property
    def joint_names(self) -> tuple[str, ...]:
        return FR3_JOINT_NAMES

    @property
    def limits(self) -> JointLimits:
        return self._limits

    def _arm_description(self):
        """The FR3 with the plate on its EE frame through ``tool``, from the posture measured at configure (the
        plate's centre stays where it was then); in a mixed-HIL cell the base where the cell put it."""
        from ballplate_common.kinematics import rpy_matrix

        from .config import fr3_description

        tool = np.eye(4)
        tool[:3, :3] = rpy_matrix(*self.config.tool_rpy)
        tool[:3, 3] = self.config.tool_xyz
        with self._lock:
            q = list(self._shm[C.S_Q:C.S_Q + 7])
        base = self._flange.base if self._flange is not None else None
        return fr3_description(q, tool, self.config.ee_link, base, stamp=self._now())

    @property
    def fault(self) -> FrankaFault | None:
        return self._fault

    def loop_stats(self) -> dict[str, float]:
        """The 1 kHz loop's figures: cycles, late cycles, worst gap, lowest command success rate, CCVs."""
        if self._shm is None:
            return {}
        with self._lock:
            return C.loop_stats(list(self._shm))

    # ------------------------------------------------------------------ the loop process
    def _pump(self) -> None:
        while self._conn is not None and self._conn.poll():
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] == "reply":
                self._replies[msg[1]] = (msg[2], msg[3])
            elif msg[0] == "fault":
                if self._fault is None:
                    self._fault = FrankaFault(msg[1], msg[2], msg[3])
                    log.error("%s", self._fault)
            elif msg[0] == "log":
                log.warning("1 kHz loop: %s", msg[1])

    def _request(self, name: str, arg: Any = None, timeout: float | None = None) -> None:
        self._rid += 1
        rid = self._rid
        self._conn.send((name, rid, arg))
        self._wait(rid, name, timeout)

    def _wait(self, rid: int, name: str, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or self.config.connect_timeout)
        while rid not in self._replies:
            self._pump()
            if rid in self._replies:
                break
            if self._fault is not None:
                raise self._fault
            if not self._proc.is_alive():
                self._pump()
                raise self._fault or FrankaFault("process", f"exited with code {self._proc.exitcode} during {name}")
            if time.monotonic() > deadline:
                raise FrankaFault("connection", f"no answer to {name} within {timeout or self.config.connect_timeout:.0f} s")
            self._conn.poll(0.01)
        ok, text = self._replies.pop(rid)
        if not ok:
            raise FrankaFault("connection" if name == "connect" else "error", text)

    def _check(self) -> None:
        """Raise the loop's fault, if any, or one for a dead loop or a silent stream."""
        self._pump()
        if self._fault is not None:
            raise self._fault
        if self._proc is None or not self._proc.is_alive():
            code = None if self._proc is None else self._proc.exitcode
            self._fault = FrankaFault("process", f"exit code {code}")
            raise self._fault
        seq, now = self._shm[C.S_SEQ], time.monotonic()
        if seq != self._seen[0]:
            self._seen = (seq, now)
        elif now - self._seen[1] > self.config.state_timeout:
            self._fault = FrankaFault("connection", f"no robot state for {now - self._seen[1]:.1f} s")
            raise self._fault

    def _start(self) -> None:
        ctx = _context()
        self._shm = ctx.RawArray("d", C.STATE_SIZE)
        self._cmdbuf = ctx.RawArray("d", C.COMMAND_SIZE)
        self._lock = ctx.Lock()
        self._conn, child = ctx.Pipe()
        lim, cfg = self._limits, self.config
        settings = {"velocity": list(cfg.velocity_scale * lim.velocity),
                    "acceleration": [cfg.acceleration_scale * a for a in FR3_DDQ_MAX],
                    "jerk": [cfg.jerk_scale * j for j in FR3_DDDQ_MAX],
                    "lower": list(lim.lower + cfg.position_margin), "upper": list(lim.upper - cfg.position_margin),
                    "period": cfg.control_period, "priority": cfg.loop_priority}
        self._fault, self._replies, self._rid = None, {}, 0
        self._proc = ctx.Process(target=C.control_main, name="fr3-1khz", daemon=True,
                                 args=(cfg.robot_address, cfg.realtime, settings, self._shm, self._cmdbuf,
                                       self._lock, child))
        self._proc.start()
        child.close()
        self._wait(0, "connect")
        self._seen = (self._shm[C.S_SEQ], time.monotonic())

    def _stop(self) -> None:
        if self.world is not None:
            if self.world.state in ("unconfigured", "inactive", "active"):
                self.world.shutdown()
            self.world = self._flange = None
        if self._proc is None:
            return
        stats = self.loop_stats()
        log.info("1 kHz loop: %d cycles, %d late, worst gap %.1f ms, lowest command success rate %.2f, "
                 "%d communication constraints violation(s)", stats["cycles"], stats["late_cycles"],
                 stats["max_gap_ms"], stats["min_command_success_rate"],
                 stats["communication_constraints_violations"])
        try:
            if self._proc.is_alive():
                self._conn.send(("shutdown", -1, None))   # a loop after a fault still answers this
        except OSError:
            pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        self._conn.close()
        self._proc = self._conn = None

    # ------------------------------------------------------------------ lifecycle
    def _on_configure(self) -> None:
        self._start()
        self._t0 = float(self._shm[C.S_TIME])
        if self.config.world:
            self._build_world()
        if self._calib is None:   # the contract wants a calibration: the station's nominal head (no camera here)
            from ballplate_common.station import DEFAULT_STATION

            self._calib = DEFAULT_STATION.stereo_rig().build()

    def _on_activate(self) -> None:
        self._check()
        self._request("activate")

    def _on_deactivate(self) -> None:
        self._check()
        self._request("deactivate")

    def _on_cleanup(self) -> None:
        self._stop()

    def _on_shutdown(self) -> None:
        self._stop()

    # ------------------------------------------------------------------ mixed HIL
    def _build_world(self) -> None:
        import dataclasses

        from ballplate_common.kinematics import rpy_matrix
        from ballplate_common.station import DEFAULT_STATION
        from hil_sim.kinematic_robot.config import KinematicDriverConfig
        from hil_sim.kinematic_robot.driver import KinematicRobotDriver

        from .world import FlangeArm, pose_from_column_major

        cfg, st = self.config, DEFAULT_STATION
        shared = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(DriverConfig)}
        shared["initial_tilt"] = (0.0, 0.0)     # the plate's tilt is the arm's, not the world's to choose
        world = KinematicRobotDriver(KinematicDriverConfig(**shared), station=st)
        tool = np.eye(4)
        tool[:3, :3] = rpy_matrix(*cfg.tool_rpy)
        tool[:3, 3] = cfg.tool_xyz
        with self._lock:
            flange = pose_from_column_major(self._shm[C.S_TEE:C.S_TEE + 16])
        # the FR3's base in the cell: its plate, as it stands now, at the nominal centre with its x along the
        # cell's (the core's ball model holds the plate's yaw at zero, as the servo does)
        plate = flange @ tool
        yaw = math.atan2(plate[1, 0], plate[0, 0])
        base = np.eye(4)
        base[:2, :2] = [[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]
        base[:3, 3] = np.array(st.plate_center) - base[:3, :3] @ plate[:3, 3]
        arm = FlangeArm(base, tool, world.arm.limits, world.arm.joint_names,
                        lambda: (world.physics_steps + 1) * world.physics_dt)
        arm.add(0.0, flange)
        world.arm = arm
        world.configure()
        self.world, self._flange = world, arm

    def _advance_world(self) -> None:
        """Step the world to the robot's clock, the plate on the measured flange pose."""
        from .world import pose_from_column_major

        w = self.world
        with self._lock:
            t = float(self._shm[C.S_TIME]) - self._t0
            flange = pose_from_column_major(self._shm[C.S_TEE:C.S_TEE + 16])
        self._flange.add(t, flange)
        n = int(round((t - w.now()) / w.physics_dt))
        if n > 0:
            w.step(n * w.physics_dt)

    @property
    def has_ground_truth(self) -> bool:
        return self.world is not None

    def ground_truth(self):
        self._require("ground_truth()", ("inactive", "active"))
        if self.world is None:
            return None
        self._advance_world()
        return self.world.ground_truth()

    def _on_error(self, reason: str) -> bool:
        ok = True
        kind = self._fault.kind if self._fault is not None else "error"
        if self._proc is not None and self._proc.is_alive() and kind in ("reflex", "limit", "error"):
            try:
                self._fault = None
                self._request("recover", timeout=5.0)
                log.info("automatic error recovery done")
            except Exception as exc:
                log.error("automatic error recovery failed: %s", exc)
                ok = False
        self._fault = None
        self._stop()
        return ok

    # ------------------------------------------------------------------ state interfaces
    def _now(self) -> float:
        t = float(self._shm[C.S_TIME]) - self._t0
        if not self._in_watchdog and self.state == "active":
            # no step() calls the watchdog here: whoever looks at the arm's clock does (the loop process itself
            # never extrapolates a target beyond one control period, so the arm stops even if we stall)
            self._in_watchdog = True
            try:
                self.check_watchdog()
            finally:
                self._in_watchdog = False
        return t

    def _snapshot(self) -> tuple[float, FloatArray, FloatArray, FloatArray]:
        with self._lock:
            s = list(self._shm)
        return (s[C.S_TIME] - self._t0, np.array(s[C.S_Q:C.S_Q + 7]), np.array(s[C.S_DQ:C.S_DQ + 7]),
                np.array(s[C.S_TAU:C.S_TAU + 7]))

    def _read(self) -> JointStateSample:
        self._check()
        t, q, dq, tau = self._snapshot()
        lim, tol = self._limits, self.config.limit_tolerance
        bad = np.flatnonzero((q < lim.lower - tol) | (q > lim.upper + tol))
        fast = np.flatnonzero(np.abs(dq) > self.config.velocity_tolerance * lim.velocity)
        if bad.size or fast.size:
            j = int(bad[0] if bad.size else fast[0])
            what = (f"joint {j + 1} at {q[j]:.4f} rad, outside [{lim.lower[j]:.4f}, {lim.upper[j]:.4f}]" if bad.size
                    else f"joint {j + 1} at {dq[j]:.3f} rad/s, beyond {self.config.velocity_tolerance:g} x "
                         f"{lim.velocity[j]:.2f}")
            self._fault = FrankaFault("limit", f"measured {what}; stopping")
            try:
                self._conn.send(("stop", -1, None))   # the arm still obeys: bring it to rest
            except OSError:
                pass
            raise self._fault
        if self.world is not None:
            self._advance_world()
        return JointStateSample(t, self.joint_names, q, dq, tau)

    def ee_pose(self) -> FloatArray:
        """``RobotState.O_T_EE``: the measured end-effector pose in the base frame, by the robot's own forward
        kinematics (the FCI: the flange composed with the EE frame set in Desk; franka-sim 1.1.7: link 7's
        frame, 0.107 m short of the flange, whatever EE is set)."""
        from .world import pose_from_column_major

        self._require("ee_pose()", ("inactive", "active"))
        with self._lock:
            return pose_from_column_major(self._shm[C.S_TEE:C.S_TEE + 16])

    def _measured_position(self) -> FloatArray:
        return self._snapshot()[1]

    def _capture(self) -> StereoFrame | None:
        if self.world is None:
            return None
        self._advance_world()
        return self.world.capture()

    def _calibration(self) -> StereoCalibration:
        if self.world is not None:
            return self.world.calibration()
        assert self._calib is not None
        return self._calib

    # ------------------------------------------------------------------ command interface
    def _send(self, q: FloatArray, v: FloatArray) -> None:
        with self._lock:
            self._cmdbuf[C.C_Q:C.C_Q + 7] = [float(x) for x in q]
            self._cmdbuf[C.C_V:C.C_V + 7] = [float(x) for x in v]
            self._cmdbuf[C.C_TIME] = self._shm[C.S_TIME]
            self._cmdbuf[C.C_SEQ] += 1

    def _on_write(self, q: FloatArray, v: FloatArray) -> None:
        self._check()
        self._send(q, v)

    def _on_hold(self, q: FloatArray) -> None:
        if self._proc is not None:
            self._send(q, np.zeros(7))

    # ------------------------------------------------------------------ fault injection (tests)
    def inject(self, what: str, arg: Any) -> None:
        """Test hook, passed to the loop: ``("stall", seconds)`` makes it miss cycles; ``("raw", q)`` sends one
        unsmoothed joint command (a jump the FCI answers with a reflex)."""
        self._conn.send((what, -1, arg))
