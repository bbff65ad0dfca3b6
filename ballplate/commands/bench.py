"""``ballplate bench [--quick] [--json] [--out FILE] [--runs DIR]``: speed figures of this machine.

Measures Zenoh round trips, the renderer, the vision, the planner, the servo's timer against a bare reference
loop and the capture-to-servo latency (a realtime run of the full stack), and the lockstep real-time factor
(see ``ballplate.bench``). A full run takes up to 5 minutes, ``--quick`` up to 1 minute. Figures are facts of
this machine under its current load (reported as load averages), never pass/fail.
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


def run(args) -> int:
    from ballplate import bench

    out = _check_out(args.out) if args.out else None
    runs = _check_runs(args.runs) if args.runs else None
    result = bench.run_bench(quick=args.quick, runs_dir=runs, progress=sys.stderr)
    text = json.dumps(result, indent=None if args.json else 2)
    if out is not None:
        out.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print(text)
    else:
        for line in bench.summary_lines(result):
            print(line)
    return 0
