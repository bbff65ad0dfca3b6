"""The lockstep clock's protocol (ballplate_runtime.lockstep): incarnations, the ack window, join timeout.

Master and participants are real Zenoh sessions at a loopback router, in this process. Issue #19 item 2 (a
restarted process is a new participant from its first tick, the old one dropped at once) and issue #15
item 3 (the master takes an ack only for the tick it waits on and counts the rest; a participant that
registers and never acks is dropped ``join_timeout`` after another participant acked the tick, a slow but
working one is not).

No wall-clock figure is asserted: "the clock did not stall" is checked as "tick() returned" (with a generous
thread-join bound far above every timeout involved but the 30 s stall timeout, here set to 600 s).
"""
from __future__ import annotations

import queue
import threading
import time

import pytest

from ballplate_runtime.bus import BusConfig, Node
from ballplate_runtime.lockstep import LockstepMaster, LockstepParticipant, parse_participant
from ballplate_common import keys
from ballplate_common import messages as m

PERIOD = 0.005
BOUND = 60.0          # s: join bound for a tick that must return (never a timing claim)


@pytest.fixture
def bus(zenoh_router):
    nodes: list[Node] = []

    def open_node(name: str) -> Node:
        n = Node(name, BusConfig(connect=[zenoh_router])).open()
        nodes.append(n)
        return n

    yield open_node
    for n in reversed(nodes):
        n.close()


def next_tick(node: Node, timeout: float = BOUND) -> m.ClockTick:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            ev = node.events.get(timeout=0.1)
        except queue.Empty:
            continue
        if ev.key_name == keys.CLOCK_TICK.name:
            return ev.msg
    raise AssertionError("no tick")


class Ticker:
    """master.tick(seq) in a thread: ``done`` tells whether it returned."""

    def __init__(self, master: LockstepMaster, seq: int):
        self.thread = threading.Thread(target=master.tick, args=(seq, seq * PERIOD, PERIOD), daemon=True)
        self.thread.start()

    def returned(self, timeout: float = BOUND) -> bool:
        self.thread.join(timeout)
        return not self.thread.is_alive()

    def still_waiting(self, for_s: float = 0.3) -> bool:
        self.thread.join(for_s)
        return self.thread.is_alive()


def wait_participants(master: LockstepMaster, names: set[str], incarnation: dict[str, str] | None = None) -> None:
    deadline = time.monotonic() + BOUND
    while time.monotonic() < deadline:
        if names <= master.participants and all(master.incarnation(n) == i for n, i in (incarnation or {}).items()):
            return
        time.sleep(0.01)
    raise AssertionError(f"participants {names} not registered: {master.participants}")


def test_token_keys_carry_name_and_incarnation():
    key = keys.CLOCK_PARTICIPANT.key("ns", node="high-level", incarnation="ab12")
    assert key == "ns/clock/participant/high-level/ab12" and parse_participant(key) == ("high-level", "ab12")
    assert keys.CLOCK_PARTICIPANT.wildcard("ns") == "ns/clock/participant/*/*"


def test_only_the_ack_of_the_tick_waited_on_counts(bus):
    master = LockstepMaster(bus("robot"), stall_timeout=600.0)
    node = bus("servo")
    part = LockstepParticipant(node, "servo")
    wait_participants(master, {"servo"})
    tk = Ticker(master, 0)
    part.ack(next_tick(node))
    assert tk.returned()
    # a forged ack far ahead (the right name, key and incarnation: what an unsecured stack lets anyone send)
    forged = node.publisher(keys.CLOCK_ACK, node="servo")
    forged.put(m.ClockAck(stamp=0.0, seq=10**9, participant="servo", incarnation=part.incarnation))
    forged.put(m.ClockAck(stamp=0.0, seq=7, participant="servo", incarnation=part.incarnation))
    forged.put(m.ClockAck(stamp=0.0, seq=0, participant="servo", incarnation=part.incarnation))  # repeat: harmless
    deadline = time.monotonic() + BOUND
    while master.acks_rejected < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    tk = Ticker(master, 1)
    tick1 = next_tick(node)
    assert tk.still_waiting()                   # the forged acks did not stand in for tick 1's
    part.ack(tick1)
    assert tk.returned()
    assert master.acks_rejected == 2 and master.node.rejections.as_dict()[keys.CLOCK_ACK.name] == 2
    assert master.dropped == []


def test_a_restarted_participant_is_new_from_its_first_tick_and_the_old_one_is_dropped_at_once(bus):
    master = LockstepMaster(bus("robot"), stall_timeout=600.0)
    old_node = bus("servo")
    old = LockstepParticipant(old_node, "servo")
    wait_participants(master, {"servo"})
    tk = Ticker(master, 0)
    old.ack(next_tick(old_node))
    assert tk.returned()
    tk = Ticker(master, 1)
    assert next_tick(old_node).seq == 1          # the old one got tick 1 and does not ack it (it "dies" now)
    new_node = bus("servo-2")
    new = LockstepParticipant(new_node, "servo")   # the restart registers while the clock waits on tick 1
    assert new.incarnation != old.incarnation
    # tick 1 returns without an ack of either: the old incarnation is replaced, the new one never got tick 1
    assert tk.returned()
    assert [(n, r) for _, n, r in master.dropped] == [("servo", f"replaced by incarnation {new.incarnation}")]
    assert master.incarnation("servo") == new.incarnation
    # the old process's ack (late, or from a process that did not die) is not taken for the new one ...
    tk = Ticker(master, 2)
    assert next_tick(old_node).seq == 2
    old.ack(m.ClockTick(stamp=2 * PERIOD, seq=2, period=PERIOD))
    assert tk.still_waiting()
    # ... the new one is waited for from tick 2 on
    tick = next_tick(new_node)
    assert tick.seq == 2
    new.ack(tick)
    assert tk.returned()
    assert master.acks_late == 1 and master.acks_rejected == 0    # a departed incarnation's: ignored, no forgery
    # an ack from an incarnation that never was one is a forgery: counted
    forged = old_node.publisher(keys.CLOCK_ACK, node="servo")
    forged.put(m.ClockAck(stamp=0.0, seq=2, participant="servo", incarnation="feedfeedfeedfeed"))
    deadline = time.monotonic() + BOUND
    while master.acks_rejected < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert master.acks_rejected == 1
    old_node.close()                              # its token goes: nothing more is dropped (already replaced)
    time.sleep(0.3)
    assert len(master.dropped) == 1 and master.participants == {"servo"}


def test_a_token_that_never_acks_is_dropped_after_the_join_timeout(bus, caplog):
    master = LockstepMaster(bus("robot"), stall_timeout=600.0, join_timeout=1.0)
    node = bus("servo")
    part = LockstepParticipant(node, "servo")
    ghost = bus("rogue")
    ghost.declare_token(keys.CLOCK_PARTICIPANT, node="ghost", incarnation="1")
    wait_participants(master, {"servo", "ghost"})
    for seq in range(5):
        tk = Ticker(master, seq)
        part.ack(next_tick(node))
        assert tk.returned()
    assert [(n, r) for _, n, r in master.dropped] == [("ghost", "registered but no ack within 1 s")]
    assert master.participants == {"servo"}
    assert "participant ghost (incarnation 1) dropped at t=0.000: registered but no ack within 1 s" in caplog.text


def test_a_slow_but_working_participant_is_not_dropped(bus):
    """Once it has acked, only the stall timeout applies: a tick that takes it longer than the join timeout (a
    loaded machine) is waited for."""
    master = LockstepMaster(bus("robot"), stall_timeout=600.0, join_timeout=0.2)
    node = bus("high-level")
    part = LockstepParticipant(node, "high-level")
    wait_participants(master, {"high-level"})
    tk = Ticker(master, 0)
    part.ack(next_tick(node))
    assert tk.returned()
    tk = Ticker(master, 1)
    tick = next_tick(node)
    assert tk.still_waiting(for_s=1.0)           # five join timeouts: still waited for
    part.ack(tick)
    assert tk.returned() and master.dropped == []


def test_a_slow_first_tick_drops_nobody_while_nobody_has_answered_it(bus):
    """The join clock runs only once another participant acked the tick: a first tick delivered late on a
    loaded machine (measured 1.7 s in a full run) is no ghost."""
    master = LockstepMaster(bus("robot"), stall_timeout=600.0, join_timeout=0.2)
    nodes = {n: bus(n) for n in ("servo", "high-level")}
    parts = {n: LockstepParticipant(nd, n) for n, nd in nodes.items()}
    wait_participants(master, set(parts))
    tk = Ticker(master, 0)
    ticks = {n: next_tick(nd) for n, nd in nodes.items()}
    assert tk.still_waiting(for_s=1.0)            # five join timeouts, no ack from anyone: nobody dropped
    for n in parts:
        parts[n].ack(ticks[n])
    assert tk.returned() and master.dropped == []


def test_a_participant_dropped_for_silence_is_waited_for_again_once_it_acks_the_current_tick(bus):
    master = LockstepMaster(bus("robot"), stall_timeout=600.0, join_timeout=0.2)
    servo_node = bus("servo")
    servo = LockstepParticipant(servo_node, "servo")
    node = bus("high-level")
    part = LockstepParticipant(node, "high-level")   # slow to start: misses its first tick's window
    wait_participants(master, {"servo", "high-level"})
    tk = Ticker(master, 0)
    servo.ack(next_tick(servo_node))
    assert tk.returned()
    assert master.participants == {"servo"} and [n for _, n, _ in master.dropped] == ["high-level"]
    next_tick(node)
    tk = Ticker(master, 1)
    servo.ack(next_tick(servo_node))
    assert tk.returned()                          # not waited for meanwhile
    part.ack(next_tick(node))                     # it catches up with the tick the clock is on
    deadline = time.monotonic() + BOUND
    while master.participants != {"high-level"} and time.monotonic() < deadline:
        time.sleep(0.01)
    assert master.participants == {"servo", "high-level"}
    tk = Ticker(master, 2)
    servo.ack(next_tick(servo_node))
    tick = next_tick(node)
    assert tk.still_waiting()                     # waited for again
    part.ack(tick)
    assert tk.returned()


def test_a_begun_tick_waits_until_its_condition_or_its_acks(bus):
    """``begin`` publishes without waiting; ``wait(until=...)`` returns (False, None) once ``until()`` holds
    (re-checked on ``poke``), and (True, wake) once every participant acked, whatever ``until`` says."""
    master = LockstepMaster(bus("robot"), stall_timeout=600.0)
    node = bus("servo")
    part = LockstepParticipant(node, "servo")
    wait_participants(master, {"servo"})
    pending = master.begin(0, 0.0, PERIOD, "act", [0.0, PERIOD])
    tick = next_tick(node)
    assert tick.seq == 0 and tick.stage == "act" and list(tick.stamps) == [0.0, PERIOD]
    flag = threading.Event()
    result: list = []
    waiter = threading.Thread(target=lambda: result.append(master.wait(pending, flag.is_set)), daemon=True)
    waiter.start()
    waiter.join(0.3)
    assert waiter.is_alive()                  # no ack, condition false: still waiting
    flag.set()
    master.poke()
    waiter.join(BOUND)
    assert result == [(False, None)]          # the condition ended the wait, the tick is still due
    part.ack(tick, wake=3 * PERIOD)
    assert master.wait(pending, lambda: False) == (True, 3 * PERIOD)
    assert master.wait(pending, lambda: True) == (True, 3 * PERIOD)   # acked: done, whatever the condition
    assert master.dropped == []
