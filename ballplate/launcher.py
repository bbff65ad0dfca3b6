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
written.
"""
from __future__ import annotations

import json
import logging
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable, TextIO

import zenoh

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_common.params import DEFAULT_PARAMS as PARAMS

from . import faults, figures, report, security
from .bus import BusConfig, Event, Node, open_router
from .recorder import Recorder
from .scenarios import SCENARIOS, RunConfig

log = logging.getLogger("ballplate.launcher")

START_ORDER = ("servo", "high-level", "robot")   # participants first; the robot (clock master) waits for them
STOP_ORDER_LOCKSTEP = ("robot", "high-level", "servo")   # freeze the simulated world first: records end with the run
STOP_ORDER_REALTIME = ("high-level", "servo", "robot")   # controller, then the servo levels the plate, then the driver

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130
_CREDENTIALS = ("BALLPLATE_ZENOH_USER", "BALLPLATE_ZENOH_PASSWORD")   # never inherited: per identity only

# Runs in the child before the service: die with the launcher (PR_SET_PDEATHSIG = 1), then become the service.
_EXEC_WITH_PDEATHSIG = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)\n"
    "sys.exit(1) if os.getppid() != int(sys.argv[1]) else None\n"
    "os.execv(sys.executable, [sys.executable] + sys.argv[2:])\n"
)


class LaunchError(RuntimeError):
    """A process of the stack failed to start or died: its name, what happened and the end of its log."""

    def __init__(self, name: str, reason: str, log_path: Path | None = None, tail: str = ""):
        self.name, self.reason, self.log_path, self.tail = name, reason, log_path, tail
        msg = f"{name}: {reason}"
        if log_path is not None:
            msg += f" (log: {log_path})"
            if tail:
                msg += "\n" + "\n".join(f"  | {line}" for line in tail.splitlines())
        super().__init__(msg)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def open_loopback_router(attempts: int = 5, config_file: str | None = None) -> tuple[zenoh.Session, str]:
    """A router on a free loopback port (retried: the port may be taken between probing and listening).
    ``config_file``: a Zenoh config (e.g. the secured one of :func:`ballplate.security.write_secure_config`)."""
    last: Exception | None = None
    for _ in range(attempts):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        try:
            return open_router([endpoint], config_file), endpoint
        except zenoh.ZError as exc:
            last = exc
    raise RuntimeError(f"cannot open a Zenoh router on loopback: {last}")


def log_tail(path: Path, lines: int = 15, max_bytes: int = 16384) -> str:
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            data = f.read().decode("utf-8", "replace")
    except FileNotFoundError:
        return ""
    return "\n".join(data.rstrip().splitlines()[-lines:])


# ------------------------------------------------------------------------------------------- processes
@dataclass
class ChildSpec:
    """One process of the stack. ``node``: the bus node name whose ``alive/<node>`` token says it is up.
    ``argv``: the command (default ``python -m ballplate.cli service NAME --config FILE``)."""

    name: str
    config: dict[str, Any]
    node: str | None = None
    argv: list[str] | None = None
    prefix: list[str] | None = None   # put before the command, e.g. to run it in a network namespace (netns_run)


class ChildProcess:
    def __init__(self, spec: ChildSpec, run_dir: Path, env: dict[str, str]):
        self.spec, self.name = spec, spec.name
        self.node = spec.node or spec.name
        self.config_path = run_dir / "config" / f"{spec.name}.json"
        self.log_path = run_dir / "logs" / f"{spec.name}.log"
        self._env = env
        self.popen: subprocess.Popen[bytes] | None = None
        self.started_at: float | None = None
        self.stop_signal: str | None = None    # what the launcher sent to end it

    def start(self) -> None:
        self.config_path.write_text(json.dumps(self.spec.config, indent=2) + "\n")
        argv = self.spec.argv or [sys.executable, "-m", "ballplate.cli", "service", self.name,
                                  "--config", str(self.config_path)]
        if argv[0] == sys.executable:   # python children: exec through the parent-death wrapper
            argv = [sys.executable, "-c", _EXEC_WITH_PDEATHSIG, str(os.getpid()), *argv[1:]]
        if self.spec.prefix:            # must exec the command (same pid), as `ip netns exec` and `env` do
            argv = [*self.spec.prefix, *argv]
        with self.log_path.open("ab") as logf:
            self.popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                                          env=self._env, process_group=0, close_fds=True)
        self.started_at = time.monotonic()
        log.info("started %s (pid %d)", self.name, self.popen.pid)

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen else None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def send(self, sig: signal.Signals) -> None:
        if self.running:
            assert self.popen is not None
            self.stop_signal = sig.name
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        if self.popen is None:
            return None
        try:
            return self.popen.wait(timeout=max(0.0, timeout))
        except subprocess.TimeoutExpired:
            return None

    def tail(self, lines: int = 15) -> str:
        return log_tail(self.log_path, lines)

    def describe(self) -> dict[str, Any]:
        return {"pid": self.pid, "returncode": self.returncode, "stopped_with": self.stop_signal,
                "log": str(self.log_path.relative_to(self.log_path.parents[1])),
                "config": str(self.config_path.relative_to(self.config_path.parents[1]))}


class Stack:
    """The router and the processes of one run: start them, watch them, stop them in order."""

    def __init__(self, run_dir: str | Path, children: Iterable[ChildSpec], env: dict[str, str] | None = None,
                 listen: str | None = None, secure: "bool | security.SecureStack" = False):
        self.run_dir = Path(run_dir)
        self._listen = listen   # router endpoint, e.g. tcp/0.0.0.0:7447 (default: a free loopback port)
        # access control (issue #6): True generates <run_dir>/secure/ (ballplate.security); a SecureStack is used
        # as given (e.g. with extra identities). Each child then authenticates as its node name.
        self._secure_opt = secure
        self.secure: security.SecureStack | None = secure if isinstance(secure, security.SecureStack) else None
        (self.run_dir / "config").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self._extra_env = dict(env or {})
        self.children: dict[str, ChildProcess] = {}
        self._specs = list(children)
        self.router: zenoh.Session | None = None
        self.endpoint: str | None = None

    def open_router(self) -> str:
        if self._secure_opt is True and self.secure is None:
            self.secure = security.write_secure_config(self.run_dir / "secure")
        zconf = str(self.secure.router_config_file) if self.secure is not None else None
        if self._listen:
            self.router = open_router([self._listen], zconf)
            self.endpoint = self._listen.replace("/0.0.0.0:", "/127.0.0.1:")
        else:
            self.router, self.endpoint = open_loopback_router(config_file=zconf)
        log.info("router listening on %s%s", self.endpoint, " (secured)" if self.secure is not None else "")
        return self.endpoint

    def bus_config(self, identity: str = "launcher") -> BusConfig:
        """The launcher's own bus settings: authenticated as ``identity`` on a secured stack, without any
        credentials otherwise (a client with credentials cannot join a router without usrpwd auth)."""
        assert self.endpoint, "open_router() first"
        cfg = BusConfig.from_env(connect=[self.endpoint])
        cfg.username = cfg.password = None
        if self.secure is not None:
            e = self.secure.env(identity)
            cfg.username, cfg.password = e["BALLPLATE_ZENOH_USER"], e["BALLPLATE_ZENOH_PASSWORD"]
        return cfg

    def child_env(self, spec: ChildSpec) -> dict[str, str]:
        """A child's environment: the router's endpoint and, on a secured stack, its node's credentials only."""
        env = {k: v for k, v in os.environ.items() if k not in _CREDENTIALS}
        env.update({"BALLPLATE_ZENOH_CONNECT": self.endpoint or "", "PYTHONUNBUFFERED": "1"})
        env.update(self._extra_env)
        if self.secure is not None:
            node = spec.node or spec.name
            try:
                env.update(self.secure.env(node))
            except KeyError:
                raise LaunchError(spec.name, f"secured stack: no identity {node!r} "
                                             f"(known: {', '.join(sorted(self.secure.passwords))})") from None
        return env

    def spawn(self) -> None:
        assert self.endpoint, "open_router() first"
        order = {n: i for i, n in enumerate(START_ORDER)}
        for spec in sorted(self._specs, key=lambda s: order.get(s.name, -1)):
            child = ChildProcess(spec, self.run_dir, self.child_env(spec))
            self.children[spec.name] = child
            child.start()

    def exited(self) -> list[ChildProcess]:
        return [c for c in self.children.values() if c.popen is not None and c.returncode is not None]

    def failure(self, child: ChildProcess, during: str) -> LaunchError:
        rc = child.returncode
        how = f"killed by {signal.Signals(-rc).name}" if rc is not None and rc < 0 else f"exit status {rc}"
        return LaunchError(child.name, f"exited {during} ({how})", child.log_path, child.tail())

    def wait_up(self, alive: Callable[[], set[str]], timeout: float, stop: threading.Event,
                on_wait: Callable[[list[str]], None] | None = None,
                check: Callable[[], None] | None = None) -> bool:
        """Until every child's node is alive on the bus. False if ``stop`` was set meanwhile; LaunchError when a
        child exits or does not come up in ``timeout`` s (``check`` may raise LaunchError too)."""
        deadline = time.monotonic() + timeout
        while not stop.is_set():
            for child in self.exited():
                raise self.failure(child, "during start-up")
            if check is not None:
                check()
            missing = [c.name for c in self.children.values() if c.node not in alive()]
            if not missing:
                return True
            if on_wait is not None:
                on_wait(missing)
            if time.monotonic() > deadline:
                c = self.children[missing[0]]
                raise LaunchError(", ".join(missing), f"not up on the bus after {timeout:.0f} s", c.log_path,
                                  c.tail())
            stop.wait(0.1)
        return False

    def stop(self, order: Iterable[str], grace: float = 10.0, hurry: threading.Event | None = None) -> None:
        """SIGTERM each child in ``order`` (then any others) and wait up to ``grace`` s for it; SIGKILL what is
        left. ``hurry`` (a second Ctrl-C) cuts the waiting short."""
        names = [n for n in order if n in self.children] + [n for n in self.children if n not in order]
        for name in names:
            child = self.children[name]
            if not child.running:
                continue
            child.send(signal.SIGTERM)
            deadline = time.monotonic() + grace
            while child.running and time.monotonic() < deadline and not (hurry and hurry.is_set()):
                child.wait(0.1)
            if child.running:
                log.warning("%s did not stop within %.0f s of SIGTERM: SIGKILL", name, grace)
                child.send(signal.SIGKILL)
                child.wait(5.0)

    def close_router(self) -> None:
        if self.router is not None:
            try:
                self.router.close()
            finally:
                self.router = None

    def describe(self) -> dict[str, Any]:
        return {name: c.describe() for name, c in self.children.items()}


# ------------------------------------------------------------------------------------------- bus watching
class Monitor:
    """What the launcher knows of the running stack, fed by Zenoh callbacks (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self.ever_alive: set[str] = set()
        self.status: msgs.HighLevelStatus | None = None
        self.servo: msgs.ServoStatus | None = None
        self.lifecycle: dict[str, msgs.LifecycleState] = {}
        # Times here are the simulated driver's (``t`` of ground_truth.csv): the ground truth's sim_time. Other
        # stamps are the bus clock (realtime: the monotonic clock), mapped through the latest ground truth.
        self.first_stamp: float | None = None
        self.last_stamp: float | None = None
        self._gt_clock: tuple[float, float] | None = None   # (bus stamp, simulated time) of the latest ground truth
        self.done_at: float | None = None
        self.off_plate_at: float | None = None   # the ball fell: its centre beyond the plate edge or below the top
        self.events: list[dict[str, Any]] = []
        self._event_counts: dict[str, int] = {}
        self.stopping = False          # set while the launcher stops the stack: departures are expected then
        self._watchdog = False

    def attach(self, node: Node) -> None:
        self.node = node
        node.subscribe(keys.HIGHLEVEL_STATUS, self._on)
        node.subscribe(keys.SERVO_STATUS, self._on)
        node.subscribe(keys.GROUND_TRUTH, self._on)
        node.subscribe(keys.NODE_LIFECYCLE, self._on, wildcard=True)   # the robot's too (robot/lifecycle repeats it)
        node.watch_liveliness(keys.NODE_ALIVE, self._on_alive)

    MAX_EVENTS_PER_KIND = 200   # a flapping phase must not bloat report.json

    def _event(self, kind: str, detail: str) -> None:
        n = self._event_counts.get(kind, 0) + 1
        self._event_counts[kind] = n
        if n <= self.MAX_EVENTS_PER_KIND:
            self.events.append({"t": self.last_stamp, "kind": kind, "detail": detail})
        elif n == self.MAX_EVENTS_PER_KIND + 1:
            self.events.append({"t": self.last_stamp, "kind": kind, "detail": "(further events of this kind omitted)"})

    def _on_alive(self, ev: Event) -> None:
        name = ev.key.rsplit("/", 1)[-1]
        with self._lock:
            if ev.msg:
                self.alive.add(name)
                self.ever_alive.add(name)
            elif name in self.alive:
                self.alive.discard(name)
                if not self.stopping:
                    self._event("node_lost", f"{name} left the bus")

    def _on(self, ev: Event) -> None:
        m = ev.msg
        with self._lock:
            if isinstance(m, msgs.GroundTruth):
                t = m.driver_time
                if self.first_stamp is None:
                    self.first_stamp = t
                self.last_stamp = t
                self._gt_clock = (m.stamp, t)
                x, y, z = m.position
                if self.off_plate_at is None and (max(abs(x), abs(y)) > PARAMS.plate_half or z < PARAMS.rho / 2):
                    self.off_plate_at = t
                    self._event("ball_off_plate", f"ball left the plate at ({x:.3f}, {y:.3f}, {z:.3f}) m")
            elif isinstance(m, msgs.HighLevelStatus):
                if self.status is None or self.status.phase != m.phase:
                    self._event("phase", m.phase + (f": {m.detail}" if m.detail else ""))
                self.status = m
                if m.done and self.done_at is None:
                    self.done_at = self._sim_time(m.stamp)
                    self._event("done", "high level reports the maneuver finished")
            elif isinstance(m, msgs.ServoStatus):
                if m.watchdog_tripped and not self._watchdog:
                    self._event("watchdog", f"servo watchdog tripped ({m.mode})")
                self._watchdog = m.watchdog_tripped
                self.servo = m
            elif isinstance(m, msgs.LifecycleState):
                prev = self.lifecycle.get(m.node)
                if prev is None or prev.state != m.state:
                    self._event("lifecycle", f"{m.node} {m.state}" + (f": {m.detail}" if m.detail else ""))
                self.lifecycle[m.node] = m

    def _sim_time(self, stamp: float) -> float:
        """A bus stamp as simulated time (identity in lockstep; realtime: through the latest ground truth)."""
        if self._gt_clock is None:
            return stamp
        bus, sim = self._gt_clock
        return max(0.0, sim + (stamp - bus))

    def alive_nodes(self) -> set[str]:
        with self._lock:
            return set(self.alive)

    @property
    def elapsed(self) -> float:
        """Simulated (bus-clock) seconds since the first ground-truth sample."""
        with self._lock:
            if self.first_stamp is None or self.last_stamp is None:
                return 0.0
            return self.last_stamp - self.first_stamp

    def lifecycle_error(self) -> msgs.LifecycleState | None:
        with self._lock:
            for s in self.lifecycle.values():
                if s.state == "error":
                    return s
        return None

    def counters(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = {}
            if self.status is not None:
                out["high-level"] = {"rejected": self.status.rejected}
            if self.servo is not None:
                out["servo"] = {"rejected": self.servo.rejected, "clamped": self.servo.clamped}
        out["launcher"] = {"rejected": self.node.rejections.as_dict()} if hasattr(self, "node") else {}
        return out


# ------------------------------------------------------------------------------------------- progress
class Progress:
    """One updating line on a TTY (cut to the terminal's width); on a pipe, a plain line when the phase changes
    and every ``interval`` s. A phase seen for the first time is always shown; a return to an earlier phase at
    most once per ``min_gap`` s, so a flapping phase does not flood a log."""

    def __init__(self, stream: TextIO, tty: bool | None = None, interval: float = 5.0, min_gap: float = 1.0):
        self.stream = stream
        self.tty = stream.isatty() if tty is None else tty
        self.interval, self.min_gap = interval, min_gap
        self._last_key: str | None = None
        self._last_time = -1e9
        self._open_line = False
        self._seen: set[str] = set()

    def show(self, text: str, key: str) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self._last_time >= 0.1 or key != self._last_key:
                width = shutil.get_terminal_size((120, 24)).columns - 1
                self.stream.write("\r\x1b[K" + text[:width])
                self.stream.flush()
                self._open_line, self._last_time, self._last_key = True, now, key
        elif (key != self._last_key and (key not in self._seen or now - self._last_time >= self.min_gap)
              or now - self._last_time >= self.interval):
            self.stream.write(text + "\n")
            self.stream.flush()
            self._last_time, self._last_key = now, key
        self._seen.add(key)

    def finish(self) -> None:
        if self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False


def status_line(mon: Monitor) -> tuple[str, str]:
    """(text, key) of the progress display from the latest HIGHLEVEL_STATUS."""
    t = mon.elapsed
    s = mon.status
    if s is None:
        return f"[{t:7.2f} s] waiting for the high level", "waiting"
    text = (f"[{t:7.2f} s] {s.phase:<10} segment {s.segment}  {100 * s.progress:3.0f}%  "
            f"error {1000 * s.tracking_error:5.1f} mm  d_r {s.orientation_error:.2f} rad")
    if s.detail:
        text += f"  {s.detail}"
    return text, s.phase


# ------------------------------------------------------------------------------------------- the run
def default_run_dir(scenario: str, base: str | Path = "runs") -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    d = Path(base) / f"{stamp}-{scenario}"
    n = 1
    while d.exists():
        n += 1
        d = Path(base) / f"{stamp}-{scenario}-{n}"
    return d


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
                 startup_timeout: float = 120.0, grace: float = 10.0, record: bool = True,
                 tty: bool | None = None, router_listen: str | None = None,
                 secure: "bool | security.SecureStack" = False):
        self.cfg = cfg
        self.forever = forever
        self.run_dir = Path(cfg.out_dir) if cfg.out_dir else default_run_dir(cfg.scenario)
        self.cfg = cfg.with_(out_dir=str(self.run_dir))
        self.progress = Progress(progress or sys.stderr, tty=tty)
        self.startup_timeout, self.grace, self.record = startup_timeout, grace, record
        self._children = children
        self._overrides = overrides or {}
        self.router_listen = router_listen
        self.secure = secure      # True / a SecureStack: user/password auth + access control (Stack)

    def child_specs(self) -> list[ChildSpec]:
        if self._children is not None:
            return self._children
        configs = self.cfg.process_configs(str(self.run_dir.resolve()))
        for name, extra in faults.launcher_overrides(self.cfg.faults, self.run_dir.resolve()).items():
            configs[name] = {**configs[name], **extra}   # stats files; sim-only fault schedules (robot)
        for name, extra in self._overrides.items():
            configs[name] = {**configs[name], **extra}
        return [ChildSpec(name, conf) for name, conf in configs.items()]

    def run(self) -> RunResult:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        handler = logging.FileHandler(self.run_dir / "logs" / "launcher.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
        root = logging.getLogger("ballplate")
        root.addHandler(handler)
        old_level = root.level
        if root.getEffectiveLevel() > logging.INFO:
            root.setLevel(logging.INFO)
        try:
            return self._run()
        finally:
            root.removeHandler(handler)
            root.setLevel(old_level)
            handler.close()

    def _run(self) -> RunResult:
        (self.run_dir / "run.json").write_text(json.dumps(self.cfg.as_dict(), indent=2) + "\n")
        wall0 = time.monotonic()
        stack = Stack(self.run_dir, self.child_specs(), listen=self.router_listen, secure=self.secure)
        mon = Monitor()
        node: Node | None = None
        recorder: Recorder | None = None
        injector: faults.FaultInjector | None = None
        status, end_reason, end_time, error = "failed", "", None, None
        with _Signals() as sig:
            try:
                stack.open_router()
                node = Node("launcher", stack.bus_config(), logger=log).open()
                mon.attach(node)
                if self.record:
                    recorder = Recorder(self.run_dir, image_every=25 if self.forever else 10)
                    recorder.attach(node)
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
                if recorder is not None:
                    recorder.close()
                counters = mon.counters()
                if node is not None:
                    counters.setdefault("launcher", {})["subscriptions"] = faults.node_subscriptions(node)
                    node.close()
                stack.close_router()
        if self.forever and status == "interrupted":
            status = "stopped"
        counters = faults.merge_counters(counters, self.run_dir, injector)
        fault_records = None
        if injector is not None and injector.active:
            fault_records, status, end_reason = injector.finish(self.run_dir, end_time, status, end_reason,
                                                                self.cfg.as_dict())
        figs: list[Path] = []
        try:
            figs = figures.run_figures(self.run_dir, self.cfg.as_dict(), end_time=end_time)
        except Exception as exc:  # figures are a convenience: a failure is reported, the records stand
            log.exception("figures failed")
            mon.events.append({"t": None, "kind": "figures_failed", "detail": str(exc)})
        sc = SCENARIOS[self.cfg.scenario]
        usage = resource.getrusage(resource.RUSAGE_SELF)
        extra: dict[str, Any] = {"wall_time": time.monotonic() - wall0,
                                 "launcher_cpu_time": usage.ru_utime + usage.ru_stime,
                                 "figures": [f.name for f in figs],
                                 "recording": recorder.stats() if recorder is not None else None}
        if error:
            extra["error"] = error
        if fault_records is not None:
            extra["faults"] = fault_records
        rep = report.write_report(self.run_dir, self.cfg.as_dict(), status=status, end_reason=end_reason,
                                  end_time=end_time, counters=counters, events=mon.events,
                                  processes=stack.describe(), extra=extra, paper=sc.paper or None)
        code = {"completed": EXIT_OK, "stopped": EXIT_OK, "safe-stop": EXIT_OK,
                "interrupted": EXIT_INTERRUPTED}.get(status, EXIT_FAILED)
        return RunResult(self.run_dir, code, status, end_reason, rep, figs, error)

    def _check_lifecycle(self, mon: Monitor, stack: Stack) -> None:
        bad = mon.lifecycle_error()
        if bad is not None:
            name = "robot" if bad.node not in stack.children else bad.node
            child = stack.children.get(name)
            raise LaunchError(name, f"lifecycle error: {bad.detail or 'no detail'}",
                              child.log_path if child else None, child.tail() if child else "")

    def _watch(self, stack: Stack, mon: Monitor, sig: _Signals,
               injector: "faults.FaultInjector | None" = None) -> tuple[str, str, float | None]:
        """Until the run is over: (status, end reason, end time on the bus clock or None)."""
        while True:
            if sig.stop.is_set():
                return "interrupted", f"{sig.received}", None
            dead = [c for c in stack.exited() if injector is None or not injector.expected_dead(c)]
            if dead:
                raise stack.failure(dead[0], "during the run")
            self._check_lifecycle(mon, stack)
            if mon.off_plate_at is not None and not self.forever:
                t = mon.off_plate_at - (mon.first_stamp or 0.0)
                return "failed", f"the ball left the plate at t={t:.2f} s", mon.off_plate_at
            if not self.forever:
                if self.cfg.end_on_done and mon.done_at is not None:
                    return "completed", f"high level done at t={mon.done_at - (mon.first_stamp or 0):.2f} s", mon.done_at
                end = injector.end_rule(mon) if injector is not None else None
                if end is not None:           # a fault run over by the rules of ballplate.faults
                    return end
                if mon.elapsed >= self.cfg.duration:
                    t_end = (mon.first_stamp or 0.0) + self.cfg.duration
                    reason = ("duration reached" if not self.cfg.end_on_done
                              else f"duration cap of {self.cfg.duration:g} s reached before done")
                    return "completed", reason, t_end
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
    if "final_position_error" in m:
        lines.append(f"  final position error   {_mm(m.get('final_position_error'))}")
    if m.get("final_orientation_error") is not None:
        ref = f"   (paper: {paper['orientation_error']:.2f} rad)" if "orientation_error" in paper else ""
        lines.append(f"  final orientation d_r  {m['final_orientation_error']:.3f} rad{ref}")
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
