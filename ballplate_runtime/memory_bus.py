"""An in-memory bus with the node API of :class:`~ballplate_runtime.bus.Node`: a service's routing, unit-tested
without a router or a subprocess.

:class:`MemoryBus` is one process's bus: it fans every publication out to the subscriptions whose key
expression intersects the key (Zenoh's ``*``: exactly one chunk, ``**``: any number of chunks, none included),
keeps the liveliness tokens and answers queries from the queryables. :class:`MemoryNode` is a node on it with
the public API of ``Node`` (``tests/test_memory_bus.py`` checks every name the services use): what arrives
goes through the same size limit, decoding, validation and rejection counting (``NodeBase``) into the same
``events`` queue; ``open()`` declares ``alive/<node>``, ``close()`` withdraws every token, and the other nodes
of the bus see them appear and disappear. Malformed messages are injected with :meth:`MemoryBus.put` (raw
bytes on a key).

What it does not model:

* a network: delivery is synchronous, in the publishing thread (a ``put`` returns once every matching
  subscriber has its message), so nothing is lost, delayed, reordered or dropped by congestion (``block`` is
  accepted and ignored) and no router enforces payload limits or access control (the receiving node's
  checks still run);
* a router's loss, unless simulated: :meth:`MemoryNode.lose_router` / :meth:`~MemoryNode.restore_router` give
  the node's listeners and ``events`` what Zenoh's transport events would, and cut it off meanwhile (its
  publications and queries reach nobody, nothing reaches it); the liveliness of its tokens is left as is
  (Zenoh would withdraw them from the others after the lease);
* sessions: there is no ``session`` or ``bus`` (BusConfig) attribute, and ``stats.node_subscriptions`` finds no
  Zenoh subscriber on a memory node (its stats list no subscriptions);
* Zenoh's ``$*`` sub-chunk wildcards and ``@`` verbatim chunks (a ValueError).
"""
from __future__ import annotations

import functools
import logging
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ballplate_common import keys
from ballplate_common import messages as msgs

from .bus import Event, NodeBase, TypedPublisher


# ---------------------------------------------------------------------------------------------- keys
def _chunks(expr: str) -> tuple[str, ...]:
    chunks = tuple(expr.split("/"))
    for c in chunks:
        if not c:
            raise ValueError(f"key expression {expr!r}: empty chunk")
        if c not in ("*", "**") and (c.startswith("@") or any(ch in c for ch in "*$?#")):
            raise ValueError(f"key expression {expr!r}: chunk {c!r} is not supported by the memory bus")
    return chunks


@functools.lru_cache(maxsize=4096)
def intersects(a: str, b: str) -> bool:
    """True if some key matches both key expressions (what Zenoh's ``KeyExpr.intersects`` says for ``*`` and
    ``**``): a subscription on ``a`` receives a publication on ``b``."""
    ca, cb = _chunks(a), _chunks(b)

    @functools.lru_cache(maxsize=None)
    def match(i: int, j: int) -> bool:   # do ca[i:] and cb[j:] intersect?
        if i < len(ca) and ca[i] == "**":
            return match(i + 1, j) or (j < len(cb) and match(i, j + 1))
        if j < len(cb) and cb[j] == "**":
            return match(i, j + 1) or (i < len(ca) and match(i + 1, j))
        if i == len(ca) or j == len(cb):
            return i == len(ca) and j == len(cb)
        return (ca[i] == cb[j] or "*" in (ca[i], cb[j])) and match(i + 1, j + 1)

    return match(0, 0)


# ---------------------------------------------------------------------------------------------- bus
@dataclass(eq=False)   # identity: undeclared by removal from the bus's lists
class _Declaration:
    bus: MemoryBus
    kind: str                                   # "subscriber", "token watcher", "queryable"
    expr: str
    callback: Callable[..., Any]
    owner: MemoryNode | None

    def undeclare(self) -> None:
        self.bus._remove(self)


@dataclass(eq=False)
class _Token:
    bus: MemoryBus
    key: str
    live: bool = True

    def undeclare(self) -> None:
        if self.live:   # once: another token on the same key keeps it alive
            self.live = False
            self.bus._withdraw(self.key)


class MemoryBus:
    """The bus of one process, in memory: thread-safe fan-out by key expression, liveliness tokens, queries.
    Callbacks run in the caller's thread, outside the bus's lock (they may publish)."""

    def __init__(self, namespace: str = "ballplate"):
        self.namespace = namespace
        self._lock = threading.Lock()
        self._declared: dict[str, list[_Declaration]] = {"subscriber": [], "token watcher": [], "queryable": []}
        self._tokens: Counter[str] = Counter()   # key -> live tokens on it (it is alive while > 0)

    def _declare(self, kind: str, expr: str, callback: Callable[..., Any], owner: MemoryNode | None) -> _Declaration:
        _chunks(expr)
        d = _Declaration(self, kind, expr, callback, owner)
        with self._lock:
            self._declared[kind].append(d)
        return d

    def _remove(self, d: _Declaration) -> None:
        with self._lock:
            if d in self._declared[d.kind]:
                self._declared[d.kind].remove(d)

    def _matching(self, kind: str, key: str) -> list[_Declaration]:
        """The declarations of ``kind`` intersecting ``key`` whose node is not cut off from the bus."""
        with self._lock:
            found = [d for d in self._declared[kind] if intersects(d.expr, key)]
        return [d for d in found if d.owner is None or d.owner.router_ok]

    # -------------------------------------------------------------- data
    def put(self, key: str, payload: bytes) -> None:
        """``payload`` (any bytes: this is also how a test injects a malformed message) to every subscription
        whose key expression intersects ``key``."""
        for d in self._matching("subscriber", key):
            d.callback(key, payload)

    def subscribe(self, expr: str, callback: Callable[[str, bytes], None], owner: MemoryNode | None = None
                  ) -> _Declaration:
        """``callback(key, payload)`` for every publication intersecting ``expr`` (none while ``owner`` lost its
        router)."""
        return self._declare("subscriber", expr, callback, owner)

    # -------------------------------------------------------------- liveliness
    def declare_token(self, key: str) -> _Token:
        with self._lock:
            self._tokens[key] += 1
            appeared = self._tokens[key] == 1
        if appeared:
            self._tell_watchers(key, True)
        return _Token(self, key)

    def _withdraw(self, key: str) -> None:
        with self._lock:
            self._tokens[key] -= 1
            gone = self._tokens[key] == 0
            if gone:
                del self._tokens[key]
        if gone:
            self._tell_watchers(key, False)

    def _tell_watchers(self, key: str, alive: bool) -> None:
        for d in self._matching("token watcher", key):
            d.callback(key, alive)

    def tokens(self, expr: str) -> list[str]:
        """The live token keys intersecting ``expr``, sorted."""
        with self._lock:
            return sorted(k for k in self._tokens if intersects(expr, k))

    def watch_tokens(self, expr: str, callback: Callable[[str, bool], None], owner: MemoryNode | None = None
                     ) -> _Declaration:
        """``callback(key, True)`` for every token intersecting ``expr`` now and on appearance, ``(key, False)``
        on disappearance (Zenoh's liveliness subscriber with ``history=True``)."""
        _chunks(expr)
        d = _Declaration(self, "token watcher", expr, callback, owner)
        with self._lock:   # registered and the history taken at once: no token is missed or told twice
            self._declared["token watcher"].append(d)
            history = sorted(k for k in self._tokens if intersects(expr, k))
        for key in history:
            callback(key, True)
        return d

    # -------------------------------------------------------------- queries
    def serve(self, key: str, reply: Callable[[], bytes | None], owner: MemoryNode | None = None) -> _Declaration:
        """A queryable on ``key``: ``reply()`` gives the payload of its answer, or None (no answer)."""
        return self._declare("queryable", key, reply, owner)

    def get(self, expr: str) -> list[tuple[str, bytes]]:
        """The answers ``(key, payload)`` of the queryables intersecting ``expr``, in declaration order."""
        out = []
        for d in self._matching("queryable", expr):
            payload = d.callback()
            if payload is not None:
                out.append((d.expr, payload))
        return out


# ---------------------------------------------------------------------------------------------- node
class _MemoryPublisher:
    def __init__(self, node: MemoryNode, key: str):
        self._node, self._key = node, key

    def put(self, payload: bytes) -> None:
        """To the bus, unless the node is cut off (lose_router) or closed: then it reaches nobody."""
        if self._node.router_ok and not self._node._closed.is_set():
            self._node.memory_bus.put(self._key, payload)


class MemoryNode(NodeBase):
    """A node on a :class:`MemoryBus`, with :class:`~ballplate_runtime.bus.Node`'s public API (see the module
    docstring for what it does not model). ``lose_router`` / ``restore_router`` simulate a router's loss."""

    def __init__(self, name: str, bus: MemoryBus, logger: logging.Logger | None = None):
        super().__init__(name, bus.namespace, logger)
        self.memory_bus = bus
        self._opened = False
        self._handles: list[Any] = []

    def _router_where(self) -> str:
        return "memory"

    def _require_open(self) -> None:
        assert self._opened and not self._closed.is_set(), "open() the node first"

    # -------------------------------------------------------------- lifecycle
    def open(self, timeout: float | None = None) -> MemoryNode:
        """Join the bus (at once: ``timeout`` is Node's, for a router that is not up yet) and declare
        ``alive/<name>``."""
        assert not self._closed.is_set(), "a closed node does not open again"
        if not self._opened:
            self._opened = True
            self._handles.append(self.memory_bus.declare_token(keys.NODE_ALIVE.key(self.ns, node=self.name)))
        return self

    def close(self) -> None:
        """Undeclare everything: the node's tokens disappear for the others."""
        if self._closed.is_set():
            return
        self._closed.set()
        for h in reversed(self._handles):
            h.undeclare()
        self._handles.clear()

    def __enter__(self) -> MemoryNode:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def lose_router(self) -> None:
        """Simulate the loss of the router: what Zenoh's transport events give a Node (``router_ok`` False,
        ``router_lost_at``, ``router_losses``, the listeners, ROUTER events), and the node is cut off."""
        with self._router_lock:
            if self.router_lost_at is not None:
                return
            self._record_router(False)
        self._announce_router(False)

    def restore_router(self) -> None:
        """Simulate the router's return (the session reconnected): traffic flows again."""
        with self._router_lock:
            if self.router_lost_at is None:
                return
            self._record_router(True)
        self._announce_router(True)

    # -------------------------------------------------------------- pub / sub
    def publisher(self, spec: keys.KeySpec, *, block: bool = True, **fields: str) -> TypedPublisher:
        self._require_open()
        return TypedPublisher(_MemoryPublisher(self, spec.key(self.ns, **fields)), spec)

    def subscribe(self, spec: keys.KeySpec, handler: Callable[[Event], None] | None = None,
                  *, wildcard: bool = False, **fields: str) -> None:
        """Decode ``spec``'s messages; valid ones go to ``handler`` (called in the publisher's thread) or, by
        default, into :attr:`events`. Invalid ones are counted and logged."""
        self._require_open()
        assert spec.schema is not None
        key = spec.wildcard(self.ns) if wildcard else spec.key(self.ns, **fields)
        receive = self._receiver(spec, handler or self.events.put)
        self._handles.append(self.memory_bus.subscribe(key, receive, owner=self))

    def watch_liveliness(self, spec: keys.KeySpec, handler: Callable[[Event], None] | None = None) -> None:
        """Liveliness tokens matching ``spec`` (wildcard): Event(msg=True) on appearance, False on loss."""
        self._require_open()
        sink = handler or self.events.put
        self._handles.append(self.memory_bus.watch_tokens(
            spec.wildcard(self.ns), lambda key, alive: sink(Event(spec.name, key, alive)), owner=self))

    def declare_token(self, spec: keys.KeySpec, **fields: str) -> None:
        self._require_open()
        self._handles.append(self.memory_bus.declare_token(spec.key(self.ns, **fields)))

    def serve(self, spec: keys.KeySpec, provide: Callable[[], msgs.Message | None], **fields: str) -> None:
        """A queryable that answers with ``provide()`` (latched data such as a calibration)."""
        self._require_open()

        def reply() -> bytes | None:
            msg = provide()
            return None if msg is None else msgs.encode(msg)

        self._handles.append(self.memory_bus.serve(spec.key(self.ns, **fields), reply, owner=self))

    def query(self, spec: keys.KeySpec, timeout: float = 2.0, **fields: str) -> msgs.Message | None:
        """Ask a queryable for ``spec``; the first valid reply (invalid ones counted), or None."""
        self._require_open()
        assert spec.schema is not None
        if not self.router_ok:
            return None
        for _key, payload in self.memory_bus.get(spec.key(self.ns, **fields)):
            msg = self._decoded(spec, payload)
            if msg is not None:
                return msg
        return None

    def alive_nodes(self, timeout: float = 1.0) -> set[str]:
        self._require_open()
        if not self.router_ok:
            return set()
        return {k.rsplit("/", 1)[-1] for k in self.memory_bus.tokens(keys.NODE_ALIVE.wildcard(self.ns))}
