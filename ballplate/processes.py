"""The stack's processes, by name: each is a module with the same entry shape, ``Config`` (its config
dataclass, built by the core's one loader) and ``run(config) -> exit status``. ``ballplate service NAME`` runs
one; the launcher builds each child's typed config with :func:`build_config` before any process starts.

Modules are imported only when asked for (the servo must not pay for the robot's pybullet import).
"""
from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

PROCESS_MODULES: dict[str, str] = {
    "robot": "hil_sim.robot_process",
    "servo": "services.servo.service",
    "high-level": "services.highlevel.service",
    "router": "ballplate.router",
    "recorder": "ballplate.bus_record_service",   # bus.mcap where no launcher records it (compose)
}


def process_module(name: str) -> ModuleType:
    """The module of process ``name`` (KeyError if there is none by that name)."""
    return importlib.import_module(PROCESS_MODULES[name])


def build_config(name: str, data: dict[str, Any]) -> Any:
    """Process ``name``'s typed config from a JSON object (ConfigError naming the field, as the process would
    raise it on start)."""
    return process_module(name).Config.from_dict(data)
