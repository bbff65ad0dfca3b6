"""Force-controlled plate, paper Sec. IV-A (eq. 2-4): the plate translates, the ball rolls on it.

Configuration ``q_t = [x, y, x_p, y_p]``: ball position in the plate frame, plate position in the world.
The mass matrix is *derived* from the co-energy (3) with the rolling constraint (1) and the kinematics (2)
by polarization of the quadratic form (:func:`quadratic_form_matrix`), not typed in; the printed (4) is
kept only to compare against. There is no potential (the plate stays level), so ``H = 1/2 p^T M^-1 p``.
"""
from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np

from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams

QuadraticForm = Callable[[np.ndarray], np.ndarray]


@lru_cache(maxsize=8)
def _polarization(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Probe vectors ``[e_i; e_i + e_j (i < j)]`` and the weights ``W`` with ``vec(M) = T(probes) @ W``."""
    eye = np.eye(n)
    iu, ju = np.triu_indices(n, k=1)
    V = np.concatenate([eye, eye[iu] + eye[ju]], axis=0)
    W = np.zeros((len(V), n, n))
    W[np.arange(n), np.arange(n), np.arange(n)] = 2.0           # M_ii = 2 T(e_i)
    for k, (i, j) in enumerate(zip(iu, ju)):                      # M_ij = T(e_i + e_j) - T(e_i) - T(e_j)
        for a, b in ((i, j), (j, i)):
            W[n + k, a, b] += 1.0
            W[i, a, b] -= 1.0
            W[j, a, b] -= 1.0
    V.flags.writeable = False
    W.flags.writeable = False
    return V, W.reshape(len(V), n * n)


def quadratic_form_matrix(T: QuadraticForm, n: int) -> np.ndarray:
    """The symmetric matrix ``M`` of a quadratic form ``T(v) = 1/2 v^T M v``, recovered exactly by polarization.

    ``T`` is called once, on the stacked probe vectors ``e_i`` and ``e_i + e_j`` (i < j), shape ``(K, n)``;
    then ``M_ii = 2 T(e_i)`` and ``M_ij = T(e_i + e_j) - T(e_i) - T(e_j)``. Extra leading axes of ``T``'s
    output are kept (``(..., n, n)``), which lets callers polarize a batch of configurations at once.
    """
    V, W = _polarization(n)
    t = T(V)
    return (t @ W).reshape(t.shape[:-1] + (n, n))


def rolling_angular_velocity(qdot_ball: np.ndarray, rho: float) -> np.ndarray:
    """Constraint (1), corrected: the ball's angular velocity relative to the plate, in the plate frame.

    No slip: ``omega_x = -ydot/rho``, ``omega_y = xdot/rho`` (the paper prints ``rho*ydot``); no spin: ``omega_z = 0``.
    """
    xd, yd = qdot_ball[..., 0], qdot_ball[..., 1]
    return np.stack([-yd / rho, xd / rho, np.zeros_like(xd)], axis=-1)


class ForceModel:
    """Port-Hamiltonian model of the ball on a plate driven by two horizontal forces (eq. 2-4)."""

    n = 4
    coordinates = ("x", "y", "x_p", "y_p")

    def __init__(self, params: BallPlateParams = DEFAULT_PARAMS) -> None:
        self.params = params
        self._M = quadratic_form_matrix(lambda v: self.kinetic_coenergy(np.zeros(4), v), 4)
        self._Minv = np.linalg.inv(self._M)
        self._G = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])

    # --- energy ---------------------------------------------------------------------------------------
    def kinetic_coenergy(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """Eq. (3): ``1/2 (m |r_b'|^2 + j |w_b|^2 + m_p |r_p'|^2)`` with (2) ``r_b = r_p + r_b^p`` and (1).

        Vectorized over leading axes of ``qdot``; ``q`` enters only through the (absent) dependence on it.
        """
        pr = self.params
        qdot = np.asarray(qdot)
        r_p_dot = np.stack([qdot[..., 2], qdot[..., 3], np.zeros_like(qdot[..., 0])], axis=-1)
        r_bp_dot = np.stack([qdot[..., 0], qdot[..., 1], np.zeros_like(qdot[..., 0])], axis=-1)
        r_b_dot = r_p_dot + r_bp_dot                       # R_p = I
        w_b = rolling_angular_velocity(qdot, pr.rho)       # w_b = w_b^p
        dot = lambda a, b: np.sum(a * b, axis=-1)  # noqa: E731  (no conj: keeps it usable with complex steps)
        return 0.5 * (pr.m * dot(r_b_dot, r_b_dot) + pr.j * dot(w_b, w_b) + pr.m_p * dot(r_p_dot, r_p_dot))

    def mass_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        """``M_t`` derived from (3) by polarization; constant (the plate does not rotate)."""
        return self._M.copy()

    def mass_matrix_printed(self) -> np.ndarray:
        """Eq. (4) as printed, with ``b0 = (m rho^2 + j)/rho`` (so ``b0/rho = m + j/rho^2``)."""
        pr = self.params
        b0 = (pr.m * pr.rho**2 + pr.j) / pr.rho
        m, mp = pr.m, pr.m_p
        return np.array([[b0 / pr.rho, 0, m, 0], [0, b0 / pr.rho, 0, m], [m, 0, m + mp, 0], [0, m, 0, m + mp]], float)

    def input_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        """``G_t = [e3 e4]``: the forces act along world x and y on the plate coordinates."""
        return self._G.copy()

    def potential(self, q: np.ndarray) -> float:
        """Zero: the ball's height never changes on a level translating plate."""
        return 0.0

    def hamiltonian(self, q: np.ndarray, p: np.ndarray) -> float:
        p = np.asarray(p, float)
        return float(0.5 * p @ self._Minv @ p)

    def grad_q(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.zeros(4)

    def grad_p(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        return self._Minv @ np.asarray(p, float)

    def output(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Passive output ``y = G^T grad_p H`` (the plate velocity): ``dH/dt = y^T u``."""
        return self._G.T @ self.grad_p(q, p)

    # --- dynamics -------------------------------------------------------------------------------------
    def vector_field(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Eq. (16) with this model: ``[qdot; pdot] = [grad_p H; -grad_q H + G u]`` for ``x = [q; p]``."""
        x = np.asarray(x, float)
        q, p = x[:4], x[4:]
        return np.concatenate([self.grad_p(q, p), -self.grad_q(q, p) + self._G @ np.asarray(u, float)])

    def step(self, q: np.ndarray, p: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact step under a zero-order-hold input (the model is linear with constant ``M``)."""
        f = self._G @ np.asarray(u, float)
        p = np.asarray(p, float)
        q_next = np.asarray(q, float) + self._Minv @ (p * dt + 0.5 * f * dt**2)
        return q_next, p + f * dt
