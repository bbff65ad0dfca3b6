"""Integral passivity-based control of the ball on the reduced model (paper Sec. V-A, eq. 12-15).

Plant: ``q' = M^-1 p``, ``p' = u`` with ``M = m + j/rho^2`` (kg). With ``q~ = q - q_d``, ``p~ = p - M q_d'``:

    u     = M q_d'' - kp q~ - kd M^-1 p~ + u_i                       (12)
    u_i   = -kd ki (p~ - zeta) - kdi M^-1 p~                          (14)
    zeta' = -kp q~ - kdi M^-1 p~

Gains are SI as printed: ``kp`` N/m, ``kd`` and ``kdi`` kg/s (N per m/s), ``ki`` 1/kg (it weighs a momentum
squared in ``H_cl``); ``zeta`` is a momentum (kg m/s). The closed loop is (15) with ``k_id = k_di`` and
``H_cl = 1/2 p~^T M^-1 p~ + kp/2 |q~|^2 + ki/2 |p~ - zeta|^2``. Differentiating along (15) gives

    dH_cl/dt = -kd |grad_p H_cl|^2 - kdi |grad_p H_cl + grad_zeta H_cl|^2      (= ... - kdi |M^-1 p~|^2)

The paper prints ``grad_p - grad_zeta`` in the second term: a sign typo (see :meth:`IPBC.energy_rate_printed`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams


@dataclass(frozen=True)
class IPBCGains:
    """``kp, kd > 0``; ``ki, kdi >= 0`` (the paper takes them > 0; zero disables the respective term)."""

    kp: float
    kd: float
    ki: float
    kdi: float

    def __post_init__(self) -> None:
        for name in ("kp", "kd", "ki", "kdi"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"IPBC gain {name} must be finite, got {v}")
        if not (self.kp > 0 and self.kd > 0):
            raise ValueError(f"IPBC needs kp > 0 and kd > 0, got kp={self.kp}, kd={self.kd}")
        if self.ki < 0 or self.kdi < 0:
            raise ValueError(f"IPBC needs ki >= 0 and kdi >= 0, got ki={self.ki}, kdi={self.kdi}")


TRACKING_GAINS = IPBCGains(kp=1.9, kd=0.6, ki=0.6, kdi=0.1)     # paper, Tests 1 and 2
REGULATION_GAINS = IPBCGains(kp=1.1, kd=0.6, ki=1.2, kdi=0.2)   # paper, Sec. VI-A


def _vec2(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (2,):
        raise ValueError(f"{name} must have 2 components, got shape {np.shape(v)}")
    return a


class IPBC:
    """Eq. (12)-(14) with an integral state ``zeta``; ``update`` advances ``zeta`` by explicit Euler.

    Anti-windup: ``update(..., saturated=True)`` (the last command was clipped by the allocation) or
    ``freeze_integral = True`` holds ``zeta`` (conditional integration); a per-axis boolean array holds only
    those axes.
    """

    def __init__(self, gains: IPBCGains, params: BallPlateParams = DEFAULT_PARAMS) -> None:
        self.gains = gains
        self.params = params
        self.mass = params.reduced_mass
        self.freeze_integral = False
        self._zeta = np.zeros(2)

    @property
    def zeta(self) -> np.ndarray:
        return self._zeta.copy()

    def reset(self, zeta: np.ndarray | None = None) -> None:
        self._zeta = np.zeros(2) if zeta is None else _vec2(zeta, "zeta")

    # --- the law, as pure functions -----------------------------------------------------------------
    def errors(self, q, p, q_d, qd_d) -> tuple[np.ndarray, np.ndarray]:
        """``(q~, p~) = (q - q_d, p - M q_d')``."""
        return _vec2(q, "q") - _vec2(q_d, "q_d"), _vec2(p, "p") - self.mass * _vec2(qd_d, "qd_d")

    def law(self, q_t: np.ndarray, p_t: np.ndarray, zeta: np.ndarray, qdd_d: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
        """``(u, zeta')`` of (12) and (14) for the errors ``q~, p~`` and the integral state ``zeta``."""
        g, M = self.gains, self.mass
        v = p_t / M
        u_i = -g.kd * g.ki * (p_t - zeta) - g.kdi * v
        u = M * np.asarray(qdd_d, float) - g.kp * q_t - g.kd * v + u_i
        return u, -g.kp * q_t - g.kdi * v

    def update(self, q, p, q_d, qd_d, qdd_d, dt: float, saturated: bool | np.ndarray = False) -> np.ndarray:
        """Virtual force ``u`` (N, plate frame) for the ball state ``(q, p = M q')`` and the reference."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        q_t, p_t = self.errors(q, p, q_d, qd_d)
        u, zeta_dot = self.law(q_t, p_t, self._zeta, _vec2(qdd_d, "qdd_d"))
        hold = np.broadcast_to(np.asarray(saturated, bool) | self.freeze_integral, (2,))
        self._zeta = np.where(hold, self._zeta, self._zeta + dt * zeta_dot)
        return u

    # --- closed-loop energy (15) -------------------------------------------------------------------
    def energy(self, q_t: np.ndarray, p_t: np.ndarray, zeta: np.ndarray) -> float:
        """``H_cl`` of (15)."""
        g, M = self.gains, self.mass
        d = p_t - zeta
        return float(0.5 * p_t @ p_t / M + 0.5 * g.kp * q_t @ q_t + 0.5 * g.ki * d @ d)

    def energy_gradients(self, q_t, p_t, zeta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g, M = self.gains, self.mass
        return g.kp * q_t, p_t / M + g.ki * (p_t - zeta), -g.ki * (p_t - zeta)

    def energy_rate(self, q_t, p_t, zeta) -> float:
        """``dH_cl/dt = -kd |grad_p|^2 - kdi |grad_p + grad_zeta|^2`` (derived; <= 0)."""
        _, gp, gz = self.energy_gradients(q_t, p_t, zeta)
        s = gp + gz
        return float(-self.gains.kd * gp @ gp - self.gains.kdi * s @ s)

    def energy_rate_printed(self, q_t, p_t, zeta) -> float:
        """The rate as printed after (15), with ``grad_p - grad_zeta``: not the derivative of ``H_cl``."""
        _, gp, gz = self.energy_gradients(q_t, p_t, zeta)
        d = gp - gz
        return float(-self.gains.kd * gp @ gp - self.gains.kdi * d @ d)
