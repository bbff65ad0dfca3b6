"""CPU time per process of a stack run, from /proc: a saving shows even when wall time means nothing."""
from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

from .samples import error_figure

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _proc_stat(pid: int | str, tid: int | str | None = None) -> tuple[int, float, str] | None:
    """(ppid, utime + stime in s, comm) of a process (or one of its threads) from /proc, None if gone."""
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    try:
        text = Path(path).read_text()
    except OSError:
        return None
    comm = text[text.find("(") + 1:text.rfind(")")]
    f = text[text.rfind(")") + 2:].split()   # fields from 3 (state) on
    return int(f[1]), (int(f[11]) + int(f[12])) / _CLK_TCK, comm


def _process_name(pid: int) -> str | None:
    """The stack process's name: ``service NAME`` in its command line (after the exec wrapper), else None."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return None
    if "service" in argv and argv.index("service") + 1 < len(argv):
        return argv[argv.index("service") + 1]
    return None


class CpuSampler:
    """CPU time (user + system, /proc/<pid>/stat) of a process tree, sampled every ``interval`` s on
    ``time.monotonic()``: the root is the launcher (it hosts the Zenoh router in-process, so ``launcher``
    includes the router; its threads are also summed by thread name), its children are named by their
    ``service NAME``. Cumulative per process, so a window's CPU is a difference of two samples."""

    def __init__(self, root_pid: int, interval: float = 0.25):
        self.root, self.interval = root_pid, interval
        self.samples: list[tuple[float, dict[str, float]]] = []
        self._names: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> "CpuSampler":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _discover(self) -> None:
        kids: dict[int, list[int]] = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                st = _proc_stat(d)
                if st is not None:
                    kids.setdefault(st[0], []).append(int(d))
        todo = list(kids.get(self.root, []))
        while todo:
            pid = todo.pop()
            todo.extend(kids.get(pid, []))
            name = _process_name(pid)
            if name is not None:
                self._names[pid] = name

    def _loop(self) -> None:
        last_discover = -math.inf
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_discover > 1.0:
                self._discover()
                last_discover = now
            cpu: dict[str, float] = {}
            root = _proc_stat(self.root)
            if root is None:
                break
            cpu["launcher"] = root[1]
            for pid, name in list(self._names.items()):
                st = _proc_stat(pid)
                if st is not None:
                    cpu[name] = st[1]
            try:   # the launcher's threads by name (Zenoh's runtime threads carry the router's work)
                for tid in os.listdir(f"/proc/{self.root}/task"):
                    st = _proc_stat(self.root, tid)
                    if st is not None:
                        key = "launcher_threads/" + (st[2].rstrip("0123456789-_") or st[2])
                        cpu[key] = cpu.get(key, 0.0) + st[1]
            except OSError:
                pass
            self.samples.append((now, cpu))
            self._stop.wait(self.interval)

    def at(self, name: str, t: float) -> float | None:
        """CPU s of ``name`` at monotonic ``t``, linear between the samples around it (None outside them)."""
        pts = [(ts, c[name]) for ts, c in self.samples if name in c]
        for (t0, c0), (t1, c1) in zip(pts, pts[1:]):
            if t0 <= t <= t1:
                return c0 + (c1 - c0) * ((t - t0) / (t1 - t0) if t1 > t0 else 0.0)
        return None


def cpu_figure(sampler: CpuSampler, window: tuple[float, float], sim_s: float,
               sim_at: Callable[[float], float] | None = None) -> dict:
    """ms of CPU per simulated s of each process over ``window`` (monotonic) in which ``sim_s`` simulated s
    passed; ``total`` sums the processes, ``launcher_threads`` splits the launcher's by thread name.

    ``sim_at`` (monotonic -> simulated time, e.g. from the robot's frames): a process whose samples do not
    cover the window's ends (the robot exits within a sample interval of its last frame) is taken over its
    own sampled part of the window instead, divided by the simulated time of that part."""
    if sim_s <= 0:
        return error_figure("no simulated time in the window")
    names = sorted({n for _, c in sampler.samples for n in c})
    out: dict[str, Any] = {}
    threads: dict[str, float] = {}
    for name in names:
        a, b = sampler.at(name, window[0]), sampler.at(name, window[1])
        v = (b - a) * 1e3 / sim_s if a is not None and b is not None else None
        if v is None and sim_at is not None:
            inner = [(t, c[name]) for t, c in sampler.samples if name in c and window[0] <= t <= window[1]]
            if len(inner) >= 2:
                ds = sim_at(inner[-1][0]) - sim_at(inner[0][0])
                if ds > 0.5 * sim_s:   # most of the window, or nothing
                    v = (inner[-1][1] - inner[0][1]) * 1e3 / ds
        if name.startswith("launcher_threads/"):   # a thread may start or end inside the window: then left out
            if v:
                threads[name.split("/", 1)[1]] = v
        else:
            out[name] = v
    if not any(v is not None for v in out.values()):
        return error_figure(f"no CPU samples cover the window ({len(sampler.samples)} samples)")
    out["total"] = sum(v for v in out.values() if v is not None)
    out["launcher_threads"] = dict(sorted(threads.items(), key=lambda kv: -kv[1]))
    out.update({"sim_s": sim_s, "wall_s": window[1] - window[0],
                "window": "first to last stereo pair of the robot (start-up and teardown excluded)",
                "sample_interval_s": sampler.interval})
    return out
