"""What ``ballplate campaign`` was asked, checked before anything starts; a bad argument is a CampaignError."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from ballplate_common.realism import Realism

DEFAULT_TRIAL_TIMEOUT = 900.0   # wall s: a 120 s-capped pybullet trial at the loaded machine's rtf 0.3 + start-up
DEFAULT_SPREAD = 0.5            # each imperfection drawn in [1 - s, 1 + s] x its distance from the ideal value

class CampaignError(ValueError):
    """A bad campaign argument (the CLI turns it into one line, exit 2)."""


@dataclass(frozen=True)
class CampaignConfig:
    """What ``ballplate campaign`` was asked (``as_dict`` goes to campaign.json as ``config``)."""

    trials: int
    out: str
    seed: int = 0
    realism: str = "ideal"
    perturb: tuple[str, ...] = ()
    spread: float = DEFAULT_SPREAD
    planner: str = "shortest"
    controller: str = "ipbc"
    driver: str = "pybullet"
    ball: str = "marked"
    duration: float | None = None
    tolerance_mm: float | None = None
    tolerance_rad: float | None = None
    workers: int | None = None
    ray_address: str | None = None
    trial_timeout: float = DEFAULT_TRIAL_TIMEOUT
    calibrate: bool = False        # each trial first calibrates its own head (`run --calibrate`)

    def check(self) -> "CampaignConfig":
        """Every argument, before anything starts (CampaignError, one line)."""
        from ballplate.scenarios import BALLS, CONTROLLERS, DRIVERS, PLANNERS
        from ballplate_common.realism import RealismError

        if self.trials < 1:
            raise CampaignError(f"--trials must be >= 1 (got {self.trials})")
        if self.seed < 0:
            raise CampaignError(f"--seed must be >= 0 (got {self.seed})")
        if not (math.isfinite(self.spread) and 0.0 <= self.spread <= 1.0):
            raise CampaignError(f"--spread must be in [0, 1] (got {self.spread})")
        if not (math.isfinite(self.trial_timeout) and self.trial_timeout > 0):
            raise CampaignError(f"--trial-timeout must be a positive number of seconds (got {self.trial_timeout})")
        if self.workers is not None and self.workers < 1:
            raise CampaignError(f"--workers must be >= 1 (got {self.workers})")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise CampaignError(f"--duration must be a positive number of seconds (got {self.duration})")
        for value, what in ((self.tolerance_mm, "--tolerance-mm"), (self.tolerance_rad, "--tolerance-rad")):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise CampaignError(f"{what} must be a positive number (got {value})")
        for value, allowed, what in ((self.planner, PLANNERS, "planner"), (self.controller, CONTROLLERS,
                                     "controller"), (self.driver, DRIVERS, "driver"), (self.ball, BALLS, "ball")):
            if value not in allowed:
                raise CampaignError(f"unknown {what} {value!r} (choose from {', '.join(allowed)})")
        try:
            Realism.build(self.realism, list(self.perturb))
        except RealismError as exc:
            raise CampaignError(str(exc)) from None
        return self

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["perturb"] = list(self.perturb)
        return d
