"""Hostile input: a separate process floods every data key of ``ballplate keys --json`` with malformed and
out-of-range messages (random bytes, truncated and wrong-version encodings, other schemas, NaN, infinities,
values outside the schema's or the receiver's range) during Test 1. No process crashes, every message is
rejected and counted (report.json gathers each process's counters), and Test 1 still meets its targets.

One run of the real stack (lockstep; pybullet driver unless BALLPLATE_FLOOD_DRIVER says otherwise, e.g.
``kinematic``) serves every assertion.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ballplate.lab.faults import flood as flooder
from ballplate_common import messages as msgs
from ballplate_common.station import StationConfig

pytestmark = pytest.mark.e2e

COUNT = 12000          # messages in all (at least 10 000)
FLOOD_WALL = 4.0       # s of wall time the flood is spread over
DRIVER = os.environ.get("BALLPLATE_FLOOD_DRIVER", "pybullet")

# who must have refused what: at least these data keys are subscribed by each process of the stack
EXPECTED_SUBSCRIPTIONS = {
    "robot": {"joint_command", "clock_ack"},
    "servo": {"plate_setpoint", "joint_state", "clock_tick"},
    "high-level": {"stereo_images", "stereo_calibration", "joint_state", "servo_status", "clock_tick"},
    "launcher": {"ground_truth", "highlevel_status", "servo_status", "node_lifecycle", "ball_estimate",
                 "plate_setpoint", "stereo_images"},
}


def test_every_flood_payload_is_invalid_and_every_category_is_there():
    """The generator's own guarantee, checked independently: every schema-layer payload fails decode+validate
    for its key's schema; the service-layer ones (joint states) decode but name other joints or exceed the
    joint limits."""
    arm = StationConfig().arm_model()
    templates = flooder._templates(list(arm.joint_names))
    limits = (np.asarray(arm.limits.lower, float), np.asarray(arm.limits.upper, float))
    rng = np.random.default_rng(3)
    by_schema = {m.schema_name(): m for m in msgs.ALL_MESSAGES}
    assert set(templates) == set(by_schema)
    for schema, cls in by_schema.items():
        payloads = flooder.flood_payloads(schema, 200, rng, templates, limits)
        assert {c for _, c, _ in payloads} >= set(flooder.CATEGORIES)
        for p, cat, layer in payloads:
            if layer == "schema":
                with pytest.raises(msgs.MessageError):
                    msgs.decode(cls, p)
            else:
                js = msgs.decode(cls, p)
                q = np.asarray(js.position)
                assert list(js.name) != list(arm.joint_names) or np.any(q < limits[0] - 0.1) or \
                    np.any(q > limits[1] + 0.1)


def test_the_flooder_refuses_a_non_loopback_router():
    with pytest.raises(ValueError, match="loopback"):
        flooder.flood("tcp/10.1.2.3:7447", [], count=10, duration=1.0)


def _wait_for(pred, timeout: float, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        assert proc.poll() is None, f"ballplate run exited before {what}"
        time.sleep(0.1)
    pytest.fail(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def flooded(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("flood")
    keys_json = tmp / "keys.json"
    table = subprocess.run([sys.executable, "-m", "ballplate.cli", "keys", "--json"], capture_output=True,
                           text=True, timeout=120, check=True).stdout
    keys_json.write_text(table)
    run_dir = tmp / "run"
    err = tmp / "stderr.txt"
    with err.open("w") as ferr:
        proc = subprocess.Popen([sys.executable, "-m", "ballplate.cli", "run", "--scenario", "paper-test-1",
                                 "--driver", DRIVER, "--out", str(run_dir)], stdout=subprocess.PIPE,
                                stderr=ferr, text=True)
        try:
            launcher_log = run_dir / "logs" / "launcher.log"
            _wait_for(lambda: "tracking" in err.read_text(errors="replace"), 600, proc, "tracking")
            m = re.search(r"router listening on (tcp/127\.0\.0\.1:\d+)", launcher_log.read_text())
            assert m, launcher_log.read_text()
            summary_file = tmp / "flood.json"
            flood = subprocess.run([sys.executable, "-m", "ballplate.lab.faults", "flood", "--connect", m[1], "--keys",
                                    str(keys_json), "--count", str(COUNT), "--duration", str(FLOOD_WALL),
                                    "--seed", "7", "--out", str(summary_file)],
                                   capture_output=True, text=True, timeout=300)
            assert flood.returncode == 0, flood.stderr
            phase_after_flood = err.read_text(errors="replace").strip().splitlines()[-1]
            out, _ = proc.communicate(timeout=900)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=120)
    return {"code": proc.returncode, "stdout": out, "stderr": err.read_text(), "run_dir": run_dir,
            "report": json.loads((run_dir / "report.json").read_text()), "table": json.loads(table),
            "sent": json.loads(summary_file.read_text()), "phase_after_flood": phase_after_flood}


def test_the_flood_was_big_and_hostile(flooded):
    sent = flooded["sent"]
    assert sent["sent"] >= 10_000
    data_keys = {e["name"] for e in flooded["table"] if e["schema"] != "liveliness"}
    assert set(sent["by_key"]) == data_keys                       # every data key of `ballplate keys --json`
    assert all(v["schema"] + v["service"] >= 500 for v in sent["by_key"].values())
    cats = sent["by_category"]
    assert set(cats) >= set(flooder.CATEGORIES) | {"service_range"}
    assert min(cats[c] for c in ("random_bytes", "wrong_version", "nan", "infinite", "out_of_range")) >= 500
    # the flood ran while the maneuver did, not after it
    assert "tracking" in flooded["phase_after_flood"] or "coasting" in flooded["phase_after_flood"]


def test_no_process_crashed_and_test_1_met_its_targets(flooded):
    rep = flooded["report"]
    assert flooded["code"] == 0, flooded["stderr"][-3000:]
    assert rep["status"] == "completed", rep["end_reason"]
    assert {n: p["returncode"] for n, p in rep["processes"].items()} == {"robot": 0, "servo": 0, "high-level": 0}
    assert all(p["stopped_with"] == "SIGTERM" for p in rep["processes"].values())   # all alive until the end
    m = rep["metrics"]
    assert m["ball_on_plate"] is True
    assert m["final_position_error"] <= 0.005
    assert m["final_orientation_error"] <= 0.05
    assert m["max_path_deviation"] <= 0.010


def test_every_message_was_rejected_and_counted(flooded):
    rep, sent = flooded["report"], flooded["sent"]["by_key"]
    rej = rep["rejections"]
    for proc, expected in EXPECTED_SUBSCRIPTIONS.items():
        c = rej[proc]
        subs = set(c["subscriptions"])
        assert subs >= expected, (proc, subs)
        # bus level: every schema-invalid message on a key the process subscribes was refused by its node
        for key in subs & set(sent):
            assert c["by_key"].get(key, 0) >= sent[key]["schema"], (proc, key, c["by_key"].get(key), sent[key])
        # in all: the service's own range checks refused the schema-valid rest (joint states of other joints,
        # beyond the joint limits)
        assert c["total"] >= sum(sent[k]["schema"] + sent[k]["service"] for k in subs & set(sent)), (proc, c)
    for proc in ("servo", "high-level"):
        reasons = rej[proc]["by_reason"]
        refused_js = reasons.get("joint state for other joints", 0) + reasons.get("joint state out of range", 0)
        assert refused_js >= sent["joint_state"]["service"] > 0, (proc, reasons)
    # and the live counters the services publish say the same
    assert rej["servo"]["rejected"] >= sum(sent[k]["schema"] + sent[k]["service"]
                                           for k in EXPECTED_SUBSCRIPTIONS["servo"])
    assert rej["high-level"]["rejected"] >= sum(sent[k]["schema"] + sent[k]["service"]
                                                for k in EXPECTED_SUBSCRIPTIONS["high-level"])


def test_the_logs_stay_readable_under_the_flood(flooded):
    """Rejections are logged rate-limited (first 5, then every 1000th per key/reason), not once per message."""
    for name in ("robot", "servo", "high-level"):
        text = (flooded["run_dir"] / "logs" / f"{name}.log").read_text(errors="replace")
        assert len(re.findall(r"rejected", text)) < 400, name
        assert "Traceback" not in text, name
