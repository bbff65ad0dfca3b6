"""Where a service's arm comes from: the robot process's description (``arm_source: "robot"``, the default: the
services then drive whatever arm the driver has), or the station config (``"station"``: the iiwa station,
or a description the robot does not serve)."""
from __future__ import annotations

import logging
import threading
import time
from typing import Literal

from ballplate_common import keys
from ballplate_common.arm import ArmSetup
from ballplate_common.config import ConfigError
from ballplate_common.kinematics import Engine, KinematicsError
from ballplate_common.station import StationConfig

ArmSource = Literal["robot", "station"]


class ArmSourceError(RuntimeError):
    """No usable arm: the robot did not describe it in time, or its description is not a usable chain."""


def arm_setup(node, source: ArmSource, station: StationConfig, *, timeout: float, logger: logging.Logger,
              stop: threading.Event | None = None, engine: Engine = "auto") -> ArmSetup:
    """The arm to drive. ``"robot"``: ask the robot process's ``arm_description`` queryable until it answers
    (it serves it once its driver is configured, before the clock starts) or ``timeout`` s pass. ``engine``:
    the kinematics' (:data:`ballplate_common.kinematics.Engine`); the log line says which one computes."""
    if source == "station":
        setup = ArmSetup.from_station(station, engine=engine)
        logger.info("arm from the station config: %s, %d joints; kinematics: %s (%s)", setup.robot, setup.arm.dof,
                    setup.arm.engine, setup.arm.engine_note)
        return setup
    if source != "robot":
        raise ConfigError(f"arm_source must be 'robot' or 'station' (got {source!r})")
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        try:
            msg = node.query(keys.ARM_DESCRIPTION, timeout=max(0.1, min(1.0, left)))
        except Exception as exc:   # the session closing under us (a signal while waiting)
            logger.debug("arm description query failed: %s", exc)
            msg = None
        if msg is not None:
            try:
                setup = ArmSetup.from_description(msg, engine)
            except KinematicsError as exc:
                raise ArmSourceError(f"the robot's arm description is not usable: {exc}") from None
            logger.info("arm from the robot: %s, %d joints, plate on %s, centre %s; kinematics: %s (%s)",
                        setup.robot, setup.arm.dof, setup.arm.ee_link,
                        [round(float(v), 4) for v in setup.plate_center], setup.arm.engine, setup.arm.engine_note)
            return setup
        if stop is not None and stop.is_set():
            raise ArmSourceError("stopped while waiting for the robot's arm description")
        if time.monotonic() >= deadline:
            raise ArmSourceError(f"no arm description from the robot within {timeout:g} s (is the robot process "
                                 f"up, and does its driver describe its arm? arm_source \"station\" takes the "
                                 f"station config instead)")
        (stop.wait if stop is not None else time.sleep)(0.2)
