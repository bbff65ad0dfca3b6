"""The bench's per-process timing log: wall times (``time.monotonic``) of a process's frames or ticks, written
as JSON at exit for ``ballplate bench`` to join across processes (:mod:`ballplate.lab.bench.realtime`).

A process holds one :class:`TimingLog` whatever its config says: without a path it keeps nothing and writes
nothing, so the hot loops call it unconditionally instead of branching on a bench switch.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class TimingLog:
    """Named series (``add("frames", stamp, t0, t1)`` appends a row, ``add("ticks", t)`` a bare value), written
    once as ``{"clock": ..., <series>: [...]}`` to ``path``; inert if ``path`` is empty."""

    def __init__(self, path: str | None, clock: str, series: tuple[str, ...]):
        self.path, self.clock = path or "", clock
        self.series: dict[str, list[Any]] = {name: [] for name in series}

    @property
    def enabled(self) -> bool:
        return bool(self.path)

    def add(self, series: str, *values: Any) -> None:
        if self.path:
            self.series[series].append(values[0] if len(values) == 1 else values)

    def write(self) -> None:
        if self.path:
            Path(self.path).write_text(json.dumps({"clock": self.clock, **self.series}))
