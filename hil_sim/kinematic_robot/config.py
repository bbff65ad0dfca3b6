"""Settings of the kinematic driver (JSON-loadable: ``KinematicDriverConfig.from_dict``)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hil_sim.driver import DriverConfig, config_from_dict


@dataclass(frozen=True)
class KinematicDriverConfig(DriverConfig):
    """The joints follow their (clamped, rate-limited) targets exactly; the ball follows the core's
    torque-controlled plate model (ballplate_common.models.torque, yaw held) with the plate's motion as a
    prescribed input, integrated at ``physics_hz`` (symplectic Euler on the momenta)."""

    physics_hz: float = 1000.0
    floor: bool = True          # a ball that leaves the plate falls (ballistic) until it rests at z = rho

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.physics_hz <= 0:
            raise ValueError("physics_hz must be > 0")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "KinematicDriverConfig":
        return config_from_dict(cls, data)
