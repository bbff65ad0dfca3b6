"""The processes of one stack: the router (zenoh-python in router mode on a free loopback port) and one OS
process per service (``python -m ballplate.cli service NAME --config FILE``), each in its own process group and
with ``PR_SET_PDEATHSIG``, started, watched and stopped in order."""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import zenoh


from . import security
from ballplate_common.config import config_to_dict
from ballplate_runtime.bus import BusConfig, open_router

log = logging.getLogger("ballplate.launcher")


START_ORDER = ("servo", "high-level", "robot")   # participants first; the robot (clock master) waits for them
STOP_ORDER_LOCKSTEP = ("robot", "high-level", "servo")   # freeze the simulated world first: records end with the run
STOP_ORDER_REALTIME = ("high-level", "servo", "robot")   # controller, then the servo levels the plate, then the driver

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130
# never inherited: per identity only (the usrpwd pair is no longer used, but must not leak into a child either)
_CREDENTIALS = ("BALLPLATE_ZENOH_USER", "BALLPLATE_ZENOH_PASSWORD", *security.TLS_ENV)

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


IN_PROCESS_ROUTER_LEASE = 10.0
"""s, the lease the launcher's own router announces (Zenoh's default). It shares the launcher's Python (GIL,
recorder, monitor): a short lease turns a launcher starved by a loaded machine into a "lost router" in every
client (seen at load 17 with 0.4 s). A router that dies closes its TCP links, which clients see in
milliseconds whatever the lease; a *silent* router is a fault only of the standalone router process
(``kill:router`` / ``stall:router``), which announces :data:`ballplate_runtime.bus.ROUTER_LEASE`."""


def open_loopback_router(attempts: int = 5, config_file: str | None = None, proto: str = "tcp"
                         ) -> tuple[zenoh.Session, str]:
    """A router on a free loopback port (retried: the port may be taken between probing and listening).
    ``config_file``: a Zenoh config (e.g. the secured one of :func:`ballplate.security.write_secure_config`);
    ``proto``: ``tls`` for a secured one."""
    last: Exception | None = None
    for _ in range(attempts):
        endpoint = f"{proto}/127.0.0.1:{free_port()}"
        try:
            return open_router([endpoint], config_file, lease=IN_PROCESS_ROUTER_LEASE), endpoint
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
    """One process of the stack. ``config``: its typed config (the process's ``Config``: what the launcher
    builds, :mod:`ballplate.processes`) or a plain JSON object (a test's stand-in process). ``node``: the bus
    node name whose ``alive/<node>`` token says it is up. ``argv``: the command (default
    ``python -m ballplate.cli service NAME --config FILE``)."""

    name: str
    config: Any
    node: str | None = None
    argv: list[str] | None = None
    prefix: list[str] | None = None   # put before the command, e.g. to run it in a network namespace (netns_run)

    def config_json(self) -> dict[str, Any]:
        """The JSON object the process reads (every field of a typed config)."""
        return self.config if isinstance(self.config, dict) else config_to_dict(self.config)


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
        self.exit_expected = False             # its exit is planned (a fault kills it): not a failure of the run

    def start(self) -> None:
        self.config_path.write_text(json.dumps(self.spec.config_json(), indent=2) + "\n")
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
                 listen: str | None = None, secure: "bool | security.SecureStack" = False,
                 router_process: bool = False):
        self.run_dir = Path(run_dir)
        self._listen = listen   # router endpoint, e.g. tcp/0.0.0.0:7447 (default: a free loopback port)
        # access control (issue #6): True generates <run_dir>/secure/ (ballplate.security); a SecureStack is used
        # as given (e.g. with extra identities). Each child then authenticates as its node name, by mutual TLS:
        # a secured router listens on tls/ only (a tcp/ ``listen`` is taken as its tls/ equivalent).
        self._secure_opt = secure
        self.secure: security.SecureStack | None = secure if isinstance(secure, security.SecureStack) else None
        (self.run_dir / "config").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self._extra_env = dict(env or {})
        self.children: dict[str, ChildProcess] = {}
        self._specs = list(children)
        self.router: zenoh.Session | None = None
        self.endpoint: str | None = None
        # the router as its own process (``ballplate service router``, as compose runs it), e.g. for router
        # faults; children["router"], stopped after every other process
        self.router_process = router_process

    def open_router(self) -> str:
        if self._secure_opt is True and self.secure is None:
            self.secure = security.write_secure_config(self.run_dir / "secure")
        zconf = str(self.secure.router_config_file) if self.secure is not None else None
        if self.secure is not None and self._listen and self._listen.startswith("tcp/"):
            self._listen = "tls/" + self._listen[len("tcp/"):]
        if self.router_process:
            return self._start_router_process(zconf)
        if self._listen:
            self.router = open_router([self._listen], zconf, lease=IN_PROCESS_ROUTER_LEASE)
            self.endpoint = self._listen.replace("/0.0.0.0:", "/127.0.0.1:")
        else:
            self.router, self.endpoint = open_loopback_router(config_file=zconf,
                                                              proto="tls" if self.secure is not None else "tcp")
        log.info("router listening on %s%s", self.endpoint, " (secured)" if self.secure is not None else "")
        return self.endpoint

    def _start_router_process(self, zconf: str | None) -> str:
        listen = self._listen or f"{'tls' if self.secure is not None else 'tcp'}/127.0.0.1:{free_port()}"
        conf: dict[str, Any] = {"listen": [listen]}
        if zconf:
            conf["zenoh_config"] = zconf
        self.endpoint = listen.replace("/0.0.0.0:", "/127.0.0.1:")
        child = ChildProcess(ChildSpec("router", conf, node="router"), self.run_dir, self.child_env(None))
        self.children["router"] = child
        child.start()
        if not self.wait_router_port(child, 30.0):
            raise LaunchError("router", f"not listening on {self.endpoint} after 30 s", child.log_path, child.tail())
        log.info("router process listening on %s%s", self.endpoint, " (secured)" if self.secure is not None else "")
        return self.endpoint

    def wait_router_port(self, child: ChildProcess, timeout: float) -> bool:
        """Until the router process accepts TCP connections on the stack's endpoint (False: it exited or
        ``timeout`` s passed)."""
        assert self.endpoint
        host, _, port = self.endpoint.split("/", 1)[1].rpartition(":")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and child.running:
            try:
                with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
                    return True
            except OSError:
                time.sleep(0.05)
        return False

    def bus_config(self, identity: str = "launcher") -> BusConfig:
        """The launcher's own bus settings: ``identity``'s certificate on a secured stack, none otherwise."""
        assert self.endpoint, "open_router() first"
        tls = self.secure.tls(identity) if self.secure is not None else {}
        cfg = BusConfig.from_env(connect=[self.endpoint], **tls)
        cfg.username = cfg.password = None
        if self.secure is None:
            cfg.tls_ca = cfg.tls_cert = cfg.tls_key = None
        return cfg

    def child_env(self, spec: ChildSpec | None) -> dict[str, str]:
        """A child's environment: the router's endpoint and, on a secured stack, the paths of its node's
        certificate and key only (the router process, ``spec`` None or named router, reads its config file)."""
        env = {k: v for k, v in os.environ.items() if k not in _CREDENTIALS}
        env.update({"BALLPLATE_ZENOH_CONNECT": self.endpoint or "", "PYTHONUNBUFFERED": "1"})
        env.update(self._extra_env)
        if self.secure is not None and spec is not None and spec.name != "router":
            node = spec.node or spec.name
            try:
                env.update(self.secure.env(node))
            except KeyError:
                raise LaunchError(spec.name, f"secured stack: no identity {node!r} "
                                             f"(known: {', '.join(sorted(self.secure.names))})") from None
        return env

    def spawn(self) -> None:
        assert self.endpoint, "open_router() first"
        order = {n: i for i, n in enumerate(START_ORDER)}
        for spec in sorted(self._specs, key=lambda s: order.get(s.name, -1)):
            if spec.name in self.children:      # the router process, started by open_router()
                continue
            child = ChildProcess(spec, self.run_dir, self.child_env(spec))
            self.children[spec.name] = child
            child.start()

    def exited(self) -> list[ChildProcess]:
        return [c for c in self.children.values() if c.popen is not None and c.returncode is not None]

    def expect_exit(self, name: str) -> None:
        """Child ``name`` is about to be ended on purpose (a fault): its exit is not a failure of the run."""
        self.children[name].exit_expected = True

    def restart(self, name: str) -> ChildProcess:
        """Child ``name`` started again from its spec, as a new process in the old one's place (a restart
        fault, after the old one was killed)."""
        old = self.children[name]
        new = ChildProcess(old.spec, self.run_dir, self.child_env(old.spec))
        self.children[name] = new
        new.start()
        return new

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
            try:   # a SIGSTOPped process (a stalled router: ballplate.lab.faults) handles its SIGTERM once continued
                assert child.popen is not None
                child.popen.send_signal(signal.SIGCONT)
            except (ProcessLookupError, AssertionError):
                pass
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
