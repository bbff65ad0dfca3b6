"""Record and replay (issue 17, item 1): every run writes ``bus.mcap``; ``ballplate replay`` feeds it into a fresh
service and diffs the outputs.

One short lockstep run with the kinematic robot (Test 1, 1.5 s of simulated time: acquisition, planning and the
start of tracking, so the controller's gains matter) is shared by every test of the module.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader

from ballplate import bus_record
from ballplate.replay import ReplayResult, compare_key, format_result
from ballplate_common import keys
from ballplate_common import messages as msgs
from tests.support import ballplate

NS = "ballplate"
# keys of the table a run does not put on the bus: status/<node> is a queryable (asked, never published)
NOT_PUBLISHED = {keys.NODE_STATUS.name}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("replay") / "run"
    res = subprocess.run([*ballplate(), "run", "--scenario", "paper-test-1", "--driver", "kinematic",
                          "--duration", "1.5", "--out", str(d)], capture_output=True, text=True, timeout=600,
                         stdin=subprocess.DEVNULL)
    assert (d / "report.json").is_file(), res.stderr[-3000:]
    end = json.loads((d / "report.json").read_text())["end_reason"]
    assert "duration cap" in end, end      # the stack ran to the cap (it does not reach the goal in 1.5 s)
    return d


@pytest.fixture(scope="module")
def bus(run_dir) -> dict:
    """Everything in bus.mcap, in file order: (schema, channel, message) and the summary and metadata."""
    with open(run_dir / "bus.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        records = list(reader.iter_messages(log_time_order=False))
    return {"summary": summary, "meta": meta, "records": records}


def _replay(run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ballplate(), "replay", str(run_dir), *extra], capture_output=True, text=True,
                          timeout=600, stdin=subprocess.DEVNULL)


# ------------------------------------------------------------------------------------------- the recording
def test_every_key_is_recorded_with_its_schema_and_version(run_dir, bus):
    seen: dict[str, set[str]] = {}
    for schema, channel, _ in bus["records"]:
        if channel.topic.startswith("viz/"):
            assert schema.name == bus_record.IMAGE_SCHEMA and channel.message_encoding == "json"
            continue
        spec = bus_record.KeyMatcher(NS)(channel.topic)
        assert spec is not None, f"{channel.topic} is not a key of the table"
        # stereo pairs as they travelled (msgpack, format 2), everything else as JSON
        wire = "msgpack" if spec.schema is msgs.StereoImagePair else "json"
        assert channel.message_encoding == wire and schema.encoding == "jsonschema", channel.topic
        name = bus_record.LIVELINESS_SCHEMA if spec.schema is None else spec.schema.schema_name()
        assert schema.name == name, (channel.topic, schema.name)
        assert channel.metadata["schema"] + "/" + channel.metadata["version"] == name
        root = json.loads(schema.data)
        assert root["type"] == "object" and root["title"] == name     # what Foxglove wants at a schema's root
        seen.setdefault(spec.name, set()).add(channel.topic)
    assert set(seen) == {k.name for k in keys.ALL_KEYS} - NOT_PUBLISHED
    # both participants ack on their own key
    assert seen[keys.CLOCK_ACK.name] == {f"{NS}/clock/ack/servo", f"{NS}/clock/ack/high-level"}
    rep = json.loads((run_dir / "report.json").read_text())["bus_recording"]
    assert rep["dropped"] == 0 and rep["invalid"] == {}, rep
    assert rep["messages"] == sum(1 for _, c, _ in bus["records"] if not c.topic.startswith("viz/"))
    stats = {k: json.loads(v) for k, v in bus["meta"]["ballplate.recording"].items()}
    assert stats["dropped"] == 0 and stats["by_key"] == rep["by_key"]
    assert bus["meta"]["ballplate.bus"]["format"] == bus_record.FORMAT


def test_messages_decode_to_their_structs_with_stamps_and_ticks(bus):
    """Every message decodes (JSON -> the msgspec struct -> msgpack -> the bus's own decode and validation);
    publish_time is its stamp, sequence its seq; log_time is the tick it arrived in: non-decreasing in file
    order, always the stamp of a tick already recorded (0 before the first)."""
    ticks, last, n_typed = [], 0, 0
    tick_ns = {0}
    for schema, channel, m in bus["records"]:
        assert m.log_time >= last, (channel.topic, m.log_time, last)
        last = m.log_time
        cls = next((c for c in msgs.ALL_MESSAGES if c.schema_name() == schema.name), None)
        if cls is None:
            continue
        if channel.message_encoding == "msgpack":        # the wire payload itself
            msg = msgs.decode(cls, m.data)
            assert msgs.encode(msg) == m.data
        else:
            msg = msgs.decode(cls, msgs.encode(msgspec.json.decode(m.data, type=cls)))
        n_typed += 1
        assert m.publish_time == round(msg.stamp * 1e9) and m.sequence == msg.seq
        if cls is msgs.ClockTick:
            ticks.append((msg.seq, msg.stamp))
            tick_ns.add(round(msg.stamp * 1e9))
        assert m.log_time in tick_ns, (channel.topic, m.log_time)
    assert len(ticks) >= 145 and n_typed > 1000                      # 1.5 s: a sense and an act tick per frame
    assert [s for s, _ in ticks] == list(range(ticks[0][0], ticks[0][0] + len(ticks)))
    assert all(b[1] >= a[1] for a, b in zip(ticks, ticks[1:]))      # time never goes back ...
    stamps = [t for _, t in ticks]
    assert all(stamps.count(t) == 2 for t in stamps[:-1])            # ... and stands still only within a frame


def test_drops_are_counted_and_reported(tmp_path):
    """A writer that is behind drops (bounded in bytes), counts per key and writes the count into the file."""
    rec = bus_record.BusRecorder(tmp_path, queue_bytes=1000)
    key = keys.STEREO_IMAGES.key(NS)
    rec._offer((bus_record._PUT, key, b"x" * 5000, 0), 5000, key)      # larger than the whole budget
    rec.close()
    assert rec.stats()["dropped"] == 1 and rec.stats()["dropped_by_key"] == {"stereo_images": 1}
    with open(tmp_path / "bus.mcap", "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["ballplate.recording"]["dropped"]) == 1


# ------------------------------------------------------------------------------------------- replay
def test_replay_of_an_unchanged_build_is_identical(run_dir, bus):
    res = _replay(run_dir, "--json")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert out["identical"] and out["warnings"] == []
    counts = {}
    for _, channel, _ in bus["records"]:
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    for key in ("servo/plate_setpoint", "highlevel/ball_estimate", "highlevel/status", "clock/ack/high-level"):
        k = out["keys"][f"{NS}/{key}"]
        assert k["identical"] and k["recorded"] == k["replayed"] == counts[f"{NS}/{key}"] > 0, (key, k)
    assert out["ticks"] == counts[f"{NS}/clock/tick"]
    assert out["inputs"]["stereo_images"] == counts[f"{NS}/robot/camera/stereo"]


def test_replay_of_the_servo_is_identical(run_dir):
    res = _replay(run_dir, "--node", "servo", "--json")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert out["keys"][f"{NS}/robot/joint_command"]["replayed"] > 300
    # the arm came from the recording (the robot's description), the IK engine from the servo's stats
    engine = json.loads((Path(run_dir) / "stats" / "servo.json").read_text())["kinematics"]
    assert engine in ("numpy", "pinocchio")
    from ballplate.replay import _recorded_arm

    assert _recorded_arm(Path(run_dir) / "bus.mcap", NS).joint_names[0] == "lbr_iiwa_joint_1"


def test_a_changed_gain_differs_and_the_diff_names_the_keys(run_dir):
    res = _replay(run_dir, "--param", "gains.kp=3.0", "--json")
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert not out["identical"] and out["params"] == {"gains.kp": 3.0}
    k = out["keys"][f"{NS}/servo/plate_setpoint"]
    assert not k["identical"] and k["differ"] > 0 and k["recorded"] == k["replayed"]
    assert k["first_difference"]["tick"] >= 0 and set(k["fields"]) <= {"roll", "pitch", "roll_rate", "pitch_rate"}
    assert max(f.get("max_abs", 0.0) for f in k["fields"].values()) > 0
    # open loop: the recorded images are the world's, so the estimate does not change with the gain
    assert out["keys"][f"{NS}/highlevel/ball_estimate"]["identical"]
    # the text form (what the command prints without --json) names the key, the tick and the fields
    lines = format_result(ReplayResult(**{f: out[f] for f in ("node", "run_dir", "identical", "keys", "inputs",
                                                               "ticks", "wall_time", "cpu_time", "params", "warnings")}))
    sp = next(ln for ln in lines if f"{NS}/servo/plate_setpoint" in ln)
    assert f"differ, first at tick {k['first_difference']['tick']}" in sp, lines
    assert any(ln.strip().startswith(("roll:", "pitch:")) and "max |diff|" in ln for ln in lines), lines
    assert lines[-1].startswith("differs: 1 of"), lines


def test_a_corrupt_recording_exits_2_with_one_line(run_dir, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(run_dir / "config", d / "config")
    (d / "bus.mcap").write_bytes(b"not an mcap file")
    res = _replay(d)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "bus.mcap" in res.stderr and "Traceback" not in res.stderr


def test_compare_key_counts_fields_and_the_first_tick():
    def sp(i: int, roll: float) -> tuple[tuple[int, float], msgs.PlateSetpoint]:
        return (i, i * 0.005), msgs.PlateSetpoint(stamp=i * 0.005, seq=i, roll=roll, pitch=0.0)

    rec = [sp(i, 0.01 * i) for i in range(10)]
    rep = [sp(i, 0.01 * i + (0.002 if i in (3, 7) else 0.0)) for i in range(10)] + [sp(10, 0.0)]
    r = compare_key(rec, rep)
    assert r["differ"] == 2 and not r["identical"] and (r["recorded"], r["replayed"]) == (10, 11)
    assert r["first_difference"]["tick"] == 3 and r["first_difference"]["index"] == 3
    assert set(r["fields"]) == {"roll"} and r["fields"]["roll"]["messages"] == 2
    assert r["fields"]["roll"]["max_abs"] == pytest.approx(0.002)
    assert compare_key(rec, list(rec))["identical"]
