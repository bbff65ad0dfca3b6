"""Plate orientation convention, used everywhere (setpoints, ground truth, allocation, IK).

The plate frame is nominally aligned with the world frame (x away from the robot base, y left, z up).
``roll`` rotates about world x, ``pitch`` about world y, applied in that order (extrinsic x then y):
``R_world_plate = Ry(pitch) @ Rx(roll)``. A positive pitch lowers the plate's +x edge, so gravity pushes
the ball towards +x; a positive roll raises the +y edge, pushing the ball towards -y. In the paper's
allocation (Sec. V-B) pitch is phi_p = arcsin(u_x / m g) and roll is theta_p = arcsin(-u_y / (m g cos phi_p)).
"""
from __future__ import annotations

import math

import numpy as np


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def plate_rotation(roll: float, pitch: float) -> np.ndarray:
    """R_world_plate for a plate tilted by (roll, pitch)."""
    return rot_y(pitch) @ rot_x(roll)


def roll_pitch(R_world_plate: np.ndarray) -> tuple[float, float]:
    """Inverse of :func:`plate_rotation` (the yaw part, if any, is ignored): from the plate normal."""
    n = np.asarray(R_world_plate)[:, 2]     # plate z axis in the world = Ry(p) Rx(r) e3 = (sp cr, -sr, cp cr)
    roll = math.atan2(-n[1], math.hypot(n[0], n[2]))
    pitch = math.atan2(n[0], n[2])
    return roll, pitch


def gravity_in_plate(roll: float, pitch: float, m: float, g: float) -> np.ndarray:
    """Gravity force on the ball expressed in the plate frame, R_p^T f_g (paper Sec. V-B)."""
    return plate_rotation(roll, pitch).T @ np.array([0.0, 0.0, -m * g])
