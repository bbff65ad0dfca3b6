"""What a ``--fault SPEC`` may say: the kinds, their targets and parameters, the checks, and what the
processes' configs need for them.

Kinds (``SPEC`` grammar: :class:`ballplate.scenarios.FaultSpec`, ``KIND[:TARGET][@T[+D]][:key=value,...]``;
``T`` is simulated time, ``D`` seconds)::

    kill:high-level@T        SIGKILL at T. The servo's watchdog levels the plate; nobody re-starts it.
    kill:servo@T             SIGKILL at T. The robot holds its last joint targets (driver hold), the high level
                             sees ``alive/servo`` go and stops commanding.
    restart:high-level@T     SIGKILL at T, started again at once; it resumes from checkpoint.json. In lockstep
    restart:servo@T          the clock is held (:mod:`.injector`) until the new process registered, so the restart
                             costs no simulated time (``wait=0``: do not hold it).
    vision-blackout@T+D      the robot publishes no stereo images in [T, T+D) (a schedule in its config).
    stall:TARGET@T+D         SIGSTOP at T, SIGCONT D wall seconds later (TARGET robot by default): a frozen
                             process, as the machine's own stalls freeze it, only longer.
    kill:router@T            the router (then its own process) SIGKILLed, stall:router@T+D SIGSTOPped: every
    stall:router@T+D         process notices, the robot levels the plate and holds it, the run ends failed.
    restart:router@T         SIGKILL and a new router on the same endpoint at once: the clients reconnect, the
                             robot holds the plate level and the clock until its participants are back.

Parameters: ``observe=S`` (simulated s the run goes on after the fault took effect, default 3), for restarts
``wait=0|1`` and ``timeout=S`` (wall s to wait for the new process, default 25 < the clock's stall timeout).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable

from ...scenarios import SERVICES, FaultSpec, ScenarioError

ROUTER = "router"               # the Zenoh router as a fault target (kill, restart, stall)
DEFAULT_OBSERVE = 3.0           # s of simulated time a run goes on after a fault took effect

KINDS: dict[str, dict[str, Any]] = {
    "kill": {"targets": ("high-level", "servo", ROUTER), "default_target": None, "duration": False,
             "params": ("observe",)},
    "restart": {"targets": ("high-level", "servo", ROUTER), "default_target": None, "duration": False,
                "params": ("observe", "wait", "timeout")},
    "stall": {"targets": (*SERVICES, ROUTER), "default_target": "robot", "duration": True, "params": ("observe",)},
    "vision-blackout": {"targets": (None,), "default_target": None, "duration": True, "params": ("observe",)},
}
PROCESS_KINDS = ("kill", "restart", "stall")


def needs_router_process(faults: Iterable[FaultSpec]) -> bool:
    """True if a fault targets the router: it then runs as its own process (``ballplate service router``, as
    compose runs it) instead of inside the launcher."""
    return any(f.kind in PROCESS_KINDS and target_of(f) == ROUTER for f in faults)


# ------------------------------------------------------------------------------------------- validation
def target_of(f: FaultSpec) -> str | None:
    """The process ``f`` acts on: its own target, else its kind's default (None: no process)."""
    return f.target if f.target is not None else KINDS.get(f.kind, {}).get("default_target")


def check_faults(faults: Iterable[FaultSpec], clock: str = "lockstep") -> None:
    """Raise ScenarioError (one line) for a fault that cannot be injected."""
    for f in faults:
        k = KINDS.get(f.kind)
        if k is None:
            raise ScenarioError(f"--fault {f.spec!r}: unknown kind {f.kind!r} (choose from {', '.join(KINDS)})")
        if f.at is None:
            raise ScenarioError(f"--fault {f.spec!r}: needs a time, {f.kind}@T")
        tgt = target_of(f)
        if tgt not in k["targets"]:
            allowed = ", ".join(t for t in k["targets"] if t) or "none"
            raise ScenarioError(f"--fault {f.spec!r}: target {tgt or '(none)'} not possible for {f.kind} "
                                f"(targets: {allowed})")
        if k["duration"] and f.duration is None:
            raise ScenarioError(f"--fault {f.spec!r}: needs a duration, {f.kind}@T+D")
        if not k["duration"] and f.duration is not None:
            raise ScenarioError(f"--fault {f.spec!r}: {f.kind} takes no duration")
        for p, v in f.params.items():
            if p not in k["params"]:
                raise ScenarioError(f"--fault {f.spec!r}: unknown parameter {p!r} for {f.kind} "
                                    f"(known: {', '.join(k['params'])})")
            if not isinstance(v, float) or not math.isfinite(v) or v < 0:
                raise ScenarioError(f"--fault {f.spec!r}: {p} must be a number >= 0")
    killed: dict[str, FaultSpec] = {}
    for f in sorted((f for f in faults if f.kind in ("kill", "restart")), key=lambda f: f.at or 0.0):
        tgt = target_of(f) or ""
        if tgt in killed:
            raise ScenarioError(f"--fault {f.spec!r}: {tgt} is already killed for good by {killed[tgt].spec!r}")
        if f.kind == "kill":
            killed[tgt] = f


def robot_overrides(faults: Iterable[FaultSpec]) -> dict[str, Any]:
    """What the robot process's config needs for the faults it injects itself (sim-only schedules)."""
    windows = [[float(f.at), float(f.at) + float(f.duration)] for f in faults
               if f.kind == "vision-blackout" and f.at is not None and f.duration is not None]
    return {"image_blackouts": windows} if windows else {}


def param_of(f: FaultSpec, name: str, default: float) -> float:
    """Parameter ``name`` of ``f`` (a number), ``default`` if it is not given."""
    v = f.params.get(name, default)
    return float(v) if isinstance(v, (int, float)) else default


def launcher_overrides(faults: Iterable[FaultSpec], run_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Config entries the launcher adds to each process's config: where to write its stats, and the robot's
    sim-only fault schedules."""
    d = Path(run_dir) / "stats"
    out = {name: {"stats_file": str(d / f"{name}.json")} for name in SERVICES}
    out["robot"].update(robot_overrides(faults))
    return out
