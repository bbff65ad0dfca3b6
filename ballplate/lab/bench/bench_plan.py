"""Sample counts and run lengths of a bench: the full one and ``--quick``."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BenchPlan:
    """Sample counts and run lengths; ``budget_s`` caps the whole bench's wall time."""

    rtt_small: int = 2000
    rtt_image: int = 200
    render: int = 200
    vision_tracking: int = 200
    vision_detection: int = 50
    highlevel_frames: int = 400
    plans: int = 30
    driver_steps: int = 400            # 5 ms periods per driver of kinematic_step_ms (2 s simulated)
    ik_solves: int = 2000              # servo IK solves per engine and arm (servo_ik_us)
    realtime_s: float = 60.0           # simulated (bus-clock) s of the realtime run
    realtime_wall_s: float = 110.0     # its wall cap
    lockstep_s: float = 30.0           # cap of simulated s per lockstep run (ends earlier when done)
    lockstep_wall_s: float = 70.0      # wall cap per lockstep run
    under_load_s: float = 40.0         # cap of simulated s of the realtime run under load (ends when done)
    under_load_wall_s: float = 70.0    # its wall cap
    budget_s: float = 460.0
    # campaign_trials_per_hour (only with --only: minutes of wall): this many `ballplate campaign` trials
    # (--realism paper, shortest, IPBC, pybullet) with each worker count; duration None: whole trials
    campaign_trials: int = 4
    campaign_duration: float | None = None
    campaign_workers: tuple[int, ...] = (1, 2)
    campaign_wall_s: float = 3600.0    # wall cap per campaign


FULL = BenchPlan()
QUICK = BenchPlan(rtt_small=300, rtt_image=30, render=30, vision_tracking=30, vision_detection=8,
                  highlevel_frames=60, plans=5, driver_steps=100, ik_solves=200, realtime_s=6.0, realtime_wall_s=19.0, lockstep_s=2.5,
                  lockstep_wall_s=16.0, under_load_s=5.0, under_load_wall_s=16.0, budget_s=100.0,
                  campaign_trials=2, campaign_duration=2.0, campaign_wall_s=600.0)
