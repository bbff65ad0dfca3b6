"""Bench helper process: the reference loop beside a realtime stack run, in a process of its own.

``python -m ballplate.lab.bench.reference_process PERIOD OUT MAX_S``: prints ``ready``, ticks until SIGTERM (or
MAX_S), then writes the ticks to OUT (whole file, atomically)."""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
from pathlib import Path

from .reference_loop import deadline_ticks


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    period, out, max_s = float(argv[0]), argv[1], float(argv[2])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print("ready", flush=True)
    ticks = deadline_ticks(period, stop.is_set, max_s)
    tmp = out + ".tmp"
    Path(tmp).write_text(json.dumps({"period": period, "ticks": ticks}))
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
