"""``ballplate plan --start X,Y --goal X,Y --goal-rotation R [--start-rotation R] [--planner paper|shortest]
[--json]``: plan a reconfiguration path and print its waypoints (``--mode`` is the old name of ``--planner``).

Rotations are nine comma-separated numbers, row-major, mapping the ball's body frame to the plate frame.
"""
from __future__ import annotations

import json
import math


def register(sub) -> None:
    p = sub.add_parser("plan", help="plan a path that rolls the ball to a goal position and orientation")
    p.add_argument("--start", required=True, metavar="X,Y", help="start position of the ball centre (m)")
    p.add_argument("--goal", required=True, metavar="X,Y", help="goal position of the ball centre (m)")
    p.add_argument("--goal-rotation", required=True, metavar="R", help="goal orientation: 9 numbers, row-major")
    p.add_argument("--start-rotation", default=None, metavar="R", help="start orientation (default identity)")
    # the same word as ``run --planner``; --mode stays as an alias for old scripts
    p.add_argument("--planner", "--mode", dest="planner", choices=("paper", "shortest"), default="paper",
                   help="paper (Sec. III, may leave the workspace) or shortest (stays inside); default paper")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _numbers(text: str, count: int, what: str) -> list[float]:
    """``count`` finite comma-separated numbers, or a UserError saying what is wrong."""
    from ballplate.cli import UserError

    parts = [t.strip() for t in text.split(",")]
    if len(parts) != count:
        raise UserError(f"{what} needs {count} comma-separated numbers, got {len(parts)}: {text!r}")
    try:
        values = [float(t) for t in parts]
    except ValueError:
        raise UserError(f"{what} has a value that is not a number: {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise UserError(f"{what} must be finite numbers: {text!r}")
    return values


def run(args) -> int:
    import numpy as np

    from ballplate.cli import UserError
    from ballplate_common.params import BallPlateParams
    from ballplate_common.planner import PlanningError, plan
    from ballplate_common.rotations import rotation_from_row_major

    half = BallPlateParams().workspace_half
    points = {}
    for name in ("start", "goal"):
        xy = _numbers(getattr(args, name), 2, f"--{name}")
        if max(abs(xy[0]), abs(xy[1])) > half:
            raise UserError(f"--{name} {xy[0]:g},{xy[1]:g} is off the plate: |x| and |y| must be <= {half:g} m")
        points[name] = np.array(xy)
    rotations = {}
    for name, text in (("goal-rotation", args.goal_rotation), ("start-rotation", args.start_rotation)):
        if text is None:
            rotations[name] = np.eye(3)
            continue
        try:
            rotations[name] = rotation_from_row_major(_numbers(text, 9, f"--{name}"), f"--{name}")
        except ValueError as exc:
            raise UserError(str(exc)) from None
    try:
        result = plan(points["start"], points["goal"], rotations["goal-rotation"], rotations["start-rotation"], mode=args.planner)
    except PlanningError as exc:
        raise UserError(str(exc)) from None

    if args.json:
        print(json.dumps(result.to_dict()))
        return 0
    from ballplate_common.planner import first_outside

    bad = first_outside(result.waypoints, half)
    where = "" if bad is None else f", first at waypoint {bad[0]} ({bad[1][0]:.4f}, {bad[1][1]:.4f})"
    print(f"planner {result.mode}: {len(result.waypoints) - 1} segments, {result.length_m:.4f} m, "
          f"{'inside' if bad is None else 'OUTSIDE'} the workspace (|x|, |y| <= {half:g} m){where}")
    print(f"{'#':>3} {'x [m]':>10} {'y [m]':>10} {'segment [m]':>12}")
    prev = None
    for i, (x, y) in enumerate(result.waypoints):
        seg = "" if prev is None else f"{math.hypot(x - prev[0], y - prev[1]):12.4f}"
        print(f"{i:>3} {x:10.5f} {y:10.5f} {seg}")
        prev = (x, y)
    return 0
