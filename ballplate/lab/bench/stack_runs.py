"""One ``ballplate run`` in a child process with the bench's timing logs, and its outcome."""
from __future__ import annotations

import json
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .cpu import CpuSampler
from .processes import helper_argv
from .samples import error_figure


@dataclass
class StackRun:
    name: str
    run_dir: Path
    outcome: dict[str, Any]          # the launcher's (exit_code, status, end_reason, ...) or {"error": ...}
    wall_s: float
    interrupted: bool                # the bench's wall budget ran out: the launcher was sent SIGINT
    cpu: CpuSampler | None = None    # CPU time of the stack's processes (``run_stack(sample_cpu=True)``)

    def timing(self, process: str) -> dict | None:
        p = self.run_dir / "bench" / f"{process}.json"
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return None

    def log_tail(self, process: str, lines: int = 3) -> str:
        try:
            text = (self.run_dir / "logs" / f"{process}.log").read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(text.strip().splitlines()[-lines:])

    def describe(self) -> dict[str, Any]:
        d = {k: v for k, v in self.outcome.items() if v is not None}
        d.update({"bench_wall_s": round(self.wall_s, 2), "stopped_by_bench_budget": self.interrupted,
                  "run_dir": str(self.run_dir)})
        return d


def run_stack(name: str, scenario: str, build: dict[str, Any], timing_for: tuple[str, ...], runs_dir: Path,
              wall_budget: float, figures: bool = False, sample_cpu: bool = False,
              extra_overrides: dict[str, dict[str, Any]] | None = None) -> StackRun:
    """One ``ballplate run`` (the launcher in a child process, recording on, as the command does) with timing
    logs for ``timing_for``; SIGINT (the launcher completes the records) when ``wall_budget`` s have passed.
    ``figures`` False skips the figures made after the run (seconds of matplotlib, nothing measured).
    ``sample_cpu``: sample the CPU time of the launcher and its children (:class:`CpuSampler`);
    ``extra_overrides``: more per-process config."""
    run_dir = runs_dir / name
    (run_dir / "bench").mkdir(parents=True, exist_ok=True)
    overrides = {p: {"timing_log": str((run_dir / "bench" / f"{p}.json").resolve())} for p in timing_for}
    launcher = {}
    for p, extra in (extra_overrides or {}).items():
        if p == "launcher":          # the launcher's own options (Launcher(...)), not a process config
            launcher = dict(extra)
            continue
        overrides[p] = {**overrides.get(p, {}), **extra}
    spec = {"scenario": scenario, "build": {**build, "out_dir": str(run_dir.resolve())}, "overrides": overrides,
            "progress": str((run_dir / "bench" / "progress.log").resolve()), "figures": figures,
            "bus_priority": int(launcher.get("bus_priority", 0))}
    spec_path = run_dir / "bench" / "spec.json"
    spec_path.write_text(json.dumps(spec, indent=2))
    t0 = time.monotonic()
    p = subprocess.Popen([*helper_argv("stack_process"), str(spec_path)], stdout=subprocess.PIPE,
                         stderr=open(run_dir / "bench" / "launcher.stderr", "wb"), text=True)
    sampler = CpuSampler(p.pid).start() if sample_cpu else None
    interrupted = False
    try:
        out, _ = p.communicate(timeout=max(1.0, wall_budget))
    except subprocess.TimeoutExpired:
        interrupted = True
        p.send_signal(signal.SIGINT)
        try:
            out, _ = p.communicate(timeout=45)
        except subprocess.TimeoutExpired:
            p.kill()
            out, _ = p.communicate()
    wall = time.monotonic() - t0
    if sampler is not None:
        sampler.stop()
    outcome: dict[str, Any]
    try:
        outcome = json.loads((out or "").strip().splitlines()[-1])
    except (ValueError, IndexError):
        outcome = {"error": f"launcher exited {p.returncode} without an outcome "
                            f"(see {run_dir / 'bench' / 'launcher.stderr'})"}
    return StackRun(name, run_dir, outcome, wall, interrupted, sampler)


def run_outcome(run_dir: Path) -> dict:
    """A run's outcome from its report.json: status, true final position error and d_r (ground truth), and
    whether it met issue 14's target (completed within 5 mm and 0.05 rad)."""
    try:
        rep = json.loads((Path(run_dir) / "report.json").read_text())
    except (OSError, ValueError) as exc:
        return error_figure(f"no report.json ({exc})")
    met = rep.get("metrics") or {}
    pos, rot = met.get("final_position_error"), met.get("final_orientation_error")
    sim = met.get("sim_time") or [0.0, 0.0]
    return {"status": rep.get("status"), "end_reason": rep.get("end_reason"),
            "final_position_error_m": pos, "final_orientation_error_rad": rot,
            "left_plate_at": met.get("left_plate_at"), "max_path_deviation_m": met.get("max_path_deviation"),
            "sim_s": sim[-1] - sim[0],
            "within_5mm_0.05rad": bool(rep.get("status") == "completed" and pos is not None and pos <= 0.005
                                       and (rot is None or rot <= 0.05))}
