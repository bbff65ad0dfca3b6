"""The paper's experiments (Sec. VI) as data, and the run configuration the launcher turns into process configs.

A :class:`Scenario` holds what the paper fixes (start, goal, goal orientation, gains, how long it runs);
a :class:`RunConfig` adds what the user picks for one run (controller, planner, driver, clock, seed, ...)
and produces each process's JSON config (:meth:`RunConfig.process_configs`).
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from ballplate_common.control import (PAPER_PID_GAINS, REGULATION_GAINS, TRACKING_GAINS, IPBCGains,
                                     PIDGains)
from ballplate_common.config import CLOCK_KINDS, ClockKind, ConfigError
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.realism import Realism, RealismError
from ballplate_common.rotations import rotation_from_row_major

Controller = Literal["ipbc", "pid"]
Planner = Literal["paper", "shortest"]
Driver = Literal["pybullet", "kinematic"]
Clock = ClockKind

CONTROLLERS: tuple[str, ...] = ("ipbc", "pid")
PLANNERS: tuple[str, ...] = ("paper", "shortest")
DRIVERS: tuple[str, ...] = ("pybullet", "kinematic")
FRANKA_SIM = "franka-sim"   # --robot-address: start franka-sim on this machine for the run
FCI_PORT = 1337             # libfranka connects to this port only
BALLS: tuple[str, ...] = ("plain", "marked")   # plain: the paper's (orientation integrated only); marked: also seen
CLOCKS: tuple[str, ...] = CLOCK_KINDS
SERVICES: tuple[str, ...] = ("robot", "servo", "high-level")

IDENTITY: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
DEFAULT_CAP = 120.0   # s of simulated time a re-orientation run may take before the launcher ends it
# A run succeeds (exit 0) only if the true final errors (ground truth) are within these (ballplate.report.judge)
DEFAULT_TOLERANCE_MM = 5.0
DEFAULT_TOLERANCE_RAD = 0.05
# Test 2's published path (Sec. VI-B.2) puts the ball centre at x = -0.1898 m, beyond the workspace square
# |x|, |y| <= plate_half - rho = 0.165 m in which the whole ball is over the plate; the paper ran it on its real
# plate. The ball stays on the plate while the contact point under its centre does, so this scenario allows
# plans that keep the centre 5 mm inside the plate edge; every other plan must stay in the workspace square.
TEST2_PLAN_BOUND = DEFAULT_PARAMS.plate_half - 0.005
# The servo's watchdog in realtime runs (its default, 0.1 s, stays for lockstep, where time is simulated and a
# setpoint is due every 20 ms exactly). In realtime the gap between two setpoints is a frame's work (median
# ~6-10 ms, p99 ~46-66 ms, max ~100 ms on this 2-core machine) plus the wait for the next pair (<= 20 ms) plus
# the machine's stalls (43-78 ms at least once every 10 s, /work/shared/FACTS.md), which can hit the robot,
# the high level or the servo: ~200 ms in the worst case seen, so 0.1 s tripped 4 times in one Test 1 run.
# 0.3 s keeps a margin over that and still levels the plate within a third of a second of a dead high level.
REALTIME_WATCHDOG_TIMEOUT = 0.3


class ScenarioError(ConfigError):
    """An invalid scenario value (the CLI turns it into a one-line user error): the one ConfigError's kind."""


def columns(*cols: tuple[float, float, float]) -> tuple[float, ...]:
    """Row-major 9-tuple of the matrix whose columns are ``cols`` (the paper writes R_d by columns)."""
    return tuple(float(v) for v in np.column_stack(cols).ravel())


E1, E3 = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
NEG_E1, NEG_E2, NEG_E3 = (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)

TEST_GAINS = TRACKING_GAINS          # Sec. VI-B, both tests
REGULATION_IPBC = REGULATION_GAINS    # Sec. VI-A
REGULATION_PID = PAPER_PID_GAINS      # Sec. VI-A


@dataclass(frozen=True)
class Scenario:
    """One experiment. ``goal_rotation`` is body -> plate, row-major; None means position only (no
    re-orientation, no planner). ``fixed_duration``: the run lasts exactly this long (simulated s) instead of
    ending when the high level reports done. ``paper`` holds the published results to compare against.
    ``default_planner``: the planner when the user names none. ``plan_bound``: |x|, |y| bound (m) of the ball
    centre along any plan (None: the workspace square, ``params.workspace_half``)."""

    name: str
    title: str
    start: dict[str, tuple[float, float]]        # per controller: the paper used different starts
    goal: tuple[float, float]
    goal_rotation: tuple[float, ...] | None
    ipbc: IPBCGains
    pid: PIDGains
    fixed_duration: float | None = None
    initial_rotation: tuple[float, ...] = IDENTITY
    paper: dict[str, float] = field(default_factory=dict)
    default_planner: str = "paper"
    plan_bound: float | None = None

    @property
    def reorients(self) -> bool:
        return self.goal_rotation is not None


SCENARIOS: dict[str, Scenario] = {
    "paper-test-1": Scenario(
        name="paper-test-1",
        title="Test 1: position and orientation reconfiguration (paper Sec. VI-B.1)",
        start={"ipbc": (0.08015, -0.04703), "pid": (0.08015, -0.04703)},
        goal=(0.08, -0.08),
        goal_rotation=columns(E1, E3, NEG_E2),
        ipbc=TEST_GAINS,
        pid=REGULATION_PID,     # the paper gives PID gains only for regulation
        paper={"orientation_error": 0.34, "max_tracking_error": 0.025},
    ),
    "paper-test-2": Scenario(
        name="paper-test-2",
        title="Test 2: position and orientation reconfiguration (paper Sec. VI-B.2)",
        start={"ipbc": (-0.07989, 0.002352), "pid": (-0.07989, 0.002352)},
        goal=(0.08, 0.12),
        goal_rotation=columns(NEG_E1, NEG_E3, NEG_E2),
        ipbc=TEST_GAINS,
        pid=REGULATION_PID,
        paper={"orientation_error": 0.1, "max_tracking_error": 0.025},
        plan_bound=TEST2_PLAN_BOUND,
    ),
    "regulation": Scenario(
        name="regulation",
        title="Comparative regulation to the plate centre, IPBC vs PID (paper Sec. VI-A)",
        start={"ipbc": (-0.09906, -0.06283), "pid": (-0.09762, -0.05354)},
        goal=(0.0, 0.0),
        goal_rotation=None,
        ipbc=REGULATION_IPBC,
        pid=REGULATION_PID,
        fixed_duration=10.0,
    ),
    "custom": Scenario(
        name="custom",
        title="Custom start, goal and goal orientation",
        start={},
        goal=(0.0, 0.0),
        goal_rotation=IDENTITY,
        ipbc=TEST_GAINS,
        pid=REGULATION_PID,
        # the paper's planner leaves the workspace for most goals (80 % of random ones, ../shared/FACTS.md)
        default_planner="shortest",
    ),
}


# ------------------------------------------------------------------------------------------- parsing
def parse_point(text: str, what: str) -> tuple[float, float]:
    """``"X,Y"`` -> (x, y), inside the plate's workspace square."""
    parts = [p.strip() for p in text.split(",")]
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise ScenarioError(f"{what} must be two numbers X,Y (got {text!r})") from None
    check_point((x, y), what)
    return (x, y)


def check_driver(driver: str) -> str:
    """``driver``: a name of :data:`DRIVERS` (or of the robot process's own table) or a ``module:Class`` path to
    a concrete :class:`~hil_sim.driver.RobotDriver` subclass (what the robot process loads), checked now, before
    any process starts: ScenarioError (one line) if it is neither, does not import or is not a driver."""
    if driver in DRIVERS:
        return driver
    import inspect

    from hil_sim import driver_loader

    if driver not in driver_loader.DRIVERS and ":" not in driver:
        raise ScenarioError(f"unknown driver {driver!r} (choose from {', '.join(DRIVERS)} or give a "
                            f"module:Class path to a RobotDriver)")
    try:
        cls = driver_loader.driver_class(driver)
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None
    except Exception as exc:   # the user's module failed while importing: theirs to fix, in one line
        raise ScenarioError(f"driver {driver!r}: importing it failed ({type(exc).__name__}: {exc})") from None
    if inspect.isabstract(cls):
        raise ScenarioError(f"driver {driver!r}: {cls.__name__} is abstract (it does not implement "
                            f"{', '.join(sorted(cls.__abstractmethods__))})")
    return driver


def check_robot_address(driver: str, clock: str, address: str) -> str:
    """``--robot-address`` for ``--driver franka`` (which needs it, and the realtime clock): a host name or IP
    address, ``HOST:1337`` (libfranka's only port), or :data:`FRANKA_SIM`. Returns the host (or FRANKA_SIM)."""
    if driver != "franka":
        if address:
            raise ScenarioError(f"--robot-address is for --driver franka (got --driver {driver})")
        return ""
    if not address:
        raise ScenarioError("--driver franka needs --robot-address: the FR3's FCI address, or franka-sim")
    if clock != "realtime":
        raise ScenarioError("--driver franka runs on the arm's own clock: --clock realtime (its default)")
    if address == FRANKA_SIM:
        return address
    host, sep, port = address.rpartition(":") if address.count(":") == 1 else (address, "", "")
    if sep and port != str(FCI_PORT):
        raise ScenarioError(f"--robot-address {address}: libfranka connects to port {FCI_PORT} only")
    if not host or any(c.isspace() or c in "/[]" for c in host):
        raise ScenarioError(f"--robot-address {address!r} is not HOST[:{FCI_PORT}] or {FRANKA_SIM}")
    return host


def check_point(p: tuple[float, float], what: str) -> None:
    half = DEFAULT_PARAMS.workspace_half
    if not all(math.isfinite(v) for v in p):
        raise ScenarioError(f"{what} is not finite ({p[0]}, {p[1]})")
    if abs(p[0]) > half or abs(p[1]) > half:
        raise ScenarioError(f"{what} ({p[0]}, {p[1]}) is off the plate: |x|, |y| must be <= {half:.3f} m")


def parse_rotation(text: str) -> tuple[float, ...]:
    """Nine numbers, row-major (comma or space separated), that must form a rotation within 1e-6."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise ScenarioError(f"--goal-rotation must be nine numbers (got {text!r})") from None
    check_rotation(vals)
    return vals


def check_rotation(vals: tuple[float, ...], tol: float = 1e-6) -> None:
    try:
        rotation_from_row_major(vals, "--goal-rotation", tol)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


FAULT_RE = re.compile(r"^(?P<kind>[a-z][a-z0-9_-]*)(?::(?P<target>[a-z][a-z0-9_-]*))?"
                      r"(?:@(?P<at>[^+:]*)(?:\+(?P<dur>[^:]*))?)?(?::(?P<params>.+))?$")


@dataclass(frozen=True)
class FaultSpec:
    """``KIND[:TARGET][@T[+D]][:key=value[,key=value...]]``, e.g. ``kill:high-level@5``, ``vision-blackout@4+0.5``
    or ``drop-images@2:rate=0.1``. ``TARGET`` is a process of the stack (``SERVICES``), ``T`` the simulated time
    of the injection, ``D`` how long it lasts (s). Stored with the run (and in the report); which kinds exist and
    how they are injected is :mod:`ballplate.lab.faults`."""

    kind: str
    at: float | None = None
    params: dict[str, float | str] = field(default_factory=dict)
    spec: str = ""
    target: str | None = None
    duration: float | None = None

    @staticmethod
    def _time(text: str, what: str, spec: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise ScenarioError(f"--fault {spec!r}: {what} {text!r} is not a number") from None
        if not math.isfinite(v) or v < 0:
            raise ScenarioError(f"--fault {spec!r}: {what} must be a finite number >= 0")
        return v

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        m = FAULT_RE.match(text.strip())
        if not m:
            raise ScenarioError(f"--fault {text!r}: expected KIND[@T][:key=value,...], with KIND:TARGET and T+D "
                                f"where they apply (e.g. kill:high-level@5, vision-blackout@4+0.5)")
        if m["target"] is not None and m["target"] not in (*SERVICES, "router"):
            raise ScenarioError(f"--fault {text!r}: unknown target {m['target']!r} "
                                f"(choose from {', '.join(SERVICES)}, router)")
        at = None if m["at"] is None else cls._time(m["at"], "time", text)
        dur = None if m["dur"] is None else cls._time(m["dur"], "duration", text)
        if dur is not None and dur <= 0:
            raise ScenarioError(f"--fault {text!r}: duration must be > 0")
        params: dict[str, float | str] = {}
        for item in (m["params"] or "").split(",") if m["params"] else []:
            k, sep, v = item.partition("=")
            if not sep or not k.strip():
                raise ScenarioError(f"--fault {text!r}: parameter {item!r} is not key=value")
            try:
                params[k.strip()] = float(v)
            except ValueError:
                params[k.strip()] = v.strip()
        return cls(kind=m["kind"], at=at, params=params, spec=text.strip(), target=m["target"], duration=dur)


# ------------------------------------------------------------------------------------------- plan safety
def check_plan_safety(cfg: "RunConfig") -> None:
    """``--planner paper``: refuse, before any process starts, a run whose paper plan from the nominal start
    leaves the safe square (``RunConfig.safe_half``). The high level plans again from the measured start and
    refuses an unsafe plan itself; this check spares a run that could only end that way. (``shortest`` keeps
    every plan inside the workspace by construction, and is a slow search: not run here.)"""
    if cfg.planner != "paper" or cfg.goal_rotation is None:
        return
    from ballplate_common.planner import PlanningError, first_outside, plan

    try:
        p = plan(np.asarray(cfg.start, float), np.asarray(cfg.goal, float),
                 np.asarray(cfg.goal_rotation, float).reshape(3, 3),
                 np.asarray(cfg.initial_rotation, float).reshape(3, 3), mode="paper")
    except PlanningError as exc:
        raise ScenarioError(f"--planner paper: {exc}") from None
    bad = first_outside(p.waypoints, cfg.safe_half)
    if bad is not None:
        i, (x, y) = bad
        raise ScenarioError(f"--planner paper: the plan leaves the workspace at waypoint {i} of "
                            f"{len(p.waypoints) - 1}, ({x:.4f}, {y:.4f}) m, outside |x|, |y| <= "
                            f"{cfg.safe_half:.3f} m (try --planner shortest)")


# ------------------------------------------------------------------------------------------- run config
@dataclass(frozen=True)
class RunConfig:
    """Everything one run is made of; JSON-serialisable (``as_dict``), written to <run_dir>/run.json."""

    scenario: str
    controller: Controller
    planner: Planner | None             # None: no planning (regulation)
    start: tuple[float, float]
    goal: tuple[float, float]
    goal_rotation: tuple[float, ...] | None
    initial_rotation: tuple[float, ...]
    gains: dict[str, float]
    driver: str = "pybullet"            # a DRIVERS name or a "module:Class" RobotDriver (check_driver)
    clock: Clock = "lockstep"
    seed: int = 0
    duration: float = DEFAULT_CAP       # cap on simulated time (regulation: its fixed length)
    end_on_done: bool = True            # end when the high level reports done (False: run the whole duration)
    out_dir: str = ""
    faults: tuple[FaultSpec, ...] = ()
    realism: Realism = field(default_factory=Realism)   # the true world's imperfections (robot process only)
    calibration: dict[str, Any] | None = None   # StereoCalibration message (dict) the vision uses instead of the
                                                # robot's published nominal one (`run --calibration FILE`)
    tolerance_mm: float = DEFAULT_TOLERANCE_MM    # true final position error of a successful run, at most
    tolerance_rad: float = DEFAULT_TOLERANCE_RAD  # true final d_r of a successful run (re-orientations only)
    plan_bound: float | None = None     # |x|, |y| bound of any plan (None: the workspace square)
    ball: str = "plain"                 # "marked": coded dots, the orientation is seen and fused (`run --ball`)
    robot_address: str = ""             # --driver franka: the FR3's FCI host, or FRANKA_SIM (`run --robot-address`)

    @classmethod
    def build(cls, scenario: str, *, controller: str = "ipbc", planner: str | None = None,
              start: tuple[float, float] | None = None, goal: tuple[float, float] | None = None,
              goal_rotation: tuple[float, ...] | None = None, driver: str = "pybullet",
              clock: str = "lockstep", seed: int = 0, duration: float | None = None, out_dir: str = "",
              faults: tuple[FaultSpec, ...] | list[FaultSpec] = (), realism: str = "ideal",
              perturb: tuple[str, ...] | list[str] = (), tolerance_mm: float | None = None,
              tolerance_rad: float | None = None, calibration: dict[str, Any] | None = None,
              ball: str = "plain", robot_address: str = "") -> "RunConfig":
        """The scenario's values, with the user's choices on top; raise ScenarioError on a bad combination."""
        if scenario not in SCENARIOS:
            raise ScenarioError(f"unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})")
        for value, allowed, what in ((controller, CONTROLLERS, "controller"), (clock, CLOCKS, "clock")):
            if value not in allowed:
                raise ScenarioError(f"unknown {what} {value!r} (choose from {', '.join(allowed)})")
        check_driver(driver)
        robot_address = check_robot_address(driver, clock, robot_address)
        if ball not in BALLS:
            raise ScenarioError(f"unknown ball {ball!r} (choose from {', '.join(BALLS)})")
        if planner is not None and planner not in PLANNERS:
            raise ScenarioError(f"unknown planner {planner!r} (choose from {', '.join(PLANNERS)})")
        sc = SCENARIOS[scenario]
        if scenario == "custom":
            missing = [o for o, v in (("--start", start), ("--goal", goal), ("--goal-rotation", goal_rotation))
                       if v is None]
            if missing:
                raise ScenarioError(f"--scenario custom needs {', '.join(missing)}")
        if not sc.reorients:
            if goal_rotation is not None:
                raise ScenarioError(f"--scenario {scenario} does not re-orient the ball: no --goal-rotation")
            if planner is not None:
                raise ScenarioError(f"--scenario {scenario} does not plan a path: no --planner")
        if start is not None:
            check_point(start, "--start")
        if goal is not None:
            check_point(goal, "--goal")
        if goal_rotation is not None:
            check_rotation(goal_rotation)
        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise ScenarioError(f"--duration must be a positive number of seconds (got {duration})")
        if seed < 0:
            raise ScenarioError(f"--seed must be >= 0 (got {seed})")
        for value, what in ((tolerance_mm, "--tolerance-mm"), (tolerance_rad, "--tolerance-rad")):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ScenarioError(f"{what} must be a positive number (got {value})")
        try:
            real = Realism.build(realism, list(perturb))
        except RealismError as exc:
            raise ScenarioError(str(exc)) from None
        g = asdict(sc.ipbc if controller == "ipbc" else sc.pid)
        q0 = start if start is not None else sc.start[controller]
        qd = goal if goal is not None else sc.goal
        if math.dist(q0, qd) < 1e-9 and not sc.reorients:
            raise ScenarioError("--start and --goal are the same point")
        cfg = cls(
            scenario=scenario, controller=controller,  # type: ignore[arg-type]
            planner=(planner or sc.default_planner) if sc.reorients else None,  # type: ignore[arg-type]
            start=q0, goal=qd,
            goal_rotation=(goal_rotation if goal_rotation is not None else sc.goal_rotation),
            initial_rotation=sc.initial_rotation, gains=g,
            driver=driver, clock=clock, seed=seed,  # type: ignore[arg-type]
            duration=float(duration if duration is not None else (sc.fixed_duration or DEFAULT_CAP)),
            end_on_done=sc.fixed_duration is None,
            out_dir=out_dir, faults=tuple(faults), realism=real, calibration=calibration,
            tolerance_mm=float(tolerance_mm if tolerance_mm is not None else DEFAULT_TOLERANCE_MM),
            tolerance_rad=float(tolerance_rad if tolerance_rad is not None else DEFAULT_TOLERANCE_RAD),
            plan_bound=sc.plan_bound, ball=ball, robot_address=robot_address,
        )
        check_plan_safety(cfg)
        return cfg

    @property
    def safe_half(self) -> float:
        """|x|, |y| bound (m) of the ball centre along any plan of this run."""
        return DEFAULT_PARAMS.workspace_half if self.plan_bound is None else self.plan_bound

    @property
    def reorients(self) -> bool:
        return self.goal_rotation is not None

    def with_(self, **changes: Any) -> "RunConfig":
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["start"], d["goal"] = list(self.start), list(self.goal)
        d["goal_rotation"] = list(self.goal_rotation) if self.goal_rotation is not None else None
        d["initial_rotation"] = list(self.initial_rotation)
        d["faults"] = [asdict(f) for f in self.faults]
        d["realism"] = self.realism.as_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunConfig":
        d = dict(d)
        d["start"], d["goal"] = tuple(d["start"]), tuple(d["goal"])
        if d.get("goal_rotation") is not None:
            d["goal_rotation"] = tuple(d["goal_rotation"])
        d["initial_rotation"] = tuple(d.get("initial_rotation", IDENTITY))
        d["faults"] = tuple(FaultSpec(**f) for f in d.get("faults", ()))
        d["realism"] = Realism.from_dict(d.get("realism"))
        return cls(**d)

    # ----------------------------------------------------------------- process configs
    def process_configs(self, run_dir: str) -> dict[str, dict[str, Any]]:
        """Each process's config dict (what ``<Config>.from_dict`` of that process accepts)."""
        return {
            "robot": self.robot_config(run_dir),
            "servo": self.servo_config(run_dir),
            "high-level": self.highlevel_config(run_dir),
        }

    def robot_config(self, run_dir: str) -> dict[str, Any]:
        return {
            "driver": self.driver,
            "clock": self.clock,
            "seed": self.seed,
            "out_dir": run_dir,
            "ball_start": list(self.start),
            "ball_orientation": list(self.initial_rotation),
            "required_participants": ["servo", "high-level"] if self.clock == "lockstep" else [],
            "start_after": ["servo", "high-level"] if self.clock == "realtime" else [],
            "realism": self.realism.values,
            **({"driver_config": self.driver_config()} if self.driver_config() else {}),
        }

    def driver_config(self) -> dict[str, Any]:
        """The robot process's ``driver_config``: the marked ball's pattern; for the FR3 the mixed-HIL cell (the
        world simulated on its measured flange) and where the arm is (the launcher puts the address of the
        franka-sim it started in place of FRANKA_SIM; franka-sim reports link 7's frame as O_T_EE)."""
        out: dict[str, Any] = {"ball_pattern": "coded"} if self.ball == "marked" else {}
        if self.driver == "franka":
            out.update(world=True, images=True, robot_address=self.robot_address,
                       ee_link="fr3_link7" if self.robot_address == FRANKA_SIM else "fr3_link8")
        return out

    def servo_config(self, run_dir: str) -> dict[str, Any]:
        if self.clock == "realtime":
            return {"clock": self.clock, "watchdog_timeout": REALTIME_WATCHDOG_TIMEOUT}
        return {"clock": self.clock}

    def highlevel_config(self, run_dir: str) -> dict[str, Any]:
        return {
            "clock": self.clock,
            "run_dir": run_dir,
            "controller": self.controller,
            "gains": dict(self.gains),
            "planner": self.planner,
            "goal": list(self.goal),
            "goal_rotation": list(self.goal_rotation) if self.goal_rotation is not None else None,
            "initial_rotation": list(self.initial_rotation),
            "seed": self.seed,
            **({"plan_bound": self.plan_bound} if self.plan_bound is not None else {}),
            **({"calibration": self.calibration} if self.calibration is not None else {}),
            # the orientation is measured to ~0.02 rad: corrections can aim at the run's own tolerance, and a
            # small residual is nudged out at the cost of at most half the position tolerance. A correction
            # executes to ~0.05 rad (as far off as the tolerance), so it may take several: 4 left 6 of the first
            # 30 problems of the `paper` campaign out of tolerance with their beliefs right, 8 left 2
            **({"ball_markers": True, "orientation_tolerance": 0.8 * self.tolerance_rad, "max_corrections": 8,
                "nudge_limit": 0.5 * self.tolerance_mm / 1000.0}
               if self.ball == "marked" else {}),
        }
