"""Vision chain: Hough detection, moving-edge tracking, triangulation / plate constraint, full pipeline.

Unit tests of the tracker draw an exact (supersampled) sphere silhouette; the scene tests use the HIL
renderer (plate + shaded ball with markers, sensor noise), the image source the pipeline runs on.
"""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballplate_common.camera import CameraIntrinsics, StereoRigConfig
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.plate import plate_rotation
from ballplate_common.vision import (Circle, CircleTracker, HoughConfig, HoughDetector, SphereView,
                                     StereoBallTracker, TrackerConfig, VisionConfig, plate_constrained,
                                     plate_view_bounds, sphere_view, to_plate, triangulate, triangulate_views)
from ballplate_common.vision.stereo import normalized_to_pixels, pixels_to_normalized
from hil_sim.renderer import StereoRenderer

RHO = DEFAULT_PARAMS.rho
CALIB = StereoRigConfig().build()
INTR = CameraIntrinsics.from_fov(640, 480, 40.0)
SIDES = ("left", "right")


def plate_pose(roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = plate_rotation(roll, pitch)
    T[:3, 3] = StereoRigConfig().look_at
    return T


def ball_world(T_wp: np.ndarray, xy) -> np.ndarray:
    return T_wp[:3, :3] @ np.array([xy[0], xy[1], RHO]) + T_wp[:3, 3]


def draw_sphere(intr: CameraIntrinsics, center_cam, rho: float = RHO, fg: float = 200.0, bg: float = 110.0,
                noise: float = 2.0, seed: int = 0, ss: int = 6) -> np.ndarray:
    """Exact perspective silhouette of a sphere (supersampled coverage) on a flat background, with noise."""
    img = np.full((intr.height, intr.width), bg)
    c = np.asarray(center_cam, float)
    d = np.linalg.norm(c)
    cu, cos_a = c / d, math.sqrt(1.0 - (rho / d) ** 2)
    u0, v0 = intr.fx * c[0] / c[2] + intr.cx, intr.fy * c[1] / c[2] + intr.cy
    R = 1.6 * intr.fx * rho / math.sqrt(d * d - rho * rho) + 4
    x0, x1 = int(max(0, u0 - R)), int(min(intr.width, u0 + R + 1))
    y0, y1 = int(max(0, v0 - R)), int(min(intr.height, v0 + R + 1))
    o = (np.arange(ss) + 0.5) / ss - 0.5
    U, V = np.meshgrid((np.arange(x0, x1)[:, None] + o).ravel(), (np.arange(y0, y1)[:, None] + o).ravel())
    X, Y = (U - intr.cx) / intr.fx, (V - intr.cy) / intr.fy
    inside = (X * cu[0] + Y * cu[1] + cu[2]) / np.sqrt(X * X + Y * Y + 1) >= cos_a
    cov = inside.astype(float).reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3))
    img[y0:y1, x0:x1] = bg + cov * (fg - bg)
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def paper_test1_path(dt: float = 0.02, a_max: float = 0.8) -> np.ndarray:
    """The paper's Test 1 path (plate frame) sampled every dt, stopping at each corner (q1 is on the line
    q0-q2, so the ball does not stop there), with a (1 - cos) time law peaking at a_max."""
    pts = np.array([(0.08015, -0.04703), (0.0801, 0.1179), (-0.1163, 0.0191), (0.08, -0.08)])
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        L = float(np.linalg.norm(b - a))
        T = math.pi * math.sqrt(L / (2.0 * a_max))
        tau = np.arange(1, int(math.ceil(T / dt)) + 1) * dt / T
        s = 0.5 * (1.0 - np.cos(math.pi * np.minimum(tau, 1.0)))
        out.extend(a + (b - a) * si for si in s)
    return np.array(out)


# ------------------------------------------------------------------------------------------------ geometry
def test_sphere_view_projects_the_centre_and_ellipse_centre_is_offset():
    """Off-axis, the silhouette's ellipse centre is not the centre's projection: this is the bias the cone
    model removes (0.3-0.8 px at the plate's corners; triangulating ellipse centres costs ~2 mm)."""
    ren = StereoRenderer(CALIB, noise_sigma=0.0)
    T = plate_pose()
    c = ball_world(T, (-0.165, -0.165))
    view = sphere_view(CALIB, "left", c, RHO)
    np.testing.assert_allclose(view.center_px(CALIB.left), CALIB.project("left", c)[0], atol=1e-9)
    u, v, a, b, _ = ren.ball_image_ellipse("left", c)
    offset = np.hypot(u - view.to_circle(CALIB.left).u, v - view.to_circle(CALIB.left).v)
    assert offset > 0.6
    assert math.isclose(view.distance(RHO), np.linalg.norm(np.linalg.inv(CALIB.world_from_left)[:3] @ np.r_[c, 1]),
                        rel_tol=1e-12)


def test_distortion_round_trip():
    intr = CameraIntrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, (-0.2, 0.05, 0.001, -0.001, 0.0))
    px = np.array([[10.0, 20.0], [320.0, 240.0], [600.0, 400.0]])
    np.testing.assert_allclose(normalized_to_pixels(intr, pixels_to_normalized(intr, px)), px, atol=1e-3)


def test_radius_range_brackets_the_rendered_ball():
    ren = StereoRenderer(CALIB, noise_sigma=0.0)
    det = HoughDetector(CALIB.left, RHO)
    for roll, pitch in [(0.0, 0.0), (0.1, -0.1), (-0.12, 0.08)]:
        T = plate_pose(roll, pitch)
        for side in SIDES:
            b = plate_view_bounds(CALIB, side, T, RHO, DEFAULT_PARAMS.plate_half)
            lo, hi = det.radius_range(b.d_min, b.d_max, b.max_off_axis)
            for xy in [(-0.165, -0.165), (0.165, 0.165), (0.0, 0.0), (0.165, -0.165)]:
                c = ball_world(T, xy)
                u, v, a, bb, _ = ren.ball_image_ellipse(side, c)
                assert lo < bb <= a < hi
                x0, y0, x1, y1 = b.roi
                assert x0 <= u - a and u + a < x1 and y0 <= v - a and v + a < y1


# ------------------------------------------------------------------------------------------------ Hough
@pytest.mark.parametrize("method", ["gradient", "alt"])
def test_hough_finds_the_ball_on_rendered_images(method):
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=3)
    rng = np.random.default_rng(1)
    cfg = HoughConfig(method=method)
    dets = {s: HoughDetector(CALIB.left if s == "left" else CALIB.right, RHO, cfg) for s in SIDES}
    for _ in range(12):
        T = plate_pose(*rng.uniform(-0.08, 0.08, 2))
        c = ball_world(T, rng.uniform(-0.16, 0.16, 2))
        images = dict(zip(SIDES, ren.render(T, c, np.eye(3))))
        for s in SIDES:
            b = plate_view_bounds(CALIB, s, T, RHO, DEFAULT_PARAMS.plate_half)
            found = dets[s].detect(images[s], dets[s].radius_range(b.d_min, b.d_max, b.max_off_axis), b.roi)
            assert found, "no circle"
            u, v, r = ren.ball_image_circle(s, c)
            best = found[0]
            assert math.hypot(best.circle.u - u, best.circle.v - v) < 2.5
            assert abs(best.circle.r - r) < 0.15 * r
            assert best.score > 0.8


def test_hough_reports_nothing_without_a_ball():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=4)
    T = plate_pose(0.05, -0.03)
    left, _ = ren.render(T, np.array([5.0, 5.0, -5.0]))      # ball far out of view
    det = HoughDetector(CALIB.left, RHO)
    b = plate_view_bounds(CALIB, "left", T, RHO, DEFAULT_PARAMS.plate_half)
    assert det.detect(left, det.radius_range(b.d_min, b.d_max, b.max_off_axis), b.roi) == []


# ------------------------------------------------------------------------------------------------ tracker
@pytest.mark.parametrize("center", [(0.0, 0.0, 0.75), (0.2, 0.15, 0.7), (-0.25, 0.1, 0.75)])
def test_tracker_converges_from_an_offset_guess(center):
    img = draw_sphere(INTR, center, seed=2)
    truth = SphereView.from_point(np.array(center), RHO).to_circle(INTR)
    guess = SphereView.from_circle(INTR, Circle(truth.u + 3.0, truth.v - 2.5, truth.r * 1.08))
    res = CircleTracker(INTR).track(img, guess)
    assert res.ok
    assert math.hypot(res.circle.u - truth.u, res.circle.v - truth.v) < 0.05
    assert abs(res.circle.r - truth.r) < 0.1
    assert res.inlier_ratio > 0.9 and res.residual_px < 0.2


def test_cone_fit_has_no_ellipse_centre_bias_where_a_circle_fit_has():
    center = np.array([0.22, 0.16, 0.7])
    img = draw_sphere(INTR, center, seed=5)
    truth = SphereView.from_point(center, RHO).to_circle(INTR)
    res = CircleTracker(INTR).track(img, SphereView.from_point(center * 1.01, RHO))
    pts = res.edge_points[res.inliers].astype(np.float32)
    (ex, ey), _, _ = cv2.fitEllipse(pts)
    assert math.hypot(ex - truth.u, ey - truth.v) > 0.4          # a 2-D conic/circle centre is biased
    assert math.hypot(res.circle.u - truth.u, res.circle.v - truth.v) < 0.05


def test_tracker_is_robust_to_occlusion_and_clutter():
    center = np.array([0.05, -0.04, 0.72])
    img = draw_sphere(INTR, center, seed=6)
    truth = SphereView.from_point(center, RHO).to_circle(INTR)
    # a dark occluder over a fifth of the ball, and bright clutter strokes right outside its rim
    cv2.circle(img, (int(truth.u + 0.9 * truth.r), int(truth.v + 0.4 * truth.r)), int(0.45 * truth.r), 60, -1,
               cv2.LINE_AA)
    for k in range(3):
        a = 2.3 + 0.5 * k
        p = (truth.u + (truth.r + 3.0) * math.cos(a), truth.v + (truth.r + 3.0) * math.sin(a))
        cv2.line(img, (int(p[0] - 6), int(p[1] - 6)), (int(p[0] + 6), int(p[1] + 6)), 230, 2, cv2.LINE_AA)
    guess = SphereView.from_circle(INTR, Circle(truth.u - 1.5, truth.v + 1.0, truth.r))
    robust = CircleTracker(INTR).track(img, guess)
    assert robust.ok
    assert math.hypot(robust.circle.u - truth.u, robust.circle.v - truth.v) < 0.15
    assert 0.5 <= robust.inlier_ratio < 0.95                   # the occluded / cluttered points were rejected
    # the same edges with a Tukey constant so wide nothing is rejected: plain least squares, biased
    plain = CircleTracker(INTR, TrackerConfig(tukey_c=1e6, max_residual_px=100.0)).track(img, guess)
    assert math.hypot(plain.circle.u - truth.u, plain.circle.v - truth.v) > 0.3


def test_tracker_reports_a_lost_track():
    img = draw_sphere(INTR, (0.0, 0.0, 0.75), seed=7)
    elsewhere = SphereView.from_point(np.array([0.15, 0.1, 0.75]), RHO)   # ~130 px away: only background
    res = CircleTracker(INTR).track(img, elsewhere)
    assert not res.ok


# ------------------------------------------------------------------------------------------------ stereo
def test_triangulation_of_exact_centres_and_the_plate_constraint():
    T = plate_pose(0.04, -0.06)
    p_true = np.array([0.1, -0.07, RHO])
    c = ball_world(T, p_true[:2])
    uv = {s: CALIB.project(s, c)[0] for s in SIDES}
    np.testing.assert_allclose(triangulate(CALIB, uv["left"], uv["right"]), c, atol=1e-9)
    views = {s: sphere_view(CALIB, s, c, RHO) for s in SIDES}
    np.testing.assert_allclose(to_plate(T, triangulate_views(CALIB, views["left"], views["right"])), p_true,
                               atol=1e-9)
    # one view: the ray / plane intersection is exact
    fit = plate_constrained(CALIB, T, RHO, {"right": views["right"]})
    np.testing.assert_allclose(fit.position_plate, p_true, atol=1e-9)
    # 0.3 px of disparity error: several mm of depth raw, a fraction of a mm on the plane
    bumped = {"left": SphereView(views["left"].direction, views["left"].half_angle),
              "right": SphereView.from_circle(CALIB.right, Circle(uv["right"][0] + 0.3, uv["right"][1], 30.0))}
    raw = to_plate(T, triangulate_views(CALIB, bumped["left"], bumped["right"]))
    con = plate_constrained(CALIB, T, RHO, bumped).position_plate
    assert np.linalg.norm(raw - p_true) > 2.0e-3
    assert np.linalg.norm(con - p_true) < 0.5e-3


def test_triangulation_from_rendered_images_meets_the_figures():
    """FACTS: raw triangulation of Hough centres gave 5-9 mm; sub-pixel cone fits give well under 1 mm raw,
    and the plate constraint brings it lower still."""
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=8)
    rng = np.random.default_rng(2)
    trackers = {s: CircleTracker(CALIB.left if s == "left" else CALIB.right) for s in SIDES}
    raw_err, con_err = [], []
    for _ in range(10):
        T = plate_pose(*rng.uniform(-0.08, 0.08, 2))
        xy = rng.uniform(-0.15, 0.15, 2)
        c = ball_world(T, xy)
        images = dict(zip(SIDES, ren.render(T, c, Rotation.random(random_state=rng.integers(1 << 30)).as_matrix())))
        # start from the Hough-like circle of the renderer, 1.5 px off
        views = {}
        for s in SIDES:
            u, v, r = ren.ball_image_circle(s, c)
            intr = CALIB.left if s == "left" else CALIB.right
            res = trackers[s].track(images[s], SphereView.from_circle(intr, Circle(u + 1.5, v - 1.0, r)))
            assert res.ok
            views[s] = res.view
        raw_err.append(np.linalg.norm(to_plate(T, triangulate_views(CALIB, views["left"], views["right"]))
                                      - np.r_[xy, RHO]))
        con_err.append(np.linalg.norm(plate_constrained(CALIB, T, RHO, views).position_plate - np.r_[xy, RHO]))
    assert max(raw_err) < 1.0e-3
    assert max(con_err) < 0.5e-3


# ------------------------------------------------------------------------------------------------ pipeline
def run_path(tracker: StereoBallTracker, ren: StereoRenderer, path: np.ndarray, dt: float = 0.02,
             t0: float = 0.0, tilt: float = 0.06):
    """Feed a rolling ball along ``path`` on a tilting plate; yields (truth xy, measurement) per frame."""
    R_body = np.eye(3)
    for k, xy in enumerate(path):
        t = t0 + k * dt
        T = plate_pose(tilt * math.sin(2 * math.pi * 0.3 * t), tilt * math.cos(2 * math.pi * 0.2 * t))
        if k > 0:
            d = path[k] - path[k - 1]
            L = float(np.linalg.norm(d))
            if L > 0:
                R_body = Rotation.from_rotvec(np.cross([0, 0, 1], np.r_[d / L, 0]) * L / RHO).as_matrix() @ R_body
        c = ball_world(T, xy)
        left, right = ren.render(T, c, T[:3, :3] @ R_body)
        yield xy, tracker.process(left, right, T, t)


def test_pipeline_rms_along_test_1_trajectory():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=11)
    trk = StereoBallTracker(CALIB)
    errs, filt = [], []
    for k, (xy, m) in enumerate(run_path(trk, ren, paper_test1_path())):
        assert m is not None and m.tracking
        assert m.reinitialized == (k == 0)
        errs.append(np.linalg.norm(m.position[:2] - xy))
        assert m.position[2] == pytest.approx(RHO)
        if k > 10:
            filt.append(np.linalg.norm(m.filtered_position - xy))
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms < 3.0e-3                       # issue #4
    assert rms < 0.5e-3                       # what the exact silhouette model actually reaches
    assert trk.detections == 2 and trk.reinitializations == 0
    assert max(filt) < 3.0e-3


def test_pipeline_without_the_plate_constraint_triangulates():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=16)
    trk = StereoBallTracker(CALIB, config=VisionConfig(use_plate_constraint=False))
    errs = []
    for xy, m in run_path(trk, ren, paper_test1_path()[::4]):
        assert m is not None and m.tracking
        np.testing.assert_array_equal(m.position, m.triangulated)
        errs.append(np.linalg.norm(m.position - np.r_[xy, RHO]))
    assert np.sqrt(np.mean(np.square(errs))) < 1.0e-3


def test_pipeline_reinitializes_after_losing_the_ball():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=12)
    trk = StereoBallTracker(CALIB)
    path = np.array([(0.0, 0.0)] * 5 + [(0.1, 0.08)] * 5)     # a jump of 13 cm the tracker cannot follow
    out = list(run_path(trk, ren, path, tilt=0.0))
    jump = out[5][1]
    assert jump is not None and jump.reinitialized and jump.tracking
    assert np.linalg.norm(jump.position[:2] - path[5]) < 1e-3
    assert trk.reinitializations == 2                           # one per image
    assert all(m is not None and not m.reinitialized for _, m in out[6:])
    assert np.linalg.norm(out[-1][1].position[:2] - path[-1]) < 1e-3


def test_pipeline_survives_one_image_losing_the_ball():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=13)
    trk = StereoBallTracker(CALIB)
    T = plate_pose(0.03, -0.02)
    path = np.column_stack((np.linspace(-0.05, 0.05, 20), np.linspace(0.02, -0.03, 20)))
    for k, xy in enumerate(path):
        c = ball_world(T, xy)
        left, right = ren.render(T, c, np.eye(3))
        occluded = 5 <= k < 10
        if occluded:   # something dark in front of the ball in the right image only
            u, v, r = ren.ball_image_circle("right", c)
            cv2.circle(right, (int(u), int(v)), int(r + 6), 10, -1)
        m = trk.process(left, right, T, 0.02 * k)
        assert m is not None
        assert m.tracking == (not occluded)
        assert (m.circles["right"] is None) == occluded
        assert np.linalg.norm(m.position[:2] - xy) < (1.0e-3 if occluded else 0.5e-3)   # one view + plate
        assert not m.reinitialized or k == 0
    # after the occlusion the right image is re-seeded from the 3-D prediction: no Hough needed
    assert trk.reinitializations == 0 and trk.detections == 2


def test_pipeline_without_ball_returns_none_and_coasts():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=14)
    trk = StereoBallTracker(CALIB)
    T = plate_pose()
    for k in range(3):
        left, right = ren.render(T, ball_world(T, (0.01 * k, 0.0)), np.eye(3))
        assert trk.process(left, right, T, 0.02 * k) is not None
    left, right = ren.render(T, np.array([5.0, 5.0, -5.0]))
    assert trk.process(left, right, T, 0.06) is None
    assert trk.filter.coasting_for == pytest.approx(0.02)
    assert trk.lost_frames == 1


def test_pipeline_state_round_trips():
    ren = StereoRenderer(CALIB, noise_sigma=2.0, seed=15)
    path = paper_test1_path()[:30]
    a = StereoBallTracker(CALIB)
    frames = []
    T = plate_pose(0.02, 0.01)
    for xy in path:
        frames.append(ren.render(T, ball_world(T, xy), np.eye(3)))
    for k in range(15):
        a.process(*frames[k], T, 0.02 * k)
    b = StereoBallTracker.from_dict(CALIB, json.loads(json.dumps(a.to_dict())))
    assert b.to_dict() == a.to_dict()
    for k in range(15, 30):
        ma, mb = a.process(*frames[k], T, 0.02 * k), b.process(*frames[k], T, 0.02 * k)
        assert ma is not None and mb is not None
        np.testing.assert_array_equal(ma.position, mb.position)
        np.testing.assert_array_equal(ma.filtered_position, mb.filtered_position)
    assert b.detections == a.detections == 2


def test_vision_config_from_dict_rejects_unknown_keys():
    cfg = VisionConfig.from_dict({"tracker": {"n_points": 48}, "max_reprojection_px": 3.0})
    assert cfg.tracker.n_points == 48 and cfg.max_reprojection_px == 3.0
    assert VisionConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        VisionConfig.from_dict({"tracker": {"n_pionts": 48}})
