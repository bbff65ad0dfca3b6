"""What the robot loop counts while it runs (periods, frames, commands, stalls, safe states, time spent, peak
joint speeds and efforts): logged at exit and written to the stats file."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class LoopStats:
    periods: int = 0
    frames: int = 0
    safe_states: list = field(default_factory=list)   # {t, reason, wall, level_at, left_at}: see RobotLoop._safe
    commands: int = 0
    refused: int = 0
    stalls: int = 0
    exchanges: int = 0            # lockstep frame exchanges (sense + act) run
    stepped_before_acks: int = 0  # lockstep: act periods stepped on their command's arrival, before the acks
    extrapolated: int = 0         # realtime: periods sampled beyond the newest command (hil_sim.process.command_stream)
    command_ages: list = field(default_factory=list)   # realtime: s from the newest command's stamp to each period
    wall_time: float = 0.0
    sim_time: float = 0.0
    step_time: float = 0.0        # wall s inside driver.step (physics)
    capture_time: float = 0.0     # wall s inside driver.capture (rendering)
    peak_joint_speed: list = field(default_factory=list)    # max |measured velocity| per joint, rad/s
    peak_joint_effort: list = field(default_factory=list)   # max |measured effort| per joint, N m

    def track_joints(self, velocity: Any, effort: Any) -> None:
        v, e = np.abs(np.asarray(velocity, float)), np.abs(np.asarray(effort, float))
        self.peak_joint_speed = np.maximum(self.peak_joint_speed, v).tolist() if self.peak_joint_speed else v.tolist()
        self.peak_joint_effort = np.maximum(self.peak_joint_effort, e).tolist() if self.peak_joint_effort else e.tolist()

    def track_command(self, age: float, extrapolated: bool) -> None:
        self.extrapolated += extrapolated
        if len(self.command_ages) < 200_000:
            self.command_ages.append(age)

    def command_age_summary(self) -> dict[str, float] | None:
        """Realtime: how old the newest command was at each period's instant (ms): median, p99, max."""
        if not self.command_ages:
            return None
        a = np.asarray(self.command_ages) * 1e3
        return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}

    @property
    def realtime_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf
