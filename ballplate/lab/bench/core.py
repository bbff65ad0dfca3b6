"""The figures a bench measures (``--only`` chooses among them) and :func:`run_bench`, which measures them in
order within the plan's wall budget."""
from __future__ import annotations

import math
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, TextIO

import numpy as np

from .bench_plan import FULL, QUICK, BenchPlan
from .campaign_throughput import campaign_trials_per_hour
from .components import driver_step_ms, plan_ms, render_ms, servo_ik_us, vision_ms
from .highlevel_frame import highlevel_frame_ms
from .lockstep import lockstep_rtf
from .machine import load_average, machine_info
from .realtime import realtime_figures, realtime_under_load
from .samples import error_figure
from .zenoh_rtt import zenoh_rtt_us

# what --only selects: a figure's key in the result (the realtime run gives four keys, the lockstep runs two)
REALTIME_KEYS = ("servo_period_error_us", "reference_period_error_us", "servo_vs_reference_p99_ratio",
                 "e2e_latency_ms")
FIGURES = ("render_ms_per_stereo_pair", "vision_ms_per_stereo_pair", "highlevel_frame_ms", "plan_ms",
           "kinematic_step_ms", "servo_ik_us",
           "zenoh_rtt_us", *REALTIME_KEYS, "lockstep_rtf", "cpu_ms_per_sim_s", "realtime_under_load")
OPTIONAL_FIGURES = ("campaign_trials_per_hour",)
"""Figures that take many minutes: measured only when ``--only`` names them, never in the default set."""


def parse_only(text: str) -> set[str]:
    """``--only a,b``: the figure keys selected (ValueError naming an unknown one)."""
    names = {n.strip() for n in text.split(",") if n.strip()}
    unknown = sorted(names - set(FIGURES) - set(OPTIONAL_FIGURES))
    if unknown or not names:
        raise ValueError(f"unknown figure {', '.join(unknown) or '(none given)'}; choose from "
                         f"{','.join((*FIGURES, *OPTIONAL_FIGURES))}")
    return names


def run_bench(quick: bool = False, runs_dir: str | Path | None = None,
              progress: TextIO | None = None, plan: BenchPlan | None = None,
              only: set[str] | None = None, realtime_overrides: dict[str, dict[str, Any]] | None = None) -> dict:
    """Every figure (or those in ``only``: keys of :data:`FIGURES`), as one JSON-serialisable dict.
    ``runs_dir``: keep the stack runs there (default: a temporary directory, removed). ``realtime_overrides``:
    per-process config for the realtime runs (e.g. ``{"servo": {"realtime_priority": 50}}``)."""
    plan = plan or (QUICK if quick else FULL)
    want = set(FIGURES) if only is None else set(only)
    t_start = time.monotonic()
    deadline = t_start + plan.budget_s
    say = (lambda msg: (progress.write(f"bench: {msg}\n"), progress.flush())) if progress else (lambda msg: None)
    result: dict[str, Any] = {
        "bench": {"version": 2, "mode": "quick" if quick else "full", "plan": asdict(plan),
                  "figures": [f for f in (*FIGURES, *OPTIONAL_FIGURES) if f in want]},
        "machine": machine_info(),
        "load_average": {"start": load_average()},
    }
    if realtime_overrides:
        result["bench"]["realtime_overrides"] = realtime_overrides

    def figure(name: str, fn: Callable[[], Any]) -> Any:
        say(f"{name} ...")
        t0 = time.monotonic()
        try:
            value = fn()
        except Exception as exc:   # a figure that fails is reported in its place; the others still run
            value = error_figure(exc)
        say(f"{name} done in {time.monotonic() - t0:.1f} s")
        return value

    if "render_ms_per_stereo_pair" in want:
        result["render_ms_per_stereo_pair"] = figure("render", lambda: render_ms(plan.render))
    if "vision_ms_per_stereo_pair" in want:
        result["vision_ms_per_stereo_pair"] = figure("vision", lambda: vision_ms(plan.vision_tracking,
                                                                                plan.vision_detection))
    if "highlevel_frame_ms" in want:
        result["highlevel_frame_ms"] = figure("high-level frame", lambda: highlevel_frame_ms(plan.highlevel_frames))
        result["highlevel_frame_ms"]["marked"] = figure(   # run's default ball: its dots are read every frame
            "high-level frame (marked ball)", lambda: highlevel_frame_ms(plan.highlevel_frames, ball="marked"))
    if "plan_ms" in want:
        result["plan_ms"] = figure("plan", lambda: plan_ms(plan.plans))
    if "kinematic_step_ms" in want:
        result["kinematic_step_ms"] = figure("driver step (kinematic vs pybullet)",
                                             lambda: driver_step_ms(plan.driver_steps))
    if "servo_ik_us" in want:
        result["servo_ik_us"] = figure("servo IK (numpy vs pinocchio)", lambda: servo_ik_us(plan.ik_solves))
    if "zenoh_rtt_us" in want:
        result["zenoh_rtt_us"] = figure("zenoh rtt", lambda: zenoh_rtt_us(plan.rtt_small, plan.rtt_image))

    want_rt = bool(want & set(REALTIME_KEYS))
    want_ls = bool(want & {"lockstep_rtf", "cpu_ms_per_sim_s"})
    want_load = "realtime_under_load" in want
    tmp = None
    if runs_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="ballplate-bench-")
        base = Path(tmp.name)
    else:
        base = Path(runs_dir)
        base.mkdir(parents=True, exist_ok=True)
    try:
        def remaining(reserve: float) -> float:
            return deadline - time.monotonic() - reserve

        # stage walls: realtime, two lockstep runs, the run under load (each needs ~10 s of start-up and
        # teardown on top); the hogs come last so that they disturb no other figure
        ls_reserve = 2 * plan.lockstep_wall_s + 10 if want_ls else 0.0
        load_reserve = plan.under_load_wall_s + 10 if want_load else 0.0
        if want_rt:
            rt_wall = min(plan.realtime_wall_s, remaining(ls_reserve + load_reserve))
            rt = figure("realtime stack (servo, reference, e2e)",
                        lambda: realtime_figures(plan.realtime_s, base, rt_wall, overrides=realtime_overrides))
            if "error" in rt:
                rt = {k: rt for k in REALTIME_KEYS}
            result.update({k: v for k, v in rt.items() if k in want or k not in REALTIME_KEYS})
        if want_ls:
            rtf: dict[str, Any] = {"scenario": "paper-test-1", "clock": "lockstep", "recording": True}
            cpu: dict[str, Any] = {"scenario": "paper-test-1", "clock": "lockstep", "recording": True,
                                   "unit": "ms of CPU (user + system) per simulated s, per process"}
            # the plain ball on both drivers, and run's default (the marked ball, its dots read every frame)
            runs = (("pybullet", "pybullet", "plain"), ("kinematic", "kinematic", "plain"),
                    ("pybullet_marked", "pybullet", "marked"))
            for i, (name, driver, ball) in enumerate(runs):
                later = len(runs) - 1 - i
                wall = min(plan.lockstep_wall_s, remaining(later * plan.lockstep_wall_s + 8 + load_reserve))
                if wall < 8:
                    rtf[name] = error_figure(f"skipped: the bench's {plan.budget_s:.0f} s budget is used up")
                else:
                    rtf[name] = figure(f"lockstep rtf and cpu ({driver}, {ball} ball)",
                                       lambda: lockstep_rtf(driver, plan.lockstep_s, base, wall, ball=ball))
                cpu[name] = rtf[name].pop("cpu_ms_per_sim_s", None) or rtf[name]
            result["lockstep_rtf"] = rtf
            result["cpu_ms_per_sim_s"] = cpu
        if want_load:
            wall = min(plan.under_load_wall_s, remaining(0))
            result["realtime_under_load"] = (
                figure("realtime under load (2 CPU hogs)",
                       lambda: realtime_under_load(plan.under_load_s, base, wall, overrides=realtime_overrides))
                if wall >= 8 else error_figure(f"skipped: the bench's {plan.budget_s:.0f} s budget is used up"))
        if "campaign_trials_per_hour" in want:   # its own wall caps, not the budget: it is asked for by name
            result["campaign_trials_per_hour"] = figure("campaign trials per hour (ballplate campaign)",
                                                        lambda: campaign_trials_per_hour(plan, base))
    finally:
        if tmp is not None:
            tmp.cleanup()
    result["load_average"]["end"] = load_average()
    result["bench"]["wall_s"] = round(time.monotonic() - t_start, 1)
    if runs_dir is not None:
        result["bench"]["runs_dir"] = str(Path(runs_dir).resolve())
    return _json_safe(result)


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
