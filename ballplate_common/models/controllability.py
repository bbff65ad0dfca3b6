"""Controllability of the plate models (paper Appendix II), computed from the models themselves.

``A, B`` are central-difference Jacobians of the port-Hamiltonian vector field ``x' = f(x, u)`` at the
equilibrium ``x = 0, u = 0`` (ball at the centre of the level plate, everything at rest). The Kalman matrix
``K = [B, AB, ..., A^(2n-1) B]`` is ranked by its singular values: ``rank = #{sigma_i > RANK_RTOL sigma_1}``.

Tolerance: the Jacobians are accurate to ~1e-10 relative (``h = 1e-6`` about a zero state, where the
truncation error ``h^2 f'''`` and the rounding ``eps |f| / h`` are both tiny), so ``RANK_RTOL = 1e-9`` sits
far above the numerical noise and far below any physical singular value. :class:`RankResult` keeps the
singular values so the gap can be checked (the force model's dropped ones come out below 1e-15 sigma_1; the torque
model's smallest kept one is ~1e-3 sigma_1 in SI units).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ballplate_common.models.force import ForceModel
from ballplate_common.models.torque import TorqueModel, YawMode
from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams

RANK_RTOL = 1e-9
JACOBIAN_STEP = 1e-6


class PortHamiltonianModel(Protocol):
    """What the analysis needs from a model: ``n`` configuration coordinates and ``x' = f(x, u)``."""

    n: int

    def vector_field(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...


def linearize(model: PortHamiltonianModel, x0: np.ndarray | None = None, u0: np.ndarray | None = None,
              n_inputs: int = 2, h: float = JACOBIAN_STEP) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B) = (df/dx, df/du)`` at ``(x0, u0)`` (default: the zero equilibrium) by central differences."""
    nx = 2 * model.n
    x0 = np.zeros(nx) if x0 is None else np.asarray(x0, float)
    u0 = np.zeros(n_inputs) if u0 is None else np.asarray(u0, float)
    A = np.column_stack([(model.vector_field(x0 + h * e, u0) - model.vector_field(x0 - h * e, u0)) / (2 * h)
                         for e in np.eye(nx)])
    B = np.column_stack([(model.vector_field(x0, u0 + h * e) - model.vector_field(x0, u0 - h * e)) / (2 * h)
                         for e in np.eye(len(u0))])
    return A, B


def kalman_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[B, AB, ..., A^(n-1) B]``, shape ``(n, n m)``."""
    blocks = [np.asarray(B, float)]
    for _ in range(A.shape[0] - 1):
        blocks.append(A @ blocks[-1])
    return np.hstack(blocks)


@dataclass(frozen=True)
class RankResult:
    rank: int
    states: int
    singular_values: tuple[float, ...]
    rtol: float

    @property
    def controllable(self) -> bool:
        return self.rank == self.states

    def as_dict(self) -> dict[str, int]:
        return {"rank": self.rank, "states": self.states}


def kalman_rank(A: np.ndarray, B: np.ndarray, rtol: float = RANK_RTOL) -> RankResult:
    """SVD rank of the Kalman matrix, relative tolerance ``rtol``."""
    s = np.linalg.svd(kalman_matrix(A, B), compute_uv=False)
    rank = int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0
    return RankResult(rank=rank, states=A.shape[0], singular_values=tuple(float(v) for v in s), rtol=rtol)


def force_controllability(params: BallPlateParams = DEFAULT_PARAMS) -> RankResult:
    """Eq. (17): the force-controlled plate (paper: rank 4 of 8)."""
    return kalman_rank(*linearize(ForceModel(params)))


def torque_controllability(params: BallPlateParams = DEFAULT_PARAMS, yaw: YawMode = "gimbal") -> RankResult:
    """Eq. (19): the torque-controlled plate linearized at the origin (paper: rank 8 of 8)."""
    return kalman_rank(*linearize(TorqueModel(params, yaw=yaw)))


def controllability_report(params: BallPlateParams = DEFAULT_PARAMS) -> dict[str, RankResult]:
    return {"force": force_controllability(params), "torque": torque_controllability(params)}
