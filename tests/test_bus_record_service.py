"""``ballplate service recorder``: bus.mcap from a process of its own (the compose stack has no launcher).
A real router, the recorder as a subprocess, messages from a real node; SIGTERM finishes the file."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_runtime.bus import BusConfig, Node


def _wait(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_the_recorder_service_writes_every_message_and_finishes_the_file_on_sigterm(zenoh_router, tmp_path):
    run_dir = tmp_path / "run"
    conf = tmp_path / "recorder.json"
    conf.write_text(json.dumps({"run_dir": str(run_dir), "clock": "realtime", "view_every": 0}))
    rec = subprocess.Popen([sys.executable, "-m", "ballplate.cli", "service", "recorder", "--config", str(conf)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = Node("servo", BusConfig.from_env()).open()
    try:
        alive: set[str] = set()
        node.session.liveliness().declare_subscriber(
            keys.NODE_ALIVE.key(node.ns, node="recorder"), lambda s: alive.add(str(s.key_expr)), history=True)
        _wait(lambda: alive, 60, "the recorder's liveliness token")
        time.sleep(0.5)     # its subscriptions reach the router with its token; give the transport a moment
        pub = node.publisher(keys.SERVO_STATUS)
        sent = 20
        for i in range(sent):
            pub.put(msgs.ServoStatus(stamp=0.01 * i, seq=i, mode="tracking", watchdog_tripped=False,
                                     plate_roll=0.0, plate_pitch=0.0, setpoint_age=0.0, rejected=0, clamped=0))
            time.sleep(0.01)
        time.sleep(0.5)
    finally:
        node.close()
    rec.send_signal(signal.SIGTERM)
    out, _ = rec.communicate(timeout=60)
    assert rec.returncode == 0, out
    stats = json.loads((run_dir / "bus_record.json").read_text())
    assert stats["by_key"].get("servo_status") == sent and stats["dropped"] == 0, stats
    with open(run_dir / "bus.mcap", "rb") as f:
        reader = make_reader(f)
        got = [m for _, ch, m in reader.iter_messages() if ch.topic == keys.SERVO_STATUS.key(node.ns)]
        assert reader.get_summary() is not None            # a finished file: summary and footer written
    assert [json.loads(m.data)["seq"] for m in got] == list(range(sent))
    assert "bus.mcap: " in out and f"{sent}" in out
