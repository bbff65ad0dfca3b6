"""A user-space TCP proxy that adds a fixed one-way delay (tc netem is not in this kernel).

Every connection accepted on ``listen`` is forwarded to ``target``. Each chunk read from either side is
scheduled for ``arrival + delay`` and written to the other side at that time, in arrival order: a chunk
never waits for the chunks before it to be delayed (no per-chunk serial sleep), so the proxy adds latency
without throttling throughput (bounded only by ``max_buffer`` bytes in flight per direction, which applies
backpressure to the sender when a receiver stops reading). Half-closes (EOF) are delayed like data.

Command line::

    python -m ballplate.lab.delay_proxy --listen 127.0.0.1:7447 --target 10.201.4.1:7447 --delay-ms 10

prints one line ``delay_proxy: listening on HOST:PORT -> HOST:PORT (delay X ms)`` on stdout when it is
ready (``--listen HOST:0`` picks a free port and prints it), and exits 0 on SIGTERM/SIGINT. Endpoints may
be written ``HOST:PORT`` or Zenoh-style ``tcp/HOST:PORT``. A Zenoh client then connects to the proxy
(``BALLPLATE_ZENOH_CONNECT=tcp/127.0.0.1:7447``) instead of the router.

In-process use (tests, tools)::

    with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 7447), delay_ms=10).running() as p:
        ...  # connect to ("127.0.0.1", p.port)
"""
from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import logging
import signal
import socket
import sys
import threading
from dataclasses import dataclass, field
from typing import Callable, Iterator

log = logging.getLogger("ballplate.lab.delay_proxy")

CHUNK = 256 * 1024
DEFAULT_MAX_BUFFER = 32 * 1024 * 1024


def parse_hostport(s: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``HOST:PORT``, ``tcp/HOST:PORT``, ``:PORT`` or ``PORT`` -> (host, port)."""
    s = s.strip()
    if "/" in s:
        proto, _, s = s.partition("/")
        if proto != "tcp":
            raise ValueError(f"only tcp endpoints can be proxied, not {proto!r}")
    host, sep, port = s.rpartition(":")
    if not sep:
        host, port = "", s
    host = host.strip("[]") or default_host
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"bad endpoint {s!r}: expected HOST:PORT") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"bad port {p}")
    return host, p


@dataclass
class Stats:
    connections: int = 0
    active: int = 0
    bytes_up: int = 0      # listen side -> target
    bytes_down: int = 0    # target -> listen side
    failed_connects: int = 0


class _Direction:
    """One direction of one connection: a FIFO of (due time, chunk); a reader fills it, a writer drains it
    at each chunk's due time. Due times are non-decreasing, so FIFO order is both arrival and due order."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float,
                 max_buffer: int, stats: Stats, up: bool, tap: "Callable[[bool, bytes], None] | None" = None):
        self.reader, self.writer, self.delay, self.tap = reader, writer, delay, tap
        self.max_buffer, self.stats, self.up = max_buffer, stats, up
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.buffered = 0
        self.have = asyncio.Event()
        self.space = asyncio.Event()
        self.space.set()

    async def read_side(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            data = await self.reader.read(CHUNK)
            self.queue.append((loop.time() + self.delay, data))
            self.have.set()
            if not data:             # EOF: queued like data, so it is delayed too
                return
            self.buffered += len(data)
            while self.buffered > self.max_buffer:
                self.space.clear()
                await self.space.wait()

    async def write_side(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while not self.queue:
                self.have.clear()
                await self.have.wait()
            due, data = self.queue.popleft()
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            if not data:
                if self.writer.can_write_eof():
                    self.writer.write_eof()
                return
            self.writer.write(data)
            if self.tap is not None:
                self.tap(self.up, data)
            self.buffered -= len(data)
            if self.up:
                self.stats.bytes_up += len(data)
            else:
                self.stats.bytes_down += len(data)
            if self.buffered <= self.max_buffer:
                self.space.set()
            await self.writer.drain()

    async def run(self) -> None:
        await _all_or_nothing(self.read_side(), self.write_side())


async def _all_or_nothing(*coros) -> None:
    """Run ``coros`` concurrently; if one fails, cancel the others and re-raise (plain gather would leave
    them running)."""
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        for t in done:
            if not t.cancelled() and t.exception() is not None:
                raise t.exception()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


@dataclass
class DelayProxy:
    """``listen`` -> ``target`` with ``delay_ms`` added to every chunk in each direction
    (``down_delay_ms``: a different delay for target -> listen side; defaults to ``delay_ms``)."""

    listen: tuple[str, int]
    target: tuple[str, int]
    delay_ms: float = 10.0
    down_delay_ms: float | None = None
    max_buffer: int = DEFAULT_MAX_BUFFER
    stats: Stats = field(default_factory=Stats)
    # called with (up, chunk) for every chunk forwarded (in the proxy's thread): a capture of the link's bytes
    tap: "Callable[[bool, bytes], None] | None" = None

    def __post_init__(self) -> None:
        if self.delay_ms < 0 or (self.down_delay_ms is not None and self.down_delay_ms < 0):
            raise ValueError("delay must be >= 0")
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self.port: int | None = None

    # ---------------------------------------------------------------- asyncio API
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._server = await asyncio.start_server(self._handle, self.listen[0], self.listen[1],
                                                  reuse_address=True)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self._writers.add(c_writer)
        _nodelay(c_writer)
        t_writer = None
        try:
            try:
                t_reader, t_writer = await asyncio.open_connection(*self.target)
            except OSError as exc:
                self.stats.failed_connects += 1
                log.warning("cannot reach target %s:%d: %s", *self.target, exc)
                return
            self._writers.add(t_writer)
            _nodelay(t_writer)
            self.stats.connections += 1
            self.stats.active += 1
            up = self.delay_ms / 1000.0
            down = (self.delay_ms if self.down_delay_ms is None else self.down_delay_ms) / 1000.0
            try:
                await _all_or_nothing(
                    _Direction(c_reader, t_writer, up, self.max_buffer, self.stats, True, self.tap).run(),
                    _Direction(t_reader, c_writer, down, self.max_buffer, self.stats, False, self.tap).run())
            finally:
                self.stats.active -= 1
        except (OSError, asyncio.IncompleteReadError) as exc:
            log.debug("connection ended: %s", exc)
        except asyncio.CancelledError:
            pass  # aclose(): end quietly (start_server's callback logs a cancelled handler as an error)
        finally:
            for w in (c_writer, t_writer):
                if w is None:
                    continue
                self._writers.discard(w)
                with contextlib.suppress(Exception):
                    w.close()
            self._tasks.discard(task)

    async def aclose(self) -> None:
        if self._server is not None:
            self._server.close()
        for w in list(self._writers):
            with contextlib.suppress(Exception):
                w.transport.abort()
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.wait_closed()

    async def serve(self, stop: asyncio.Event) -> None:
        """Start (if needed), serve until ``stop`` is set, close."""
        if self._server is None:
            await self.start()
        try:
            await stop.wait()
        finally:
            await self.aclose()

    # ---------------------------------------------------------------- thread API
    def start_in_thread(self) -> "DelayProxy":
        """Run the proxy on its own event loop in a daemon thread; returns once it listens."""
        ready = threading.Event()
        errors: list[BaseException] = []

        def main() -> None:
            async def amain() -> None:
                self._stop = asyncio.Event()
                try:
                    await self.start()
                except BaseException as exc:
                    errors.append(exc)
                    ready.set()
                    return
                ready.set()
                await self.serve(self._stop)

            asyncio.run(amain())

        self._thread = threading.Thread(target=main, name="delay-proxy", daemon=True)
        self._thread.start()
        ready.wait()
        if errors:
            raise errors[0]
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
        self._thread = None

    @contextlib.contextmanager
    def running(self) -> Iterator["DelayProxy"]:
        self.start_in_thread()
        try:
            yield self
        finally:
            self.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ballplate.lab.delay_proxy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", required=True, help="HOST:PORT (or tcp/HOST:PORT) to accept on; port 0 = any")
    ap.add_argument("--target", required=True, help="HOST:PORT (or tcp/HOST:PORT) to forward to")
    ap.add_argument("--delay-ms", type=float, default=10.0, help="one-way delay added in each direction")
    ap.add_argument("--down-delay-ms", type=float, default=None,
                    help="delay for target -> listen side, if different from --delay-ms")
    ap.add_argument("--max-buffer", type=int, default=DEFAULT_MAX_BUFFER,
                    help="bytes in flight per direction before the sender is paused")
    ap.add_argument("--log", default="INFO")
    args = ap.parse_args(argv)
    from ballplate_runtime.logs import LOG_DATEFMT, log_format

    logging.basicConfig(level=args.log.upper(), stream=sys.stderr, format=log_format("delay-proxy"),
                        datefmt=LOG_DATEFMT)
    try:
        proxy = DelayProxy(parse_hostport(args.listen, "0.0.0.0"), parse_hostport(args.target),
                           args.delay_ms, args.down_delay_ms, args.max_buffer)
    except ValueError as exc:
        ap.error(str(exc))

    async def amain() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await proxy.start()
        down = proxy.delay_ms if proxy.down_delay_ms is None else proxy.down_delay_ms
        print(f"delay_proxy: listening on {proxy.listen[0]}:{proxy.port} -> {proxy.target[0]}:{proxy.target[1]} "
              f"(delay {proxy.delay_ms:g} ms up, {down:g} ms down)", flush=True)
        await proxy.serve(stop)

    try:
        asyncio.run(amain())
    except OSError as exc:
        sys.stderr.write(f"delay_proxy: {exc}\n")
        return 1
    s = proxy.stats
    log.info("stopped: %d connections, %d B up, %d B down, %d failed connects",
             s.connections, s.bytes_up, s.bytes_down, s.failed_connects)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
