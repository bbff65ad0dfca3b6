"""The star of network namespaces (:class:`Topology`): one namespace per process, a veth pair with its own
/24 from the hub to every leaf, IPv6 off, a private ``/dev/shm`` per namespace, and running processes inside;
teardown that always deletes everything it created. Its loss and delay methods come from
:class:`~.conditions.LinkConditions`."""
from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from .conditions import LinkConditions, ProxyHandle, Rule
from .host import NetnsError, _run, _stop_proc, in_netns, system_path

log = logging.getLogger("ballplate.lab.netns")

DEFAULT_NAMES = ("router", "robot", "servo", "highlevel")
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,30}$")


@dataclass(frozen=True)
class Link:
    """The veth pair between the hub and ``leaf``: ``hub_if``/``hub_ip`` in the hub, ``leaf_if``/``leaf_ip``
    in the leaf, subnet ``<base>.<index>.0/24``."""

    leaf: str
    index: int
    hub_if: str
    leaf_if: str
    hub_ip: str
    leaf_ip: str
    prefixlen: int = 24


_LIVE: "weakref.WeakSet[Topology]" = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # last resort if a caller forgot close(); fixtures/with-blocks do it first
    for t in list(_LIVE):
        with contextlib.suppress(Exception):
            t.close()


# ------------------------------------------------------------------ topology
class Topology(LinkConditions):
    """A star of network namespaces around ``hub`` (default: ``"router"`` if named, else the first name).

    ``names``: logical names (lower case, ``[a-z0-9_-]``); namespace ``<prefix>-<name>`` is created for each.
    ``prefix``: unique per run by default (``bpn<pid><random>``), so concurrent runs never collide.
    ``subnet``: the first two octets of the private /24s, one per link (``<subnet>.<i>.0/24``, i = 1, 2, ...).
    ``segment_offload``: keep veth's TSO/GSO. By default it is turned off (``gso_max_segs 1``) so that every
    packet on a link is one MTU-sized frame, as on a wire: with offload a TCP sender hands ~64 KB
    "packets" to the veth and a loss rule would drop 64 KB at a time (measured: a 20 MB stream crossed as
    324 packets with offload, 14 269 without). The price is CPU per frame: on this 2-vCPU VM a TCP stream
    between two namespaces does ~33 MB/s at ``mtu=1500`` without offload, ~115 MB/s at ``mtu=9000``
    (jumbo frames, as on a GigE Vision camera link) and ~690 MB/s with offload.
    ``mtu``: of every link (both veth ends).
    ``private_shm``: processes started by :meth:`spawn` get their namespace's own ``/dev/shm`` (a directory
    ``/dev/shm/<ns>.shm`` bind-mounted there). Zenoh 1.x moves payloads of 3 KB and more through POSIX shared memory when both
    ends can open the same segment (``transport/shared_memory/transport_optimization``): with the host's
    /dev/shm shared by all namespaces, images would silently bypass the links, their loss and their delay
    (measured: 2000 x 4 KB round trips put 48 KB on the wire). Zenoh's handshake finds the segment
    unreadable and falls back to the network, as between real hosts.
    Use it as a context manager, or call :meth:`up` and :meth:`close` (which is idempotent and always
    deletes everything it created, even after a partial :meth:`up`).
    """

    def __init__(self, names: Iterable[str] = DEFAULT_NAMES, prefix: str | None = None, hub: str | None = None,
                 subnet: str = "10.201", segment_offload: bool = False, private_shm: bool = True,
                 mtu: int = 1500):
        self.names = list(names)
        if not 576 <= mtu <= 65535:
            raise ValueError(f"mtu must be in [576, 65535], got {mtu}")
        self.mtu = mtu
        self.segment_offload = segment_offload
        self.private_shm = private_shm
        if len(set(self.names)) != len(self.names) or len(self.names) < 2:
            raise ValueError(f"need at least two distinct names, got {self.names}")
        for n in self.names:
            if not _NAME_RE.match(n):
                raise ValueError(f"bad namespace name {n!r} (lower case letters, digits, '-', '_')")
        self.hub = hub or ("router" if "router" in self.names else self.names[0])
        if self.hub not in self.names:
            raise ValueError(f"hub {self.hub!r} is not one of {self.names}")
        if not re.match(r"^\d{1,3}\.\d{1,3}$", subnet):
            raise ValueError(f"subnet must be two octets like '10.201', not {subnet!r}")
        if len(self.names) > 255:
            raise ValueError("at most 254 leaves")
        self.prefix = prefix or f"bpn{os.getpid()}{secrets.token_hex(2)}"
        self.subnet = subnet
        self.links: dict[str, Link] = {}
        leaves = [n for n in self.names if n != self.hub]
        for i, leaf in enumerate(leaves, start=1):
            self.links[leaf] = Link(leaf=leaf, index=i, hub_if=f"v{i}-{leaf}"[:15], leaf_if="eth0",
                                    hub_ip=f"{subnet}.{i}.1", leaf_ip=f"{subnet}.{i}.2")
        self._created: list[str] = []
        self._procs: list[subprocess.Popen] = []
        self._nft_ready: set[str] = set()
        self._rule_seq = 0
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._shm_dirs: list[Path] = []
        self._rules: list[Rule] = []
        self._proxies: list[ProxyHandle] = []
        self._closed = False

    # -------------------------------------------------------------- naming / addresses
    def ns(self, name: str) -> str:
        """The real namespace name of logical ``name`` (for ``ip netns exec``)."""
        if name not in self.names:
            raise KeyError(f"{name!r} is not in this topology ({', '.join(self.names)})")
        return f"{self.prefix}-{name}"

    def link(self, name: str) -> Link:
        if name == self.hub:
            raise KeyError(f"{name!r} is the hub; links are named by their leaf")
        return self.links[name]

    def addr(self, name: str, peer: str | None = None) -> str:
        """``name``'s address. For the hub, give ``peer``: the hub's address on the link to ``peer``
        (the address ``peer`` reaches it at). From the hub, ``addr(leaf)`` is the leaf's address."""
        if name == self.hub:
            if peer is None or peer == self.hub:
                return "127.0.0.1"
            return self.link(peer).hub_ip
        self.ns(name)
        return self.links[name].leaf_ip

    def router_addr(self, name: str, port: int = 7447) -> str:
        """``HOST:PORT`` of a server listening on all addresses in the hub, as seen from ``name``."""
        return f"{self.addr(self.hub, peer=name)}:{port}"

    def endpoint(self, name: str, port: int = 7447, proto: str = "tcp") -> str:
        """The Zenoh endpoint of the router (listening on 0.0.0.0 in the hub) as seen from ``name``
        (``tcp/127.0.0.1:port`` from the hub itself)."""
        return f"{proto}/{self.router_addr(name, port)}"

    def bus_env(self, name: str, port: int = 7447, **extra: str) -> dict[str, str]:
        """Environment for a ballplate process in ``name``: ``BALLPLATE_ZENOH_CONNECT`` points at the router."""
        return {"BALLPLATE_ZENOH_CONNECT": self.endpoint(name, port), **extra}

    # -------------------------------------------------------------- lifecycle
    def __enter__(self) -> "Topology":
        self.up()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def up(self) -> "Topology":
        if self._closed:
            raise NetnsError("this topology was closed; make a new one")
        if self._created:
            return self
        _LIVE.add(self)
        try:
            for n in self.names:
                ns = self.ns(n)
                _run(["ip", "netns", "add", ns])
                self._created.append(ns)
                _run(["ip", "-n", ns, "link", "set", "lo", "up"])
                self._sysctl(n, "net/ipv6/conf/all/disable_ipv6", "1", check=False)
                self._sysctl(n, "net/ipv6/conf/default/disable_ipv6", "1", check=False)
            hub = self.ns(self.hub)
            self._sysctl(self.hub, "net/ipv4/ip_forward", "1")
            for leaf, lk in self.links.items():
                ns = self.ns(leaf)
                _run(["ip", "-n", hub, "link", "add", lk.hub_if, "type", "veth", "peer", "name", lk.leaf_if,
                      "netns", ns])
                _run(["ip", "-n", hub, "addr", "add", f"{lk.hub_ip}/{lk.prefixlen}", "dev", lk.hub_if])
                _run(["ip", "-n", ns, "addr", "add", f"{lk.leaf_ip}/{lk.prefixlen}", "dev", lk.leaf_if])
                if self.mtu != 1500:
                    _run(["ip", "-n", hub, "link", "set", "dev", lk.hub_if, "mtu", str(self.mtu)])
                    _run(["ip", "-n", ns, "link", "set", "dev", lk.leaf_if, "mtu", str(self.mtu)])
                if not self.segment_offload:
                    _run(["ip", "-n", hub, "link", "set", "dev", lk.hub_if, "gso_max_segs", "1"])
                    _run(["ip", "-n", ns, "link", "set", "dev", lk.leaf_if, "gso_max_segs", "1"])
                _run(["ip", "-n", hub, "link", "set", lk.hub_if, "up"])
                _run(["ip", "-n", ns, "link", "set", lk.leaf_if, "up"])
                _run(["ip", "-n", ns, "route", "add", "default", "via", lk.hub_ip])
        except BaseException:
            self.close()
            raise
        log.info("topology %s up: hub %s, leaves %s", self.prefix, self.hub,
                 ", ".join(f"{l}={k.leaf_ip}" for l, k in self.links.items()))
        return self

    def close(self) -> None:
        """Stop every process started here (and any left in the namespaces), delete the namespaces."""
        if self._closed:
            return
        self._closed = True
        for p in reversed(self._procs):
            with contextlib.suppress(Exception):
                _stop_proc(p, 5.0)
        for ns in [n for n in self._created if os.path.exists(f"/run/netns/{n}")]:
            # anything still inside one of *our* namespaces was started by us (a grandchild): kill by pid
            pids = _run(["ip", "netns", "pids", ns], check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError, PermissionError):
                    os.kill(int(pid), signal.SIGKILL)
        errors = []
        for ns in reversed(self._created):
            if not os.path.exists(f"/run/netns/{ns}"):   # already gone (netns.cleanup)
                continue
            r = _run(["ip", "netns", "del", ns], check=False)
            if r.returncode != 0:
                errors.append(f"{ns}: {r.stderr.strip()}")
        self._created.clear()
        for d in self._shm_dirs:
            shutil.rmtree(d, ignore_errors=True)
        self._shm_dirs.clear()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        _LIVE.discard(self)
        if errors:
            raise NetnsError("could not delete namespaces: " + "; ".join(errors))

    @property
    def tmpdir(self) -> Path:
        """A scratch directory removed by :meth:`close` (router configs etc.)."""
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix=f"{self.prefix}-")
        return Path(self._tmp.name)

    # -------------------------------------------------------------- running things
    def command(self, name: str, argv: Sequence[str]) -> list[str]:
        """``argv`` wrapped to run in namespace ``name`` exactly as :meth:`spawn` runs it (own /dev/shm), for
        callers that start processes themselves (``subprocess.Popen(topo.command("robot", argv), ...)``,
        e.g. a launcher's child specs). Processes started this way are not stopped by :meth:`close`
        individually, but anything still inside the namespaces is SIGKILLed there."""
        return self._argv(name, argv, private_shm=True)

    def describe(self) -> dict[str, Any]:
        """A JSON-able record of the topology and its impairments (for a run's report)."""
        return {
            "prefix": self.prefix, "hub": self.hub, "mtu": self.mtu, "segment_offload": self.segment_offload,
            "private_shm": self.private_shm,
            "links": {l: {"hub_if": k.hub_if, "hub_ip": k.hub_ip, "leaf_ip": k.leaf_ip} for l, k in self.links.items()},
            "loss": [{"ns": r.ns, "percent": r.percent, "match": r.match} for r in self._rules
                     if r.percent is not None and r.handles],
            "delay_proxies": [{"ns": p.ns, "listen": f"{p.listen_host}:{p.listen_port}", "target": p.target,
                               "delay_ms": p.delay_ms} for p in self._proxies if p.proc.poll() is None],
        }

    def _argv(self, name: str, argv: Sequence[str], private_shm: bool = False) -> list[str]:
        cmd = ["ip", "netns", "exec", self.ns(name)]
        if private_shm and self.private_shm:
            # `ip netns exec` runs the command in its own (slave) mount namespace: bind this namespace's own
            # /dev/shm there, then exec the command (same pid). Processes of one namespace share it, others
            # do not, as on separate hosts.
            cmd += ["sh", "-c", 'mount --bind "$0" /dev/shm && exec "$@"', str(self.shm_dir(name))]
        return cmd + [str(a) for a in argv]

    def shm_dir(self, name: str) -> Path:
        """The host directory mounted at /dev/shm for processes spawned in ``name``: ``/dev/shm/<ns>`` (on
        the host's tmpfs, so shared memory stays in RAM), removed by :meth:`close`."""
        self.ns(name)
        base = Path("/dev/shm")
        d = (base if base.is_dir() else self.tmpdir) / f"{self.ns(name)}.shm"
        if not d.exists():
            d.mkdir()
            d.chmod(0o1777)
            self._shm_dirs.append(d)
        return d

    @staticmethod
    def _env(env: dict[str, str] | None, replace: bool) -> dict[str, str]:
        base = {} if replace else dict(os.environ)
        base.update(env or {})
        base["PATH"] = system_path(base.get("PATH", ""))   # `ip netns exec` finds nft, sh, mount on it
        return base

    def run(self, name: str, argv: Sequence[str], *, env: dict[str, str] | None = None, env_replace: bool = False,
            check: bool = True, timeout: float = 60.0, input: str | None = None) -> subprocess.CompletedProcess:
        """Run ``argv`` in namespace ``name`` to completion (text output captured)."""
        p = subprocess.run(self._argv(name, argv), env=self._env(env, env_replace), input=input,
                           capture_output=True, text=True, timeout=timeout)
        if check and p.returncode != 0:
            raise NetnsError(f"[{name}] {' '.join(map(str, argv))} failed ({p.returncode}): "
                             f"{p.stderr.strip() or p.stdout.strip()}")
        return p

    def spawn(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None, stdout: Any = None,
              stderr: Any = None, *, env_replace: bool = False, **popen_kw: Any) -> subprocess.Popen:
        """Start ``argv`` in namespace ``name``; returns the Popen (its pid is the command's own: ``ip netns
        exec`` execs it, so signals reach it directly). ``env`` is added to this process's environment
        (``env_replace=True``: used alone). :meth:`close` stops it (SIGTERM, then SIGKILL)."""
        if self._closed or not self._created:
            raise NetnsError("topology is not up")
        p = subprocess.Popen(self._argv(name, argv, private_shm=True), env=self._env(env, env_replace), stdout=stdout,
                             stderr=stderr, **popen_kw)
        self._procs.append(p)
        return p

    def python(self, name: str, args: Sequence[str], env: dict[str, str] | None = None, **kw: Any) -> subprocess.Popen:
        """:meth:`spawn` this interpreter (``sys.executable``) with ``args``."""
        return self.spawn(name, [sys.executable, *args], env, **kw)

    def socket(self, name: str, family: int = socket.AF_INET, type: int = socket.SOCK_STREAM) -> socket.socket:
        """A socket created inside namespace ``name``, usable from this process."""
        return in_netns(self.ns(name), lambda: socket.socket(family, type))

    def wait_tcp(self, name: str, host: str, port: int, timeout: float = 20.0,
                 proc: subprocess.Popen | None = None) -> None:
        """Wait until a TCP connect from namespace ``name`` to ``host:port`` succeeds (fails early if ``proc``
        exits)."""
        deadline = time.monotonic() + timeout
        last: Exception | None = None
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise NetnsError(f"process exited ({proc.returncode}) before {host}:{port} was reachable "
                                 f"from {name}")
            s = self.socket(name)
            try:
                s.settimeout(1.0)
                s.connect((host, port))
                return
            except OSError as exc:
                last = exc
                time.sleep(0.05)
            finally:
                s.close()
        raise NetnsError(f"{host}:{port} not reachable from {name} within {timeout} s: {last}")

    def _sysctl(self, name: str, key: str, value: str, check: bool = True) -> None:
        # /proc/sys/net is per network namespace: write it from inside
        self.run(name, ["sh", "-c", f"echo {value} > /proc/sys/{key}"], check=check)

    # -------------------------------------------------------------- services
    def start_router(self, name: str | None = None, port: int = 7447, *, zenoh_config: str | None = None,
                     log_file: Any = None, timeout: float = 30.0) -> subprocess.Popen:
        """``ballplate service router`` in ``name`` (default: the hub), listening on ``tcp/0.0.0.0:port``;
        returns once it accepts TCP connections."""
        name = name or self.hub
        cfg: dict[str, Any] = {"listen": [f"tcp/0.0.0.0:{port}"]}
        if zenoh_config:
            cfg["zenoh_config"] = zenoh_config
        path = self.tmpdir / f"router-{name}-{port}.json"
        path.write_text(json.dumps(cfg))
        p = self.python(name, ["-m", "ballplate.cli", "service", "router", "--config", str(path)],
                        stdout=log_file, stderr=subprocess.STDOUT if log_file is not None else None)
        self.wait_tcp(name, "127.0.0.1", port, timeout, proc=p)
        return p
