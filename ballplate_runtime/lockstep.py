"""Lockstep clock over Zenoh: simulated time advances only when every registered participant answered.

Protocol (keys in ``ballplate_common.keys``):

1. A participant process subscribes ``clock/tick``, then declares the liveliness token
   ``clock/participant/<name>/<incarnation>``: ``incarnation`` is a fresh random id per process start, so a
   restarted process is a *new* participant, never mistaken for the one it replaces.
2. The master (the simulated robot) publishes its state for time t_k (joint state, images due at t_k, ...),
   then a ``ClockTick(seq, stamp=t_k)``.
3. Each participant does its work for t_k, publishes its outputs, *then* ``ClockAck(seq, incarnation)`` on
   ``clock/ack/<name>``. Zenoh delivers one session's messages in order through the router, so the
   master has every output of tick k once it holds all acks of tick k.
4. The master applies the outputs and steps to t_{k+1}.

Two exchange patterns (``ClockTick.stage``; the robot's ``lockstep_exchange`` chooses):

* ``period``: one ``stage="all"`` tick per control period; every participant works at every tick.
* ``frame`` (the default): one exchange per camera frame, in two stages at the same t_k. The ``sense`` tick
  goes first: the high level works (the frame's images were published before it) and says in its ack's
  ``wake`` when it needs its next tick at the latest (a frame without images falls due); the servo acks at
  once. Then the master fixes the exchange's length, the periods t_k .. t_{k+n-1} until the next one (the next
  period at which a stereo pair can be published, any participant's ``wake``, or ``max_periods``), and
  publishes the ``act`` tick with those ``stamps``: the servo runs its control period for each in turn (with
  the setpoint the sense stage just produced usable from t_{k+1}, as in ``period``), publishes the n commands,
  and acks; the high level acks at once. The master then publishes the joint state and applies the command of
  each period t_{k+1} .. t_{k+n-1} without waiting on anyone.

  The ticks a participant sees are the same in both patterns wherever it has work, and what it may use at each
  is the same: so the trajectories are identical, bit for bit (a test runs both). The one difference is what
  the servo has *measured* when it computes t_{k+i}: the joint state of t_k (it uses the measured state only to
  start, and to re-seed after a stall of the robot's joint states longer than ``reseed_after``, 50 ms, far
  above the 15 ms an exchange can add). A participant that needs every period's feedback (a joint-level
  controller closing a loop at 200 Hz) sets ``wake`` to the next period in every ``sense`` ack, which makes
  every period an exchange, or the run uses ``lockstep_exchange = "period"``.

The master never waits forever, and an ack cannot be forged into the future:

* it takes an ack only for the tick it is waiting on (the window), from the live incarnation of its name, on
  that name's own key (which access control restricts); every other ack is counted (``rejections`` of
  ``clock_ack``) and ignored. A forged ``seq = 10**9`` no longer tells it "done with every future tick".
* a new incarnation of a name replaces the old one at once (the old one is dropped, logged); it is waited for
  from the first tick published after it registered (it cannot have received an earlier one);
* a token that disappears drops its participant (logged);
* one that registered but has **never** acked is dropped ``join_timeout`` wall seconds (1 s) after another
  participant acked the tick it is waited for on (the tick is out and being answered: a slow delivery of the
  run's first tick on a loaded machine, measured 1.7 s, drops nobody): a ghost token costs one second, not the
  stall timeout. Once a participant has acked a tick, it is a working one and only ``stall_timeout`` (30 s, for
  a loaded machine) of silence drops it.
* a participant dropped for silence whose token is still up is not forgotten: when it acks the tick being
  waited on again (a slow one that caught up), it is waited for again from the next tick (logged).
"""
from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

from ballplate_common import keys
from ballplate_common import messages as msgs

from .bus import Event, Node

log = logging.getLogger("ballplate_runtime.lockstep")


def new_incarnation() -> str:
    """A fresh id for one process instance (random: pids repeat across containers and restarts)."""
    return uuid.uuid4().hex[:16]


def parse_participant(key: str) -> tuple[str, str]:
    """``(name, incarnation)`` of a ``.../clock/participant/<name>/<incarnation>`` token key."""
    parts = key.rsplit("/", 2)
    return (parts[-2], parts[-1]) if len(parts) == 3 else (parts[-1], "")


class LockstepParticipant:
    """Registers ``name`` with the clock; ticks arrive on the node's event queue as ``clock_tick`` events."""

    def __init__(self, node: Node, name: str | None = None, incarnation: str | None = None):
        self.node, self.name = node, name or node.name
        self.incarnation = incarnation or new_incarnation()
        node.subscribe(keys.CLOCK_TICK)       # before the token: the master waits for us from the next tick on
        self._ack = node.publisher(keys.CLOCK_ACK, node=self.name)
        node.declare_token(keys.CLOCK_PARTICIPANT, node=self.name, incarnation=self.incarnation)

    def ack(self, tick: msgs.ClockTick, wake: float = -1.0) -> None:
        """Done with ``tick`` (publish its outputs first); ``wake``: the bus time by which the next ``sense``
        tick is needed (-1: no particular time)."""
        self._ack.put(msgs.ClockAck(stamp=tick.stamp, seq=tick.seq, participant=self.name,
                                    incarnation=self.incarnation, wake=wake))


@dataclass(eq=False)          # identity semantics: a set of incarnations
class _Member:
    name: str
    incarnation: str
    acked: int = -1                    # newest tick seq acked
    ever_acked: bool = False
    first_waited: float | None = None  # never acked: monotonic time another participant first acked a tick
                                       # it was waited for on (its join clock starts)
    excluded: str = ""                 # non-empty: dropped for silence (token still up), the reason
    wake: float = -1.0                 # the wake of its newest accepted ack


@dataclass
class PendingTick:
    """A tick published and not fully acked yet (:meth:`LockstepMaster.begin`)."""

    seq: int
    t: float
    stage: str
    joins: int                       # the master's join count when it was published
    start: float                     # monotonic, for the stall timeout
    waiting_for: list["_Member"]


class LockstepMaster:
    """The clock side. ``tick()`` publishes one tick and blocks until every live participant acked it."""

    def __init__(self, node: Node, stall_timeout: float = 30.0, stop: threading.Event | None = None,
                 join_timeout: float = 1.0, abort: "Callable[[], bool] | None" = None):
        self.node = node
        # checked while waiting for acks: True (e.g. the session lost its router) ends the wait at once, so the
        # robot can go to its safe state instead of waiting for acks that cannot come (their tokens may outlive
        # the router's death in this session for a while)
        self._abort = abort
        self.stall_timeout = stall_timeout
        self.join_timeout = join_timeout   # wall s a registered participant may go without its first ack
        self._stop = stop            # set (e.g. by SIGTERM): tick() and wait_for() return/raise promptly
        self._cv = threading.Condition()
        self._live: dict[str, _Member] = {}          # name -> its live incarnation
        self._seq: int | None = None                 # the tick being waited on (the ack window)
        self.dropped: list[tuple[float, str, str]] = []   # (sim time, participant, reason)
        self.acks_rejected = 0
        self.acks_late = 0                           # acks of incarnations that left (in flight): ignored
        self.joins = 0                               # incarnations that registered (restarts included)
        self._gone: dict[tuple[str, str], None] = {}  # the last incarnations that left or were replaced
        self._now = 0.0
        self._tick_pub = node.publisher(keys.CLOCK_TICK)
        node.watch_liveliness(keys.CLOCK_PARTICIPANT, self._on_participant)
        node.subscribe(keys.CLOCK_ACK, self._on_ack, wildcard=True)

    # callbacks run in Zenoh threads
    def _left(self, m: _Member) -> None:
        self._gone[(m.name, m.incarnation)] = None
        while len(self._gone) > 64:
            del self._gone[next(iter(self._gone))]

    def _drop(self, m: _Member, reason: str, level: int = logging.WARNING) -> None:
        self.dropped.append((self._now, m.name, reason))
        log.log(level, "lockstep: participant %s (incarnation %s) dropped at t=%.3f: %s",
                m.name, m.incarnation, self._now, reason)

    def _on_participant(self, ev: Event) -> None:
        name, inc = parse_participant(ev.key)
        with self._cv:
            cur = self._live.get(name)
            if ev.msg:
                if cur is not None and cur.incarnation == inc:
                    return
                if cur is not None:   # restarted: the old process is gone, whatever its token still says
                    self._drop(cur, f"replaced by incarnation {inc}")
                    self._left(cur)
                self._live[name] = _Member(name, inc)
                self.joins += 1
                log.info("lockstep: participant %s joined at t=%.3f (incarnation %s)", name, self._now, inc)
            elif cur is not None and cur.incarnation == inc:
                del self._live[name]
                self._left(cur)
                self.dropped.append((self._now, name, "liveliness lost"))
                log.warning("lockstep: participant %s disappeared at t=%.3f, dropped", name, self._now)
            self._cv.notify_all()

    def _reject_ack(self, reason: str) -> None:
        self.acks_rejected += 1
        self.node.rejections.add(keys.CLOCK_ACK.name, reason)

    def _on_ack(self, ev: Event) -> None:
        ack: msgs.ClockAck = ev.msg
        if ev.key.rsplit("/", 1)[-1] != ack.participant:
            # an ack must come on its sender's own key (which access control restricts): no acking for others
            with self._cv:
                self._reject_ack(f"ack for {ack.participant!r} on {ev.key}")
            return
        with self._cv:
            m = self._live.get(ack.participant)
            if (m is None or m.incarnation != ack.incarnation) and (ack.participant, ack.incarnation) in self._gone:
                self.acks_late += 1   # sent before its process left (its token's loss overtook it): no forgery
                return
            if m is None or m.incarnation != ack.incarnation:
                self._reject_ack(f"ack from {ack.participant!r} incarnation {ack.incarnation!r}, "
                                 f"not a live participant")
                return
            if ack.seq != self._seq:
                if m.excluded and self._seq is not None and m.acked < ack.seq < self._seq:
                    self.acks_late += 1     # a dropped slow one catching up with the ticks it has queued
                elif ack.seq != m.acked:    # a repeated ack of the last tick is harmless, anything else is not
                    self._reject_ack(f"ack of {ack.participant!r} for tick {ack.seq} while waiting on {self._seq}")
                return
            m.acked, m.ever_acked, m.wake = ack.seq, True, ack.wake
            if m.excluded:
                log.warning("lockstep: participant %s acks again at t=%.3f (was dropped: %s); waited for "
                            "from the next tick", m.name, self._now, m.excluded)
                m.excluded = ""
                m.first_waited = None
            self._cv.notify_all()

    @property
    def participants(self) -> set[str]:
        """Names of the participants waited for (live and not dropped for silence)."""
        with self._cv:
            return {n for n, m in self._live.items() if not m.excluded}

    def incarnation(self, name: str) -> str | None:
        with self._cv:
            m = self._live.get(name)
            return None if m is None else m.incarnation

    def wait_for(self, required: list[str], timeout: float) -> None:
        """Block until all ``required`` participants registered; raise TimeoutError naming the missing."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while not set(required) <= set(self._live):
                if self._stop is not None and self._stop.is_set():
                    raise TimeoutError("stopped while waiting for lockstep participants")
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(required) - set(self._live))
                    raise TimeoutError(f"lockstep participants did not register: {', '.join(missing)}")
                self._cv.wait(min(left, 0.1))

    def tick(self, seq: int, t: float, period: float, stage: msgs.TickStage = "all",
             stamps: list[float] | None = None) -> float | None:
        """Publish tick ``seq`` and wait for every live participant's ack; the earliest ``wake`` among those
        acks (None: nobody asked for a time). A participant that registered meanwhile (a restart) has not been
        asked yet: a sense tick then returns ``t`` itself as the wake, so that the next period is an exchange."""
        pending = self.begin(seq, t, period, stage, stamps)
        done, wake = self.wait(pending)
        assert done
        return wake

    def begin(self, seq: int, t: float, period: float, stage: msgs.TickStage = "all",
              stamps: list[float] | None = None) -> "PendingTick":
        """Publish tick ``seq`` without waiting: :meth:`wait` collects its acks (one tick at a time)."""
        with self._cv:
            pending = PendingTick(seq, t, stage, self.joins, time.monotonic(),
                                  # registered by now: it subscribed the tick before declaring its token, so it
                                  # receives this one
                                  [m for m in self._live.values() if not m.excluded])
            self._now, self._seq = t, seq
        self._tick_pub.put(msgs.ClockTick(stamp=t, seq=seq, period=period, stage=stage, stamps=stamps or []))
        return pending

    def poke(self) -> None:
        """Something a :meth:`wait`'s ``until`` looks at changed (called from any thread)."""
        with self._cv:
            self._cv.notify_all()

    def wait(self, tick: "PendingTick", until: "Callable[[], bool] | None" = None) -> tuple[bool, float | None]:
        """Wait for the acks of ``tick`` (as :meth:`tick`): ``(True, wake)`` once every participant waited for
        acked (or left, was dropped, or the wait was stopped or aborted); ``(False, None)`` as soon as
        ``until()`` is true before that (checked whenever :meth:`poke` is called)."""
        seq, t, waiting_for = tick.seq, tick.t, tick.waiting_for
        with self._cv:
            while True:
                # participants that left or were replaced are not waited for; ones that joined meanwhile start
                # next tick
                live = set(id(m) for m in self._live.values())
                pending = [m for m in waiting_for if id(m) in live and not m.excluded and m.acked < seq]
                if not pending or (self._stop is not None and self._stop.is_set()) \
                        or (self._abort is not None and self._abort()):
                    if tick.stage == "sense" and self.joins != tick.joins:
                        return True, t
                    return True, min((m.wake for m in waiting_for if m.acked >= seq and m.wake >= 0), default=None)
                if until is not None and until():
                    return False, None
                now = time.monotonic()
                if any(m.acked >= seq for m in waiting_for):   # someone answered this tick: join clocks run
                    for m in pending:
                        if not m.ever_acked and m.first_waited is None:
                            m.first_waited = now
                left = []
                for m in pending:
                    if not m.ever_acked and m.first_waited is not None and now - m.first_waited >= self.join_timeout:
                        m.excluded = f"registered but no ack within {self.join_timeout:g} s"
                        self._drop(m, m.excluded, logging.ERROR)
                    elif now - tick.start >= self.stall_timeout:
                        m.excluded = f"no ack for {self.stall_timeout:.0f} s"
                        self._drop(m, m.excluded, logging.ERROR)
                    else:
                        left.append((m.first_waited + self.join_timeout if m.first_waited is not None
                                     and not m.ever_acked else tick.start + self.stall_timeout) - now)
                if left:
                    self._cv.wait(min(min(left), 0.1))
