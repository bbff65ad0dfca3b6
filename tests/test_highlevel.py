"""The high level at the class level (no Zenoh): the phase machine in closed loop with a simulated ball and
synthesized vision measurements, orientation odometry and corrections, blackout, servo trips, malformed
inputs, and checkpoint round trip / resume."""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballplate_common import messages as m
from ballplate_common.camera import StereoRigConfig
from ballplate_common.control import force_from_tilt
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.rotations import displacement_rotation, geodesic_distance, integrate_path
from ballplate_common.station import StationConfig
from ballplate_common.vision.filter import BallFilter, FilterConfig
from services.highlevel import checkpoint
from services.highlevel.config import HighLevelConfig
from services.highlevel.core import HighLevel
from services.highlevel.odometry import OrientationOdometry
from services.highlevel.state import HighLevelState
from services.servo.config import ConfigError

FRAME = 0.02
RHO = DEFAULT_PARAMS.rho
TEST1 = dict(start=(0.08015, -0.04703), goal=(0.08, -0.08),
             goal_rotation=(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0))   # R_d = [e1 e3 -e2]
CALIB = StereoRigConfig(width=32, height=24).build()     # geometry is unused by the synthetic vision


@pytest.fixture(scope="module")
def arm():
    return StationConfig().arm_model()


class BallSim:
    """The reduced model the paper controls (M q'' = [R_p^T f_g]_xy), rolling without slip (true orientation
    integrated too), on a plate whose tilt follows the setpoint at a servo-like rate limit."""

    def __init__(self, start, R0=np.eye(3), tilt_rate=1.5):
        self.q = np.asarray(start, float).copy()
        self.v = np.zeros(2)
        self.R = np.asarray(R0, float).copy()
        self.tilt = np.zeros(2)
        self.target = np.zeros(2)
        self.tilt_rate = tilt_rate
        self.kick: tuple[float, np.ndarray] | None = None   # (time, velocity change)

    def advance(self, t0: float, t1: float, dt: float = 1e-3) -> None:
        n = max(1, round((t1 - t0) / dt))
        h = (t1 - t0) / n
        for i in range(n):
            t = t0 + (i + 1) * h
            d = self.target - self.tilt
            norm = float(np.linalg.norm(d))
            if norm > self.tilt_rate * h:
                d *= self.tilt_rate * h / norm
            self.tilt = self.tilt + d
            a = force_from_tilt(float(self.tilt[0]), float(self.tilt[1])) / DEFAULT_PARAMS.reduced_mass
            if self.kick is not None and t >= self.kick[0]:
                self.v = self.v + self.kick[1]
                self.kick = None
            self.v = self.v + a * h
            step = self.v * h
            self.q = self.q + step
            self.R = displacement_rotation(step, RHO) @ self.R


class SyntheticVision:
    """Stands in for StereoBallTracker at the class level: noisy measurements of the simulated ball fused by a
    real BallFilter; ``blind`` (t -> bool) makes it find nothing."""

    def __init__(self, sim: BallSim, noise: float = 0.5e-3, seed: int = 0, blind=lambda t: False):
        self.sim, self.noise, self.blind = sim, noise, blind
        self.rng = np.random.default_rng(seed)
        self.filter = BallFilter(FilterConfig(meas_sigma=max(noise, 1e-4)))
        self.calls = 0

    def process(self, left, right, world_from_plate, stamp, u=None):
        self.calls += 1
        assert left.shape == (CALIB.left.height, CALIB.left.width)
        if self.blind(stamp):
            self.filter.predict(stamp, u)
            return None
        z = self.sim.q + self.rng.normal(0.0, self.noise, 2)
        upd = self.filter.update(stamp, z, None, u)
        return SimpleNamespace(position=np.r_[z, RHO], accepted=upd.accepted, tracking=True)

    def to_dict(self):
        return {"filter": self.filter.to_dict()}


class Loop:
    """The high level in closed loop with the simulated ball, at 50 Hz."""

    def __init__(self, arm, cfg: HighLevelConfig, sim: BallSim, vision_kw=None, t0: float = 0.0):
        self.arm, self.cfg, self.sim = arm, cfg, sim
        self.vision = SyntheticVision(sim, **(vision_kw or {}))
        self.hl = HighLevel(cfg, vision_factory=lambda calib: self.vision, arm=arm)
        self.hl.set_calibration(CALIB.to_msg())
        self.t = t0
        self.q_seed = np.asarray(cfg.station.home_q, float)
        self.centre = np.asarray(cfg.station.plate_center, float)
        self.statuses: list[m.HighLevelStatus] = []
        self.setpoints: list[m.PlateSetpoint | None] = []
        self.truth: list[tuple[float, np.ndarray, np.ndarray]] = []
        blank = bytes(CALIB.left.width * CALIB.left.height)
        self.blank = blank

    def joint_state(self) -> m.JointState:
        res = self.arm.solve_plate_orientation((float(self.sim.tilt[0]), float(self.sim.tilt[1])), self.q_seed,
                                               self.centre, q_comfort=self.q_seed)
        self.q_seed = res.q
        return m.JointState(stamp=self.t, name=self.arm.joint_names, position=[float(v) for v in res.q],
                            velocity=[0.0] * 7, effort=[0.0] * 7)

    def step(self, images: bool = True) -> m.PlateSetpoint | None:
        t_next = self.t + FRAME
        self.sim.advance(self.t, t_next)
        self.t = t_next
        img = m.StereoImagePair(stamp=self.t, width=CALIB.left.width, height=CALIB.left.height,
                                left=self.blank, right=self.blank) if images else None
        sp = self.hl.on_frame(img, self.joint_state(), None if images else self.t)
        if sp is not None:
            self.sim.target = np.array([sp.roll, sp.pitch])
        self.setpoints.append(sp)
        self.statuses.append(self.hl.last_status)
        self.truth.append((self.t, self.sim.q.copy(), self.sim.R.copy()))
        return sp

    def run_until(self, pred, max_time: float) -> None:
        end = self.t + max_time
        while self.t < end and not pred(self):
            self.step()

    def phases(self) -> list[str]:
        out: list[str] = []
        for s in self.statuses:
            if not out or out[-1] != s.phase:
                out.append(s.phase)
        return out


def make_test1_config(tmp_path, **kw) -> HighLevelConfig:
    base = dict(run_dir=str(tmp_path), goal=TEST1["goal"], goal_rotation=TEST1["goal_rotation"], planner="paper")
    base.update(kw)
    return HighLevelConfig.from_dict(base)


def done(loop: Loop) -> bool:
    return bool(loop.statuses) and loop.statuses[-1].done


# --------------------------------------------------------------------------------------------- closed loop
def test_reconfiguration_runs_the_phase_machine_and_writes_its_files(tmp_path, arm):
    cfg = make_test1_config(tmp_path)
    loop = Loop(arm, cfg, BallSim(TEST1["start"]))
    loop.run_until(done, 90.0)
    phases = loop.phases()
    assert phases[:3] == ["acquiring", "tracking", "settling"] and phases[-1] == "done", phases
    assert "stopped" not in phases and "coasting" not in phases
    # plan.json: from the *measured* start to the configured goal
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert np.linalg.norm(np.subtract(plan["start"], TEST1["start"])) < 2e-3
    assert plan["waypoints"][0] == plan["start"] and plan["waypoints"][-1] == list(TEST1["goal"])
    assert plan["goal_rotation"] == list(TEST1["goal_rotation"]) and len(plan["waypoints"]) >= 4
    R_start = np.reshape(plan["start_rotation"], (3, 3))   # the odometry's estimate when planning
    assert geodesic_distance(R_start, np.eye(3)) < 0.02
    assert geodesic_distance(integrate_path(plan["waypoints"], R_start),
                             np.reshape(TEST1["goal_rotation"], (3, 3))) < 1e-6
    # the reference followed the plan: tracking error (against q_d) stayed small (paper: < 2.5 cm)
    tracking = [s for s in loop.statuses if s.phase == "tracking"]
    assert max(s.tracking_error for s in tracking) < 0.025
    assert tracking[-1].progress > 0.95 and max(s.segment for s in tracking) == len(plan["waypoints"]) - 2
    # final pose: at the goal, and the odometry agrees with the true orientation
    _, q_true, R_true = loop.truth[-1]
    assert np.linalg.norm(q_true - TEST1["goal"]) < cfg.settle_tolerance
    assert geodesic_distance(loop.hl.odometry.R, R_true) < 0.05
    R_goal = np.reshape(TEST1["goal_rotation"], (3, 3))
    assert geodesic_distance(R_true, R_goal) < cfg.orientation_tolerance + 0.05
    assert loop.statuses[-1].orientation_error <= cfg.orientation_tolerance
    # estimates.csv: one flushed row per frame, the documented columns
    with open(tmp_path / "estimates.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(loop.statuses)
    assert list(rows[0]) == ["t", "x", "y", "vx", "vy", "meas_x", "meas_y", "meas_z", "ref_x", "ref_y",
                             "roll", "pitch", "orientation_error", "phase", "qw", "qx", "qy", "qz", "orientation_seen",
                             "image_t"]
    # what it believed at the end is recorded: its odometry's d_r to the goal, as in its last status
    assert float(rows[-1]["orientation_error"]) == pytest.approx(loop.statuses[-1].orientation_error, abs=1e-6)
    mid = next(r for r in rows if r["phase"] == "tracking")
    assert mid["ref_x"] != "" and abs(float(mid["meas_z"]) - RHO) < 1e-9
    assert {r["phase"] for r in rows} >= {"acquiring", "tracking", "settling", "done"}
    # setpoints never exceeded the allocation limit, and went out every frame
    sps = [s for s in loop.setpoints]
    assert all(s is not None for s in sps)
    assert max(max(abs(s.roll), abs(s.pitch)) for s in sps) <= cfg.max_tilt + 1e-12


def test_a_disturbed_ball_gets_an_orientation_correction(tmp_path, arm):
    """A kick mid-path makes the ball roll a loop (holonomy: a net rotation); the odometry sees it, the
    high level plans a correction from where the ball settled, and the final orientation is within tolerance."""
    cfg = make_test1_config(tmp_path, correction_planner="shortest")
    sim = BallSim(TEST1["start"])
    loop = Loop(arm, cfg, sim)
    loop.run_until(lambda lp: lp.hl.phase == "tracking", 5.0)
    sim.kick = (loop.t + 1.5, np.array([0.12, 0.10]))
    loop.run_until(done, 150.0)
    phases = loop.phases()
    assert "correcting" in phases and phases[-1] == "done", phases
    before = next(i for i, s in enumerate(loop.statuses) if s.phase == "correcting")
    err_before = loop.statuses[before - 1].orientation_error
    assert err_before > cfg.orientation_tolerance
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert 1 <= len(plan["corrections"]) <= cfg.max_corrections
    c0 = plan["corrections"][0]
    est_at = loop.statuses[before - 1]
    assert c0[-1] == list(TEST1["goal"])
    # the correction starts where the ball was estimated when it began (the settled position)
    assert np.linalg.norm(np.subtract(c0[0], loop.truth[before - 1][1])) < 3e-3
    assert est_at.phase == "settling"
    _, q_true, R_true = loop.truth[-1]
    R_goal = np.reshape(TEST1["goal_rotation"], (3, 3))
    assert geodesic_distance(loop.hl.odometry.R, R_true) < 0.05
    assert geodesic_distance(R_true, R_goal) < cfg.orientation_tolerance + 0.05
    assert np.linalg.norm(q_true - TEST1["goal"]) < cfg.settle_tolerance


def test_a_small_horizontal_residual_is_nudged_out_by_rolling_beside_the_goal(tmp_path, arm):
    """Settling at the goal with 0.05 rad left about a horizontal axis (the residual campaigns under `paper` ended
    with): instead of a 6-10 cm four-segment correction, the ball is rolled straight by rho x 0.05 rad = 1.75 mm
    (rolling d turns it by z x d / rho) and rests there, within nudge_limit of the goal; the true residual then
    is what the nudge's execution leaves, far under the tolerance. Without nudge_limit: a full correction."""
    R_goal = np.reshape(TEST1["goal_rotation"], (3, 3))
    e = np.array([0.03, -0.04, 0.0])                                 # 0.05 rad still to do, horizontal axis
    R_off = Rotation.from_rotvec(-e).as_matrix() @ R_goal
    results = {}
    for limit in (0.0025, 0.0):
        cfg = make_test1_config(tmp_path / f"n{limit}", correction_planner="shortest", orientation_tolerance=0.02,
                                nudge_limit=limit)
        sim = BallSim(TEST1["start"])
        loop = Loop(arm, cfg, sim)
        loop.run_until(lambda lp: lp.hl.phase == "settling", 60.0)
        assert loop.hl.phase == "settling"
        sim.R = R_off @ loop.hl.odometry.R.T @ sim.R                 # the same residual in truth and belief
        loop.hl.odometry.R = R_off.copy()
        loop.run_until(done, 120.0)
        assert done(loop), loop.phases()
        details = [s.detail for s in loop.statuses if s.phase == "correcting"]
        results[limit] = (details[0] if details else "", loop.truth[-1])
    (nudge, (_, q_n, R_n)), (full, (_, q_f, R_f)) = results[0.0025], results[0.0]
    assert re.search(r"nudge 1\.[5-9] mm", nudge) and "shortest path" in full, (nudge, full)
    d = RHO * np.array([e[1], -e[0]])
    assert geodesic_distance(displacement_rotation(d, RHO) @ R_off, R_goal) < 1e-12      # the nudge's geometry
    assert geodesic_distance(R_n, R_goal) < 0.02 + 0.003      # true residual: the tolerance the high level aims at
    assert 0.0005 < np.linalg.norm(q_n - TEST1["goal"]) < 0.0025                      # beside the goal
    print(f"nudge: true residual {geodesic_distance(R_n, R_goal):.4f} rad at {1e3 * np.linalg.norm(q_n - TEST1['goal']):.2f} mm "
          f"from the goal; full correction: {geodesic_distance(R_f, R_goal):.4f} rad at "
          f"{1e3 * np.linalg.norm(q_f - TEST1['goal']):.2f} mm")


def test_a_correction_starts_from_the_edge_for_a_ball_just_beyond_it(tmp_path):
    """A goal on the workspace's edge: the ball may settle a fraction of a millimetre beyond the bound (campaign
    trial 37 under `paper`: x = 0.16534 m, goal 0.16484, bound 0.165), and its correction used to be refused
    (start outside the workspace), ending the run 0.10 rad off. Up to EDGE_SLACK beyond, the correction starts
    from the nearest point inside; farther out it is still refused."""
    from services.highlevel.planning import EDGE_SLACK, ManeuverPlanner
    from services.highlevel.odometry import OrientationOdometry

    w = HighLevelConfig().params.workspace_half
    goal = [w - 0.00016, 0.11322]
    R_goal = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    cfg = HighLevelConfig.from_dict(dict(run_dir=str(tmp_path), goal=goal, planner="shortest",
                                         goal_rotation=[float(v) for v in R_goal.ravel()]))
    planner = ManeuverPlanner(cfg)
    odometry = OrientationOdometry(Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix() @ R_goal, RHO)
    near = planner.correction(np.array([w + 0.00034, 0.11334]), odometry, 0.0, 0.1)
    assert near is not None and near.waypoints[0][0] <= w and near.waypoints[-1].tolist() == goal
    assert planner.correction(np.array([w + 2.0 * EDGE_SLACK, 0.11334]), odometry, 0.0, 0.1) is None


@pytest.mark.parametrize("controller,gains", [("ipbc", {"kp": 1.1, "kd": 0.6, "ki": 1.2, "kdi": 0.2}),
                                              ("pid", {"kp": 5.4, "kd": 1.8, "ki": 1.7})])
def test_regulation_holds_a_constant_reference(tmp_path, arm, controller, gains):
    cfg = HighLevelConfig.from_dict(dict(run_dir=str(tmp_path), goal=[0.0, 0.0], goal_rotation=None, planner=None,
                                         controller=controller, gains=gains))
    assert cfg.is_regulation
    loop = Loop(arm, cfg, BallSim((-0.09906, -0.06283)))
    loop.run_until(done, 40.0)
    assert loop.phases() == ["acquiring", "tracking", "done"]
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["goal_rotation"] is None and len(plan["waypoints"]) == 2
    assert plan["waypoints"][1] == [0.0, 0.0]
    assert all(s.reference == [0.0, 0.0] for s in loop.statuses if s.phase == "tracking")
    assert np.linalg.norm(loop.truth[-1][1]) < cfg.settle_tolerance


def test_acquisition_waits_for_a_ball_at_rest(tmp_path, arm):
    # shortest: after the push the ball has rolled 5 cm (1.4 rad), and the paper plan from there reaches
    # x = 0.202 m, beyond the plate edge (refused: test_a_plan_that_leaves_the_workspace_is_refused_...)
    cfg = make_test1_config(tmp_path, planner="shortest")
    sim = BallSim(TEST1["start"])
    sim.v = np.array([0.05, 0.0])          # placed on the plate with a push: level plate, it keeps rolling
    loop = Loop(arm, cfg, sim)
    for _ in range(50):
        loop.step()
    assert loop.hl.phase == "acquiring"     # moving: never "at rest"
    assert all(sp.roll == 0.0 and sp.pitch == 0.0 for sp in loop.setpoints)
    sim.v[:] = 0.0
    loop.run_until(lambda lp: lp.hl.phase != "acquiring", 3.0)
    assert loop.hl.phase == "tracking"
    assert loop.t - 1.0 >= (cfg.acquire_frames - 1) * FRAME


# --------------------------------------------------------------------------------------------- faults
def test_short_blackout_coasts_long_blackout_stops_level(tmp_path, arm):
    cfg = make_test1_config(tmp_path, coast_limit=0.2)
    sim = BallSim(TEST1["start"])
    blind = {"from": math.inf, "to": math.inf}
    loop = Loop(arm, cfg, sim, vision_kw={"blind": lambda t: blind["from"] <= t < blind["to"]})
    loop.run_until(lambda lp: lp.hl.phase == "tracking", 5.0)
    for _ in range(50):
        loop.step()
    blind.update({"from": loop.t, "to": loop.t + 0.1})      # shorter than the coast limit
    for _ in range(20):
        loop.step()
    assert "coasting" in [s.phase for s in loop.statuses[-20:]]
    assert loop.hl.phase == "tracking" and loop.statuses[-1].phase == "tracking"
    n = len(loop.statuses)
    blind.update({"from": loop.t, "to": loop.t + 5.0})      # longer
    for _ in range(15):
        loop.step(images=False)                              # no images at all, then images without the ball
    for _ in range(30):
        loop.step()
    phases = [s.phase for s in loop.statuses[n:]]
    first_stop = phases.index("stopped")
    assert set(phases[:first_stop]) == {"coasting"}
    assert (first_stop + 1) * FRAME >= cfg.coast_limit and first_stop * FRAME <= cfg.coast_limit + FRAME + 1e-9
    assert set(phases[first_stop:]) == {"stopped"}
    after = loop.setpoints[n + first_stop:]
    assert all(sp is not None and sp.roll == 0.0 and sp.pitch == 0.0 for sp in after)
    assert "vision lost" in loop.statuses[-1].detail
    for _ in range(20):   # the ball is seen again: stays stopped (a stopped maneuver is not resumed silently)
        loop.step()
    assert loop.hl.phase == "stopped"


def test_servo_watchdog_stops_the_maneuver_and_brakes_the_ball_and_a_gone_servo_gets_no_commands(tmp_path, arm):
    cfg = make_test1_config(tmp_path)
    loop = Loop(arm, cfg, BallSim(TEST1["start"]))
    # an old trip (before our first setpoint + grace, e.g. left over from a restart) is ignored
    loop.hl.on_servo_status(m.ServoStatus(stamp=0.0, mode="level_hold", watchdog_tripped=True, plate_roll=0.0,
                                          plate_pitch=0.0, setpoint_age=0.5, rejected=0, clamped=0), 0.0)
    for _ in range(int(cfg.servo_trip_grace / FRAME) + 2):
        loop.step()
    # a fresh trip while acquiring: we only ask for a level plate anyway, so we keep asking
    loop.hl.on_servo_status(m.ServoStatus(stamp=loop.t, mode="level_hold", watchdog_tripped=True, plate_roll=0.0,
                                          plate_pitch=0.0, setpoint_age=0.2, rejected=0, clamped=0), loop.t)
    assert loop.step() is not None and loop.hl.phase == "acquiring"
    loop.run_until(lambda lp: lp.hl.phase == "tracking", 5.0)
    assert loop.hl.command
    loop.run_until(lambda lp: False, 2.0)                  # well into the first segment
    t = loop.t
    loop.hl.on_servo_status(m.ServoStatus(stamp=t, mode="leveling", watchdog_tripped=True, plate_roll=0.01,
                                          plate_pitch=0.0, setpoint_age=0.1, rejected=0, clamped=0), t)
    speed0 = float(np.linalg.norm(loop.sim.v))
    assert speed0 > 0.02                                   # the ball is rolling along the plan
    sp = loop.step()
    assert loop.hl.phase == "stopped" and "watchdog" in loop.hl.detail
    # the servo is still there (our setpoints came late): the ball is braked to rest where it was seen and
    # held there, instead of being left rolling on a level plate towards the edge
    assert sp is not None
    hold = loop.hl.hold_point.copy()
    assert np.linalg.norm(hold - loop.sim.q) < 0.01
    loop.run_until(lambda lp: False, 6.0)
    assert all(s is not None for s in loop.setpoints[-250:]) and loop.hl.phase == "stopped"
    assert np.linalg.norm(loop.sim.v) < 0.005 and np.linalg.norm(loop.sim.q - hold) < 0.01

    loop2 = Loop(arm, make_test1_config(tmp_path / "b"), BallSim(TEST1["start"]))
    loop2.hl.on_servo_alive(True)
    loop2.run_until(lambda lp: lp.hl.phase == "tracking", 5.0)
    loop2.hl.on_servo_alive(False)
    assert loop2.step() is None and loop2.hl.phase == "stopped" and "servo gone" in loop2.hl.detail


def test_malformed_inputs_are_counted_never_raised(tmp_path, arm):
    cfg = make_test1_config(tmp_path)
    loop = Loop(arm, cfg, BallSim(TEST1["start"]))
    hl = loop.hl
    hl.external_rejections = lambda: 7      # what the bus refused
    loop.step()
    bad_js = m.JointState(stamp=loop.t, name=["x"] * 7, position=[0.0] * 7, velocity=[0.0] * 7, effort=[0.0] * 7)
    assert not hl.check_joint_state(bad_js)
    wrong_size = m.StereoImagePair(stamp=loop.t + 0.02, width=16, height=16, left=bytes(256), right=bytes(256))
    assert hl.on_frame(wrong_size, None) is None
    stale = m.StereoImagePair(stamp=loop.t, width=32, height=24, left=loop.blank, right=loop.blank)
    assert hl.on_frame(stale, None) is None
    assert not hl.on_servo_status(m.ServoStatus(stamp=0.0, mode="tracking", watchdog_tripped=False,
                                                plate_roll=math.nan, plate_pitch=0.0, setpoint_age=0.0,
                                                rejected=0, clamped=0), 0.0)
    bad_cal = CALIB.to_msg()
    bad_cal = m.StereoCalibrationMsg(stamp=0.0, left=bad_cal.left, right=bad_cal.right,
                                     world_from_left=[2.0] + bad_cal.world_from_left[1:],
                                     world_from_right=bad_cal.world_from_right)
    assert not hl.set_calibration(bad_cal)
    assert hl.rejected == 5
    loop.step()    # and it keeps working
    assert loop.statuses[-1].rejected == 5 + 7 and loop.statuses[-1].phase == "acquiring"


def test_config_errors_are_one_line_and_name_the_field():
    with pytest.raises(ConfigError, match="unknown key"):
        HighLevelConfig.from_dict({"goall": [0, 0]})
    with pytest.raises(ConfigError, match="Hurwitz"):
        HighLevelConfig.from_dict({"controller": "pid", "gains": {"kp": 1.0, "kd": 1.0, "ki": 5.0}})
    with pytest.raises(ConfigError, match="goal_rotation"):
        HighLevelConfig.from_dict({"goal_rotation": [1, 0, 0, 0, 1, 0, 0, 0, 2]})
    with pytest.raises(ConfigError, match="trajectory"):
        HighLevelConfig.from_dict({"trajectory": {"v_max": -1.0}})
    with pytest.raises(ConfigError, match="off the workspace"):
        HighLevelConfig.from_dict({"goal": [0.3, 0.0]})
    # what the launcher writes (ballplate.scenarios.RunConfig.highlevel_config) loads
    from ballplate.scenarios import RunConfig

    for sc in ("paper-test-1", "regulation"):
        d = RunConfig.build(sc).highlevel_config("/tmp/x")
        cfg = HighLevelConfig.from_dict(d)
        assert cfg.is_regulation == (sc == "regulation")


# --------------------------------------------------------------------------------------------- odometry
def test_odometry_integrates_the_rolled_path_and_ignores_jitter():
    rng = np.random.default_rng(1)
    W = np.array([[0.08015, -0.04703], [0.0801, 0.0079], [0.0801, 0.1179], [-0.1163, 0.0191], [0.08, -0.08]])
    pts = np.vstack([np.linspace(a, b, 200, endpoint=False) for a, b in zip(W[:-1], W[1:])] + [W[-1:]])
    odo = OrientationOdometry(np.eye(3), RHO, min_step=1e-3)
    for p in pts:
        odo.update(p + rng.normal(0, 1e-4, 2))
    assert geodesic_distance(odo.R, integrate_path(W)) < 0.02
    R = odo.R.copy()
    for _ in range(5000):                      # at rest with 0.3 mm jitter: nothing accumulates
        odo.update(W[-1] + rng.normal(0, 3e-4, 2))
    assert geodesic_distance(odo.R, R) < 0.03
    back = OrientationOdometry.from_dict(json.loads(json.dumps(odo.to_dict())))
    assert np.array_equal(back.R, odo.R) and np.array_equal(back.anchor, odo.anchor)


# --------------------------------------------------------------------------------------------- checkpoint
def test_checkpoint_is_atomic_and_refuses_garbage(tmp_path):
    path = tmp_path / "checkpoint.json"
    assert checkpoint.load(path) is None
    checkpoint.save(path, {"a": [1.0, 2.0], "b": {"c": None}})
    assert checkpoint.load(path) == {"a": [1.0, 2.0], "b": {"c": None}}
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.json"]      # no temporary left behind
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.save(path, {"x": math.nan})
    assert checkpoint.load(path) == {"a": [1.0, 2.0], "b": {"c": None}}    # the old one survived
    path.write_text('{"format": "something-else/1"}')
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.load(path)
    path.write_text('{"form')
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.load(path)


def test_killed_high_level_resumes_where_it_stopped(tmp_path, arm):
    cfg = make_test1_config(tmp_path, checkpoint_every=10)
    sim = BallSim(TEST1["start"])
    a = Loop(arm, cfg, sim)
    a.run_until(lambda lp: lp.hl.phase == "tracking", 5.0)
    for _ in range(int(3.0 / FRAME)):
        a.step()
    saved = checkpoint.load(tmp_path / "checkpoint.json")
    assert saved is not None and saved["phase"] == "tracking"
    # round trip: the saved state is what the process had at that frame
    assert saved["stamp"] <= a.t and a.t - saved["stamp"] < 10 * FRAME + 1e-9
    plan_before = (tmp_path / "plan.json").read_text()
    rows_before = len(list(csv.reader(open(tmp_path / "estimates.csv"))))
    a.hl.close()
    del a   # killed: nothing more is written

    # while nobody commands, the servo levels the plate; the ball keeps rolling for 0.6 s
    sim.target = np.zeros(2)
    sim.advance(saved["stamp"], saved["stamp"] + 0.6)
    b = Loop(arm, cfg, sim, vision_kw={"seed": 5}, t0=saved["stamp"] + 0.6)
    hl = b.hl
    assert hl.phase == "acquiring"                       # decided at the first frame, by its time
    assert hl.start(b.t + FRAME)
    assert hl.resumed_from == saved["stamp"] and hl.phase == "tracking"
    assert hl.maneuver is not None and hl.maneuver.t0 == saved["maneuver"]["t0"]
    assert np.array_equal(hl.maneuver.waypoints, np.asarray(saved["maneuver"]["waypoints"]))
    assert np.array_equal(hl.odometry.R.ravel(), np.asarray(saved["odometry"]["R"]))
    assert hl.controller.zeta.tolist() == saved["controller"]["zeta"]
    assert hl.estimator.filter.to_dict()["x"] == saved["estimator"]["filter"]["x"]
    assert hl.state.to_dict()["plan_record"] == saved["plan_record"]
    b.step()
    # the trajectory continues at the current time, from the same start time (not restarted)
    st = b.statuses[-1]
    expect = hl.maneuver.reference.sample(b.t - saved["maneuver"]["t0"])[0]
    assert st.phase in ("tracking", "coasting") and np.allclose(st.reference, expect)
    assert st.progress > 0
    b.run_until(done, 90.0)
    assert b.statuses[-1].done
    assert (tmp_path / "plan.json").read_text().startswith(plan_before[:-2].rsplit('"corrections"', 1)[0])
    rows = list(csv.reader(open(tmp_path / "estimates.csv")))
    assert rows.count(rows[0]) == 1 and len(rows) == rows_before + len(b.statuses)
    _, q_true, R_true = b.truth[-1]
    assert np.linalg.norm(q_true - TEST1["goal"]) < cfg.settle_tolerance
    # the orientation estimate survived the restart (the gap was integrated as a straight roll)
    assert geodesic_distance(hl.odometry.R, R_true) < 0.1


def test_a_checkpoint_from_another_run_is_not_resumed(tmp_path, arm):
    """Same run directory, new run: the simulated clock restarted, so the old checkpoint is ignored."""
    cfg = make_test1_config(tmp_path, checkpoint_every=5)
    a = Loop(arm, cfg, BallSim(TEST1["start"]))
    for _ in range(100):
        a.step()
    a.hl.close()
    assert checkpoint.load(tmp_path / "checkpoint.json")["stamp"] > 1.0
    b = Loop(arm, cfg, BallSim(TEST1["start"]))          # t starts at 0 again
    b.step()
    assert b.hl.resumed_from is None and b.hl.frames == 1 and b.hl.phase == "acquiring"
    rows = list(csv.reader(open(tmp_path / "estimates.csv")))
    assert len(rows) == 2                                 # truncated: header + this frame
    assert checkpoint.load(tmp_path / "checkpoint.json")["stamp"] > 1.0   # not yet overwritten...
    for _ in range(5):
        b.step()
    assert checkpoint.load(tmp_path / "checkpoint.json")["stamp"] < 0.2  # ...until our own first one


def test_the_checkpoint_is_the_run_state_and_restores_to_the_same(tmp_path, arm):
    """checkpoint.json holds every field of HighLevelState, under its name, and nothing else; a fresh high level
    restored from it writes the same checkpoint. The state is written through ``state`` only."""
    cfg = make_test1_config(tmp_path, checkpoint_every=10)
    a = Loop(arm, cfg, BallSim(TEST1["start"]))
    a.run_until(lambda lp: lp.hl.phase == "tracking", 5.0)
    for _ in range(20):
        a.step()
    saved = checkpoint.load(tmp_path / "checkpoint.json")
    assert list(saved) == [f.name for f in dataclasses.fields(HighLevelState)]
    b = Loop(arm, make_test1_config(tmp_path / "b"), BallSim(TEST1["start"]))
    b.hl.restore(saved)
    assert b.hl.state.to_dict() == saved and b.hl.phase == "tracking"
    with pytest.raises(AttributeError, match="run state"):
        b.hl.phase = "done"


# --------------------------------------------------------------------------------------------- safe plans
OBLIQUE = tuple(float(v) for v in
                __import__("scipy.spatial.transform", fromlist=["Rotation"]).Rotation.from_rotvec(
                    2.5 * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)).as_matrix().ravel())
TEST2 = dict(start=(-0.07989, 0.002352), goal=(0.08, 0.12),
             goal_rotation=(-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0))   # R_d = [-e1 -e3 -e2]


def test_a_plan_that_leaves_the_workspace_is_refused_and_the_ball_held(tmp_path, arm):
    cfg = HighLevelConfig.from_dict(dict(run_dir=str(tmp_path), goal=(-0.05, -0.05), goal_rotation=OBLIQUE,
                                         planner="paper"))
    loop = Loop(arm, cfg, BallSim((0.05, 0.05)))
    loop.run_until(lambda lp: lp.hl.phase not in ("acquiring", "planning"), 5.0)
    hl = loop.hl
    assert hl.phase == "stopped" and hl.maneuver is None
    assert hl.refused is not None and hl.refused.startswith("plan refused: the paper plan leaves the workspace: "
                                                            "waypoint 3 of 4 at (-0.24")
    assert hl.refused.endswith("outside |x|, |y| <= 0.165 m") and loop.statuses[-1].detail.startswith(hl.refused)
    assert not (tmp_path / "plan.json").exists()                   # nothing was executed
    for _ in range(100):                                           # 2 s later: held where it was, still inside
        loop.step()
    assert np.linalg.norm(loop.sim.q - (0.05, 0.05)) < 0.01 and not loop.statuses[-1].done
    assert hl.state.to_dict()["refused"] == hl.refused             # kept across a restart too
    # on the bus: an error state with the reason, once (the launcher ends the run failed on it)
    from services.highlevel.service import HighLevelService

    class StubNode:   # records what is published; any other call of the service on its node does nothing
        def __init__(self):
            self.puts, self.rejections, self.ns = [], SimpleNamespace(total=0), ""

        def publisher(self, spec, **kw):
            return SimpleNamespace(put=lambda msg: self.puts.append(msg))

        def __getattr__(self, name):
            return lambda *a, **k: None

    node = StubNode()
    from ballplate_common.arm import ArmSetup

    cfg = HighLevelConfig.from_dict(dict(goal=(-0.05, -0.05), goal_rotation=OBLIQUE, clock="realtime"))
    svc = HighLevelService(cfg, node, setup=ArmSetup.from_station(cfg.station))
    svc.core = hl
    for k in range(3):
        svc.frame(None, loop.t + FRAME * (k + 1))
    errors = [msg for msg in node.puts if isinstance(msg, m.LifecycleState) and msg.state == "error"]
    assert len(errors) == 1 and errors[0].detail == hl.refused and errors[0].node == "high-level"


def test_test_2s_published_path_needs_its_own_bound(tmp_path, arm):
    """Test 2's paper path reaches x = -0.19 m: refused in the workspace square, executed with the scenario's
    bound (ballplate.scenarios.TEST2_PLAN_BOUND, 5 mm inside the plate edge)."""
    for bound, phase in ((None, "stopped"), (0.195, "tracking")):
        d = tmp_path / str(bound)
        cfg = HighLevelConfig.from_dict(dict(run_dir=str(d), goal=TEST2["goal"], goal_rotation=TEST2["goal_rotation"],
                                             planner="paper", plan_bound=bound))
        # near-exact vision: the odometry stays at identity (Test 2 is at the planner's half-turn branch, where
        # a start orientation a little off identity flips the path towards +x, beyond the plate: refused too)
        loop = Loop(arm, cfg, BallSim(TEST2["start"]), vision_kw={"noise": 1e-5})
        loop.run_until(lambda lp: lp.hl.phase not in ("acquiring", "planning"), 5.0)
        assert loop.hl.phase == phase, loop.hl.detail
        assert (loop.hl.refused is None) == (bound is not None)
    with pytest.raises(ConfigError, match="plan_bound"):
        HighLevelConfig.from_dict(dict(goal=TEST2["goal"], goal_rotation=TEST2["goal_rotation"], plan_bound=0.25))


def test_a_trajectory_that_leaves_the_workspace_is_caught_between_waypoints():
    from services.highlevel.maneuver import workspace_violation

    class Overshoot:   # a time law that swings past the last waypoint (ruckig's does not, this one does)
        duration = 1.0

        def sample(self, t):
            return np.array([0.10 + 0.08 * math.sin(math.pi * t), 0.0]), np.zeros(2), np.zeros(2)

    W = np.array([[0.10, 0.0], [0.15, 0.0]])
    why = workspace_violation(W, Overshoot(), 0.165, "the test plan")
    assert why is not None and why.startswith("the test plan's trajectory leaves the workspace at t=0.")
    from ballplate_common.trajectory import PathTrajectory
    assert workspace_violation(W, PathTrajectory(W), 0.165, "p") is None
    assert workspace_violation(np.array([[0.1, 0.0], [0.1, 0.17]]), PathTrajectory(W), 0.165, "p") == \
        "p leaves the workspace: waypoint 1 of 1 at (0.1000, 0.1700) m is outside |x|, |y| <= 0.165 m"
