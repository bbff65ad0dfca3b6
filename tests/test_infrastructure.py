"""Issue #15: fail safe when the infrastructure fails (the bus, the router, the disk, the configs).

Unit tests (a fake LoopIO, a real in-process router from conftest) and a few full-stack runs with the kinematic
driver; every assertion is in simulated time or on counts, none on wall-clock timing.
"""
from __future__ import annotations

import dataclasses
import re
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ballplate_common import keys
from ballplate_common import messages as m
from hil_sim.process.config import RobotProcessConfig
from hil_sim.process.io import LoopIO
from hil_sim.process.loop import RobotLoop

PERIOD = 0.005


# ------------------------------------------------------------------------------------------- robot safe state
class _BusIO(LoopIO):
    """A bus that goes away at ``lost_from`` (simulated time) and comes back after ``polls_away`` polls made
    while the loop is paused in its safe state."""

    def __init__(self, lost_from: float, polls_away: int = 6):
        self.lost_from, self.polls_away = lost_from, polls_away
        self.t = 0.0
        self.ticks: list[tuple[int, float]] = []
        self.gt: list[m.GroundTruth] = []
        self.lifecycles: list[tuple[str, str]] = []
        self.polls = 0
        self.back = False

    def tick(self, seq: int, t: float, period: float, stage: str = "all", stamps=None) -> None:
        self.ticks.append((seq, t))

    def ground_truth(self, msg: m.GroundTruth) -> None:
        self.gt.append(msg)
        self.t = msg.driver_time

    def lifecycle(self, driver_msg, node_msg) -> None:
        self.lifecycles.append((node_msg.state, node_msg.detail))

    def bus_fault(self) -> str | None:
        if self.back or self.t < self.lost_from - 1e-9:
            return None
        self.polls += 1
        if self.polls > self.polls_away + 30:        # + the periods spent leveling and settling
            self.back = True
            return None
        return "Zenoh router lost (test)"


@pytest.mark.parametrize("exchange", ["frame", "period"])
def test_without_the_bus_the_robot_levels_the_plate_holds_and_pauses_the_clock(exchange):
    # the attack: the plate held tilted (7.9 / -16.2 mrad) while the robot simulated on uncontrolled
    cfg = RobotProcessConfig.from_dict({"driver": "kinematic", "duration": 0.8, "publish_images": False,
                                        "driver_config": {"initial_tilt": [0.0079, -0.0162]},
                                        "lockstep_exchange": exchange})
    io = _BusIO(lost_from=0.2)
    loop = RobotLoop(cfg.make_driver(), cfg, io)
    assert loop.run() == 0
    (safe,) = loop.stats.safe_states
    assert safe["reason"] == "Zenoh router lost (test)" and safe["t"] == pytest.approx(0.2, abs=2 * PERIOD)
    # levelled at the robot's own rate (0.25 rad/s), then held
    tilt0 = float(np.hypot(0.0079, 0.0162))
    assert safe["level_at"] - safe["t"] == pytest.approx(tilt0 / RobotLoop.LEVEL_RATE, abs=2 * PERIOD)
    t = np.array([g.driver_time for g in io.gt])
    tilt = np.array([max(abs(g.plate_roll), abs(g.plate_pitch)) for g in io.gt])
    assert tilt[t < 0.2].min() > 0.015                                   # tilted until the bus went
    level = (t >= safe["level_at"] + 1e-9) & (t <= safe["left_at"] + 1e-9)
    assert level.any() and tilt[level].max() < 1e-4
    # no tick while the bus was away; simulated time stopped once level (settle 50 ms) and went on after
    ticks = np.array([tk for _, tk in io.ticks])
    assert not np.any((ticks > safe["t"] + 1e-9) & (ticks < safe["left_at"] - 1e-9))
    assert safe["left_at"] - safe["level_at"] == pytest.approx(0.05, abs=2 * PERIOD)
    assert io.polls > 30                                                 # it did wait, paused
    seqs = [s for s, _ in io.ticks]
    assert seqs == sorted(seqs)
    if exchange == "period":
        assert ticks[-1] == pytest.approx(0.8 - PERIOD, abs=1e-9)
    else:   # no images: an exchange every 4 periods (lockstep_max_periods), restarted when the bus came back
        assert 0.8 - 4 * PERIOD - 1e-9 <= ticks[-1] <= 0.8 - PERIOD + 1e-9
        assert any(abs(tk - safe["left_at"]) < PERIOD + 1e-9 for tk in ticks)
    assert np.allclose(np.diff(t), PERIOD)                               # no gap, no burst in the records
    states = [s for s, d in io.lifecycles]
    assert ("inactive", "safe state: Zenoh router lost (test)") in io.lifecycles and states[-2:] == ["active",
                                                                                                 "finalized"]


# ------------------------------------------------------------------------------------------- router detection
def _router(endpoint: str):
    from ballplate_runtime.bus import open_router

    return open_router([endpoint])


def test_a_node_sees_its_router_go_and_come_back(tmp_path):
    """The session learns of its router's end from Zenoh's transport events (TCP close here; a silent router
    by the lease the router announces) and reconnects by itself when a router listens there again."""
    from ballplate_runtime.bus import ROUTER, BusConfig, Node
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    node = Node("watcher", BusConfig(connect=[endpoint])).open()
    node.watch_router()
    other = Node("other", BusConfig(connect=[endpoint])).open()
    try:
        node.subscribe(keys.PLATE_SETPOINT)
        assert node.router_ok
        router.close()
        ev = node.events.get(timeout=10)
        assert (ev.key_name, ev.msg) == (ROUTER, False) and not node.router_ok and node.router_losses == 1
        router = _router(endpoint)
        ev = node.events.get(timeout=30)
        assert (ev.key_name, ev.msg) == (ROUTER, True) and node.router_ok
        pub = None
        for _ in range(100):                          # the subscription is declared again by Zenoh itself
            other.router_ok and pub is None and (pub := other.publisher(keys.PLATE_SETPOINT))
            if pub is not None:
                pub.put(m.PlateSetpoint(stamp=1.0, seq=1, roll=0.0, pitch=0.0))
            try:
                ev = node.events.get(timeout=0.2)
                break
            except Exception:
                continue
        assert ev.key_name == keys.PLATE_SETPOINT.name
    finally:
        other.close()
        node.close()
        router.close()


# ------------------------------------------------------------------------------------------- stamps
def test_a_forged_far_future_joint_state_does_not_poison_the_servo():
    from services.servo.config import ServoConfig
    from services.servo.service import ServoCore

    for clock, now in (("lockstep", 2.0), ("realtime", time.monotonic())):
        core = ServoCore(ServoConfig(clock=clock))
        names, q = core.arm.joint_names, list(core.home)
        forged = m.JointState(stamp=1e6, seq=0, name=names, position=q, velocity=[0.0] * 7, effort=[0.0] * 7)
        assert not core.on_joint_state(forged, now)
        assert core.reject_reasons == {"joint state from the future": 1}
        real = [m.JointState(stamp=now + 0.005 * i, seq=i, name=names, position=q, velocity=[0.0] * 7,
                             effort=[0.0] * 7) for i in range(1, 50)]
        assert all(core.on_joint_state(js, js.stamp) for js in real)      # none of them is "stale"
        assert core.rejected == 1
        # a setpoint from the future is refused in both clocks too
        sp = m.PlateSetpoint(stamp=1e6, seq=1, roll=0.0, pitch=0.0)
        core.now = now
        assert not core.offer_setpoint(sp, available=now)
        assert core.reject_reasons["setpoint from the future"] == 1


def test_a_forged_far_future_joint_state_or_image_does_not_poison_the_high_level(zenoh_router):
    from ballplate_runtime.bus import BusConfig, Event, Node
    from services.highlevel.config import HighLevelConfig
    from services.highlevel.service import HighLevelService

    cfg = HighLevelConfig.from_dict({"clock": "lockstep"})
    node = Node("high-level", BusConfig.from_env()).open()
    try:
        from ballplate_common.arm import ArmSetup

        svc = HighLevelService(cfg, node, setup=ArmSetup.from_station(cfg.station))   # no robot to describe it
        names = svc.core.arm.joint_names
        q = [0.0] * len(names)

        def js(stamp):
            return m.JointState(stamp=stamp, seq=0, name=names, position=q, velocity=[0.0] * 7, effort=[0.0] * 7)

        svc.handle(Event(keys.JOINT_STATE.name, "", js(1e6)))
        img = m.StereoImagePair(stamp=1e6, seq=0, width=16, height=16, left=bytes(256), right=bytes(256))
        svc.handle(Event(keys.STEREO_IMAGES.name, "", img))
        for i in range(20):
            svc.handle(Event(keys.JOINT_STATE.name, "", js(0.005 * i)))
        assert [j.stamp for j in svc.joint_states][-1] == pytest.approx(0.095)
        assert len(svc.joint_states) == 20 and 1e6 not in svc.images
        assert svc.core.reject_reasons == {"joint state from the future": 1, "stereo images from the future": 1}
    finally:
        node.close()


# ------------------------------------------------------------------------------------------- size limits
def test_every_key_has_a_payload_limit_the_images_theirs():
    for k in keys.ALL_KEYS:
        assert 1024 <= k.max_payload <= 16384 or k is keys.STEREO_IMAGES, k.name
    assert keys.STEREO_IMAGES.max_payload >= 2 * 640 * 480
    img = m.StereoImagePair(stamp=0.0, seq=0, width=640, height=480, left=bytes(640 * 480), right=bytes(640 * 480))
    assert len(m.encode(img)) <= keys.STEREO_IMAGES.max_payload < 2 * len(m.encode(img))


def test_oversized_payloads_are_dropped_by_the_router_and_rejected_at_decode(zenoh_router):
    """A payload over its key's limit never reaches a subscriber: the router's low-pass filter drops it (a
    publisher in the router's own process would bypass it, so the decode check counts as well)."""
    import zenoh

    from ballplate_runtime.bus import BusConfig, Node

    sub = Node("sub", BusConfig.from_env()).open()
    sub.subscribe(keys.PLATE_SETPOINT)
    sub.subscribe(keys.STEREO_IMAGES)
    raw = zenoh.open(BusConfig.from_env().zenoh_config())
    try:
        time.sleep(0.3)
        big = b"\x00" * (keys.PLATE_SETPOINT.max_payload + 1)
        raw.put(keys.PLATE_SETPOINT.key(), big)
        raw.put(keys.STEREO_IMAGES.key(), b"\x00" * (keys.STEREO_IMAGES.max_payload + 1))
        raw.put(keys.PLATE_SETPOINT.key(), m.encode(m.PlateSetpoint(stamp=1.0, seq=1, roll=0.0, pitch=0.0)))
        ev = sub.events.get(timeout=5)
        assert ev.key_name == keys.PLATE_SETPOINT.name and ev.msg.seq == 1     # the valid one, first
        time.sleep(0.3)
        assert sub.events.empty() and sub.rejections.total == 0               # the router dropped them
    finally:
        raw.close()
        sub.close()


def test_oversized_payloads_are_rejected_at_decode_before_decoding():
    """Behind a router without the filter (another deployment's): counted per key, never decoded."""
    import zenoh

    from ballplate_runtime.bus import BusConfig, Node
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router = zenoh.open(c)
    sub = Node("sub", BusConfig(connect=[endpoint])).open()
    raw = zenoh.open(BusConfig(connect=[endpoint]).zenoh_config())
    try:
        sub.subscribe(keys.PLATE_SETPOINT)
        time.sleep(0.3)
        # valid msgpack of the right schema, only too large: the size alone rejects it
        import msgspec

        fat = msgspec.msgpack.encode({"stamp": 1.0, "seq": 1, "roll": 0.0, "pitch": 0.0, "pad": "x" * 20000})
        raw.put(keys.PLATE_SETPOINT.key(), b"\x00" * (keys.PLATE_SETPOINT.max_payload + 1))
        raw.put(keys.PLATE_SETPOINT.key(), fat)
        raw.put(keys.PLATE_SETPOINT.key(), m.encode(m.PlateSetpoint(stamp=1.0, seq=7, roll=0.0, pitch=0.0)))
        ev = sub.events.get(timeout=5)
        assert ev.msg.seq == 7
        assert sub.rejections.as_dict() == {keys.PLATE_SETPOINT.name: 2}
    finally:
        raw.close()
        sub.close()
        router.close()


def test_a_burst_of_oversized_payloads_neither_expires_leases_nor_reorders(zenoh_router):
    """The issue's 1 GB burst, smaller (20 x 5 MB on the image key and on a control key, from another
    process): the legitimate exchange goes on in order, no session loses its router (lease 0.3 s)."""
    from ballplate_runtime.bus import BusConfig, Node

    a = Node("a", BusConfig.from_env()).open()
    b = Node("b", BusConfig.from_env()).open()
    b.subscribe(keys.PLATE_SETPOINT)
    pub = a.publisher(keys.PLATE_SETPOINT)
    time.sleep(0.5)
    rogue = subprocess.Popen([sys.executable, "-c", f"""
import json, time, zenoh
c = zenoh.Config(); c.insert_json5("mode", '"client"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps(["{zenoh_router}"]))
s = zenoh.open(c); time.sleep(0.3)
blob = bytes(5_000_000)
for _ in range(10):
    s.put("{keys.STEREO_IMAGES.key()}", blob); s.put("{keys.PLATE_SETPOINT.key()}", blob)
time.sleep(0.3); s.close()
"""])
    try:
        n = 0
        while rogue.poll() is None or n < 50:
            pub.put(m.PlateSetpoint(stamp=float(n), seq=n, roll=0.0, pitch=0.0))
            ev = b.events.get(timeout=10)
            assert ev.msg.seq == n
            n += 1
        assert rogue.returncode == 0
        assert a.router_losses == 0 and b.router_losses == 0 and b.router_ok
        assert b.events.empty() and b.rejections.total == 0      # no oversized one got through the router
    finally:
        rogue.kill()
        a.close()
        b.close()


# ------------------------------------------------------------------------------------------- configs
@pytest.mark.parametrize("bus, why", [
    ({"connect": "tcp/127.0.0.1:7447"}, "bus.connect: expected a list of endpoints"),
    ({"lease": "soon"}, "bus.lease: expected a number of seconds"),
    ({"mode": "router"}, "bus.mode: expected 'client' or 'peer'"),
    ({"namespace": ""}, "bus.namespace"),
    ({"connect_timeout": -1}, "bus.connect_timeout"),
    ({"nope": 1}, "bus: unknown key(s) nope"),
    (5, "bus: expected an object"),
    ({"tls_ca": "/c.pem", "tls_cert": "/s.pem"}, "bus: tls_cert and tls_key go together"),
    ({"connect": ["tls/127.0.0.1:7447"]}, "bus: endpoint tls/127.0.0.1:7447 needs tls_ca"),
    ({"tls_ca": 3}, "bus.tls_ca: expected a string"),
])
def test_every_service_config_checks_its_bus_section(bus, why):
    from ballplate_runtime.bus import BusConfig
    from services.highlevel.config import HighLevelConfig
    from services.servo.config import ServoConfig

    for build in (ServoConfig.from_dict, HighLevelConfig.from_dict):
        with pytest.raises(ValueError, match=why.replace("(", r"\(").replace(")", r"\)")):
            build({"bus": bus})
    if isinstance(bus, dict):   # the robot's, when its process opens the bus (BusConfig.from_env)
        with pytest.raises(ValueError, match=why.replace("(", r"\(").replace(")", r"\)")):
            BusConfig.from_env(**bus)


def _cli(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "ballplate.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def test_a_bad_bus_section_is_one_line_exit_2(tmp_path):
    cfg = tmp_path / "servo.json"
    cfg.write_text(json.dumps({"bus": {"lease": "soon"}}))
    res = _cli("service", "servo", "--config", str(cfg))
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "bus.lease" in res.stderr and "Traceback" not in res.stderr


def test_no_router_names_the_endpoint_after_the_configured_wait(tmp_path):
    from ballplate_runtime.bus import BusConfig, Node
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(ConnectionError, match=f"cannot reach a Zenoh router at {endpoint} after 0.5 s"):
        Node("lonely", BusConfig(connect=[endpoint], connect_timeout=0.5)).open()
    cfg = tmp_path / "servo.json"
    cfg.write_text(json.dumps({"bus": {"connect": [endpoint], "connect_timeout": 0.5}}))
    res = _cli("service", "servo", "--config", str(cfg))
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and endpoint in lines[0] and "after 0.5 s" in lines[0] and "Traceback" not in res.stderr


# ------------------------------------------------------------------------------------------- disk full
def test_run_refuses_to_start_below_the_free_space_minimum(tmp_path):
    res = _cli("run", "--driver", "kinematic", "--out", str(tmp_path / "run"),
               env={"BALLPLATE_MIN_FREE_MB": "1e12"})
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "MB free on its disk, a run needs at least 1e+12 MB" \
        in res.stderr
    assert not (tmp_path / "run").exists()


@pytest.fixture
def tiny_disk(tmp_path):
    """A 256 kB tmpfs (root only: mount)."""
    import os

    d = tmp_path / "tiny"
    d.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(d)]).returncode:
        pytest.skip("needs root to mount a small tmpfs")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)])


def test_on_a_full_disk_rows_stay_whole_and_no_temporary_is_left(tiny_disk):
    from ballplate_runtime.diskio import DiskFull, Reservation, atomic_write_text, free_bytes
    from hil_sim.driver import GroundTruthSample
    from hil_sim.ground_truth import GroundTruthWriter, read_ground_truth

    res = Reservation(tiny_disk / ".report.json.reserve", 64 * 1024)
    w = GroundTruthWriter(tiny_disk / "ground_truth.csv", flush_every=37)
    sample = GroundTruthSample(stamp=0.0, position=np.array([0.1234567, -0.1, 0.02]),
                               quaternion=np.array([1.0, 0, 0, 0]), plate_roll=0.001, plate_pitch=-0.002,
                               world_from_plate=np.eye(4), ball_world=np.zeros(3))
    with pytest.raises(DiskFull, match="disk full: ground_truth.csv ends at its last whole row"):
        for i in range(100_000):
            w.write(dataclasses.replace(sample, stamp=i * 0.005))
    w.write(sample)          # later rows are dropped, not raised again
    w.close()
    text = (tiny_disk / "ground_truth.csv").read_text()
    assert text.endswith("\n") and all(line.count(",") == 9 for line in text.splitlines())
    gt = read_ground_truth(tiny_disk / "ground_truth.csv")
    assert len(gt) > 100 and np.allclose(np.diff(gt.t), 0.005)
    with pytest.raises(DiskFull):
        atomic_write_text(tiny_disk / "report.json", "x" * 100_000)
    assert sorted(p.name for p in tiny_disk.iterdir()) == [".report.json.reserve", "ground_truth.csv"]
    res.release()            # the reserved blocks: the report fits now
    assert free_bytes(tiny_disk) >= 64 * 1024
    atomic_write_text(tiny_disk / "report.json", "{}\n")
    assert (tiny_disk / "report.json").read_text() == "{}\n"


# ------------------------------------------------------------------------------------------- full stack
def _run_stack(run_dir: Path, *args: str, env: dict | None = None) -> dict:
    res = _cli("run", "--scenario", "paper-test-1", "--driver", "kinematic", "--out", str(run_dir), *args,
               env=env, timeout=900)
    rep = json.loads((run_dir / "report.json").read_text())
    return {"code": res.returncode, "stderr": res.stderr, "dir": run_dir, "report": rep,
            "logs": {p.stem: p.read_text(errors="replace") for p in (run_dir / "logs").glob("*.log")}}


@pytest.fixture(scope="module")
def router_killed(tmp_path_factory):
    return _run_stack(tmp_path_factory.mktemp("kill_router") / "run", "--duration", "8", "--fault", "kill:router@4")


@pytest.fixture(scope="module")
def router_stalled(tmp_path_factory):
    return _run_stack(tmp_path_factory.mktemp("stall_router") / "run", "--duration", "8",
                      "--fault", "stall:router@4+15")


@pytest.mark.parametrize("which", ["router_killed", "router_stalled"])
def test_losing_the_router_ends_the_run_failed_naming_it_with_the_plate_level(which, request):
    """The issue's rows "router SIGKILL at 4 s" (hung forever) and "router SIGSTOP 15 s" (ran uncontrolled,
    then 'the ball left the plate'): now every process notices, the robot levels the plate and holds it, the
    clock stops, the launcher ends the run failed with a reason naming the router."""
    run = request.getfixturevalue(which)
    rep = run["report"]
    assert run["code"] == 1 and rep["status"] == "failed"
    assert rep["end_reason"].startswith("lost the Zenoh router at tcp/127.0.0.1:")
    assert rep["processes"]["router"]["returncode"] == (-9 if which == "router_killed" else 0)
    (f,) = rep["faults"]
    o = f["outcome"]
    assert f["injected"] and o["ok"], o
    assert set(o["noticed_after_wall_s"]) == {"servo", "high-level", "robot"}
    safe = o["robot_safe_state"]
    assert safe["reason"].startswith("Zenoh router lost") and safe["level_at"] is not None
    assert o["plate_tilt_at_end"] <= faults_level_tol()
    assert "router lost: stopped commanding" in run["logs"]["servo"]
    assert "router lost: stopped commanding" in run["logs"]["high-level"]
    assert re.search(r"safe state at t=4\.0[01]", run["logs"]["robot"])
    # the plate was tilted when the router went (the ball rolling), level and still after
    gt = np.loadtxt(run["dir"] / "ground_truth.csv", delimiter=",", skiprows=1)
    t, tilt = gt[:, 0], np.maximum(np.abs(gt[:, 8]), np.abs(gt[:, 9]))
    assert tilt[np.argmin(np.abs(t - 4.0))] > 3 * faults_level_tol()
    assert safe["level_at"] - safe["t"] <= 0.2 and tilt[t >= safe["level_at"] - 1e-9].max() <= faults_level_tol()
    # simulated time stopped: nothing recorded beyond the leveling and its 50 ms of settling
    assert t[-1] <= safe["level_at"] + 0.1
    assert any(e["kind"] == "router_lost" for e in rep["events"])


def faults_level_tol() -> float:
    from ballplate.lab import faults

    return faults.LEVEL_TOL


def test_a_restarted_router_is_rejoined_and_test_1_still_completes(tmp_path):
    """restart:router@3: the clients reconnect by themselves, the robot holds the plate level and the clock
    meanwhile, lockstep resumes where it was, and Test 1 ends within 5 mm and 0.05 rad."""
    run = _run_stack(tmp_path / "run", "--fault", "restart:router@3")
    rep = run["report"]
    assert run["code"] == 0 and rep["status"] == "completed", (rep["status"], rep["end_reason"])
    (f,) = rep["faults"]
    o = f["outcome"]
    assert o["ok"], o
    assert o["plate_tilt_while_away"] <= faults_level_tol()
    m = rep["metrics"]
    assert m["final_position_error"] <= 0.005 and m["final_orientation_error"] <= 0.05
    assert "bus back at t=" in run["logs"]["robot"] and "router back: commanding again" in run["logs"]["servo"]
    assert "watchdog tripped" not in run["logs"]["servo"]
    gt = np.loadtxt(run["dir"] / "ground_truth.csv", delimiter=",", skiprows=1)
    assert np.allclose(np.diff(gt[:, 0]), 0.005)          # one clock, no gap and no burst across the outage


def test_a_disk_that_fills_mid_run_ends_it_failed_disk_full(tmp_path):
    """The issue's row "--out on a 2 MB tmpfs": no traceback, rows whole, no .tmp files, report.json written."""
    import os

    d = tmp_path / "full"
    d.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(d)]).returncode:
        pytest.skip("needs root to mount a small tmpfs")
    try:
        run = _run_stack(d / "run", "--duration", "12", env={"BALLPLATE_MIN_FREE_MB": "0.5"})
        rep = run["report"]
        assert run["code"] == 1 and rep["status"] == "failed" and rep["end_reason"].startswith("disk full")
        assert "Traceback" not in run["stderr"]
        assert not [p for p in d.rglob("*") if p.name.endswith(".tmp") or p.name.endswith(".reserve")]
        for name, cols in (("ground_truth.csv", 10), ("estimates.csv", None)):
            text = (d / "run" / name).read_text()
            rows = text.splitlines()
            assert text.endswith("\n") and len(rows) > 10
            n = cols or rows[0].count(",") + 1
            assert all(r.count(",") == n - 1 for r in rows), name
    finally:
        subprocess.run(["umount", "-l", str(d)])
