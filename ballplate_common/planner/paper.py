"""The paper's geometric planner (Sec. III): two rolls re-orient the ball, two full-turn rolls re-position it.

Also home of what every planning mode shares: :class:`Plan`, :class:`PlanningError`, input checks and the
exactness check (kept here, the base mode, so the package has no import cycle).

Derivation, in this project's convention (``R <- Rot(z x d, L/rho) R``). Let ``R_rel = R_goal R_start^T``
with ZXZ angles ``(theta, phi, psi)``, ``phi`` in [0, pi]. Writing ``a(x)`` for the horizontal unit axis at
angle ``x``, ``Rz(theta) Rx(phi) Rz(psi) = Rot(a((theta - psi)/2), pi) @ Rot(a(-psi), phi - pi)``, so

1. roll ``l1 = rho (pi - phi)`` along the direction ``a1 = pi/2 - psi``;
2. roll ``l2 = rho pi`` (a half turn) along ``a2 = a1 + tau`` with ``tau = (theta + psi)/2`` modulo pi.

A half turn gives the same rotation in both directions; we take ``tau`` in [-pi/2, pi/2) — keep going as
straight as possible, and at an exact right angle turn right (clockwise). This reproduces both published
paths (Test 1 goes straight on, Test 2 turns from -y to -x). Then, with ``d2 = |goal - q2|`` and ``n`` the
smallest integer with ``d2 <= 4 pi n rho``, two rolls of ``L = 2 pi n rho`` (each the identity rotation)
form an isosceles triangle: the first along ``delta = atan2(goal - q2) - arccos(d2 / (2 L))``, the second
ends exactly on the goal. The paper's ``alpha_i`` are angles of its own primitive; the directions above are
what its printed intermediate points show.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ballplate_common.params import BallPlateParams
from ballplate_common.rotations import (
    ArrayLike,
    as_matrix3,
    geodesic_distance,
    integrate_path,
    is_rotation,
    nearest_rotation,
    wrap_angle,
    zxz_angles,
)

ZERO_LENGTH = 1e-14
"""Segments shorter than this (m) are dropped: they change the orientation by under 1e-12 rad."""
SAME_ORIENTATION = 1e-12
"""Relative rotations smaller than this (rad) need no re-orientation (products like R R^T are not exactly I)."""
EXACT_ROTATION_TOL = 1e-9
"""Largest geodesic error (rad) a returned plan may have at the goal."""
INSIDE_TOL = 1e-12
"""Slack (m) on the workspace bound for rounding of computed waypoints."""


class PlanningError(ValueError):
    """No plan can be made for this request (bad input, or nothing exact and admissible was found)."""


@dataclass(frozen=True)
class Plan:
    """A path of straight rolling segments: ``waypoints[0]`` is the start, ``waypoints[-1]`` the goal.

    A single waypoint (the start) means nothing to do: the ball is already at the goal pose.
    """

    mode: str
    waypoints: np.ndarray = field(repr=False)
    length_m: float
    inside_workspace: bool

    def to_dict(self) -> dict:
        """The JSON form used by ``ballplate plan --json`` and ``plan.json``."""
        return {
            "mode": self.mode,
            "waypoints": [[float(x), float(y)] for x, y in self.waypoints],
            "length_m": float(self.length_m),
            "inside_workspace": bool(self.inside_workspace),
        }


@dataclass(frozen=True)
class Request:
    """A checked planning request; ``R_rel = goal_R @ start_R.T`` is what the rolls must produce."""

    start: np.ndarray
    goal: np.ndarray
    start_R: np.ndarray
    goal_R: np.ndarray
    rho: float
    workspace_half: float

    @property
    def R_rel(self) -> np.ndarray:
        return self.goal_R @ self.start_R.T


def make_request(
    start_xy: ArrayLike,
    goal_xy: ArrayLike,
    goal_R: ArrayLike,
    start_R: ArrayLike | None = None,
    params: BallPlateParams | None = None,
    workspace_half: float | None = None,
) -> Request:
    """Check and normalise the inputs; rotations within 1e-6 of SO(3) are projected onto it."""
    p = params or BallPlateParams()
    pts = []
    for name, xy in (("start", start_xy), ("goal", goal_xy)):
        a = np.asarray(xy, dtype=float).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise PlanningError(f"{name} position must be two finite numbers, got {xy!r}")
        pts.append(a.copy())
    Rs = []
    for name, R in (("start", np.eye(3) if start_R is None else start_R), ("goal", goal_R)):
        try:
            M = as_matrix3(R)
        except ValueError as exc:
            raise PlanningError(f"{name} rotation: {exc}") from None
        if not is_rotation(M, 1e-6):
            raise PlanningError(f"{name} rotation is not a rotation matrix (R^T R = I, det R = 1 within 1e-6)")
        Rs.append(nearest_rotation(M))
    h = p.workspace_half if workspace_half is None else float(workspace_half)
    if not (math.isfinite(h) and h > 0.0):
        raise PlanningError(f"workspace half-width must be positive, got {workspace_half!r}")
    if not (math.isfinite(p.rho) and p.rho > 0.0):
        raise PlanningError(f"ball radius must be positive, got {p.rho!r}")
    return Request(start=pts[0], goal=pts[1], start_R=Rs[0], goal_R=Rs[1], rho=float(p.rho), workspace_half=h)


def inside(points: np.ndarray, half: float) -> bool:
    """All points within the square ``|x|, |y| <= half`` (segments between them are then inside too)."""
    return bool(np.all(np.abs(points) <= half + INSIDE_TOL))


def finish(mode: str, points: list[np.ndarray] | np.ndarray, req: Request) -> Plan:
    """Drop zero-length segments, pin the last waypoint to the goal, and measure the path.

    A path with no segment left is the single point ``[start]`` (then within ZERO_LENGTH of the goal).
    """
    P = np.asarray(points, dtype=float).reshape(-1, 2)
    W = [req.start]
    for q in P[1:]:
        if float(np.linalg.norm(q - W[-1])) > ZERO_LENGTH:
            W.append(q)
    if float(np.linalg.norm(req.goal - W[-1])) > ZERO_LENGTH:
        W.append(req.goal)
    elif len(W) > 1:
        W[-1] = req.goal          # the computed end point, within rounding of the goal: pin it exactly
    W = np.array(W)
    length = float(np.sum(np.linalg.norm(np.diff(W, axis=0), axis=1)))
    return Plan(mode=mode, waypoints=W, length_m=length, inside_workspace=inside(W, req.workspace_half))


def rotation_error(waypoints: np.ndarray, req: Request) -> float:
    """Geodesic distance between the orientation the path produces and the goal orientation."""
    return geodesic_distance(integrate_path(waypoints, req.start_R, req.rho), req.goal_R)


def check_exact(plan: Plan, req: Request) -> None:
    """Raise PlanningError unless the plan starts at the start, ends on the goal and reaches ``goal_R``."""
    W = plan.waypoints
    end_ok = np.array_equal(W[-1], req.goal) or (len(W) == 1 and float(np.linalg.norm(W[0] - req.goal)) <= ZERO_LENGTH)
    if not (np.array_equal(W[0], req.start) and end_ok):
        raise PlanningError("internal: plan does not run from the start to the goal")
    err = rotation_error(W, req)
    if not err <= EXACT_ROTATION_TOL:
        raise PlanningError(f"internal: {plan.mode} plan misses the goal orientation by {err:.3g} rad")


def _point(q: np.ndarray, angle: float, length: float) -> np.ndarray:
    return q + length * np.array([math.cos(angle), math.sin(angle)])


def reorientation_points(q0: np.ndarray, R_rel: np.ndarray, rho: float) -> list[np.ndarray]:
    """The two rolls of the paper that turn the ball by ``R_rel`` (points after each roll, possibly none)."""
    if geodesic_distance(np.eye(3), R_rel) <= SAME_ORIENTATION:
        return []
    theta, phi, psi = zxz_angles(R_rel)
    a1 = 0.5 * math.pi - psi
    tau = 0.5 * wrap_angle(theta + psi)           # in [-pi/2, pi/2)
    if abs(tau - 0.5 * math.pi) < 1e-12 or abs(tau + 0.5 * math.pi) < 1e-12:
        tau = -0.5 * math.pi                       # exact right angle: turn right (both are the same rotation)
    q1 = _point(q0, a1, rho * (math.pi - phi))
    q2 = _point(q1, a1 + tau, rho * math.pi)
    return [q1, q2]


def translation_points(q2: np.ndarray, goal: np.ndarray, rho: float) -> list[np.ndarray]:
    """The paper's two rolls of ``2 pi n rho`` from ``q2`` to ``goal`` (the apex, then the goal itself)."""
    d2 = float(np.linalg.norm(goal - q2))
    if d2 <= ZERO_LENGTH:
        return [goal]
    n = max(1, math.ceil(d2 / (4.0 * math.pi * rho)))
    L = 2.0 * math.pi * n * rho
    delta = math.atan2(goal[1] - q2[1], goal[0] - q2[0]) - math.acos(min(1.0, d2 / (2.0 * L)))
    return [_point(q2, delta, L), goal]


def plan_paper(req: Request) -> Plan:
    """Sec. III's four-segment path for a checked request; exact to rounding, workspace only reported."""
    pts = [req.start]
    pts += reorientation_points(req.start, req.R_rel, req.rho)
    pts += translation_points(pts[-1], req.goal, req.rho)
    plan = finish("paper", pts, req)
    check_exact(plan, req)
    return plan
