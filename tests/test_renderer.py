"""Unit tests of the fast stereo renderer (hil_sim.renderer): geometry against the camera model, noise, robustness."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballplate_common.camera import StereoCalibration, StereoRigConfig
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.plate import plate_rotation
from hil_sim.renderer import Appearance, StereoRenderer

RHO = DEFAULT_PARAMS.rho
# flat shading: ball 250, plate 100 (every face), background 20, so coverage can be read back from the image
FLAT = Appearance(ambient=1.0, marker_radius_rad=0.0, vignetting=0.0)
BALL, PLATE, BG = 250.0, 100.0, 20.0
DARK_PLATE = Appearance(ambient=1.0, marker_radius_rad=0.0, vignetting=0.0, plate_albedo=BG)


@pytest.fixture(scope="module")
def rig() -> StereoRigConfig:
    return StereoRigConfig()


@pytest.fixture(scope="module")
def calib(rig: StereoRigConfig) -> StereoCalibration:
    return rig.build()


def plate_pose(rig: StereoRigConfig, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = plate_rotation(roll, pitch)
    T[:3, 3] = rig.look_at
    return T


def on_plate(T: np.ndarray, x: float, y: float, z: float = RHO) -> np.ndarray:
    return T[:3, :3] @ np.array([x, y, z]) + T[:3, 3]


def behind_camera(calib: StereoCalibration) -> np.ndarray:
    """A ball position no camera of the rig can see (behind both image planes)."""
    T = calib.world_from_left
    return T[:3, 3] - 1.0 * T[:3, 2]


def moments(weight: np.ndarray) -> tuple[float, float, float]:
    """Centroid (u, v) and area-equivalent radius of a coverage map."""
    w = weight.astype(np.float64)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    area = w.sum()
    return float((w * xs).sum() / area), float((w * ys).sum() / area), math.sqrt(area / math.pi)


def ball_coverage(calib: StereoCalibration, side: str, T: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Per-pixel coverage of the visible ball, read back from a flat render whose plate is background-dark."""
    dark = StereoRenderer(calib, noise_sigma=0.0, appearance=DARK_PLATE)
    return (dark.render_view(side, T, c, noise=False).astype(np.float64) - BG) / (BALL - BG)


def test_shape_dtype_contiguity(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib)
    T = plate_pose(rig)
    left, right = r.render(T, on_plate(T, 0.0, 0.0))
    for img in (left, right):
        assert img.shape == (rig.height, rig.width)
        assert img.dtype == np.uint8
        assert img.flags["C_CONTIGUOUS"]
    assert not np.shares_memory(left, right)
    again, _ = r.render(T, on_plate(T, 0.0, 0.0))
    assert not np.shares_memory(left, again)            # callers may keep frames


def test_scene_brightness_order(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """Default look: ball brighter than the plate everywhere, plate brighter than the dark background."""
    r = StereoRenderer(calib, noise_sigma=0.0)
    T = plate_pose(rig, 0.05, -0.05)
    c = on_plate(T, 0.05, -0.03)
    img = r.render_view("left", T, c, np.eye(3), noise=False).astype(float)
    u, v, rad = r.ball_image_circle("left", c)
    ys, xs = np.mgrid[: img.shape[0], : img.shape[1]]
    d = np.hypot(xs - u, ys - v)
    ball_px = img[d < rad - 1.5]
    ring = img[(d > rad + 1.5) & (d < rad + 6)]         # plate around the ball
    assert ball_px.min() > ring.max() + 20
    assert ring.min() > np.median(img[:10, :10]) + 40   # the top-left corner is background
    # shading: the ball is not flat (Lambertian), so it looks like a sphere
    assert ball_px.max() - ball_px.min() > 40


def test_plate_side_edge_visible(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """The camera is on the plate's -x side: the -x side face shows as a darker strip below the top face."""
    app = Appearance(vignetting=0.0)
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=app)
    T = plate_pose(rig)
    img = r.render_view("left", T, behind_camera(calib), noise=False)
    lam = max(0.0, -np.asarray(app.light_dir_world)[0] / np.linalg.norm(app.light_dir_world))
    side = round(app.plate_albedo * (app.ambient + (1 - app.ambient) * lam))
    top = round(app.plate_albedo * (app.ambient + (1 - app.ambient) * app.light_dir_world[2]
                                    / np.linalg.norm(app.light_dir_world)))
    # where the near edge's top and bottom lines cross the centre of pixel column 300
    h, t = DEFAULT_PARAMS.plate_half, DEFAULT_PARAMS.plate_thickness
    col_u = 300
    ys = np.linspace(-h, h, 4001)

    def edge_v(z: float) -> float:
        uv = calib.project("left", np.array([on_plate(T, -h, y, z) for y in ys]))
        order = np.argsort(uv[:, 0])
        return float(np.interp(col_u, uv[order, 0], uv[order, 1]))

    v0, v1 = edge_v(0.0), edge_v(-t)
    lo, hi = int(v0) - 6, int(math.ceil(v1)) + 6
    col = img[lo:hi, col_u].astype(float)
    assert col[0] == top and col[-1] == app.background and app.background < side < top
    # two or more pixels between top and background: a bare antialiased edge would give at most one
    assert np.sum((col > app.background + 5) & (col < top - 5)) >= 2
    # the column's intensity integral puts the side face where the camera model says, with its shade
    want = (v0 - (lo - 0.5)) * (top - app.background) + (v1 - v0) * (side - app.background)
    assert (col - app.background).sum() == pytest.approx(want, abs=2.0)


def test_ball_where_camera_projects(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = plate_pose(rig, 0.08, -0.12)
    for x, y in [(0.0, 0.0), (0.12, -0.1), (-0.15, 0.15)]:
        c = on_plate(T, x, y)
        for side in ("left", "right"):
            cov = ball_coverage(calib, side, T, c)
            u, v, rad = moments(cov)
            cu, cv, crad = r.ball_image_circle(side, c)
            pu, pv = calib.project(side, c)[0]
            # rendered coverage vs the exact ellipse: sub-pixel, far below the vision's needs
            assert abs(u - cu) < 0.03 and abs(v - cv) < 0.03 and abs(rad - crad) < 0.03
            # the ellipse centre is near (not at) the projected sphere centre
            assert math.hypot(u - pu, v - pv) < 1.0
            # pinhole size: radius ~ f rho / depth (more off-axis)
            depth = (np.linalg.inv(calib.world_from_left if side == "left" else calib.world_from_right)
                     @ np.r_[c, 1.0])[2]
            assert 1.0 < crad / (calib.left.fy * RHO / depth) < 1.06


def test_ellipse_is_exact_for_off_axis_sphere(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """Sampled limb points (tangent rays) of the sphere lie on the returned ellipse."""
    r = StereoRenderer(calib, noise_sigma=0.0)
    T = plate_pose(rig)
    c = on_plate(T, 0.17, 0.17)
    u, v, a, b, ang = r.ball_image_ellipse("left", c)
    assert a > b
    cam = calib.world_from_left[:3, 3]
    axis = (c - cam) / np.linalg.norm(c - cam)
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    dist = np.linalg.norm(c - cam)
    half = math.asin(RHO / dist)
    phis = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rays = [math.cos(half) * axis + math.sin(half) * (math.cos(p) * e1 + math.sin(p) * e2) for p in phis]
    pts = calib.project("left", cam + np.array(rays))
    ca, sa = math.cos(ang), math.sin(ang)
    du, dv = pts[:, 0] - u, pts[:, 1] - v
    q = (ca * du + sa * dv) ** 2 / a**2 + (-sa * du + ca * dv) ** 2 / b**2
    np.testing.assert_allclose(q, 1.0, atol=1e-6)
    # closed form: with theta the angle off the optical axis and alpha the sphere's angular radius,
    # b = f sin(alpha) / sqrt(cos^2 theta - sin^2 alpha), a = b cos(alpha) / sqrt(cos^2 theta - sin^2 alpha),
    # the major axis pointing away from the principal point
    C = (np.linalg.inv(calib.world_from_left) @ np.r_[c, 1.0])[:3]
    cos_t, sin_a = C[2] / dist, RHO / dist
    k = math.sqrt(cos_t**2 - sin_a**2)
    assert b == pytest.approx(calib.left.fx * sin_a / k, rel=1e-9)
    assert a == pytest.approx(calib.left.fx * sin_a * math.cos(half) / k**2, rel=1e-9)
    radial = np.array([u - calib.left.cx, v - calib.left.cy]) / math.hypot(u - calib.left.cx, v - calib.left.cy)
    assert abs(radial[0] * sa - radial[1] * ca) < 1e-6


def test_plate_silhouette_matches_projection(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """Antialiased plate coverage has the area and centroid of the projected box's convex hull."""
    import cv2

    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    h, t = DEFAULT_PARAMS.plate_half, DEFAULT_PARAMS.plate_thickness
    for roll, pitch in [(0.0, 0.0), (0.2, -0.3)]:
        T = plate_pose(rig, roll, pitch)
        img = r.render_view("right", T, behind_camera(calib), noise=False).astype(float)
        cov = (img - BG) / (PLATE - BG)
        assert cov.min() >= -1e-9 and cov.max() <= 1 + 1e-9
        corners = np.array([on_plate(T, sx * h, sy * h, z) for sx in (-1, 1) for sy in (-1, 1) for z in (0, -t)])
        hull = cv2.convexHull(calib.project("right", corners).astype(np.float32))
        m = cv2.moments(hull)
        u, v, rad = moments(cov)
        assert math.pi * rad**2 == pytest.approx(m["m00"], rel=2e-3)
        assert abs(u - m["m10"] / m["m00"]) < 0.05 and abs(v - m["m01"] / m["m00"]) < 0.05


def test_ball_edge_is_antialiased(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = plate_pose(rig)
    c = on_plate(T, 0.02, 0.01)
    cov = ball_coverage(calib, "left", T, c)
    _, _, rad = r.ball_image_circle("left", c)
    partial = int(np.sum((cov > 0.02) & (cov < 0.98)))
    assert partial > 0.8 * 2 * math.pi * rad          # a ring of fractional pixels along the whole limb


def test_subpixel_motion(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """A ball moved by 1 mm (about 1 px) moves its rendered centroid by what the camera model predicts."""
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = plate_pose(rig)
    prev = None
    for i in range(6):
        c = on_plate(T, 0.03 + 0.001 * i, -0.02 + 0.0004 * i)
        got = np.array(moments(ball_coverage(calib, "left", T, c))[:2])
        want = np.array(r.ball_image_circle("left", c)[:2])
        if prev is not None:
            np.testing.assert_allclose(got - prev[0], want - prev[1], atol=0.02)
        prev = (got, want)


def test_ball_motion_with_noise_and_default_look(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """On realistic (noisy, shaded, vignetted) images a bright-blob centroid tracks the ball and shows disparity."""
    r = StereoRenderer(calib, seed=3)
    T = plate_pose(rig, -0.05, 0.1)
    prev: dict[str, np.ndarray] = {}
    for x in (-0.1, -0.05, 0.0, 0.05, 0.1):
        c = on_plate(T, x, 0.04)
        left, right = r.render(T, c)
        for side, img in (("left", left), ("right", right)):
            cu, cv, crad = r.ball_image_circle(side, c)
            win = img[int(cv - 2 * crad): int(cv + 2 * crad), int(cu - 2 * crad): int(cu + 2 * crad)]
            mask = (win > 125).astype(float)             # the ball is brighter than the plate everywhere
            mu, mv, mrad = moments(mask)
            got = np.array([mu + int(cu - 2 * crad), mv + int(cv - 2 * crad)])
            assert np.hypot(*(got - [cu, cv])) < 0.6 and abs(mrad - crad) < 0.6
            if side in prev:
                assert got[1] < prev[side][1] - 5          # +x along the plate is away: up in the image
            prev[side] = got
        assert prev["left"][0] - prev["right"][0] > 50      # positive disparity of ~f b / z


def test_determinism_and_noise_seeds(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    T = plate_pose(rig)
    c = on_plate(T, 0.0, 0.05)
    a, b, other = StereoRenderer(calib, seed=7), StereoRenderer(calib, seed=7), StereoRenderer(calib, seed=8)
    frames_a = [a.render(T, c) for _ in range(3)]
    frames_b = [b.render(T, c) for _ in range(3)]
    for (la, ra), (lb, rb) in zip(frames_a, frames_b):
        assert np.array_equal(la, lb) and np.array_equal(ra, rb)
    lo, ro = other.render(T, c)
    assert not np.array_equal(frames_a[0][0], lo) and not np.array_equal(frames_a[0][1], ro)
    # successive frames and the two cameras get different noise
    assert not np.array_equal(frames_a[0][0], frames_a[1][0])
    clean_l = a.render_view("left", T, c, noise=False)
    clean_r = a.render_view("right", T, c, noise=False)
    nl = frames_a[0][0].astype(int) - clean_l
    nr = frames_a[0][1].astype(int) - clean_r
    assert abs(np.corrcoef(nl.ravel(), nr.ravel())[0, 1]) < 0.02
    assert abs(np.corrcoef(nl.ravel(), (frames_a[1][0].astype(int) - clean_l).ravel())[0, 1]) < 0.02


@pytest.mark.parametrize("sigma", [2.0, 5.0])
def test_noise_statistics(calib: StereoCalibration, rig: StereoRigConfig, sigma: float) -> None:
    r = StereoRenderer(calib, noise_sigma=sigma, seed=11)
    T = plate_pose(rig)
    c = on_plate(T, 0.12, 0.12)
    u, v = calib.project("left", on_plate(T, -0.1, -0.1, 0.0))[0].astype(int)
    region = np.s_[v - 40: v + 40, u - 60: u + 60]     # flat plate top, away from the ball
    clean = r.render_view("left", T, c, noise=False).astype(int)
    assert np.ptp(clean[region]) <= 4                   # flat up to vignetting
    stds, means = [], []
    for _ in range(4):
        diff = r.render_view("left", T, c).astype(int)[region] - clean[region]
        stds.append(diff.std())
        means.append(diff.mean())
    # integer rounding adds 1/12 to the variance
    assert np.mean(stds) == pytest.approx(math.sqrt(sigma**2 + 1 / 12), rel=0.05)
    assert abs(np.mean(means)) < 0.1 * sigma


def test_no_noise(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib, noise_sigma=0.0)
    T = plate_pose(rig)
    c = on_plate(T, 0.0, 0.0)
    left, _ = r.render(T, c)
    assert np.array_equal(left, r.render_view("left", T, c, noise=False))
    with pytest.raises(ValueError):
        StereoRenderer(calib, noise_sigma=-1.0)


def test_vignetting_darkens_corners(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    T = plate_pose(rig)
    img = StereoRenderer(calib, noise_sigma=0.0).render_view("left", T, behind_camera(calib), noise=False)
    flat = StereoRenderer(calib, noise_sigma=0.0, appearance=Appearance(vignetting=0.0)).render_view(
        "left", T, behind_camera(calib), noise=False)
    assert np.all(img <= flat)
    assert int(img[240, 320]) == int(flat[240, 320])
    # the plate's near corner region is darker than the same pixel without vignetting
    assert int(img[400, 200]) < int(flat[400, 200])


def test_ball_markers_follow_rotation(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib, noise_sigma=0.0)
    T = plate_pose(rig)
    c = on_plate(T, 0.0, 0.0)
    plain = r.render_view("left", T, c, None, noise=False)
    a = r.render_view("left", T, c, np.eye(3), noise=False)
    b = r.render_view("left", T, c, Rotation.from_rotvec([0.0, 0.6, 0.0]).as_matrix(), noise=False)
    u, v, rad = r.ball_image_circle("left", c)
    ys, xs = np.mgrid[: plain.shape[0], : plain.shape[1]]
    outside = np.hypot(xs - u, ys - v) > rad + 1.5
    for img in (a, b):
        assert np.array_equal(img[outside], plain[outside])   # the silhouette does not change
        assert np.sum(img < plain) > 20                       # dark dots on the ball
    assert not np.array_equal(a, b)
    # no dots when disabled
    off = StereoRenderer(calib, noise_sigma=0.0, appearance=Appearance(marker_radius_rad=0.0))
    assert np.array_equal(off.render_view("left", T, c, np.eye(3), noise=False), plain)


def test_ball_partly_and_fully_out_of_view(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = plate_pose(rig)
    empty = r.render_view("left", T, behind_camera(calib), noise=False)
    # find a point whose image straddles the left border of the left image
    cam = calib.world_from_left
    ray = np.linalg.inv(calib.left.K) @ np.array([0.0, 240.0, 1.0])
    c_edge = cam[:3, :3] @ (0.7 * ray / ray[2]) + cam[:3, 3]
    u, _, rad = r.ball_image_circle("left", c_edge)
    assert abs(u) < 1.0
    img = r.render_view("left", T, c_edge, noise=False)
    cov = ball_coverage(calib, "left", T, c_edge)
    assert 0.35 < cov.sum() / (math.pi * rad**2) < 0.65          # about half the disc is in the image
    assert not np.array_equal(img, empty)
    # far outside the field of view, behind the camera, and the camera inside the ball: nothing drawn, no error
    far = cam[:3, :3] @ np.array([5.0, 0.0, 1.0]) + cam[:3, 3]
    for c in (far, behind_camera(calib), cam[:3, 3] + np.array([0.01, 0.0, 0.0])):
        assert np.array_equal(r.render_view("left", T, c, noise=False), empty)
    # a ball crossing the camera plane (partly behind the camera) is drawn pixel by pixel without error
    c_cross = cam[:3, :3] @ np.array([0.03, 0.0, 0.03]) + cam[:3, 3]
    assert all(np.isnan(r.ball_image_circle("left", c_cross)))
    crossing = r.render_view("left", T, c_cross, noise=False)
    assert crossing.shape == empty.shape and not np.array_equal(crossing, empty)


def visible_fraction(calib: StereoCalibration, side: str, T: np.ndarray, c: np.ndarray) -> float:
    """Rendered ball area with the plate present over the same with the plate moved out of sight."""
    T_away = T.copy()
    T_away[:3, 3] = behind_camera(calib) - 5.0 * calib.world_from_left[:3, 2]
    return float(ball_coverage(calib, side, T, c).sum() / ball_coverage(calib, side, T_away, c).sum())


def test_falling_ball_occlusion(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    """A ball under the plate is hidden; one falling past the far edge is partly hidden by the plate."""
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = plate_pose(rig, 0.0, 0.1)
    empty = r.render_view("left", T, behind_camera(calib), noise=False)
    under = on_plate(T, 0.0, 0.0, -0.1)
    assert np.array_equal(r.render_view("left", T, under, noise=False), empty)
    h = DEFAULT_PARAMS.plate_half
    # beyond the far (+x) edge and below the plate: the plate's edge hides the ball's lower part
    assert 0.2 < visible_fraction(calib, "left", T, on_plate(T, h + RHO + 0.002, 0.0, -0.03)) < 0.9
    # beside the near (-x) edge, level with the plate: in front of it, fully visible
    assert visible_fraction(calib, "left", T, on_plate(T, -h - RHO - 0.002, 0.0, 0.0)) == pytest.approx(
        1.0, abs=1e-3)


def test_argument_errors(calib: StereoCalibration, rig: StereoRigConfig) -> None:
    r = StereoRenderer(calib)
    T = plate_pose(rig)
    with pytest.raises(ValueError):
        r.render_view("middle", T, on_plate(T, 0, 0))
    with pytest.raises(ValueError):
        r.render(T[:3], on_plate(T, 0, 0))
    with pytest.raises(ValueError):
        r.ball_image_circle("centre", on_plate(T, 0, 0))
    with pytest.raises(ValueError):
        r.render(T, on_plate(T, 0, 0), np.eye(4))
