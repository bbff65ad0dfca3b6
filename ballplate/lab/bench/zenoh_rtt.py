"""Zenoh round trips through a router and an echo process, each in its own process."""
from __future__ import annotations

import threading
import time

from .processes import free_endpoint, spawn_helper, stop_processes
from .samples import stats


def zenoh_rtt_us(n_small: int, n_image: int) -> dict:
    """Round trip bench -> router -> echo process -> router -> bench, 64 B and one 640x480 stereo pair."""
    import zenoh

    from ballplate_runtime.bus import BusConfig
    from ballplate_common import messages as m

    endpoint = free_endpoint()
    router = spawn_helper("router_process", endpoint)
    echo = None
    session = None
    try:
        echo = spawn_helper("echo_process", endpoint)
        session = zenoh.open(BusConfig(connect=[endpoint]).zenoh_config())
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
        return {"small_64B": stats(small), f"stereo_pair_{len(pair) // 1000}kB": stats(image)}
    finally:
        if session is not None:
            session.close()
        stop_processes(*[p for p in (echo, router) if p is not None])
