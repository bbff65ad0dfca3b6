"""The link from the simulated stereo head to the bus: latency, jitter and loss of whole stereo pairs.

The robot process (:class:`hil_sim.process.loop.RobotLoop`) hands every captured pair to :meth:`ImageLink.push`
and asks :meth:`ImageLink.pop` once per control period for the pair to publish now. A pair captured at driver
time ``t`` is due at ``t + image.latency_ms + u * image.jitter_ms`` (``u`` uniform in [0, 1), seeded) and is
published at the first control period whose driver time is >= its due time: the delay a service sees is rounded
up to the 5 ms period grid (latency 15 ms -> 15 ms; 15 + 3 ms of jitter -> 15 or 20 ms). Pairs keep their capture
stamp. Order is kept: when a newer pair is due, every older one still queued is dropped as *overtaken* (it would
arrive behind a newer one, which a receiver of a stream discards), so at most one pair is published per period.
A pair is *lost* with probability ``image.drop_rate`` (seeded Bernoulli). Lockstep: all of it in simulated time,
deterministic for a seed; realtime: the same schedule, published at the periods' monotonic times.

Pure bookkeeping: no Zenoh, no rendering.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from ballplate_common.realism import KEYS, stream

F = TypeVar("F")

_EPS = 1e-9        # s: driver times are sums of periods; a pair due "at" a period is due in it


@dataclass
class LinkStats:
    captured: int = 0           # pairs handed to the link
    published: int = 0
    lost: int = 0               # image.drop_rate
    overtaken: int = 0          # dropped because a newer pair was due first (jitter)
    delay_sum: float = 0.0      # s, capture -> publication, of the published pairs
    delay_max: float = 0.0

    def as_dict(self, in_flight: int = 0) -> dict[str, Any]:
        return {"captured": self.captured, "published": self.published, "lost": self.lost,
                "overtaken": self.overtaken, "in_flight": in_flight,
                "mean_delay_ms": 1e3 * self.delay_sum / self.published if self.published else 0.0,
                "max_delay_ms": 1e3 * self.delay_max}


class ImageLink(Generic[F]):
    """Latency, jitter and loss of stereo pairs (module docstring). ``values``: resolved realism values."""

    def __init__(self, values: dict[str, float], seed: int) -> None:
        def get(k: str) -> float:
            return float(values.get(k, KEYS[k].default))

        self.latency = 1e-3 * get("image.latency_ms")
        self.jitter = 1e-3 * get("image.jitter_ms")
        self.drop_rate = get("image.drop_rate")
        self._jitter_rng = stream(seed, "image.jitter")
        self._drop_rng = stream(seed, "image.drop")
        self._queue: deque[tuple[float, float, F]] = deque()     # (capture time, due time, pair)
        self.stats = LinkStats()

    @property
    def active(self) -> bool:
        """False in the ideal world: the robot process then publishes each pair as it is captured."""
        return self.latency > 0.0 or self.jitter > 0.0 or self.drop_rate > 0.0

    def push(self, t_capture: float, frame: F) -> None:
        """A pair captured at driver time ``t_capture`` enters the link."""
        self.stats.captured += 1
        # both draws for every pair: one key's setting never shifts the other's stream
        u_jitter = float(self._jitter_rng.random())
        lost = float(self._drop_rng.random()) < self.drop_rate
        if lost:
            self.stats.lost += 1
            return
        self._queue.append((t_capture, t_capture + self.latency + self.jitter * u_jitter, frame))

    def pop(self, now: float) -> F | None:
        """The pair to publish at driver time ``now``, or None: the newest due one (older ones are overtaken)."""
        newest = None
        for i, (_, due, _) in enumerate(self._queue):
            if due <= now + _EPS:
                newest = i
        if newest is None:
            return None
        for _ in range(newest):
            self._queue.popleft()
            self.stats.overtaken += 1
        t_capture, _, frame = self._queue.popleft()
        self.stats.published += 1
        d = now - t_capture
        self.stats.delay_sum += d
        self.stats.delay_max = max(self.stats.delay_max, d)
        return frame

    def earliest_publication(self, next_capture: float) -> float:
        """The earliest driver time at which :meth:`pop` can return a pair, given the next capture's time: the
        due time of a queued pair, or that capture's plus the latency (jitter only adds)."""
        return min([due for _, due, _ in self._queue] + [next_capture + self.latency])

    @property
    def in_flight(self) -> int:
        return len(self._queue)

    def summary(self) -> dict[str, Any]:
        return self.stats.as_dict(self.in_flight)
