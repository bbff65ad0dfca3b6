"""Screening of lockstep ticks on the participant side (shared by every service that follows the clock)."""
from __future__ import annotations

import logging
import math

from ballplate_common import messages as msgs


class TickGuard:
    """Screens lockstep ticks before a participant works on (and acks) them.

    A schema-valid tick can still be wrong: a duplicate, one going back in time, or one far ahead of the
    clock (acking a forged ``seq = 10**9`` would tell the master we are done with every future tick, and
    lockstep would silently stop waiting for us). Such ticks are counted and neither processed nor acked.
    Time must advance from tick to tick, except from a ``sense`` tick to the ``act`` tick of the same exchange.
    ``resync_after`` consecutive rejections are taken as a restarted master: the clock is followed again.
    """

    MAX_SEQ_JUMP = 1000      # ticks (5 s at 200 Hz): a participant dropped and re-admitted may skip some
    MAX_TIME_JUMP = 10.0     # s of simulated time between consecutive accepted ticks

    def __init__(self, resync_after: int = 50, logger: logging.Logger | None = None):
        self.log = logger or logging.getLogger("ballplate_runtime.lockstep")
        self.seq: int | None = None
        self.stamp = -math.inf
        self.stage = "all"
        self.rejected = 0
        self._streak = 0
        self.resync_after = resync_after

    def accept(self, tick: msgs.ClockTick) -> bool:
        ok = self.seq is None or (
            self.seq < tick.seq <= self.seq + self.MAX_SEQ_JUMP
            and (self.stamp < tick.stamp <= self.stamp + self.MAX_TIME_JUMP
                 or (tick.stamp == self.stamp and self.stage == "sense" and tick.stage == "act")))
        if not ok:
            self._streak += 1
            if self._streak < self.resync_after:
                self.rejected += 1
                if self.rejected <= 5 or self.rejected % 1000 == 0:
                    self.log.warning("rejected clock tick #%d: seq %d at t=%.4f after seq %s at t=%.4f",
                                self.rejected, tick.seq, tick.stamp, self.seq, self.stamp)
                return False
            self.log.warning("clock restarted? following tick seq %d at t=%.4f", tick.seq, tick.stamp)
        self._streak = 0
        self.seq, self.stamp, self.stage = tick.seq, tick.stamp, tick.stage
        return True
