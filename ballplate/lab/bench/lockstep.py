"""Figures of lockstep stack runs: the real-time factor and the CPU per simulated second."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .cpu import cpu_figure
from .samples import error_figure
from .stack_runs import run_stack


def lockstep_rtf(driver: str, duration: float, runs_dir: Path, wall_budget: float, ball: str = "plain") -> dict:
    """Simulated s per wall s of the robot loop (first to last stereo pair) in a lockstep paper-test-1 run
    (``ball``: ``plain``, or ``marked``, whose dots the high level reads every frame: ``run``'s default)."""
    run = run_stack(f"lockstep-{driver}-{ball}", "paper-test-1", {"clock": "lockstep", "driver": driver,
                                                                 "duration": duration, "ball": ball},
                    ("robot",), runs_dir, wall_budget, sample_cpu=True)
    robot = run.timing("robot")
    desc = run.describe()
    if not robot or len(robot.get("frames", [])) < 2:
        why = run.outcome.get("error") or f"{run.outcome.get('status')}: {run.outcome.get('end_reason')}"
        return {**error_figure(f"no robot timing log ({why}; robot log: {run.log_tail('robot')})"), "run": desc}
    f = robot["frames"]
    sim = f[-1][0] - f[0][0]
    wall = f[-1][1] - f[0][1]
    out = {"rtf": sim / wall if wall > 0 else None, "sim_s": sim, "wall_s": wall, "stereo_pairs": len(f),
           "ball": ball}
    lw, ls = run.outcome.get("launcher_wall_s"), run.outcome.get("sim_s")
    if lw and ls:
        out["rtf_including_startup_and_teardown"] = ls / lw
    # the same window (robot streaming) in each process's CPU time: shows a saving when wall time is noisy
    fw, fs = np.array([x[1] for x in f]), np.array([x[0] for x in f])
    out["cpu_ms_per_sim_s"] = (cpu_figure(run.cpu, (f[0][1], f[-1][1]), sim, lambda t: float(np.interp(t, fw, fs)))
                               if run.cpu else error_figure("not sampled"))
    out["run"] = desc
    return out
