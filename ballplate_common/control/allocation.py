"""Control allocation (paper Sec. V-B): the plate tilt that makes gravity deliver the virtual force ``u``.

With ``R_p = Ry(pitch) Rx(roll)`` (:mod:`ballplate_common.plate`) the gravity force in the plate frame is
``m g [sin(pitch), -sin(roll) cos(pitch), -cos(roll) cos(pitch)]``, so

    pitch = arcsin(u_x / (m g)),   roll = arcsin(-u_y / (m g cos(pitch))).

Why ``m`` and not the reduced mass: on a static tilted plate the torque model gives exactly
``M qbar'' = [R_p^T f_g]_{xy}`` with ``M = m + j/rho^2``; with ``pbar = M qbar'`` that is ``pbar' = u``. The
rolling factor 5/7 (= m/M) is already in the momentum, so using ``M`` here would over-tilt by 7/5.

Saturation: ``|[R_p^T f_g]_{xy}| = m g sin(tilt)``, where ``tilt`` is the angle between the plate normal and
the vertical. Limiting the tilt to ``max_tilt`` is therefore the direction-preserving clamp
``u <- u * min(1, m g sin(max_tilt) / |u|)``; it also bounds ``|roll|`` and ``|pitch|`` by ``max_tilt``, covers
``|u| >= m g`` and never yields NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ballplate_common import plate
from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams

DEFAULT_MAX_TILT = math.radians(10.0)


@dataclass(frozen=True)
class Allocation:
    roll: float
    pitch: float
    saturated: bool            # u was clamped: hold the controller's integral (anti-windup)
    u_applied: np.ndarray      # the force the ball actually gets, (2,) N

    @property
    def tilt(self) -> float:
        """Angle between the plate normal and the vertical."""
        return math.acos(max(-1.0, min(1.0, math.cos(self.roll) * math.cos(self.pitch))))


def max_force(params: BallPlateParams = DEFAULT_PARAMS, max_tilt: float = DEFAULT_MAX_TILT) -> float:
    """The largest virtual force a tilt of ``max_tilt`` delivers: ``m g sin(max_tilt)``."""
    return params.m * params.g * math.sin(max_tilt)


def force_from_tilt(roll: float, pitch: float, params: BallPlateParams = DEFAULT_PARAMS) -> np.ndarray:
    """``[R_p^T f_g]_{xy}``: the virtual force a plate tilt delivers (the inverse of :func:`allocate`)."""
    return plate.gravity_in_plate(roll, pitch, params.m, params.g)[:2]


def allocate(u, params: BallPlateParams = DEFAULT_PARAMS, max_tilt: float = DEFAULT_MAX_TILT) -> Allocation:
    """Plate ``(roll, pitch)`` for the virtual force ``u = (u_x, u_y)`` (N, plate frame)."""
    u = np.asarray(u, dtype=float).reshape(-1)
    if u.shape != (2,):
        raise ValueError(f"u must have 2 components, got shape {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"u must be finite, got {u.tolist()}")
    if not 0.0 < max_tilt < math.pi / 2:
        raise ValueError(f"max_tilt must be in (0, pi/2) rad, got {max_tilt}")
    mg = params.m * params.g
    f_max = mg * math.sin(max_tilt)
    norm = math.hypot(u[0], u[1])
    saturated = norm > f_max
    if saturated:
        u = u * (f_max / norm)
    sp = max(-1.0, min(1.0, u[0] / mg))
    pitch = math.asin(sp)
    sr = max(-1.0, min(1.0, -u[1] / (mg * math.cos(pitch))))
    return Allocation(roll=math.asin(sr), pitch=pitch, saturated=bool(saturated), u_applied=u)
