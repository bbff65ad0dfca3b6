"""Realtime: the servo's joint commands resampled at the robot's own periods (an arm controller's interpolator).

The servo and the robot each run a 5 ms loop on their own timer. Commands are stamped at the servo's tick (the
bus clock, CLOCK_MONOTONIC: one clock for every process of a host; across hosts it needs synchronised clocks)
and reach the robot a few ms later, with a jitter of a few ms against its periods. Applied as they arrived, the
plate followed the servo late by a varying 0-10 ms and 28 % of the periods got no new command at all
(Test 1 in realtime, measured 2026-12-18): the measured joint accelerations peaked at 4x the lockstep run's, and
the ball, kicked, slipped by 0.5 rad of orientation. A real arm controller interpolates its command stream for
the same reason (KUKA FRI, UR ``servoj``'s lookahead, ros2_control's joint trajectory controller).

:class:`CommandStream` keeps the last few commands in stamp order and returns the target at an instant ``t``:
the piecewise-linear curve through their positions, evaluated at ``t - delay``. The delay is a jitter buffer's:
from one servo period up to ``max_delay``, following the 95th percentile of the newest command's age at our
instants, so that the two commands around ``t - delay`` have almost always arrived (interpolation: the error of
a chord, a T^2/8 of the joint acceleration, ~60 urad at 20 rad/s^2). The velocity feed-forward is the servo's, interpolated the
same way (continuous: a chord's slope would jump at every command, and so would the torque of the joint
motors' velocity term). Beyond the newest command the motion is carried on for ``max_extrapolation``, then
brought to rest over ``stop_time`` (a controlled stop: when the whole machine stalls, the robot's catch-up
finds no command for the missed periods, and stopping the plate within one period kicked the ball); then there
is no target and the driver holds where the stop ended.

Pure logic on :class:`ballplate_common.messages.JointCommand`: no bus, no clock of its own (unit-tested in
``tests/test_command_stream.py``).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ballplate_common import messages as msgs


@dataclass(frozen=True)
class Sample:
    position: np.ndarray
    velocity: np.ndarray
    age: float            # s from the newest command's stamp to the instant asked for (t)
    extrapolated: bool    # beyond the newest command (no command after the instant yet)


class CommandStream:
    """The last ``depth`` commands, sampled at any instant. Times in seconds."""

    SLEW = 1e-4          # s the delay moves at most per sample (a step of D shifts the target by v D)
    WINDOW = 200         # samples over which the ages' 95th percentile sets the delay
    MARGIN = 5e-4        # s above that percentile

    def __init__(self, delay: float, max_extrapolation: float, stop_time: float = 0.04,
                 max_delay: float | None = None, depth: int = 6):
        if delay < 0 or max_extrapolation < 0 or stop_time <= 0:
            raise ValueError("delay and max_extrapolation must be >= 0, stop_time > 0")
        self.min_delay = self.delay = delay
        self.max_delay = delay if max_delay is None else max(delay, max_delay)
        self.max_extrapolation, self.stop_time = max_extrapolation, stop_time
        self._cmds: deque[msgs.JointCommand] = deque(maxlen=max(depth, 2))
        self._ages: deque[float] = deque(maxlen=self.WINDOW)
        self.out_of_order = 0   # commands stamped at or before the newest kept (dropped)

    def add(self, cmd: msgs.JointCommand) -> None:
        if self._cmds and cmd.stamp <= self._cmds[-1].stamp:
            self.out_of_order += 1
            return
        self._cmds.append(cmd)

    def clear(self) -> None:
        self._cmds.clear()
        self._ages.clear()

    @property
    def newest_stamp(self) -> float | None:
        return self._cmds[-1].stamp if self._cmds else None

    def sample(self, t: float) -> Sample | None:
        """The target at instant ``t`` (None: no command yet, or the stream ran out and the stop is over)."""
        if not self._cmds:
            return None
        cmds = self._cmds
        newest = cmds[-1]
        age = t - newest.stamp
        self._adapt(age)
        tau = t - self.delay
        h = tau - newest.stamp
        if h > 0:
            return self._beyond(h, age)
        if len(cmds) == 1 or tau <= cmds[0].stamp:   # an instant before every command kept: the oldest
            c = cmds[0]
            return Sample(np.asarray(c.position, float), np.asarray(c.velocity, float), age, False)
        i = len(cmds) - 1                            # the chord around tau
        while i > 1 and cmds[i - 1].stamp >= tau:
            i -= 1
        a, b = cmds[i - 1], cmds[i]
        w = (tau - a.stamp) / (b.stamp - a.stamp)
        position = (1.0 - w) * np.asarray(a.position, float) + w * np.asarray(b.position, float)
        velocity = (1.0 - w) * np.asarray(a.velocity, float) + w * np.asarray(b.velocity, float)
        return Sample(position, velocity, age, False)

    def _adapt(self, age: float) -> None:
        """A jitter buffer: the delay follows the 95th percentile of the newest command's age at our instants
        (servo phase + bus latency) plus a margin, between ``delay`` and ``max_delay``, moving by at most
        ``SLEW`` per sample. Ages from an outage (beyond the carried-on time) are not the link's: left out."""
        if self.max_delay <= self.min_delay:
            return
        if age <= self.max_delay + self.max_extrapolation:
            self._ages.append(age)
        if len(self._ages) < 20:
            return
        want = min(max(float(np.percentile(self._ages, 95)) + self.MARGIN, self.min_delay), self.max_delay)
        self.delay += min(max(want - self.delay, -self.SLEW), self.SLEW)

    def _beyond(self, h: float, age: float) -> Sample | None:
        """``h`` s past the newest command: its motion carried on (the last chord's slope; one command: its
        feed-forward) for ``max_extrapolation``, then brought to rest at a constant deceleration over
        ``stop_time`` (a controlled stop, as an arm controller does when its command stream fails, instead of
        braking the plate within a period), then no target (at rest: the driver's hold changes nothing)."""
        cmds = self._cmds
        newest = cmds[-1]
        q_n, v_ff = np.asarray(newest.position, float), np.asarray(newest.velocity, float)
        if len(cmds) == 1:
            slope = v_ff
        else:
            prev = cmds[-2]
            slope = (q_n - np.asarray(prev.position, float)) / (newest.stamp - prev.stamp)
        glide = self.max_extrapolation
        if h <= glide + 1e-12:
            return Sample(q_n + slope * h, v_ff, age, True)
        s = h - glide
        T = self.stop_time
        if s > T + 1e-12:
            return None
        return Sample(q_n + slope * (glide + s - s * s / (2.0 * T)), v_ff * (1.0 - s / T), age, True)
