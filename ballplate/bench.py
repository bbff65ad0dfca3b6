"""``ballplate bench``: speed measured on the machine it runs on, as figures (never asserted in tests).

Every measurement returns a dict of statistics (min / median / p99 / max, plus n and units in the key
name). The machine stalls for 10-100 ms several times every ten seconds, so maxima contain stalls; the
servo's period error is reported beside a bare absolute-deadline reference loop measured at the same
time, and their p99 ratio is the figure that means something.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np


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


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


_ROUTER = textwrap.dedent("""
    import signal, sys, threading
    from ballplate.bus import open_router
    r = open_router([sys.argv[1]])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print("ready", flush=True)
    stop.wait()
    r.close()
""")

_ECHO = textwrap.dedent("""
    import signal, sys, threading, zenoh
    from ballplate.bus import BusConfig
    s = zenoh.open(BusConfig(connect=[sys.argv[1]]).zenoh_config())
    pub = s.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)
    sub = s.declare_subscriber("bench/ping", lambda sample: pub.put(sample.payload))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print("ready", flush=True)
    stop.wait()
    sub.undeclare(); pub.undeclare(); s.close()
""")


def _spawn(code: str, *args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline() if p.stdout else ""
    if line.strip() != "ready":
        p.kill()
        raise RuntimeError(f"bench helper process failed to start ({line!r})")
    return p


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def zenoh_rtt_us(n_small: int, n_image: int) -> dict:
    """Round trip bench -> router -> echo process -> router -> bench, 64 B and one 640x480 stereo pair."""
    import zenoh

    from ballplate.bus import BusConfig
    from ballplate_common import messages as m

    endpoint = _free_endpoint()
    router = _spawn(_ROUTER, endpoint)
    echo = _spawn(_ECHO, endpoint)
    session = zenoh.open(BusConfig(connect=[endpoint]).zenoh_config())
    try:
        got = threading.Event()
        sub = session.declare_subscriber("bench/pong", lambda _s: got.set())
        pub = session.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)  # routes established

        def measure(payload: bytes, n: int) -> list[float]:
            out = []
            for i in range(n + 10):
                got.clear()
                t0 = time.perf_counter()
                pub.put(payload)
                if not got.wait(5.0):
                    raise RuntimeError("zenoh round trip timed out")
                if i >= 10:  # warm-up
                    out.append((time.perf_counter() - t0) * 1e6)
            return out

        small = measure(bytes(64), n_small)
        pair = m.encode(m.StereoImagePair(stamp=0.0, width=640, height=480,
                                          left=bytes(640 * 480), right=bytes(640 * 480)))
        image = measure(pair, n_image)
        sub.undeclare()
        pub.undeclare()
        return {"small_64B": stats(small), "stereo_pair_614kB": stats(image)}
    finally:
        session.close()
        _stop(echo, router)


def reference_loop(period: float, duration: float) -> list[float]:
    """A bare absolute-deadline loop: |actual period - nominal| in us. The machine's own jitter floor."""
    errors = []
    t_next = time.perf_counter() + period
    last = time.perf_counter()
    end = last + duration
    while True:
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        now = time.perf_counter()
        errors.append(abs((now - last) - period) * 1e6)
        last = now
        if now >= end:
            return errors
        t_next += period
        if t_next < now - period:  # after a stall: re-anchor, do not burst (as the servo does)
            t_next = now + period


def timed(fn: Callable[[], object], n: int, warmup: int = 5) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out
