"""Realtime command resampling (hil_sim.process.command_stream): the robot samples the servo's command curve at
its own periods instead of applying each command as it happens to arrive.

Deterministic: a fake monotonic clock drives the realtime loop (as in test_robot_process), a fake servo stamps
commands along a known joint trajectory with timer jitter and bus latency drawn from a seeded generator."""
from __future__ import annotations

import numpy as np
import pytest

from ballplate_common import messages as m
from hil_sim.process.command_stream import CommandStream
from hil_sim.process.config import RobotProcessConfig
from hil_sim.process.io import LoopIO
from hil_sim.process.loop import RobotLoop
from hil_sim.driver import ConfigError

PERIOD = 0.005


def _cmd(t: float, q: list[float], v: list[float] | None = None) -> m.JointCommand:
    return m.JointCommand(stamp=t, seq=0, position=q, velocity=v if v is not None else [0.0] * len(q))


def test_the_stream_interpolates_between_commands_then_carries_on_and_stops_under_control() -> None:
    s = CommandStream(delay=0.005, max_extrapolation=0.01, stop_time=0.04)
    assert s.sample(1.0) is None                                   # nothing yet
    s.add(_cmd(1.000, [0.0, 1.0], [9.0, 9.0]))
    one = s.sample(1.007)                                          # one command: carried with its feed-forward
    assert one is not None and np.allclose(one.position, [0.018, 1.018]) and one.extrapolated
    s.add(_cmd(1.005, [0.5, 1.0], [100.0, 0.0]))
    s.add(_cmd(1.010, [1.0, 0.0], [100.0, -200.0]))
    mid = s.sample(1.0125)                 # tau = 1.0075: between the last two; feed-forward interpolated too
    assert np.allclose(mid.position, [0.75, 0.5]) and np.allclose(mid.velocity, [100.0, -100.0])
    assert not mid.extrapolated and mid.age == pytest.approx(0.0025)
    early = s.sample(1.0075)                                        # tau = 1.0025: the chord before
    assert np.allclose(early.position, [0.25, 1.0]) and np.allclose(early.velocity, [54.5, 4.5])
    ahead = s.sample(1.0185)               # tau = 1.0135: the last chord carried on, the newest's feed-forward
    assert ahead.extrapolated and np.allclose(ahead.position, [1.35, -0.7])
    assert np.allclose(ahead.velocity, [100.0, -200.0])
    # a controlled stop after the 10 ms carried on: constant deceleration to rest over 40 ms, then no target
    half = s.sample(1.045)                                          # 20 ms into the stop
    assert half.extrapolated and np.allclose(half.position, [3.5, -5.0]) and np.allclose(half.velocity, [50, -100])
    end = s.sample(1.065)
    assert np.allclose(end.position, [4.0, -6.0]) and np.allclose(end.velocity, 0.0)
    near = s.sample(1.0649)                                         # at rest: the motion ends continuously
    assert np.allclose(near.position, end.position, atol=1e-5)
    assert s.sample(1.0651) is None
    s.add(_cmd(1.010, [5.0, 5.0]))                                  # not newer than the newest: dropped
    assert s.out_of_order == 1 and s.newest_stamp == 1.010
    s.clear()
    assert s.sample(1.011) is None


class _JitteryServo(LoopIO):
    delays: np.ndarray
    """A 200 Hz servo on its own timer, commanding q(t) = q0 + a sin(2 pi f t): stamps at its ticks (phase
    offset, +-1 ms of timer jitter), delivered after 0.5-4 ms of bus latency; the robot's periods start up to
    3 ms late (a render)."""

    def __init__(self, clock: dict[str, float], q0: np.ndarray, seed: int = 3,
                 stall: tuple[int, float] | None = None):
        self.clock, self.q0 = clock, q0
        rng = np.random.default_rng(seed)
        t0 = clock["now"]
        n = 400
        self.stamps = t0 + 0.0023 + np.arange(n) * PERIOD + rng.uniform(-0.001, 0.001, n)
        self.arrivals = self.stamps + rng.uniform(0.0005, 0.004, n)
        self.lateness = rng.uniform(0.0, 0.003, 1000)
        self.stall = stall      # (period, s): the whole machine stalls after that period: no servo tick meanwhile
        if stall is not None:
            t_s = t0 + stall[0] * PERIOD - 0.003    # (the periods start up to 3 ms late: on the safe side)
            keep = (self.stamps < t_s) | (self.stamps > t_s + stall[1] + 0.003)
            self.stamps, self.arrivals = self.stamps[keep], self.arrivals[keep]
        self.taken = 0
        self.k = 0
        self.stalled_at: float | None = None

    def q(self, t: float) -> np.ndarray:
        return self.q0 + 0.05 * np.sin(2 * np.pi * 1.0 * (t - 100.0))

    def qd(self, t: float) -> np.ndarray:
        return 0.05 * 2 * np.pi * np.cos(2 * np.pi * 1.0 * (t - 100.0)) * np.ones_like(self.q0)

    def joint_state(self, msg: m.JointState) -> None:
        self.clock["now"] += float(self.lateness[self.k % 1000])    # this period's work
        if self.stall is not None and self.k == self.stall[0]:
            self.stalled_at = msg.stamp                               # the period's instant
            self.clock["now"] += self.stall[1]
        self.k += 1

    def take_commands(self, upto: float | None = None) -> list[m.JointCommand]:
        out = []
        while self.taken < len(self.stamps) and self.arrivals[self.taken] <= self.clock["now"] \
                and (upto is None or self.stamps[self.taken] <= upto + 1e-9):
            t = float(self.stamps[self.taken])
            out.append(m.JointCommand(stamp=t, seq=self.taken, position=self.q(t).tolist(),
                                      velocity=self.qd(t).tolist()))
            self.taken += 1
        return out


def _written_targets(interpolation: bool, stall: tuple[int, float] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, _JitteryServo]:
    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "clock": "realtime", "duration": 1.5,
                                        "publish_images": False, "command_interpolation": interpolation})
    clock = {"now": 100.0}
    io = _JitteryServo(clock, np.asarray(cfg.station.home_q, float), stall=stall)
    driver = cfg.make_driver()
    written: list[tuple[float, np.ndarray]] = []
    write = driver.write

    def recording_write(position, velocity=None):
        delay = loop._commands.delay if loop._commands is not None else 0.0
        written.append((loop._wall, np.asarray(position, float), delay))
        return write(position, velocity)

    driver.write = recording_write      # type: ignore[method-assign]

    def sleep(dt: float) -> bool:
        clock["now"] += dt
        return False

    loop = RobotLoop(driver, cfg, io)
    loop.monotonic, loop.sleep = (lambda: clock["now"]), sleep
    assert loop.run() == 0
    t = np.array([w[0] for w in written])
    q = np.array([w[1] for w in written])
    io.delays = np.array([w[2] for w in written])
    return t, q, io


def test_realtime_targets_follow_the_servo_curve_smoothly_despite_jitter() -> None:
    """As arrived, the targets lag the curve by a varying 0-10 ms and some periods get none: their second
    differences (the arm's commanded acceleration) are many times the curve's. Resampled one servo period
    behind, they lie on the curve (chord error only) and are as smooth as it is."""
    t_i, q_i, io = _written_targets(True)
    t_a, q_a, _ = _written_targets(False)
    curve_acc = 0.05 * (2 * np.pi) ** 2                                 # the curve's peak acceleration
    # after the first few periods (the first command alone, carried with its own feed-forward)
    acc_i = np.abs(np.diff(q_i[5:, 0], 2)).max() / PERIOD ** 2
    acc_a = np.abs(np.diff(q_a[5:, 0], 2)).max() / PERIOD ** 2
    assert len(t_i) > 250 and np.allclose(np.diff(t_i), PERIOD)        # a target every period
    assert len(t_a) < 0.95 * len(t_i)                                   # as arrived: periods without one
    # a chord's slope changes at each (jittered) stamp: up to ~2.5x the curve's acceleration, never a kick
    assert acc_i < 3 * curve_acc, acc_i
    assert acc_a > 10 * acc_i, (acc_a, acc_i)
    err = np.abs(q_i[20:, 0] - np.array([io.q(t - d)[0] for t, d in zip(t_i[20:], io.delays[20:])])).max()
    assert err < 1e-4, err                                 # on the curve, the jitter buffer's delay behind
    # the jitter buffer: from one servo period up to the ages' 95th percentile (phase + latency + lateness)
    assert io.delays[0] == pytest.approx(0.005) and 0.0055 < io.delays[-1] < 0.012, io.delays[-1]


def test_a_stall_of_the_whole_machine_ends_in_a_controlled_stop_not_a_brake() -> None:
    """The machine stalls 100 ms after period 60 (the servo with it: no command stamped meanwhile). The robot's
    catch-up finds no command for those periods: the motion is carried on 10 ms, then decelerates to rest over
    40 ms. As arrived, the target stopped within a period (the driver's one-period first-order hold)."""
    k = 60
    t, q, io = _written_targets(True, stall=(k, 0.1))
    v = np.diff(q[:, 0]) / PERIOD
    assert io.stalled_at is not None
    t0 = io.stalled_at
    window = (t[1:] > t0) & (t[1:] < t0 + 0.1)
    v_before = io.qd(t0)[0]
    assert abs(v_before) > 0.05                                         # moving when it stalled
    dv = np.abs(np.diff(v[window]))
    assert dv.max() < abs(v_before) * PERIOD / 0.04 * 1.5, dv.max()    # no step: the stop's deceleration
    assert abs(v[window][-1]) <= abs(v_before) * PERIOD / 0.04 * 1.5   # at rest once the stop is over ...
    resting = t[(t > t0 + 0.005 + 0.003 + 0.05 + PERIOD) & (t < t0 + 0.1)]
    assert resting.size == 0                                           # ... where the driver holds
    t_a, q_a, io_a = _written_targets(False, stall=(k, 0.1))
    jumps = np.abs(np.diff(np.diff(q_a[:, 0]) / np.diff(t_a)))
    assert jumps.max() > 3 * dv.max()


def test_command_interpolation_settings_are_validated() -> None:
    with pytest.raises(ConfigError, match="command_delay"):
        RobotProcessConfig.from_dict({"driver": "kinematic", "command_delay": -0.001})
    with pytest.raises(ConfigError, match="command_extrapolation"):
        RobotProcessConfig.from_dict({"driver": "kinematic", "command_extrapolation": 0.2})
    with pytest.raises(ConfigError, match="command_stop_time"):
        RobotProcessConfig.from_dict({"driver": "kinematic", "command_stop_time": 0.0})
