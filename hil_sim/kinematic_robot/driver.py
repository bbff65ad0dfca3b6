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
The ball's orientation follows the no-slip, no-spin rolling constraint, ``R <- Rot(z x dq, |dq|/rho) R``.
"""
from __future__ import annotations

import numpy as np

from ballplate_common.kinematics import rotation_exp, rotation_log
from ballplate_common.models.torque import TorqueModel
from ballplate_common.plate import roll_pitch
from ballplate_common.station import StationConfig
from hil_sim.driver import FloatArray, JointStateSample, SimulatedDriver

from .config import KinematicDriverConfig


class KinematicRobotDriver(SimulatedDriver):
    """Ideal joints + the pH ball model: fast, exact to the model, independent of pybullet."""

    config_class = KinematicDriverConfig

    def __init__(self, config: KinematicDriverConfig | None = None, station: StationConfig | None = None):
        config = config or KinematicDriverConfig()
        super().__init__(config, station, physics_dt=1.0 / config.physics_hz)
        self.kcfg = config
        self.model = TorqueModel(self.params, yaw="fixed")
        self._loaded = False

    def _load(self) -> None:
        self._q = self.initial_q.copy()
        self._qd = np.zeros(self.dof)
        self._T = self.arm.world_from_plate(self._q)
        self._angles = np.array(roll_pitch(self._T[:3, :3]))
        self._xy = np.array(self.config.ball_start, float)
        self._xyd = np.zeros(2)
        self._p = np.zeros(2)                 # ball momenta, model rows x, y
        self._Q = np.eye(3)                   # ball body -> plate
        self._free: tuple[FloatArray, FloatArray, FloatArray] | None = None   # off the plate: c, v, R_wb
        self._loaded = True

    def _unload(self) -> None:
        self._loaded = False

    # -------------------------------------------------------------- physics
    def _substep(self, q_target: FloatArray, v_target: FloatArray) -> None:
        h = self.physics_dt
        q_prev, T_prev = self._q, self._T
        self._q = q_target.copy()
        self._qd = (self._q - q_prev) / h
        T = self._T = self.arm.world_from_plate(self._q)
        angles = np.array(roll_pitch(T[:3, :3]))
        rates = (angles - self._angles) / h
        self._angles = angles
        R = T[:3, :3]
        omega = rotation_log(R @ T_prev[:3, :3].T) / h        # plate angular velocity, world
        r_o_dot = (T[:3, 3] - T_prev[:3, 3]) / h              # plate centre velocity, world
        if self._free is not None:
            self._fall(h)
            return
        m, rho = self.params.m, self.params.rho
        qfull = np.array([self._xy[0], self._xy[1], angles[0], angles[1]])
        qdot = np.array([self._xyd[0], self._xyd[1], rates[0], rates[1]])
        M, dM = self.model.mass_matrix_and_derivatives(qfull)
        force = 0.5 * np.array([qdot @ dM[k] @ qdot for k in (0, 1)]) - self.model.potential_gradient(qfull)[:2]
        # r_o' . (w x R e_k) = (R e_k) . (r_o' x w)
        u = np.array([r_o_dot[1] * omega[2] - r_o_dot[2] * omega[1], r_o_dot[2] * omega[0] - r_o_dot[0] * omega[2],
                      r_o_dot[0] * omega[1] - r_o_dot[1] * omega[0]])
        force += m * (R[:, :2].T @ u)
        self._p = self._p + h * force
        rhs = self._p - M[:2, 2:] @ rates - m * (R.T @ r_o_dot)[:2]
        self._xyd = np.linalg.solve(M[:2, :2], rhs)
        dxy = h * self._xyd
        self._xy = self._xy + dxy
        # rolling dq rotates the ball by |dq|/rho about z x dq (rotations.displacement_rotation, inlined: fast)
        self._Q = rotation_exp(np.array([-dxy[1], dxy[0], 0.0]) / rho) @ self._Q
        if np.any(np.abs(self._xy) > self.params.plate_half):   # the centre passed the edge: it falls
            s = np.array([self._xy[0], self._xy[1], rho])
            c = R @ s + T[:3, 3]
            v = r_o_dot + np.cross(omega, R @ s) + R @ np.array([self._xyd[0], self._xyd[1], 0.0])  # once
            self._free = (c, v, R @ self._Q)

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
        c = R @ np.array([self._xy[0], self._xy[1], self.params.rho]) + o
        return self._T.copy(), c, R @ self._Q

    def _read(self) -> JointStateSample:
        # ideal positioning device: no dynamics, so no effort is modelled (zeros)
        return JointStateSample(self._now(), self.joint_names, self._q.copy(), self._qd.copy(), np.zeros(self.dof))

    def _measured_position(self) -> FloatArray:
        return self._q.copy()

    @property
    def ball_on_plate(self) -> bool:
        return self._free is None

    def ball_velocity_plate(self) -> FloatArray:
        """Ball centre velocity relative to the plate, plate frame (x', y')."""
        return self._xyd.copy()
