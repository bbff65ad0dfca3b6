"""Figures of realtime stack runs: the servo's timer against the reference loop, the capture-to-servo
latency, and a run under CPU hogs."""
from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from .processes import helper_argv, stop_processes
from .samples import PERIOD, error_figure, period_figure, period_figure_segments, stats
from .stack_runs import StackRun, run_outcome, run_stack


def _window(run: StackRun) -> tuple[float, float] | None:
    """(first, last) period start of a published stereo pair: when the whole stack was running."""
    robot = run.timing("robot")
    if not robot or len(robot.get("frames", [])) < 2:
        return None
    t = [f[1] for f in robot["frames"]]
    return min(t), max(t)


def _clip(ticks: list[float], lo: float, hi: float) -> list[float]:
    return [t for t in ticks if lo <= t <= hi]


def _why(run: StackRun) -> str:
    return run.outcome.get("error") or f"{run.outcome.get('status')}: {run.outcome.get('end_reason')}"


def realtime_figures(duration: float, runs_dir: Path, wall_budget: float, scenario: str = "regulation",
                     max_runs: int = 4, overrides: dict[str, dict[str, Any]] | None = None) -> dict:
    """Servo and reference period errors, their p99 ratio, and the end-to-end latency from realtime runs of
    the full stack (``duration`` s of bus clock in all), with the reference loop running in its own process
    throughout. A run that ends early because the ball left the plate (realtime control under load) is
    followed by another while the wall budget lasts; every figure is taken within each run's own window
    (robot streaming), never across two runs."""
    ref_out = runs_dir / "reference_ticks.json"
    reference = subprocess.Popen([*helper_argv("reference_process"), str(PERIOD), str(ref_out),
                                  str(wall_budget + 120)], stdout=subprocess.PIPE, text=True)
    line = reference.stdout.readline() if reference.stdout else ""
    runs: list[StackRun] = []
    try:
        if line.strip() != "ready":
            raise RuntimeError(f"reference loop process failed to start ({line!r})")
        t_end = time.monotonic() + wall_budget
        sim_total = 0.0
        while len(runs) < max_runs:
            left = t_end - time.monotonic()
            if runs and left < 15.0:
                break
            run = run_stack(f"realtime-{len(runs) + 1}", scenario,
                            {"clock": "realtime", "driver": "pybullet", "duration": max(duration - sim_total, 1.0)},
                            ("robot", "servo", "high-level"), runs_dir, left, extra_overrides=overrides)
            runs.append(run)
            sim_total += float(run.outcome.get("sim_s") or 0.0)
            if run.interrupted or sim_total >= duration - 0.5 or "left the plate" not in str(run.outcome.get("end_reason")):
                break
    finally:
        stop_processes(reference)
    out: dict[str, Any] = {"realtime_runs": {"scenario": scenario, "driver": "pybullet", "clock": "realtime",
                                             "recording": True, "runs": [r.describe() for r in runs]}}
    try:
        ref_ticks = json.loads(ref_out.read_text())["ticks"]
    except (OSError, ValueError, KeyError) as exc:
        ref_ticks = None
        out["reference_period_error_us"] = error_figure(f"no reference ticks ({exc})")

    # ---- servo vs reference, each run's common window
    servo_segs, ref_segs, problems = [], [], []
    for run in runs:
        servo = run.timing("servo")
        if servo is None or len(servo.get("ticks", [])) < 3:
            problems.append(f"{run.name}: the servo wrote no tick log ({_why(run)}; servo log: "
                            f"{run.log_tail('servo')})")
            continue
        lo, hi = servo["ticks"][0], servo["ticks"][-1]
        window = _window(run)
        if window is not None:
            lo, hi = max(lo, window[0]), min(hi, window[1])
        if ref_ticks is not None:
            lo, hi = max(lo, ref_ticks[0]), min(hi, ref_ticks[-1])
            ref_segs.append(_clip(ref_ticks, lo, hi))
        servo_segs.append(_clip(servo["ticks"], lo, hi))
    sf = period_figure_segments(servo_segs)
    if sf["n"] == 0:
        out["servo_period_error_us"] = error_figure("; ".join(problems) or "no servo ticks in any run's window")
    else:
        out["servo_period_error_us"] = {**sf, "window": "robot streaming and reference running", "runs": len(servo_segs)}
    if ref_ticks is not None:
        rf = period_figure_segments(ref_segs) if ref_segs else period_figure(ref_ticks)
        out["reference_period_error_us"] = rf if rf["n"] else error_figure("no reference ticks in the runs' windows")
    so, ro = out["servo_period_error_us"], out["reference_period_error_us"]
    if "p99" in so and "p99" in ro and ro["p99"] > 0:
        out["servo_vs_reference_p99_ratio"] = so["p99"] / ro["p99"]
    else:
        out["servo_vs_reference_p99_ratio"] = error_figure("needs both period figures")

    # ---- end to end
    out["e2e_latency_ms"] = e2e_figure(runs)
    return out


def e2e_samples(run: StackRun) -> dict[str, Any] | str:
    """One run's capture -> servo samples (ms) from the three timing logs, or why there are none.

    Joins: robot (published image stamp, its period's start, after publishing) with the high level (image
    stamp, frame start, after the setpoint's put, setpoint seq) on the image stamp, and that with the servo
    (setpoint seq, arrival at its loop) on the seq. Components: ``render`` (period start -> pair published),
    ``to_hl`` (period start -> high-level frame start: render, transport, waiting behind the previous frame),
    ``in_hl`` (the frame: vision, filter, control, publish), ``to_servo`` (put -> dequeued by the servo),
    ``to_tick`` (period start -> the first servo tick after the arrival, which can use the setpoint)."""
    robot, hl, servo = run.timing("robot"), run.timing("high-level"), run.timing("servo")
    missing = [n for n, d in (("robot", robot), ("high-level", hl), ("servo", servo)) if d is None]
    if missing:
        return f"{run.name}: no timing log from {', '.join(missing)} ({_why(run)})"
    key = lambda s: round(float(s), 6)   # noqa: E731  image stamps (driver clock) as join keys
    captured = {key(f[0]): (f[1], f[2]) for f in robot["frames"]}
    arrivals: dict[int, float] = {}
    for seq, _stamp, t in servo["setpoints"]:
        arrivals.setdefault(int(seq), float(t))
    ticks = np.asarray(servo["ticks"], float)
    out: dict[str, Any] = {k: [] for k in ("e2e", "to_tick", "render", "to_hl", "in_hl", "to_servo")}
    out.update(published=len(captured), from_images=len(hl["frames"]), at_servo=len(arrivals))
    for img_stamp, start_t, done_t, seq, _sp_stamp in hl["frames"]:
        cap = captured.get(key(img_stamp))
        arr = arrivals.get(int(seq))
        if cap is None or arr is None:
            continue
        t_cap, t_pub = cap
        out["e2e"].append((arr - t_cap) * 1e3)
        out["render"].append((t_pub - t_cap) * 1e3)
        out["to_hl"].append((start_t - t_cap) * 1e3)
        out["in_hl"].append((done_t - start_t) * 1e3)
        out["to_servo"].append((arr - done_t) * 1e3)
        i = int(np.searchsorted(ticks, arr, side="right"))
        if i < ticks.size:
            out["to_tick"].append((ticks[i] - t_cap) * 1e3)
    return out


def e2e_figure(runs: list[StackRun]) -> dict:
    """Capture (start of the robot period that rendered and published the pair) -> arrival at the servo's loop
    of the setpoint computed from that pair; pooled over ``runs``."""
    pooled: dict[str, list[float]] = {k: [] for k in ("e2e", "to_tick", "render", "to_hl", "in_hl", "to_servo")}
    published = 0
    why: list[str] = []
    for run in runs:
        s = e2e_samples(run)
        if isinstance(s, str):
            why.append(s)
            continue
        if not s["e2e"]:
            why.append(f"{run.name}: no stereo pair could be followed to a setpoint at the servo ({s['published']} "
                       f"pairs published, {s['from_images']} setpoints from images, {s['at_servo']} at the servo)")
        published += s["published"]
        for k in pooled:
            pooled[k].extend(s[k])
    if not pooled["e2e"]:
        return error_figure("; ".join(why) or "no realtime run")
    out = stats(pooled["e2e"])
    out.update({
        "pairs_published": published,
        "pairs_with_setpoint_at_servo": len(pooled["e2e"]),
        "components_median_ms": {
            "render_and_publish": float(np.median(pooled["render"])),
            "capture_to_high_level": float(np.median(pooled["to_hl"])),
            "high_level_frame": float(np.median(pooled["in_hl"])),
            "high_level_to_servo": float(np.median(pooled["to_servo"])),
        },
        "to_first_servo_tick_ms": stats(pooled["to_tick"]),
    })
    if why:
        out["notes"] = why
    return out


def realtime_under_load(duration: float, runs_dir: Path, wall_budget: float, hogs: int = 2,
                        scenario: str = "paper-test-1", overrides: dict[str, dict[str, Any]] | None = None,
                        name: str = "realtime-under-load") -> dict:
    """A realtime ``scenario`` run (pybullet driver, recording on) with ``hogs`` CPU hogs (Python busy loops at
    nice 0, started before the stack and stopped after it) on the machine: the run's outcome and its true final
    errors from report.json (ground truth), and the servo's period figure in that run. ``overrides``: extra
    per-process config (e.g. real-time scheduling)."""
    hog = helper_argv("hog_process")
    procs = [subprocess.Popen(hog) for _ in range(hogs)]
    try:
        run = run_stack(name, scenario, {"clock": "realtime", "driver": "pybullet", "duration": duration},
                        ("servo",), runs_dir, wall_budget, extra_overrides=overrides)
    finally:
        stop_processes(*procs)
    out: dict[str, Any] = {"scenario": scenario, "hogs": hogs, "hog": f"python {' '.join(hog[1:])} at nice 0",
                           "run": run.describe()}
    if overrides:
        out["overrides"] = overrides
    outcome = run_outcome(run.run_dir)
    if "error" in outcome:
        return {"error": f"{outcome['error']}; {_why(run)}", **out}
    out.update(outcome)
    servo = run.timing("servo")
    out["servo_period_error_us"] = (period_figure(servo["ticks"]) if servo and len(servo.get("ticks", [])) > 2
                                    else error_figure("no servo tick log"))
    return out
