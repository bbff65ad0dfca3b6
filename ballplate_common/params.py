"""Physical parameters of the ball-plate system (the paper's values, Sec. VI)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BallPlateParams:
    m: float = 0.216               # ball mass, kg
    rho: float = 0.035             # ball radius, m
    plate_size: float = 0.4        # square plate side, m
    plate_thickness: float = 0.005  # m
    m_p: float = 1.3               # plate mass, kg
    g: float = 9.81                # m/s^2

    @property
    def j(self) -> float:
        """Ball inertia about any axis through its centre (solid sphere)."""
        return 2.0 * self.m * self.rho**2 / 5.0

    @property
    def reduced_mass(self) -> float:
        """M of the reduced model, M = (m + j/rho^2) (the paper prints j/rho: a typo)."""
        return self.m + self.j / self.rho**2

    @property
    def plate_half(self) -> float:
        return self.plate_size / 2.0

    @property
    def workspace_half(self) -> float:
        """Half-width of the square the ball centre must stay in to stay on the plate."""
        return self.plate_half - self.rho

    @property
    def plate_inertia(self) -> tuple[float, float, float]:
        """Principal inertia (jx, jy, jz) of the plate as a thin box about its centre."""
        a, t = self.plate_size, self.plate_thickness
        jx = self.m_p * (a**2 + t**2) / 12.0
        jz = self.m_p * (a**2 + a**2) / 12.0
        return (jx, jx, jz)


DEFAULT_PARAMS = BallPlateParams()
