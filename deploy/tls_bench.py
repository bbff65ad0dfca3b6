#!/usr/bin/env python3
"""What mutual TLS costs (issue #15): a zenoh-python router in its own process and an echo client, as
``ballplate.lab.bench.zenoh_rtt_us``; session open time (10) and round trips of 64 B (200) and a stereo pair (50),
plain TCP (shared memory on and off), mutual TLS, and mutual TLS with the generated ACL.

    python deploy/tls_bench.py SCRATCH_DIR        # certificates go to SCRATCH_DIR/sec
"""
import json, statistics, subprocess, sys, time, os
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import zenoh
from ballplate import security
from ballplate_runtime.bus import BusConfig
from ballplate.stack import free_port

if len(sys.argv) != 2:
    raise SystemExit(f"usage: {sys.argv[0]} SCRATCH_DIR")
out = sys.argv[1]
st = security.write_secure_config(out + "/sec")
PY = sys.executable
ROUTER = "import sys,time; from ballplate_runtime.bus import open_router; r=open_router([sys.argv[1]], sys.argv[2] or None); time.sleep(1e6)"
ECHO = ("import sys,time,json; import zenoh; from ballplate_runtime.bus import BusConfig;"
        "b=BusConfig(connect=[sys.argv[1]], **json.loads(sys.argv[2])); b.lease=10.0; s=zenoh.open(b.zenoh_config());"
        "p=s.declare_publisher(sys.argv[4]); sub=s.declare_subscriber(sys.argv[3], lambda x: p.put(x.payload)); time.sleep(1e6)")

def wait_port(port):
    import socket
    for _ in range(200):
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close(); return
        except OSError:
            time.sleep(0.05)

def case(proto, tls, zconf, shm=True, echo_tls=None, ping='bench/ping', pong='bench/pong', sizes=((64, 200), (2 * 640 * 480 + 200, 50))):
    port = free_port(); ep = f"{proto}/127.0.0.1:{port}"
    r = subprocess.Popen([PY, "-c", ROUTER, ep, zconf or ""]); wait_port(port); time.sleep(0.5)
    e = subprocess.Popen([PY, "-c", ECHO, ep, json.dumps(echo_tls if echo_tls is not None else tls), ping, pong])
    opens = []
    try:
        for _ in range(10):
            b = BusConfig(connect=[ep], **tls)
            t0 = time.perf_counter(); s = zenoh.open(b.zenoh_config()); opens.append((time.perf_counter() - t0) * 1e3); s.close()
        b = BusConfig(connect=[ep], **tls)
        c = b.zenoh_config()
        if not shm:
            c.insert_json5("transport/shared_memory/enabled", "false")
        s = zenoh.open(c)
        import threading
        ev = threading.Event()
        s.declare_subscriber(pong, lambda x: ev.set())
        pub = s.declare_publisher(ping)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:          # until the echo answers
            ev.clear(); pub.put(b"w")
            if ev.wait(0.5): break
        else:
            raise RuntimeError("echo never answered")
        res = {}
        for size, n in sizes:
            data = b"x" * size; rtts = []
            for i in range(n + 10):
                ev.clear(); t0 = time.perf_counter(); pub.put(data)
                if not ev.wait(10): continue   # lost (counted out)
                if i >= 10: rtts.append((time.perf_counter() - t0) * 1e6)
            rtts.sort()
            res[size] = (statistics.median(rtts), rtts[int(0.99 * len(rtts)) - 1])
        s.close()
        return statistics.median(opens), sorted(opens)[-2], res
    finally:
        e.terminate(); r.terminate(); e.wait(); r.wait()


d = st.directory.resolve()
tls_only = out + "/tls_only.json5"
Path = __import__("pathlib").Path
Path(tls_only).write_text(json.dumps({"mode": "router", "scouting": {"multicast": {"enabled": False}},
    "transport": {"link": {"tls": security.tls_block(str(d))}, "shared_memory": {"enabled": False}}}))
results = {}
results["tcp (shm on, as unsecured)"] = case("tcp", {}, None)
results["tcp, shm off"] = case("tcp", {}, None, shm=False)
results["tls mTLS, shm off, no ACL"] = case("tls", st.tls("launcher"), tls_only, shm=False)
results["tls mTLS + ACL (secured router.json5), 64 B"] = case(
    "tls", st.tls("high-level"), str(st.router_config_file), shm=False, echo_tls=st.tls("servo"),
    ping="ballplate/servo/plate_setpoint", pong="ballplate/servo/status", sizes=((64, 200),))
for k, (om, omax, res) in results.items():
    print(f"{k}: session open median {om:.1f} ms (2nd worst {omax:.1f}); " +
          "; ".join(f"{sz} B rtt median {m:.0f} us p99 {p:.0f} us" for sz, (m, p) in res.items()))
