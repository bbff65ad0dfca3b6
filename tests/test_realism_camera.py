"""The true world's camera and image imperfections (issue #12, camera.* and image.* keys): each key makes what
the simulated head delivers differ from the nominal world by the amount set, and the ideal profile changes nothing.

Geometry keys are checked the way the services see them: the ball rendered by the TRUE head is triangulated by
the project's own vision with the NOMINAL calibration (as tests/test_vision.py does). Link keys are checked in
lockstep, in simulated time.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballplate_common.plate import plate_rotation
from ballplate_common.realism import Realism, rig_error, true_stereo_calibration, unit_vector
from ballplate_common.station import DEFAULT_STATION
from ballplate_common.vision import Circle, CircleTracker, SphereView, to_plate, triangulate, triangulate_views
from hil_sim.image_link import ImageLink
from hil_sim.renderer import Appearance, StereoRenderer
from hil_sim.process.config import RobotProcessConfig
from hil_sim.process.io import LoopIO
from hil_sim.process.loop import RobotLoop

NOM = DEFAULT_STATION.stereo_rig().build()
PARAMS = DEFAULT_STATION.params
RHO = PARAMS.rho
SIDES = ("left", "right")
SEED = 5


def values(**keys: float) -> dict[str, float]:
    """Ideal values with ``keys`` set (``camera_rig_offset_mm`` -> ``camera.rig_offset_mm``)."""
    v = Realism().values
    for k, x in keys.items():
        name = k.replace("_", ".", 1)
        assert name in v, name
        v[name] = x
    return v


def plate_pose(roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = plate_rotation(roll, pitch)
    T[:3, 3] = DEFAULT_STATION.plate_center
    return T


def ball_world(T: np.ndarray, xy) -> np.ndarray:
    return T[:3, :3] @ np.array([xy[0], xy[1], RHO]) + T[:3, 3]


def believed(true_calib, T: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The ball (plate frame) the vision finds with the nominal calibration in images of the true head."""
    ren = StereoRenderer(true_calib, PARAMS, noise_sigma=2.0, seed=3)
    images = dict(zip(SIDES, ren.render(T, c, np.eye(3))))
    views = {}
    for s in SIDES:
        intr = NOM.left if s == "left" else NOM.right
        u, v, r = ren.ball_image_circle(s, c)
        res = CircleTracker(intr).track(images[s], SphereView.from_circle(intr, Circle(u + 1.0, v - 1.0, r)))
        assert res.ok
        views[s] = res.view
    return to_plate(T, triangulate_views(NOM, views["left"], views["right"]))


def predicted(true_calib, T: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Geometry alone: the nominal calibration triangulating the true head's projections of the centre."""
    return to_plate(T, triangulate(NOM, true_calib.project("left", c)[0], true_calib.project("right", c)[0]))


SCENES = [(plate_pose(0.03, -0.05), (0.08, -0.05)), (plate_pose(-0.04, 0.02), (-0.11, 0.09))]


# ------------------------------------------------------------------------------------------- camera geometry
def test_ideal_values_leave_the_calibration_nominal():
    assert true_stereo_calibration(NOM, Realism().values, SEED) is NOM
    assert true_stereo_calibration(NOM, {}, SEED) is NOM


@pytest.mark.parametrize("T, xy", SCENES)
def test_rig_offset_moves_the_triangulated_ball_by_the_offset(T, xy):
    """2 mm of rig offset: the nominal calibration sees the ball 2 mm away, opposite to the offset."""
    true = true_stereo_calibration(NOM, values(camera_rig_offset_mm=2.0), SEED)
    for s in SIDES:   # both cameras moved rigidly by 2 mm, orientation untouched
        T_n, T_t = (NOM.world_from_left, true.world_from_left) if s == "left" else \
            (NOM.world_from_right, true.world_from_right)
        np.testing.assert_allclose(np.linalg.norm(T_t[:3, 3] - T_n[:3, 3]), 2e-3, rtol=1e-12)
        np.testing.assert_allclose(T_t[:3, :3], T_n[:3, :3], atol=1e-15)
    c = ball_world(T, xy)
    d = believed(true, T, c) - believed(NOM, T, c)      # the move (the vision's own sub-mm error cancels)
    assert abs(np.linalg.norm(d) - 2e-3) < 0.3e-3
    expected = T[:3, :3].T @ (-2e-3 * unit_vector(SEED, "camera.rig_offset"))    # in the plate frame
    assert np.linalg.norm(d - expected) < 0.3e-3


@pytest.mark.parametrize("T, xy", SCENES)
def test_rig_rotation_moves_the_ball_as_the_rotated_rig_predicts(T, xy):
    """0.5 deg about the rig midpoint: the head is turned by exactly that; the believed ball is the true one
    seen from the un-rotated rig (E^-1 c), several mm off."""
    v = values(camera_rig_rotation_deg=0.5)
    true = true_stereo_calibration(NOM, v, SEED)
    for T_n, T_t in ((NOM.world_from_left, true.world_from_left), (NOM.world_from_right, true.world_from_right)):
        ang = Rotation.from_matrix(T_t[:3, :3] @ T_n[:3, :3].T).magnitude()
        assert math.degrees(ang) == pytest.approx(0.5, abs=1e-9)
    mid = 0.5 * (NOM.world_from_left[:3, 3] + NOM.world_from_right[:3, 3])
    np.testing.assert_allclose(0.5 * (true.world_from_left[:3, 3] + true.world_from_right[:3, 3]), mid, atol=1e-12)
    c = ball_world(T, xy)
    E = rig_error(v, SEED, mid)
    seen = to_plate(T, (np.linalg.inv(E) @ np.r_[c, 1.0])[:3])
    np.testing.assert_allclose(predicted(true, T, c), seen, atol=1e-9)
    moved = believed(true, T, c) - believed(NOM, T, c)
    assert np.linalg.norm(moved - (seen - np.r_[xy, RHO])) < 0.3e-3
    assert np.linalg.norm(moved) > 2e-3


def test_right_camera_rotation_turns_only_the_right_camera():
    v = values(camera_right_rotation_deg=0.1)
    true = true_stereo_calibration(NOM, v, SEED)
    np.testing.assert_array_equal(true.world_from_left, NOM.world_from_left)
    np.testing.assert_array_equal(true.world_from_right[:3, 3], NOM.world_from_right[:3, 3])
    ang = Rotation.from_matrix(NOM.world_from_right[:3, :3].T @ true.world_from_right[:3, :3]).magnitude()
    assert math.degrees(ang) == pytest.approx(0.1, abs=1e-9)
    T, xy = SCENES[0]
    c = ball_world(T, xy)
    pred = predicted(true, T, c)
    moved = believed(true, T, c) - believed(NOM, T, c)
    assert np.linalg.norm(moved - (pred - np.r_[xy, RHO])) < 0.3e-3
    assert np.linalg.norm(pred - np.r_[xy, RHO]) > 1e-3       # 0.1 deg of stereo extrinsics: mm of depth


def _flat_scene():
    """A plate far out of view and a ball floating where the left camera sees it at pixel (90, 70)."""
    T = plate_pose()
    T[:3, 3] += (0.0, 0.0, -5.0)
    ray = np.linalg.solve(NOM.left.K, [90.0, 70.0, 1.0])
    c = NOM.world_from_left[:3, :3] @ (0.75 * ray) + NOM.world_from_left[:3, 3]
    return T, c


FLAT = Appearance(ambient=1.0, vignetting=0.0, marker_radius_rad=0.0)   # flat ball 250 on background 20


def _disc(img: np.ndarray) -> tuple[float, float, float]:
    """Coverage-weighted centroid (u, v) and area-equivalent radius of a flat bright ball on the background."""
    w = np.clip((img.astype(float) - FLAT.background) / (FLAT.ball_albedo - FLAT.background), 0.0, 1.0)
    ys, xs = np.mgrid[:img.shape[0], :img.shape[1]]
    return (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum(), math.sqrt(w.sum() / math.pi)


def test_focal_error_scales_the_image_by_the_set_percentage():
    true = true_stereo_calibration(NOM, values(camera_focal_error_pct=1.0), SEED)
    assert true.left.fx == pytest.approx(1.01 * NOM.left.fx) and true.right.fy == pytest.approx(1.01 * NOM.right.fy)
    T, c = _flat_scene()
    u0, v0, r0 = _disc(StereoRenderer(NOM, PARAMS, noise_sigma=0.0, appearance=FLAT).render_view("left", T, c))
    u1, v1, r1 = _disc(StereoRenderer(true, PARAMS, noise_sigma=0.0, appearance=FLAT).render_view("left", T, c))
    cx, cy = NOM.left.cx, NOM.left.cy
    assert math.hypot(u0 - cx, v0 - cy) > 250.0
    assert math.hypot(u1 - cx, v1 - cy) / math.hypot(u0 - cx, v0 - cy) == pytest.approx(1.01, abs=5e-4)
    assert r1 / r0 == pytest.approx(1.01, abs=1e-3)


@pytest.mark.parametrize("k1", [0.1, -0.1, -0.02])
def test_distortion_moves_a_point_by_the_opencv_model(k1):
    """A small ball (5 mm: a point) near the image corner moves where cv2.projectPoints with the true k1 puts it."""
    small = dataclasses.replace(PARAMS, rho=0.005)
    true = true_stereo_calibration(NOM, values(camera_distortion_k1=k1), SEED)
    assert true.left.distortion == (k1, 0.0, 0.0, 0.0, 0.0) and NOM.left.distortion == ()
    T, c = _flat_scene()
    u0, v0, _ = _disc(StereoRenderer(NOM, small, noise_sigma=0.0, appearance=FLAT).render_view("left", T, c))
    u1, v1, _ = _disc(StereoRenderer(true, small, noise_sigma=0.0, appearance=FLAT).render_view("left", T, c))
    ray = np.array([[(u0 - NOM.left.cx) / NOM.left.fx, (v0 - NOM.left.cy) / NOM.left.fy, 1.0]])
    px, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), true.left.K, np.asarray(true.left.distortion))
    shift = px.reshape(2) - (u0, v0)
    assert np.linalg.norm(shift) > 0.8 if abs(k1) < 0.05 else np.linalg.norm(shift) > 4.0
    assert np.linalg.norm(np.array([u1, v1]) - px.reshape(2)) < 0.05


def test_distortion_keeps_the_image_size_and_the_whole_field_of_view():
    """Barrel distortion sees beyond the pinhole frame: the plate reaches the corners it reaches in truth (the
    canvas is large enough), no replicated border."""
    true = true_stereo_calibration(NOM, values(camera_distortion_k1=-0.3), SEED)
    ren = StereoRenderer(true, PARAMS, noise_sigma=0.0)
    T = plate_pose()
    img = ren.render_view("left", T, ball_world(T, (0.0, 0.0)))
    assert img.shape == (NOM.left.height, NOM.left.width) and img.dtype == np.uint8
    ideal = StereoRenderer(NOM, PARAMS, noise_sigma=0.0).render_view("left", T, ball_world(T, (0.0, 0.0)))
    # barrel: the scene shrinks towards the centre, so the plate covers fewer pixels
    assert (img > 60).sum() < (ideal > 60).sum()


def test_non_invertible_distortion_is_refused():
    bad = dataclasses.replace(NOM.left, distortion=(-0.6, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="not invertible"):
        StereoRenderer(dataclasses.replace(NOM, left=bad), PARAMS)


# ------------------------------------------------------------------------------------------- image
def _edge_sigma(img: np.ndarray, col: int = 320, half: int = 20) -> float:
    """Spread (std, px) of the gray-level derivative across the plate's far edge (horizontal in the image)."""
    p = img[:, col - 3:col + 4].astype(float).mean(axis=1)
    d = np.diff(p)
    i = int(np.argmax(np.abs(d)))
    w = np.abs(d[i - half:i + half + 1])
    x = np.arange(i - half, i + half + 1) + 0.5
    mu = (w * x).sum() / w.sum()
    return math.sqrt((w * (x - mu) ** 2).sum() / w.sum())


@pytest.mark.parametrize("blur", [1.0, 2.0])
def test_blur_widens_an_edge_by_the_set_sigma(blur):
    app = Appearance(vignetting=0.0)
    T = plate_pose()
    c = ball_world(T, (-0.1, 0.0))
    s0 = _edge_sigma(StereoRenderer(NOM, PARAMS, noise_sigma=0.0, appearance=app).render_view("left", T, c))
    s1 = _edge_sigma(StereoRenderer(NOM, PARAMS, noise_sigma=0.0, appearance=app, blur_px=blur)
                     .render_view("left", T, c))
    assert math.sqrt(s1 ** 2 - s0 ** 2) == pytest.approx(blur, abs=0.05)     # variances add


@pytest.mark.parametrize("contrast", [0.7, 0.4])
def test_contrast_scales_the_ball_plate_difference(contrast):
    T = plate_pose()
    c = ball_world(T, (-0.1, 0.0))
    a = StereoRenderer(NOM, PARAMS, noise_sigma=0.0).render_view("left", T, c)
    b = StereoRenderer(NOM, PARAMS, noise_sigma=0.0, contrast=contrast).render_view("left", T, c)
    u, v, r = StereoRenderer(NOM, PARAMS).ball_image_circle("left", c)
    yy, xx = np.mgrid[:a.shape[0], :a.shape[1]]
    rr = np.hypot(xx - u, yy - v)
    ball, plate = rr < r - 3, (rr > r + 5) & (rr < r + 15)
    diff = {k: float(img[ball].mean() - img[plate].mean()) for k, img in (("a", a), ("b", b))}
    assert diff["a"] > 50.0
    assert diff["b"] / diff["a"] == pytest.approx(contrast, abs=0.01)
    # pulled towards mid-gray: g -> 128 + c (g - 128)
    np.testing.assert_allclose(b.astype(float), 128.0 + contrast * (a.astype(float) - 128.0), atol=0.51)


def _driver(realism: dict[str, float]):
    from hil_sim.kinematic_robot.driver import KinematicDriverConfig, KinematicRobotDriver

    d = KinematicRobotDriver(KinematicDriverConfig(seed=SEED, realism=realism))
    d.configure()
    return d


def test_noise_sigma_key_sets_the_sensor_noise():
    """The scene is at rest: two frames differ only by their noise, std sqrt(2) sigma in the dark corner."""
    d = _driver(values(image_noise_sigma=6.0))
    try:
        assert d.image_noise_sigma == 6.0
        f0 = d.capture()
        d.step(d.config.frame_period)
        f1 = d.capture()
        corner = (slice(0, 60), slice(0, 80))
        diff = f1.left[corner].astype(float) - f0.left[corner].astype(float)
        assert diff.std() / math.sqrt(2.0) == pytest.approx(6.0, rel=0.05)
    finally:
        d.shutdown()


def test_ideal_profile_renders_bit_identical_images():
    """The driver with every key at its ideal value draws exactly what a renderer with the old defaults does."""
    d = _driver(Realism().values)
    try:
        assert d.true_calibration is d.calibration()
        old = StereoRenderer(d.calibration(), d.params, noise_sigma=2.0, seed=SEED)
        for _ in range(3):
            frame = d.capture()
            gt = d.ground_truth()
            R_wp = gt.world_from_plate[:3, :3]
            w, x, y, z = gt.quaternion
            R_wb = R_wp @ Rotation.from_quat([x, y, z, w]).as_matrix()
            left, right = old.render(gt.world_from_plate, gt.ball_world, R_wb)
            np.testing.assert_array_equal(frame.left, left)
            np.testing.assert_array_equal(frame.right, right)
            d.step(d.config.frame_period)
    finally:
        d.shutdown()


def test_driver_renders_the_true_head_and_publishes_the_nominal_one():
    v = values(camera_rig_offset_mm=2.0, camera_focal_error_pct=0.5, camera_distortion_k1=-0.02)
    d = _driver(v)
    try:
        assert d.calibration() is d._calib and d.calibration().left.distortion == ()
        assert d.true_calibration.left.distortion == (-0.02, 0.0, 0.0, 0.0, 0.0)
        assert d._renderer.calib is d.true_calibration
        np.testing.assert_allclose(d.true_calibration.world_from_left,
                                   true_stereo_calibration(d.calibration(), v, SEED).world_from_left)
    finally:
        d.shutdown()


# ------------------------------------------------------------------------------------------- link
class _Recorder(LoopIO):
    """Keeps (driver time of the period, image stamp) of every published pair."""

    def __init__(self) -> None:
        self.published: list[tuple[float, float]] = []
        self.digests: list[str] = []
        self.t = 0.0

    def tick(self, seq: int, t: float, period: float, stage: str = "all", stamps=None) -> None:
        self.t = t + period        # images of the next period are published at this driver time

    def images(self, msg) -> None:
        self.published.append((self.t, msg.stamp))
        self.digests.append(hashlib.sha1(msg.left + msg.right).hexdigest())


def _run_lockstep(realism: dict[str, float], duration: float = 1.0):
    # a tick every period tells the recorder each period's time (the frame exchange's pairs land on the same
    # periods: tests/test_lockstep_exchange.py)
    cfg = RobotProcessConfig(driver="kinematic", duration=duration, seed=SEED, realism=realism,
                             lockstep_exchange="period")
    io = _Recorder()
    loop = RobotLoop(cfg.make_driver(), cfg, io)
    assert loop.run() == 0
    loop.digests = io.digests
    return io.published, loop


@pytest.mark.parametrize("latency_ms, delay_ms", [(20.0, 20.0), (12.0, 15.0)])
def test_latency_publishes_each_pair_at_the_first_period_after_capture_plus_latency(latency_ms, delay_ms):
    pub, loop = _run_lockstep(values(image_latency_ms=latency_ms))
    assert len(pub) >= 45
    for t_pub, stamp in pub:
        assert t_pub - stamp == pytest.approx(1e-3 * delay_ms, abs=1e-9)     # 5 ms grid, rounded up
        assert round(stamp / 0.02, 6).is_integer()                         # keeps the capture stamp
    s = loop.image_link.summary()
    assert s["published"] == len(pub) and s["lost"] == s["overtaken"] == 0
    assert s["mean_delay_ms"] == pytest.approx(delay_ms)


def test_ideal_link_publishes_at_capture():
    pub, loop = _run_lockstep(Realism().values, duration=0.3)
    assert loop.image_link is None
    assert pub and all(t == pytest.approx(s) for t, s in pub)


def test_jitter_delays_within_zero_and_jitter_and_keeps_order():
    pub, _ = _run_lockstep(values(image_latency_ms=5.0, image_jitter_ms=14.0), duration=2.0)
    delays = np.array([t - s for t, s in pub])
    assert np.all(delays >= 0.005 - 1e-9) and np.all(delays <= 0.020 + 1e-9)   # 5 + [0, 14] ms, grid 5 ms
    assert len(set(np.round(delays, 6))) >= 3                                  # it does vary
    stamps = [s for _, s in pub]
    assert stamps == sorted(stamps)


def test_jitter_draws_are_uniform_in_zero_jitter():
    link: ImageLink[int] = ImageLink(values(image_jitter_ms=10.0), SEED)
    dues = []
    for i in range(2000):
        link.push(0.02 * i, i)
        dues.append(link._queue[-1][1] - 0.02 * i)
        link._queue.clear()
    dues = np.array(dues)
    assert dues.min() >= 0.0 and dues.max() <= 0.010
    assert np.mean(dues) == pytest.approx(0.005, abs=3 * 0.010 / math.sqrt(12 * 2000))


def test_overtaken_pairs_are_dropped_and_order_kept():
    """Jitter larger than the frame period: a newer pair due first supersedes the older ones still queued."""
    link: ImageLink[int] = ImageLink(values(image_jitter_ms=50.0), SEED)
    out = []
    for k in range(4000):                      # 20 s of 5 ms periods, a pair every 20 ms
        t = 0.005 * k
        if k % 4 == 0:
            link.push(t, k // 4)
        f = link.pop(t)
        if f is not None:
            out.append(f)
    assert out == sorted(out) and len(set(out)) == len(out)
    s = link.summary()
    assert s["overtaken"] > 0
    assert s["published"] + s["overtaken"] + s["in_flight"] == s["captured"] == 1000


@pytest.mark.parametrize("rate", [0.05, 0.3])
def test_drop_rate_loses_the_set_fraction(rate):
    n = 4000
    link: ImageLink[int] = ImageLink(values(image_drop_rate=rate), SEED)
    for i in range(n):
        link.push(0.02 * i, i)
        link.pop(0.02 * i)
    s = link.summary()
    assert s["published"] + s["lost"] == n
    assert abs(s["lost"] - rate * n) < 4.0 * math.sqrt(n * rate * (1 - rate))


def test_drop_rate_in_lockstep_is_deterministic():
    v = values(image_drop_rate=0.2, image_latency_ms=10.0, image_jitter_ms=5.0)
    a, la = _run_lockstep(v)
    b, _ = _run_lockstep(v)
    assert a == b
    s = la.image_link.summary()
    assert s["lost"] > 0 and s["published"] == len(a)


def test_every_camera_and_image_key_on_is_deterministic_in_lockstep():
    """The paper profile's camera and image keys: two runs with one seed publish the same pairs, byte for byte,
    at the same times; another seed does not."""
    paper = Realism("paper").values
    v = values(**{k.replace(".", "_", 1): paper[k] for k in paper if k.startswith(("camera.", "image."))})
    a, la = _run_lockstep(v, duration=0.5)
    b, lb = _run_lockstep(v, duration=0.5)
    assert a == b and la.digests == lb.digests and len(a) >= 20
    other = RobotProcessConfig(driver="kinematic", duration=0.5, seed=SEED + 1, realism=v)
    io = _Recorder()
    RobotLoop(other.make_driver(), other, io).run()
    assert io.digests[0] != la.digests[0]


def test_latency_in_realtime_follows_the_monotonic_schedule():
    """Realtime with an injected clock (no sleeping): each pair goes out at the monotonic time of the first period
    >= capture + latency, stamped with its capture's monotonic time."""
    class Clock:
        t = 1000.0

        def sleep(self, dt: float) -> bool:
            self.t += dt
            return False

    clock = Clock()

    class At(_Recorder):
        def images(self, msg) -> None:
            self.published.append((clock.t, msg.stamp))

    cfg = RobotProcessConfig(driver="kinematic", clock="realtime", duration=0.5, seed=SEED,
                             realism=values(image_latency_ms=12.0))
    io = At()
    loop = RobotLoop(cfg.make_driver(), cfg, io)
    loop.monotonic, loop.sleep = (lambda: clock.t), clock.sleep
    assert loop.run() == 0
    assert len(io.published) >= 20
    for t_pub, stamp in io.published:
        assert t_pub - stamp == pytest.approx(0.015, abs=1e-6)
