"""Kinematics of the serial arm holding the plate, parsed from its URDF (numpy; no pybullet). The IK's pose and
Jacobian may instead come from Pinocchio when it is installed (:data:`Engine`): the same numbers, faster.

The 200 Hz servo calls :meth:`ArmModel.solve_plate_orientation` every tick, so FK and the Jacobian are
written for speed (precomputed fixed transforms, Rodrigues rotations, no scipy in the loop) and the IK is a
damped-least-squares iteration that converges in one to three iterations when warm-started from the last
solution. The task is 6-D (plate centre fixed in the world + full plate orientation, yaw held by the
roll/pitch convention of :mod:`ballplate_common.plate`); the 7th degree of freedom is spent in the nullspace
pulling the arm towards a comfortable posture.

Jacobians are geometric, in the world frame, for the plate-frame origin: rows ``[v; omega]``.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .plate import plate_rotation


class KinematicsError(ValueError):
    """A URDF the model cannot use, or an IK that failed to converge."""


def rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z (R = Rz Ry Rx)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _origin(elem: ET.Element | None) -> np.ndarray:
    T = np.eye(4)
    if elem is None:
        return T
    xyz = [float(v) for v in elem.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in elem.get("rpy", "0 0 0").split()]
    T[:3, :3] = rpy_matrix(*rpy)
    T[:3, 3] = xyz
    return T


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` about unit ``axis``."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1.0 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def rotation_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle); a fast Rodrigues for inner loops."""
    x, y, z = rotvec.tolist() if isinstance(rotvec, np.ndarray) else (float(v) for v in rotvec)
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.eye(3)
    return _axis_rotation((x / angle, y / angle, z / angle), angle)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of ``R`` (axis * angle), robust near 0 and pi."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R).tolist()   # floats: inner loops
    cos_a = max(-1.0, min(1.0, (r00 + r11 + r22 - 1.0) * 0.5))
    w = np.array([r21 - r12, r02 - r20, r10 - r01])
    angle = math.acos(cos_a)
    if angle < 1e-6:
        return 0.5 * w
    if angle > math.pi - 1e-4:  # near pi the antisymmetric part vanishes: use the symmetric part
        d = np.diag(R)
        i = int(np.argmax(d))
        v = (R[:, i] + np.eye(3)[i]) / math.sqrt(max(2.0 * (1.0 + d[i]), 1e-12))
        return v / np.linalg.norm(v) * angle
    return w * (angle / (2.0 * math.sin(angle)))


Engine = Literal["numpy", "pinocchio", "auto"]
"""Who computes the arm's pose and Jacobian for the IK: this module's numpy chain, Pinocchio (``pin``, the
``kinematics`` extra: the same results to 1e-15, ~30x faster per pose and Jacobian, ~2x per servo IK solve;
``ballplate bench`` measures it), or ``auto``: Pinocchio when it is installed and can model the chain, else
numpy (the model says which, and why)."""


class _PinocchioChain:
    """The arm's chain as a Pinocchio model: the URDF's joints outside the chain to ``ee_link`` locked, a frame
    for the plate (``ee_link`` composed with the tool), the base applied outside (a world-aligned Jacobian at
    the plate's origin only rotates with it)."""

    def __init__(self, urdf_text: str, ee_link: str, tool: np.ndarray, base: np.ndarray, joint_names: list[str]):
        import pinocchio as pin   # the kinematics extra; ImportError: the caller falls back or says so

        self.version = pin.__version__
        try:
            model = pin.buildModelFromXML(urdf_text)
        except (RuntimeError, ValueError) as exc:
            raise KinematicsError(f"Pinocchio cannot read the URDF ({str(exc).splitlines()[0][:200]})") from None
        lock = [i for i, name in enumerate(model.names) if i > 0 and name not in joint_names]
        if lock:
            model = pin.buildReducedModel(model, lock, pin.neutral(model))
        if list(model.names)[1:] != list(joint_names) or model.nq != len(joint_names) or model.nv != model.nq:
            raise KinematicsError(f"Pinocchio's model of the chain ({list(model.names)[1:]}, nq {model.nq}) is not "
                                  f"the chain's joints {joint_names} with one coordinate each")
        if not model.existFrame(ee_link):
            raise KinematicsError(f"Pinocchio's model has no frame {ee_link!r}")
        ee = model.frames[model.getFrameId(ee_link)]
        self.frame = model.addFrame(pin.Frame("ballplate_plate", ee.parentJoint, model.getFrameId(ee_link),
                                              ee.placement * pin.SE3(np.asarray(tool, float)), pin.FrameType.OP_FRAME))
        self.model, self.data = model, model.createData()
        self._pin = pin
        self._world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._R = np.asarray(base, float)[:3, :3].copy()
        self._base = np.asarray(base, float).copy()
        self._identity_base = bool(np.array_equal(self._base, np.eye(4)))

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pin, model, data = self._pin, self.model, self.data
        J = pin.computeFrameJacobian(model, data, q, self.frame, self._world)   # runs the forward kinematics
        T = pin.updateFramePlacement(model, data, self.frame).homogeneous
        if self._identity_base:
            return T, J
        R = self._R
        J = np.vstack((R @ J[:3], R @ J[3:]))
        return self._base @ T, J


@dataclass(frozen=True)
class JointLimits:
    lower: np.ndarray       # rad
    upper: np.ndarray       # rad
    velocity: np.ndarray    # rad/s
    effort: np.ndarray      # N m


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    iterations: int
    position_error: float   # m, plate centre
    rotation_error: float   # rad, geodesic
    converged: bool


class ArmModel:
    """A serial chain from the URDF's root link to ``ee_link``, with a fixed ``tool`` transform to the
    plate frame. Only revolute/continuous joints are actuated; fixed joints are folded into the chain."""

    def __init__(self, urdf_path: str | Path, ee_link: str, tool: np.ndarray | None = None,
                 base: np.ndarray | None = None, *, urdf_text: str | None = None, engine: Engine = "numpy"):
        """``urdf_path``: the URDF file, or with ``urdf_text`` (the URDF itself, as a robot process serves it)
        only a name for messages. ``engine``: who computes the pose and Jacobian in the IK, ``jacobian`` and
        ``joint_velocity`` (see :data:`Engine`); :attr:`engine` says which one does, :attr:`engine_note` why."""
        self.urdf_path = str(urdf_path)
        self.ee_link = ee_link
        self.tool = np.eye(4) if tool is None else np.asarray(tool, float).copy()
        self.base = np.eye(4) if base is None else np.asarray(base, float).copy()
        try:
            root = ET.fromstring(urdf_text) if urdf_text is not None else ET.parse(self.urdf_path).getroot()
        except ET.ParseError as exc:
            raise KinematicsError(f"{self.urdf_path}: not valid URDF XML ({exc})") from None
        by_child = {j.find("child").get("link"): j for j in root.findall("joint")}  # type: ignore[union-attr]
        chain: list[ET.Element] = []
        link = ee_link
        if link not in {lk.get("name") for lk in root.findall("link")}:
            raise KinematicsError(f"link {ee_link!r} not in {self.urdf_path}")
        while link in by_child:
            j = by_child[link]
            chain.append(j)
            link = j.find("parent").get("link")  # type: ignore[union-attr]
        chain.reverse()
        self.base_link = link
        # Fold fixed joints: each actuated joint i has a fixed pre-transform (parent frame -> joint frame at q=0)
        pre: list[np.ndarray] = []
        axes: list[np.ndarray] = []
        names: list[str] = []
        links: list[str] = []       # child link of each actuated joint (its frame: after the joint's rotation)
        lower, upper, vel, eff = [], [], [], []
        acc = np.eye(4)
        for j in chain:
            T = _origin(j.find("origin"))
            jtype = j.get("type")
            if jtype == "fixed":
                acc = acc @ T
                continue
            if jtype not in ("revolute", "continuous"):
                raise KinematicsError(f"joint {j.get('name')!r}: type {jtype!r} not supported")
            pre.append(acc @ T)
            acc = np.eye(4)
            ax_el = j.find("axis")
            ax = np.array([float(v) for v in (ax_el.get("xyz") if ax_el is not None else "1 0 0").split()])
            axes.append(ax / np.linalg.norm(ax))
            names.append(j.get("name", ""))
            links.append(j.find("child").get("link"))  # type: ignore[union-attr]
            lim = j.find("limit")
            if jtype == "continuous" or lim is None:
                lo, hi = -math.inf, math.inf
            else:
                lo, hi = float(lim.get("lower", "-inf")), float(lim.get("upper", "inf"))
            lower.append(lo)
            upper.append(hi)
            vel.append(float(lim.get("velocity", "inf")) if lim is not None else math.inf)
            eff.append(float(lim.get("effort", "inf")) if lim is not None else math.inf)
        if not pre:
            raise KinematicsError(f"no actuated joint between {self.base_link!r} and {ee_link!r}")
        self._pre = np.array(pre)
        self._post = acc @ self.tool            # remaining fixed joints after the last actuated one, then tool
        self._axes = np.array(axes)
        self._pre_R = self._pre[:, :3, :3].copy()
        self._pre_t = self._pre[:, :3, 3].copy()
        self._axis_is_z = [bool(np.allclose(a, (0.0, 0.0, 1.0))) for a in axes]
        # world_from_plate's batched form: pre_R Rot(k, q) = cos q * A + sin q * B + C (Rodrigues with K = [k]x:
        # A = -pre_R K^2, B = pre_R K, C = pre_R (I + K^2)); the base folded into the first joint, the fixed
        # rest and the tool appended, the chain of 4x4s is multiplied pairwise, log2(n) batched products (a
        # simulator's per-step plate pose: a handful of numpy calls instead of ~30)
        K = np.array([[[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]] for a in axes])
        K2 = K @ K
        pre_R, pre_t = self._pre_R.copy(), self._pre_t.copy()
        pre_R[0], pre_t[0] = self.base[:3, :3] @ pre_R[0], self.base[:3, :3] @ pre_t[0] + self.base[:3, 3]
        self._fk_A = -pre_R @ K2
        self._fk_B = pre_R @ K
        self._fk_C = pre_R @ (np.eye(3) + K2)
        n_mats = len(axes) + 1
        size = 1 << (n_mats - 1).bit_length()          # padded with identities to a power of two
        self._fk_G = np.tile(np.eye(4), (size, 1, 1))
        self._fk_G[:len(axes), :3, 3] = pre_t
        self._fk_G[len(axes)] = self._post
        self.joint_names: list[str] = names
        self.link_names: list[str] = [self.base_link, *links]
        self.limits = JointLimits(np.array(lower), np.array(upper), np.array(vel), np.array(eff))
        self.engine: str = "numpy"
        self.engine_note = "asked for" if engine == "numpy" else ""
        self._pin: _PinocchioChain | None = None
        if engine not in ("numpy", "pinocchio", "auto"):
            raise KinematicsError(f"engine must be 'numpy', 'pinocchio' or 'auto' (got {engine!r})")
        if engine != "numpy":
            try:
                self._pin = _PinocchioChain(urdf_text if urdf_text is not None else Path(self.urdf_path).read_text(),
                                            ee_link, self.tool, self.base, names)
                self.engine, self.engine_note = "pinocchio", f"pinocchio {self._pin.version}"
            except (ImportError, KinematicsError) as exc:
                if engine == "pinocchio":
                    raise KinematicsError(f"engine 'pinocchio': {exc}") from None
                self.engine_note = f"pinocchio not usable ({exc})"

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    # ------------------------------------------------------------------ forward kinematics
    def _frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint axes (world), joint origins (world), and world_from_plate."""
        R = self.base[:3, :3]
        t = self.base[:3, 3]
        n = self.dof
        z = np.empty((n, 3))
        p = np.empty((n, 3))
        for i in range(n):
            t = t + R @ self._pre_t[i]
            R = R @ self._pre_R[i]
            p[i] = t
            if self._axis_is_z[i]:
                c, s = math.cos(q[i]), math.sin(q[i])
                z[i] = R[:, 2]
                Rq = np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
            else:
                z[i] = R @ self._axes[i]
                Rq = _axis_rotation(self._axes[i], float(q[i]))
            R = R @ Rq
        T = np.empty((4, 4))
        T[:3, :3] = R @ self._post[:3, :3]
        T[:3, 3] = t + R @ self._post[:3, 3]
        T[3] = (0.0, 0.0, 0.0, 1.0)
        return z, p, T

    def world_from_plate(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the plate frame (tool applied) at joint positions ``q`` (equal to ``_frames``' to
        rounding; the tests compare them)."""
        q = np.asarray(q, float)
        n = len(q)
        G = self._fk_G.copy()
        G[:n, :3, :3] = np.cos(q)[:, None, None] * self._fk_A + np.sin(q)[:, None, None] * self._fk_B + self._fk_C
        while len(G) > 1:
            G = G[0::2] @ G[1::2]
        return G[0]

    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """(dof + 1, 4, 4) world poses of :attr:`link_names`' URDF frames: the base link, then each actuated
        joint's child link (for drawing the arm; the last is :meth:`world_from_ee` when no fixed joint
        follows it)."""
        q = np.asarray(q, float)
        out = np.empty((self.dof + 1, 4, 4))
        T = self.base.copy()
        out[0] = T
        for i in range(self.dof):
            J = np.eye(4)
            J[:3, :3] = self._pre_R[i] @ _axis_rotation(self._axes[i], float(q[i]))
            J[:3, 3] = self._pre_t[i]
            T = T @ J
            out[i + 1] = T
        return out

    def world_from_ee(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of ``ee_link``'s URDF frame (no tool)."""
        return self.world_from_plate(q) @ np.linalg.inv(self.tool)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """6 x dof geometric Jacobian of the plate-frame origin, world frame, rows [v; omega]."""
        if self._pin is not None:
            return self._pin.pose_and_jacobian(np.asarray(q, float))[1]
        z, p, T = self._frames(np.asarray(q, float))
        return self._jacobian(z, p, T)

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """world_from_plate and the Jacobian at ``q``, by the model's engine (the IK's inner step)."""
        if self._pin is not None:
            return self._pin.pose_and_jacobian(np.asarray(q, float))
        z, p, T = self._frames(np.asarray(q, float))
        return T, self._jacobian(z, p, T)

    @staticmethod
    def _jacobian(z: np.ndarray, p: np.ndarray, T: np.ndarray) -> np.ndarray:
        d = T[:3, 3] - p
        J = np.empty((6, len(z)))
        J[0] = z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1]   # z x d, written out (np.cross is slow for 7 rows)
        J[1] = z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2]
        J[2] = z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0]
        J[3:] = z.T
        return J

    def joint_velocity(self, q: np.ndarray, twist: np.ndarray, damping: float = 1e-3,
                       q_comfort: np.ndarray | None = None, nullspace_gain: float = 0.0) -> np.ndarray:
        """Joint velocities realizing the plate twist ``[v; omega]`` (world frame), damped least squares
        (the servo's velocity feed-forward)."""
        J = self.jacobian(q)
        A = J @ J.T + damping**2 * np.eye(6)
        qd = J.T @ np.linalg.solve(A, np.asarray(twist, float))
        if q_comfort is not None and nullspace_gain > 0:
            J_pinv = J.T @ np.linalg.inv(A)
            qd += (np.eye(self.dof) - J_pinv @ J) @ (nullspace_gain * (np.asarray(q_comfort) - q))
        return qd

    # ------------------------------------------------------------------ inverse kinematics
    def solve_pose(self, R_target: np.ndarray, p_target: np.ndarray, q_seed: np.ndarray, *,
                   q_comfort: np.ndarray | None = None, nullspace_gain: float = 0.5,
                   max_iterations: int = 50, position_tolerance: float = 1e-6,
                   rotation_tolerance: float = 1e-6, damping: float = 1e-3,
                   limit_margin: float = 0.02, max_step: float = 0.3) -> IKResult:
        """Damped least squares on the 6-D pose error with a nullspace pull towards ``q_comfort``.

        Each iterate is clipped into the joint limits shrunk by ``limit_margin`` (rad), so the result is
        always inside the limits; a target that needs a joint beyond them ends unconverged (``converged``
        False) at the closest reachable posture rather than violating a limit.
        """
        R_target = np.asarray(R_target, float)
        p_target = np.asarray(p_target, float)
        q = np.array(q_seed, float)
        lo = self.limits.lower + limit_margin
        hi = self.limits.upper - limit_margin
        q = np.clip(q, lo, hi)
        eye6, eyen = np.eye(6), np.eye(self.dof)
        e = np.zeros(6)
        pos_err = rot_err = math.inf
        it = 0
        pin = self._pin
        for it in range(max_iterations + 1):
            if pin is not None:
                T, J = pin.pose_and_jacobian(q)
            else:
                z, p, T = self._frames(q)
            e[:3] = p_target - T[:3, 3]
            e[3:] = rotation_log(R_target @ T[:3, :3].T)   # world-frame rotation taking current to target
            pos_err, rot_err = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if (pos_err <= position_tolerance and rot_err <= rotation_tolerance) or it == max_iterations:
                break
            if pin is None:
                J = self._jacobian(z, p, T)
            A_inv = np.linalg.inv(J @ J.T + damping**2 * eye6)
            J_pinv = J.T @ A_inv
            dq = J_pinv @ e
            if q_comfort is not None and nullspace_gain > 0:
                dq += (eyen - J_pinv @ J) @ (nullspace_gain * (q_comfort - q))
            step = float(np.max(np.abs(dq)))
            if step > max_step:
                dq *= max_step / step
            q = np.clip(q + dq, lo, hi)
        return IKResult(q, it, pos_err, rot_err,
                        pos_err <= position_tolerance and rot_err <= rotation_tolerance)

    def solve_plate_orientation(self, R_target: np.ndarray | tuple[float, float], q_seed: np.ndarray,
                                plate_center_world: np.ndarray, **kwargs) -> IKResult:
        """Joints that tilt the plate to ``R_target`` (a 3x3 rotation, or ``(roll, pitch)`` per
        :func:`ballplate_common.plate.plate_rotation`) keeping its centre at ``plate_center_world``.
        Keyword arguments go to :meth:`solve_pose`."""
        if isinstance(R_target, tuple) or np.shape(R_target) == (2,):
            roll, pitch = (float(v) for v in R_target)  # type: ignore[union-attr]
            R = plate_rotation(roll, pitch)
        else:
            R = np.asarray(R_target, float)
        return self.solve_pose(R, np.asarray(plate_center_world, float), q_seed, **kwargs)

    def clamp(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.limits.lower, self.limits.upper)
