"""The bench's result as summary lines (``ballplate bench`` without ``--json``)."""
from __future__ import annotations

from typing import Any, Callable


def _fmt_stats(d: Any) -> str:
    if not isinstance(d, dict):
        return str(d)
    if "error" in d:
        return f"ERROR: {d['error']}"
    if "median" not in d:
        return "n/a"
    return (f"min {d['min']:.3g}  median {d['median']:.3g}  p99 {d['p99']:.3g}  max {d['max']:.3g}  "
            f"(n={d['n']})")


def _figure(r: dict, key: str, label: str, parts: Callable[[Any], list[tuple[str, Any]]]) -> list[str]:
    """One figure's summary lines: none if it was not measured, one ``label: ERROR: ...`` line if it failed,
    else one line per ``(label, stats)`` of ``parts(figure)`` (stats: a stats dict, or text printed as it is)."""
    if key not in r:
        return []
    fig = r[key]
    if isinstance(fig, dict) and "error" in fig:
        return [f"{label}: {_fmt_stats(fig)}"]
    return [f"{name}: {_fmt_stats(v)}" for name, v in parts(fig)]


def _marked_wall(fig: Any) -> Any:
    """The marked-ball frame's wall stats, or its error (a dict with ``error``), or "not measured"."""
    if isinstance(fig, dict):
        return fig if "error" in fig else fig.get("wall")
    return "not measured"


def summary_lines(r: dict) -> list[str]:
    m = r.get("machine", {})
    la = r.get("load_average", {})
    lines = [f"machine: {m.get('cpu_model')}, {m.get('cores')} cores, python {m.get('python')}, "
             + ", ".join(f"{k} {v}" for k, v in (m.get("packages") or {}).items()),
             "load average: start " + " ".join(f"{la.get('start', {}).get(k, float('nan')):.2f}"
                                               for k in ("1min", "5min", "15min"))
             + "  end " + " ".join(f"{la.get('end', {}).get(k, float('nan')):.2f}"
                                   for k in ("1min", "5min", "15min"))]
    lines += _figure(r, "zenoh_rtt_us", "zenoh rtt [us]", lambda z: [(f"zenoh rtt {k} [us]", v) for k, v in z.items()])
    for key, label in (("servo_period_error_us", "servo period error [us]"),
                       ("reference_period_error_us", "reference period error [us]")):
        lines += _figure(r, key, label, lambda v, label=label: [(label, v)])
    lines += _figure(r, "servo_vs_reference_p99_ratio", "servo/reference p99", lambda v: [
        ("servo/reference p99", f"{v:.2f}" if isinstance(v, (int, float)) else v)])
    lines += _figure(r, "render_ms_per_stereo_pair", "render [ms/pair]", lambda v: [("render [ms/pair]", v)])
    lines += _figure(r, "kinematic_step_ms", "driver step [ms/5 ms period]", lambda ks: [
        ("kinematic driver step [ms/5 ms period]", ks.get("kinematic_step_ms")),
        ("pybullet driver step [ms/5 ms period]", ks.get("pybullet_step_ms")),
        ("kinematic/pybullet step median", f"{ks.get('kinematic_vs_pybullet_median_ratio'):.2f}")])
    lines += _figure(r, "servo_ik_us", "servo IK [us/solve]", lambda ik: [
        (f"servo IK {arm} {engine} [us/solve]", ik[arm][engine]) for arm in ("iiwa", "fr3") for engine in
        ("numpy", "pinocchio")] + [(f"servo IK {arm} numpy/pinocchio median",
                                    f"{ik[arm]['numpy_vs_pinocchio_median_ratio']:.2f}") for arm in ("iiwa", "fr3")])
    lines += _figure(r, "vision_ms_per_stereo_pair", "vision [ms/pair]", lambda v: [
        ("vision tracking [ms/pair]", v.get("tracking")), ("vision detection [ms/pair]", v.get("detection"))])
    lines += _figure(r, "highlevel_frame_ms", "high-level frame [ms]", lambda h: [
        ("high-level frame wall [ms]", h.get("wall")), ("high-level frame cpu [ms]", h.get("cpu")),
        ("high-level frame wall, marked ball [ms]", _marked_wall(h.get("marked")))])
    lines += _figure(r, "e2e_latency_ms", "e2e capture -> servo [ms]", lambda v: [("e2e capture -> servo [ms]", v)])
    for drv, d in (r.get("lockstep_rtf") or {}).items():
        if isinstance(d, dict):
            lines.append(f"lockstep rtf {drv}: " + (f"ERROR: {d['error']}" if "error" in d else
                                                    f"{d['rtf']:.2f} ({d['sim_s']:.1f} sim s in {d['wall_s']:.1f} s)"))
    for drv, d in (r.get("cpu_ms_per_sim_s") or {}).items():
        if isinstance(d, dict):
            procs = {k: v for k, v in d.items() if k in ("robot", "servo", "high-level", "launcher", "total")}
            lines.append(f"cpu ms per sim s {drv}: " + (f"ERROR: {d['error']}" if "error" in d else
                         "  ".join(f"{k} {v:.0f}" if isinstance(v, (int, float)) else f"{k} n/a"
                                   for k, v in procs.items())))
    u = r.get("realtime_under_load")
    if isinstance(u, dict):
        if "error" in u:
            lines.append(f"realtime under load: ERROR: {u['error']}")
        else:
            pos, rot = u.get("final_position_error_m"), u.get("final_orientation_error_rad")
            lines.append(f"realtime under load ({u.get('hogs')} hogs): {u.get('status')} ({u.get('end_reason')}), "
                         f"final error {pos * 1e3 if pos is not None else float('nan'):.1f} mm, "
                         f"d_r {rot if rot is not None else float('nan'):.3f} rad")
    lines += _figure(r, "plan_ms", "plan [ms]", lambda p: [(f"plan {mode} [ms]", p.get(mode))
                                                         for mode in ("paper", "shortest")])
    c = r.get("campaign_trials_per_hour")
    if isinstance(c, dict):
        for k, v in (c.get("by_workers") or {}).items():
            lines.append(f"campaign trials per hour, {k} worker(s): " + (
                f"ERROR: {v['error']}" if "error" in v else
                f"{v['trials_per_hour']:.1f} ({v['finished']} trials in {v['campaign_wall_s']:.0f} s; "
                f"{v['trials_per_hour_including_startup']:.1f} with Ray's start-up)"))
        if "error" in c:
            lines.append(f"campaign trials per hour: ERROR: {c['error']}")
    lines.append(f"bench wall time: {r.get('bench', {}).get('wall_s')} s")
    return lines
