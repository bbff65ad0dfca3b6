"""What each fault did, measured from the run's records (ground_truth.csv, estimates.csv, the processes' stats and
logs) into ``report.json["faults"][i]["outcome"]``; ``ok`` False turns a ``safe-stop`` into ``failed``."""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from ballplate_runtime.stats import read_stats

from ...scenarios import FaultSpec
from .spec import PROCESS_KINDS, ROUTER

LEVEL_TOL = 0.002               # rad: "level"
LEVEL_WITHIN = 0.5              # s after a high-level kill by which the plate must be level and still
STILL_RATE = 0.01               # rad/s: "still"


class Records:
    """The run's records, read once, cut at the end time."""

    def __init__(self, run_dir: Path, end_time: float | None):
        from ... import report

        self.dir = run_dir
        try:
            self.gt = report.truncate(report.read_csv(run_dir / "ground_truth.csv", report.GROUND_TRUTH_COLUMNS),
                                      end_time)
        except (FileNotFoundError, ValueError):
            self.gt = None
        try:
            self.est = report.truncate(report.read_csv(run_dir / "estimates.csv", ("t",)), end_time)
        except (FileNotFoundError, ValueError):
            self.est = None
        self.stats = read_stats(run_dir)

    def log(self, name: str) -> str:
        try:
            return (self.dir / "logs" / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""


def _first(t: np.ndarray, mask: np.ndarray) -> float | None:
    idx = np.flatnonzero(mask)
    return float(t[idx[0]]) if idx.size else None


def plate_settling(t: np.ndarray, roll: np.ndarray, pitch: np.ndarray, t0: float,
                   tol: float = LEVEL_TOL, still: float = STILL_RATE) -> dict[str, Any]:
    """From ``t0`` on: when the plate became level (max(|roll|, |pitch|) <= tol) and still (angular rate <=
    ``still``) for good, i.e. until the end of the records."""
    keep = t >= t0 - 1e-9
    t, roll, pitch = t[keep], roll[keep], pitch[keep]
    if len(t) < 3:
        return {"samples_after": int(len(t))}
    tilt = np.maximum(np.abs(roll), np.abs(pitch))
    rate = np.zeros_like(t)
    dt = np.diff(t)
    dt[dt <= 0] = np.nan
    r = np.maximum(np.abs(np.diff(roll)), np.abs(np.diff(pitch))) / dt
    rate[1:] = np.nan_to_num(r, nan=0.0)
    good = (tilt <= tol) & (rate <= still)
    bad_idx = np.flatnonzero(~good)
    if bad_idx.size == 0:
        settled = float(t[0])
    elif bad_idx[-1] == len(t) - 1:
        settled = None
    else:
        settled = float(t[bad_idx[-1] + 1])
    out = {"tilt_at_fault": float(tilt[0]), "max_tilt_after": float(tilt.max()),
           "level_and_still_at": settled, "records_until": float(t[-1])}
    if settled is not None:
        after = t >= settled
        out.update({"level_and_still_after": settled - t0, "max_tilt_when_settled": float(tilt[after].max()),
                    "max_rate_when_settled": float(rate[after][1:].max()) if after.sum() > 1 else 0.0})
    return out


def _ball_on_plate(gt: dict[str, np.ndarray], t0: float) -> dict[str, Any]:
    from ... import report

    keep = gt["t"] >= t0 - 1e-9
    if not keep.any():
        return {}
    op = report.on_plate(gt["x"][keep], gt["y"][keep], gt["z"][keep])
    out = {"ball_on_plate_after": op["ball_on_plate"], "max_abs_xy_after": op["max_abs_xy"]}
    if op["first_off_index"] is not None:
        out["ball_left_plate_at"] = float(gt["t"][keep][op["first_off_index"]])
    t, x, y = gt["t"][keep], gt["x"][keep], gt["y"][keep]
    last = t >= t[-1] - 0.25
    if last.sum() > 1:
        tt = t[last]
        out["ball_speed_at_end"] = float(math.hypot(x[last][-1] - x[last][0], y[last][-1] - y[last][0])
                                         / max(tt[-1] - tt[0], 1e-9))
    return out


def _phase_times(est: dict[str, np.ndarray] | None, t0: float) -> dict[str, Any]:
    """First estimates.csv row at or after t0 in each phase of interest."""
    if est is None or "phase" not in est or not len(est["t"]):
        return {}
    t, ph = est["t"], est["phase"].astype(str)
    after = t >= t0 - 1e-9
    out: dict[str, Any] = {}
    for p in ("coasting", "stopped", "tracking", "settling", "done", "acquiring"):
        v = _first(t, after & (ph == p))
        if v is not None:
            out[f"first_{p}_after"] = v
    return out


def outcome(f: FaultSpec, rec: dict[str, Any], r: Records, mon: Any, config: dict[str, Any],
            period: float = 0.005) -> dict[str, Any]:
    """What fault ``f`` did, measured from the records (simulated times)."""
    T = rec["t_injected"] if rec["t_injected"] is not None else f.at
    out: dict[str, Any] = {}
    gt = r.gt
    if f.kind in PROCESS_KINDS and not rec["injected"]:
        return out
    if gt is not None and len(gt["t"]):
        out.update(_ball_on_plate(gt, T))
    events = [e for e in mon.events if e.get("t") is not None and e["t"] >= T - 1e-9]
    trips = [e["t"] for e in events if e["kind"] == "watchdog"]
    if trips:
        out["servo_watchdog_tripped_at"] = trips[0]
    if rec["target"] == ROUTER:
        out.update(_router_outcome(f, rec, r))
    elif f.kind == "kill" and rec["target"] == "high-level":
        if gt is not None:
            s = plate_settling(gt["t"], gt["plate_roll"], gt["plate_pitch"], T)
            out.update(s)
            after = s.get("level_and_still_after")
            observed = s.get("records_until", T) - (s.get("level_and_still_at") or math.inf)
            out["ok"] = bool(after is not None and after <= LEVEL_WITHIN + 1e-9 and observed >= 1.0)
            out["verdict"] = (f"plate level (<= {LEVEL_TOL * 1e3:.0f} mrad) and still {after:.3f} s after the kill"
                              if after is not None else "the plate did not become level and still") + \
                (f", held for {observed:.2f} s" if after is not None else "")
    elif f.kind == "kill" and rec["target"] == "servo":
        out.update(_servo_loss(r, T))
    elif f.kind == "restart":
        out.update(_restart_outcome(rec, r, T))
    elif f.kind == "vision-blackout":
        out.update(_blackout_outcome(f, r, T, out.get("ball_on_plate_after")))
        if out.get("frames_withheld"):
            rec["injected"], rec["t_injected"] = True, out.get("first_withheld")
    elif f.kind == "stall":
        out.update(_stall_outcome(f, rec, r, period))
    return out


def _router_outcome(f: FaultSpec, rec: dict[str, Any], r: Records) -> dict[str, Any]:
    """Router faults: when each process noticed (wall s after the SIGKILL / SIGSTOP, from its stats), the
    robot's safe state (reason, when the plate was level) and the plate's tilt at the end of the records."""
    out: dict[str, Any] = {}
    t0 = next((e["unix_time"] for e in rec["events"] if e["event"] in ("SIGKILL", "SIGSTOP")), None)
    noticed: dict[str, float] = {}
    for name in ("servo", "high-level"):
        lost = [x for x in r.stats.get(name, {}).get("router_lost") or [] if t0 is not None and x >= t0 - 0.01]
        if lost:     # (a loss before the fault: a false one, e.g. a starved process at start-up)
            noticed[name] = round(float(lost[0]) - t0, 3)
    safe = [x for x in r.stats.get("robot", {}).get("safe_states") or [] if t0 is not None and x["wall"] >= t0 - 0.01]
    if safe:
        noticed["robot"] = round(float(safe[0]["wall"]) - t0, 3)
        out["robot_safe_state"] = safe[0]
    out["noticed_after_wall_s"] = noticed
    try:   # the whole record: the robot levels the plate after the launcher's end time (its loss of the router)
        from ... import report

        gt = report.read_csv(r.dir / "ground_truth.csv", report.GROUND_TRUTH_COLUMNS)
        out["plate_tilt_at_end"] = float(max(abs(gt["plate_roll"][-1]), abs(gt["plate_pitch"][-1])))
    except (OSError, ValueError, IndexError):
        pass
    if f.kind == "restart":
        s0 = safe[0] if safe else {}
        out["robot_left_safe_state_at"] = s0.get("left_at")
        if r.gt is not None and s0.get("level_at") is not None and s0.get("left_at") is not None:
            t = r.gt["t"]
            away = (t >= s0["level_at"] - 1e-9) & (t <= s0["left_at"] + 1e-9)
            if away.any():
                out["plate_tilt_while_away"] = float(np.max(np.maximum(np.abs(r.gt["plate_roll"][away]),
                                                                       np.abs(r.gt["plate_pitch"][away]))))
        tilt = out.get("plate_tilt_while_away")
        out["ok"] = bool(tilt is not None and tilt <= LEVEL_TOL and s0.get("left_at") is not None)
        out["verdict"] = (f"plate level (<= {tilt * 1e3:.2f} mrad) while the router was away, clock resumed at "
                          f"t={s0['left_at']:.3f}" if out["ok"] else "the plate was not held level, or the clock did "
                          "not resume after the router came back")
    else:
        level = out.get("plate_tilt_at_end")
        out["ok"] = bool(safe and safe[0].get("level_at") is not None and level is not None and level <= LEVEL_TOL)
        out["verdict"] = (f"robot in its safe state ({safe[0]['reason']}), plate level at t={safe[0]['level_at']}"
                          if out["ok"] else "the robot did not level the plate after losing the router")
    return out


def _servo_loss(r: Records, T: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if r.gt is not None:
        t = r.gt["t"]
        hold_from = T + 0.1          # the driver holds after its command timeout (50 ms)
        keep = t >= hold_from
        if keep.sum() > 1:
            roll, pitch = r.gt["plate_roll"][keep], r.gt["plate_pitch"][keep]
            moved = max(float(np.ptp(roll)), float(np.ptp(pitch)))
            out.update({"plate_motion_while_held": moved, "held_from": hold_from, "held_until": float(t[keep][-1]),
                        "plate_tilt_held": [float(roll[0]), float(pitch[0])]})
    held = "no command for" in r.log("robot") and "holding" in r.log("robot")
    out["robot_log_says_holding"] = held
    ph = _phase_times(r.est, T)
    stop = ph.get("first_stopped_after")
    if stop is not None:
        out["high_level_stopped_at"] = stop
        est = r.est
        after = (est["t"] > stop + 1e-9) & np.isfinite(est["roll"])
        out["setpoints_after_stop"] = int(after.sum())
    moved = out.get("plate_motion_while_held")
    out["ok"] = bool(moved is not None and moved <= 1e-3 and stop is not None and stop - T <= 0.5
                     and out.get("setpoints_after_stop", 1) == 0)
    out["verdict"] = (f"robot held its joints (plate moved {1e3 * moved:.2f} mrad), " if moved is not None else
                      "no ground truth after the kill, ") + \
        (f"high level stopped commanding {stop - T:.3f} s after the kill" if stop is not None
         else "high level never stopped")
    return out


def _restart_outcome(rec: dict[str, Any], r: Records, T: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if rec["target"] == "high-level":
        m = re.findall(r"resumed from checkpoint at t=([0-9.]+) in phase (\w+)", r.log("high-level"))
        if m:
            out["resumed_from_checkpoint_at"], out["resumed_in_phase"] = float(m[-1][0]), m[-1][1]
        else:
            out["resumed_from_checkpoint_at"] = None
        est = r.est
        if est is not None and len(est["t"]):
            t = est["t"]
            new = t > T + 1e-9
            out["first_frame_after_restart"] = _first(t, new)
            if out["first_frame_after_restart"] is not None:
                out["simulated_time_lost"] = out["first_frame_after_restart"] - T
            if "meas_x" in est:
                out["ball_reacquired_at"] = _first(t, new & np.isfinite(est["meas_x"]))
        out["ok"] = out.get("resumed_from_checkpoint_at") is not None and out.get("ball_reacquired_at") is not None
        out["verdict"] = ("resumed from the checkpoint and re-acquired the ball" if out["ok"]
                          else "did not resume or did not re-acquire the ball")
    return out


def _blackout_outcome(f: FaultSpec, r: Records, T: float, on: bool | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    robot = r.stats.get("robot", {})
    wins = [w for w in robot.get("image_blackouts", []) if abs(w.get("from", -1) - T) < 1e-6]
    if wins:
        out.update({"frames_withheld": wins[0].get("withheld"), "first_withheld": wins[0].get("first_withheld"),
                    "last_withheld": wins[0].get("last_withheld")})
    ph = _phase_times(r.est, T)
    out.update(ph)
    stop = ph.get("first_stopped_after")
    if stop is not None:
        out["coasted_for"] = stop - T
    est = r.est
    if est is not None and "meas_x" in est and f.duration is not None:
        t = est["t"]
        out["measurements_during_blackout"] = int(((t >= T) & (t < T + f.duration) & np.isfinite(est["meas_x"])).sum())
        out["first_measurement_after"] = _first(t, (t >= T + f.duration) & np.isfinite(est["meas_x"]))
    out["ok"] = bool(on) if on is not None else None
    out["verdict"] = ("ball stayed on the plate" if on else "the ball left the plate") + \
        (f"; high level stopped the maneuver {stop - T:.3f} s into the blackout" if stop is not None
         else "; the maneuver went on")
    return out


def _stall_outcome(f: FaultSpec, rec: dict[str, Any], r: Records, period: float) -> dict[str, Any]:
    """Logged stalls of the victim and whether the missed time came out in a burst: in the wall second after
    the SIGCONT the launcher should receive about one ground truth per period (the robot may simulate the
    missed time silently, which shows as one large step of simulated time, or pause the world, but it must not
    publish the missed periods back to back)."""
    out: dict[str, Any] = {}
    name = rec["target"]
    text = r.log(name)
    if name == "robot":
        late = [float(x) for x in re.findall(r"started ([0-9.]+) ms late \(stall\)", text)]
    else:
        late = [float(x) for x in re.findall(r"stalled ([0-9.]+) ms", text)]
    out["logged_stalls"] = len(late)
    out["longest_logged_stall_ms"] = max(late) if late else None
    T = rec["t_injected"]
    if r.gt is not None and T is not None:
        t = r.gt["t"][r.gt["t"] >= T - 1e-9]
        if len(t) > 1:
            out["largest_row_gap_after"] = float(np.max(np.diff(t)))
    o = rec["outcome"]
    if "ground_truth_msgs_after_resume" in o:
        nominal = o["after_resume_wall_s"] / period
        o_n = o["ground_truth_msgs_after_resume"]
        out["burst_after_resume"] = bool(o_n > 1.5 * nominal + 10)
        out["ok"] = not out["burst_after_resume"]
        out["verdict"] = (("burst: " if out["burst_after_resume"] else "no burst: ")
                          + f"{o_n} ground-truth messages in the {o['after_resume_wall_s']:.2f} s after the stall "
                          f"(nominal {nominal:.0f})")
    return out
