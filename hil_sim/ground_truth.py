"""``ground_truth.csv``: the simulated ball's true pose, one row per control period, for records and checks.

Columns (exactly): ``t,x,y,z,qw,qx,qy,qz,plate_roll,plate_pitch``. ``(x, y, z)`` is the ball centre in the
plate frame (origin at the centre of the top surface; ``z ~ rho`` while on the plate); ``q`` the ball
orientation body -> plate, the body frame being the plate frame at t=0 (identity in the first row); plate
roll/pitch per :func:`ballplate_common.plate.roll_pitch` of the plate's world rotation.

Every row is written whole and flushed at once, so the file is complete and parseable whenever the writer
is stopped (SIGINT/SIGTERM end the loop between rows; the worst a SIGKILL leaves is one partial last line,
which :func:`read_ground_truth` drops).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from hil_sim.driver import GroundTruthSample

HEADER = "t,x,y,z,qw,qx,qy,qz,plate_roll,plate_pitch"
COLUMNS = tuple(HEADER.split(","))


class GroundTruthWriter:
    """Appends rows to ``path`` (created with its header), flushing each one."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] | None = open(self.path, "w", buffering=1, newline="")
        self._f.write(HEADER + "\n")
        self._f.flush()
        self.rows = 0

    def write(self, s: GroundTruthSample) -> None:
        assert self._f is not None, "writer closed"
        vals = (s.stamp, *s.position, *s.quaternion, s.plate_roll, s.plate_pitch)
        self._f.write(",".join(_fmt(v) for v in vals) + "\n")   # one write call per row, then flushed
        self._f.flush()
        self.rows += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "GroundTruthWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fmt(v: float) -> str:
    v = float(v)
    return repr(v) if math.isfinite(v) else "nan"


@dataclass(frozen=True)
class GroundTruthTable:
    t: np.ndarray
    position: np.ndarray       # (N, 3) plate frame
    quaternion: np.ndarray     # (N, 4) w, x, y, z
    plate_roll: np.ndarray
    plate_pitch: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def acceleration(self, axis: int, t0: float = 0.0, t1: float = math.inf) -> float:
        """Constant acceleration along plate ``axis`` (0: x, 1: y) by a quadratic fit over [t0, t1]."""
        sel = (self.t >= t0) & (self.t <= t1)
        return float(2.0 * np.polyfit(self.t[sel], self.position[sel, axis], 2)[0])


def read_ground_truth(path: str | Path) -> GroundTruthTable:
    """Parse a ground_truth.csv (checks the header; a partial last line is ignored)."""
    text = Path(path).read_text()
    lines = text.split("\n")
    lines = lines[:-1]          # complete rows end with a newline; what follows the last one is partial or empty
    if not lines or lines[0].strip() != HEADER:
        raise ValueError(f"{path}: not a ground truth file (header {lines[0] if lines else ''!r})")
    rows = []
    for ln in lines[1:]:
        parts = ln.split(",")
        if len(parts) != len(COLUMNS):
            continue
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            continue
    a = np.array(rows, float).reshape(-1, len(COLUMNS))
    return GroundTruthTable(a[:, 0], a[:, 1:4], a[:, 4:8], a[:, 8], a[:, 9])
