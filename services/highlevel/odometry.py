"""Orientation odometry (beyond the paper): the ball's orientation integrated from its estimated rolling path.

Vision sees a uniform sphere, so its orientation is never measured. Under pure rolling without spin the
orientation is a function of the path alone (``R <- Rot(z x d, L/rho) R`` per straight piece), so the
filtered positions, integrated from t = 0, estimate it. A deadband keeps jitter at rest from accumulating:
a new polyline vertex is taken only once the ball has moved ``min_step`` from the last one.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from ballplate_common.rotations import displacement_rotation, geodesic_distance, nearest_rotation


class OrientationOdometry:
    """Integrates ``R`` along the polyline of filtered positions (vertices at least ``min_step`` apart)."""

    def __init__(self, R0: np.ndarray, rho: float, min_step: float = 1e-3):
        if not (math.isfinite(min_step) and min_step >= 0):
            raise ValueError(f"min_step must be >= 0 (got {min_step})")
        self.R = nearest_rotation(np.asarray(R0, float))
        self.rho = rho
        self.min_step = min_step
        self.anchor: np.ndarray | None = None   # last vertex of the integrated polyline
        self.distance = 0.0                     # m rolled so far (integrated)
        self.vertices = 0

    def update(self, xy: np.ndarray) -> np.ndarray:
        """Feed the current estimated position; returns the orientation estimate."""
        p = np.asarray(xy, float).reshape(2)
        if not np.all(np.isfinite(p)):
            return self.R
        if self.anchor is None:
            self.anchor = p.copy()
            return self.R
        v = p - self.anchor
        L = float(np.hypot(v[0], v[1]))
        if L >= self.min_step and L > 0.0:
            self.R = displacement_rotation(v, self.rho) @ self.R
            self.anchor = p.copy()
            self.distance += L
            self.vertices += 1
            if self.vertices % 256 == 0:   # keep R orthonormal over long runs
                self.R = nearest_rotation(self.R)
        return self.R

    def error_to(self, R_goal: np.ndarray) -> float:
        return geodesic_distance(self.R, R_goal)

    # ------------------------------------------------------------------ checkpoint
    def to_dict(self) -> dict[str, Any]:
        return {"R": [float(v) for v in self.R.ravel()],
                "anchor": None if self.anchor is None else [float(v) for v in self.anchor],
                "distance": self.distance, "vertices": self.vertices, "min_step": self.min_step, "rho": self.rho}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OrientationOdometry":
        R = np.asarray(d["R"], float).reshape(3, 3)
        if not np.all(np.isfinite(R)):
            raise ValueError("odometry orientation is not finite")
        o = cls(np.eye(3), float(d["rho"]), float(d["min_step"]))
        o.R = R   # bit-exact: a resumed run continues from exactly the saved estimate
        o.anchor = None if d["anchor"] is None else np.asarray(d["anchor"], float).reshape(2)
        o.distance, o.vertices = float(d["distance"]), int(d["vertices"])
        return o
