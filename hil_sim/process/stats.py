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

    @property
    def realtime_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf
