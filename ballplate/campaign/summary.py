"""What a campaign says about its finished trials: campaign.json (success rate with its Wilson interval, error
percentiles, failures by cause), campaign.csv, and the lines the CLI prints."""
from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .config import CampaignConfig

CAMPAIGN_VERSION = 1

def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy's); (0, 1) when nothing was observed."""
    if n <= 0:
        return (0.0, 1.0)
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def error_stats(values: list[float]) -> dict[str, float | None]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if not len(v):
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(len(v)), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(np.max(v))}


def failure_cause(result: dict[str, Any]) -> str | None:
    """A failed trial's cause in a few words (None for a success), from its status and the run's end reason."""
    if result.get("success"):
        return None
    status, reason = result.get("status"), str(result.get("reason") or "")
    if status in ("timeout", "crashed", "refused", "interrupted"):
        return {"timeout": "trial timeout", "crashed": "crashed", "refused": "refused by run",
                "interrupted": "interrupted"}[status]
    if reason.startswith("out of tolerance"):
        pos, rot = "final position error" in reason, "final orientation error" in reason
        return "position and orientation out of tolerance" if pos and rot else (
            "position out of tolerance" if pos else "orientation out of tolerance")
    if "not up on the bus after" in reason:
        return "stack not up in time"
    for prefix, cause in (("the ball left the plate", "ball left the plate"),
                          ("never acquired", "never acquired the ball"),
                          ("duration cap", "duration cap before done"), ("no ground truth", "no ground truth"),
                          ("high level stopped", "high level stopped"),
                          ("calibration failed", "calibration failed")):
        if reason.startswith(prefix):
            return cause
    if "plan refused" in reason:
        return "plan refused"
    return "other: " + reason.split(" (")[0][:60]


def summarize(cfg: CampaignConfig, results: dict[int, dict[str, Any]], wall_s: float,
              interrupted: bool = False) -> dict[str, Any]:
    """campaign.json: the issue's fields, over the finished trials."""
    rows = [results[i] for i in sorted(results)]
    n, k = len(rows), sum(1 for r in rows if r.get("success"))
    causes: dict[str, int] = {}
    for r in rows:
        c = failure_cause(r)
        if c is not None:
            causes[c] = causes.get(c, 0) + 1
    lo, hi = wilson_interval(k, n)
    return {
        "version": CAMPAIGN_VERSION,
        "trials": cfg.trials, "finished": n, "successes": k,
        "success_rate": (k / n) if n else None, "success_rate_ci95": [lo, hi],
        "final_position_error": error_stats([r.get("final_position_error") for r in rows]),
        "final_orientation_error": error_stats([r.get("final_orientation_error") for r in rows]),
        "failures_by_cause": dict(sorted(causes.items(), key=lambda kv: -kv[1])),
        "wall_s": wall_s, "complete": n >= cfg.trials and not interrupted, "interrupted": interrupted,
        "config": cfg.as_dict(),
        "results": rows,
    }


CSV_COLUMNS = ("trial", "seed", "status", "success", "start_x", "start_y", "goal_x", "goal_y",
               "final_position_error_m", "final_orientation_error_rad", "sim_s", "wall_s", "cause", "reason",
               "run_dir")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_outputs(out: Path, summary: dict[str, Any]) -> None:
    """campaign.json and campaign.csv, each replaced atomically (a reader never sees half a file)."""
    _atomic_write(out / "campaign.json", json.dumps(summary, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_COLUMNS)
    for r in summary["results"]:
        w.writerow([r["trial"], r["seed"], r["status"], int(bool(r["success"])), *r["start"], *r["goal"],
                    r.get("final_position_error"), r.get("final_orientation_error"), r.get("sim_s"),
                    r.get("wall_s"), failure_cause(r) or "", r.get("reason") or "", r.get("run_dir")])
    _atomic_write(out / "campaign.csv", buf.getvalue())


def summary_lines(s: dict[str, Any], out: str | Path) -> list[str]:
    cfg = s["config"]
    rate, (lo, hi) = s["success_rate"], s["success_rate_ci95"]
    pos, rot = s["final_position_error"], s["final_orientation_error"]

    def mm(v: float | None) -> str:
        return "n/a" if v is None else f"{1e3 * v:.2f} mm"

    def rad(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f} rad"

    lines = [f"campaign ({cfg['realism']}, {cfg['planner']} planner, {cfg['controller']}, {cfg['driver']}, "
             f"{cfg['ball']} ball, seed {cfg['seed']}): {s['successes']}/{s['finished']} succeeded"
             + (f" = {100 * rate:.1f} % (Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %)" if rate is not None else "")
             + (f"; {s['trials'] - s['finished']} not run" if s["finished"] < s["trials"] else ""),
             f"  final position error  median {mm(pos['median'])}, p95 {mm(pos['p95'])}, max {mm(pos['max'])}",
             f"  final d_r             median {rad(rot['median'])}, p95 {rad(rot['p95'])}, max {rad(rot['max'])}"]
    for cause, n in s["failures_by_cause"].items():
        lines.append(f"  failed: {n} x {cause}")
    lines.append(f"  wall {_dur(s['wall_s'])}; {out}/campaign.json, campaign.csv, campaign.png")
    return lines


def _dur(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"
