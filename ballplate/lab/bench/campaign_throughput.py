"""``ballplate campaign`` throughput (trials per hour) with each worker count."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from .bench_plan import BenchPlan
from .samples import error_figure, stats


def campaign_trials_per_hour(plan: BenchPlan, runs_dir: Path) -> dict:
    """``ballplate campaign`` throughput: the same ``plan.campaign_trials`` trials (seed 0, ``--realism paper``,
    shortest planner, IPBC, pybullet) with each worker count of ``plan.campaign_workers``, on a local Ray.
    ``trials_per_hour`` over the campaign's own wall time (Ray already started), ``..._including_startup`` over
    the command's; ``scaling``: each worker count's figure over the first's."""
    out: dict[str, Any] = {"trials": plan.campaign_trials, "realism": "paper", "planner": "shortest",
                           "controller": "ipbc", "driver": "pybullet", "duration": plan.campaign_duration,
                           "by_workers": {}}
    for k in plan.campaign_workers:
        d = Path(runs_dir) / f"campaign-w{k}"
        argv = [sys.executable, "-m", "ballplate", "campaign", "--trials", str(plan.campaign_trials), "--workers",
                str(k), "--realism", "paper", "--planner", "shortest", "--controller", "ipbc", "--driver",
                "pybullet", "--out", str(d), "--json"]
        if plan.campaign_duration is not None:
            argv += ["--duration", repr(plan.campaign_duration)]
        t0 = time.monotonic()
        try:
            res = subprocess.run(argv, capture_output=True, text=True, timeout=plan.campaign_wall_s,
                                 stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            out["by_workers"][str(k)] = error_figure(f"not done within {plan.campaign_wall_s:g} s")
            continue
        wall = time.monotonic() - t0
        try:
            c = json.loads(res.stdout)
        except ValueError:
            tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
            out["by_workers"][str(k)] = error_figure(f"campaign exited {res.returncode}: {tail}")
            continue
        walls = [r["wall_s"] for r in c["results"] if r.get("wall_s") is not None]
        out["by_workers"][str(k)] = {
            "finished": c["finished"], "successes": c["successes"], "campaign_wall_s": c["wall_s"],
            "command_wall_s": wall, "trials_per_hour": 3600.0 * c["finished"] / c["wall_s"] if c["wall_s"] else None,
            "trials_per_hour_including_startup": 3600.0 * c["finished"] / wall,
            "trial_wall_s": stats(walls) if walls else None,
            "command": " ".join(["ballplate", *argv[3:-1]]),
        }
    base = out["by_workers"].get(str(plan.campaign_workers[0]), {})
    if base.get("trials_per_hour"):
        out["scaling"] = {k: v["trials_per_hour"] / base["trials_per_hour"] for k, v in out["by_workers"].items()
                          if v.get("trials_per_hour")}
    return out
