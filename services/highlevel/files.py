"""The high level's records in the run directory: plan.json, estimates.csv (one whole row per frame) and where
checkpoint.json goes (written by :mod:`.checkpoint`)."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from ballplate_common import messages as msgs
from ballplate_common.rotations import quaternion_wxyz
from ballplate_runtime.diskio import atomic_write_text, write_whole

# orientation_error: what the high level believes d_r to the goal is (its odometry; empty without a goal rotation)
CSV_COLUMNS = ("t", "x", "y", "vx", "vy", "meas_x", "meas_y", "meas_z", "ref_x", "ref_y", "roll", "pitch",
               "orientation_error", "phase",
               # believed orientation, body -> plate (the fused one with a marked ball); 1 where the frame's
               # visual orientation was fused (marked ball), else 0
               "qw", "qx", "qy", "qz", "orientation_seen",
               # capture stamp of the frame's stereo pair (empty without one): the meas_* columns are the ball
               # there, which lags the frame time ``t`` by the image latency
               "image_t")


class RunFiles:
    """<run_dir>/plan.json, estimates.csv and checkpoint.json."""

    def __init__(self, run_dir: str):
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.plan_path = self.dir / "plan.json"
        self.checkpoint_path = self.dir / "checkpoint.json"
        self.csv_path = self.dir / "estimates.csv"
        self._csv_file: Any = None
        self._csv: Any = None

    def open_csv(self, append: bool) -> None:
        """Start estimates.csv afresh, or append to it (a resumed run)."""
        new = not (append and self.csv_path.exists())
        self._csv_file = open(self.csv_path, "w" if new else "a", newline="")
        self._csv = csv.writer(self._csv_file)
        if new:
            self._csv.writerow(CSV_COLUMNS)
            self._csv_file.flush()

    def write_plan(self, record: dict[str, Any]) -> None:
        atomic_write_text(self.plan_path, json.dumps(record, indent=1))

    def row(self, values: list[Any]) -> None:
        """One whole row (a full disk: the file ends at its last whole row, DiskFull is raised)."""
        buf = io.StringIO()
        csv.writer(buf).writerow(values)
        write_whole(self._csv_file, buf.getvalue(), self.csv_path.name)

    def estimates_row(self, stamp: float, pos: np.ndarray, vel: np.ndarray, meas: np.ndarray | None,
                      ref: np.ndarray | None, sp: msgs.PlateSetpoint | None, orientation_error: float | None,
                      phase: str, R: np.ndarray, orientation_seen: bool, image_stamp: float | None) -> None:
        """One frame's row of estimates.csv (CSV_COLUMNS); ``orientation_error`` None: there is no goal rotation."""
        self.row([
            f"{stamp:.6f}", f"{pos[0]:.6f}", f"{pos[1]:.6f}", f"{vel[0]:.6f}", f"{vel[1]:.6f}",
            *([f"{v:.6f}" for v in meas] if meas is not None else ["", "", ""]),
            *([f"{v:.6f}" for v in ref] if ref is not None else ["", ""]),
            *([f"{sp.roll:.6f}", f"{sp.pitch:.6f}"] if sp is not None else ["", ""]),
            f"{orientation_error:.6f}" if orientation_error is not None else "",
            phase,
            *(f"{v:.6f}" for v in quaternion_wxyz(R)), int(orientation_seen),
            "" if image_stamp is None else f"{image_stamp:.6f}"])

    def close(self) -> None:
        if self._csv_file is not None:
            self._csv_file.close()
