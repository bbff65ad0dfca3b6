"""The one log format of every process of the stack (services, router, launcher, lab tools) and its level.
No Zenoh here: the CLI and tools that never open a session import it for free.
"""
from __future__ import annotations

import logging
import os

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
LOG_DATEFMT = "%Y-%m-%d %H:%M:%S"


def log_format(process: str) -> str:
    """The one log line format of every process of the stack (services, router, launcher): local date and
    time to the millisecond, the process (stack name and pid), level, logger, message. E.g.
    ``2026-12-17 17:50:01.123 servo[4242] WARNING ballplate.servo: watchdog tripped``."""
    return f"%(asctime)s.%(msecs)03d {process.replace('%', '%%')}[%(process)d] %(levelname)s %(name)s: %(message)s"


def log_formatter(process: str) -> logging.Formatter:
    return logging.Formatter(log_format(process), datefmt=LOG_DATEFMT)


def log_level(level: str | None = None) -> str:
    """``level``, else $BALLPLATE_LOG (what ``ballplate --log-level`` sets for itself and its children),
    else INFO; a ValueError names a level that is none of :data:`LOG_LEVELS`."""
    value = (level or os.environ.get("BALLPLATE_LOG") or "INFO").strip().upper()
    if value not in LOG_LEVELS:
        raise ValueError(f"log level {value!r} is not one of {', '.join(LOG_LEVELS)}")
    return value


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    """The root logger in the one format at ``level`` (:func:`log_level`); the process's logger. A bus
    process calls :func:`ballplate_runtime.bus.setup_logging`, which also sets Zenoh's own level."""
    logging.basicConfig(level=log_level(level), format=log_format(name), datefmt=LOG_DATEFMT)
    return logging.getLogger(f"ballplate.{name}")
