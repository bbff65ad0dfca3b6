"""The in-memory bus: Zenoh's key matching, fan-out, liveliness, rejection of malformed payloads, that
MemoryNode offers what the services use of Node, and the servo's routing on it (no router, no subprocess)."""
from __future__ import annotations

import ast
import inspect
import itertools
import math
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ballplate_common import keys
from ballplate_common import messages as m
from ballplate_common.plate import roll_pitch
from tests.support import serve_station_arm
from ballplate_runtime.bus import ROUTER, BusConfig, Event, Node
from ballplate_runtime.lockstep import LockstepMaster
from ballplate_runtime.memory_bus import MemoryBus, MemoryNode, intersects
from services.servo.config import ServoConfig
from services.servo.service import ServoService

ROOT = Path(__file__).resolve().parents[1]
DT = 0.005


def drain(node: MemoryNode) -> list[Event]:
    out = []
    while not node.events.empty():
        out.append(node.events.get_nowait())
    return out


# --------------------------------------------------------------------------------------------- keys
EXPRS = ["a", "b", "a/b", "a/c", "a/b/c", "*", "a/*", "*/b", "*/*", "a/*/c", "**", "a/**", "**/c", "a/**/c",
         "a/b/**", "*/**", "*/**/c", "**/b/**", "**/a/b", "a/**/b/**/c", "a/*/**", "a/*/*/c"]


def test_key_matching_agrees_with_zenoh():
    """Every pair, both ways: ``*`` is one chunk, ``**`` any number of chunks (none included)."""
    diff = [(a, b) for a, b in itertools.product(EXPRS, repeat=2)
            if intersects(a, b) != zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))]
    assert diff == []
    assert intersects("a/**", "a") and not intersects("a/*", "a") and not intersects("a/*", "a/b/c")


@pytest.mark.parametrize("expr", ["a//b", "/a", "a/", "a/b$*", "a*/b", "a/?", "a/#", "a/@v"])
def test_unsupported_key_expressions_are_refused(expr):
    with pytest.raises(ValueError):
        intersects(expr, "a/b")


# --------------------------------------------------------------------------------------------- the bus
def test_fan_out_by_key_expression_in_publication_order():
    bus = MemoryBus()
    robot, a, b, other = (MemoryNode(n, bus).open() for n in ("robot", "a", "b", "other"))
    a.subscribe(keys.PLATE_SETPOINT)
    b.subscribe(keys.PLATE_SETPOINT)
    other.subscribe(keys.JOINT_STATE)
    acks: list[Event] = []
    robot.subscribe(keys.CLOCK_ACK, acks.append, wildcard=True)
    pub = robot.publisher(keys.PLATE_SETPOINT)
    for i in range(5):
        pub.put(m.PlateSetpoint(stamp=i * 0.02, seq=i, roll=0.0, pitch=0.0))
    for node in (a, b):
        got = drain(node)
        assert [e.msg.seq for e in got] == list(range(5))
        assert {(e.key_name, e.key) for e in got} == {("plate_setpoint", keys.PLATE_SETPOINT.key())}
    assert drain(other) == []
    a.publisher(keys.CLOCK_ACK, node="a").put(m.ClockAck(stamp=0.0, seq=1, participant="a", incarnation="x"))
    assert [(e.key, e.msg.participant) for e in acks] == [(keys.CLOCK_ACK.key(node="a"), "a")]
    with pytest.raises(AssertionError):   # a typed publisher carries its key's schema only
        pub.put(m.ClockTick(stamp=0.0, seq=1, period=DT))


def test_fan_out_is_thread_safe():
    bus = MemoryBus()
    sub = MemoryNode("sub", bus).open()
    sub.subscribe(keys.PLATE_SETPOINT)
    pubs = [MemoryNode(f"p{i}", bus).open().publisher(keys.PLATE_SETPOINT) for i in range(4)]

    def publish(i: int) -> None:
        for k in range(200):
            pubs[i].put(m.PlateSetpoint(stamp=float(k), seq=1000 * i + k, roll=0.0, pitch=0.0))

    threads = [threading.Thread(target=publish, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seqs = [e.msg.seq for e in drain(sub)]
    assert sorted(seqs) == sorted(1000 * i + k for i in range(4) for k in range(200))
    for i in range(4):   # each publisher's messages in its order
        mine = [s for s in seqs if s // 1000 == i]
        assert mine == sorted(mine)


def test_malformed_oversized_and_wrong_schema_payloads_are_counted_not_delivered():
    bus = MemoryBus()
    node = MemoryNode("servo", bus).open()
    node.subscribe(keys.PLATE_SETPOINT)
    key = keys.PLATE_SETPOINT.key()
    bus.put(key, b"\x00garbage")
    bus.put(key, m.encode(m.JointCommand(stamp=0.0, position=[0.0], velocity=[0.0])))          # wrong schema
    bus.put(key, m.encode(m.PlateSetpoint(stamp=0.0, roll=math.nan, pitch=0.0)))               # invalid
    bus.put(key, b"\x00" * (keys.PLATE_SETPOINT.max_payload + 1))                               # oversized
    bus.put(key, m.encode(m.PlateSetpoint(stamp=1.0, seq=7, roll=0.0, pitch=0.0)))
    assert [e.msg.seq for e in drain(node)] == [7]
    assert node.rejections.by_key == {"plate_setpoint": 4} and node.rejections.total == 4


def test_liveliness_appears_and_disappears_for_the_other_nodes():
    bus = MemoryBus()
    watcher = MemoryNode("watcher", bus).open()
    early = MemoryNode("early", bus).open()
    seen: list[tuple[str, bool]] = []
    watcher.watch_liveliness(keys.NODE_ALIVE, lambda ev: seen.append((ev.key.rsplit("/", 1)[-1], ev.msg)))
    assert sorted(seen) == [("early", True), ("watcher", True)]    # the history: tokens already up
    late = MemoryNode("late", bus)
    assert watcher.alive_nodes() == {"watcher", "early"}
    with late:
        late.declare_token(keys.CLOCK_PARTICIPANT, node="late", incarnation="abc")
        assert seen[-1] == ("late", True) and watcher.alive_nodes() == {"watcher", "early", "late"}
        clock: list[Event] = []
        watcher.watch_liveliness(keys.CLOCK_PARTICIPANT, clock.append)
        assert [(e.key_name, e.key, e.msg) for e in clock] == [
            ("clock_participant", keys.CLOCK_PARTICIPANT.key(node="late", incarnation="abc"), True)]
    assert seen[-1] == ("late", False) and clock[-1].msg is False
    early.close()
    assert seen[-1] == ("early", False) and watcher.alive_nodes() == {"watcher"}
    first, second = (bus.declare_token(keys.NODE_ALIVE.key(node="twin")) for _ in range(2))
    first.undeclare()
    first.undeclare()
    assert seen[-1] == ("twin", True) and "twin" in watcher.alive_nodes()   # a key is alive while a token is
    second.undeclare()
    assert seen[-1] == ("twin", False) and seen.count(("twin", True)) == 1


def test_queries_answer_from_the_queryables_and_reject_invalid_replies():
    bus = MemoryBus()
    robot, hl = MemoryNode("robot", bus).open(), MemoryNode("highlevel", bus).open()
    assert hl.query(keys.NODE_STATUS, node="robot") is None
    robot.serve(keys.NODE_STATUS, lambda: m.NodeStatus(stamp=1.0, node="robot", state="active"), node="robot")
    assert hl.query(keys.NODE_STATUS, node="robot").state == "active"
    bus.serve(keys.NODE_STATUS.key(node="rogue"), lambda: b"\x00garbage")
    assert hl.query(keys.NODE_STATUS, node="rogue") is None and hl.rejections.by_key == {"node_status": 1}


def test_a_simulated_router_loss_cuts_the_node_off_and_is_announced():
    bus = MemoryBus()
    node, peer = MemoryNode("servo", bus).open(), MemoryNode("robot", bus).open()
    node.watch_router()
    node.subscribe(keys.JOINT_STATE)
    peer.subscribe(keys.JOINT_COMMAND)
    js, cmd = peer.publisher(keys.JOINT_STATE), node.publisher(keys.JOINT_COMMAND)
    state = m.JointState(stamp=0.0, name=["j"], position=[0.0], velocity=[0.0], effort=[0.0])
    command = m.JointCommand(stamp=0.0, position=[0.0], velocity=[0.0])
    assert node.router_ok and node.router_losses == 0
    node.lose_router()
    assert not node.router_ok and node.router_losses == 1 and node.router_lost_at is not None
    js.put(state)
    cmd.put(command)
    assert [(e.key_name, e.key, e.msg) for e in drain(node)] == [(ROUTER, "memory", False)]
    assert drain(peer) == []
    node.restore_router()
    js.put(state)
    cmd.put(command)
    assert [(e.key_name, e.msg) for e in drain(node)] == [(ROUTER, True), ("joint_state", state)]
    assert [e.msg for e in drain(peer)] == [command]
    assert node.router_ok and node.router_lost_at is None and node.router_losses == 1


# --------------------------------------------------------------------------------------------- no drift
def node_names_used(tree: ast.AST) -> set[str]:
    """Attributes read on ``node`` or ``<anything>.node`` in ``tree``."""
    def is_node(e: ast.expr) -> bool:
        return (isinstance(e, ast.Name) and e.id == "node") or (isinstance(e, ast.Attribute) and e.attr == "node")
    return {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and is_node(n.value)}


def names_services_use() -> set[str]:
    """What the services touch of their node: in services/, and in the runtime helpers they hand it to."""
    used: set[str] = set()
    for path in (ROOT / "services").rglob("*.py"):
        used |= node_names_used(ast.parse(path.read_text()))
    helpers = {"ballplate_runtime/lockstep.py": {"LockstepParticipant"}, "ballplate_runtime/status.py":
               {"LatchedStatus"}, "ballplate_runtime/stats.py": {"write_stats", "node_subscriptions"}}
    for rel, names in helpers.items():
        defs = [d for d in ast.walk(ast.parse((ROOT / rel).read_text()))
                if isinstance(d, (ast.ClassDef, ast.FunctionDef)) and d.name in names]
        assert {d.name for d in defs} == names, f"{rel}: {names} not found (renamed? update this test)"
        for d in defs:
            used |= node_names_used(d)
    return used


def public(obj: object) -> set[str]:
    return {n for n in dir(obj) if not n.startswith("_")}


def parameters(fn: object) -> list[tuple[str, object, object]]:
    return [(p.name, p.kind, p.default) for p in inspect.signature(fn).parameters.values()]


NODE_ONLY = {"bus", "session"}                          # the Zenoh side: a BusConfig, a zenoh.Session
MEMORY_ONLY = {"memory_bus", "lose_router", "restore_router"}


def test_memory_node_offers_what_the_services_use_of_node():
    used = names_services_use()
    assert {"subscribe", "publisher", "events", "rejections", "watch_router"} <= used   # the scan sees them
    zenoh_node = Node("n", BusConfig())      # not opened: no session, no router
    memory_node = MemoryNode("n", MemoryBus())
    assert used - public(zenoh_node) == set()
    assert used - public(memory_node) == set()
    assert used & NODE_ONLY == set(), "a service uses the Zenoh side of its node: the memory bus lacks it"
    assert public(zenoh_node) - NODE_ONLY == public(memory_node) - MEMORY_ONLY


def test_memory_node_methods_take_the_same_arguments():
    for name in sorted(public(Node)):
        attr = inspect.getattr_static(Node, name)
        if name in NODE_ONLY:
            continue
        twin = inspect.getattr_static(MemoryNode, name)
        assert type(twin) is type(attr), name
        if callable(attr):
            assert parameters(getattr(MemoryNode, name)) == parameters(getattr(Node, name)), name


# --------------------------------------------------------------------------------------------- the servo
class Peers:
    """The servo's peers on one memory bus: the robot (joint states, ticks; its joints follow the commands)
    and the high level (setpoints); the servo's events are handled in this thread."""

    def __init__(self, config: ServoConfig | None = None):
        self.bus = MemoryBus()
        self.robot = MemoryNode("robot", self.bus).open()
        serve_station_arm(self.robot)
        self.highlevel = MemoryNode("highlevel", self.bus).open()
        self.participants: list[Event] = []
        self.robot.watch_liveliness(keys.CLOCK_PARTICIPANT, self.participants.append)
        for spec in (keys.JOINT_COMMAND, keys.SERVO_STATUS):
            self.robot.subscribe(spec)
        self.robot.subscribe(keys.CLOCK_ACK, wildcard=True)
        self.js_pub = self.robot.publisher(keys.JOINT_STATE)
        self.tick_pub = self.robot.publisher(keys.CLOCK_TICK)
        self.sp_pub = self.highlevel.publisher(keys.PLATE_SETPOINT)
        self.node = MemoryNode("servo", self.bus).open()
        self.service = ServoService(config or ServoConfig(), self.node)
        self.arm = self.service.core.arm
        self.q = np.asarray(self.service.core.home, float)
        self.commands: list[m.JointCommand] = []
        self.statuses: list[m.ServoStatus] = []
        self.acks: list[m.ClockAck] = []
        self.seq = 0

    def tilt(self) -> np.ndarray:
        return np.array(roll_pitch(self.arm.world_from_plate(self.q)[:3, :3]))

    def tick(self, t: float, setpoint: tuple[float, float] | None = None) -> None:
        """The robot's state for t, a setpoint stamped t (usable from the next tick), then the tick."""
        self.seq += 1
        self.js_pub.put(m.JointState(stamp=t, name=list(self.arm.joint_names), position=[float(v) for v in self.q],
                                     velocity=[0.0] * self.arm.dof, effort=[0.0] * self.arm.dof))
        if setpoint is not None:
            self.sp_pub.put(m.PlateSetpoint(stamp=t, seq=self.seq, roll=setpoint[0], pitch=setpoint[1]))
        self.tick_pub.put(m.ClockTick(stamp=t, seq=self.seq, period=DT))
        self.pump()

    def pump(self) -> None:
        for ev in drain(self.node):
            self.service.handle(ev)
        for ev in drain(self.robot):
            if isinstance(ev.msg, m.JointCommand):
                self.commands.append(ev.msg)
                self.q = np.asarray(ev.msg.position)
            elif isinstance(ev.msg, m.ServoStatus):
                self.statuses.append(ev.msg)
            elif isinstance(ev.msg, m.ClockAck):
                self.acks.append(ev.msg)


def test_servo_routing_setpoints_ticks_and_joint_states_to_commands():
    rig = Peers()
    cfg, service = rig.service.cfg, rig.service
    assert [(e.key, e.msg) for e in rig.participants] == [
        (keys.CLOCK_PARTICIPANT.key(node="servo", incarnation=service.clock.incarnation), True)]
    assert rig.robot.query(keys.NODE_STATUS, node="servo").state == "unconfigured"
    service.lifecycle("active", cfg.clock)
    assert rig.robot.query(keys.NODE_STATUS, node="servo").state == "active"

    target = (0.08, -0.06)
    for k in range(1, 201):                                    # 1 s of a 50 Hz high level
        rig.tick(k * DT, target if k % 4 == 0 else None)
    assert [a.seq for a in rig.acks] == list(range(1, 201))   # every tick acked, after its outputs
    assert [c.stamp for c in rig.commands] == pytest.approx([k * DT for k in range(1, 201)])
    assert np.allclose(rig.tilt(), target, atol=2e-4)
    assert rig.statuses[-1].mode == "tracking" and rig.statuses[-1].rejected == 0

    # what the bus refuses never reaches the servo, and its status counts it
    rig.bus.put(keys.PLATE_SETPOINT.key(), b"\x00garbage")
    rig.bus.put(keys.JOINT_STATE.key(), b"\x00" * (keys.JOINT_STATE.max_payload + 1))
    rig.tick_pub.put(m.ClockTick(stamp=1e6, seq=10**9, period=DT))   # forged: refused, not acked
    rig.pump()
    assert rig.node.rejections.by_key == {"plate_setpoint": 1, "joint_state": 1}
    assert rig.acks[-1].seq == 200 and service.ticks_guard.rejected == 1

    # the high level falls silent: the watchdog levels the plate and holds it
    last_sp = 200 * DT
    for k in range(201, 341):
        rig.tick(k * DT)
    trip = next(s for s in rig.statuses if s.watchdog_tripped)
    assert cfg.watchdog_timeout - 1e-9 <= trip.stamp - last_sp <= cfg.watchdog_timeout + DT + 1e-9
    modes = [s.mode for s in rig.statuses if s.watchdog_tripped]
    assert modes[0] == "leveling" and modes[-1] == "level_hold"
    assert np.linalg.norm(rig.tilt()) < 2e-4
    assert rig.statuses[-1].rejected == 3                     # 2 at the bus + 1 tick

    # the router goes: the servo stops commanding; it comes back: commanding again from the measured posture
    rig.node.lose_router()
    rig.pump()
    n = len(rig.commands)
    rig.tick(341 * DT)
    assert not service.commanding and len(rig.commands) == n and rig.acks[-1].seq == 340
    rig.node.restore_router()
    rig.tick(342 * DT)
    assert service.commanding and len(rig.commands) == n + 1 and service.core.mode == "waiting"


def test_lockstep_master_and_servo_thread_on_one_memory_bus():
    """The lockstep protocol itself over the memory bus: the servo's main loop in its own thread."""
    bus = MemoryBus()
    robot = MemoryNode("robot", bus).open()
    serve_station_arm(robot)
    master = LockstepMaster(robot, stall_timeout=20.0)
    robot.subscribe(keys.JOINT_COMMAND)
    js_pub = robot.publisher(keys.JOINT_STATE)
    node = MemoryNode("servo", bus).open()
    service = ServoService(ServoConfig(), node)
    arm = service.core.arm
    stop = threading.Event()
    loop = threading.Thread(target=service.run, args=(stop,), daemon=True)
    loop.start()
    try:
        master.wait_for(["servo"], timeout=10)
        for k in range(1, 21):
            js_pub.put(m.JointState(stamp=k * DT, name=list(arm.joint_names),
                                    position=[float(v) for v in service.core.home],
                                    velocity=[0.0] * arm.dof, effort=[0.0] * arm.dof))
            master.tick(k, k * DT, DT)
        assert master.participants == {"servo"} and master.dropped == [] and master.acks_rejected == 0
        assert [e.msg.stamp for e in drain(robot)] == pytest.approx([k * DT for k in range(1, 21)])
    finally:
        stop.set()
        loop.join(timeout=10)
        node.close()
    assert not loop.is_alive()
    assert master.participants == set() and master.dropped[-1][1:] == ("servo", "liveliness lost")


# --------------------------------------------------------------------------------------------- the high level
def test_high_level_routing_on_a_memory_bus(tmp_path):
    """A real HighLevelService on a MemoryNode, the robot as a peer node (calibration, joint states, stereo
    pairs every 4th tick, ticks): calibrated, every tick acked after its outputs, a status per frame; what the
    bus or the service refuses is counted in its status; a router loss stops its setpoints."""
    from ballplate_common.camera import StereoRigConfig
    from ballplate_common.station import StationConfig
    from services.highlevel.config import HighLevelConfig
    from services.highlevel.service import HighLevelService

    arm = StationConfig().arm_model()
    calib = StereoRigConfig(width=64, height=48).build()
    bus = MemoryBus()
    robot = MemoryNode("robot", bus).open()
    serve_station_arm(robot)
    robot.subscribe(keys.HIGHLEVEL_STATUS)
    robot.subscribe(keys.CLOCK_ACK, wildcard=True)
    node = MemoryNode("high-level", bus).open()
    cfg = HighLevelConfig.from_dict({"clock": "lockstep", "run_dir": str(tmp_path / "run"), "goal": [0.08, -0.08],
                                     "goal_rotation": [1, 0, 0, 0, 0, -1, 0, 1, 0]})
    service = HighLevelService(cfg, node)
    pubs = {s.name: robot.publisher(s) for s in (keys.STEREO_CALIBRATION, keys.JOINT_STATE, keys.STEREO_IMAGES,
                                                 keys.CLOCK_TICK)}
    statuses: list[m.HighLevelStatus] = []
    acks: list[m.ClockAck] = []
    blank = bytes(64 * 48)

    def tick(k: int) -> None:
        t = k * DT
        pubs["joint_state"].put(m.JointState(stamp=t, name=list(arm.joint_names),
                                             position=[float(v) for v in StationConfig().home_q],
                                             velocity=[0.0] * arm.dof, effort=[0.0] * arm.dof))
        if k % 4 == 0:
            pubs["stereo_images"].put(m.StereoImagePair(stamp=t, width=64, height=48, left=blank, right=blank))
        pubs["clock_tick"].put(m.ClockTick(stamp=t, seq=k, period=DT))
        for ev in drain(node):
            service.handle(ev)
        for ev in drain(robot):
            (statuses if isinstance(ev.msg, m.HighLevelStatus) else acks if isinstance(ev.msg, m.ClockAck)
             else []).append(ev.msg)

    pubs["stereo_calibration"].put(calib.to_msg(stamp=0.0))   # published (the robot also serves it)
    for k in range(1, 81):
        tick(k)
    assert service.core.calibration is not None
    assert [a.seq for a in acks] == list(range(1, 81))
    assert statuses[0].stamp == pytest.approx(DT) and statuses[0].detail == "no images"   # before the first pair
    # then one per stereo pair, at its tick; no ball in blank images
    assert [s.stamp for s in statuses[1:]] == pytest.approx([4 * DT * i for i in range(1, 21)])
    assert {(s.phase, s.detail) for s in statuses[1:]} == {("acquiring", "looking for the ball")}
    assert statuses[-1].rejected == 0

    bus.put(keys.STEREO_IMAGES.key(), b"\x00garbage")                  # refused at the node
    pubs["stereo_images"].put(m.StereoImagePair(stamp=81 * DT, width=32, height=32, left=bytes(1024),
                                                right=bytes(1024)))    # refused by the service: not calibrated size
    for k in range(81, 89):
        tick(k)
    assert node.rejections.by_key == {"stereo_images": 1}
    assert statuses[-1].rejected == 2 and [a.seq for a in acks][-1] == 88

    assert service.commanding
    node.lose_router()
    for ev in drain(node):
        service.handle(ev)
    assert not service.commanding and len(service.router_lost) == 1
    node.restore_router()
    for ev in drain(node):
        service.handle(ev)
    assert service.commanding
    service.core.close()   # its run files
