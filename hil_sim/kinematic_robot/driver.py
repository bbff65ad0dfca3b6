"""Kinematic driver: a second, independent simulated robot (no pybullet).

The joints follow their (clamped, rate-limited) targets exactly, as an ideal positioning device (the
paper's time-scale separation). The ball follows the core's torque-controlled plate model
(:class:`ballplate_common.models.torque.TorqueModel`, yaw held at zero as the robot holds it) with the
plate's roll/pitch as a prescribed-motion input: only the model's two ball rows are integrated,

    p_b = dT*/dq_b = M_bb q_b' + M_bp (theta_p', phi_p')' + m (R^T r_o')_b
    p_b' = dT*/dq_b - dV/dq_b + m r_o' . (w_p x R e_b),

where the last terms add what the torque model leaves out, the plate centre's own motion ``r_o`` (zero when
the IK holds it, as in the paper). Symplectic Euler on the momenta at ``physics_hz``: a jump of the plate
rate at a new command changes the ball's velocity through ``M_bp`` but never its momentum, as physics does.
The ball's orientation follows the no-slip rolling constraint, ``R <- Rot(z x dq, |dq|/rho) R``, plus its spin
about the plate normal relative to the plate (zero, the model's no-twist rolling, unless the spinning friction
is too weak to make the ball follow the plate). Contact imperfections (docs/REALISM.md), the same model as
pybullet's to first order: ``ball.rolling_friction`` resists rolling with a torque of at most ``c N``
(:meth:`~KinematicRobotDriver._resist_rolling`), ``ball.spinning_friction`` the spin
(:meth:`~KinematicRobotDriver._spin_step`).
"""
from __future__ import annotations

import math

import numpy as np

from ballplate_common.kinematics import rotation_exp, rotation_log
from ballplate_common.models.torque import TorqueModel
from ballplate_common.plate import roll_pitch
from ballplate_common.station import StationConfig
from hil_sim.driver import FloatArray, JointStateSample
from hil_sim.simulated import SimulatedDriver

from .config import KinematicDriverConfig

Vec3 = tuple[float, float, float]


def _relative_rotation_vector(A: list[list[float]], B: list[list[float]]) -> Vec3:
    """``rotation_log(R_A @ R_B.T)`` for two poses given as rows of floats (``T[:3].tolist()``): the same
    formula as :func:`~ballplate_common.kinematics.rotation_log`, written out for the step's small rotations."""
    (a00, a01, a02, _), (a10, a11, a12, _), (a20, a21, a22, _) = A
    (b00, b01, b02, _), (b10, b11, b12, _), (b20, b21, b22, _) = B
    d00, d11, d22 = a00 * b00 + a01 * b01 + a02 * b02, a10 * b10 + a11 * b11 + a12 * b12, \
        a20 * b20 + a21 * b21 + a22 * b22
    angle = math.acos(max(-1.0, min(1.0, (d00 + d11 + d22 - 1.0) * 0.5)))
    if angle > math.pi - 1e-4:     # near pi (never in a 1 ms step): the general routine's symmetric branch
        D = np.array(A)[:, :3] @ np.array(B)[:, :3].T
        return tuple(rotation_log(D).tolist())   # type: ignore[return-value]
    f = 0.5 if angle < 1e-6 else angle / (2.0 * math.sin(angle))
    d21, d12 = a20 * b10 + a21 * b11 + a22 * b12, a10 * b20 + a11 * b21 + a12 * b22
    d02, d20 = a00 * b20 + a01 * b21 + a02 * b22, a20 * b00 + a21 * b01 + a22 * b02
    d10, d01 = a10 * b00 + a11 * b01 + a12 * b02, a00 * b10 + a01 * b11 + a02 * b12
    return (d21 - d12) * f, (d02 - d20) * f, (d10 - d01) * f


class KinematicRobotDriver(SimulatedDriver):
    """Ideal joints + the pH ball model: fast, exact to the model, independent of pybullet."""

    config_class = KinematicDriverConfig

    def __init__(self, config: KinematicDriverConfig | None = None, station: StationConfig | None = None):
        config = config or KinematicDriverConfig()
        super().__init__(config, station, physics_dt=1.0 / config.physics_hz)
        self.kcfg = config
        self.model = TorqueModel(self.params, yaw="fixed")
        self._loaded = False
        self._rolling_c = config.imperfection("ball.rolling_friction")     # m: resisting torque / normal force
        self._spinning_c = config.imperfection("ball.spinning_friction")   # m

    def _load(self) -> None:
        pr = self.params
        self._q = self.initial_q.copy()
        self._q_prev = self._q                # the joint velocity is (q - q_prev) / h, formed when read
        self._T = self.arm.world_from_plate(self._q)
        self._pose = self._T[:3].tolist()     # the same pose in floats: the step's scalar math reads it
        self._angles = roll_pitch(self._T[:3, :3])
        self._x, self._y = (float(v) for v in self.config.ball_start)
        self._xd = self._yd = 0.0
        self._px = self._py = 0.0             # ball momenta, model rows x, y
        self._Q = np.eye(3)                   # ball body -> plate
        self._spin = 0.0                      # ball's spin about the plate normal, relative to the plate, rad/s
        self._plate_spin = 0.0                # the plate's angular velocity about its normal, rad/s
        self._free: tuple[FloatArray, FloatArray, FloatArray] | None = None   # off the plate: c, v, R_wb
        # constants of the step (the parameters are frozen): M_bb = m + j / rho^2, the normal force's m g
        self._mbb = pr.m + pr.j / (pr.rho * pr.rho)
        self._mg = pr.m * pr.g
        self._j = pr.j
        self._half = pr.plate_half
        self._loaded = True

    def _unload(self) -> None:
        self._loaded = False

    # -------------------------------------------------------------- physics
    # One physics step in Python floats: every vector here has 2 or 3 components, where numpy's per-call cost
    # (~1 us) is many times the arithmetic; only the plate's forward kinematics and the ball's orientation
    # stay matrices. Same operations in the same order as the array form, so the trajectory is unchanged to
    # rounding (tests/test_kinematic_dynamics.py).
    def _substep(self, q_target: FloatArray, v_target: FloatArray) -> None:
        h = self.physics_dt
        self._q_prev, self._q = self._q, q_target.copy()
        P = self._pose
        T = self._T = self.arm.world_from_plate(self._q)
        pose = self._pose = T[:3].tolist()
        (R00, R01, R02, o0), (R10, R11, R12, o1), (R20, R21, R22, o2) = pose
        # plate roll/pitch from its normal (ballplate_common.plate.roll_pitch, inlined)
        a0, a1 = math.atan2(-R12, math.hypot(R02, R22)), math.atan2(R02, R22)
        r0, r1 = (a0 - self._angles[0]) / h, (a1 - self._angles[1]) / h
        self._angles = (a0, a1)
        wx, wy, wz = _relative_rotation_vector(pose, P)        # plate angular velocity, world
        wx, wy, wz = wx / h, wy / h, wz / h
        vx, vy, vz = (o0 - P[0][3]) / h, (o1 - P[1][3]) / h, (o2 - P[2][3]) / h   # plate centre velocity, world
        if self._free is not None:
            self._fall(h)
            return
        pr = self.params
        m, rho = pr.m, pr.rho
        # the ball's rows of M_r and dT*/dq_b - dV/dq_b (= 0.5 qdot^T dM_r/dq_b qdot - dV/dq_b) in closed form, in
        # floats (TorqueModel.ball_forces; the complex-step derivatives of all of M_r cost ~1.5 ms per period)
        mbb, _, m_xp, m_yt, m_yp, fx, fy = self.model.ball_forces(self._x, self._y, a0, a1, self._xd, self._yd,
                                                                  r0, r1)
        # r_o' . (w x R e_k) = (R e_k) . (r_o' x w)
        ux, uy, uz = vy * wz - vz * wy, vz * wx - vx * wz, vx * wy - vy * wx
        px = self._px + h * (fx + m * (R00 * ux + R10 * uy + R20 * uz))
        py = self._py + h * (fy + m * (R01 * ux + R11 * uy + R21 * uz))
        # M_bb = mbb I: no solve; M_bp = [[0, m_xp], [m_yt, m_yp]]
        xd = (px - m_xp * r1 - m * (R00 * vx + R10 * vy + R20 * vz)) / mbb
        yd = (py - m_yt * r0 - m_yp * r1 - m * (R01 * vx + R11 * vy + R21 * vz)) / mbb
        normal = self._mg * R22                               # normal force, to first order (plate at rest)
        if self._rolling_c > 0:
            px, py, xd, yd = self._resist_rolling(px, py, xd, yd, h * self._rolling_c * normal / rho)
        self._px, self._py, self._xd, self._yd = px, py, xd, yd
        self._spin_step(h, (R02, R12, R22), (R00, R10, R20), (R01, R11, R21), (wx, wy, wz),
                        h * self._spinning_c * normal / self._j)
        dx, dy = h * xd, h * yd
        x, y = self._x, self._y = self._x + dx, self._y + dy
        # rolling dq rotates the ball by |dq|/rho about z x dq (rotations.displacement_rotation, inlined: fast),
        # and its spin relative to the plate turns it about z
        self._Q = rotation_exp((-dy / rho, dx / rho, h * self._spin)) @ self._Q
        if abs(x) > self._half or abs(y) > self._half:                    # the centre passed the edge: it falls
            R = T[:3, :3]
            s = np.array([x, y, rho])
            c = R @ s + T[:3, 3]
            omega = np.array([wx, wy, wz])
            v = np.array([vx, vy, vz]) + np.cross(omega, R @ s) + R @ np.array([xd, yd, 0.0])  # once
            self._free = (c, v, R @ self._Q)

    def _resist_rolling(self, px: float, py: float, xd: float, yd: float,
                        impulse: float) -> tuple[float, float, float, float]:
        """ball.rolling_friction ``c``: the contact resists rolling with a torque of at most ``c N`` (pybullet's
        model), a generalised force ``c N / rho`` on the ball's rows against its motion over the plate. Coulomb
        treated implicitly, as pybullet's solver does: if this step's ``impulse`` can stop the rolling it does
        (the ball sticks while ``tan(tilt) < c / rho``), else it takes ``impulse`` off the momentum. Returns
        the momenta and velocities ``(p_x, p_y, x', y')`` after it."""
        mbb = self._mbb
        sx, sy = mbb * xd, mbb * yd             # the momentum change that would stop the ball (M_bb = mbb I)
        need = math.hypot(sx, sy)
        if need <= 0.0:
            return px, py, xd, yd
        k = min(1.0, impulse / need)
        return px - k * sx, py - k * sy, (1.0 - k) * xd, (1.0 - k) * yd

    def _spin_step(self, h: float, n: Vec3, e_x: Vec3, e_y: Vec3, omega: Vec3, limit: float) -> None:
        """The ball's spin ``s`` about the plate normal ``n``, relative to the plate. No contact force has a
        moment about ``n`` but the spinning friction, so (``w_r`` the ball's rolling angular velocity relative
        to the plate, ``w_p`` the plate's) ``s' = w_r . (w_p x n) - d(n . w_p)/dt``, opposed by a torque of at
        most ``c N`` (ball.spinning_friction, implicit Coulomb as for rolling: at most ``limit`` rad/s per
        step). With a physical spinning friction it stays 0, the model's rolling without twist; with none the
        ball keeps its own spin while the plate turns under it, as in pybullet. ``e_x, e_y, n``: the plate's
        axes in the world."""
        (n0, n1, n2), (wx, wy, wz), rho = n, omega, self.params.rho
        # w_r = R (-y', x', 0) / rho
        u, v = -self._yd, self._xd
        w0, w1, w2 = (e_x[0] * u + e_y[0] * v) / rho, (e_x[1] * u + e_y[1] * v) / rho, (e_x[2] * u + e_y[2] * v) / rho
        plate_spin = n0 * wx + n1 * wy + n2 * wz
        wxn0, wxn1, wxn2 = wy * n2 - wz * n1, wz * n0 - wx * n2, wx * n1 - wy * n0
        s = self._spin + h * (w0 * wxn0 + w1 * wxn1 + w2 * wxn2) - (plate_spin - self._plate_spin)
        self._plate_spin = plate_spin
        self._spin = 0.0 if abs(s) <= limit else s - math.copysign(limit, s)

    def _fall(self, h: float) -> None:
        assert self._free is not None
        c, v, R_wb = self._free
        v = v + h * np.array([0.0, 0.0, -self.params.g])
        c = c + h * v
        if self.kcfg.floor and c[2] < self.params.rho:
            c, v = np.array([c[0], c[1], self.params.rho]), np.zeros(3)
        self._free = (c, v, R_wb)

    def _scene(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        if self._free is not None:
            c, _, R_wb = self._free
            return self._T.copy(), c.copy(), R_wb.copy()
        R, o = self._T[:3, :3], self._T[:3, 3]
        c = R @ np.array([self._x, self._y, self.params.rho]) + o
        return self._T.copy(), c, R @ self._Q

    def _read(self) -> JointStateSample:
        # ideal positioning device: no dynamics, so no effort is modelled (zeros)
        qd = (self._q - self._q_prev) / self.physics_dt
        return JointStateSample(self._now(), self.joint_names, self._q.copy(), qd, np.zeros(self.dof))

    def _measured_position(self) -> FloatArray:
        return self._q.copy()

    @property
    def ball_on_plate(self) -> bool:
        return self._free is None

    def ball_velocity_plate(self) -> FloatArray:
        """Ball centre velocity relative to the plate, plate frame (x', y')."""
        return np.array([self._xd, self._yd])
