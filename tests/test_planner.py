"""ballplate_common.planner: the paper's planner (Sec. III, reproduction of Sec. VI-B) and the shortest mode."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballplate_common.params import BallPlateParams
from ballplate_common.planner import Plan, PlanningError, plan
from ballplate_common.planner.paper import make_request, reorientation_points
from ballplate_common.plate import rot_x, rot_z
from ballplate_common.rotations import geodesic_distance, integrate_path, roll_rotation, zxz_matrix

P = BallPlateParams()
RHO, HALF = P.rho, P.workspace_half
E1, E2, E3 = np.eye(3)
R_TEST1 = np.column_stack([E1, E3, -E2])
R_TEST2 = np.column_stack([-E1, -E3, -E2])
TEST1 = dict(start=(0.08015, -0.04703), goal=(0.08, -0.08), R=R_TEST1,
             points=[(0.0801, 0.0079), (0.0801, 0.1179), (-0.1163, 0.0191)])
TEST2 = dict(start=(-0.07989, 0.002352), goal=(0.08, 0.12), R=R_TEST2,
             points=[(-0.0799, -0.0526), (-0.1898, -0.0526), (0.0263, -0.0932)])

coord = st.floats(min_value=-0.1, max_value=0.1, allow_nan=False)
plate_coord = st.floats(min_value=-HALF, max_value=HALF, allow_nan=False)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def rotation(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


def assert_exact(p: Plan, start, goal, goal_R, start_R=None, half: float = HALF) -> None:
    """The contract of every plan: from the start, exactly onto the goal, with the goal orientation."""
    start_R = np.eye(3) if start_R is None else start_R
    W = p.waypoints
    assert W.ndim == 2 and W.shape[1] == 2
    assert np.array_equal(W[0], np.asarray(start, dtype=float))
    assert np.linalg.norm(W[-1] - np.asarray(goal, dtype=float)) <= 1e-12
    if len(W) > 1:
        assert np.array_equal(W[-1], np.asarray(goal, dtype=float))
    assert geodesic_distance(integrate_path(W, start_R, RHO), goal_R) <= 1e-9
    seg = np.linalg.norm(np.diff(W, axis=0), axis=1)
    assert np.all(seg > 0.0), "zero-length segments must be dropped"
    assert p.length_m == pytest.approx(float(seg.sum()), abs=1e-15)
    assert p.inside_workspace == bool(np.all(np.abs(W) <= half + 1e-12))


# -- paper mode: reproduction of Sec. VI-B ----------------------------------------------------------------
@pytest.mark.parametrize("case", [TEST1, TEST2], ids=["test1", "test2"])
def test_paper_mode_reproduces_the_published_intermediate_points(case):
    p = plan(case["start"], case["goal"], case["R"], mode="paper")
    assert p.mode == "paper" and len(p.waypoints) == 5
    err_mm = 1e3 * np.linalg.norm(p.waypoints[1:4] - np.array(case["points"]), axis=1)
    assert np.all(err_mm < 2.0), err_mm
    assert_exact(p, case["start"], case["goal"], case["R"])
    # Segment lengths of Sec. III: rho (pi - phi) with phi = pi/2, rho pi, then two rolls of 2 pi rho (n = 1).
    seg = np.linalg.norm(np.diff(p.waypoints, axis=0), axis=1)
    np.testing.assert_allclose(seg, [RHO * math.pi / 2, RHO * math.pi, 2 * math.pi * RHO, 2 * math.pi * RHO], rtol=1e-12)


def test_paper_test1_goes_straight_on_and_test2_turns_towards_minus_x():
    W1 = plan(TEST1["start"], TEST1["goal"], TEST1["R"]).waypoints
    d1, d2 = W1[1] - W1[0], W1[2] - W1[1]
    assert abs(d1[0] * d2[1] - d1[1] * d2[0]) < 1e-15 and d1 @ d2 > 0   # q0, q1, q2 collinear, same way
    W2 = plan(TEST2["start"], TEST2["goal"], TEST2["R"]).waypoints
    assert W2[2][0] < W2[1][0] and abs(W2[2][1] - W2[1][1]) < 1e-15


def test_paper_workspace_flag():
    assert plan(TEST1["start"], TEST1["goal"], TEST1["R"]).inside_workspace
    p2 = plan(TEST2["start"], TEST2["goal"], TEST2["R"])
    assert not p2.inside_workspace                 # q2 at x = -0.1898: 1 cm from the plate edge (FACTS)
    assert plan(TEST2["start"], TEST2["goal"], TEST2["R"], workspace_half=0.2).inside_workspace


# -- paper mode: exactness everywhere ----------------------------------------------------------------------
@settings(max_examples=150, deadline=None)
@given(plate_coord, plate_coord, plate_coord, plate_coord, seeds, seeds, st.booleans())
def test_paper_mode_is_exact(sx, sy, gx, gy, seed_goal, seed_start, identity_start):
    goal_R = rotation(seed_goal)
    start_R = np.eye(3) if identity_start else rotation(seed_start)
    p = plan((sx, sy), (gx, gy), goal_R, start_R=start_R, mode="paper")
    assert_exact(p, (sx, sy), (gx, gy), goal_R, start_R)
    assert len(p.waypoints) <= 5


@pytest.mark.parametrize("mode", ["paper", "shortest"])
@pytest.mark.parametrize(
    "name, goal_R",
    [
        ("identity", np.eye(3)),
        ("phi=0 (spin about z)", rot_z(1.3)),
        ("phi=0, theta+psi=pi", rot_z(math.pi)),
        ("phi=pi", zxz_matrix(0.4, math.pi, 0.0)),
        ("phi=pi (half turn about x)", rot_x(math.pi)),
        ("phi near 0", zxz_matrix(0.7, 1e-9, -0.2)),
        ("phi near pi", zxz_matrix(-2.0, math.pi - 1e-9, 1.0)),
        ("tiny rotation", zxz_matrix(0.2, 1e-11, -0.2)),
    ],
)
@pytest.mark.parametrize("goal", [(0.05, -0.03), (0.01, 0.02)], ids=["elsewhere", "at-start"])
def test_degenerate_orientations_are_exact(mode, name, goal_R, goal):
    start = (0.01, 0.02)
    p = plan(start, goal, goal_R, mode=mode)
    assert_exact(p, start, goal, goal_R)
    if mode == "shortest":
        assert p.inside_workspace


def test_paper_same_orientation_has_no_reorientation_segments():
    start_R = rotation(9)
    # n = 1: an isosceles triangle of two full turns (2 segments of 2 pi rho).
    p = plan((0.0, 0.0), (0.1, 0.05), start_R, start_R=start_R)
    assert len(p.waypoints) == 3
    np.testing.assert_allclose(np.linalg.norm(np.diff(p.waypoints, axis=0), axis=1), 2 * math.pi * RHO, rtol=1e-12)
    # n = 2 when the goal is farther than 4 pi rho (0.44 m) away: legs of 4 pi rho.
    far = plan((-0.16, -0.16), (0.16, 0.16), np.eye(3), workspace_half=1.0)
    np.testing.assert_allclose(np.linalg.norm(np.diff(far.waypoints, axis=0), axis=1), 4 * math.pi * RHO, rtol=1e-12)
    assert_exact(far, (-0.16, -0.16), (0.16, 0.16), np.eye(3), half=1.0)


@pytest.mark.parametrize("mode", ["paper", "shortest"])
def test_nothing_to_do_is_a_single_waypoint(mode):
    R = rotation(4)
    p = plan((0.03, -0.02), (0.03, -0.02), R, start_R=R, mode=mode)
    assert p.waypoints.shape == (1, 2) and p.length_m == 0.0 and p.inside_workspace
    assert_exact(p, (0.03, -0.02), (0.03, -0.02), R, R)


def test_paper_d2_zero_drops_the_translation_segments():
    start, R = np.array([0.01, -0.02]), rotation(11)
    q2 = reorientation_points(start, R, RHO)[-1]
    p = plan(start, q2, R, mode="paper")
    assert len(p.waypoints) == 3
    assert_exact(p, start, q2, R)


def test_paper_phi_pi_is_one_half_turn_roll():
    p = plan((0.0, 0.0), (0.0, 0.0), rot_x(math.pi))     # l1 = rho (pi - phi) = 0 is dropped
    seg = np.linalg.norm(np.diff(p.waypoints, axis=0), axis=1)
    assert seg[0] == pytest.approx(math.pi * RHO, rel=1e-14)
    assert len(seg) == 3
    assert_exact(p, (0.0, 0.0), (0.0, 0.0), rot_x(math.pi))


def test_general_start_orientation_rolls_compose_on_the_left():
    """R_goal = R_rolls @ R_start: the same relative rotation gives the same path from any start_R."""
    start_R, R_rel = rotation(21), rotation(22)
    a = plan((0.02, 0.0), (-0.05, 0.04), R_rel @ start_R, start_R=start_R)
    b = plan((0.02, 0.0), (-0.05, 0.04), R_rel)
    np.testing.assert_allclose(a.waypoints, b.waypoints, atol=1e-12)
    c = plan((0.02, 0.0), (-0.05, 0.04), start_R @ R_rel, start_R=start_R)   # the other order is not the same
    assert c.waypoints.shape != a.waypoints.shape or np.max(np.abs(c.waypoints - a.waypoints)) > 1e-3


def test_bad_requests_raise_planning_error():
    with pytest.raises(PlanningError, match="not a rotation"):
        plan((0, 0), (0.1, 0), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(PlanningError, match="not a rotation"):
        plan((0, 0), (0.1, 0), np.eye(3), start_R=2 * np.eye(3))
    with pytest.raises(PlanningError, match="3x3"):
        plan((0, 0), (0.1, 0), np.eye(2))
    with pytest.raises(PlanningError, match="two finite numbers"):
        plan((0, math.nan), (0.1, 0), np.eye(3))
    with pytest.raises(PlanningError, match="mode"):
        plan((0, 0), (0.1, 0), np.eye(3), mode="fastest")
    with pytest.raises(PlanningError, match="outside the workspace"):
        plan((0.17, 0), (0.1, 0), rotation(1), mode="shortest")
    with pytest.raises(PlanningError, match="outside the workspace"):
        plan((0.0, 0), (0.1, 0), rotation(1), mode="shortest", workspace_half=0.05)
    assert issubclass(PlanningError, ValueError)


def test_rotations_within_tolerance_are_accepted():
    R = rotation(3) + 3e-7
    p = plan((0, 0), (0.05, 0.05), R)
    assert geodesic_distance(integrate_path(p.waypoints, np.eye(3), RHO), R) < 1e-6


# -- shortest mode -----------------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(coord, coord, coord, coord, seeds, seeds, st.booleans())
def test_shortest_mode_is_exact_and_inside(sx, sy, gx, gy, seed_goal, seed_start, identity_start):
    goal_R = rotation(seed_goal)
    start_R = np.eye(3) if identity_start else rotation(seed_start)
    p = plan((sx, sy), (gx, gy), goal_R, start_R=start_R, mode="shortest")
    assert p.mode == "shortest" and p.inside_workspace
    assert_exact(p, (sx, sy), (gx, gy), goal_R, start_R)


@settings(max_examples=10, deadline=None)
@given(plate_coord, plate_coord, plate_coord, plate_coord, seeds)
def test_shortest_mode_over_the_whole_workspace(sx, sy, gx, gy, seed):
    goal_R = rotation(seed)
    p = plan((sx, sy), (gx, gy), goal_R, mode="shortest")
    assert p.inside_workspace
    assert_exact(p, (sx, sy), (gx, gy), goal_R)


def test_shortest_mode_is_at_most_half_the_paper_length_on_average():
    rng = np.random.default_rng(2024)
    ratios = []
    for i in range(20):
        start, goal = rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.1, 0.1, 2)
        goal_R = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
        paper = plan(start, goal, goal_R, mode="paper")
        short = plan(start, goal, goal_R, mode="shortest")
        assert short.inside_workspace
        assert_exact(short, start, goal, goal_R)
        if paper.inside_workspace:
            assert short.length_m <= paper.length_m + 1e-12
        ratios.append(short.length_m / paper.length_m)
    assert np.mean(ratios) <= 0.5, ratios


def test_shortest_mode_reaches_the_paper_tests_inside_the_plate():
    for case in (TEST1, TEST2):
        p = plan(case["start"], case["goal"], case["R"], mode="shortest")
        assert p.inside_workspace
        assert_exact(p, case["start"], case["goal"], case["R"])
        assert p.length_m < 0.5 * plan(case["start"], case["goal"], case["R"]).length_m


def test_shortest_mode_is_deterministic():
    args = ((0.03, -0.07), (-0.06, 0.02), rotation(77))
    a, b = plan(*args, mode="shortest"), plan(*args, mode="shortest")
    assert np.array_equal(a.waypoints, b.waypoints)


def test_shortest_mode_respects_a_smaller_workspace():
    start, goal, R = (0.02, -0.03), (-0.04, 0.05), rotation(5)
    p = plan(start, goal, R, mode="shortest", workspace_half=0.08)
    assert np.all(np.abs(p.waypoints) <= 0.08 + 1e-12) and p.inside_workspace
    assert_exact(p, start, goal, R, half=0.08)
    assert np.max(np.abs(plan(start, goal, R, mode="shortest").waypoints)) <= HALF + 1e-12


def test_shortest_mode_takes_a_single_roll_when_it_suffices():
    start, d, L = np.array([-0.05, 0.01]), np.array([0.6, 0.8]), 0.09
    goal = start + L * d
    p = plan(start, goal, roll_rotation(d, L, RHO), mode="shortest")
    assert p.waypoints.shape == (2, 2) and p.length_m == pytest.approx(L, rel=1e-12)


def test_request_exposes_relative_rotation():
    s, g = rotation(1), rotation(2)
    req = make_request((0, 0), (0, 0), g, s)
    np.testing.assert_allclose(req.R_rel @ s, g, atol=1e-14)


def test_shortest_mode_falls_back_to_a_wider_search():
    from ballplate_common.planner.shortest import SearchSettings, plan_shortest

    req = make_request(TEST2["start"], TEST2["goal"], TEST2["R"])
    p = plan_shortest(req, SearchSettings(seeds=0))           # first tier finds nothing: fallback tiers do
    assert p.inside_workspace and len(p.waypoints) > 2
    assert_exact(p, TEST2["start"], TEST2["goal"], TEST2["R"])
    with pytest.raises(PlanningError, match="no exact path"):
        plan_shortest(req, SearchSettings(seeds=0, fallback=()))   # and the paper's path leaves the square


def test_search_jacobian_matches_finite_differences():
    from ballplate_common.planner.shortest import _Problem

    req = make_request((0.01, -0.02), (0.04, 0.03), rotation(8))
    prob = _Problem(req, 4, 0.0)
    u = np.random.default_rng(3).normal(size=(2, 4, 2)) * 1.5
    u[0, 2] = [2e-3, -1e-3]                                   # a tiny roll (series branch)
    c, J = prob.residual(u)
    h = 1e-6
    for b in range(2):
        for j in range(8):
            du = np.zeros(8)
            du[j] = h
            c2, _ = prob.residual((u.reshape(2, 8) + du).reshape(2, 4, 2))
            eta = (Rotation.from_rotvec(c2[b, 2:]) * Rotation.from_rotvec(c[b, 2:]).inv()).as_rotvec() / h
            np.testing.assert_allclose(eta, J[b, 2:, j], atol=1e-6)
            np.testing.assert_allclose((c2[b, :2] - c[b, :2]) / h, J[b, :2, j], atol=1e-6)


def test_plan_to_dict_is_plain_json():
    import json

    d = plan(TEST1["start"], TEST1["goal"], TEST1["R"]).to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["waypoints"][0] == list(TEST1["start"]) and d["waypoints"][-1] == list(TEST1["goal"])
