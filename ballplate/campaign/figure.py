"""campaign.png, drawn from campaign.json's object."""
from __future__ import annotations

from pathlib import Path
from typing import Any


def campaign_figure(summary: dict[str, Any], path: Path) -> Path:
    """Final position error vs final orientation error (ground truth), coloured by success, with the tolerances;
    beside it the success rate with its Wilson 95 % interval."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ballplate.scenarios import DEFAULT_TOLERANCE_MM, DEFAULT_TOLERANCE_RAD

    cfg = summary["config"]
    fig = Figure(figsize=(9.0, 4.2))
    ax, bx = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 1]})
    rows = [r for r in summary["results"] if r.get("final_position_error") is not None
            and r.get("final_orientation_error") is not None]
    for ok, colour, label in ((True, "tab:green", "success"), (False, "tab:red", "failure")):
        pts = [(1e3 * r["final_position_error"], r["final_orientation_error"]) for r in rows
               if bool(r.get("success")) == ok]
        if pts:
            x, y = zip(*pts)
            ax.scatter(x, y, s=18, c=colour, label=f"{label} ({len(pts)})", alpha=0.8)
    ax.axvline(cfg.get("tolerance_mm") or DEFAULT_TOLERANCE_MM, color="gray", linestyle=":", linewidth=1)
    ax.axhline(cfg.get("tolerance_rad") or DEFAULT_TOLERANCE_RAD, color="gray", linestyle=":", linewidth=1)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_xlim(left=0.0)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("final position error, true [mm]")
    ax.set_ylabel("final orientation error d_r, true [rad]")
    no_gt = summary["finished"] - len(rows)
    ax.set_title(f"{summary['finished']} trials ({cfg['realism']}, {cfg['planner']}, {cfg['controller']}, "
                 f"{cfg['driver']}, {cfg['ball']})" + (f"; {no_gt} without errors" if no_gt else ""), fontsize=9)
    if rows:
        ax.legend(fontsize=8)
    rate, (lo, hi) = summary["success_rate"], summary["success_rate_ci95"]
    if rate is not None:
        bx.bar([0], [100 * rate], color="tab:blue", width=0.5)
        bx.errorbar([0], [100 * rate], yerr=[[100 * (rate - lo)], [100 * (hi - rate)]], color="black", capsize=8)
        bx.set_title(f"{100 * rate:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]", fontsize=9)
    bx.set_ylim(0, 100)
    bx.set_xticks([])
    bx.set_ylabel("success rate [%] (Wilson 95 %)")
    fig.tight_layout()
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path
