"""Lab hooks of the robot loop: what fault injection and the bench ask of a simulated run, kept out of the
loop's own logic. Each hook is always present and inert unless its config entry is set
(:class:`~hil_sim.process.config.RobotProcessConfig` ``image_blackouts``; ``timing_log`` is the runtime's
:class:`~ballplate_runtime.timing_log.TimingLog`).
"""
from __future__ import annotations

import logging
from typing import Any

log = logging.getLogger("ballplate.robot")


class ImageBlackouts:
    """Fault injection (``--fault vision-blackout``): stereo pairs captured inside a window ``[a, b)`` of
    simulated time are withheld, as if the camera link went dark; what was withheld is kept per window for
    the stats file (``summary``)."""

    def __init__(self, windows: list[tuple[float, float]]):
        self.windows = list(windows)
        self.withheld: dict[int, dict[str, Any]] = {}

    def withholds(self, stamp: float) -> bool:
        """True if the pair captured at ``stamp`` falls in a window (and count it)."""
        for i, (a, b) in enumerate(self.windows):
            if a - 1e-9 <= stamp < b - 1e-9:
                w = self.withheld.setdefault(i, {"from": a, "to": b, "withheld": 0, "first_withheld": stamp})
                if not w["withheld"]:
                    log.warning("vision blackout (fault): no stereo images from t=%.3f to t=%.3f", a, b)
                w["withheld"] += 1
                w["last_withheld"] = stamp
                return True
        return False

    def summary(self) -> list[dict[str, Any]]:
        return list(self.withheld.values())
