"""PID baseline of the paper's Sec. VI-A, designed on the Lagrangian model ``M q'' = u``.

    u = M (q_d'' - kp' e - kd' e' - ki' integral(e)),   e = q - q_d

makes every axis ``e''' + kd' e'' + kp' e' + ki' e = 0``: Hurwitz iff ``kp', kd', ki' > 0`` and
``kp' kd' > ki'``, the condition the paper states. So the primed gains are acceleration-level (1/s^2, 1/s,
1/s^3); the paper's ``kp' = 5.4, kd' = 1.8, ki' = 1.7`` give poles at ``-0.35`` and ``-0.73 +- 2.09j``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballplate_common.control.ipbc import _vec2
from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams


@dataclass(frozen=True)
class PIDGains:
    kp: float
    kd: float
    ki: float

    def __post_init__(self) -> None:
        for name in ("kp", "kd", "ki"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"PID gain {name} must be finite, got {v}")
        if not (self.kp > 0 and self.kd > 0 and self.ki >= 0):
            raise ValueError(f"PID needs kp > 0, kd > 0, ki >= 0, got kp={self.kp}, kd={self.kd}, ki={self.ki}")
        if not self.kp * self.kd > self.ki:
            raise ValueError(f"PID gains violate the Hurwitz condition kp*kd > ki "
                             f"(kp*kd = {self.kp * self.kd:g}, ki = {self.ki:g}): the closed loop would be unstable")


PAPER_PID_GAINS = PIDGains(kp=5.4, kd=1.8, ki=1.7)


class PID:
    """Same interface as :class:`~ballplate_common.control.ipbc.IPBC`; the integral of ``e`` is held while
    ``saturated`` (or ``freeze_integral``) is set."""

    def __init__(self, gains: PIDGains, params: BallPlateParams = DEFAULT_PARAMS) -> None:
        self.gains = gains
        self.params = params
        self.mass = params.reduced_mass
        self.freeze_integral = False
        self._integral = np.zeros(2)

    @property
    def integral(self) -> np.ndarray:
        return self._integral.copy()

    def reset(self) -> None:
        self._integral = np.zeros(2)

    def law(self, e: np.ndarray, e_dot: np.ndarray, integral: np.ndarray, qdd_d: np.ndarray) -> np.ndarray:
        """``u = M (q_d'' - kp' e - kd' e' - ki' integral)`` (pure; the integral's rate is ``e``)."""
        g = self.gains
        return self.mass * (np.asarray(qdd_d, float) - g.kp * e - g.kd * e_dot - g.ki * integral)

    def update(self, q, p, q_d, qd_d, qdd_d, dt: float, saturated: bool | np.ndarray = False) -> np.ndarray:
        """Virtual force ``u`` (N, plate frame) for the ball state ``(q, p = M q')`` and the reference."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        e = _vec2(q, "q") - _vec2(q_d, "q_d")
        e_dot = _vec2(p, "p") / self.mass - _vec2(qd_d, "qd_d")
        u = self.law(e, e_dot, self._integral, _vec2(qdd_d, "qdd_d"))
        hold = np.broadcast_to(np.asarray(saturated, bool) | self.freeze_integral, (2,))
        self._integral = np.where(hold, self._integral, self._integral + dt * e)
        return u
