"""Bench helper process: a Zenoh client connected to ENDPOINT that republishes every ``bench/ping`` payload on
``bench/pong`` until SIGTERM (prints ``ready`` once declared): the far end of the round trips.

``python -m ballplate.lab.bench.echo_process ENDPOINT``"""
from __future__ import annotations

import signal
import sys
import threading


def main(argv: list[str] | None = None) -> None:
    import zenoh

    from ballplate_runtime.bus import BusConfig

    endpoint = (sys.argv[1:] if argv is None else argv)[0]
    s = zenoh.open(BusConfig(connect=[endpoint]).zenoh_config())
    pub = s.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)
    sub = s.declare_subscriber("bench/ping", lambda sample: pub.put(sample.payload))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print("ready", flush=True)
    stop.wait()
    sub.undeclare()
    pub.undeclare()
    s.close()


if __name__ == "__main__":
    main()
