"""The fault injector: injects a run's process faults at their simulated time, decides when a fault run is over,
and merges every process's rejection counters into the report.

**How faults are timed.** Process faults are injected by :class:`FaultInjector`, in the launcher. In lockstep it
is a lockstep participant (``clock/participant/faults/<incarnation>``; on a secured stack under its own identity
``faults``, which may register and ack only) while any of its faults is pending: at the first tick with
``stamp >= T`` it acts *before* acking, so the fault lands exactly at tick T (the victim may or may not have
finished its own work for that tick). A restart starts the new process in that same tick and holds the ack until
a new incarnation of ``clock/participant/<name>/*`` is registered and active (``timeout``): simulated time does not
run while the new process imports and connects, and the clock waits for the new incarnation from the next tick.
After its last fault it leaves the clock (its token goes; the robot drops it, as it drops the killed process).
In realtime it polls the ground-truth time instead (a few ms late).

**How a fault run ends** (in addition to the usual: done, ball off the plate, duration cap, signal):

* a controller is gone for good (``kill``): ``observe`` s after the kill, status ``safe-stop``;
* the high level reported ``stopped`` (it gave up safely, e.g. vision lost, servo gone): ``observe`` s after
  that and after the end of every fault window, status ``safe-stop``.

Afterwards :meth:`FaultInjector.finish` measures each fault's outcome from the records (ground_truth.csv,
estimates.csv, the robot's stats, the logs) into ``report.json["faults"]``; a ``safe-stop`` whose measured
outcome is not safe (e.g. the plate not level within 0.5 s of killing the high level) becomes ``failed``.

**Rejection counters.** Every process writes ``<run_dir>/stats/<name>.json`` when it stops
(:func:`ballplate_runtime.stats.write_stats`: its bus-level rejections per key, its own range-check rejections,
the keys it subscribes); the launcher merges them into ``report.json["rejections"]`` (:func:`merge_counters`)."""
from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from ballplate_common import keys
from ballplate_common import messages as msgs

from ballplate_runtime.stats import read_stats

from ...scenarios import FaultSpec
from .outcome import Records, outcome
from .spec import DEFAULT_OBSERVE, PROCESS_KINDS, ROUTER, param_of, target_of

if TYPE_CHECKING:
    from ballplate_runtime.bus import BusConfig

    from ...monitor import Monitor
    from ...stack import ChildProcess, Stack

log = logging.getLogger("ballplate.lab.faults")

NAME = "faults"                 # the injector's node and lockstep participant name


def merge_counters(counters: dict[str, Any], run_dir: str | Path, injector: "FaultInjector | None" = None
                   ) -> dict[str, Any]:
    """report.json["rejections"]: the live counters (last statuses) plus every process's stats file: ``total``,
    ``by_key`` (bus level: undecodable or invalid per the schema), ``by_reason`` (the service's own range
    checks), ``ticks_rejected`` (lockstep tick guard), ``subscriptions``."""
    out = {k: dict(v) for k, v in counters.items()}
    for name, st in read_stats(run_dir).items():
        c = out.setdefault(name, {})
        c.update({"total": st.get("total"), "by_key": st.get("bus_rejected", {}),
                  "by_reason": st.get("service_rejected", {}), "ticks_rejected": st.get("ticks_rejected", 0),
                  "subscriptions": st.get("subscriptions", [])})
    if "launcher" in out and isinstance(out["launcher"].get("rejected"), dict):
        by_key = out["launcher"]["rejected"]
        out["launcher"].update({"by_key": by_key, "total": int(sum(by_key.values()))})
    if injector is not None and injector.rejections:
        out[NAME] = {"by_key": dict(injector.rejections), "total": int(sum(injector.rejections.values()))}
    return out


# ------------------------------------------------------------------------------------------- injector
class FaultInjector:
    """Injects the process faults of one run (see the module docstring) and measures what every fault did."""

    def __init__(self, faults: Iterable[FaultSpec], clock: str, stack: Stack, mon: Monitor, bus: BusConfig):
        self.faults = list(faults)
        self.clock, self.stack, self.mon, self.bus = clock, stack, mon, bus
        # a lockstep participant (exact timing, restarts hold the clock); on a secured stack under its own
        # identity ``faults``, which the generated ACL lets register and ack, nothing else
        self.participant = clock == "lockstep"
        self.records: list[dict[str, Any]] = []
        for f in self.faults:
            rec = asdict(f)
            rec.update({"target": target_of(f), "injected": False, "t_injected": None, "events": [],
                        "outcome": {}})
            self.records.append(rec)
        self._pending = sorted([(f.at or 0.0, i) for i, f in enumerate(self.faults) if f.kind in PROCESS_KINDS])
        self.node: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._release = threading.Event()
        self._ticks: "queue.Queue[msgs.ClockTick]" = queue.Queue()
        self._cv = threading.Condition()
        self._present: dict[str, str] = {}   # lockstep participants whose token is up: name -> incarnation
        self._timers: list[threading.Thread] = []
        self._last_seq = -1
        self.stopped_at: float | None = None
        self.stopped_detail = ""
        self.rejections: dict[str, int] = {}
        self._gt_window: list[tuple[float, float]] | None = None   # stall: ground truth (wall, sim) after SIGCONT
        self.period = 0.005

    @property
    def active(self) -> bool:
        return bool(self.faults)

    def _ev(self, rec: dict[str, Any], t: float | None, what: str, **info: Any) -> None:
        rec["events"].append({"t": t, "event": what, **info})
        log.warning("fault %s: t=%s %s %s", rec["spec"], "?" if t is None else f"{t:.3f}", what,
                    " ".join(f"{k}={v}" for k, v in info.items()))

    # -------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Before the processes start: register with the clock (lockstep) so that no tick is missed."""
        if not self._pending:
            return
        from ballplate_runtime.bus import Node

        if any(f.kind == "stall" for f in self.faults) and getattr(self.mon, "node", None) is not None:
            self.mon.node.subscribe(keys.GROUND_TRUTH, self._on_ground_truth)
        bus = self.bus
        if self.participant and self.stack.secure is not None:
            bus = self.stack.bus_config(NAME)     # its own identity: it may register and ack, nothing else
        self.node = Node(NAME, bus, logger=log).open()
        if self.participant:
            from ballplate_runtime.lockstep import new_incarnation

            self.node.watch_liveliness(keys.CLOCK_PARTICIPANT, self._on_participant)
            self.node.subscribe(keys.CLOCK_TICK, lambda ev: self._ticks.put(ev.msg))
            self._ack = self.node.publisher(keys.CLOCK_ACK, node=NAME)
            self.incarnation = new_incarnation()
            self.node.declare_token(keys.CLOCK_PARTICIPANT, node=NAME, incarnation=self.incarnation)
            target = self._lockstep_loop
        else:
            target = self._realtime_loop
        self._thread = threading.Thread(target=target, name="faults", daemon=True)
        self._thread.start()

    def release(self) -> None:
        """Before the stack is stopped: SIGCONT whatever is SIGSTOPped (a stopped process cannot handle SIGTERM)."""
        self._release.set()
        for t in self._timers:
            if t.name != "faults-stall-router":   # a stalled router stays stopped until the others are: see _stall
                t.join(timeout=30)

    def close(self) -> None:
        """After the stack stopped. The worker thread lives until here: a process it (re)started gets
        PR_SET_PDEATHSIG, which fires when the *thread* that forked it ends."""
        self._release.set()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        for t in self._timers:
            t.join(timeout=30)
        self._withdraw()

    def _withdraw(self) -> None:
        if self.node is not None:
            self.rejections = self.node.rejections.as_dict()
            self.node.close()
            self.node = None

    def _on_ground_truth(self, ev: Any) -> None:   # Zenoh thread
        w = self._gt_window
        if w is not None:
            w.append((time.monotonic(), float(ev.msg.driver_time)))

    def _on_participant(self, ev: Any) -> None:   # Zenoh thread
        from ballplate_runtime.lockstep import parse_participant

        name, inc = parse_participant(ev.key)
        with self._cv:
            if ev.msg:
                self._present[name] = inc
            elif self._present.get(name) == inc:
                del self._present[name]
            self._cv.notify_all()

    def _wait_new_incarnation(self, name: str, old: str | None, timeout: float, alive: Any = None) -> bool:
        """Until a participant ``name`` other than incarnation ``old`` registered."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._present.get(name) in (None, old):
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set() or (alive is not None and not alive()):
                    return False
                self._cv.wait(min(left, 0.1))
        return True

    # -------------------------------------------------------------- time sources
    def _due(self, t: float) -> list[int]:
        out = []
        while self._pending and self._pending[0][0] <= t + 1e-9:
            out.append(self._pending.pop(0)[1])
        return out

    def _lockstep_loop(self) -> None:
        while not self._stop.is_set():
            try:
                tick = self._ticks.get(timeout=0.1)
            except queue.Empty:
                continue
            if tick.seq <= self._last_seq:
                continue
            self._last_seq = tick.seq
            for i in self._due(tick.stamp):
                self._inject(i, tick.stamp)
            if not self._pending:
                # leave instead of acking: the clock cannot pass this tick before it saw our token go, so it
                # drops us at this tick, whatever the race between an ack and the token's loss would have done
                log.info("faults: all process faults injected at t=%.3f; leaving the clock", tick.stamp)
                self._withdraw()
                self._stop.wait()     # stay alive: see close()
                return
            # wake: a frame exchange must reach the next fault's time exactly
            self._ack.put(msgs.ClockAck(stamp=tick.stamp, seq=tick.seq, participant=NAME,
                                        incarnation=self.incarnation, wake=self._pending[0][0]))

    def _realtime_loop(self) -> None:
        while not self._stop.is_set() and self._pending:
            t = self.mon.last_stamp
            if t is not None:
                for i in self._due(t):
                    self._inject(i, t)
            self._stop.wait(0.002)
        self._withdraw()
        self._stop.wait()             # stay alive: see close()

    # -------------------------------------------------------------- injection
    def _inject(self, i: int, t: float) -> None:
        f, rec = self.faults[i], self.records[i]
        tgt = rec["target"]
        child = self.stack.children.get(tgt)
        if child is None or not child.running:
            self._ev(rec, t, "skipped", reason=f"{tgt} is not running")
            return
        rec["injected"], rec["t_injected"] = True, t
        try:
            if f.kind == "restart" and tgt == ROUTER:
                self._kill(rec, child, t)
                self._restart_router(rec, t)
            elif f.kind in ("kill", "restart"):
                with self._cv:
                    old = self._present.get(tgt)
                self._kill(rec, child, t)
                if f.kind == "restart":
                    # at once, in this tick: the new process is a new incarnation, which the clock waits for
                    # from the first tick after it registered (never on this one, which it did not receive)
                    self._restart(f, rec, t, old)
            elif f.kind == "stall":
                self._stall(f, rec, child, t)
        except Exception as exc:   # the injector must never take the launcher down
            log.exception("fault %s failed", f.spec)
            self._ev(rec, t, "injection failed", error=str(exc))

    def _kill(self, rec: dict[str, Any], child: ChildProcess, t: float) -> None:
        self.stack.expect_exit(child.name)   # the launcher does not treat this death as a failure
        pid = child.pid
        unix = round(time.time(), 3)
        child.send(signal.SIGKILL)
        rc = child.wait(10.0)
        self._ev(rec, t, "SIGKILL", pid=pid, returncode=rc, unix_time=unix)

    def _restart_router(self, rec: dict[str, Any], t: float) -> None:
        """A new router on the same endpoint at once (compose's restart policy): the clients reconnect by
        themselves; the robot holds the plate level and the clock until its participants are back."""
        wall0 = time.monotonic()
        new = self.stack.restart(ROUTER)
        up = self.stack.wait_router_port(new, 20.0)
        self._ev(rec, t, "started again" if up else "did not come up", pid=new.pid,
                 wall_s=round(time.monotonic() - wall0, 3), unix_time=round(time.time(), 3))

    def _restart(self, f: FaultSpec, rec: dict[str, Any], t: float, old_inc: str | None) -> None:
        name = rec["target"]
        hold = self.participant and param_of(f, "wait", 1.0) > 0
        timeout = param_of(f, "timeout", 25.0)
        before = self.mon.lifecycle.get(name)
        wall0 = time.monotonic()
        new = self.stack.restart(name)
        self._ev(rec, t, "started again", pid=new.pid)
        if hold:
            back = self._wait_new_incarnation(name, old_inc, timeout, alive=lambda: new.running)
            # ... and until its "active" lifecycle message is through: it was sent after every declaration of the
            # new process, so the router routes the next tick to its subscriber (a tick published between its
            # token and its subscription reaching the router would be lost: the clock would wait 30 s for it)
            while back and new.running and time.monotonic() - wall0 < timeout:
                m = self.mon.lifecycle.get(name)
                if m is not None and m is not before and m.state == "active":
                    break
                time.sleep(0.005)
            wall = round(time.monotonic() - wall0, 3)
            if back:
                self._ev(rec, t, "registered with the clock (clock held meanwhile)", wall_s=wall)
            elif not new.running:
                self._ev(rec, t, "exited while starting", wall_s=wall, returncode=new.returncode)
            else:
                self._ev(rec, t, "not registered in time: the clock goes on without it", wall_s=wall)
            rec["outcome"]["clock_held_wall_s"] = wall

    def _stall(self, f: FaultSpec, rec: dict[str, Any], child: ChildProcess, t: float) -> None:
        pid, d = child.pid, float(f.duration or 0.0)
        sim0, wall0 = self.mon.last_stamp, time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        self._ev(rec, t, "SIGSTOP", pid=pid, wall_s=d, unix_time=round(time.time(), 3))

        def resume() -> None:
            # a stopping launcher cuts the stall short (its SIGTERM needs SIGCONT); a stalled router only after
            # every other process stopped (Stack.stop continues it): woken earlier, it would revive the run
            (self._stop if rec["target"] == ROUTER else self._release).wait(d)
            window: list[tuple[float, float]] = []
            self._gt_window = window
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                self._gt_window = None
                return
            wall_c, sim_c = time.monotonic(), self.mon.last_stamp
            self._ev(rec, sim_c, "SIGCONT", pid=pid, stopped_wall_s=round(wall_c - wall0, 3),
                     unix_time=round(time.time(), 3))
            self._release.wait(1.0)
            self._gt_window = None
            wall1 = time.monotonic()
            o = rec["outcome"]
            o.update({"stopped_wall_s": wall_c - wall0, "after_resume_wall_s": wall1 - wall_c,
                      "ground_truth_msgs_after_resume": len(window)})
            if sim0 is not None and sim_c is not None:
                o["sim_advanced_while_stopped"] = sim_c - sim0
            if window:
                sims = np.array([w[1] for w in window])
                o.update({"sim_advanced_after_resume": float(sims[-1] - (sim_c if sim_c is not None else sims[0])),
                          "largest_sim_step_after_resume": float(np.max(np.diff(sims))) if len(sims) > 1 else 0.0})

        th = threading.Thread(target=resume, name="faults-stall-router" if rec["target"] == ROUTER else "faults-stall",
                              daemon=True)
        self.period = float(self.stack.children["robot"].spec.config_json().get("period", 0.005)) \
            if "robot" in self.stack.children else 0.005
        self._timers.append(th)
        th.start()

    # -------------------------------------------------------------- the end of a fault run
    def _observe(self) -> float:
        return max([param_of(f, "observe", DEFAULT_OBSERVE) for f in self.faults] or [DEFAULT_OBSERVE])

    def end_rule(self, mon: Monitor) -> tuple[str, str, float] | None:
        """(status, reason, end time) once a fault run is over by the rules of the module docstring, or None."""
        if not self.faults:
            return None
        t = mon.last_stamp
        st = mon.status
        if st is not None and st.phase == "stopped" and self.stopped_at is None and any(
                r["injected"] or r["kind"] == "vision-blackout" for r in self.records):
            # on the simulated clock (realtime: bus stamps are the monotonic clock)
            self.stopped_at, self.stopped_detail = mon.sim_time(st.stamp), st.detail
        if t is None:
            return None
        for f, rec in zip(self.faults, self.records):
            if f.kind == "kill" and rec["injected"]:
                t_end = rec["t_injected"] + param_of(f, "observe", DEFAULT_OBSERVE)
                if t >= t_end:
                    return ("safe-stop", f"{f.spec}: {rec['target']} killed at t={rec['t_injected']:.3f} s, "
                            f"run ended {t_end - rec['t_injected']:g} s later", t_end)
        if self.stopped_at is not None and not self._pending:
            windows = [(f.at or 0.0) + (f.duration or 0.0) for f in self.faults]
            t_end = max([self.stopped_at, *windows]) + self._observe()
            if t >= t_end:
                return ("safe-stop", f"high level stopped at t={self.stopped_at:.3f} s "
                        f"({self.stopped_detail or 'no detail'}), run ended at t={t_end:.3f} s", t_end)
        return None

    # -------------------------------------------------------------- outcomes
    def finish(self, run_dir: str | Path, end_time: float | None, status: str, end_reason: str,
               config: dict[str, Any]) -> tuple[list[dict[str, Any]], str, str]:
        """Measure each fault's outcome from the records; (records, status, end reason) with a safe-stop
        whose outcome was not safe turned into ``failed``."""
        rec_data = Records(Path(run_dir), end_time)
        if config.get("clock") == "realtime":
            # estimates.csv is on the high level's (monotonic) clock there, not on the simulated one
            rec_data.est = None
        for f, rec in zip(self.faults, self.records):
            try:
                rec["outcome"].update(outcome(f, rec, rec_data, self.mon, config, self.period))
            except Exception as exc:   # a missing record is reported, never fatal
                log.exception("fault outcome of %s", f.spec)
                rec["outcome"]["error"] = f"{type(exc).__name__}: {exc}"
            if not rec["injected"] and f.kind in PROCESS_KINDS:
                rec["outcome"].setdefault("note", "not injected: the run ended before its time")
        bad = [f"{r['spec']}: {r['outcome'].get('verdict', 'not safe')}" for r in self.records
               if r["outcome"].get("ok") is False]
        if bad and status in ("safe-stop", "completed"):
            status, end_reason = "failed", f"{end_reason}; " + "; ".join(bad)
        return self.records, status, end_reason

