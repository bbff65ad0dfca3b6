"""The bare absolute-deadline loop the servo's timer is compared with (same re-anchoring rule)."""
from __future__ import annotations

import math
import time
from typing import Callable

from .samples import period_errors_us


def deadline_ticks(period: float, should_stop: Callable[[], bool], max_duration: float = math.inf) -> list[float]:
    """A bare absolute-deadline loop (``time.sleep`` to each deadline) with the servo timer's rule: after a
    stall longer than a period the schedule re-anchors on now (no burst). Returns the tick times
    (``time.monotonic()``)."""
    ticks: list[float] = []
    start = time.monotonic()
    deadline = start + period
    while not should_stop():
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
            continue
        if now - deadline > period:
            deadline = now
        deadline += period
        ticks.append(now)
        if now - start >= max_duration:
            break
    return ticks


def reference_loop(period: float, duration: float) -> list[float]:
    """The reference loop in this process for ``duration`` s: its period errors in us."""
    return period_errors_us(deadline_ticks(period, lambda: False, duration), period).tolist()
