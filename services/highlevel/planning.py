"""The maneuvers the high level plans from where the ball is: the main plan (or the regulation's constant
reference), a correction (a path back to the goal from where the ball settled; spin-aware with a marked ball)
and a nudge (a straight roll to a rest point beside the goal). Nothing here changes the run's state: the
phase machine (:mod:`.core`) decides what is tracked and records it."""
from __future__ import annotations

import logging
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from ballplate_common.planner import PlanningError, plan
from ballplate_common.rotations import displacement_rotation, geodesic_distance, nearest_rotation
from ballplate_common.trajectory import PathTrajectory, TrajectoryLimits

from .config import HighLevelConfig
from .fusion import FusedOrientation, spin_outcome
from .maneuver import ConstantReference, Maneuver, workspace_violation
from .odometry import OrientationOdometry

log = logging.getLogger("ballplate.high-level")

MAIN_PLAN_AGREE = 0.1   # rad: a marked ball seen this close to the scenario's start orientation is planned from it
EDGE_SLACK = 0.002    # m beyond the workspace's edge that a correction still starts from (at the edge)
SPIN_LEAD = 0.3       # s from a correction's end to its judgement beyond settle_time (the settle's detection)


class NoPlan(Exception):
    """The main maneuver cannot be started; the message is why (the stop's detail)."""


class PlanRefused(NoPlan):
    """The main plan leaves the workspace: never executed, an error state the run ends on."""


class Correction(NamedTuple):
    """A correction to track: its kind ("correction" or "nudge"), path, time law and what the status says."""

    kind: str
    waypoints: np.ndarray
    reference: PathTrajectory
    detail: str


class ManeuverPlanner:
    """Plans towards the configured goal (position, rotation) with the configured time-law limits."""

    def __init__(self, config: HighLevelConfig):
        self.cfg = config
        self.params = config.params
        self.limits = TrajectoryLimits(**config.trajectory)
        self.goal = np.asarray(config.goal, float)
        self.goal_R = config.goal_R

    def main(self, start: np.ndarray, odometry: OrientationOdometry | FusedOrientation,
             stamp: float) -> tuple[Maneuver, str]:
        """The maneuver from the measured ``start`` and its status detail; NoPlan (PlanRefused: unsafe) if none."""
        cfg = self.cfg
        if cfg.start is not None and float(np.linalg.norm(start - cfg.start)) > 0.02:
            log.warning("measured start %s is %.0f mm from the scenario's %s: planning from the measured one",
                        np.round(start, 4).tolist(), 1e3 * float(np.linalg.norm(start - cfg.start)), list(cfg.start))
        if cfg.is_regulation:
            waypoints = np.array([start, self.goal])
            return (Maneuver("regulation", waypoints, stamp, ConstantReference(self.goal)),
                    f"regulating to {self.goal.tolist()}")
        R_start = odometry.R
        if isinstance(odometry, FusedOrientation) and odometry.error_to(cfg.initial_R) < MAIN_PLAN_AGREE:
            # seen close to the scenario's start orientation: plan the scenario's path (the paper planner is
            # discontinuous near d_r = pi, Test 2: a visual wobble must not change the path); the difference
            # is left to the corrections
            R_start = cfg.initial_R
        try:
            p = plan(start, self.goal, self.goal_R, R_start, mode=cfg.planner or "paper",
                     params=self.params)
            ref = PathTrajectory(p.waypoints, self.limits)
        except (PlanningError, ValueError) as exc:
            raise NoPlan(f"planning failed: {exc}") from None
        waypoints = np.asarray(p.waypoints, float)
        unsafe = workspace_violation(waypoints, ref, cfg.safe_half, f"the {p.mode} plan")
        if unsafe is not None:   # never executed: the ball would leave the plate (or come too close)
            raise PlanRefused(f"plan refused: {unsafe}")
        return (Maneuver("plan", waypoints, stamp, ref),
                f"{p.mode} plan, {p.length_m:.3f} m, {len(waypoints) - 1} segments, {ref.duration:.1f} s")

    def record(self, start: np.ndarray, waypoints: np.ndarray, R_start: np.ndarray, stamp: float) -> dict[str, Any]:
        """plan.json: the main maneuver (its corrections are appended as they start)."""
        cfg = self.cfg
        return {
            "start": [float(v) for v in start],
            "goal": [float(v) for v in self.goal],
            "goal_rotation": None if self.goal_R is None else [float(v) for v in self.goal_R.ravel()],
            "waypoints": [[float(x), float(y)] for x, y in waypoints],
            "corrections": [],
            "mode": "regulation" if cfg.is_regulation else cfg.planner,
            "start_rotation": [float(v) for v in R_start.ravel()],
            "t0": stamp,
        }

    def correction(self, position: np.ndarray, odometry: OrientationOdometry | FusedOrientation, stamp: float,
                   err: float) -> Correction | None:
        """A path back to the goal planned from ``position`` (None: planning failed or the path is unsafe).
        A ball settled at a goal on the workspace's edge may rest a fraction of a millimetre beyond it (seen
        at x = 0.1653 m for a goal at 0.1648, bound 0.165): up to EDGE_SLACK beyond, the plan starts from
        the nearest point inside."""
        cfg = self.cfg
        start = np.asarray(position, float).copy()
        inside = np.clip(start, -self.params.workspace_half, self.params.workspace_half)
        if float(np.max(np.abs(start - inside))) <= EDGE_SLACK:
            start = inside
        try:
            p = plan(start, self.goal, self.goal_R, odometry.R, mode=cfg.correction_planner, params=self.params)
            ref = PathTrajectory(p.waypoints, self.limits)
            if isinstance(odometry, FusedOrientation) and odometry.rate_at(stamp) != 0.0:
                p, ref = self._spin_aware(start, odometry, p, ref, odometry.rate_at(stamp))
        except (PlanningError, ValueError) as exc:
            log.warning("correction planning failed: %s", exc)
            return None
        if len(p.waypoints) < 2:
            return None
        unsafe = workspace_violation(np.asarray(p.waypoints, float), ref, cfg.safe_half, f"the {p.mode} correction")
        if unsafe is not None:
            log.warning("correction refused: %s", unsafe)
            return None
        return Correction("correction", np.asarray(p.waypoints, float), ref,
                          f"orientation error {err:.3f} rad, {p.mode} path {p.length_m:.3f} m, {ref.duration:.1f} s")

    def nudge(self, position: np.ndarray, odometry: OrientationOdometry | FusedOrientation,
              err: float) -> Correction | None:
        """A correction by a straight roll of d = rho (e_y, -e_x), e the rotation still to do (plate axes): rolling
        d turns the ball by z x d / rho, i.e. by e's horizontal part. Only when the ball then rests within
        ``nudge_limit`` of the goal, inside the safe square, and the predicted residual (e's part about the
        normal, which rolling straight cannot do) is under half of ``err``; else None (a full correction)."""
        cfg = self.cfg
        if cfg.nudge_limit <= 0.0 or self.goal_R is None:
            return None
        R = odometry.R
        e = Rotation.from_matrix(nearest_rotation(self.goal_R @ R.T)).as_rotvec()
        d = self.params.rho * np.array([e[1], -e[0]])
        start = np.asarray(position, float).copy()
        target = start + d
        residual = geodesic_distance(displacement_rotation(d, self.params.rho) @ R, self.goal_R)
        if (float(np.linalg.norm(target - self.goal)) > cfg.nudge_limit or residual > 0.5 * err
                or np.max(np.abs(target)) > cfg.safe_half):
            return None
        waypoints = np.array([start, target])
        try:
            ref = PathTrajectory(waypoints, self.limits)
        except ValueError:
            return None
        return Correction("nudge", waypoints, ref,
                          f"orientation error {err:.3f} rad, nudge {1000 * float(np.linalg.norm(d)):.1f} mm "
                          f"(predicted residual {residual:.3f} rad, rest "
                          f"{1000 * float(np.linalg.norm(target - self.goal)):.1f} mm from the goal)")

    def _spin_aware(self, position: np.ndarray, odometry: FusedOrientation, p: Any, ref: PathTrajectory,
                    w: float) -> tuple[Any, PathTrajectory]:
        """A seen spin goes on while the correction runs and settles: re-aim the plan's goal rotation until the
        predicted outcome (rolling along the trajectory with the spin, judged SPIN_LEAD s after settle_time)
        is the goal; the best of a few fixed-point steps."""
        assert self.goal_R is not None
        cfg, R0 = self.cfg, odometry.R.copy()
        aim, best = self.goal_R.copy(), None
        for _ in range(6):
            out = spin_outcome(lambda t: ref.sample(t)[0], ref.duration, R0, self.params.rho, w,
                               cfg.settle_time + SPIN_LEAD)
            miss = geodesic_distance(out, self.goal_R)
            if best is None or miss < best[0]:
                best = (miss, p, ref)
            if miss < 0.005:
                break
            aim = nearest_rotation(self.goal_R @ out.T @ aim)
            try:
                p = plan(position.copy(), self.goal, aim, R0, mode=cfg.correction_planner, params=self.params)
                ref = PathTrajectory(p.waypoints, self.limits)
            except (PlanningError, ValueError):
                break
        assert best is not None
        log.info("spin %.3f rad/s: correction aimed to miss the goal by %.3f rad", w, best[0])
        return best[1], best[2]
