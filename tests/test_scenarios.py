"""The scenarios carry the paper's numbers (Sec. VI), and RunConfig validates what the user adds."""
from __future__ import annotations

import json

import numpy as np
import pytest

from scipy.spatial.transform import Rotation

from ballplate.scenarios import SCENARIOS, FaultSpec, RunConfig, ScenarioError, parse_point, parse_rotation
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.rotations import geodesic_distance, integrate_path


def R(sc: str) -> np.ndarray:
    return np.asarray(SCENARIOS[sc].goal_rotation, float).reshape(3, 3)


def test_test1_is_the_papers():
    sc = SCENARIOS["paper-test-1"]
    assert sc.start["ipbc"] == (0.08015, -0.04703)
    assert sc.goal == (0.08, -0.08)
    # R_d = [e1 e3 -e2], written by columns
    assert np.array_equal(R("paper-test-1")[:, 0], [1, 0, 0])
    assert np.array_equal(R("paper-test-1")[:, 1], [0, 0, 1])
    assert np.array_equal(R("paper-test-1")[:, 2], [0, -1, 0])
    assert (sc.ipbc.kp, sc.ipbc.kd, sc.ipbc.ki, sc.ipbc.kdi) == (1.9, 0.6, 0.6, 0.1)
    assert sc.initial_rotation == (1, 0, 0, 0, 1, 0, 0, 0, 1)
    assert sc.fixed_duration is None
    assert sc.paper["orientation_error"] == 0.34


def test_test2_is_the_papers():
    sc = SCENARIOS["paper-test-2"]
    assert sc.start["ipbc"] == (-0.07989, 0.002352)
    assert sc.goal == (0.08, 0.12)
    Rd = R("paper-test-2")                       # [-e1 -e3 -e2]
    assert np.array_equal(Rd, np.column_stack([[-1, 0, 0], [0, 0, -1], [0, -1, 0]]))
    assert np.isclose(np.linalg.det(Rd), 1.0)
    assert (sc.ipbc.kp, sc.ipbc.kd, sc.ipbc.ki, sc.ipbc.kdi) == (1.9, 0.6, 0.6, 0.1)


def test_published_paths_reach_the_scenario_goal_rotations():
    """The paper's intermediate points, rolled from identity, end at our R_d (within their rounding)."""
    t1 = [SCENARIOS["paper-test-1"].start["ipbc"], (0.0801, 0.0079), (0.0801, 0.1179), (-0.1163, 0.0191),
          SCENARIOS["paper-test-1"].goal]
    t2 = [SCENARIOS["paper-test-2"].start["ipbc"], (-0.0799, -0.0526), (-0.1898, -0.0526), (0.0263, -0.0932),
          SCENARIOS["paper-test-2"].goal]
    assert geodesic_distance(integrate_path(t1), R("paper-test-1")) < 0.01
    assert geodesic_distance(integrate_path(t2), R("paper-test-2")) < 0.01
    # and not trivially: the two goals differ
    assert geodesic_distance(R("paper-test-1"), R("paper-test-2")) > 1.0


def test_regulation_is_the_papers():
    sc = SCENARIOS["regulation"]
    assert sc.goal == (0.0, 0.0) and sc.goal_rotation is None
    assert sc.start["ipbc"] == (-0.09906, -0.06283)
    assert sc.start["pid"] == (-0.09762, -0.05354)
    assert (sc.ipbc.kp, sc.ipbc.kd, sc.ipbc.ki, sc.ipbc.kdi) == (1.1, 0.6, 1.2, 0.2)
    assert (sc.pid.kp, sc.pid.kd, sc.pid.ki) == (5.4, 1.8, 1.7)
    assert sc.pid.kp * sc.pid.kd > sc.pid.ki          # the paper's Hurwitz condition holds for its gains
    assert sc.fixed_duration == 10.0


def test_run_config_per_controller():
    ipbc = RunConfig.build("regulation", controller="ipbc")
    pid = RunConfig.build("regulation", controller="pid")
    assert ipbc.start == (-0.09906, -0.06283) and ipbc.gains == {"kp": 1.1, "kd": 0.6, "ki": 1.2, "kdi": 0.2}
    assert pid.start == (-0.09762, -0.05354) and pid.gains == {"kp": 5.4, "kd": 1.8, "ki": 1.7}
    assert ipbc.duration == 10.0 and not ipbc.end_on_done and ipbc.planner is None
    t1 = RunConfig.build("paper-test-1")
    assert t1.planner == "paper" and t1.end_on_done and t1.clock == "lockstep"
    assert RunConfig.build("paper-test-1", planner="shortest").planner == "shortest"


def test_process_configs_carry_the_scenario(tmp_path):
    cfg = RunConfig.build("paper-test-2", seed=7, driver="kinematic")
    confs = cfg.process_configs(str(tmp_path))
    assert set(confs) == {"robot", "servo", "high-level"}
    hl = confs["high-level"]
    assert hl["goal"] == [0.08, 0.12] and hl["goal_rotation"] == list(SCENARIOS["paper-test-2"].goal_rotation)
    assert hl["gains"] == {"kp": 1.9, "kd": 0.6, "ki": 0.6, "kdi": 0.1} and hl["seed"] == 7
    assert hl["run_dir"] == str(tmp_path)
    json.dumps(confs)   # JSON-serialisable as written to <run_dir>/config/
    again = RunConfig.from_dict(json.loads(json.dumps(cfg.as_dict())))
    assert again == cfg


def test_the_fr3_run_is_a_mixed_hil_cell_on_its_own_clock(tmp_path):
    """--driver franka: the robot process drives the FR3 with the world simulated on its flange (plate, ball,
    cameras), in realtime; franka-sim reports link 7's frame as O_T_EE, a real FR3 (EE = flange) link 8's."""
    from hil_sim.franka_robot.config import FrankaDriverConfig

    for address, host, ee in (("franka-sim", "franka-sim", "fr3_link7"), ("172.16.0.2:1337", "172.16.0.2", "fr3_link8"),
                              ("fr3.lab", "fr3.lab", "fr3_link8")):
        cfg = RunConfig.build("paper-test-1", driver="franka", clock="realtime", robot_address=address, ball="marked")
        robot = cfg.process_configs(str(tmp_path))["robot"]
        assert robot["driver"] == "franka" and robot["clock"] == "realtime"
        assert robot["driver_config"] == {"world": True, "images": True, "robot_address": host, "ee_link": ee,
                                          "ball_pattern": "coded"}
        FrankaDriverConfig.from_dict({**robot["driver_config"], "realism": robot["realism"]})   # it loads
        assert RunConfig.from_dict(json.loads(json.dumps(cfg.as_dict()))) == cfg


def test_custom_needs_everything_and_validates():
    with pytest.raises(ScenarioError, match="--start, --goal, --goal-rotation"):
        RunConfig.build("custom")
    rot = parse_rotation("0,-1,0, 1,0,0, 0,0,1")
    cfg = RunConfig.build("custom", start=(-0.05, 0.0), goal=(0.05, 0.02), goal_rotation=rot)
    assert cfg.start == (-0.05, 0.0) and cfg.goal_rotation == rot
    assert cfg.planner == "shortest"                 # custom goals: the planner that stays inside the workspace
    with pytest.raises(ScenarioError, match="not a rotation"):
        parse_rotation("1,0,0,0,1,0,0,0,1.000002")
    with pytest.raises(ScenarioError, match="nine numbers"):
        parse_rotation("1,0,0")
    with pytest.raises(ScenarioError, match="off the plate"):
        parse_point("0.17,0", "--goal")
    with pytest.raises(ScenarioError, match="does not re-orient"):
        RunConfig.build("regulation", goal_rotation=rot)
    with pytest.raises(ScenarioError, match="does not plan"):
        RunConfig.build("regulation", planner="paper")
    assert parse_rotation("1 0 0 0 1 0 0 0 1.0000004") is not None     # within 1e-6 is a rotation


def test_fault_specs_parse():
    f = FaultSpec.parse("drop-images@2.5:rate=0.1,key=stereo")
    assert f.kind == "drop-images" and f.at == 2.5 and f.params == {"rate": 0.1, "key": "stereo"}
    assert FaultSpec.parse("kill-servo").at is None
    for bad in ("", "Kill", "kill@", "kill@-1", "kill:rate"):
        with pytest.raises(ScenarioError):
            FaultSpec.parse(bad)
    cfg = RunConfig.build("paper-test-1", faults=[f])
    assert cfg.as_dict()["faults"][0]["spec"] == "drop-images@2.5:rate=0.1,key=stereo"


# ------------------------------------------------------------------------------------------- safe plans, tolerances
OBLIQUE = tuple(float(v) for v in Rotation.from_rotvec(2.5 * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)).as_matrix().ravel())


def test_a_paper_plan_that_leaves_the_workspace_is_refused_before_the_run():
    from ballplate_common.planner import plan

    start, goal = (0.05, 0.05), (-0.05, -0.05)
    p = plan(np.array(start), np.array(goal), np.reshape(OBLIQUE, (3, 3)), mode="paper")
    outside = [i for i, w in enumerate(p.waypoints) if np.max(np.abs(w)) > DEFAULT_PARAMS.workspace_half]
    assert outside                                   # the case of the issue: the paper plan leaves the square
    i = outside[0]
    with pytest.raises(ScenarioError) as exc:
        RunConfig.build("custom", start=start, goal=goal, goal_rotation=OBLIQUE, planner="paper")
    msg = str(exc.value)
    assert f"waypoint {i} of {len(p.waypoints) - 1}" in msg
    assert f"({p.waypoints[i][0]:.4f}, {p.waypoints[i][1]:.4f})" in msg and "--planner shortest" in msg
    # the same goal with the default planner of a custom run is accepted (shortest keeps inside by construction)
    assert RunConfig.build("custom", start=start, goal=goal, goal_rotation=OBLIQUE).planner == "shortest"


def test_paper_scenarios_keep_the_paper_planner_and_test_2_its_published_path():
    t1, t2 = RunConfig.build("paper-test-1"), RunConfig.build("paper-test-2")
    assert t1.planner == t2.planner == "paper"
    assert t1.safe_half == DEFAULT_PARAMS.workspace_half and "plan_bound" not in t1.highlevel_config("d")
    # Test 2's published path reaches x = -0.1898 m: allowed by its own bound (inside the plate edge) only
    assert DEFAULT_PARAMS.workspace_half < 0.1898 < t2.safe_half < DEFAULT_PARAMS.plate_half
    assert t2.highlevel_config("d")["plan_bound"] == t2.safe_half
    with pytest.raises(ScenarioError, match="waypoint 2 of 4"):   # a custom run of the same problem is refused
        RunConfig.build("custom", start=SCENARIOS["paper-test-2"].start["ipbc"], goal=SCENARIOS["paper-test-2"].goal,
                        goal_rotation=SCENARIOS["paper-test-2"].goal_rotation, planner="paper")


@pytest.mark.parametrize("kw, what", [({"tolerance_mm": 0.0}, "--tolerance-mm"), ({"tolerance_mm": -1.0}, "--tolerance-mm"),
                                      ({"tolerance_mm": float("nan")}, "--tolerance-mm"),
                                      ({"tolerance_rad": float("inf")}, "--tolerance-rad"),
                                      ({"tolerance_rad": 0.0}, "--tolerance-rad")])
def test_bad_tolerances_are_refused(kw, what):
    with pytest.raises(ScenarioError, match=what):
        RunConfig.build("paper-test-1", **kw)


def test_tolerances_default_and_travel_with_the_run():
    cfg = RunConfig.build("paper-test-1")
    assert (cfg.tolerance_mm, cfg.tolerance_rad) == (5.0, 0.05)
    cfg = RunConfig.build("paper-test-1", tolerance_mm=2.5, tolerance_rad=0.2)
    d = json.loads(json.dumps(cfg.as_dict()))
    assert (d["tolerance_mm"], d["tolerance_rad"]) == (2.5, 0.2) and RunConfig.from_dict(d) == cfg
