"""The machine a bench ran on and its load: the context every figure is read in."""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path


def _package_version(*names: str) -> str | None:
    from importlib import metadata

    for n in names:
        try:
            return metadata.version(n)
        except metadata.PackageNotFoundError:
            continue
    return None


def machine_info() -> dict:
    model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = round(int(line.split()[1]) / 1024**2, 1)
    except (OSError, ValueError):
        pass
    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "memory_gib": mem,
        "kernel": platform.release(),
        "python": platform.python_version(),
        "packages": {
            "eclipse-zenoh": _package_version("eclipse-zenoh"),
            "pybullet": _package_version("pybullet"),
            "opencv": _package_version("opencv-python-headless", "opencv-python", "opencv-contrib-python"),
            "numpy": _package_version("numpy"),
        },
    }


def load_average() -> dict:
    one, five, fifteen = os.getloadavg()
    try:
        up = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        up = None
    return {"1min": one, "5min": five, "15min": fifteen, "uptime_s": up,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
