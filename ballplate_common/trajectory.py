"""Jerk-limited time law along a planned polyline (paper Sec. VI: trapezoidal acceleration, piecewise-constant
jerk, the ball stops at every corner but not where consecutive segments are collinear).

The path is split into straight *runs* (maximal chains of segments with the same direction); along each run
one 1-D ruckig profile moves the arc length from 0 to the run's length, at rest at both ends. Position,
velocity and acceleration are then ``q = p(s)``, ``qd = s' d``, ``qdd = s'' d`` with ``d`` the unit direction,
so the path is followed exactly and the limits on ``s`` are the limits on ``|qd|``, ``|qdd|``, ``|dqdd/dt|``.
Ruckig gives each profile in closed form, so any ``t`` can be evaluated directly.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory


@dataclass(frozen=True)
class TrajectoryLimits:
    """Limits on the ball's path speed, acceleration and jerk. The plate tilt needed for an acceleration
    ``a`` is about ``asin(a / (5/7 g))``: the default 0.15 m/s^2 is ~1.2 deg."""

    v_max: float = 0.08           # m/s
    a_max: float = 0.15           # m/s^2
    j_max: float = 1.0            # m/s^3
    collinear_tol: float = 1e-6   # rad: segments turning by less than this are one straight run

    def __post_init__(self) -> None:
        for name in ("v_max", "a_max", "j_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.collinear_tol) and 0.0 <= self.collinear_tol < math.pi / 2):
            raise ValueError(f"collinear_tol must be in [0, pi/2), got {self.collinear_tol!r}")


@dataclass(frozen=True)
class _Run:
    t0: float                   # start time
    profile: Trajectory         # 1-D ruckig profile of the arc length along the run
    segments: tuple[int, ...]   # indices of the (non-empty) input segments, in order
    s0: np.ndarray              # arc length at the start of each of those segments


class PathTrajectory:
    """Time law along ``waypoints`` (N, 2): at rest at the start, the end and every corner."""

    def __init__(self, waypoints, limits: TrajectoryLimits | None = None) -> None:
        W = np.array(waypoints, dtype=float)
        if W.ndim != 2 or W.shape[1] != 2 or len(W) < 1 or not np.all(np.isfinite(W)):
            raise ValueError(f"waypoints must be a finite (N, 2) array with N >= 1, got shape {W.shape}")
        self.limits = limits or TrajectoryLimits()
        self.waypoints = W
        vec = np.diff(W, axis=0)
        self._lengths = np.linalg.norm(vec, axis=1)
        self._dirs = np.divide(vec, self._lengths[:, None], out=np.zeros_like(vec), where=self._lengths[:, None] > 0)
        self._runs: list[_Run] = []
        t = 0.0
        for segs in self._group_runs():
            s0 = np.concatenate([[0.0], np.cumsum(self._lengths[list(segs)])])
            profile = self._profile(float(s0[-1]))
            self._runs.append(_Run(t0=t, profile=profile, segments=segs, s0=s0[:-1]))
            t += profile.duration
        self.duration = t
        self._run_starts = [r.t0 for r in self._runs]
        self.waypoint_times = self._compute_waypoint_times()

    # -- construction ---------------------------------------------------------------------------------
    def _group_runs(self) -> list[tuple[int, ...]]:
        """Non-empty segments grouped into maximal runs of (nearly) the same direction."""
        cos_tol = math.cos(self.limits.collinear_tol)
        runs: list[list[int]] = []
        for i in np.flatnonzero(self._lengths > 0.0):
            if runs and float(self._dirs[runs[-1][-1]] @ self._dirs[i]) >= cos_tol:
                runs[-1].append(int(i))
            else:
                runs.append([int(i)])
        return [tuple(r) for r in runs]

    def _profile(self, length: float) -> Trajectory:
        lim = self.limits
        inp = InputParameter(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
        inp.target_position, inp.target_velocity, inp.target_acceleration = [length], [0.0], [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [lim.v_max], [lim.a_max], [lim.j_max]
        traj = Trajectory(1)
        result = Ruckig(1).calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise ValueError(f"ruckig could not compute a profile for a run of {length:g} m: {result}")
        return traj

    def _compute_waypoint_times(self) -> np.ndarray:
        times = np.zeros(len(self.waypoints))
        for run in self._runs:
            for j, seg in enumerate(run.segments):
                if j == 0:
                    times[seg] = run.t0
                else:
                    tt = run.profile.get_first_time_at_position(0, float(run.s0[j]))
                    times[seg] = run.t0 + (float(tt) if tt is not None else 0.0)
            times[run.segments[-1] + 1] = run.t0 + run.profile.duration
        for i in range(1, len(times)):     # points reached through zero-length segments
            if self._lengths[i - 1] == 0.0:
                times[i] = times[i - 1]
        return times

    # -- queries ----------------------------------------------------------------------------------------
    @property
    def runs(self) -> list[tuple[int, int]]:
        """``(first, last)`` waypoint indices of each straight run; the ball is at rest at both."""
        return [(r.segments[0], r.segments[-1] + 1) for r in self._runs]

    def _locate(self, t: float) -> tuple[int, float, float, float, int]:
        """(run index, s, s', s'', segment index) at time t inside the motion."""
        k = max(0, bisect.bisect_right(self._run_starts, t) - 1)
        run = self._runs[k]
        tau = min(max(t - run.t0, 0.0), run.profile.duration)
        pos, vel, acc = run.profile.at_time(tau)
        s = min(max(float(pos[0]), 0.0), float(run.s0[-1] + self._lengths[run.segments[-1]]))
        j = max(0, int(np.searchsorted(run.s0, s, side="right")) - 1)
        return k, s, float(vel[0]), float(acc[0]), run.segments[j]

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired position, velocity and acceleration (each (2,)) at time t; at rest before 0 and after
        the end."""
        zero = np.zeros(2)
        if not self._runs or t <= 0.0:
            return self.waypoints[0].copy(), zero, zero.copy()
        if t >= self.duration:
            return self.waypoints[-1].copy(), zero, zero.copy()
        k, s, sd, sdd, seg = self._locate(t)
        run = self._runs[k]
        j = run.segments.index(seg)
        d = self._dirs[seg]
        q = self.waypoints[seg] + (s - float(run.s0[j])) * d
        return q, sd * d, sdd * d

    def segment_at(self, t: float) -> int:
        """Index ``i`` of the segment ``waypoints[i] -> waypoints[i+1]`` travelled at time t (the first
        before the start, the last after the end, 0 for a single-point path)."""
        if not self._runs:
            return 0
        if t <= 0.0:
            return self._runs[0].segments[0]
        if t >= self.duration:
            return self._runs[-1].segments[-1]
        return self._locate(t)[4]
