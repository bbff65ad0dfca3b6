"""What the high level tracks: a maneuver (a path, its time law, when it started), the constant reference of
regulation, and the workspace check every plan passes before it is executed."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ballplate_common.planner import first_outside
from ballplate_common.trajectory import PathTrajectory, TrajectoryLimits

SAFETY_SAMPLE = 0.01   # s between the trajectory samples checked against the workspace before a plan is executed


def workspace_violation(waypoints: np.ndarray, reference: "PathTrajectory", half: float, what: str) -> str | None:
    """Why a plan must not be executed (its path or its time law leaves |x|, |y| <= half), or None."""
    bad = first_outside(waypoints, half)
    if bad is not None:
        i, (x, y) = bad
        return (f"{what} leaves the workspace: waypoint {i} of {len(waypoints) - 1} at ({x:.4f}, {y:.4f}) m is "
                f"outside |x|, |y| <= {half:.3f} m")
    ts = np.append(np.arange(0.0, reference.duration, SAFETY_SAMPLE), reference.duration)
    pts = np.array([reference.sample(float(t))[0] for t in ts])
    bad = first_outside(pts, half)
    if bad is not None:
        i, (x, y) = bad
        return (f"{what}'s trajectory leaves the workspace at t={ts[i]:.2f} s, ({x:.4f}, {y:.4f}) m, outside "
                f"|x|, |y| <= {half:.3f} m")
    return None


class ConstantReference:
    """A reference at rest at ``point`` (regulation, and holding the goal)."""

    def __init__(self, point: np.ndarray):
        self.point = np.asarray(point, float).reshape(2)
        self.duration = 0.0
        self.waypoints = np.array([self.point])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.point.copy(), np.zeros(2), np.zeros(2)

    def segment_at(self, t: float) -> int:
        return 0


@dataclass
class Maneuver:
    """What is being tracked: the path, its time law and when it started (bus clock)."""

    kind: str                  # "plan", "correction", "nudge" (a straight correction), "regulation"
    waypoints: np.ndarray
    t0: float
    reference: PathTrajectory | ConstantReference

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "waypoints": [[float(x), float(y)] for x, y in self.waypoints], "t0": self.t0}

    @classmethod
    def from_dict(cls, d: dict[str, Any], goal: np.ndarray, limits: TrajectoryLimits) -> "Maneuver":
        """The saved maneuver with its time law rebuilt from the waypoints (the same path and limits give the
        same law; regulation's reference is the goal)."""
        W = np.asarray(d["waypoints"], float).reshape(-1, 2)
        ref = ConstantReference(goal) if d["kind"] == "regulation" else PathTrajectory(W, limits)
        return cls(d["kind"], W, float(d["t0"]), ref)
