"""Path planners for the rolling ball: ``paper`` (Sec. III) and ``shortest`` (beyond the paper).

Both return exact paths of straight rolling segments: the orientation integrated along the waypoints
equals the goal orientation within 1e-9 rad, and the last waypoint is the goal itself.
"""
from __future__ import annotations

from ballplate_common.params import BallPlateParams
from ballplate_common.planner.paper import Plan, PlanningError, make_request, plan_paper
from ballplate_common.rotations import ArrayLike

MODES = ("paper", "shortest")


def plan(
    start_xy: ArrayLike,
    goal_xy: ArrayLike,
    goal_R: ArrayLike,
    start_R: ArrayLike | None = None,
    mode: str = "paper",
    params: BallPlateParams | None = None,
    workspace_half: float | None = None,
) -> Plan:
    """Plan a path from ``start_xy`` with orientation ``start_R`` (identity by default) to ``goal_xy``
    with orientation ``goal_R`` (rotations map the ball's body frame to the plate frame).

    ``workspace_half`` (default ``params.workspace_half``) bounds the ball centre: the ``shortest`` mode
    keeps every waypoint inside it, the ``paper`` mode only reports whether it does.
    """
    req = make_request(start_xy, goal_xy, goal_R, start_R, params, workspace_half)
    if mode == "paper":
        return plan_paper(req)
    if mode == "shortest":
        from ballplate_common.planner.shortest import plan_shortest

        return plan_shortest(req)
    raise PlanningError(f"unknown planning mode {mode!r} (expected one of {', '.join(MODES)})")


__all__ = ["MODES", "Plan", "PlanningError", "make_request", "plan"]
