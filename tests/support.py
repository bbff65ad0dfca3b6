"""Helpers the tests share. Console scripts are resolved from the running interpreter's environment (the
``.venv`` that runs pytest), never from PATH: CI runs with a minimal PATH that does not contain ``.venv/bin``."""
from __future__ import annotations

import sys
from pathlib import Path


def console_script(name: str, module: str) -> list[str]:
    """argv prefix that runs the console script ``name`` of this interpreter's environment: the script beside
    ``sys.executable`` when it is there, else ``python -m module`` (same code, same environment)."""
    exe = Path(sys.executable).parent / name
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", module]


def rerun() -> list[str]:
    return console_script("rerun", "rerun")


def ballplate() -> list[str]:
    return console_script("ballplate", "ballplate.cli")


def serve_station_arm(node, robot: str = "test rig") -> None:
    """What a robot process serves before its clock starts: the station's arm description (the servo and the
    high level wait for it; a test that plays the robot serves it too)."""
    from ballplate_common import keys
    from ballplate_common.arm import station_description
    from ballplate_common.station import StationConfig

    description = station_description(StationConfig(), robot)
    node.serve(keys.ARM_DESCRIPTION, lambda: description)
