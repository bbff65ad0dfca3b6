"""Bench helper process: a Zenoh router on ENDPOINT until SIGTERM (prints ``ready`` once it listens).

``python -m ballplate.lab.bench.router_process ENDPOINT``"""
from __future__ import annotations

import signal
import sys
import threading


def main(argv: list[str] | None = None) -> None:
    from ballplate_runtime.bus import open_router

    endpoint = (sys.argv[1:] if argv is None else argv)[0]
    r = open_router([endpoint])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print("ready", flush=True)
    stop.wait()
    r.close()


if __name__ == "__main__":
    main()
