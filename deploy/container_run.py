#!/usr/bin/env python3
"""A scenario across containers: the process configs before the run, report.json after it (on the host).

    container_run.py configs RUN_DIR [--scenario paper-test-1] [--driver pybullet] [--controller ipbc]
                                     [--planner paper] [--seed 0] [--duration S] [--ball plain|marked]
    container_run.py report RUN_DIR [--compose-exit N]

``configs`` writes ``RUN_DIR/config/{router,robot,servo,high-level,recorder}.json`` with the paths the containers see
(the run directory is mounted at ``/run-dir``, the router's Zenoh configuration at
``/etc/ballplate/router.json5``) and ``RUN_DIR/run.json`` (the :class:`~ballplate.scenarios.RunConfig`,
as ``ballplate run`` writes it). The configs come from ``RunConfig.process_configs``, as for a local run;
the only additions are the high level's standalone end: with no launcher watching, the high level leaves
when its maneuver is done (exit 0) and exits 1 when it is stopped earlier or reaches the duration cap, so
``compose up --exit-code-from high-level`` carries the verdict.

``report`` reads what the containers wrote into the mounted run directory (``ground_truth.csv``,
``plan.json``, ``estimates.csv``) plus ``logs/exit-codes.txt`` and ``podman-timings.json`` from
``podman-run.sh``, and writes ``report.json`` (``ballplate.report``) and the figures. The metrics are cut at
the high level's "done" (the first ``estimates.csv`` row in phase done), as the launcher cuts them at the
high level's done status. Exit status 0 iff the run completed: the high level exited 0 after done.
``deploy/podman-run.sh`` calls both.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

# The configs of a container run are the installed package's (``ballplate deploy init`` writes the same ones).
from ballplate.deploy import (CONTAINER_ROUTER_CONFIG, CONTAINER_RUN_DIR, PROCESSES,  # noqa: E402,F401
                              container_configs, write_configs)


def done_time(run_dir: Path) -> float | None:
    """Bus time of the high level's first frame in phase done (estimates.csv), or None."""
    from ballplate.report import read_csv

    try:
        est = read_csv(run_dir / "estimates.csv", ("t",))
    except (FileNotFoundError, ValueError):
        return None
    if "phase" not in est:
        return None
    done = [float(t) for t, ph in zip(est["t"], est["phase"]) if str(ph) == "done"]
    return min(done) if done else None


def exit_codes(run_dir: Path) -> dict[str, dict[str, Any]]:
    """logs/exit-codes.txt (``compose ps -a``: service, state, exit code) as {service: {...}}."""
    out: dict[str, dict[str, Any]] = {}
    f = run_dir / "logs" / "exit-codes.txt"
    if f.exists():
        for line in f.read_text().splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[0] in PROCESSES:
                try:
                    out[parts[0]] = {"state": parts[1], "returncode": int(parts[2]),
                                     "log": f"logs/{parts[0]}.log", "config": f"config/{parts[0]}.json"}
                except ValueError:
                    pass
    return out


def make_report(run_dir: str | Path, compose_exit: int | None = None) -> tuple[int, dict[str, Any], list[str]]:
    """report.json for a container run; returns (exit status, report, summary lines)."""
    from ballplate import figures, report
    from ballplate.launcher import RunResult, summary_lines
    from ballplate.scenarios import SCENARIOS

    run_dir = Path(run_dir).resolve()
    cfg = json.loads((run_dir / "run.json").read_text())
    procs = exit_codes(run_dir)
    t_done = done_time(run_dir)
    hl = procs.get("high-level", {}).get("returncode")
    timings_file = run_dir / "podman-timings.json"
    timings = json.loads(timings_file.read_text()) if timings_file.exists() else None
    if t_done is not None and hl == 0 and compose_exit in (None, 0):
        status = "completed"
        first = None
        try:
            first = float(report.read_csv(run_dir / "ground_truth.csv", ("t",))["t"][0])
        except (FileNotFoundError, ValueError, IndexError):
            pass
        reason = f"high level done at t={t_done - (first or 0.0):.2f} s"
    else:
        status = "failed"
        bits = [f"high level exit status {hl}" if hl is not None else "no exit status of the high level"]
        if t_done is None:
            bits.append("never done")
        if compose_exit not in (None, 0):
            bits.append(f"compose exit {compose_exit}")
        others = {n: p["returncode"] for n, p in procs.items() if n != "high-level" and p["returncode"] not in (0,)}
        if others:
            bits.append("non-zero: " + ", ".join(f"{n} {c}" for n, c in others.items()))
        reason = "; ".join(bits)
    # done is what the high level believed: the run succeeded only if the TRUE final errors (ground truth) are
    # within the tolerances, as a launcher run is judged (ballplate.report.judge)
    metrics = report.compute_metrics(run_dir, cfg, t_done)
    if status == "completed":
        status, reason = report.judge(metrics, cfg, "done", reason, acquired=True, hl_phase="done")
    figs: list[Path] = []
    events: list[dict[str, Any]] = []
    try:
        figs = figures.run_figures(run_dir, cfg, end_time=t_done)
    except Exception as exc:   # a convenience: the records and metrics stand without them
        events.append({"t": None, "kind": "figures_failed", "detail": str(exc)})
    sc = SCENARIOS.get(cfg["scenario"])
    rec_file = run_dir / "bus_record.json"     # the recorder service's counts (bus.mcap)
    extra = {"deployment": "containers (deploy/docker-compose.yml)", "container_timings": timings,
             "figures": [f.name for f in figs],
             "bus_recording": json.loads(rec_file.read_text()) if rec_file.exists() else None}
    rep = report.write_report(run_dir, cfg, status=status, end_reason=reason, end_time=t_done, events=events,
                              processes=procs, extra=extra, paper=(sc.paper or None) if sc else None,
                              metrics=metrics)
    code = 0 if status == "completed" else 1
    lines = summary_lines(RunResult(run_dir, code, status, reason, rep, figs))
    return code, rep, lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("configs", help="write RUN_DIR/config/*.json and RUN_DIR/run.json")
    c.add_argument("run_dir")
    c.add_argument("--scenario", default="paper-test-1")
    c.add_argument("--driver", default="pybullet")
    c.add_argument("--controller", default="ipbc")
    c.add_argument("--planner", default=None)
    c.add_argument("--ball", default="plain", help="plain (odometry only) or marked (its orientation is seen)")
    c.add_argument("--clock", default="lockstep")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--secure", action="store_true", help="the router listens on tls/ (mutual TLS) only")
    c.add_argument("--duration", type=float, default=None, help="cap on simulated time, s")
    r = sub.add_parser("report", help="write RUN_DIR/report.json from the containers' records")
    r.add_argument("run_dir")
    r.add_argument("--compose-exit", type=int, default=None, help="compose up's exit status")
    a = p.parse_args(argv)
    if a.cmd == "configs":
        from ballplate.scenarios import RunConfig, ScenarioError

        try:
            cfg = RunConfig.build(a.scenario, controller=a.controller, planner=a.planner, driver=a.driver,
                                  clock=a.clock, seed=a.seed, duration=a.duration, ball=a.ball)
            files = write_configs(a.run_dir, cfg, secure=a.secure)
        except (ScenarioError, ValueError) as exc:
            print(f"container_run.py: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {', '.join(f.name for f in files.values())} in {Path(a.run_dir).resolve() / 'config'}")
        return 0
    code, rep, lines = make_report(a.run_dir, a.compose_exit)
    for line in lines:
        print(line, file=sys.stdout if code == 0 else sys.stderr)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
