"""``ballplate service recorder``: bus.mcap as a process of its own, for a stack with no launcher (compose).

Locally the launcher records the bus (:class:`~ballplate.bus_record.BusRecorder`, in its own process); across
containers nothing else watches it, so this service does: it opens a session (node ``recorder``; on a secured
stack the identity ``recorder`` may read every key and write only its own lifecycle), records until
SIGINT/SIGTERM (compose down), finishes the file and writes its counts beside it (``bus_record.json``: what
``deploy/container_run.py report`` puts into report.json as ``bus_recording``).
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ballplate_common.config import ClockKind, ConfigError, config_from_dict
from ballplate_runtime.bus import bus_from_dict, service_node

log = logging.getLogger("ballplate.recorder")

STATS_FILE = "bus_record.json"


@dataclass(frozen=True)
class BusRecordConfig:
    """Where bus.mcap goes and how the bus is reached."""

    run_dir: str                        # bus.mcap and bus_record.json are written here
    name: str = "recorder"              # its node name (and its identity on a secured stack)
    clock: ClockKind = "lockstep"       # how log times are stamped (bus_record: the tick, or monotonic)
    view_every: int = 5                 # every n-th stereo pair also as JPEG channels (Foxglove); 0: none
    bus: dict[str, Any] = field(default_factory=dict)   # BusConfig overrides (endpoints, namespace, ...)

    def __post_init__(self) -> None:
        if not self.run_dir:
            raise ConfigError("run_dir: the directory bus.mcap is written to is required")
        if self.view_every < 0:
            raise ConfigError(f"view_every must be >= 0 (got {self.view_every})")
        bus_from_dict(self.bus)   # the bus section too, now (one line)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "BusRecordConfig":
        return config_from_dict(cls, data)


Config = BusRecordConfig   # the entry shape of every process (ballplate service): Config.from_dict, then run


def run(config: BusRecordConfig) -> int:
    """Record the bus until SIGINT/SIGTERM; the file is finished however the session ends."""
    from ballplate.bus_record import BusRecorder

    out = Path(config.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    with service_node(config.name, bus_from_dict(config.bus), log) as (node, stop):
        rec = BusRecorder(out, namespace=node.ns, clock=config.clock, view_every=config.view_every,
                          background=config.clock == "realtime")
        rec.attach(node)
        log.info("recording the bus (%s/**) to %s", node.ns, rec.path)
        try:
            stop.wait()
        finally:
            rec.close()
            s = rec.stats()
            (out / STATS_FILE).write_text(json.dumps(s, indent=2) + "\n")
            log.info("bus.mcap: %d messages (%d invalid, %d dropped), %.1f s of bus time, %.1f MB",
                     s["messages"], sum(s["invalid"].values()), s["dropped"], s["bus_time"], s["bytes"] / 1e6)
    return 0
