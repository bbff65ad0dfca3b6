"""``ballplate replay``: a run's recorded bus (``bus.mcap``) fed into a fresh instance of one service, whose
outputs are compared with the recorded ones.

The service's own bus class (:class:`~services.highlevel.service.HighLevelService`,
:class:`~services.servo.service.ServoService`) is built on a :class:`ReplayNode` instead of a Zenoh
:class:`~ballplate_runtime.bus.Node`: its subscriptions and publishers are recorded, and the recorded messages
of the keys it subscribed to are handed to its ``handle()`` in the order the launcher's tap received them,
each through the bus's own decode and validation (invalid recorded payloads are counted as the bus counted
them). That is lockstep by construction: the service sees a tick only after the robot's state for it, as on
the bus, and the determinism rule (use peer outputs stamped before the tick) makes the order of the other
processes' messages against the ticks irrelevant. Everything it publishes is kept with the tick it was
handling; per key it is compared message by message (bit for bit, the msgpack encoding; ``ClockAck``'s
random ``incarnation`` aside) with what the original process published.

Only lockstep runs replay (a realtime service reads the monotonic clock), and one incarnation of the node (a
restarted one resumed from a checkpoint the replay does not have).
"""
from __future__ import annotations

import json
import logging
import math
import queue
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import msgspec
from mcap.reader import make_reader

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_runtime.bus import BusConfig, Event, Rejections

from .bus_record import FILE_NAME, FORMAT, INVALID_SCHEMA, LIVELINESS_SCHEMA, READABLE_FORMATS

log = logging.getLogger("ballplate.replay")


class ReplayError(ValueError):
    """The run cannot be replayed (one line: which file, what is wrong)."""


# ------------------------------------------------------------------------------------------- the nodes
@dataclass(frozen=True)
class NodeKind:
    name: str
    make: Callable[[dict[str, Any], "ReplayNode"], Any]     # config dict, node -> the service object
    start: Callable[[Any], None]                           # what the process's run() does before its loop
    finish: Callable[[Any], None]                          # ... and after it


def _highlevel(conf: dict[str, Any], node: "ReplayNode") -> Any:
    from services.highlevel.config import HighLevelConfig
    from services.highlevel.service import HighLevelService

    return HighLevelService(HighLevelConfig.from_dict(conf), node)


def _servo(conf: dict[str, Any], node: "ReplayNode") -> Any:
    from services.servo.config import ServoConfig
    from services.servo.service import ServoService

    return ServoService(ServoConfig.from_dict(conf), node)


def _recorded_engine(run_dir: Path, node: str) -> str | None:
    """The kinematics engine the run's servo resolved ``auto`` to (its stats file), or None."""
    if node != "servo":
        return None
    try:
        engine = json.loads((run_dir / "stats" / "servo.json").read_text()).get("kinematics")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return engine if engine in ("numpy", "pinocchio") else None


def _recorded_arm(rec_path: Path, namespace: str) -> msgs.ArmDescriptionMsg | None:
    """The arm description the robot published in the run (None: a recording from before it did)."""
    topic = keys.ARM_DESCRIPTION.key(namespace)
    with open(rec_path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=[topic]):
            try:
                return _decoded(msgs.ArmDescriptionMsg, message.data, channel.message_encoding)
            except msgs.MessageError:
                continue
    return None


NODES: dict[str, NodeKind] = {
    "high-level": NodeKind("high-level", _highlevel, lambda s: s.lifecycle("active", s.cfg.clock),
                           lambda s: s.lifecycle("finalized", s.core.phase)),
    "servo": NodeKind("servo", _servo, lambda s: s.lifecycle("active", s.cfg.clock),
                      lambda s: s.lifecycle("finalized")),
}

# written by the original process, not inputs to its logic: a replay writes none of them
NO_FILES = {"run_dir": "", "stats_file": "", "timing_log": ""}


def _key_regex(expr: str) -> re.Pattern[str]:
    return re.compile("^" + re.escape(expr).replace(r"\*\*", ".*").replace(r"\*", "[^/]+") + "$")


class _Publisher:
    def __init__(self, node: "ReplayNode", spec: keys.KeySpec, key: str):
        self.node, self.spec, self.key = node, spec, key

    def put(self, msg: msgs.Message) -> None:
        assert isinstance(msg, self.spec.schema), f"{self.spec.name} carries {self.spec.schema}, not {type(msg)}"
        # through the wire format and back: exactly what a subscriber would have decoded
        self.node.outputs.setdefault(self.key, []).append(
            (self.node.tick, msgs.decode(self.spec.schema, msgs.encode(msg))))


class ReplayNode:
    """What a service sees of :class:`ballplate_runtime.bus.Node`, without Zenoh: subscriptions and publishers
    are recorded, queries find nothing (the replay has no peers), the router is always there."""

    def __init__(self, name: str, namespace: str):
        self.name, self.ns = name, namespace
        self.bus = BusConfig(namespace=namespace)
        self.log = logging.getLogger(f"ballplate.replay.{name}")
        self.rejections = Rejections(self.log)
        self.events: "queue.Queue[Event]" = queue.Queue()
        self.session = None
        self.router_lost_at: float | None = None
        self.router_losses = 0
        self.router_ok = True
        self.router_listeners: list[Callable[[bool], None]] = []
        self.subscriptions: list[tuple[re.Pattern[str], keys.KeySpec, Callable[[Event], None]]] = []
        self.tokens: list[tuple[re.Pattern[str], keys.KeySpec, Callable[[Event], None]]] = []
        self.published: dict[str, keys.KeySpec] = {}        # key -> spec, of every publisher declared
        self.outputs: dict[str, list[tuple[tuple[int, float], msgs.Message]]] = {}
        self.tick: tuple[int, float] = (-1, -math.inf)     # (seq, stamp) of the tick being handled
        self.arm: msgs.ArmDescriptionMsg | None = None      # what query(ARM_DESCRIPTION) answers

    def subscribe(self, spec: keys.KeySpec, handler: Callable[[Event], None] | None = None,
                  *, wildcard: bool = False, **fields: str) -> None:
        key = spec.wildcard(self.ns) if wildcard else spec.key(self.ns, **fields)
        self.subscriptions.append((_key_regex(key), spec, handler or self.events.put))

    def watch_liveliness(self, spec: keys.KeySpec, handler: Callable[[Event], None] | None = None) -> None:
        self.tokens.append((_key_regex(spec.wildcard(self.ns)), spec, handler or self.events.put))

    def publisher(self, spec: keys.KeySpec, *, block: bool = True, **fields: str) -> _Publisher:
        key = spec.key(self.ns, **fields)
        self.published[key] = spec
        return _Publisher(self, spec, key)

    def watch_router(self, handler: Callable[[Event], None] | None = None) -> None:
        pass   # the router's loss is not on the bus: a replay never loses it

    def declare_token(self, spec: keys.KeySpec, **fields: str) -> None:
        pass

    def serve(self, spec: keys.KeySpec, provide: Callable[[], Any], **fields: str) -> None:
        pass

    def query(self, spec: keys.KeySpec, timeout: float = 2.0, **fields: str) -> msgs.Message | None:
        """The robot's arm description as the run recorded it; nothing else is answered (no peers)."""
        return self.arm if spec is keys.ARM_DESCRIPTION else None

    def alive_nodes(self, timeout: float = 1.0) -> set[str]:
        return set()

    def close(self) -> None:
        pass

    def route(self, topic: str, tokens: bool) -> list[tuple[keys.KeySpec, Callable[[Event], None]]]:
        return [(spec, sink) for rx, spec, sink in (self.tokens if tokens else self.subscriptions) if rx.match(topic)]


# ------------------------------------------------------------------------------------------- reading
@dataclass
class Recording:
    path: Path
    meta: dict[str, dict[str, str]]
    namespace: str
    clock: str

    @property
    def stats(self) -> dict[str, Any]:
        raw = self.meta.get("ballplate.recording", {})
        out = {}
        for k, v in raw.items():
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                out[k] = v
        return out


def open_recording(run_dir: str | Path) -> Recording:
    run_dir = Path(run_dir)
    path = run_dir / FILE_NAME
    if not run_dir.exists():
        raise ReplayError(f"{run_dir}: no such run directory")
    if not run_dir.is_dir():
        raise ReplayError(f"{run_dir}: not a run directory (a file)")
    if not path.is_file():
        raise ReplayError(f"{run_dir}: no {FILE_NAME} (a run of this version records its bus there)")
    try:
        with open(path, "rb") as f:
            meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    except Exception as exc:
        raise ReplayError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {str(exc)[:120]})") from None
    head = meta.get("ballplate.bus")
    if head is None or head.get("format") not in READABLE_FORMATS:
        raise ReplayError(f"{path}: not a ballplate bus recording ({FORMAT})")
    return Recording(path, meta, head.get("namespace", "ballplate"), head.get("clock", ""))


_json_decoders: dict[type, msgspec.json.Decoder] = {}


def _decoded(cls: type[msgs.Message], data: bytes, encoding: str) -> msgs.Message:
    """A recorded message as its struct: JSON, or (stereo pairs, format 2) the wire's msgpack as it travelled."""
    return msgs.decode(cls, data) if encoding == "msgpack" else _from_json(cls, data)


def _wire_bytes(cls: type[msgs.Message], data: bytes, encoding: str) -> bytes:
    """What travelled on the bus: a msgpack channel holds it already, a JSON one re-encodes to it bit for bit."""
    return data if encoding == "msgpack" else msgs.encode(_from_json(cls, data))


def _from_json(cls: type[msgs.Message], data: bytes) -> msgs.Message:
    dec = _json_decoders.get(cls)
    if dec is None:
        dec = _json_decoders[cls] = msgspec.json.Decoder(cls)
    return dec.decode(data)


def _schema_class(name: str) -> type[msgs.Message] | None:
    return next((c for c in msgs.ALL_MESSAGES if c.schema_name() == name), None)


# ------------------------------------------------------------------------------------------- comparing
def _normal(msg: msgs.Message) -> bytes:
    """The bytes compared: the wire encoding, without what differs by construction between two processes."""
    if isinstance(msg, msgs.ClockAck):
        msg = msgspec.structs.replace(msg, incarnation="")
    return msgs.encode(msg)


def _flatten(value: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        out[prefix] = value
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _flatten(v, f"{prefix}[{i}]", out)
    else:
        out[prefix] = value


def _fields(msg: msgs.Message) -> dict[str, Any]:
    out: dict[str, Any] = {}
    _flatten(msgspec.to_builtins(msg), "", out)
    return out


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def compare_key(recorded: list[tuple[tuple[int, float], msgs.Message]],
                replayed: list[tuple[tuple[int, float], msgs.Message]]) -> dict[str, Any]:
    """Per-key summary: counts, how many differ, the first differing tick, per field the largest absolute
    difference (numbers, element-wise for number lists) or how many messages changed it (anything else)."""
    n = min(len(recorded), len(replayed))
    differ, first = 0, None
    fields: dict[str, dict[str, Any]] = {}
    for i in range(n):
        (tick, a), (_, b) = recorded[i], replayed[i]
        if _normal(a) == _normal(b):
            continue
        differ += 1
        if first is None:
            first = {"index": i, "tick": tick[0], "t": tick[1], "stamp": a.stamp}
        fa, fb = _fields(a), _fields(b)
        for name in sorted(set(fa) | set(fb)):
            if isinstance(a, msgs.ClockAck) and name == "incarnation":
                continue
            va, vb = fa.get(name), fb.get(name)
            if va == vb:
                continue
            f = fields.setdefault(name, {"messages": 0})
            f["messages"] += 1
            if _number(va) and _number(vb):
                f["max_abs"] = max(f.get("max_abs", 0.0), abs(float(va) - float(vb)))
            elif isinstance(va, list) and isinstance(vb, list) and len(va) == len(vb):
                f["max_abs"] = max(f.get("max_abs", 0.0), max(abs(float(x) - float(y)) for x, y in zip(va, vb)))
            else:
                f.setdefault("example", {"recorded": va, "replayed": vb})
    if first is None and len(recorded) != len(replayed):
        longer = recorded if len(recorded) > len(replayed) else replayed
        tick, m = longer[n]
        first = {"index": n, "tick": tick[0], "t": tick[1], "stamp": m.stamp}
    return {"schema": (recorded or replayed)[0][1].schema_name() if (recorded or replayed) else "",
            "recorded": len(recorded), "replayed": len(replayed), "differ": differ,
            "identical": differ == 0 and len(recorded) == len(replayed),
            "first_difference": first, "fields": fields}


# ------------------------------------------------------------------------------------------- the replay
def parse_params(items: list[str]) -> dict[str, Any]:
    """``K=V`` strings (K dotted into the node's config, V JSON or else a string) -> {K: V}."""
    out: dict[str, Any] = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k.strip() or not re.fullmatch(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*", k.strip()):
            raise ReplayError(f"--param {item!r}: expected KEY=VALUE, KEY a config key (dots for nesting)")
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def apply_params(node: str, conf: dict[str, Any], params: dict[str, Any]) -> dict[str, Any]:
    conf = json.loads(json.dumps(conf))
    for key, value in params.items():
        path = key.split(".")
        top = path[0]
        if top in NO_FILES or top in ("name", "clock", "bus"):
            raise ReplayError(f"--param {key}: not a parameter a replay can change")
        if node == "high-level" and top == "gains" and not conf.get("gains"):
            from services.highlevel.config import DEFAULT_GAINS   # empty: the controller's defaults, made explicit

            conf["gains"] = dict(DEFAULT_GAINS[conf.get("controller", "ipbc")])
        d = conf
        for p in path[:-1]:
            if not isinstance(d.get(p), dict):
                d[p] = {} if p not in d else d[p]
                if not isinstance(d[p], dict):
                    raise ReplayError(f"--param {key}: {p} is not a section of the {node} config")
            d = d[p]
        d[path[-1]] = value
    return conf


@dataclass
class ReplayResult:
    node: str
    run_dir: str
    identical: bool
    keys: dict[str, dict[str, Any]]
    inputs: dict[str, int]
    ticks: int
    wall_time: float
    cpu_time: float = 0.0
    params: dict[str, Any] = field(default_factory=dict)
    recording: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"node": self.node, "run_dir": self.run_dir, "identical": self.identical, "ticks": self.ticks,
                "inputs": self.inputs, "wall_time": self.wall_time, "cpu_time": self.cpu_time, "params": self.params,
                "recording": {k: self.recording.get(k) for k in ("messages", "dropped", "dropped_by_key")},
                "warnings": self.warnings, "keys": self.keys}


def replay(run_dir: str | Path, node: str = "high-level", params: dict[str, Any] | None = None) -> ReplayResult:
    """Replay ``node`` of the run in ``run_dir``; ReplayError (one line) if it cannot be replayed."""
    params = params or {}
    if node not in NODES:
        raise ReplayError(f"unknown node {node!r} (choose from {', '.join(NODES)})")
    rec = open_recording(run_dir)
    if rec.clock != "lockstep":
        raise ReplayError(f"{rec.path}: a {rec.clock or 'unknown'}-clock run; only lockstep runs replay "
                          f"(a realtime service reads the wall clock)")
    conf_path = Path(run_dir) / "config" / f"{node}.json"
    try:
        conf = json.loads(conf_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ReplayError(f"{conf_path}: cannot read the {node} config of the run ({type(exc).__name__})") from None
    conf = apply_params(node, {**conf, **{k: v for k, v in NO_FILES.items() if k in conf}}, params)
    if conf.get("clock", "lockstep") != "lockstep":
        raise ReplayError(f"{conf_path}: the {node} ran on the {conf.get('clock')} clock; only lockstep replays")
    kind = NODES[node]
    from ballplate_runtime.realtime import single_thread_opencv

    single_thread_opencv(log)        # as the service process does (OpenCV's own threads off)
    engine = _recorded_engine(Path(run_dir), node)
    if engine is not None and "kinematics" not in params:   # the engine the run's IK used, bit for bit
        conf = {**conf, "kinematics": engine}
    rnode = ReplayNode(conf.get("name", node), rec.namespace)
    rnode.arm = _recorded_arm(rec.path, rec.namespace)
    if rnode.arm is None and conf.get("arm_source", "robot") == "robot":
        log.warning("%s holds no arm description (recorded before the robot served one): the %s takes the "
                    "station config's arm", rec.path, node)
        conf = {**conf, "arm_source": "station"}
    from ballplate_runtime.arm_source import ArmSourceError

    try:
        service = kind.make(conf, rnode)
    except (TypeError, ValueError, ArmSourceError) as exc:   # ConfigError is a ValueError
        raise ReplayError(f"{node} config{' with ' + ', '.join(params) if params else ''}: "
                          f"{str(exc).splitlines()[0]}") from None
    own = set(rnode.published)
    ack_key = keys.CLOCK_ACK.key(rec.namespace, node=rnode.name)
    participant = re.compile("^" + re.escape(keys.CLOCK_PARTICIPANT.key(rec.namespace, node=rnode.name,
                                                                         incarnation="")) + r"[^/]+$")
    recorded: dict[str, list[tuple[tuple[int, float], msgs.Message]]] = {k: [] for k in own}
    inputs: Counter[str] = Counter()
    ticks: dict[int, int] = {}          # log_time (ns) of a tick -> its seq: the recorded messages' tick
    n_ticks = 0
    with open(rec.path, "rb") as f:   # each process start is its own token (incarnation): its own channel
        summary = make_reader(f).get_summary()
    incarnations = {c.topic for c in (summary.channels.values() if summary is not None else ())
                    if participant.match(c.topic)}
    if len(incarnations) > 1:
        raise ReplayError(f"{rec.path}: {node} was restarted during the run ({len(incarnations)} incarnations); "
                          f"a replay covers one uninterrupted process")
    t0, c0 = time.perf_counter(), time.process_time()
    kind.start(service)

    def drain() -> None:
        while True:
            try:
                ev = rnode.events.get_nowait()
            except queue.Empty:
                return
            if ev.key_name == keys.CLOCK_TICK.name:
                rnode.tick = (ev.msg.seq, ev.msg.stamp)
            service.handle(ev)

    with open(rec.path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = channel.topic
            sname = schema.name if schema is not None else ""
            if sname == LIVELINESS_SCHEMA:
                for spec, sink in rnode.route(topic, tokens=True):
                    sink(Event(spec.name, topic, bool(json.loads(message.data).get("alive"))))
                    inputs[spec.name] += 1
                drain()
                continue
            cls = _schema_class(sname)
            if topic in own or topic == ack_key:
                if cls is not None:
                    msg = _decoded(cls, message.data, channel.message_encoding)
                    tick = (ticks.get(message.log_time, -1), message.log_time / 1e9)
                    recorded.setdefault(topic, []).append((tick, msg))
                continue
            if cls is msgs.ClockTick:
                tk = _decoded(msgs.ClockTick, message.data, channel.message_encoding)
                ticks[int(round(tk.stamp * 1e9))] = tk.seq   # = the log_time the tap gives its window
            routes = rnode.route(topic, tokens=False)
            if not routes:
                continue
            for spec, sink in routes:
                if sname == INVALID_SCHEMA:   # counted as the bus counted it, never handed to the service
                    rnode.rejections.add(spec.name, json.loads(message.data).get("reason", "invalid"))
                    continue
                if cls is None or spec.schema is not cls:
                    rnode.rejections.add(spec.name, f"not a {spec.schema.schema_name() if spec.schema else '?'}")
                    continue
                try:   # the bus's own decode and validation, on the wire bytes
                    msg = msgs.decode(cls, _wire_bytes(cls, message.data, channel.message_encoding))
                except msgs.MessageError as exc:
                    rnode.rejections.add(spec.name, str(exc))
                    continue
                if cls is msgs.ClockTick:
                    n_ticks += 1
                inputs[spec.name] += 1
                sink(Event(spec.name, topic, msg))
            drain()
    kind.finish(service)
    replayed = rnode.outputs
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    warnings: list[str] = []
    stats = rec.stats
    if stats.get("dropped"):
        warnings.append(f"the recording dropped {stats['dropped']} messages ({stats.get('dropped_by_key')}): "
                        f"differences may come from that")
    if stats.get("images_skipped") or stats.get("error"):
        warnings.append(f"the recording is incomplete ({stats.get('images_skipped', 0)} stereo pairs skipped on a low "
                        f"disk; {stats.get('error') or 'no write error'}): differences may come from that")
    if not rec.meta.get("ballplate.recording"):
        warnings.append("the recording has no summary (its run was killed?): it may end early")
    out: dict[str, dict[str, Any]] = {}
    for topic in sorted(set(recorded) | set(replayed)):
        rec_msgs = recorded.get(topic, [])
        rep_msgs = replayed.get(topic, [])
        out[topic] = compare_key(rec_msgs, rep_msgs)
    identical = all(r["identical"] for r in out.values())
    return ReplayResult(node, str(run_dir), identical, out, dict(inputs), n_ticks, wall, cpu, params, stats, warnings)


def _fmt(v: float) -> str:
    return f"{v:.3g}" if v == 0 or 1e-3 <= abs(v) < 1e4 else f"{v:.2e}"


def format_result(r: ReplayResult) -> list[str]:
    lines = [f"replay of {r.node} from {r.run_dir}: {r.ticks} ticks, "
             + ", ".join(f"{n} {k}" for k, n in sorted(r.inputs.items())) + f" fed in {r.wall_time:.1f} s ({r.cpu_time:.1f} s CPU)"]
    if r.params:
        lines.append("  with " + ", ".join(f"{k}={json.dumps(v)}" for k, v in r.params.items()))
    for w in r.warnings:
        lines.append(f"  warning: {w}")
    width = max((len(k) for k in r.keys), default=0)
    for topic, k in r.keys.items():
        head = f"  {topic:<{width}}  {k['schema']:<18} {k['recorded']:>6} recorded {k['replayed']:>6} replayed"
        if k["identical"]:
            lines.append(head + "  identical")
            continue
        f = k["first_difference"]
        lines.append(head + f"  {k['differ']} differ, first at tick {f['tick']} (t={f['t']:.3f} s, "
                            f"message #{f['index']})")
        for name, d in k["fields"].items():
            if "max_abs" in d:
                lines.append(f"      {name}: {d['messages']} messages, max |diff| {_fmt(d['max_abs'])}")
            else:
                ex = d.get("example", {})
                lines.append(f"      {name}: {d['messages']} messages, e.g. {ex.get('recorded')!r} -> "
                             f"{ex.get('replayed')!r}")
    n_diff = sum(not k["identical"] for k in r.keys.values())
    lines.append("identical: every output of the replay equals the recorded one" if r.identical
                 else f"differs: {n_diff} of {len(r.keys)} keys")
    return lines
