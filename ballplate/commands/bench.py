"""``ballplate bench [--quick] [--json] [--out FILE] [--runs DIR] [--only FIGURES] [--realtime-priority N]
[--cpus LIST]``: speed figures of this machine.

Measures Zenoh round trips, the renderer, the vision, a high-level frame, the planner, the servo's timer against a
bare reference loop and the capture-to-servo latency (a realtime run of the full stack), the lockstep real-time
factor with each process's CPU per simulated second, and realtime Test 1 under two CPU hogs (see
``ballplate.lab.bench``). A full run takes up to 6.5 minutes, ``--quick`` up to 80 s; ``--only`` runs the chosen
figures. Figures are facts of this machine under its current load (reported as load averages), never pass/fail.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("bench", help="measure latencies, timer jitter and throughput on this machine",
                       description="Measure this machine's figures (Zenoh round trips, render, vision, planner, "
                                   "servo timer vs a reference loop, capture-to-servo latency, lockstep "
                                   "real-time factor) and print them.")
    p.add_argument("--quick", action="store_true", help="fewer samples and shorter stack runs (under 1 minute)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    p.add_argument("--out", metavar="FILE", help="also write the JSON object to FILE")
    p.add_argument("--runs", metavar="DIR", help="keep the stack runs' directories in DIR (default: removed)")
    p.add_argument("--only", metavar="FIGURES",
                   help="comma-separated figures to measure (default: all but campaign_trials_per_hour, which "
                        "takes many minutes): " + ",".join(_figures()))
    p.add_argument("--realtime-priority", metavar="N", type=int, default=0,
                   help="realtime runs: the servo and the robot loop under SCHED_FIFO priority N, the high level's "
                        "frame loop at N-10 (at least 1) (1-99; needs root or CAP_SYS_NICE, else they log it and "
                        "run normally); default 0: off")
    p.add_argument("--cpus", metavar="LIST",
                   help="realtime runs: pin the servo, the robot and the high level to these CPUs (e.g. 1 or 0,1)")
    p.set_defaults(func=run)


def _check_out(out: str) -> Path:
    from ballplate.cli import UserError

    path = Path(out)
    if path.is_dir():
        raise UserError(f"--out {out} is a directory, not a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"--out {out}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise UserError(f"--out {out} is not writable")
    return path


def _check_runs(runs: str) -> Path:
    from ballplate.cli import UserError

    path = Path(runs)
    if path.exists() and not path.is_dir():
        raise UserError(f"--runs {runs} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()):
        raise UserError(f"--runs {runs} is not empty")
    return path


def _figures() -> tuple[str, ...]:
    from ballplate.lab.bench import FIGURES, OPTIONAL_FIGURES

    return (*FIGURES, *OPTIONAL_FIGURES)


def realtime_overrides(priority: int, cpus: str | None = None) -> dict | None:
    """Per-process config for realtime priorities (``--realtime-priority``) and CPU affinity (``--cpus``):
    the robot and the servo at ``priority``, the high level (their consumer) 10 below, the launcher's router
    at ``priority``; None when neither is asked for."""
    from ballplate.cli import UserError

    if not 0 <= priority <= 99:
        raise UserError(f"--realtime-priority {priority}: must be 0 (off) to 99")
    extra: dict = {}
    if priority:
        extra["realtime_priority"] = priority
    if cpus is not None:
        try:
            extra["cpu_affinity"] = sorted({int(c) for c in cpus.split(",") if c.strip()})
        except ValueError:
            raise UserError(f"--cpus {cpus}: not a comma-separated list of CPU numbers") from None
        if not extra["cpu_affinity"] or min(extra["cpu_affinity"]) < 0:
            raise UserError(f"--cpus {cpus}: not a comma-separated list of CPU numbers")
    if not extra:
        return None
    out = {"servo": dict(extra), "robot": dict(extra), "high-level": dict(extra)}
    if priority:   # the high level consumes what the robot and the servo produce: below them
        out["high-level"]["realtime_priority"] = max(1, priority - 10)
        out["launcher"] = {"bus_priority": priority}   # its in-process router carries every message
    return out


def run(args) -> int:
    from ballplate.lab import bench
    from ballplate.cli import UserError

    out = _check_out(args.out) if args.out else None
    runs = _check_runs(args.runs) if args.runs else None
    try:
        only = bench.parse_only(args.only) if args.only is not None else None
    except ValueError as exc:
        raise UserError(f"--only: {exc}") from None
    overrides = realtime_overrides(args.realtime_priority, args.cpus)
    result = bench.run_bench(quick=args.quick, runs_dir=runs, progress=sys.stderr, only=only,
                             realtime_overrides=overrides)
    text = json.dumps(result, indent=None if args.json else 2)
    if out is not None:
        out.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print(text)
    else:
        for line in bench.summary_lines(result):
            print(line)
    return 0
