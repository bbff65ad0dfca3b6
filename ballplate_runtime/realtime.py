"""Process settings of a realtime robot stack, each with a fallback and a log line: OpenCV on one thread, the
start-up heap frozen and no automatic garbage collection in the loops (collections are paced from the loop, at
a point outside its hot path), real-time scheduling (SCHED_FIFO/RR) and CPU affinity where permitted.

Used at process start by the robot, the servo and the high level. Scheduling is for realtime runs only: in
lockstep every participant waits on the others, so priorities would change nothing but the wall clock.
"""
from __future__ import annotations

import gc
import logging
import os
import threading
import time
from typing import Any, Iterable

_pacer: "GcPacer | None" = None


def single_thread_opencv(log: logging.Logger) -> bool:
    """``cv2.setNumThreads(1)``: OpenCV's pool spins its workers after every parallel call, which cost 1.6-2.2 ms
    of CPU per render on this 2-core machine for no speed-up on 640x480 images. False if OpenCV is missing."""
    try:
        import cv2
    except ImportError:
        log.info("OpenCV not importable: thread setting skipped")
        return False
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    log.info("OpenCV threads: %d -> 1 (its pool spins after each call; the images are too small to share)",
             before)
    return True


class GcPacer:
    """The start-up heap frozen (``gc.freeze()``: never scanned again) and automatic collection off; the loop
    calls :meth:`step` once per iteration, after its outputs are out, which collects generation 0 every ``every``
    steps and all generations every ``full_every`` steps (cyclic garbage stays bounded, and a collection
    never lands in the middle of a period's work)."""

    def __init__(self, log: logging.Logger, every: int, full_every: int):
        self.log, self.every, self.full_every = log, max(1, int(every)), max(1, int(full_every))
        self.steps = self.collections = 0
        self.max_ms = 0.0
        gc.collect()
        gc.freeze()
        gc.disable()
        log.info("gc: start-up heap frozen (%d objects), automatic collection off; generation 0 collected every "
                 "%d loop steps, all generations every %d, outside the loop's work", gc.get_freeze_count(),
                 self.every, self.full_every)

    def step(self) -> None:
        self.steps += 1
        if self.steps % self.every:
            return
        t0 = time.perf_counter()
        gc.collect(2 if self.steps % self.full_every == 0 else 0)
        self.collections += 1
        self.max_ms = max(self.max_ms, (time.perf_counter() - t0) * 1e3)

    def close(self) -> dict[str, Any]:
        gc.enable()
        summary = {"steps": self.steps, "collections": self.collections, "max_ms": round(self.max_ms, 3)}
        self.log.info("gc: %d paced collections over %d loop steps, longest %.2f ms; automatic collection on again",
                      self.collections, self.steps, self.max_ms)
        return summary


def pace_gc(log: logging.Logger, every: int, full_every: int) -> GcPacer:
    """Freeze the heap and pace collections from the loop (:func:`gc_step`). Call after start-up."""
    global _pacer
    _pacer = GcPacer(log, every, full_every)
    return _pacer


def gc_step() -> None:
    """One loop iteration done (no-op unless :func:`pace_gc` was called in this process)."""
    if _pacer is not None:
        _pacer.step()


def end_gc() -> dict[str, Any] | None:
    global _pacer
    p, _pacer = _pacer, None
    return p.close() if p is not None else None


def apply_scheduling(log: logging.Logger, what: str, *, priority: int = 0, policy: str = "fifo",
                     cpus: Iterable[int] | None = None, clock: str = "realtime") -> dict[str, Any]:
    """Real-time scheduling of the calling thread (``priority`` 1-99 under SCHED_FIFO or SCHED_RR; 0: off) and
    CPU affinity of the process (``cpus``; None: off), realtime only. Whatever is not permitted (no root, no
    CAP_SYS_NICE, RLIMIT_RTPRIO 0, a CPU not in the container) is logged and the process runs as before.
    Returns what was applied."""
    out: dict[str, Any] = {"priority": 0, "policy": "other", "cpus": None}
    if clock != "realtime":
        if priority or cpus:
            log.info("%s: real-time scheduling and CPU affinity are off in %s (the participants wait on each other)",
                     what, clock)
        return out
    if cpus:
        wanted = sorted({int(c) for c in cpus})
        try:
            os.sched_setaffinity(0, wanted)
            out["cpus"] = sorted(os.sched_getaffinity(0))
            log.info("%s: pinned to CPU(s) %s", what, out["cpus"])
        except (OSError, ValueError, AttributeError) as exc:
            log.warning("%s: CPU affinity %s not applied (%s): running on any CPU", what, wanted, exc)
    if priority:
        name = "SCHED_RR" if policy == "rr" else "SCHED_FIFO"
        try:
            pol = getattr(os, name)
            prio = max(os.sched_get_priority_min(pol), min(int(priority), os.sched_get_priority_max(pol)))
            os.sched_setscheduler(0, pol, os.sched_param(prio))   # 0: this thread (the loop's)
            out.update(priority=prio, policy=policy)
            log.info("%s: loop thread under %s priority %d", what, name, prio)
        except (OSError, AttributeError) as exc:
            log.warning("%s: %s priority %d not permitted (%s): normal scheduling", what, name, priority, exc)
        else:
            out["bus_threads"] = bus_threads(log, what, prio, pol)
    return out


BUS_THREAD_NAMES = ("rx-", "tx-", "acc-", "net-", "app-", "tokio-rt-worker")
"""names (prefixes) of Zenoh's runtime threads (its tokio pools), as the kernel lists them"""


def bus_threads(log: logging.Logger, what: str, priority: int, policy: int | None = None) -> int:
    """Put this process's Zenoh threads (which receive and send every message: the loop thread alone under
    SCHED_FIFO still waits for them) under ``policy`` (SCHED_FIFO) at ``priority``. Call it once the session
    is open (its pools exist then). Under two CPU hogs at nice 0 with only the loop threads raised, setpoints
    reached the servo 0.3 s late and its watchdog tripped. Returns how many threads were raised."""
    pol = os.SCHED_FIFO if policy is None else policy
    raised, failed = 0, None
    try:
        tids = os.listdir("/proc/self/task")
    except OSError as exc:
        log.warning("%s: bus threads not raised (%s)", what, exc)
        return 0
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                comm = f.read().strip()
            if comm.startswith(BUS_THREAD_NAMES):
                os.sched_setscheduler(int(tid), pol, os.sched_param(priority))
                raised += 1
        except OSError as exc:      # gone meanwhile, or not permitted
            failed = exc
    if raised:
        log.info("%s: %d bus (Zenoh) threads under real-time priority %d", what, raised, priority)
    elif failed is not None:
        log.warning("%s: bus threads not raised (%s)", what, failed)
    return raised


BACKGROUND_NICE = 10
"""nice value of the launcher's recording threads in realtime (a nice-0 task gets ~9x their CPU share)"""


def background_thread(log: logging.Logger, what: str, nice: int = BACKGROUND_NICE) -> bool:
    """Make the calling thread background work: nice ``nice`` (Linux: a thread is a task with its own nice
    value, and raising it is always permitted). For the recorders in a realtime run: on 2 cores the
    launcher's bus.mcap and rerun writers took the CPU the robot loop needed (realtime Test 1: 11-57 robot
    periods a run over 50 ms late with them, 0-1 without, docs/ARCHITECTURE.md "recording in realtime"); behind
    the stack, they queue and catch up when the CPU is free, and drop (counted) only when their bounded queues
    are full. Returns False (logged) where the platform does not allow it."""
    try:
        tid = threading.get_native_id()
        nice = max(nice, os.getpriority(os.PRIO_PROCESS, tid))   # never above what it had
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (OSError, AttributeError) as exc:
        log.info("%s: background priority (nice %d) not applied (%s)", what, nice, exc)
        return False
    log.info("%s: background thread (nice %d) behind the realtime stack", what, nice)
    return True
