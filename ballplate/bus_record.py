"""``bus.mcap``: every message of a run's bus, as it travelled, for Foxglove and for ``ballplate replay``.

A tap in the launcher process, like :class:`~ballplate.recorder.Recorder` and, like it, not a lockstep
participant (it never slows the simulated clock). It subscribes to everything under the namespace (``<ns>/**``:
every key of ``ballplate_common.keys`` and anything else someone publishes there) and to every liveliness token.
Zenoh callbacks only copy the payload into a bounded queue (bounded in messages and in bytes: a writer that
falls behind drops, and counts per key, instead of holding the run's images in memory); one writer thread
decodes, converts and writes. :meth:`BusRecorder.close` drains the queue, writes the summary and closes the file.

The file (docs/RECORDING.md says why these choices):

* one MCAP channel per concrete key expression (topic = the key, e.g. ``ballplate/robot/joint_state``), message
  encoding ``json``, schema encoding ``jsonschema``; the schema's name is the message's wire tag (``JointState/1``:
  name and version), its data the msgspec JSON Schema of that struct (what Foxglove reads). JSON holds every
  float exactly (shortest round-trip repr), so a recorded message decodes to the very struct that was on the
  wire (``msgspec.json.decode(data, type=cls)``; re-encoded to msgpack it is bit-identical). Stereo pairs are
  the exception (format 2): their channel's message encoding is ``msgpack`` and each message is the payload
  exactly as it travelled (``messages.decode(cls, data)``): as JSON their pixels were base64, which cost the
  recorder a JSON encoding and zstd a pass over a third more bytes that compress worse (7 pairs: 23.5 ms and
  3.15 MB against 13.5 ms and 2.21 MB); they are viewed through the JPEG channels below anyway;
* ``publish_time`` = the message's own ``stamp`` (the bus clock), ``sequence`` = its ``seq``, ``log_time`` =
  the lockstep tick current when it arrived (the stamp of the latest ``clock/tick`` seen, ns; realtime runs:
  the monotonic clock at arrival). The robot publishes its state for t_k *before* tick k, so it is logged in
  tick k-1's window; the services' outputs for tick k come after tick k, in its window;
* payloads that are not valid messages of their key (or on a key outside the table) are kept on the same topic
  in a channel of schema ``ballplate.InvalidPayload/1`` (the reason, the payload base64): replay counts them as
  the bus did;
* liveliness tokens (``alive/<node>``, ``clock/participant/<name>/<incarnation>``): ``ballplate.Liveliness/1``
  messages ``{"alive": true|false}`` on the token's key;
* for viewing only, every ``view_every``-th stereo pair also as two ``foxglove.CompressedImage`` (JPEG) channels,
  ``viz/camera/left`` and ``viz/camera/right`` (not bus keys);
* metadata ``ballplate.bus`` (namespace, clock, format) at the start and ``ballplate.recording`` (counts, drops)
  at the end.
"""
from __future__ import annotations

import base64
import functools
import json
import logging
import queue
import re
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgspec
import zenoh
import mcap.writer
import zstandard
from mcap.writer import CompressionType, Writer

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_runtime import diskio
from ballplate_runtime.bus import Node
from ballplate_runtime.realtime import background_thread

log = logging.getLogger("ballplate.bus_record")

FORMAT = "ballplate-bus-mcap/2"
READABLE_FORMATS = ("ballplate-bus-mcap/1", FORMAT)   # /1: stereo pairs as JSON too
FILE_NAME = "bus.mcap"
INVALID_SCHEMA = "ballplate.InvalidPayload/1"
LIVELINESS_SCHEMA = "ballplate.Liveliness/1"
IMAGE_SCHEMA = "foxglove.CompressedImage"
VIEW_TOPIC = "viz/camera/{side}"

ZSTD_LEVEL = 1
"""zstd level of the file's chunks. mcap's Writer calls ``zstandard.compress(chunk)``, i.e. level 3, with no way
to choose: the stereo pairs (noisy, 614 kB each, 50 Hz) cost 15 ms of CPU per pair there against 4.8 ms at
level 1, for a file 18 % larger (measured on a kinematic run, docs/RECORDING.md); the recorder competes with the
stack for the machine's cores, so level 1."""


class _ZstdAtLevel:
    """Stands in for the ``zstandard`` module inside ``mcap.writer`` (the one function it calls)."""

    def __init__(self, level: int):
        self.level = level

    def compress(self, data: bytes) -> bytes:
        return zstandard.ZstdCompressor(level=self.level).compress(data)


mcap.writer.zstandard = _ZstdAtLevel(ZSTD_LEVEL)   # every Writer of this process is this module's

_STOP = object()
_PUT, _TOKEN = 0, 1

_INVALID_JSON_SCHEMA = {
    "title": INVALID_SCHEMA, "type": "object",
    "description": "A payload the bus would reject on this key (or a key outside the table): why, and its bytes",
    "properties": {"reason": {"type": "string"}, "payload": {"type": "string", "contentEncoding": "base64"}},
    "required": ["reason", "payload"]}
_LIVELINESS_JSON_SCHEMA = {
    "title": LIVELINESS_SCHEMA, "type": "object", "description": "A liveliness token appeared (true) or went (false)",
    "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
_IMAGE_JSON_SCHEMA = {   # foxglove.CompressedImage, as Foxglove's JSON schemas define it
    "title": IMAGE_SCHEMA, "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                       "nsec": {"type": "integer", "minimum": 0}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"}}}


@functools.lru_cache(maxsize=None)   # msgspec builds it in ~5 ms: once per class, not per message
def message_json_schema(cls: type[msgs.Message]) -> dict[str, Any]:
    """msgspec's JSON Schema of ``cls`` with the struct itself at the root (Foxglove wants ``"type": "object"``
    there); nested structs stay in ``$defs``, referenced internally as msgspec writes them."""
    full = msgspec.json.schema(cls)
    defs = full["$defs"]
    root = dict(defs[cls.__name__])
    root["title"] = cls.schema_name()
    root["$defs"] = defs
    return root


def _ns(seconds: float) -> int:
    return max(0, int(round(seconds * 1e9)))


class KeyMatcher:
    """Concrete key -> its KeySpec (by the table's patterns, below the namespace)."""

    def __init__(self, namespace: str):
        self.prefix = namespace + "/"
        self._specs = [(re.compile("^" + re.sub(r"\\\{\w+\\\}", "[^/]+", re.escape(k.pattern)) + "$"), k)
                       for k in keys.ALL_KEYS]
        self._cache: dict[str, keys.KeySpec | None] = {}

    def __call__(self, key: str) -> keys.KeySpec | None:
        try:
            return self._cache[key]
        except KeyError:
            pass
        spec = None
        if key.startswith(self.prefix):
            rest = key[len(self.prefix):]
            spec = next((k for rx, k in self._specs if rx.match(rest)), None)
        self._cache[key] = spec
        return spec


class BusRecorder:
    """Writes ``<run_dir>/bus.mcap``. ``attach(node)`` subscribes; ``close()`` finishes the file; ``stats()``."""

    def __init__(self, run_dir: str | Path, *, namespace: str = "ballplate", clock: str = "lockstep",
                 queue_size: int = 50_000, queue_bytes: int = 256 * 1024 * 1024, view_every: int = 5,
                 chunk_size: int = 4 * 1024 * 1024, compression: str = "zstd", min_free: int = 2 * 1024**3,
                 background: bool = False):
        self.path = Path(run_dir) / FILE_NAME
        self.background = background      # the writer thread niced behind the stack (realtime runs)
        self.namespace, self.clock = namespace, clock
        self.view_every = max(0, int(view_every))
        self.max_bytes = queue_bytes
        self.dropped: Counter[str] = Counter()      # key name (or the key itself, if outside the table)
        self.written: Counter[str] = Counter()
        self.invalid: Counter[str] = Counter()
        self.views = 0
        self.writer_cpu = 0.0                       # s of CPU the writer thread used (decode, JSON, zstd, write)
        # the stereo pairs are ~23 MB per second of bus time in the file: below ``min_free`` bytes free on its disk
        # they are no longer written (counted in ``images_skipped``; everything else still is), and a write that
        # fails (a full disk) ends the recording there (``error``), never the run
        self.min_free = min_free
        self.images_skipped = 0
        self.error: str | None = None
        self._free_checked = 0
        self._low = False
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._q: "queue.Queue[Any]" = queue.Queue(maxsize=queue_size)
        self._match = KeyMatcher(namespace)
        self._closed = False
        self._declared: list[Any] = []
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE)
        self._writer.start(profile="", library="ballplate")
        self._writer.add_metadata("ballplate.bus", {
            "format": FORMAT, "namespace": namespace, "clock": clock,
            "log_time": "lockstep: stamp of the latest clock/tick at arrival (ns); realtime: monotonic at arrival",
            "publish_time": "the message's stamp (ns)", "sequence": "the message's seq",
            "keys": json.dumps(keys.key_table(namespace))})
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._tick_ns = 0
        self._n_pairs = 0
        self._json = msgspec.json.Encoder()
        self.first_stamp: float | None = None
        self.last_stamp: float | None = None
        self._thread = threading.Thread(target=self._work, name="bus-record", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ bus side (Zenoh threads)
    def attach(self, node: Node) -> None:
        assert node.session is not None, "open() the node first"
        everything = f"{self.namespace}/**"
        # in the network thread (indirect=False), as the nodes' own subscribers: the transport's order is kept
        self._declared.append(node.session.declare_subscriber(
            everything, zenoh.handlers.Callback(self._on_sample, indirect=False)))
        self._declared.append(node.session.liveliness().declare_subscriber(
            everything, zenoh.handlers.Callback(self._on_token, indirect=False), history=True))

    def _offer(self, item: tuple, size: int, key: str) -> None:
        with self._lock:
            if self._closed:
                return
            if self._queued_bytes + size > self.max_bytes:
                self.dropped[self._name(key)] += 1
                return
            self._queued_bytes += size
        try:
            self._q.put_nowait(item)
        except queue.Full:
            with self._lock:
                self._queued_bytes -= size
                self.dropped[self._name(key)] += 1

    def _count_drop(self, key: str) -> None:
        with self._lock:
            self.dropped[self._name(key)] += 1

    def _name(self, key: str) -> str:
        spec = self._match(key)
        return spec.name if spec is not None else key

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        data = sample.payload.to_bytes()
        key = str(sample.key_expr)
        self._offer((_PUT, key, data, time.monotonic_ns()), len(data), key)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        self._offer((_TOKEN, key, sample.kind == zenoh.SampleKind.PUT, time.monotonic_ns()), 0, key)

    # ------------------------------------------------------------------ writer thread
    def _schema(self, name: str, schema: dict[str, Any]) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return sid

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any], meta: dict[str, str],
                 encoding: str = "json") -> int:
        cid = self._channels.get((topic, schema_name))
        if cid is None:
            cid = self._channels[(topic, schema_name)] = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=self._schema(schema_name, schema), metadata=meta)
        return cid

    def _meta(self, spec: keys.KeySpec | None, schema_name: str) -> dict[str, str]:
        name, _, version = schema_name.partition("/")
        meta = {"schema": name, "version": version}
        if spec is not None:
            meta.update(key_name=spec.name, publisher=spec.publisher, rate=spec.rate)
        return meta

    def _log_time(self, arrival_ns: int) -> int:
        return self._tick_ns if self.clock == "lockstep" else arrival_ns

    def _work(self) -> None:
        if self.background:
            background_thread(log, "bus.mcap writer")
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            try:
                if self.error is None:
                    self._handle(item)
                else:
                    self._count_drop(item[1])
            except OSError as exc:   # the disk: stop writing, say so once
                self.error = f"{diskio.DISK_FULL if diskio.is_disk_full(exc) else 'write failed'}: {exc}"
                log.error("bus recording stopped: %s", self.error)
                self._count_drop(item[1])
            except Exception:   # a recording problem must never take the run down
                log.exception("bus recording: failed to write a message")
            finally:
                if item[0] == _PUT:
                    with self._lock:
                        self._queued_bytes -= len(item[2])
        self.writer_cpu = time.thread_time()
        try:
            self._writer.add_metadata("ballplate.recording", {k: json.dumps(v) for k, v in self.stats().items()})
            self._writer.finish()
        except OSError as exc:   # a full disk: one line (the file ends at its last whole chunk)
            self.error = self.error or f"{diskio.DISK_FULL if diskio.is_disk_full(exc) else 'write failed'}: {exc}"
            log.error("bus recording: %s not finished: %s", self.path.name, exc)
        except Exception:
            log.exception("bus recording: could not finish %s", self.path)
        finally:
            try:
                self._file.close()
            except OSError as exc:
                log.error("bus recording: closing %s: %s", self.path.name, exc)
            self.writer_cpu = time.thread_time()   # with the last chunk (report.json's figure)

    def _handle(self, item: tuple) -> None:
        kind, key, data, arrival = item
        spec = self._match(key)
        if kind == _TOKEN:
            cid = self._channel(key, LIVELINESS_SCHEMA, _LIVELINESS_JSON_SCHEMA, self._meta(spec, LIVELINESS_SCHEMA))
            self._writer.add_message(cid, self._log_time(arrival), b'{"alive":true}' if data else b'{"alive":false}',
                                     self._log_time(arrival))
            self.written[spec.name if spec is not None else key] += 1
            return
        msg = None
        if spec is None or spec.schema is None:
            reason = "a key outside the key table"
        elif len(data) > spec.max_payload:
            reason = f"payload of {len(data)} B over the key's limit of {spec.max_payload} B"
        else:
            try:
                msg = msgs.decode(spec.schema, data)
            except msgs.MessageError as exc:
                reason = str(exc)
            except Exception as exc:   # anything a hostile payload can provoke
                reason = f"undecodable: {type(exc).__name__}"
        name = spec.name if spec is not None else key
        if msg is None:
            cid = self._channel(key, INVALID_SCHEMA, _INVALID_JSON_SCHEMA, self._meta(spec, INVALID_SCHEMA))
            body = self._json.encode({"reason": reason, "payload": base64.b64encode(data).decode()})
            self._writer.add_message(cid, self._log_time(arrival), body, self._log_time(arrival))
            self.invalid[name] += 1
            return
        if isinstance(msg, msgs.ClockTick):
            self._tick_ns = max(self._tick_ns, _ns(msg.stamp))   # (a forged tick back in time moves nothing)
        if isinstance(msg, msgs.StereoImagePair) and self._low_disk():
            self.images_skipped += 1
            return
        tag = msg.schema_name()
        wire = isinstance(msg, msgs.StereoImagePair)   # the payload as it travelled (module docstring)
        cid = self._channel(key, tag, message_json_schema(type(msg)), self._meta(spec, tag),
                            "msgpack" if wire else "json")
        self._writer.add_message(cid, self._log_time(arrival), bytes(data) if wire else self._json.encode(msg),
                                 _ns(msg.stamp), msg.seq & 0xFFFFFFFF)
        self.written[name] += 1
        self.first_stamp = msg.stamp if self.first_stamp is None else min(self.first_stamp, msg.stamp)
        self.last_stamp = msg.stamp if self.last_stamp is None else max(self.last_stamp, msg.stamp)
        if isinstance(msg, msgs.StereoImagePair) and self.view_every:
            self._n_pairs += 1
            if (self._n_pairs - 1) % self.view_every == 0:
                self._view(msg)

    def _low_disk(self) -> bool:
        self._free_checked += 1
        if self._free_checked % 50 == 1:   # once a second of bus time
            self._low = diskio.free_bytes(self.path) < self.min_free
            if self._low and not self.images_skipped:
                log.warning("bus recording: less than %.1f GB free on %s's disk: stereo pairs no longer recorded",
                            self.min_free / 1024**3, self.path)
        return self._low

    def _view(self, msg: msgs.StereoImagePair) -> None:
        import cv2
        import numpy as np

        ns = _ns(msg.stamp)
        for side, pixels in (("left", msg.left), ("right", msg.right)):
            img = np.frombuffer(pixels, np.uint8).reshape(msg.height, msg.width)
            ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), 85])
            if not ok:
                continue
            topic = VIEW_TOPIC.format(side=side)
            cid = self._channel(topic, IMAGE_SCHEMA, _IMAGE_JSON_SCHEMA,
                                {"derived_from": keys.STEREO_IMAGES.key(self.namespace), "every": str(self.view_every)})
            body = self._json.encode({"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
                                      "frame_id": f"camera_{side}", "format": "jpeg",
                                      "data": base64.b64encode(buf.tobytes()).decode()})
            self._writer.add_message(cid, self._log_time(time.monotonic_ns()), body, ns)
        self.views += 1

    # ------------------------------------------------------------------ end
    def close(self, timeout: float = 60.0) -> None:
        """Stop listening, write what is queued, the summary and the drop counts; close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:   # a session already closing
                pass
        self._declared.clear()
        self._q.put(_STOP)      # blocks at most until the writer frees a slot (the queue is bounded)
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("bus recording: writer did not finish in %.0f s; %s may lack its summary", timeout, self.path)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            dropped = dict(self.dropped)
        size = self.path.stat().st_size if self.path.exists() else 0
        span = (self.last_stamp - self.first_stamp) if self.first_stamp is not None and self.last_stamp is not None \
            else 0.0
        return {"file": self.path.name, "messages": sum(self.written.values()), "by_key": dict(self.written),
                "invalid": dict(self.invalid), "dropped": sum(dropped.values()), "dropped_by_key": dropped,
                "views": self.views, "images_skipped": self.images_skipped, "error": self.error, "bytes": size, "bus_time": span, "writer_cpu": round(self.writer_cpu, 3)}
