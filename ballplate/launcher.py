"""``ballplate run`` / ``up`` / ``demo``: one Zenoh router and the stack's processes, watched to the end of a run.

The launcher process holds the router (zenoh-python in router mode on a free loopback port), a bus node of
its own (progress display, end detection, the rerun :class:`~ballplate.recorder.Recorder`), and starts the
robot, servo and high level as separate OS processes (``python -m ballplate.cli service NAME --config
<run_dir>/config/NAME.json``, output to ``<run_dir>/logs/NAME.log``), each in its own process group so that a
Ctrl-C on the terminal reaches only the launcher, which then stops them in order. Children get
``PR_SET_PDEATHSIG`` so that a launcher killed outright does not leave them running.

A run ends when the high level reports done (the maneuver finished and settled), when the simulated time
reaches the duration cap, when a process dies, or on SIGINT/SIGTERM; the records are completed in every case
(processes get SIGTERM and a grace period; the recording is flushed), then report.json and figures are
written. A run that ended by its own rules is then judged from its records (:func:`ballplate.report.judge`):
``completed`` (exit 0) only if the goal was reached within the tolerances, else ``failed`` (exit 1), with
one line saying why in ``end_reason``.
"""
from __future__ import annotations

import json
import logging
import resource
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO



from . import figures, report, security
from ballplate_common.config import ConfigError
from ballplate_runtime import diskio
from ballplate_runtime.bus import Node
from ballplate_runtime.logs import log_formatter, log_level
from ballplate_runtime.stats import node_subscriptions
from .lab import faults
from .monitor import Monitor
from .processes import build_config
from .progress import Progress, status_line
from .recorder import Recorder
from .bus_record import BusRecorder
from .stack import (EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, START_ORDER, STOP_ORDER_LOCKSTEP,  # noqa: F401
                    STOP_ORDER_REALTIME, ChildProcess, ChildSpec, LaunchError, Stack, free_port, log_tail,
                    open_loopback_router)
from .scenarios import FRANKA_SIM, SCENARIOS, RunConfig

log = logging.getLogger("ballplate.launcher")


# ------------------------------------------------------------------------------------------- the run
def default_run_dir(scenario: str, base: str | Path = "runs") -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    d = Path(base) / f"{stamp}-{scenario}"
    n = 1
    while d.exists():
        n += 1
        d = Path(base) / f"{stamp}-{scenario}-{n}"
    return d


REPORT_RESERVE = 512 * 1024   # B held for report.json from the start (a report is 10-100 kB)
DISK_LOW = 16 * 1024          # B free on the run directory's disk: it is full (rows no longer fit whole)
FIGURES_NEED = 4 * 1024 * 1024  # B free to draw the figures at the end (skipped on a full disk)


class _QuietFileHandler(logging.FileHandler):
    """launcher.log on a disk that may fill up: a failed write is dropped, without logging's traceback."""

    def handleError(self, record: logging.LogRecord) -> None:
        pass


class _Signals:
    """SIGINT/SIGTERM: the first sets ``stop`` (finish the records, then exit), the second also ``hurry``."""

    def __init__(self) -> None:
        self.stop, self.hurry = threading.Event(), threading.Event()
        self.received: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_Signals":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.stop.is_set():
            self.hurry.set()
        self.received = self.received or signal.Signals(signum).name
        self.stop.set()

    def __exit__(self, *exc: Any) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev)


@dataclass
class RunResult:
    run_dir: Path
    exit_code: int
    status: str            # completed | failed | interrupted | stopped
    end_reason: str
    report: dict[str, Any] = field(default_factory=dict)
    figures: list[Path] = field(default_factory=list)
    error: str | None = None


class Launcher:
    """One run of the stack. ``forever``: ``ballplate up`` (realtime, no end but a signal)."""

    def __init__(self, cfg: RunConfig, *, forever: bool = False, progress: TextIO | None = None,
                 overrides: dict[str, dict[str, Any]] | None = None, children: list[ChildSpec] | None = None,
                 startup_timeout: float = 120.0, grace: float = 10.0, record: bool = True, bus_priority: int = 0,
                 tty: bool | None = None, router_listen: str | None = None,
                 secure: "bool | security.SecureStack" = False, franka_sim_priority: int = 0):
        self.cfg = cfg
        self.forever = forever
        self.run_dir = Path(cfg.out_dir) if cfg.out_dir else default_run_dir(cfg.scenario)
        self.cfg = cfg.with_(out_dir=str(self.run_dir))
        self.progress = Progress(progress or sys.stderr, tty=tty)
        self.startup_timeout, self.grace, self.record = startup_timeout, grace, record
        self.bus_priority = bus_priority   # realtime: the in-process router's threads under SCHED_FIFO (0: off)
        self._children = children
        self._overrides = overrides or {}
        self.router_listen = router_listen
        self.secure = secure      # True / a SecureStack: mutual TLS + access control (Stack)
        # set it (a signal handler, a key press, a timer: `ballplate up`) to print every process's latched status
        self.status_request = threading.Event()
        self._franka_sim: Any = None      # --robot-address franka-sim: the server started for the run
        self.franka_sim_priority = franka_sim_priority   # its SCHED_FIFO priority (0: normal scheduling)
        self._start_error: LaunchError | None = None

    def child_specs(self) -> list[ChildSpec]:
        if self._children is not None:
            return self._children
        configs = self.cfg.process_configs(str(self.run_dir.resolve()))
        for name, extra in faults.launcher_overrides(self.cfg.faults, self.run_dir.resolve()).items():
            configs[name] = {**configs[name], **extra}   # stats files; sim-only fault schedules (robot)
        for name, extra in self._overrides.items():
            configs[name] = {**configs[name], **extra}
        if self._franka_sim is not None:   # the address of the franka-sim this run started
            robot = configs["robot"]
            robot["driver_config"] = {**robot.get("driver_config", {}), "robot_address": self._franka_sim.address}
        specs = []
        for name, conf in configs.items():
            try:   # typed here, before anything starts: a key the launcher got wrong fails now, naming the process
                specs.append(ChildSpec(name, build_config(name, conf)))
            except ConfigError as exc:
                raise LaunchError(name, f"invalid config ({exc})") from None
        return specs

    def run(self) -> RunResult:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        handler = _QuietFileHandler(self.run_dir / "logs" / "launcher.log")
        handler.setFormatter(log_formatter("launcher"))     # the services' format (ballplate_runtime.bus)
        root = logging.getLogger("ballplate")
        root.addHandler(handler)
        old_level = root.level
        level = logging.getLevelName(log_level())         # --log-level / $BALLPLATE_LOG, INFO by default
        if root.getEffectiveLevel() > level:
            root.setLevel(level)
        try:
            return self._run()
        finally:
            root.removeHandler(handler)
            root.setLevel(old_level)
            handler.close()

    def _start_franka_sim(self) -> None:
        """``--robot-address franka-sim``: a franka-sim server of the run's own, on a free loopback address."""
        from hil_sim.franka_robot.launcher import franka_sim_python, start_franka_sim

        python = franka_sim_python()
        if python is None:
            raise LaunchError("robot", "--robot-address franka-sim: franka-sim is not installed (make puts it in "
                                       ".venv/franka-sim; BALLPLATE_FRANKA_SIM_PYTHON names another interpreter)")
        self.progress.show("starting: franka-sim", "start")
        try:
            self._franka_sim = start_franka_sim(python, model_dir=str(self.run_dir.resolve() / "franka-sim"),
                                                priority=self.franka_sim_priority)
        except RuntimeError as exc:
            raise LaunchError("robot", f"franka-sim did not start: {str(exc).splitlines()[0]}") from None
        log.info("franka-sim up at %s (log %s)", self._franka_sim.address, self._franka_sim.log_path)

    def _run(self) -> RunResult:
        if self.cfg.driver == "franka" and self.cfg.robot_address == FRANKA_SIM and self._children is None:
            try:
                self._start_franka_sim()
            except LaunchError as exc:   # raised inside the run's own try: reported as any start failure
                self._start_error = exc
        try:
            return self._run_stack()
        finally:
            if self._franka_sim is not None:
                self._franka_sim.stop()
                self._franka_sim = None

    def _run_stack(self) -> RunResult:
        (self.run_dir / "run.json").write_text(json.dumps(self.cfg.as_dict(), indent=2) + "\n")
        # report.json must be written however the run ends, a full disk included: its blocks are held from now on
        self._reserve = diskio.Reservation(self.run_dir / ".report.json.reserve", REPORT_RESERVE)
        wall0 = time.monotonic()
        stack = Stack(self.run_dir, self.child_specs(), listen=self.router_listen, secure=self.secure,
                      router_process=faults.needs_router_process(self.cfg.faults))
        mon = Monitor(goal=self.cfg.goal, goal_rotation=self.cfg.goal_rotation)
        node: Node | None = None
        recorder: Recorder | None = None
        bus_rec: BusRecorder | None = None   # bus.mcap: every message, for Foxglove and `ballplate replay`
        injector: faults.FaultInjector | None = None
        status, end_reason, end_time, error = "failed", "", None, None
        with _Signals() as sig:
            try:
                if self._start_error is not None:
                    raise self._start_error
                stack.open_router()
                node = Node("launcher", stack.bus_config(), logger=log).open()
                if self.bus_priority and self.cfg.clock == "realtime":   # the router routes every message
                    from ballplate_runtime.realtime import bus_threads

                    bus_threads(log, "launcher (router)", self.bus_priority)
                mon.attach(node)
                if self.record:
                    # realtime: recording is background work, behind the stack (ballplate_runtime.realtime)
                    background = self.cfg.clock == "realtime"
                    recorder = Recorder(self.run_dir, image_every=25 if self.forever else 10, background=background)
                    recorder.attach(node)
                    bus_rec = BusRecorder(self.run_dir, namespace=node.ns, clock=self.cfg.clock, background=background)
                    bus_rec.attach(node)
                injector = faults.FaultInjector(self.cfg.faults, self.cfg.clock, stack, mon, stack.bus_config())
                injector.start()              # lockstep: a clock participant before the robot ticks
                stack.spawn()
                up = stack.wait_up(mon.alive_nodes, self.startup_timeout, sig.stop,
                                   on_wait=lambda missing: self.progress.show(
                                       f"starting: waiting for {', '.join(missing)}", "start"),
                                   check=lambda: self._check_lifecycle(mon, stack))
                if up:
                    status, end_reason, end_time = self._watch(stack, mon, sig, injector)
                else:
                    status, end_reason = "interrupted", f"{sig.received} during start-up"
            except LaunchError as exc:
                status, end_reason, error = "failed", str(exc).splitlines()[0], str(exc)
            except Exception as exc:  # the launcher's own failure: still stop everything and report
                log.exception("launcher failed")
                status, end_reason, error = "failed", f"launcher error: {exc}", f"launcher error: {exc!r}"
            finally:
                mon.stopping = True
                self.progress.finish()
                if status == "interrupted" or sig.stop.is_set():
                    print(f"stopping ({sig.received or 'signal'}): completing the records ...", file=self.progress.stream)
                if injector is not None:
                    injector.release()        # first: a SIGSTOPped process gets its SIGCONT
                order = STOP_ORDER_REALTIME if self.cfg.clock == "realtime" else STOP_ORDER_LOCKSTEP
                stack.stop(order, self.grace, sig.hurry)
                if injector is not None:
                    injector.close()
                if bus_rec is not None:   # first: bus.mcap is finished even if rerun's flush hangs (full disk)
                    bus_rec.close()
                if recorder is not None:
                    recorder.close()
                counters = mon.counters()
                if node is not None:
                    counters.setdefault("launcher", {})["subscriptions"] = node_subscriptions(node)
                    node.close()
                stack.close_router()
        if self.forever and status == "interrupted":
            status = "stopped"
        cfg_dict = self.cfg.as_dict()
        metrics = report.compute_metrics(self.run_dir, cfg_dict, end_time)
        if status in report.ENDINGS:   # over by its own rules: did it reach the goal?
            last, acquired = mon.status_at(end_time)
            status, end_reason = report.judge(metrics, cfg_dict, status, end_reason, acquired=acquired,
                                              hl_phase=last.phase if last is not None else None,
                                              hl_detail=last.detail if last is not None else "")
        counters = faults.merge_counters(counters, self.run_dir, injector)
        fault_records = None
        if injector is not None and injector.active:
            fault_records, status, end_reason = injector.finish(self.run_dir, end_time, status, end_reason,
                                                                self.cfg.as_dict())
        figs: list[Path] = []
        try:
            if diskio.free_bytes(self.run_dir) < FIGURES_NEED:
                raise diskio.DiskFull(28, f"{diskio.DISK_FULL}: no figures")
            figs = figures.run_figures(self.run_dir, self.cfg.as_dict(), end_time=end_time)
        except diskio.DiskFull as exc:
            mon.events.append({"t": None, "kind": "figures_failed", "detail": exc.strerror})
        except Exception as exc:  # figures are a convenience: a failure is reported, the records stand
            log.exception("figures failed")
            mon.events.append({"t": None, "kind": "figures_failed", "detail": str(exc)})
        sc = SCENARIOS[self.cfg.scenario]
        usage = resource.getrusage(resource.RUSAGE_SELF)
        extra: dict[str, Any] = {"wall_time": time.monotonic() - wall0,
                                 "launcher_cpu_time": usage.ru_utime + usage.ru_stime,
                                 "figures": [f.name for f in figs],
                                 "recording": recorder.stats() if recorder is not None else None,
                                 "bus_recording": bus_rec.stats() if bus_rec is not None else None}
        if error:
            extra["error"] = error
        if fault_records is not None:
            extra["faults"] = fault_records
        self._reserve.release()
        rep = report.write_report(self.run_dir, cfg_dict, status=status, end_reason=end_reason,
                                  end_time=end_time, counters=counters, events=mon.events,
                                  processes=stack.describe(), extra=extra, paper=sc.paper or None,
                                  metrics=metrics)
        code = {"completed": EXIT_OK, "stopped": EXIT_OK, "safe-stop": EXIT_OK,
                "interrupted": EXIT_INTERRUPTED}.get(status, EXIT_FAILED)
        return RunResult(self.run_dir, code, status, end_reason, rep, figs, error)

    def _print_status(self, mon: Monitor) -> None:
        """What `ballplate status` prints, from the launcher's own session (the stack's router is private)."""
        from ballplate.commands.status import format_table
        from ballplate_runtime.status import query_all

        try:
            answers = query_all(mon.node, timeout=1.0)
        except Exception as exc:   # a status display must never end the run
            answers, why = [], f" ({exc})"
        else:
            why = ""
        rows = [{"node": a.node, "state": a.state, "detail": a.detail, "since": a.since, "clock": a.clock,
                 "counters": dict(a.counters)} for a in answers]
        self.progress.finish()
        t = f"t={mon.elapsed:.2f} s" if mon.first_stamp is not None else "not started"
        lines = [f"status ({t}, {self.run_dir}):"] + (format_table(rows) if rows else [f"no process answered{why}"])
        print("\n".join(lines), file=self.progress.stream, flush=True)

    def _check_lifecycle(self, mon: Monitor, stack: Stack) -> None:
        bad = mon.lifecycle_error()
        if bad is not None:
            name = "robot" if bad.node not in stack.children else bad.node
            child = stack.children.get(name)
            raise LaunchError(name, f"lifecycle error: {bad.detail or 'no detail'}",
                              child.log_path if child else None, child.tail() if child else "")

    ROUTER_RESTART_WAIT = 20.0   # wall s a restart:router fault may keep the router away
    # wall s between noticing a lost router and stopping the processes: the driver side notices on its own and
    # levels the plate (tens of ms); stopping it first would cut that short on a loaded machine
    SAFE_STATE_GRACE = 1.0

    def _disk_full(self, mon: Monitor) -> tuple[str, str, float | None] | None:
        """A process stopped on a full disk (its lifecycle says ``disk full: ...``), or the run directory's disk
        has (almost) nothing left: the run is over, failed, its records whole up to there."""
        bad = mon.lifecycle_error()
        why = None
        if bad is not None and bad.detail.startswith(diskio.DISK_FULL):
            why = f"{bad.detail} ({bad.node})"
        elif diskio.free_bytes(self.run_dir) < DISK_LOW:
            why = f"{diskio.DISK_FULL}: {self.run_dir} has {diskio.free_bytes(self.run_dir) // 1024} kB left"
        if why is None:
            return None
        log.error("%s: ending the run", why)
        return "failed", why if why.startswith(diskio.DISK_FULL) else f"{diskio.DISK_FULL}: {why}", mon.last_stamp

    def _router_lost(self, stack: Stack, mon: Monitor) -> tuple[str, str, float | None] | None:
        """The launcher's own session lost the router (its lease, or the TCP close): the run is over, failed,
        unless a restart:router fault brings it back within ROUTER_RESTART_WAIT. None while connected."""
        node = mon.node
        lost_at = node.router_lost_at
        if lost_at is None:
            return None
        waited = time.monotonic() - lost_at
        if waited < self.SAFE_STATE_GRACE:
            return None
        restart = any(f.kind == "restart" and faults.target_of(f) == "router" for f in self.cfg.faults)
        if restart and waited < self.ROUTER_RESTART_WAIT:
            return None
        t = mon.last_stamp
        rel = f" at t={t - (mon.first_stamp or 0.0):.2f} s" if t is not None else ""
        reason = f"lost the Zenoh router at {stack.endpoint}{rel}" + (
            f" (not back within {self.ROUTER_RESTART_WAIT:g} s)" if restart else "")
        mon._event("router_lost", f"{reason}; the run ended {1e3 * waited:.0f} ms after the launcher noticed")
        log.error("%s: ending the run (%.0f ms after noticing)", reason, 1e3 * waited)
        return "failed", reason, t

    def _watch(self, stack: Stack, mon: Monitor, sig: _Signals,
               injector: "faults.FaultInjector | None" = None) -> tuple[str, str, float | None]:
        """Until the run is over: (status, end reason, end time on the bus clock or None). The status is one of
        ``report.ENDINGS`` ("done", "fixed", "cap": to be judged from the records) when the run ended by its own
        rules, else final ("failed", "interrupted", or a fault rule's)."""
        while True:
            if sig.stop.is_set():
                return "interrupted", f"{sig.received}", None
            lost = self._router_lost(stack, mon)
            if lost is not None:
                return lost
            full = self._disk_full(mon)
            if full is not None:
                return full
            dead = [c for c in stack.exited() if not c.exit_expected]
            if dead:
                raise stack.failure(dead[0], "during the run")
            self._check_lifecycle(mon, stack)
            if mon.off_plate_at is not None and not self.forever:
                t = mon.off_plate_at - (mon.first_stamp or 0.0)
                return "failed", f"the ball left the plate at t={t:.2f} s", mon.off_plate_at
            if not self.forever:
                if self.cfg.end_on_done and mon.done_at is not None:
                    return "done", f"high level done at t={mon.done_at - (mon.first_stamp or 0):.2f} s", mon.done_at
                end = injector.end_rule(mon) if injector is not None else None
                if end is not None:           # a fault run over by the rules of ballplate.lab.faults
                    return end
                stopped = mon.hl_stopped
                if stopped is not None and self.cfg.clock == "lockstep" and (injector is None or not injector.active):
                    # a stopped maneuver is never resumed: in lockstep nothing but the clock would change until
                    # the cap (120 s of a campaign's trial). Realtime runs keep their duration (a stop there may
                    # be the machine's load, and the records should show what followed); fault runs have their rules
                    t, why = stopped
                    return ("failed", f"high level stopped at t={t - (mon.first_stamp or 0):.2f} s"
                            + (f": {why}" if why else ""), t)
                if mon.elapsed >= self.cfg.duration:
                    t_end = (mon.first_stamp or 0.0) + self.cfg.duration
                    if not self.cfg.end_on_done:   # regulation runs its whole time by design
                        return "fixed", "duration reached", t_end
                    return "cap", f"duration cap of {self.cfg.duration:g} s reached before done", t_end
            if self.status_request.is_set():
                self.status_request.clear()
                self._print_status(mon)
            self.progress.show(*status_line(mon))
            sig.stop.wait(0.1)


# ------------------------------------------------------------------------------------------- summary
def _mm(v: Any) -> str:
    return "n/a" if v is None else f"{1000 * v:.1f} mm"


def summary_lines(res: RunResult) -> list[str]:
    """The few lines printed after a run."""
    rep = res.report
    cfg = rep.get("config", {})
    m = rep.get("metrics", {})
    paper = rep.get("paper", {}) or {}
    head = (f"{cfg.get('scenario')} ({cfg.get('controller')}"
            + (f", {cfg.get('planner')} planner" if cfg.get("planner") else "")
            + f", {cfg.get('driver')}, {cfg.get('clock')}): {res.status} - {res.end_reason}")
    lines = [head]
    tol_mm, tol_rad = cfg.get("tolerance_mm"), cfg.get("tolerance_rad")
    if "final_position_error" in m:   # true (ground truth) beside what the high level believed
        tol = f"   (tolerance {tol_mm:g} mm)" if tol_mm is not None else ""
        lines.append(f"  final position error   {_mm(m.get('final_position_error'))} true, "
                     f"{_mm(m.get('believed_final_position_error'))} believed{tol}")
    if m.get("final_orientation_error") is not None:
        b = m.get("believed_final_orientation_error")
        notes = ([f"tolerance {tol_rad:g} rad"] if tol_rad is not None else []) + (
            [f"paper: {paper['orientation_error']:.2f} rad"] if "orientation_error" in paper else [])
        lines.append(f"  final orientation d_r  {m['final_orientation_error']:.3f} rad true, "
                     + ("n/a" if b is None else f"{b:.3f} rad") + " believed"
                     + (f"   ({'; '.join(notes)})" if notes else ""))
    if "max_path_deviation" in m:
        lines.append(f"  max path deviation     {_mm(m.get('max_path_deviation'))}")
    if "overshoot" in m:
        lines.append(f"  overshoot              {_mm(m.get('overshoot'))}")
        lines.append(f"  steady-state error     {_mm(m.get('steady_state_error'))}")
    if "ball_on_plate" in m:
        lines.append(f"  ball stayed on plate   {'yes' if m['ball_on_plate'] else 'NO'}")
    for note in m.get("notes", []):
        lines.append(f"  note: {note}")
    for f in rep.get("faults", []) or []:
        if isinstance(f, dict) and "outcome" in f:
            o = f["outcome"]
            when = f"t={f['t_injected']:.3f} s" if f.get("t_injected") is not None else "not injected"
            lines.append(f"  fault {f.get('spec')}: {when}" + (f"; {o['verdict']}" if o.get("verdict") else ""))
    if res.status == "failed":
        lines.append(f"  logs: {res.run_dir / 'logs'}/")
    lines.append(f"  report: {res.run_dir / 'report.json'}")
    return lines
