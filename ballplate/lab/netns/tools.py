"""The command line run inside namespaces (``python -m ballplate.lab.netns ...``): the Zenoh probes
``zenoh-echo`` and ``zenoh-ping`` (JSON report on stdout), both connecting to ``BALLPLATE_ZENOH_CONNECT``, and
``cleanup PREFIX`` (:func:`~.host.cleanup`)."""
from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

from .host import cleanup

_PROBE_HDR = 16  # seq (int64) + send time (int64 ns)


def _probe_session(connect: str | None):
    import zenoh
    from ballplate_runtime.bus import BusConfig

    cfg = BusConfig.from_env(connect=[connect] if connect else None)
    deadline = time.monotonic() + 20
    while True:
        try:
            return zenoh.open(cfg.zenoh_config())
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _probe_echo(args: argparse.Namespace) -> int:
    """Republish every sample of ``<key>/ping`` on ``<key>/pong``, unchanged, until SIGTERM."""
    import queue

    import zenoh
    from ballplate_runtime.bus import stop_on_signals

    stop = stop_on_signals()
    session = _probe_session(args.connect)
    q: "queue.Queue[bytes]" = queue.Queue()
    pub = session.declare_publisher(f"{args.key}/pong", congestion_control=zenoh.CongestionControl.BLOCK)
    sub = session.declare_subscriber(f"{args.key}/ping",
                                     zenoh.handlers.Callback(lambda s: q.put(s.payload.to_bytes()), indirect=False))
    n = 0
    try:
        while not stop.is_set():
            try:
                data = q.get(timeout=0.2)
            except queue.Empty:
                continue
            pub.put(data)
            n += 1
    finally:
        sub.undeclare()
        pub.undeclare()
        session.close()
    print(json.dumps({"echoed": n}), flush=True)
    return 0


def _probe_ping(args: argparse.Namespace) -> int:
    """Send ``count`` messages of ``size`` bytes to ``<key>/ping`` with at most ``window`` unanswered, collect
    the echoes from ``<key>/pong``; print a JSON report (received, in order, duplicates, RTT in ms)."""
    import queue
    import statistics
    import struct

    import zenoh

    session = _probe_session(args.connect)
    q: "queue.Queue[tuple[int, int, int]]" = queue.Queue()

    def on_pong(s: "zenoh.Sample") -> None:
        b = s.payload.to_bytes()
        seq, t0 = struct.unpack_from("<qq", b)
        q.put((seq, t0, time.monotonic_ns()))

    pub = session.declare_publisher(f"{args.key}/ping", congestion_control=zenoh.CongestionControl.BLOCK)
    sub = session.declare_subscriber(f"{args.key}/pong", zenoh.handlers.Callback(on_pong, indirect=False))
    size = max(args.size, _PROBE_HDR)
    pad = os.urandom(size - _PROBE_HDR)  # incompressible (Zenoh may compress links)

    def send(seq: int) -> None:
        pub.put(struct.pack("<qq", seq, time.monotonic_ns()) + pad)

    report: dict[str, Any] = {"count": args.count, "size": size, "window": args.window}
    try:
        # warm-up: until the echo's subscription has reached the router, pings go nowhere
        deadline = time.monotonic() + args.timeout
        ready = False
        while not ready and time.monotonic() < deadline:
            send(-1)
            try:
                while True:
                    seq, _, _ = q.get(timeout=0.2)
                    if seq == -1:
                        ready = True
                        break
            except queue.Empty:
                pass
        if not ready:
            report["error"] = "no echo answered the warm-up pings"
            print(json.dumps(report), flush=True)
            return 1
        while True:  # drain late warm-up echoes
            try:
                q.get(timeout=0.3)
            except queue.Empty:
                break
        got: list[int] = []
        rtts: list[float] = []
        sent = 0
        t_start = time.monotonic()
        deadline = t_start + args.timeout
        while len(got) < args.count and time.monotonic() < deadline:
            while sent < args.count and sent - len(got) < args.window:
                send(sent)
                sent += 1
            try:
                seq, t0, t1 = q.get(timeout=0.5)
            except queue.Empty:
                continue
            if seq < 0:
                continue
            got.append(seq)
            rtts.append((t1 - t0) / 1e6)
        elapsed = time.monotonic() - t_start
        report.update(sent=sent, received=len(got), in_order=got == sorted(got),
                      duplicates=len(got) - len(set(got)), missing=args.count - len(set(got)),
                      elapsed_s=round(elapsed, 3))
        if rtts:
            s = sorted(rtts)
            report["rtt_ms"] = {"min": round(s[0], 3), "median": round(statistics.median(s), 3),
                                "p99": round(s[min(len(s) - 1, int(0.99 * len(s)))], 3), "max": round(s[-1], 3)}
    finally:
        sub.undeclare()
        pub.undeclare()
        session.close()
    print(json.dumps(report), flush=True)
    return 0 if report.get("missing") == 0 else 1


def _cmd_cleanup(args: argparse.Namespace) -> int:
    for ns in cleanup(args.prefix):
        print(f"deleted {ns}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ballplate.lab.netns", description="Zenoh probes for namespace runs.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cleanup", help="delete the namespaces <PREFIX>-* of a killed run")
    c.add_argument("prefix", help="the Topology prefix (printed in its log line, e.g. bpn12345ab12)")
    c.set_defaults(func=_cmd_cleanup)
    for name, fn in (("zenoh-echo", _probe_echo), ("zenoh-ping", _probe_ping)):
        p = sub.add_parser(name, help=(fn.__doc__ or "").split("\n")[0])
        p.add_argument("--connect", default=None, help="Zenoh endpoint (default: BALLPLATE_ZENOH_CONNECT)")
        p.add_argument("--key", default="netns_probe", help="key prefix")
        p.set_defaults(func=fn)
        if name == "zenoh-ping":
            p.add_argument("--count", type=int, default=100)
            p.add_argument("--size", type=int, default=64)
            p.add_argument("--window", type=int, default=1, help="messages in flight (1: one round trip at a time)")
            p.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args(argv)
    if args.cmd != "cleanup":
        import zenoh
        zenoh.init_log_from_env_or("error")
    return int(args.func(args))
