"""Controllers of the ball on the reduced model (IPBC, PID) and the allocation to plate angles."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ballplate_common.control.allocation import DEFAULT_MAX_TILT, Allocation, allocate, force_from_tilt, max_force
from ballplate_common.control.ipbc import IPBC, REGULATION_GAINS, TRACKING_GAINS, IPBCGains
from ballplate_common.control.pid import PAPER_PID_GAINS, PID, PIDGains


@runtime_checkable
class Controller(Protocol):
    """What the high-level service swaps: a virtual force ``u`` (N) from the ball state ``(q, p = M q')`` and
    the reference ``(q_d, q_d', q_d'')``; ``saturated`` is the last allocation's flag (anti-windup)."""

    def update(self, q, p, q_d, qd_d, qdd_d, dt: float, saturated: bool | np.ndarray = False) -> np.ndarray: ...

    def reset(self) -> None: ...


__all__ = [
    "Allocation", "Controller", "DEFAULT_MAX_TILT", "IPBC", "IPBCGains", "PAPER_PID_GAINS", "PID", "PIDGains",
    "REGULATION_GAINS", "TRACKING_GAINS", "allocate", "force_from_tilt", "max_force",
]
