"""The ball alone (paper Sec. V): the reduced model the controllers are designed on, and the ball on a plate
whose motion is prescribed (the plate as an ideal positioning device), integrated from the torque model.

Reduced model: ``qbar' = M^-1 pbar``, ``pbar' = u``, ``M = (m + j/rho^2) I2`` (the paper prints ``j/rho``).
On a *static* plate tilted by ``(roll, pitch)`` the torque model's first two rows give exactly
``M qbar'' = [R_p^T f_g]_{xy}``, so ``pbar' = u`` is realized by the gravity component itself (with ``m``,
not ``M``): the ball accelerates at ``(m/M) g ... = (5/7) g ...``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ballplate_common import plate
from ballplate_common.models.torque import TorqueModel, YawMode
from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams

ArrayLike = np.ndarray | tuple[float, float] | list[float]


class ReducedModel:
    """``H = 1/2 pbar^T M^-1 pbar`` with the virtual forces ``u`` entering as ``pbar' = u``."""

    n = 2

    def __init__(self, params: BallPlateParams = DEFAULT_PARAMS) -> None:
        self.params = params
        self.mass = params.reduced_mass

    def mass_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        return self.mass * np.eye(2)

    def input_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        return np.eye(2)

    def hamiltonian(self, q: np.ndarray, p: np.ndarray) -> float:
        p = np.asarray(p, float)
        return float(p @ p / (2.0 * self.mass))

    def grad_q(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.zeros(2)

    def grad_p(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.asarray(p, float) / self.mass

    def vector_field(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        return np.concatenate([x[2:] / self.mass, np.asarray(u, float)])

    def step(self, q: np.ndarray, p: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact step under a zero-order-hold ``u``."""
        u, p = np.asarray(u, float), np.asarray(p, float)
        return np.asarray(q, float) + (p * dt + 0.5 * u * dt**2) / self.mass, p + u * dt


def ball_acceleration_on_tilted_plate(roll: float, pitch: float,
                                      params: BallPlateParams = DEFAULT_PARAMS) -> np.ndarray:
    """Acceleration of a rolling ball on a static plate, in the plate frame:
    ``(m/M) [R_p^T f_g]_{xy} / m = (5/7) g [sin(pitch), -sin(roll) cos(pitch)]``."""
    f = plate.gravity_in_plate(roll, pitch, params.m, params.g)
    return f[:2] / params.reduced_mass


def _rolling_rotation(dx: float, dy: float, rho: float) -> np.ndarray:
    """Rotation of a ball rolling (no slip, no spin) by ``(dx, dy)``: angle ``|d|/rho`` about ``z x d``."""
    L = math.hypot(dx, dy)
    if L == 0.0:
        return np.eye(3)
    ax, ay = -dy / L, dx / L
    a = L / rho
    c, s, C = math.cos(a), math.sin(a), 1.0 - math.cos(a)
    return np.array([[c + ax * ax * C, ax * ay * C, ay * s],
                     [ax * ay * C, c + ay * ay * C, -ax * s],
                     [-ay * s, ax * s, c]])


@dataclass(frozen=True)
class BallState:
    """Ball on the plate: centre ``position`` and ``velocity`` in the plate frame (relative to the plate), and
    ``orientation`` mapping the ball's body frame to the plate frame.

    ``plate_rates`` are the plate's ``(roll', pitch')`` that ``velocity`` goes with (set by
    :meth:`BallOnMovingPlate.step`). The ball's momentum ``p_b = M_bb v + M_bp plate_rates`` is what no plate
    torque can change instantly, so the next step starts from it even if the plate's actual rates then differ
    from the extrapolated ones; ``None`` (a fresh state) means "the rates passed to the next step".
    """

    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    orientation: np.ndarray = field(default_factory=lambda: np.eye(3))
    plate_rates: np.ndarray | None = None


class BallOnMovingPlate:
    """The ball's rows of the torque model (11) with the plate angles prescribed (the robot as an ideal
    positioning device): the ball's momenta obey ``p_b' = -grad_{x,y} H`` (no input acts on them), with
    ``p_b = M_bb q_b' + M_bp q_plate'`` coupling in the plate's rates.

    ``yaw="fixed"`` (default) matches a plate held at exactly ``Ry(pitch) Rx(roll)`` (:mod:`ballplate_common.plate`);
    ``yaw="gimbal"`` uses the paper's eq. (6) instead. Within a step the plate angles follow the quadratic
    ``a + a' s + a'' s^2 / 2`` from the given angles, rates and accelerations; the ball is integrated with
    classical RK4 on substeps of at most ``max_substep``.

    ``spin_coupling``: folding the rolling constraint (1) into the co-energy, as (9)-(11) do, drops one force of
    the true (d'Alembert) rolling dynamics, ``(j/rho^2) Omega_z [y', -x']``, where ``Omega_z`` is the plate's spin
    about its own normal. Under (6) ``Omega_z = 0`` and the folded rows are exact; a plate held at
    ``Ry(pitch) Rx(roll)`` spins at ``Omega_z = -sin(roll) pitch'``, so the term is added by default (it is
    gyroscopic: it does no work). ``False`` gives the torque model's rows verbatim.
    """

    def __init__(self, params: BallPlateParams = DEFAULT_PARAMS, yaw: YawMode = "fixed",
                 max_substep: float = 2e-3, spin_coupling: bool = True) -> None:
        if not max_substep > 0.0:
            raise ValueError(f"max_substep must be > 0, got {max_substep}")
        self.params = params
        self.model = TorqueModel(params, yaw=yaw)
        self.max_substep = float(max_substep)
        self.spin_coupling = bool(spin_coupling)

    def momentum(self, position: np.ndarray, velocity: np.ndarray, plate_angles: np.ndarray,
                 plate_rates: np.ndarray) -> np.ndarray:
        """``p_b = M_bb v + M_bp (theta', phi')`` for the ball velocity ``v`` relative to the plate."""
        q = np.concatenate([position, plate_angles])
        M = self.model.mass_matrix(q)
        return M[:2, :2] @ np.asarray(velocity, float) + M[:2, 2:] @ np.asarray(plate_rates, float)

    def velocity(self, position: np.ndarray, p_b: np.ndarray, plate_angles: np.ndarray,
                 plate_rates: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`momentum`."""
        q = np.concatenate([position, plate_angles])
        M = self.model.mass_matrix(q)
        return np.linalg.solve(M[:2, :2], np.asarray(p_b, float) - M[:2, 2:] @ np.asarray(plate_rates, float))

    def _rhs(self, z: np.ndarray, angles: np.ndarray, rates: np.ndarray) -> np.ndarray:
        q = np.concatenate([z[:2], angles])
        M, dM = self.model.mass_matrix_and_derivatives(q, coords=(0, 1))
        v = np.linalg.solve(M[:2, :2], z[2:] - M[:2, 2:] @ rates)
        qdot = np.concatenate([v, rates])
        pdot = 0.5 * np.einsum("i,kij,j->k", qdot, dM, qdot) - self.model.potential_gradient(q)[:2]
        if self.spin_coupling:
            omega_z = self.model.body_rates(q, qdot)[2]
            pdot = pdot + (self.params.j / self.params.rho**2) * omega_z * np.array([v[1], -v[0]])
        return np.concatenate([v, pdot])

    def step(self, state: BallState, plate_angles: ArrayLike, plate_rates: ArrayLike,
             plate_accels: ArrayLike | None = None, dt: float = 5e-3) -> BallState:
        """Advance the ball by ``dt`` while the plate moves from ``plate_angles = (roll, pitch)`` with the given
        rates and accelerations (zero accelerations if ``None``). The returned velocity goes with the plate
        rates extrapolated to the end of the step (``state.plate_rates``); :meth:`velocity` gives it for others."""
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        a0 = np.asarray(plate_angles, float)
        r0 = np.asarray(plate_rates, float)
        al = np.zeros(2) if plate_accels is None else np.asarray(plate_accels, float)
        pos = np.asarray(state.position, float)
        r_ref = r0 if state.plate_rates is None else np.asarray(state.plate_rates, float)
        z = np.concatenate([pos, self.momentum(pos, state.velocity, a0, r_ref)])
        R = np.asarray(state.orientation, float)
        n = max(1, math.ceil(dt / self.max_substep - 1e-9))
        h = dt / n
        ang = lambda s: a0 + r0 * s + 0.5 * al * s * s  # noqa: E731
        rate = lambda s: r0 + al * s  # noqa: E731
        for i in range(n):
            s = i * h
            k1 = self._rhs(z, ang(s), rate(s))
            k2 = self._rhs(z + 0.5 * h * k1, ang(s + 0.5 * h), rate(s + 0.5 * h))
            k3 = self._rhs(z + 0.5 * h * k2, ang(s + 0.5 * h), rate(s + 0.5 * h))
            k4 = self._rhs(z + h * k3, ang(s + h), rate(s + h))
            z_new = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            R = _rolling_rotation(z_new[0] - z[0], z_new[1] - z[1], self.params.rho) @ R
            z = z_new
        vel = self.velocity(z[:2], z[2:], ang(dt), rate(dt))
        return BallState(position=z[:2].copy(), velocity=vel, orientation=R, plate_rates=rate(dt))
