"""SIGINT/SIGTERM -> a stop event, for every process of the stack. No Zenoh here: ``ballplate service`` defers
the signals before it imports anything heavy.

As PID 1 in a container Python ignores a SIGTERM that has no handler: one that comes while a service is still
importing (compose stopping a stack that has only just started) would be lost and the container killed after
its grace period. :func:`defer_signals` installs handlers first thing, which only note the signal; the
service's own :func:`stop_on_signals` then starts out stopped if one came meanwhile.
"""
from __future__ import annotations

import logging
import signal
import threading
from typing import Any

_deferred: list[str] = []   # signals noted by defer_signals' handlers, not yet handed to a stop event


def defer_signals() -> None:
    """Note SIGINT/SIGTERM until :func:`stop_on_signals` takes over (start-up of a service process)."""
    def note(signum: int, _frame: Any) -> None:
        _deferred.append(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, note)
    signal.signal(signal.SIGTERM, note)


def stop_on_signals() -> threading.Event:
    """SIGINT/SIGTERM set the returned event (already set if one came during a deferred start-up)."""
    stop = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        logging.getLogger("ballplate").info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    if _deferred:
        logging.getLogger("ballplate").info("received %s during start-up, stopping", _deferred[0])
        _deferred.clear()
        stop.set()
    return stop
