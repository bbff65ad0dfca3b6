"""Statistics every figure is made of: ``stats`` of samples, the period figures, wall time of a call, and
the error a figure that cannot be measured reports in its place."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

PERIOD = 0.005   # s, the servo's nominal period (ServoConfig.rate_hz = 200)


def stats(samples) -> dict:
    a = np.asarray(list(samples), dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "min": float(a.min()),
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def period_errors_us(ticks, period: float = PERIOD) -> np.ndarray:
    """``|t_k - t_(k-1) - period|`` in us for consecutive tick times (s)."""
    t = np.asarray(ticks, float)
    return np.abs(np.diff(t) - period) * 1e6


def period_figure(ticks, period: float = PERIOD) -> dict:
    """Statistics of the period errors plus how often a period was lost (gaps over 2 and 10 ms)."""
    t = np.asarray(ticks, float)
    d = np.diff(t)
    out = stats(period_errors_us(t, period))
    out.update({"gaps_over_2_periods": int(np.sum(d > 2 * period)), "gaps_over_10ms": int(np.sum(d > 0.010)),
                "window_s": float(t[-1] - t[0]) if t.size > 1 else 0.0})
    return out


def period_figure_segments(segments: list[list[float]], period: float = PERIOD) -> dict:
    """:func:`period_figure` over several separate tick sequences (no period across two of them)."""
    segs = [np.asarray(t, float) for t in segments if len(t) >= 2]
    if not segs:
        return {"n": 0}
    errs = np.concatenate([period_errors_us(t, period) for t in segs])
    d = np.concatenate([np.diff(t) for t in segs])
    out = stats(errs)
    out.update({"gaps_over_2_periods": int(np.sum(d > 2 * period)), "gaps_over_10ms": int(np.sum(d > 0.010)),
                "window_s": float(sum(t[-1] - t[0] for t in segs))})
    return out


def timed(fn: Callable[[], object], n: int, warmup: int = 5) -> list[float]:
    """Wall time of ``fn()`` in ms, ``n`` times after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def error_figure(exc: BaseException | str) -> dict:
    """A figure that could not be measured, in its place: ``{"error": one line of at most 500 characters}``."""
    text = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
    return {"error": " ".join(str(text).split())[:500]}
