"""Network impairment (issue #6): namespaces as hosts, nftables loss, the delay proxy.

Tests marked ``netns`` need root, ``ip netns`` and (for loss) ``nft``; they skip with the reason otherwise.
Every topology is torn down by its fixture (processes stopped, namespaces deleted), also when a test fails,
and the fixture checks that nothing is left. The delay proxy's own tests run on loopback without root.

No wall-clock deadlines are asserted: the only timing checks are lower bounds (an RTT through a delay
proxy is at least the delay it adds).
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ballplate.lab.delay_proxy import DelayProxy, parse_hostport
from ballplate.lab.netns import Topology
from ballplate.lab.netns import host as netns

NAMES = ["router", "robot", "servo", "highlevel"]
PORT = 7447


def _require(nft: bool = False) -> None:
    reason = netns.unavailable_reason(nft=nft)
    if reason:
        pytest.skip(reason)


def _namespaces() -> set[str]:
    out = subprocess.run([netns.system_tool("ip") or "ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def _make_topology(nft: bool):
    _require(nft=nft)
    topo = Topology(NAMES, prefix=f"bpt{os.getpid() % 100000}{secrets.token_hex(2)}")
    try:
        topo.up()
        yield topo
    finally:
        names = [topo.ns(n) for n in topo.names]
        topo.close()
        left = _namespaces() & set(names)
        assert not left, f"namespaces left behind: {left}"
        shm = list(Path("/dev/shm").glob(f"{topo.prefix}-*"))
        assert not shm, f"shared-memory directories left behind: {shm}"


@pytest.fixture
def topo():
    yield from _make_topology(nft=False)


@pytest.fixture
def lossy_topo():
    yield from _make_topology(nft=True)


def _ping(topo: Topology, ns: str, connect: str, *, count: int, size: int = 64, window: int = 1,
          key: str = "netns_probe", timeout: float = 120) -> dict:
    p = topo.python(ns, ["-m", "ballplate.lab.netns", "zenoh-ping", "--connect", connect, "--key", key,
                         "--count", str(count), "--size", str(size), "--window", str(window),
                         "--timeout", str(timeout)], stdout=subprocess.PIPE)
    out, _ = p.communicate(timeout=timeout + 30)
    lines = out.decode().strip().splitlines()
    assert lines, f"zenoh-ping printed nothing (exit {p.returncode})"
    return json.loads(lines[-1])


def _echo(topo: Topology, ns: str, connect: str, key: str = "netns_probe") -> subprocess.Popen:
    return topo.python(ns, ["-m", "ballplate.lab.netns", "zenoh-echo", "--connect", connect, "--key", key],
                       stdout=subprocess.DEVNULL)


def _complete(report: dict) -> None:
    assert "error" not in report, report
    assert report["received"] == report["count"], report
    assert report["missing"] == 0 and report["duplicates"] == 0, report
    assert report["in_order"], report


# ---------------------------------------------------------------------------------------------- (a) topology
@pytest.mark.netns
def test_topology_layout_and_routing(topo):
    # every leaf has its own link to the hub; nothing was added to the host's namespace
    for leaf in ("robot", "servo", "highlevel"):
        lk = topo.link(leaf)
        addrs = topo.run(leaf, ["ip", "-br", "-4", "addr", "show", "dev", lk.leaf_if]).stdout
        assert lk.leaf_ip in addrs
        hub = topo.run("router", ["ip", "-br", "-4", "addr", "show", "dev", lk.hub_if]).stdout
        assert lk.hub_ip in hub
        assert topo.endpoint(leaf) == f"tcp/{lk.hub_ip}:{PORT}"
    assert topo.endpoint("router") == f"tcp/127.0.0.1:{PORT}"
    host_links = subprocess.run(["ip", "-br", "link"], capture_output=True, text=True).stdout
    assert not any(lk.hub_if in host_links.split() for lk in topo.links.values())

    # a leaf reaches another leaf through the hub (forwarding), using sockets made inside the namespaces
    srv = topo.socket("servo")
    srv.bind((topo.addr("servo"), 9100))
    srv.listen()
    topo.wait_tcp("robot", topo.addr("servo"), 9100)
    srv.close()


@pytest.mark.netns
def test_zenoh_pubsub_across_namespaces(topo):
    """Router in its namespace; an echo in 'robot', a pinger in 'highlevel': every message makes the round
    trip robot <-> router <-> highlevel, and its bytes really cross the links (no shared-memory bypass)."""
    lossless = netns.unavailable_reason(nft=True) is None
    topo.start_router("router", PORT)
    on_robot_link = topo.add_counter("router", peer="robot") if lossless else None
    _echo(topo, "robot", topo.endpoint("robot"))
    rtt = _ping(topo, "highlevel", topo.endpoint("highlevel"), count=200)
    _complete(rtt)
    burst = _ping(topo, "highlevel", topo.endpoint("highlevel"), count=2000, size=1024, window=200)
    _complete(burst)
    images = _ping(topo, "highlevel", topo.endpoint("highlevel"), count=20, size=307_200, window=4)
    _complete(images)
    conns = topo.run("robot", ["ss", "-tn", "state", "established"]).stdout
    assert f"{topo.link('robot').hub_ip}:{PORT}" in conns
    if on_robot_link is not None:
        # the echoes of 20 images (6 MB) alone crossed the robot link: Zenoh did not use shared memory
        assert on_robot_link.bytes() > 20 * 307_200
        assert on_robot_link.packets() > 20 * 307_200 / 1500   # MTU-sized frames (no segment offload)


@pytest.mark.netns
def test_teardown_after_failure_kills_processes_and_deletes_namespaces():
    _require()
    topo = Topology(["router", "robot"], prefix=f"bpt{os.getpid() % 100000}{secrets.token_hex(2)}")
    names = [topo.ns(n) for n in topo.names]
    with pytest.raises(RuntimeError, match="boom"):
        with topo:
            p = topo.spawn("robot", ["sleep", "600"])
            assert _namespaces() >= set(names)
            raise RuntimeError("boom")
    assert p.poll() is not None
    assert not (_namespaces() & set(names))
    topo.close()  # idempotent


# ---------------------------------------------------------------------------------------------- (b) loss
@pytest.mark.netns
def test_two_percent_loss_on_a_link_and_zenoh_still_reliable(lossy_topo):
    topo = lossy_topo
    rule = topo.add_loss("router", 2.0, peer="robot")        # everything robot -> router (the image link)

    # UDP: N datagrams robot -> router, sockets made inside the namespaces, a receiver thread with a big buffer
    n = 3000
    rx = topo.socket("router", socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 16 << 20)
    rx.bind((topo.link("robot").hub_ip, 9200))
    rx.settimeout(0.2)
    tx = topo.socket("robot", socket.AF_INET, socket.SOCK_DGRAM)
    got: set[int] = set()
    sender_done = threading.Event()

    def receive() -> None:
        idle_since = None
        while True:
            try:
                data = rx.recv(2048)
            except socket.timeout:
                if sender_done.is_set():
                    idle_since = idle_since or time.monotonic()
                    if time.monotonic() - idle_since > 1.0:
                        return
                continue
            got.add(int.from_bytes(data[:4], "little"))

    th = threading.Thread(target=receive)
    th.start()
    pad = os.urandom(200)
    try:
        for i in range(n):
            tx.sendto(i.to_bytes(4, "little") + pad, (topo.link("robot").hub_ip, 9200))
            if i % 50 == 49:
                time.sleep(0.001)
    finally:
        sender_done.set()
        th.join(30)
        rx.close()
        tx.close()
    lost = n - len(got)
    dropped = rule.dropped()
    print(f"UDP: {lost}/{n} lost ({100 * lost / n:.2f} %), nft dropped {dropped}")
    assert lost == dropped, "every lost datagram was dropped by the loss rule (and nothing else)"
    assert 0.01 * n <= lost <= 0.035 * n, f"loss {lost / n:.2%} outside [1 %, 3.5 %] for a 2 % rule"

    # Zenoh over TCP through the same lossy link: everything arrives, in order
    topo.start_router("router", PORT)
    _echo(topo, "robot", topo.endpoint("robot"))
    before = rule.dropped()
    burst = _ping(topo, "highlevel", topo.endpoint("highlevel"), count=2000, size=1024, window=200)
    _complete(burst)
    images = _ping(topo, "highlevel", topo.endpoint("highlevel"), count=30, size=307_200, window=4)
    _complete(images)
    tcp_dropped = rule.dropped() - before
    print(f"Zenoh: {burst['received']} + {images['received']} messages in order, {tcp_dropped} TCP packets dropped")
    assert tcp_dropped > 0, "the rule hit the Zenoh traffic too"


@pytest.mark.netns
def test_loss_rule_limited_to_a_port(lossy_topo):
    """``dport=`` hits only that port: UDP to another port on the same link is untouched."""
    topo = lossy_topo
    rule = topo.add_loss("router", 50.0, peer="robot", dport=9301, proto="udp")
    seen = topo.add_counter("router", peer="robot", proto="udp")
    rx_hit = topo.socket("router", socket.AF_INET, socket.SOCK_DGRAM)
    rx_free = topo.socket("router", socket.AF_INET, socket.SOCK_DGRAM)
    for s, port in ((rx_hit, 9301), (rx_free, 9302)):
        s.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 8 << 20)
        s.bind((topo.link("robot").hub_ip, port))
        s.setblocking(False)
    tx = topo.socket("robot", socket.AF_INET, socket.SOCK_DGRAM)
    n = 400
    for i in range(n):
        tx.sendto(b"x" * 64, (topo.link("robot").hub_ip, 9301))
        tx.sendto(b"x" * 64, (topo.link("robot").hub_ip, 9302))
    counts = {rx_hit: 0, rx_free: 0}
    deadline = time.monotonic() + 30          # a patience limit, not a timing assertion
    while time.monotonic() < deadline:
        for s in counts:
            try:
                while True:
                    s.recv(2048)
                    counts[s] += 1
            except BlockingIOError:
                pass
        if counts[rx_free] == n and counts[rx_hit] + rule.dropped() == n:
            break
        time.sleep(0.05)
    hit, free = counts[rx_hit], counts[rx_free]
    for s in (rx_hit, rx_free, tx):
        s.close()
    assert free == n
    assert hit == n - rule.dropped()
    assert 0.3 * n < rule.dropped() < 0.7 * n
    assert seen.packets() == 2 * n     # the counter sits before the loss rule: it saw everything offered
    rule.remove()
    assert rule.handles == ()


# ---------------------------------------------------------------------------------------------- (c) delay
@pytest.mark.netns
def test_delay_proxy_adds_its_delay_to_a_zenoh_round_trip(topo):
    """A 10 ms proxy in the high level's namespace in front of the router: the ping's round trip crosses it
    twice (request and echo), so it takes at least 20 ms more than the delay-free path. All messages arrive
    in order."""
    delay_ms = 10.0
    topo.start_router("router", PORT)
    _echo(topo, "robot", topo.endpoint("robot"))
    px = topo.start_delay_proxy("highlevel", PORT, topo.router_addr("highlevel", PORT), delay_ms)
    assert px.endpoint == f"tcp/127.0.0.1:{PORT}"

    direct = _ping(topo, "servo", topo.endpoint("servo"), count=50, key="netns_probe")
    _complete(direct)
    delayed = _ping(topo, "highlevel", px.endpoint, count=50)
    _complete(delayed)
    print(f"RTT direct {direct['rtt_ms']}, through the {delay_ms:g} ms proxy {delayed['rtt_ms']}")
    assert delayed["rtt_ms"]["min"] >= 2 * delay_ms

    burst = _ping(topo, "highlevel", px.endpoint, count=3000, size=512, window=3000)
    _complete(burst)
    images = _ping(topo, "highlevel", px.endpoint, count=20, size=307_200, window=20)
    _complete(images)
    assert images["rtt_ms"]["min"] >= 2 * delay_ms
    assert px.proc.poll() is None
    assert px.stop() == 0          # SIGTERM: clean exit


@pytest.mark.netns
def test_paper_test1_wiring_loss_and_delay_together(lossy_topo):
    """The layout the integrator uses: 2 % loss on robot -> router (the image link), 10 ms each way between
    the high level and the router. An image-sized echo from the robot to the high level arrives complete."""
    topo = lossy_topo
    topo.start_router("router", PORT)
    loss = topo.add_loss("router", 2.0, peer="robot", dport=PORT)
    px = topo.start_delay_proxy("highlevel", PORT, topo.router_addr("highlevel", PORT), 10)
    # started the way a launcher would: its own Popen around topo.command()
    echo = subprocess.Popen(topo.command("robot", [sys.executable, "-m", "ballplate.lab.netns", "zenoh-echo"]),
                            env={**os.environ, **topo.bus_env("robot")}, stdout=subprocess.DEVNULL)
    try:
        r = _ping(topo, "highlevel", px.endpoint, count=50, size=307_200, window=2)
    finally:
        echo.terminate()
        echo.wait(20)
    _complete(r)
    assert r["rtt_ms"]["min"] >= 20
    assert loss.dropped() > 0
    d = topo.describe()
    assert [(x["ns"], x["percent"]) for x in d["loss"]] == [("router", 2.0)]
    assert [(x["ns"], x["delay_ms"]) for x in d["delay_proxies"]] == [("highlevel", 10)]
    json.dumps(d)


def test_unavailable_reason_names_the_missing_privilege(monkeypatch):
    monkeypatch.setattr(netns, "_REASONS", {})
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "root" in netns.unavailable_reason()
    assert "root" in netns.unavailable_reason(nft=True)


@pytest.mark.netns
def test_cleanup_deletes_a_killed_runs_namespaces():
    _require()
    topo = Topology(["router", "robot"], prefix=f"bpt{os.getpid() % 100000}{secrets.token_hex(2)}")
    topo.up()
    try:
        topo.spawn("robot", ["sleep", "600"])
        assert sorted(netns.cleanup(topo.prefix)) == sorted(topo.ns(n) for n in topo.names)
        assert not (_namespaces() & {topo.ns(n) for n in topo.names})
    finally:
        topo.close()


# ---------------------------------------------------------------------------------------------- proxy, loopback
class _EchoServer:
    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(c,), daemon=True).start()

    @staticmethod
    def _serve(c: socket.socket) -> None:
        with c:
            while data := c.recv(65536):
                c.sendall(data)

    def close(self) -> None:
        self.sock.close()


def _recv_exact(s: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        assert chunk, "connection closed early"
        buf += chunk
    return bytes(buf)


def test_parse_hostport():
    assert parse_hostport("tcp/10.201.3.1:7447") == ("10.201.3.1", 7447)
    assert parse_hostport("127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_hostport(":7447", "0.0.0.0") == ("0.0.0.0", 7447)
    with pytest.raises(ValueError):
        parse_hostport("udp/1.2.3.4:5")
    with pytest.raises(ValueError):
        parse_hostport("host:notaport")


def test_delay_proxy_loopback_order_and_delay():
    echo = _EchoServer()
    try:
        with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", echo.port), delay_ms=5).running() as px:
            with socket.create_connection(("127.0.0.1", px.port)) as s:
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                for i in range(10):                       # each round trip crosses the proxy twice
                    t0 = time.monotonic()
                    s.sendall(i.to_bytes(4, "little"))
                    assert _recv_exact(s, 4) == i.to_bytes(4, "little")
                    assert time.monotonic() - t0 >= 2 * 0.005
                # a stream of many small writes and a few large ones comes back byte for byte, in order
                payload = b"".join(i.to_bytes(4, "little") for i in range(20000)) + os.urandom(3 << 20)
                back = bytearray()
                reader = threading.Thread(target=lambda: back.extend(_recv_exact(s, len(payload))))
                reader.start()
                for k in range(0, len(payload), 1000):
                    s.sendall(payload[k:k + 1000])
                reader.join(60)
                assert bytes(back) == payload
            assert px.stats.bytes_up >= len(payload) and px.stats.bytes_down >= len(payload)
    finally:
        echo.close()


def test_delay_proxy_cli_ready_line_and_sigterm():
    echo = _EchoServer()
    p = subprocess.Popen([sys.executable, "-m", "ballplate.lab.delay_proxy", "--listen", "127.0.0.1:0",
                          "--target", f"tcp/127.0.0.1:{echo.port}", "--delay-ms", "3"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("delay_proxy: listening on 127.0.0.1:"), line
        port = int(line.split()[3].rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port)) as s:
            s.sendall(b"hello")
            assert _recv_exact(s, 5) == b"hello"
            p.send_signal(signal.SIGTERM)
            assert p.wait(20) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        echo.close()
