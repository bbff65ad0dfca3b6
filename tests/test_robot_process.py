"""The robot process as a real subprocess behind a real Zenoh router, with a fake lockstep participant here:
ticks wait for acks, state for t_k precedes tick k, commands are applied, a vanished participant is dropped
and the clock goes on, the ground truth is complete after SIGTERM; config loading; realtime mode."""
from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ballplate_common import keys
from ballplate_common import messages as m
from ballplate_common.station import StationConfig
from hil_sim.driver import ConfigError
from hil_sim.ground_truth import HEADER, read_ground_truth
from hil_sim.process.config import RobotProcessConfig
from hil_sim.robot_process import run_local

PERIOD = 0.005


def _start(tmp_path: Path, cfg: dict) -> subprocess.Popen:
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(cfg))
    return subprocess.Popen([sys.executable, "-m", "hil_sim.robot_process", "--config", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))


def _next(node, name: str, timeout: float = 60.0):
    """Next event called ``name`` on ``node``'s queue (others are kept in order in ``node.seen``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            ev = node.events.get(timeout=0.2)
        except queue.Empty:
            continue
        node.seen.append(ev)
        if ev.key_name == name:
            return ev.msg
    raise AssertionError(f"no {name} within {timeout} s")


def _open(name: str):
    from ballplate_runtime.bus import BusConfig, Node

    node = Node(name, BusConfig.from_env()).open()
    node.seen = []
    return node


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


def test_frame_exchange_sense_then_act_with_the_periods_up_to_the_next_pair(zenoh_router, tmp_path) -> None:
    """The default pattern (ballplate_runtime.lockstep): per camera frame a ``sense`` tick, then an ``act`` tick
    carrying the periods up to the next stereo pair (20 ms: four), or up to the ``wake`` a sense ack asks for;
    the participant's command for each of those periods is applied in that period, and the joint state of
    every period is still published."""
    from ballplate_runtime.lockstep import LockstepParticipant

    observer = _open("observer")
    observer.subscribe(keys.JOINT_STATE)
    fake = _open("fake")
    part = LockstepParticipant(fake)
    cmd_pub = fake.publisher(keys.JOINT_COMMAND)
    proc = _start(tmp_path, {"driver": "kinematic", "out_dir": str(tmp_path), "required_participants": ["fake"],
                             "participant_timeout": 60, "hold_tilt": None})
    exchanges = []
    try:
        js0 = _next(observer, "joint_state")
        q0 = np.array(js0.position)
        seq = 0
        for e in range(12):
            sense = _next(fake, "clock_tick")
            assert sense.stage == "sense" and sense.seq == seq and sense.stamps == []
            wake = sense.stamp + 0.007 if e == 6 else -1.0     # once: wake me at 7 ms (the first period after: 10)
            part.ack(sense, wake=wake)
            act = _next(fake, "clock_tick")
            assert act.stage == "act" and act.seq == seq + 1 and act.stamp == sense.stamp
            exchanges.append(act.stamps)
            for i, t in enumerate(act.stamps):     # a distinct target per period: joint 7 at 0.01 rad per period
                q = q0.copy()
                q[6] += 0.01 * round(t / PERIOD)
                cmd_pub.put(m.JointCommand(stamp=t, seq=round(t / PERIOD) + 1, position=q.tolist(),
                                           velocity=[0.0] * 7))
            part.ack(act)
            seq += 2
        time.sleep(0.5)
        states = []
        while True:
            try:
                ev = observer.events.get(timeout=0.2)
            except queue.Empty:
                break
            if ev.key_name == "joint_state":
                states.append(ev.msg)
    finally:
        rc, err = _stop(proc)
        fake.close()
        observer.close()
    assert rc == 0, err
    # four periods per exchange (a pair every 20 ms), but the one after the wake: 10 ms, then back on the pairs
    lengths = [len(x) for x in exchanges]
    assert lengths == [4] * 6 + [2, 2] + [4] * 4, lengths
    flat = [t for x in exchanges for t in x]
    assert flat == pytest.approx([k * PERIOD for k in range(len(flat))], abs=1e-12)   # no period skipped or twice
    # every period's command was applied in its own period: joint 7 moves on by 0.01 rad per period
    # (the kinematic arm tracks its target within the period, up to its joint speed limit of 2.6 rad/s = 0.013)
    by_stamp = {round(s.stamp / PERIOD): s.position[6] for s in states}
    steps = [by_stamp[k + 1] - by_stamp[k] for k in range(5, len(flat) - 1) if k in by_stamp and k + 1 in by_stamp]
    assert len(steps) > 20 and np.allclose(steps, 0.01, atol=1e-6), steps


def test_lockstep_with_a_participant_that_vanishes(zenoh_router, tmp_path) -> None:
    from ballplate_runtime.lockstep import LockstepParticipant

    observer = _open("observer")
    for spec in (keys.JOINT_STATE, keys.CLOCK_TICK, keys.STEREO_IMAGES, keys.ROBOT_LIFECYCLE, keys.GROUND_TRUTH):
        observer.subscribe(spec)
    fake = _open("fake")
    part = LockstepParticipant(fake)
    cmd_pub = fake.publisher(keys.JOINT_COMMAND)
    proc = _start(tmp_path, {"driver": "kinematic", "out_dir": str(tmp_path), "required_participants": ["fake"],
                             "participant_timeout": 60, "ball_start": [0.02, 0.01], "hold_tilt": None,
                             "join_timeout": 30,    # this test holds its first ack on purpose
                             "lockstep_exchange": "period"})   # one tick per period (the frame pattern: below)
    try:
        # ticks wait for acks: hold the ack of tick 0, no tick 1 comes
        tick0 = _next(fake, "clock_tick")
        assert tick0.seq == 0 and tick0.stamp == 0.0 and tick0.period == pytest.approx(PERIOD)
        time.sleep(0.5)
        assert not any(e.key_name == "clock_tick" for e in list(fake.events.queue))
        # the participant drives the arm: joint 7 +0.2 rad, commanded from tick 0 on
        js0 = _next(observer, "joint_state")
        target = np.array(js0.position)
        target[6] += 0.2
        tick = tick0
        for k in range(60):
            assert tick.seq == k and tick.stamp == pytest.approx(k * PERIOD, abs=1e-9)
            cmd_pub.put(m.JointCommand(stamp=tick.stamp, seq=k, position=target.tolist(), velocity=[0.0] * 7))
            part.ack(tick)
            tick = _next(fake, "clock_tick")
        # the observer saw, for every tick k, the joint state for t_k before tick k
        ticks_seen = 0
        while ticks_seen < 50:
            _next(observer, "clock_tick")
            ticks_seen += 1
        last_js: dict[int, float] = {}
        for ev in observer.seen:
            if ev.key_name == "joint_state":
                last_js[len(last_js)] = ev.msg.stamp
            elif ev.key_name == "clock_tick":
                assert ev.msg.stamp in last_js.values(), f"tick {ev.msg.seq} before its joint state"
        states = [e.msg for e in observer.seen if e.key_name == "joint_state"]
        assert states[-1].position[6] == pytest.approx(target[6], abs=1e-6)   # the commands were applied
        frames = [e.msg for e in observer.seen if e.key_name == "stereo_images"]
        assert frames and all(abs(f.stamp / 0.02 - round(f.stamp / 0.02)) < 1e-6 for f in frames)
        assert frames[0].width == 640 and len(frames[0].left) == 640 * 480
        assert [e.msg.state for e in observer.seen if e.key_name == "robot_lifecycle"][-1] == "active"
        cal = observer.query(keys.STEREO_CALIBRATION, timeout=5.0)
        expected = StationConfig().stereo_rig().build()
        assert cal is not None and np.allclose(cal.world_from_left, expected.world_from_left.ravel())
        # the last participant vanishes: dropped, and with no participant left the robot levels the plate, holds
        # it and pauses the clock (issue #15; it used to simulate on without any controller)
        seq_left = tick.seq
        fake.close()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            try:
                observer.seen.append(observer.events.get(timeout=0.2))
            except queue.Empty:
                pass
        after = [e.msg.seq for e in observer.seen if e.key_name == "clock_tick" and e.msg.seq > seq_left]
        assert len(after) <= 1, after
    finally:
        rc, err = _stop(proc)
        observer.close()
    assert rc == 0, err
    assert "fake disappeared" in err and "safe state at t=" in err and "no lockstep participant left" in err
    text = (tmp_path / "ground_truth.csv").read_text()
    assert text.startswith(HEADER + "\n") and text.endswith("\n")
    gt = read_ground_truth(tmp_path / "ground_truth.csv")
    assert seq_left < len(gt) <= seq_left + 20        # leveling (level already) and 50 ms of settling, then paused
    assert np.allclose(np.diff(gt.t), PERIOD)
    assert np.allclose(gt.quaternion[0], [1, 0, 0, 0]) and gt.position[0, :2] == pytest.approx([0.02, 0.01])


def test_missing_required_participant_is_a_clear_error(zenoh_router, tmp_path) -> None:
    proc = _start(tmp_path, {"driver": "kinematic", "required_participants": ["servo", "nobody"],
                             "participant_timeout": 1.0, "publish_images": False})
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert "did not register: nobody, servo" in err


def test_duration_cap_and_realtime_clock(zenoh_router, tmp_path) -> None:
    """Realtime pacing with the pybullet driver and images: stops at the cap, exits 0; rows = periods + 1
    whatever stalls the machine had (stalls re-anchor, they do not shorten the simulated time)."""
    observer = _open("observer")
    observer.subscribe(keys.JOINT_STATE)
    proc = _start(tmp_path, {"driver": "pybullet", "clock": "realtime", "duration": 0.3, "out_dir": str(tmp_path),
                             "hold_tilt": [0.0, 0.02]})
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        observer.close()
    assert proc.returncode == 0, err
    gt = read_ground_truth(tmp_path / "ground_truth.csv")
    assert len(gt) == 61 and gt.t[-1] == pytest.approx(0.3)
    assert np.allclose(gt.plate_pitch, 0.02, atol=1e-5)
    assert gt.position[-1, 0] > gt.position[0, 0]          # pitch > 0 rolls the ball to +x
    assert "stopped at t=0.300" in err


def test_lockstep_without_participants_runs_free_and_stops_at_the_cap(zenoh_router, tmp_path) -> None:
    proc = _start(tmp_path, {"driver": "kinematic", "duration": 0.2, "out_dir": str(tmp_path),
                             "publish_images": False})
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert len(read_ground_truth(tmp_path / "ground_truth.csv")) == 41


# ----------------------------------------------------------------------------------------- config
def test_config_from_dict_and_overrides() -> None:
    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "seed": 7, "ball_start": [0.05, -0.02],
                                        "hold_tilt": [0.01, 0.0], "driver_config": {"image_noise_sigma": 1.0},
                                        "clock": "realtime", "duration": 2})
    d = cfg.driver_settings()
    assert (d.seed, d.ball_start, d.initial_tilt, d.image_noise_sigma) == (7, (0.05, -0.02), (0.01, 0.0), 1.0)
    assert cfg.duration == 2.0 and cfg.clock == "realtime"


@pytest.mark.parametrize("data,needle", [
    ({"drivr": "pybullet"}, "unknown key(s) drivr"),
    ({"driver_config": {"physics_hertz": 1000}}, "unknown key(s) physics_hertz"),
    ({"station": {"plate_centre": [0, 0, 1]}}, "station: unknown key(s) plate_centre"),
    ({"driver": "warp_drive"}, "warp_drive"),
    ({"clock": "sundial"}, "clock"),
    ({"duration": -1}, "duration"),
    ({"driver_config": {"frame_period": 0.0215}}, "multiple of the physics step"),
])
def test_bad_configs_are_clear_errors(data, needle) -> None:
    with pytest.raises(ConfigError, match=None) as exc:
        cfg = RobotProcessConfig.from_dict(data)
        cfg.make_driver()
    assert needle in str(exc.value)


def test_bad_config_file_via_the_service_command(tmp_path) -> None:
    path = tmp_path / "robot.json"
    path.write_text(json.dumps({"driver": "kinematic", "colour": "blue"}))
    proc = subprocess.run([sys.executable, "-m", "ballplate.cli", "service", "robot", "--config", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "unknown key(s) colour" in proc.stderr and "Traceback" not in proc.stderr


def test_local_loop_realtime_factor_is_reported(tmp_path) -> None:
    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "duration": 0.1, "out_dir": str(tmp_path),
                                        "publish_images": False, "hold_tilt": [0.02, 0.0]})
    status, stats = run_local(cfg)
    assert status == 0 and stats.periods == 20 and stats.sim_time == pytest.approx(0.1)
    assert math.isfinite(stats.realtime_factor) and stats.realtime_factor > 0
    gt = read_ground_truth(tmp_path / "ground_truth.csv")
    assert gt.position[-1, 1] < gt.position[0, 1]          # roll > 0 rolls the ball to -y


def test_realtime_stall_is_logged_and_lived_through_without_a_burst(tmp_path, caplog) -> None:
    """A fake wall clock: period 10 takes 100 ms (a stall). The world does not wait for a stalled computer: the
    missed periods are simulated silently (ground truth keeps a row per period), the next published state is
    100 ms of simulated time later, and publishing goes on at 5 ms intervals (no burst). Every bus stamp is the
    monotonic clock at capture; the simulated time stays in GroundTruth.sim_time and ground_truth.csv."""
    from hil_sim.process.io import LoopIO
    from hil_sim.process.loop import RobotLoop

    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "clock": "realtime", "duration": 0.3,
                                        "publish_images": False, "out_dir": str(tmp_path)})
    clock = {"now": 100.0}
    starts: list[float] = []
    stamps: list[float] = []
    truth: list[m.GroundTruth] = []

    class IO(LoopIO):
        def joint_state(self, msg: m.JointState) -> None:
            starts.append(clock["now"])
            stamps.append(msg.stamp)
            if len(starts) == 11:
                clock["now"] += 0.1              # the machine stalls for 100 ms after period 10

        def ground_truth(self, msg: m.GroundTruth) -> None:
            truth.append(msg)

    def sleep(dt: float) -> bool:
        clock["now"] += dt
        return False

    loop = RobotLoop(cfg.make_driver(), cfg, IO())
    loop.monotonic, loop.sleep = (lambda: clock["now"]), sleep
    assert loop.run() == 0
    gaps = np.diff(starts)
    assert loop.stats.stalls == 1 and "stall" in caplog.text
    assert np.allclose(gaps[:10], PERIOD)                     # paced before
    assert gaps[10] == pytest.approx(0.1)                     # the stall itself
    assert np.allclose(gaps[11:], PERIOD)                     # paced after: no burst of missed periods
    assert np.allclose(stamps, starts, rtol=0, atol=1e-9)     # bus stamps: the monotonic clock at capture
    sim = np.array([g.sim_time for g in truth[:-1]])          # (the last one is the final state at exit)
    assert np.allclose(np.diff(sim)[:10], PERIOD)
    assert np.diff(sim)[10] == pytest.approx(0.1)             # the world lived through the stall
    assert np.allclose([g.stamp for g in truth[:-1]], starts, rtol=0, atol=1e-9)
    assert loop.stats.periods == 60                           # the whole simulated duration ...
    gt = read_ground_truth(tmp_path / "ground_truth.csv")
    assert len(gt) == 61 and np.allclose(np.diff(gt.t), PERIOD)   # ... with a row per period, from t = 0
    assert gt.t[0] == 0.0


def test_a_failed_driver_keeps_the_reason_in_every_later_lifecycle_message() -> None:
    """The driver fails mid-run and is recovered (on_error: unconfigured): the node's error state is published
    again on that change, and must still say why (the launcher names the cause from the latest message)."""
    from hil_sim.kinematic_robot.driver import KinematicRobotDriver
    from hil_sim.process.config import RobotProcessConfig
    from hil_sim.process.io import LoopIO
    from hil_sim.process.loop import RobotLoop

    class Failing(KinematicRobotDriver):
        def _step(self, dt: float) -> None:
            if self.now() >= 0.2:
                raise RuntimeError("encoder cable cut")
            super()._step(dt)

    class Capture(LoopIO):
        def __init__(self) -> None:
            self.states: list[tuple[str, str, str]] = []

        def lifecycle(self, driver_msg, node_msg) -> None:
            self.states.append((node_msg.state, node_msg.detail, driver_msg.state if driver_msg else ""))

    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "duration": 1.0, "hold_tilt": [0.0, 0.0],
                                        "publish_images": False})
    io = Capture()
    loop = RobotLoop(Failing(cfg.driver_settings()), cfg, io)
    assert loop.run() == 1
    errors = [(d, drv) for s, d, drv in io.states if s == "error"]
    assert len(errors) >= 2 and {drv for _, drv in errors} >= {"error", "unconfigured"}, io.states
    assert all("encoder cable cut" in d for d, _ in errors), io.states


def test_an_unusable_arm_description_ends_the_robot_process_naming_it() -> None:
    """A driver whose description is not a chain of its joints: the robot process refuses to start (exit 1,
    the reason in its lifecycle state) rather than serve the services an arm they would drive wrongly."""
    import msgspec

    from hil_sim.kinematic_robot.driver import KinematicRobotDriver
    from hil_sim.process.config import RobotProcessConfig
    from hil_sim.process.io import LoopIO
    from hil_sim.process.loop import RobotLoop

    class Misdescribed(KinematicRobotDriver):
        def _arm_description(self):
            d = super()._arm_description()
            return msgspec.structs.replace(d, ee_link="no_such_link")

    class Capture(LoopIO):
        def __init__(self) -> None:
            self.states: list[tuple[str, str]] = []
            self.served: list = []

        def lifecycle(self, driver_msg, node_msg) -> None:
            self.states.append((node_msg.state, node_msg.detail))

        def arm_description(self, msg) -> None:
            self.served.append(msg)

    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "duration": 0.2, "publish_images": False})
    io = Capture()
    assert RobotLoop(Misdescribed(cfg.driver_settings()), cfg, io).run() == 1
    assert io.served == []
    assert any(s == "error" and "arm description is not usable" in d and "no_such_link" in d for s, d in io.states)
