"""The joint servo: IK accuracy, tilt / rate / joint limits, the determinism rule, and the watchdog in lockstep
against a real servo subprocess (a Zenoh router, a fake clock master and robot, a fake high level)."""
from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ballplate_common import keys
from ballplate_common import messages as m
from ballplate_common.plate import roll_pitch
from services.servo.config import ConfigError, ServoConfig
from ballplate_runtime.tick_guard import TickGuard
from services.servo.service import DeadlineTimer, ServoCore
from tests.support import serve_station_arm

DT = 0.005


@pytest.fixture(scope="module")
def arm():
    return ServoConfig().station.arm_model()


def joint_state(arm, q, t: float = 0.0) -> m.JointState:
    return m.JointState(stamp=t, name=list(arm.joint_names), position=[float(v) for v in q],
                        velocity=[0.0] * arm.dof, effort=[0.0] * arm.dof)


def make_core(arm, **overrides) -> ServoCore:
    core = ServoCore(replace(ServoConfig(), **overrides), arm)
    core.on_joint_state(joint_state(arm, core.home))
    return core


def run_ticks(core: ServoCore, t0: float, n: int, follow: bool = True):
    """n ticks from t0; with ``follow`` the joints reach each command exactly (a kinematic robot)."""
    cmds = []
    for k in range(n):
        t = t0 + k * DT
        cmd = core.step(t)
        cmds.append(cmd)
        if follow and cmd is not None:
            core.on_joint_state(joint_state(core.arm, cmd.position, t))
    return cmds


def plate_tilt(arm, q) -> tuple[np.ndarray, np.ndarray]:
    T = arm.world_from_plate(np.asarray(q, float))
    return np.array(roll_pitch(T[:3, :3])), T[:3, 3]


# --------------------------------------------------------------------------------------------- IK level
@pytest.mark.parametrize("roll,pitch", [(0.05, -0.08), (-0.17, 0.17), (0.0, 0.1), (0.12, 0.0)])
def test_static_setpoint_puts_the_plate_at_the_commanded_tilt(arm, roll, pitch):
    core = make_core(arm)
    assert core.offer_setpoint(m.PlateSetpoint(stamp=0.0, roll=roll, pitch=pitch), 0.0)
    # keep the setpoint fresh; 1 s is enough for any tilt up to 10 deg at 1.5 rad/s
    cmds = []
    for k in range(1, 201):
        if k % 4 == 0:
            core.offer_setpoint(m.PlateSetpoint(stamp=k * DT - 1e-4, roll=roll, pitch=pitch), k * DT - 1e-4)
        cmds += run_ticks(core, k * DT, 1)
    tilt, centre = plate_tilt(arm, cmds[-1].position)
    assert core.mode == "tracking"
    assert np.max(np.abs(tilt - [roll, pitch])) < 2e-4            # 0.2 mrad
    assert np.linalg.norm(centre - core.center) < 1e-4            # plate centre held within 0.1 mm
    # the plate is level-yawed (no rotation about its normal): x axis stays in the world x-z plane
    R = arm.world_from_plate(np.asarray(cmds[-1].position))[:3, :3]
    assert abs(R[1, 0]) < 2e-4


def test_velocity_feed_forward_matches_the_motion(arm):
    """While the tilt ramps at the rate limit, the velocity feed-forward predicts the next command."""
    core = make_core(arm, max_tilt_rate=0.5)
    core.offer_setpoint(m.PlateSetpoint(stamp=0.0, roll=0.15, pitch=-0.1), 0.0)
    cmds = run_ticks(core, DT, 40)
    for a, b in zip(cmds[10:20], cmds[11:21]):
        predicted = np.asarray(a.position) + DT * np.asarray(b.velocity)
        assert np.max(np.abs(predicted - np.asarray(b.position))) < 0.05 * np.max(np.abs(np.subtract(b.position, a.position)))


# --------------------------------------------------------------------------------------------- limits
def test_tilt_is_clamped_and_rate_limited(arm):
    core = make_core(arm)
    cfg = core.cfg
    big = math.radians(15.0)   # beyond max_tilt (10 deg), within reject_tilt (20 deg): clamped
    sp = lambda t: m.PlateSetpoint(stamp=t, roll=-big, pitch=big)  # noqa: E731
    core.offer_setpoint(sp(0.0), 0.0)
    tilts = []
    for k in range(1, 200):
        if k % 4 == 0:
            core.offer_setpoint(sp(k * DT - 1e-4), k * DT - 1e-4)
        cmd = run_ticks(core, k * DT, 1)[0]
        tilts.append(plate_tilt(arm, cmd.position)[0])
    tilts = np.array(tilts)
    assert np.allclose(tilts[-1], [-cfg.max_tilt, cfg.max_tilt], atol=2e-4)
    assert np.max(np.abs(tilts)) <= cfg.max_tilt + 2e-4
    steps = np.linalg.norm(np.diff(tilts, axis=0), axis=1)
    assert np.max(steps) <= cfg.max_tilt_rate * DT * 1.01 + 1e-6
    # and the angular acceleration is bounded: a step setpoint never kicks the plate within one tick
    accel = np.linalg.norm(np.diff(tilts, 2, axis=0), axis=1) / DT**2
    assert np.max(accel) <= cfg.max_tilt_accel * 1.02 + 2e-6 / DT**2
    assert core.clamped > 0 and core.rejected == 0
    st = core.status()
    assert st.clamped == core.clamped and st.mode == "tracking" and not st.watchdog_tripped


def test_small_step_is_spread_over_ticks_without_overshoot(arm):
    """A 50 Hz setpoint step of 3 mrad (a jerk-limited reference ramp) reaches the plate over several ticks,
    without overshoot, and the velocity feed-forward never spikes (the kick that made a ball hop)."""
    core = make_core(arm)
    core.offer_setpoint(m.PlateSetpoint(stamp=0.0, roll=0.003, pitch=0.0), 0.0)
    rolls, ff = [], []
    for k in range(1, 20):
        cmd = run_ticks(core, k * DT, 1)[0]
        rolls.append(core.tilt[0])
        ff.append(float(np.linalg.norm(core.tilt_rate)))
        core.offer_setpoint(m.PlateSetpoint(stamp=k * DT, roll=0.003, pitch=0.0), k * DT)
    rolls = np.array(rolls)
    assert rolls[0] < 0.003 / 2 and np.all(np.diff(rolls) >= -1e-7) and np.max(rolls) <= 0.003 + 1e-7
    assert rolls[-1] == 0.003 and core.tilt_rate[0] == 0.0
    n_moving = int(np.sum(np.diff(np.r_[0.0, rolls]) > 0))
    assert n_moving >= 4                                             # spread over >= 20 ms
    # peak tilt rate of a triangular profile, sqrt(a d) = 0.24 rad/s (a one-tick jump would be 0.6 rad/s)
    assert max(ff) <= math.sqrt(0.003 * core.cfg.max_tilt_accel) * 1.05


def test_out_of_range_and_stale_setpoints_are_rejected(arm):
    core = make_core(arm)
    assert not core.offer_setpoint(m.PlateSetpoint(stamp=0.01, roll=math.radians(25), pitch=0.0), 0.01)
    assert not core.offer_setpoint(m.PlateSetpoint(stamp=0.01, roll=0.0, pitch=0.0, pitch_rate=8.0), 0.01)
    assert not core.offer_setpoint(m.PlateSetpoint(stamp=100.0, roll=0.0, pitch=0.0), 100.0)   # future
    assert core.offer_setpoint(m.PlateSetpoint(stamp=0.02, roll=0.01, pitch=0.0), 0.02)
    assert not core.offer_setpoint(m.PlateSetpoint(stamp=0.02, roll=0.01, pitch=0.0), 0.02)     # duplicate
    assert not core.offer_setpoint(m.PlateSetpoint(stamp=0.015, roll=0.01, pitch=0.0), 0.015)   # older
    assert not core.on_joint_state(m.JointState(stamp=0.0, name=["a"] * 6, position=[0.0] * 6,
                                                velocity=[0.0] * 6, effort=[0.0] * 6))
    assert core.rejected == 6
    assert core.status(extra_rejected=3).rejected == 9


def test_joint_limits_are_enforced(arm):
    """A very slow joint velocity cap scales whole steps; positions stay inside the margins."""
    core = make_core(arm, max_joint_velocity=0.05, joint_position_margin=0.1)
    core.offer_setpoint(m.PlateSetpoint(stamp=0.0, roll=0.17, pitch=-0.17), 0.0)
    prev = np.asarray(core.home)
    for cmd in run_ticks(core, DT, 30):
        q = np.asarray(cmd.position)
        assert np.all(np.abs(q - prev) <= 0.05 * DT + 1e-12)
        assert np.all(q >= arm.limits.lower + 0.1 - 1e-12) and np.all(q <= arm.limits.upper - 0.1 + 1e-12)
        assert np.all(np.abs(cmd.velocity) <= 0.05 + 1e-12)
        prev = q
    assert core.joint_limited > 0


def test_config_rejects_unknown_and_bad_values():
    with pytest.raises(ConfigError, match="unknown key"):
        ServoConfig.from_dict({"watchdog": 0.1})
    with pytest.raises(ConfigError, match="watchdog_timeout"):
        ServoConfig.from_dict({"watchdog_timeout": -1})
    with pytest.raises(ConfigError, match="clock"):
        ServoConfig.from_dict({"clock": "wallclock"})
    cfg = ServoConfig.from_dict({"clock": "realtime", "station": {"plate_center": [0.6, 0.0, 0.7]}})
    assert cfg.clock == "realtime" and cfg.station.plate_center == (0.6, 0.0, 0.7)


# --------------------------------------------------------------------------------------------- determinism
def test_setpoint_stamped_at_the_tick_waits_for_the_next_one(arm):
    core = make_core(arm)
    core.offer_setpoint(m.PlateSetpoint(stamp=0.010, roll=0.02, pitch=0.0), 0.010)
    core.step(0.010)
    assert core.setpoint is None and core.mode == "waiting"     # stamped at t: races with t's processing
    core.step(0.015)
    assert core.setpoint is not None and core.setpoint.stamp == 0.010 and core.mode == "tracking"


def test_status_reports_the_setpoint_stamp_and_its_latency(arm):
    """Realtime: a setpoint carries the capture stamp of the image it came from; the servo reports it and the
    latency to its first tick with it (capture -> vision -> controller -> servo) on its status."""
    core = make_core(arm, clock="realtime")
    st = core.status()
    assert (st.setpoint_stamp, st.latency) == (-1.0, -1.0)           # none yet
    core.offer_setpoint(m.PlateSetpoint(stamp=1000.000, roll=0.01, pitch=0.0), available=1000.031)
    core.step(1000.030)
    assert core.status().setpoint_stamp == -1.0                       # not arrived yet at that tick
    core.step(1000.035)
    st = m.decode(m.ServoStatus, m.encode(core.status()))
    assert st.setpoint_stamp == 1000.0 and st.latency == pytest.approx(0.035)
    assert st.setpoint_age == pytest.approx(0.004)                    # the watchdog counts from its arrival
    core.step(1000.040)
    assert core.status().latency == pytest.approx(0.035)              # the first tick's, kept
    assert core.latencies == [pytest.approx(0.035)]


def test_commands_do_not_depend_on_arrival_order(arm):
    sps = [m.PlateSetpoint(stamp=k * 0.02, roll=0.03 * math.sin(k), pitch=0.02 * math.cos(k)) for k in range(20)]

    def run(order: str) -> list[list[float]]:
        core = make_core(arm)
        out = []
        for k in range(int(0.4 / DT)):
            t = k * DT
            due = [sp for sp in sps if t - 0.02 < sp.stamp <= t]   # what arrived since the last tick
            if order == "late":   # the one stamped now arrives after the tick was processed
                early = [sp for sp in due if sp.stamp < t]
                late = [sp for sp in due if sp.stamp >= t]
            else:
                early, late = due, []
            for sp in early:
                core.offer_setpoint(sp, sp.stamp)
            cmd = core.step(t)
            for sp in late:
                core.offer_setpoint(sp, sp.stamp)
            out.append(cmd.position)
        return out

    assert run("early") == run("late")


def test_tick_guard_refuses_duplicates_and_forged_jumps():
    g = TickGuard(resync_after=3)
    assert g.accept(m.ClockTick(stamp=0.005, seq=1, period=DT))
    assert g.accept(m.ClockTick(stamp=0.010, seq=2, period=DT))
    assert not g.accept(m.ClockTick(stamp=0.010, seq=2, period=DT))           # duplicate
    assert not g.accept(m.ClockTick(stamp=50.0, seq=10**9, period=DT))        # forged far-ahead
    assert g.accept(m.ClockTick(stamp=0.015, seq=3, period=DT))
    assert g.rejected == 2
    # a restarted master (seq and time from 0 again) is followed after resync_after refusals
    results = [g.accept(m.ClockTick(stamp=0.005 * (k + 1), seq=k + 1, period=DT)) for k in range(3)]
    assert results == [False, False, True]


def test_realtime_timer_keeps_absolute_deadlines_and_never_bursts():
    """Simulated clock readings: late wake-ups do not drift the schedule; a stall re-anchors (one tick, not
    the ten that were missed)."""
    timer = DeadlineTimer(DT, start=0.0)
    fired = [t for t in (0.0049, 0.0051, 0.0052, 0.0100, 0.0153, 0.0199, 0.0201) if timer.due(t)]
    assert fired == [0.0051, 0.0100, 0.0153, 0.0201]     # deadlines 5, 10, 15, 20 ms: absolute, not relative
    assert timer.stalls == 0 and abs(timer.wait(0.0201) - 0.0049) < 1e-12
    assert timer.due(0.0750)                              # 50 ms stall
    assert [timer.due(t) for t in (0.0751, 0.0760, 0.0799)] == [False, False, False]   # no burst
    assert timer.stalls == 1 and timer.due(0.0800) and not timer.due(0.0801)


# --------------------------------------------------------------------------------------------- watchdog
def test_watchdog_levels_smoothly_and_recovers_core(arm):
    core = make_core(arm)
    cfg = core.cfg
    last = 0.0
    for k in range(1, 101):             # 0.5 s of setpoints at 50 Hz
        t = k * DT
        if k % 4 == 0:
            core.offer_setpoint(m.PlateSetpoint(stamp=t, roll=0.1, pitch=-0.05), t)
            last = t
        run_ticks(core, t, 1)
    tilts, modes, tripped_at = [], [], None
    for k in range(101, 400):
        t = k * DT
        run_ticks(core, t, 1)
        st = core.status()
        modes.append(st.mode)
        tilts.append([st.plate_roll, st.plate_pitch])
        if st.watchdog_tripped and tripped_at is None:
            tripped_at = t
    assert tripped_at is not None and tripped_at - last <= cfg.watchdog_timeout + 2 * DT
    tilts = np.array(tilts)
    steps = np.linalg.norm(np.diff(tilts, axis=0), axis=1)
    assert np.max(steps) <= cfg.level_rate * DT + 1e-9
    assert modes[-1] == "level_hold" and np.all(tilts[-1] == 0.0)
    assert "leveling" in modes
    core.offer_setpoint(m.PlateSetpoint(stamp=400 * DT, roll=0.05, pitch=0.0), 400 * DT)
    run_ticks(core, 401 * DT, 1)
    assert core.mode == "tracking" and not core.tripped and core.trips == 1


# --------------------------------------------------------------------------------------------- subprocess
class LockstepRig:
    """The test process as clock master + kinematic robot (joints follow the servo's commands) + observer."""

    def __init__(self, arm, name: str = "rig"):
        from ballplate_runtime.bus import BusConfig, Node
        from ballplate_runtime.lockstep import LockstepMaster

        self.arm = arm
        self.node = Node(name, BusConfig.from_env()).open()
        self.master = LockstepMaster(self.node, stall_timeout=20.0)
        serve_station_arm(self.node)
        self.js_pub = self.node.publisher(keys.JOINT_STATE)
        self.sp_pub = self.node.publisher(keys.PLATE_SETPOINT)
        self.node.subscribe(keys.JOINT_COMMAND)
        self.node.subscribe(keys.SERVO_STATUS)
        self.q = np.asarray(ServoConfig().station.home_q, float)
        self.commands: list[m.JointCommand] = []
        self.statuses: list[m.ServoStatus] = []
        self.seq = 0

    def raw(self, spec: keys.KeySpec):
        pub = self.node.session.declare_publisher(spec.key(self.node.ns))
        self.node._declared.append(pub)
        return pub

    def tick(self, t: float, setpoint: m.PlateSetpoint | None = None) -> None:
        """Publish the state for t (and a setpoint stamped t, which the servo must keep for the next tick),
        tick, and collect the servo's outputs (they precede its ack on the same session)."""
        self.seq += 1
        self.js_pub.put(joint_state(self.arm, self.q, t))
        if setpoint is not None:
            self.sp_pub.put(setpoint)
        self.master.tick(self.seq, t, DT)
        self.drain()

    def drain(self) -> None:
        while True:
            try:
                ev = self.node.events.get_nowait()
            except queue.Empty:
                return
            if isinstance(ev.msg, m.JointCommand):
                self.commands.append(ev.msg)
                self.q = np.asarray(ev.msg.position)
            elif isinstance(ev.msg, m.ServoStatus):
                self.statuses.append(ev.msg)

    def close(self) -> None:
        self.node.close()


def start_service(name: str, config: dict, tmp_path: Path) -> subprocess.Popen:
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(config))
    log = open(tmp_path / f"{name}.log", "w")
    return subprocess.Popen([sys.executable, "-m", "ballplate.cli", "service", name, "--config", str(path)],
                            stdout=log, stderr=subprocess.STDOUT)


def stop_service(proc: subprocess.Popen, tmp_path: Path, name: str) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise AssertionError(f"{name} did not stop on SIGTERM")
    return (tmp_path / f"{name}.log").read_text()


def test_watchdog_in_lockstep_against_the_servo_process(zenoh_router, tmp_path, arm):
    cfg = ServoConfig()
    proc = start_service("servo", {"clock": "lockstep"}, tmp_path)
    rig = LockstepRig(arm)
    try:
        rig.master.wait_for(["servo"], timeout=60)
        target = (0.08, -0.06)
        last_sp = 0.0
        k = 0
        for k in range(1, 201):                         # 1 s of a 50 Hz high level
            t = k * DT
            sp = m.PlateSetpoint(stamp=t, seq=k, roll=target[0], pitch=target[1]) if k % 4 == 0 else None
            rig.tick(t, sp)
            last_sp = t if sp else last_sp
        tilt_before, _ = plate_tilt(arm, rig.q)
        assert np.allclose(tilt_before, target, atol=2e-4)
        n_before = len(rig.statuses)
        for k in range(201, 201 + 200):                 # the high level falls silent for 1 s
            rig.tick(k * DT)
        silent = rig.statuses[n_before:]
        trip = next(s for s in silent if s.watchdog_tripped)
        reaction_ms = (trip.stamp - last_sp) * 1e3
        print(f"\nwatchdog reaction: {reaction_ms:.1f} ms of simulated time after the last setpoint "
              f"(timeout {cfg.watchdog_timeout * 1e3:.0f} ms)")
        assert cfg.watchdog_timeout * 1e3 - 1e-6 <= reaction_ms <= cfg.watchdog_timeout * 1e3 + 3 * DT * 1e3
        assert all(not s.watchdog_tripped for s in silent if s.stamp - last_sp < cfg.watchdog_timeout - 1e-6)
        # smooth leveling: the plate's measured tilt (FK of the commanded joints) never jumps, ends level
        after = [c for c in rig.commands if c.stamp >= trip.stamp]
        tilts = np.array([plate_tilt(arm, c.position)[0] for c in after])
        steps = np.linalg.norm(np.diff(tilts, axis=0), axis=1)
        assert np.max(steps) <= cfg.level_rate * DT * 1.02 + 1e-6
        norms = np.linalg.norm(tilts, axis=1)
        assert np.all(np.diff(norms) <= 1e-6)                       # monotone towards level
        assert norms[-1] < 2e-4
        modes = [s.mode for s in silent if s.watchdog_tripped]
        assert modes[0] == "leveling" and modes[-1] == "level_hold"
        level_ms = (next(s.stamp for s in silent if s.mode == "level_hold") - trip.stamp) * 1e3
        print(f"leveled from {np.degrees(np.linalg.norm(target)):.1f} deg in {level_ms:.0f} ms")
        # setpoints return: tracking again on the next tick, no jump
        resume_at = (k + 1) * DT
        for k in range(k + 1, k + 101):
            t = k * DT
            rig.tick(t, m.PlateSetpoint(stamp=t, seq=k, roll=target[0], pitch=target[1]) if k % 4 == 0 else None)
        back = [s for s in rig.statuses if s.stamp > resume_at]
        first_sp = resume_at + (4 - round(resume_at / DT) % 4) % 4 * DT
        recovered = next(s for s in back if not s.watchdog_tripped)
        assert recovered.mode == "tracking" and recovered.stamp <= first_sp + DT + 1e-9
        assert back[-1].mode == "tracking" and back[-1].rejected == 0
        assert rig.master.dropped == []
    finally:
        rig.close()
        log = stop_service(proc, tmp_path, "servo")
    assert proc.returncode == 0, log
    assert "watchdog tripped" in log
