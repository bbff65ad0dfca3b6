"""From a driver's name in a config (``pybullet``, ``kinematic``, ``franka`` or any ``module:Class``) to the
:class:`~hil_sim.driver.RobotDriver` subclass and an instance of it. Loading is lazy: a name's module (and its
physics engine or hardware library) is imported only when that driver is asked for."""
from __future__ import annotations

import importlib
import inspect

from ballplate_common.config import ConfigError
from ballplate_common.station import StationConfig
from hil_sim.driver import DriverConfig, RobotDriver

DRIVERS: dict[str, str] = {
    "pybullet": "hil_sim.pybullet_robot.driver:PybulletRobotDriver",
    "kinematic": "hil_sim.kinematic_robot.driver:KinematicRobotDriver",
    "franka": "hil_sim.franka_robot.driver:FrankaDriver",   # an FR3 (or franka-sim) over pylibfranka
}
"""Driver names -> ``module:Class``. A hardware driver is named by its own ``module:Class`` in the config."""


def driver_class(name: str) -> type[RobotDriver]:
    target = DRIVERS.get(name, name)
    module, sep, cls_name = target.partition(":")
    if not sep:
        raise ConfigError(f"driver {name!r}: not one of {', '.join(DRIVERS)} nor a 'module:Class' path")
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"driver {name!r}: cannot load {target} ({exc})") from None
    if not (isinstance(cls, type) and issubclass(cls, RobotDriver)):
        raise ConfigError(f"driver {name!r}: {target} is not a RobotDriver")
    return cls


def make_driver(name: str, settings: DriverConfig, station: StationConfig) -> RobotDriver:
    """An instance of driver ``name``: simulated drivers also take the station geometry, hardware does not."""
    cls = driver_class(name)
    if "station" in inspect.signature(cls).parameters:
        return cls(settings, station=station)  # type: ignore[call-arg]
    return cls(settings)  # type: ignore[call-arg]
