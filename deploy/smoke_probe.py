#!/usr/bin/env python3
"""Container plumbing probes for ``deploy/podman-run.sh --smoke``: the real image, compose network,
service-name DNS, healthcheck, volumes, SIGTERM and exit-code path, without the real services.

    smoke_probe.py router|robot|servo|high-level     (inside a container, as the service's command)
    smoke_probe.py check RUN_DIR SECURE              (on the host, after the run)

router: ``ballplate_runtime.bus.open_router`` with /etc/ballplate/router.json5 (the secured one with --secure).
robot: publishes ClockTick every 10 ms, records the joint commands it receives. servo: answers each tick
with a JointCommand, a ClockAck and a ServoStatus. high-level: counts ticks and the servo's statuses (the
keys the secured router forwards to it), ends the run after ``SMOKE_TICKS`` of each (exit 0; 1 on timeout); with ``SMOKE_ROGUE=1`` it also publishes joint commands
(seq >= 100000), which the secured router must drop. Every process but the high level runs until
SIGTERM (compose's stop) and then writes ``/run-dir/smoke-<name>.json``.
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

ROGUE_SEQ = 100_000
OUT = Path(os.environ.get("SMOKE_OUT", "/run-dir"))


def _write(name: str, data: dict) -> None:
    (OUT / f"smoke-{name}.json").write_text(json.dumps(data))


def router() -> int:
    from ballplate_runtime.bus import open_router, setup_logging, stop_on_signals

    log = setup_logging("router")
    stop = stop_on_signals()
    session = open_router([], os.environ.get("SMOKE_ROUTER_CONFIG", "/etc/ballplate/router.json5"))
    log.info("router up: %s", session.zid())
    stop.wait()
    session.close()
    _write("router", {"sigterm": True})
    return 0


def robot() -> int:
    from ballplate_runtime.bus import Node, setup_logging, stop_on_signals
    from ballplate_common import keys
    from ballplate_common import messages as m

    log = setup_logging("robot")
    stop = stop_on_signals()
    node = Node("robot").open()
    got: list[int] = []
    node.subscribe(keys.JOINT_COMMAND, lambda ev: got.append(ev.msg.seq))
    pub = node.publisher(keys.CLOCK_TICK)
    seq = 0
    while not stop.wait(0.01):
        pub.put(m.ClockTick(stamp=seq * 0.01, seq=seq, period=0.01))
        seq += 1
    node.close()
    log.info("published %d ticks, received %d joint commands", seq, len(got))
    _write("robot", {"sigterm": True, "ticks": seq, "commands": got, "rejections": node.rejections.total})
    return 0


def servo() -> int:
    from ballplate_runtime.bus import Node, setup_logging, stop_on_signals
    from ballplate_common import keys
    from ballplate_common import messages as m

    setup_logging("servo")
    stop = stop_on_signals()
    node = Node("servo").open()
    cmd = node.publisher(keys.JOINT_COMMAND)
    ack = node.publisher(keys.CLOCK_ACK, node="servo")
    status = node.publisher(keys.SERVO_STATUS)   # what the high level hears of the servo (the secured router
    n = 0                                         # forwards it no acks: clock_ack is not among its keys)

    def on_tick(ev) -> None:
        nonlocal n
        t = ev.msg
        cmd.put(m.JointCommand(stamp=t.stamp, seq=t.seq, position=[0.0] * 7, velocity=[0.0] * 7))
        ack.put(m.ClockAck(stamp=t.stamp, seq=t.seq, participant="servo", incarnation="smoke"))
        status.put(m.ServoStatus(stamp=t.stamp, seq=t.seq, mode="tracking", watchdog_tripped=False,
                                 plate_roll=0.0, plate_pitch=0.0, setpoint_age=0.0, rejected=0, clamped=0))
        n += 1

    node.subscribe(keys.CLOCK_TICK, on_tick)
    stop.wait()
    node.close()
    _write("servo", {"sigterm": True, "ticks": n})
    return 0


def high_level() -> int:
    from ballplate_runtime.bus import Node, setup_logging, stop_on_signals
    from ballplate_common import keys
    from ballplate_common import messages as m

    log = setup_logging("high-level")
    stop = stop_on_signals()
    want = int(os.environ.get("SMOKE_TICKS", "50"))
    rogue = os.environ.get("SMOKE_ROGUE", "0") == "1"
    node = Node("high-level").open()
    ticks, statuses = [], []
    done = threading.Event()
    lock = threading.Lock()

    def on_tick(ev) -> None:
        with lock:
            ticks.append(ev.msg.seq)
        if rogue:   # valid joint commands from the wrong identity
            node.session.put(keys.JOINT_COMMAND.key(node.ns), m.encode(m.JointCommand(
                stamp=ev.msg.stamp, seq=ROGUE_SEQ + ev.msg.seq, position=[1.0] * 7, velocity=[0.0] * 7)))

    def on_status(ev) -> None:
        with lock:
            statuses.append(ev.msg.seq)
            if len(ticks) >= want and len(statuses) >= want:
                done.set()

    node.subscribe(keys.CLOCK_TICK, on_tick)
    node.subscribe(keys.SERVO_STATUS, on_status)
    deadline = time.monotonic() + float(os.environ.get("SMOKE_TIMEOUT", "120"))
    while not done.wait(0.1) and not stop.is_set() and time.monotonic() < deadline:
        pass
    node.close()
    ok = done.is_set()
    log.info("ticks %d, servo statuses %d: %s", len(ticks), len(statuses), "ok" if ok else "INCOMPLETE")
    _write("high-level", {"ticks": len(ticks), "servo_statuses": len(statuses), "ok": ok, "rogue": rogue})
    return 0 if ok else 1


def check(run_dir: str, secure: str) -> int:
    d = Path(run_dir)
    problems = []
    res = {}
    for n in ("router", "robot", "servo", "high-level"):
        f = d / f"smoke-{n}.json"
        if not f.exists():
            problems.append(f"{f.name} missing (the process did not finish cleanly)")
            continue
        res[n] = json.loads(f.read_text())
    for n in ("router", "robot", "servo"):
        if n in res and not res[n].get("sigterm"):
            problems.append(f"{n} did not stop on SIGTERM")
    if "high-level" in res and not res["high-level"]["ok"]:
        problems.append(f"high-level incomplete: {res['high-level']}")
    if "robot" in res:
        legit = [s for s in res["robot"]["commands"] if s < ROGUE_SEQ]
        rogue = [s for s in res["robot"]["commands"] if s >= ROGUE_SEQ]
        if len(legit) < 10:
            problems.append(f"robot received only {len(legit)} joint commands from the servo")
        if secure == "1" and rogue:
            problems.append(f"robot received {len(rogue)} rogue joint commands through the secured router")
        print(f"smoke: robot published {res['robot']['ticks']} ticks, received {len(legit)} servo commands"
              f" and {len(rogue)} rogue ones; high level saw {res.get('high-level', {}).get('ticks')} ticks,"
              f" {res.get('high-level', {}).get('servo_statuses')} servo statuses")
    rec = d / "bus_record.json"     # the real recorder service ran beside the probes
    if not rec.exists():
        problems.append("the recorder wrote no bus_record.json (bus.mcap not finished)")
    else:
        ticks = json.loads(rec.read_text())["by_key"].get("clock_tick", 0)
        if ticks < 10:
            problems.append(f"bus.mcap holds only {ticks} clock ticks")
        print(f"smoke: the recorder wrote {ticks} clock ticks to bus.mcap")
    codes = d / "logs" / "exit-codes.txt"
    if codes.exists():
        for line in codes.read_text().splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[2] != "0":
                problems.append(f"{parts[0]} exited with {parts[2]}")
    for p in problems:
        print(f"smoke: FAIL {p}", file=sys.stderr)
    if not problems:
        print("smoke: OK")
    return 1 if problems else 0


if __name__ == "__main__":
    role = sys.argv[1] if len(sys.argv) > 1 else ""
    if role == "check":
        raise SystemExit(check(sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else "0"))
    fn = {"router": router, "robot": robot, "servo": servo, "high-level": high_level}.get(role)
    if fn is None:
        raise SystemExit(f"usage: {sys.argv[0]} router|robot|servo|high-level|check RUN_DIR SECURE")
    raise SystemExit(fn())
