"""The transport edge: Zenoh sessions, typed publishers and subscribers, liveliness, rejection counting.

Every process of the stack (robot driver, servo, high-level, launcher's recorder) is a :class:`Node`.
Subscribers decode and validate in Zenoh's receive thread; valid messages go into the node's single
event queue in arrival order (so the service's main loop is single-threaded and sees messages in the
order the transport delivered them); invalid ones are counted per key and logged (rate-limited), and
never reach service code. What does not depend on Zenoh (the queue, the decoding and counting, the router
state) is :class:`NodeBase`, shared with the in-memory bus of the unit tests (``memory_bus.MemoryNode``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Protocol

import zenoh

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_common.config import ConfigError  # noqa: F401  (a bad bus section; re-exported)
from ballplate_runtime import logs
from ballplate_runtime.signals import stop_on_signals  # noqa: F401  (service_node's; re-exported)

log = logging.getLogger("ballplate_runtime.bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_LEASE = 2.0
"""s, the Zenoh link lease a session announces (Zenoh's default: 10 s). A peer that hears nothing from it for
that long closes the link: a client's silence is noticed by its router within the client's lease, a router's
silence (partition, SIGSTOP) by its clients within the *router's* lease. A process whose Python holds the GIL
starves Zenoh's threads (callbacks run in them), and this machine runs at load 20 on 2 cores at times: 0.3 s
leases then expired in healthy runs (measured), so Python-hosted sessions announce 2 s."""
ROUTER_LEASE = 0.3
"""s, the lease of a router in its own process (``ballplate service router``: no Python in its data path): its
clients notice it gone within 0.3 s (measured 0.30-0.40 s after SIGSTOP); keep-alives every 75 ms."""
ROUTER = "router"
"""Event.key_name of the node's own router events (msg True: connected, False: lost), see Node.router_ok."""


def bus_from_dict(data: dict[str, Any] | None) -> "BusConfig":
    """A process config's ``bus`` section: the environment's settings (:meth:`BusConfig.from_env`) with the
    section's entries on top; ConfigError (one line) for a section that is not an object or names an unknown key."""
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"bus: expected an object, got {type(data).__name__}")
    return BusConfig.from_env(**dict(data or {}))


@dataclass
class BusConfig:
    """How a node reaches the bus. Environment: BALLPLATE_ZENOH_CONNECT (comma-separated endpoints),
    BALLPLATE_NAMESPACE, BALLPLATE_ZENOH_TLS_CA / _CERT / _KEY (mutual TLS: the CA's certificate, this
    node's certificate and key, PEM files; ``ballplate secure init``). No secret is read from the environment:
    ``username`` / ``password`` (Zenoh usrpwd auth) can be set only in a config file."""

    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    mode: str = "client"
    namespace: str = "ballplate"
    username: str | None = None
    password: str | None = None
    tls_ca: str | None = None               # PEM file: the CA the router's certificate must chain to
    tls_cert: str | None = None             # PEM file: this node's certificate (mutual TLS: its identity)
    tls_key: str | None = None              # PEM file: its private key
    listen: list[str] = field(default_factory=list)
    lease: float = DEFAULT_LEASE            # s, link lease (see DEFAULT_LEASE); the router's sets the detection
    connect_timeout: float = 20.0           # s to wait for a router at start-up before giving up (naming it)
    reconnect_period: float = 0.2           # s, first retry period after losing the router (doubles, <= 1 s)

    def validate(self) -> "BusConfig":
        """Type- and range-check every field (ConfigError, one line): a bad ``bus`` section is the user's."""
        def endpoints(name: str, v: Any) -> None:
            if not isinstance(v, list) or not all(isinstance(e, str) and "/" in e for e in v):
                raise ConfigError(f"bus.{name}: expected a list of endpoints like {DEFAULT_ENDPOINT!r}, got {v!r}")
        endpoints("connect", self.connect)
        endpoints("listen", self.listen)
        if self.mode not in ("client", "peer"):
            raise ConfigError(f"bus.mode: expected 'client' or 'peer', got {self.mode!r}")
        if not self.connect and not self.listen:
            raise ConfigError("bus: neither connect nor listen endpoints")
        if not isinstance(self.namespace, str) or not self.namespace or any(c in self.namespace for c in "*$?#"):
            raise ConfigError(f"bus.namespace: expected a key prefix like 'ballplate', got {self.namespace!r}")
        for name in ("username", "password", "tls_ca", "tls_cert", "tls_key"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                raise ConfigError(f"bus.{name}: expected a string, got {type(v).__name__}")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("bus: tls_cert and tls_key go together (a certificate and its private key)")
        if self.tls_cert is not None and self.tls_ca is None:
            raise ConfigError("bus: tls_cert needs tls_ca (the CA that signed the router's certificate)")
        tls_eps = [e for e in self.connect + self.listen if e.startswith("tls/")]
        if tls_eps and self.tls_ca is None:
            raise ConfigError(f"bus: endpoint {tls_eps[0]} needs tls_ca (BALLPLATE_ZENOH_TLS_CA)")
        for name, lo, hi in (("lease", 0.05, 60.0), ("connect_timeout", 0.0, 3600.0), ("reconnect_period", 0.01, 60.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):
                raise ConfigError(f"bus.{name}: expected a number of seconds in [{lo:g}, {hi:g}], got {v!r}")
        return self

    @classmethod
    def from_env(cls, **overrides: Any) -> "BusConfig":
        cfg = cls()
        if v := os.environ.get("BALLPLATE_ZENOH_CONNECT"):
            cfg.connect = [e.strip() for e in v.split(",") if e.strip()]
        if v := os.environ.get("BALLPLATE_NAMESPACE"):
            cfg.namespace = v
        for name in ("tls_ca", "tls_cert", "tls_key"):
            if v := os.environ.get(f"BALLPLATE_ZENOH_{name.upper()}"):
                setattr(cfg, name, v)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"bus: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        for k, v in overrides.items():
            if v is not None:
                setattr(cfg, k, v)
        return cfg.validate()

    def zenoh_config(self) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            c.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.listen:
            c.insert_json5("listen/endpoints", json.dumps(self.listen))
        # Loopback / compose deployments name the router explicitly: no multicast scouting.
        c.insert_json5("scouting/multicast/enabled", "false")
        if self.username is not None:
            c.insert_json5("transport/auth/usrpwd/user", json.dumps(self.username))
            c.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password or ""))
        if self.tls_ca is not None:
            # tls/ endpoints: the router's certificate must chain to tls_ca and name the host dialled; with a
            # certificate of its own the node authenticates too (mutual TLS: the router's ACL subject)
            tls: dict[str, Any] = {"root_ca_certificate": self.tls_ca, "verify_name_on_connect": True}
            if self.tls_cert is not None:
                tls.update(connect_certificate=self.tls_cert, connect_private_key=self.tls_key, enable_mtls=True)
            c.insert_json5("transport/link/tls", json.dumps(tls))
        c.insert_json5("transport/link/tx/lease", str(int(round(self.lease * 1000))))
        # a lost router is reconnected by Zenoh itself (subscriptions and tokens are declared again)
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": int(self.reconnect_period * 1000),
                                                    "period_max_ms": max(1000, int(self.reconnect_period * 1000)),
                                                    "period_increase_factor": 2.0}))
        return c


class Rejections:
    """Counts rejected messages per key and logs them without flooding the log."""

    def __init__(self, logger: logging.Logger):
        self.by_key: Counter[str] = Counter()
        self._log = logger
        self._lock = threading.Lock()

    def add(self, key: str, reason: str) -> None:
        with self._lock:
            self.by_key[key] += 1
            n = self.by_key[key]
        if n <= 5 or n % 1000 == 0:
            self._log.warning("rejected message #%d on %s: %s", n, key, reason)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.by_key.values())

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self.by_key)


@dataclass(frozen=True)
class Event:
    """A validated message as the main loop sees it."""

    key_name: str      # KeySpec.name
    key: str           # the concrete key expression it arrived on
    msg: Any           # a messages.Message, or for liveliness events a bool (True: appeared)


def _in_order(callback: Callable[[Any], None]) -> "zenoh.handlers.Callback":
    """Run ``callback`` in Zenoh's receive thread. zenoh-python's default (``indirect=True``) gives every
    subscriber its own Python thread, so samples of *different* keys from one session reach the event queue
    in any order (a lockstep tick could overtake the images published before it). Callbacks here only
    decode and enqueue, so running them in the network thread is cheap and keeps the transport's order."""
    return zenoh.handlers.Callback(callback, indirect=False)


class RawPublisher(Protocol):
    """What a :class:`TypedPublisher` writes to: a Zenoh publisher, or the memory bus's."""

    def put(self, payload: bytes) -> None: ...


class TypedPublisher:
    def __init__(self, pub: RawPublisher, spec: keys.KeySpec):
        self._pub, self.spec = pub, spec

    def put(self, msg: msgs.Message) -> None:
        assert isinstance(msg, self.spec.schema), f"{self.spec.name} carries {self.spec.schema}, not {type(msg)}"
        self._pub.put(msgs.encode(msg))


class NodeBase:
    """What a node is whatever carries its messages: its name and namespace, the event queue, the decoding,
    size limits and rejection counting of what arrives, and the router's state (lost / back) with its
    listeners. :class:`Node` carries it over Zenoh, ``memory_bus.MemoryNode`` in memory."""

    def __init__(self, name: str, namespace: str, logger: logging.Logger | None = None):
        self.name = name
        self.ns = namespace
        self.log = logger or logging.getLogger(f"ballplate.{name}")
        self.rejections = Rejections(self.log)
        self.events: "queue.Queue[Event]" = queue.Queue()
        self._closed = threading.Event()
        # the router: when it is lost the services stop commanding and the robot goes to its safe state
        self._router_lock = threading.Lock()
        self.router_lost_at: float | None = None   # time.monotonic() of the latest loss, None while connected
        self.router_losses = 0
        self.router_listeners: list[Callable[[bool], None]] = []   # called in the transport's thread on loss / return

    def _router_where(self) -> str:
        """Where the router is, for the log and :data:`ROUTER` events."""
        raise NotImplementedError

    def _decoded(self, spec: keys.KeySpec, payload: Any) -> msgs.Message | None:
        """``payload`` (bytes, or Zenoh's ZBytes) on ``spec``'s key as a valid message; None (counted per key and
        logged) if it is over the key's size limit, undecodable or invalid."""
        n = len(payload)
        if n > spec.max_payload:   # before any copy or decoding: an oversized payload costs nothing more
            self.rejections.add(spec.name, f"payload of {n} B over the key's limit of {spec.max_payload} B")
            return None
        try:
            return msgs.decode(spec.schema, bytes(payload))
        except msgs.MessageError as exc:
            self.rejections.add(spec.name, str(exc))
        except Exception as exc:  # anything else a hostile payload can provoke
            self.rejections.add(spec.name, f"undecodable: {type(exc).__name__}")
        return None

    def _receiver(self, spec: keys.KeySpec, sink: Callable[[Event], None]) -> Callable[[str, Any], None]:
        """``(key, payload) -> None``: a subscriber's body, valid messages of ``spec`` into ``sink``."""
        def receive(key: str, payload: Any) -> None:
            msg = self._decoded(spec, payload)
            if msg is not None:
                sink(Event(spec.name, key, msg))
        return receive

    def _record_router(self, connected: bool) -> None:
        """The router state changed (the caller holds ``_router_lock``)."""
        if not connected:
            self.router_lost_at = time.monotonic()
            self.router_losses += 1
        else:
            self.router_lost_at = None

    def _announce_router(self, connected: bool) -> None:
        """Log a change of the router state and tell the listeners (the first connection is no news)."""
        if self._closed.is_set() or (connected and not self.router_losses):
            return
        where = self._router_where()
        if connected:
            if self.router_losses:
                self.log.warning("Zenoh router at %s is back (session reconnected)", where)
        else:
            self.log.error("lost the Zenoh router at %s", where)
        for fn in list(self.router_listeners):
            try:
                fn(connected)
            except Exception:   # a listener must not break the transport's thread
                self.log.exception("router listener failed")

    def watch_router(self, handler: Callable[[Event], None] | None = None) -> None:
        """Router loss and return as events, Event(ROUTER, endpoints, msg=False / True), by default into
        :attr:`events` (the service's main loop sees them in order with the messages)."""
        sink = handler or self.events.put
        where = self._router_where()
        self.router_listeners.append(lambda ok: sink(Event(ROUTER, where, ok)))

    @property
    def router_ok(self) -> bool:
        """True while the session is connected to a router (always True for a peer-mode node)."""
        with self._router_lock:   # (a loss observed and not recovered: not merely "no transport reported yet")
            return self.router_lost_at is None


class Node(NodeBase):
    """One process's presence on the bus."""

    def __init__(self, name: str, bus: BusConfig | None = None, logger: logging.Logger | None = None):
        self.bus = bus or BusConfig.from_env()
        super().__init__(name, self.bus.namespace, logger)
        self.session: zenoh.Session | None = None
        self._declared: list[Any] = []
        # the session's router (client mode): Zenoh reports the transport's end (TCP close: ~ms; a silent
        # router: its lease)
        self._routers: set[str] = set()

    # -------------------------------------------------------------- lifecycle
    def open(self, timeout: float | None = None) -> "Node":
        """Open the session, retrying for ``timeout`` s (default: the bus config's ``connect_timeout``) while no
        router answers; ConnectionError naming the endpoints after that."""
        timeout = self.bus.connect_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        last_exc: Exception | None = None
        while True:
            try:
                self.session = zenoh.open(self.bus.zenoh_config())
                break
            except zenoh.ZError as exc:  # router not up yet
                last_exc = exc
            if time.monotonic() + 0.2 > deadline:
                break
            time.sleep(0.2)
        if self.session is None:
            where = ", ".join(self.bus.connect) or "(no endpoint)"
            detail = str(last_exc).splitlines()[0].split(" at /")[0].strip() if last_exc is not None else ""
            raise ConnectionError(f"{self.name}: cannot reach a Zenoh router at {where} after {timeout:g} s"
                                  + (f" ({detail})" if detail else ""))
        if self.bus.mode == "client":
            self._declared.append(self.session.info.declare_transport_events_listener(
                self._on_transport, history=True))
        self._declared.append(self.session.liveliness().declare_token(keys.NODE_ALIVE.key(self.ns, node=self.name)))
        return self

    def _on_transport(self, ev: Any) -> None:   # Zenoh thread
        if ev.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        zid = str(ev.transport.zid)
        with self._router_lock:
            was = bool(self._routers)
            (self._routers.add if ev.kind == zenoh.SampleKind.PUT else self._routers.discard)(zid)
            now = bool(self._routers)
            if was == now:
                return
            self._record_router(now)
        self._announce_router(now)

    def _router_where(self) -> str:
        return ", ".join(self.bus.connect)

    def close(self) -> None:
        """Undeclare everything and close the session (a session left open hangs the process on exit)."""
        if self._closed.is_set():
            return
        self._closed.set()
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # already gone with a dying session
                pass
        self._declared.clear()
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
        self.session = None

    def __enter__(self) -> "Node":
        return self.open() if self.session is None else self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -------------------------------------------------------------- pub / sub
    def publisher(self, spec: keys.KeySpec, *, block: bool = True, **fields: str) -> TypedPublisher:
        assert self.session is not None, "open() the node first"
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(spec.key(self.ns, **fields), congestion_control=cc)
        self._declared.append(pub)
        return TypedPublisher(pub, spec)

    def subscribe(self, spec: keys.KeySpec, handler: Callable[[Event], None] | None = None,
                  *, wildcard: bool = False, **fields: str) -> None:
        """Decode ``spec``'s messages; valid ones go to ``handler`` (called in Zenoh's thread) or, by
        default, into :attr:`events`. Invalid ones are counted and logged."""
        assert self.session is not None and spec.schema is not None
        key = spec.wildcard(self.ns) if wildcard else spec.key(self.ns, **fields)
        receive = self._receiver(spec, handler or self.events.put)

        def on_sample(sample: zenoh.Sample) -> None:
            receive(str(sample.key_expr), sample.payload)

        self._declared.append(self.session.declare_subscriber(key, _in_order(on_sample)))

    def watch_liveliness(self, spec: keys.KeySpec, handler: Callable[[Event], None] | None = None) -> None:
        """Liveliness tokens matching ``spec`` (wildcard): Event(msg=True) on appearance, False on loss."""
        assert self.session is not None
        sink = handler or self.events.put

        def on_sample(sample: zenoh.Sample) -> None:
            sink(Event(spec.name, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._declared.append(
            self.session.liveliness().declare_subscriber(spec.wildcard(self.ns), _in_order(on_sample), history=True))

    def declare_token(self, spec: keys.KeySpec, **fields: str) -> None:
        assert self.session is not None
        self._declared.append(self.session.liveliness().declare_token(spec.key(self.ns, **fields)))

    def serve(self, spec: keys.KeySpec, provide: Callable[[], msgs.Message | None], **fields: str) -> None:
        """A queryable that answers with ``provide()`` (latched data such as a calibration)."""
        assert self.session is not None
        key = spec.key(self.ns, **fields)

        def on_query(query: zenoh.Query) -> None:
            msg = provide()
            if msg is not None:
                query.reply(key, msgs.encode(msg))

        self._declared.append(self.session.declare_queryable(key, on_query))

    def query(self, spec: keys.KeySpec, timeout: float = 2.0, **fields: str) -> msgs.Message | None:
        """Ask a queryable for ``spec``; the first valid reply, or None."""
        assert self.session is not None and spec.schema is not None
        for reply in self.session.get(spec.key(self.ns, **fields), timeout=timeout):
            if reply.ok is None:
                continue
            if len(reply.ok.payload) > spec.max_payload:
                self.rejections.add(spec.name, f"reply of {len(reply.ok.payload)} B over {spec.max_payload} B")
                continue
            try:
                return msgs.decode(spec.schema, reply.ok.payload.to_bytes())
            except msgs.MessageError as exc:
                self.rejections.add(spec.name, str(exc))
        return None

    def alive_nodes(self, timeout: float = 1.0) -> set[str]:
        assert self.session is not None
        out = set()
        for reply in self.session.liveliness().get(keys.NODE_ALIVE.wildcard(self.ns), timeout=timeout):
            if reply.ok is not None:
                out.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return out


@contextlib.contextmanager
def service_node(name: str, bus: BusConfig, logger: logging.Logger) -> Iterator[tuple[Node, threading.Event]]:
    """What every service process does around its main loop: logging, SIGINT/SIGTERM -> the returned stop
    event, an open node; the session is closed however the body ends."""
    setup_logging(name)
    stop = stop_on_signals()
    node = Node(name, bus, logger).open()
    try:
        yield node, stop
    finally:
        node.close()


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    """The process's logging in the one format (:mod:`ballplate_runtime.logs`), Zenoh's own at error level."""
    logger = logs.setup_logging(name, level)
    zenoh.init_log_from_env_or("error")
    return logger


def payload_filters() -> list[dict[str, Any]]:
    """The router's per-key payload limits (Zenoh ``low_pass_filter``, ingress): each key of the key table at
    its ``max_payload``, in any namespace, and any other key at the largest of them."""
    out = [{"id": f"max-payload-{k.name}", "key_exprs": ["**/" + k.pattern.replace("{node}", "*")],
            "size_limit": k.max_payload, "flows": ["ingress"], "messages": ["put", "delete", "query", "reply"]}
           for k in keys.ALL_KEYS if k.schema is not None]
    out.append({"id": "max-payload-any", "key_exprs": ["**"], "size_limit": keys.max_payload(),
                "flows": ["ingress"], "messages": ["put", "delete", "query", "reply"]})
    return out


def router_zenoh_config(listen: list[str], config_file: str | None = None, lease: float = DEFAULT_LEASE
                        ) -> zenoh.Config:
    """The router's Zenoh config: ``config_file`` (access control, auth) or a plain router, plus its lease and
    the per-key payload limits (unless the file sets its own ``low_pass_filter``)."""
    if config_file:
        c = zenoh.Config.from_file(config_file)
    else:
        c = zenoh.Config()
        c.insert_json5("mode", '"router"')
        c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    # the clients notice a silent router within the lease the router announces
    if json.loads(c.get_json("transport/link/tx/lease")) == 10000:
        c.insert_json5("transport/link/tx/lease", str(int(round(lease * 1000))))
    if json.loads(c.get_json("low_pass_filter")) == []:
        c.insert_json5("low_pass_filter", json.dumps(payload_filters()))
    return c


def open_router(listen: list[str], config_file: str | None = None, lease: float = DEFAULT_LEASE) -> zenoh.Session:
    """A Zenoh router (zenoh-python in router mode: there is no zenohd on PyPI or Debian)."""
    return zenoh.open(router_zenoh_config(listen, config_file, lease))
