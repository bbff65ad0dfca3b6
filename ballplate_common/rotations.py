"""Rotations of the rolling ball: geodesic distance, the rolling primitive, path integration, ZXZ angles.

Convention (docs/ARCHITECTURE.md): ``R`` maps the ball's body frame to the plate frame. Rolling a distance
``L`` along a unit direction ``d`` of the plate plane, without slip or spin, rotates the ball by ``L/rho``
about ``z x d``, left-multiplied: ``R <- Rot(z x d, L/rho) @ R``. A displacement ``v = L d`` therefore has
the rotation vector ``z x v / rho = (-v_y, v_x, 0) / rho``.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from ballplate_common.params import DEFAULT_PARAMS

ArrayLike = np.ndarray | list | tuple


def as_matrix3(R: ArrayLike) -> np.ndarray:
    """A float (3, 3) array or ValueError: the one place shapes of rotation inputs are checked."""
    M = np.asarray(R, dtype=float)
    if M.shape != (3, 3):
        raise ValueError(f"a rotation matrix must be 3x3, got shape {M.shape}")
    return M


def is_rotation(R: ArrayLike, tol: float = 1e-6) -> bool:
    """True if ``R`` is a finite 3x3 matrix with ``R^T R = I`` and ``det R = +1``, both within ``tol``."""
    try:
        M = as_matrix3(R)
    except ValueError:
        return False
    if not np.all(np.isfinite(M)):
        return False
    if np.max(np.abs(M.T @ M - np.eye(3))) > tol:
        return False
    return abs(float(np.linalg.det(M)) - 1.0) <= tol


def rotation_from_row_major(vals: ArrayLike, what: str, tol: float = 1e-6) -> np.ndarray:
    """Nine numbers, row-major, as a rotation matrix, or ValueError saying in one line what is wrong with
    ``what`` (its name as the user wrote it): the one check of every rotation a user or a config gives."""
    flat = np.asarray(vals, dtype=float).ravel()
    if flat.size != 9:
        raise ValueError(f"{what} must be nine numbers, row-major (got {flat.size})")
    R = flat.reshape(3, 3)
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{what} has non-finite entries")
    orth = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if orth > tol or abs(det - 1.0) > tol:
        raise ValueError(f"{what} is not a rotation (|R^T R - I| = {orth:.2g}, det = {det:.6g})")
    return R


def nearest_rotation(R: ArrayLike) -> np.ndarray:
    """The rotation closest to ``R`` in the Frobenius norm (SVD projection): cleans up rounded input."""
    U, _, Vt = np.linalg.svd(as_matrix3(R))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    return U @ D @ Vt


def geodesic_distance(R: ArrayLike, Rd: ArrayLike) -> float:
    """``d_r = ||log(R^T Rd)||_F / sqrt(2)``: the angle of the relative rotation, in [0, pi].

    Computed from the relative quaternion as ``2 atan2(|q_vec|, |q_w|)``, which is accurate both near 0
    (no arccos of a trace close to 1) and near pi (no division by sin).
    """
    w, x, y, z = quaternion_wxyz(as_matrix3(R).T @ as_matrix3(Rd))   # closed form: scipy's cost ~1 ms a frame
    return 2.0 * math.atan2(float(np.linalg.norm(np.array([x, y, z]))), abs(w))   # numpy's norm: the same bits


def axis_rotation(axis: ArrayLike, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about the unit direction of ``axis`` (Rodrigues, via scipy)."""
    a = np.asarray(axis, dtype=float)
    n = float(np.linalg.norm(a))
    if n == 0.0:
        return np.eye(3)
    return Rotation.from_rotvec(a * (angle / n)).as_matrix()


def displacement_rotation(v: ArrayLike, rho: float = DEFAULT_PARAMS.rho) -> np.ndarray:
    """Rotation produced by rolling along the plate displacement ``v`` (2,): rotation vector ``z x v / rho``."""
    vx, vy = (float(c) for c in np.asarray(v, dtype=float).reshape(2))
    return Rotation.from_rotvec(np.array([-vy, vx, 0.0]) / rho).as_matrix()


def roll_rotation(direction: float | ArrayLike, length: float, rho: float = DEFAULT_PARAMS.rho) -> np.ndarray:
    """The rolling primitive: rotation after rolling ``length`` along ``direction``.

    ``direction`` is either an angle from the plate's x axis (rad) or a 2-vector (normalised here). A
    negative length rolls backwards. The result is ``Rot(z x d, length / rho)``.
    """
    if np.ndim(direction) == 0:
        a = float(direction)  # type: ignore[arg-type]
        d = np.array([math.cos(a), math.sin(a)])
    else:
        d = np.asarray(direction, dtype=float).reshape(2)
        n = float(np.linalg.norm(d))
        if n == 0.0:
            if length == 0.0:
                return np.eye(3)
            raise ValueError("a roll of non-zero length needs a non-zero direction")
        d = d / n
    return displacement_rotation(length * d, rho)


def integrate_path(waypoints: ArrayLike, R0: ArrayLike | None = None, rho: float = DEFAULT_PARAMS.rho) -> np.ndarray:
    """Orientation after rolling along the polyline ``waypoints`` (N, 2) from orientation ``R0``.

    Each straight segment is one rolling primitive, left-multiplied in the order travelled.
    """
    P = np.asarray(waypoints, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2 or len(P) < 1:
        raise ValueError(f"waypoints must have shape (N, 2) with N >= 1, got {P.shape}")
    R = np.eye(3) if R0 is None else as_matrix3(R0).copy()
    for v in np.diff(P, axis=0):
        R = displacement_rotation(v, rho) @ R
    return R


def zxz_matrix(theta: float, phi: float, psi: float) -> np.ndarray:
    """``Rz(theta) Rx(phi) Rz(psi)`` (the paper's ZXZ Euler angles, about the plate's fixed axes)."""
    return Rotation.from_euler("ZXZ", [theta, phi, psi]).as_matrix()


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def zxz_angles(R: ArrayLike) -> tuple[float, float, float]:
    """ZXZ angles ``(theta, phi, psi)`` with ``phi`` in [0, pi] and ``R = Rz(theta) Rx(phi) Rz(psi)``.

    Written out rather than taken from scipy because scipy's gimbal-lock handling zeroes the third angle
    already when ``phi`` is merely small (~1e-7), which leaves a reconstruction error of order ``phi``;
    a planner that must be exact to 1e-9 rad cannot afford that. Here the well-conditioned combination
    (``theta + psi`` near ``phi = 0``, ``theta - psi`` near ``phi = pi``) comes from the upper 2x2 block
    and the other from the third row and column, so ``zxz_matrix(*zxz_angles(R))`` reproduces ``R`` to
    rounding for every ``phi``. At exact gimbal lock (``sin phi == 0``) ``psi = 0``.
    """
    M = as_matrix3(R)
    s_phi = 0.5 * (math.hypot(M[2, 0], M[2, 1]) + math.hypot(M[0, 2], M[1, 2]))
    phi = math.atan2(s_phi, M[2, 2])
    if phi <= 0.5 * math.pi:
        total = math.atan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])  # theta + psi
        if s_phi == 0.0:
            return wrap_angle(total), phi, 0.0
        theta = math.atan2(M[0, 2], -M[1, 2])
        return theta, phi, wrap_angle(total - theta)
    diff = math.atan2(M[1, 0] + M[0, 1], M[0, 0] - M[1, 1])  # theta - psi
    if s_phi == 0.0:
        return wrap_angle(diff), phi, 0.0
    theta = math.atan2(M[0, 2], -M[1, 2])
    return theta, phi, wrap_angle(theta - diff)


def quaternion_wxyz(R: ArrayLike) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix; closed form (Shepperd's branch on the
    largest of the trace and the diagonal, as ``scipy.spatial.transform.Rotation.from_matrix`` does) without
    scipy's per-call overhead (the robot converts one matrix per 5 ms period for ground_truth.csv)."""
    m = np.asarray(R, float)
    m00, m01, m02 = float(m[0, 0]), float(m[0, 1]), float(m[0, 2])
    m10, m11, m12 = float(m[1, 0]), float(m[1, 1]), float(m[1, 2])
    m20, m21, m22 = float(m[2, 0]), float(m[2, 1]), float(m[2, 2])
    tr = m00 + m11 + m22
    # the first largest of (m00, m11, m22, trace), and scipy's operand order: the same floats in nearly all cases
    if m00 >= m11 and m00 >= m22 and m00 >= tr:
        x, y, z, w = 1 - tr + 2 * m00, m10 + m01, m20 + m02, m21 - m12
    elif m11 >= m22 and m11 >= tr:
        x, y, z, w = m10 + m01, 1 - tr + 2 * m11, m21 + m12, m02 - m20
    elif m22 >= tr:
        x, y, z, w = m20 + m02, m21 + m12, 1 - tr + 2 * m22, m10 - m01
    else:
        x, y, z, w = m21 - m12, m02 - m20, m10 - m01, 1 + tr
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        n = -n
    return w / n, x / n, y / n, z / n
