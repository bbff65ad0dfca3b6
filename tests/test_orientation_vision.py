"""The marked ball's orientation seen (ballplate_common.vision.orientation) and fused (services.highlevel.fusion).

Offline: the renderer draws the coded ball at known orientations; the estimate must come back within tolerance
whenever it says it is good, and say it is not good (or be right) when it is not sure. `python
tests/test_orientation_vision.py` prints the visual estimate's accuracy along the Test 1 path (the figures of
the issue's note).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ballplate_common.rotations import displacement_rotation, geodesic_distance
from ballplate_common.station import DEFAULT_STATION
from ballplate_common.vision.orientation import (
    MARKERS,
    OrientationConfig,
    OrientationVision,
)
from hil_sim.renderer import Appearance, StereoRenderer
from services.highlevel.fusion import FusedOrientation

CALIB = DEFAULT_STATION.stereo_rig().build()
PARAMS = DEFAULT_STATION.params
RHO = PARAMS.rho
T_WP = np.eye(4)
T_WP[:3, 3] = DEFAULT_STATION.plate_center
CODED = Appearance(marker_pattern="coded")


def centre(xy) -> np.ndarray:
    return T_WP[:3, :3] @ np.array([xy[0], xy[1], RHO]) + T_WP[:3, 3]


def path_poses(dt: float = 0.02, a_max: float = 0.8, spin: float = 0.1, rest: float = 0.0
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(position, orientation body -> plate) along the paper's Test 1 path (tests/test_vision.py's), then
    ``rest`` s at its end, rolling without slip plus a spin about the plate normal at ``spin`` rad/s (what
    odometry cannot see)."""
    pts = np.array([(0.08015, -0.04703), (0.0801, 0.1179), (-0.1163, 0.0191), (0.08, -0.08)])
    path = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        L = float(np.linalg.norm(b - a))
        T = math.pi * math.sqrt(L / (2.0 * a_max))
        tau = np.arange(1, int(math.ceil(T / dt)) + 1) * dt / T
        s = 0.5 * (1.0 - np.cos(math.pi * np.minimum(tau, 1.0)))
        path.extend(a + (b - a) * si for si in s)
    path.extend([path[-1]] * int(round(rest / dt)))
    R = np.eye(3)
    out = [(path[0], R)]
    for p, q in zip(path[:-1], path[1:]):
        R = Rotation.from_rotvec([0.0, 0.0, spin * dt]).as_matrix() @ displacement_rotation(q - p, RHO) @ R
        out.append((q, R))
    return out


def visual_errors(noise: float = 2.0, seed: int = 0) -> tuple[np.ndarray, int, int]:
    """Per frame of the Test 1 path: the vision-alone error (rad) of the frames it calls good (no prior),
    how many frames there were and how many of the good ones are wrong by more than 0.1 rad."""
    ren = StereoRenderer(CALIB, PARAMS, noise_sigma=noise, seed=seed, appearance=CODED)
    ov = OrientationVision(CALIB, RHO)
    errs = []
    poses = path_poses()
    for xy, R in poses:
        c = centre(xy)
        left, right = ren.render(T_WP, c, T_WP[:3, :3] @ R)
        e = ov.estimate(left, right, c)
        if e.ok:
            errs.append(geodesic_distance(e.R, T_WP[:3, :3] @ R))
    errs_a = np.array(errs)
    return errs_a, len(poses), int((errs_a > 0.1).sum())


def random_cases(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    for k in range(n):
        yield Rotation.random(random_state=seed * 1000 + k).as_matrix(), rng.uniform(-0.12, 0.12, 2)


# ------------------------------------------------------------------------------------------------ rendering
def test_plain_rendering_is_unchanged_by_the_option():
    """marker_pattern defaults to today's six alike dots, drawn bit for bit as before (the explicit default is
    the same image); the coded pattern draws a different one."""
    R = Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix()
    c = centre((0.03, -0.02))
    a = StereoRenderer(CALIB, PARAMS, seed=3).render(T_WP, c, R)
    b = StereoRenderer(CALIB, PARAMS, seed=3, appearance=Appearance(marker_pattern="axes")).render(T_WP, c, R)
    coded = StereoRenderer(CALIB, PARAMS, seed=3, appearance=CODED).render(T_WP, c, R)
    for x, y, z in zip(a, b, coded):
        assert np.array_equal(x, y)
        assert not np.array_equal(x, z)


def test_markers_are_distinct():
    """No two markers share both size and gray level: the pattern has no symmetry."""
    sig = {(m.radius_rad, m.gain) for m in MARKERS}
    assert len(sig) == 6 and sorted((m.axis, m.sign) for m in MARKERS) == sorted(
        (a, s) for a in range(3) for s in (-1, 1))


# ------------------------------------------------------------------------------------------------ estimation
def test_known_rotations_are_recovered_when_good():
    """Random orientations anywhere on the plate: 40 % or more of the frames are good from the images alone
    (the rest show one marker plainly and the others on the limb), and every good one is within 0.05 rad."""
    ren = StereoRenderer(CALIB, PARAMS, noise_sigma=2.0, seed=5, appearance=CODED)
    ov = OrientationVision(CALIB, RHO)
    good, errs = 0, []
    cases = list(random_cases(40))
    for R, xy in cases:
        c = centre(xy)
        left, right = ren.render(T_WP, c, R)
        e = ov.estimate(left, right, c)
        if e.ok:
            good += 1
            errs.append(geodesic_distance(e.R, R))
    assert good >= 0.4 * len(cases), good
    assert max(errs) < 0.05, sorted(errs)[-3:]


def _random_plate_cases(n: int, seed: int):
    """n (world_from_plate, centre, orientation): plate tilted up to 0.05 rad, ball anywhere within 15 cm of the
    plate centre, orientation uniform."""
    from ballplate_common.plate import plate_rotation

    rng = np.random.default_rng(seed)
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = plate_rotation(*rng.uniform(-0.05, 0.05, 2))
        T[:3, 3] = DEFAULT_STATION.plate_center
        xy = rng.uniform(-0.15, 0.15, 2)
        yield T, T[:3, :3] @ np.array([xy[0], xy[1], RHO]) + T[:3, 3], \
            Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()


@pytest.mark.parametrize("image, median_max, p90_max", [
    ({"noise_sigma": 2.0}, 0.005, 0.02),
    ({"noise_sigma": 4.0, "blur_px": 0.8, "contrast": 0.7}, 0.01, 0.045),    # the paper profile's image keys
])
def test_dots_cut_by_the_limb_do_not_bias_the_estimate(image, median_max, p90_max):
    """A dot that reaches the limb's unused band is seen cut, its centroid pulled towards the camera (up to
    0.1 rad for the large markers): flagged ``truncated``, it constrains only its direction across the plane of
    the line of sight. Over 120 random poses anywhere on a tilted plate the good estimates (given the true
    orientation as the prior, as the high level's fusion does) are within ``median_max`` (median) and
    ``p90_max`` (90th percentile). Measured before the cut dots were told apart (every dot's centroid taken as
    its direction): median 0.0096 / p90 0.026 rad on ideal images, 0.015 / 0.041-0.045 under the paper keys;
    after: 0.0020 / 0.012 and 0.0056 / 0.039."""
    ov = OrientationVision(CALIB, RHO)
    errs, cut = [], 0
    for i, (T, c, R) in enumerate(_random_plate_cases(120, seed=42)):
        ren = StereoRenderer(CALIB, PARAMS, seed=1000 * i, appearance=CODED, **image)
        e = ov.estimate(*ren.render(T, c, R), c, prior=R)
        cut += sum(d.truncated for d in e.dots)
        if e.ok:
            errs.append(geodesic_distance(e.R, R))
    assert cut > 20                         # the case is common: the assertion below is about it
    assert len(errs) >= 0.4 * 120, len(errs)
    assert np.median(errs) <= median_max and np.percentile(errs, 90) <= p90_max, \
        (np.median(errs), np.percentile(errs, 90))


def test_noise_and_blur_neither_make_dots_nor_pull_them():
    """Under the paper profile's image keys (noise 4, blur 0.8 px, contrast 0.7):
    - a view of the bare ball had ~3 dips of noise besides the markers' dots, and noise frayed a dot's edge;
      merged with a marker's dot from the other view such a dip dragged it by up to 0.5 rad x its weight. The
      noise is now measured, a noisy ball smoothed a little and the noise dips dropped;
    - a dot whose edge comes within a few pixels of the limb looked whole, the blur having merged that edge
      with the background, while its centroid was pulled towards the camera like a cut one's: such a dot
      (from its identified marker's size) now counts as cut.
    Over the same 120 poses as above (true prior), measured: good frames 72 -> 104 of 120, p90 0.041 -> 0.009
    rad, p95 0.11 -> 0.011 rad; without the limb rule alone p90 0.017 (good 104). Either, turned off, shows."""
    from dataclasses import replace

    image = {"noise_sigma": 4.0, "blur_px": 0.8, "contrast": 0.7}
    now = OrientationVision(CALIB, RHO)
    configs = {"now": now,
               "no limb rule": OrientationVision(CALIB, RHO, replace(now.cfg, limb_edge_cos=0.0)),
               "before": OrientationVision(CALIB, RHO, replace(now.cfg, presmooth_px=0.0, noise_contrast=0.0,
                                                                limb_edge_cos=0.0))}
    errs: dict[str, list[float]] = {k: [] for k in configs}
    for i, (T, c, R) in enumerate(_random_plate_cases(120, seed=42)):
        left, right = StereoRenderer(CALIB, PARAMS, seed=1000 * i, appearance=CODED, **image).render(T, c, R)
        for name, ov in configs.items():
            e = ov.estimate(left, right, c, prior=R)
            if e.ok:
                errs[name].append(geodesic_distance(e.R, R))
    good = {k: len(v) for k, v in errs.items()}
    p90 = {k: float(np.percentile(v, 90)) for k, v in errs.items()}
    assert good["now"] >= 0.8 * 120 and p90["now"] <= 0.013, (good, p90)
    assert p90["no limb rule"] > 1.4 * p90["now"], p90                   # the limb rule's share
    assert good["no limb rule"] > 1.25 * good["before"], good               # the noise handling's
    assert good["before"] < 0.7 * 120 and p90["before"] > 2.0 * p90["now"], (good, p90)


def test_the_noise_is_measured_on_the_ball():
    """The noise estimate that decides the smoothing: white noise of sigma s on a shaded patch reads s over
    its brightness within 10 %, whatever the smooth shading under it."""
    from ballplate_common.vision.orientation import _noise_ratio

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:80, 0:80]
    shading = 150.0 + 40.0 * np.cos(xx / 40.0) * np.cos(yy / 50.0)
    use = ((xx - 40) ** 2 + (yy - 40) ** 2 < 35 ** 2).ravel()
    for sigma in (2.0, 4.0, 6.0):
        img = np.clip(np.rint(shading + rng.normal(0.0, sigma, shading.shape)), 0, 255).astype(np.uint8)
        gray = float(np.median(img.ravel()[use]))
        assert abs(_noise_ratio(img, use) * gray / sigma - 1.0) < 0.1, (sigma, _noise_ratio(img, use) * gray)


def test_a_plain_ball_gives_no_good_estimate():
    """The plain ball's six alike dots cannot be told apart: never a good estimate from them."""
    ren = StereoRenderer(CALIB, PARAMS, noise_sigma=2.0, seed=6)
    ov = OrientationVision(CALIB, RHO)
    oks = 0
    for R, xy in random_cases(15, seed=2):
        c = centre(xy)
        oks += ov.estimate(*ren.render(T_WP, c, R), c).ok
    assert oks == 0


def test_ambiguity_is_flagged_and_a_prior_breaks_ties():
    """A view with too few distinct dots (one marker alone) is no estimate; where the images leave
    hypotheses close (margin below the good threshold), the prior orientation picks the right one."""
    ren = StereoRenderer(CALIB, PARAMS, noise_sigma=0.0, appearance=CODED)
    ov = OrientationVision(CALIB, RHO)
    c = centre((0.0, 0.0))
    eye = CALIB.world_from_left[:3, 3]
    # +x pointing straight at the left camera: the others are at 90 deg, on the limb
    a = (eye - c) / np.linalg.norm(eye - c)
    R = Rotation.align_vectors([a], [[1.0, 0.0, 0.0]])[0].as_matrix()
    e = ov.estimate(*ren.render(T_WP, c, R), c)
    assert not e.ok or geodesic_distance(e.R, R) < 0.05
    ambiguous = 0
    for Rk, xy in random_cases(40, seed=3):
        ck = centre(xy)
        imgs = ren.render(T_WP, ck, Rk)
        e = ov.estimate(*imgs, ck)
        if e.R is not None and e.margin < OrientationConfig.ok_margin and e.rms_rad <= OrientationConfig.ok_rms_rad:
            ambiguous += 1
            prior = Rotation.from_rotvec([0.1, -0.1, 0.15]).as_matrix() @ Rk   # ~0.2 rad off
            ep = ov.estimate(*imgs, ck, prior=prior)
            # the other hypotheses are >= ~1.5 rad away: within 0.3 rad is the right one
            assert ep.ok and ep.R is not None and geodesic_distance(ep.R, Rk) < 0.3
    assert ambiguous > 0   # the case exists in this sample: the assertion above was exercised


def test_lost_ball_or_no_dots():
    """No ball where the centre is claimed: no dots, no estimate, not good."""
    ren = StereoRenderer(CALIB, PARAMS, noise_sigma=2.0, appearance=CODED)
    ov = OrientationVision(CALIB, RHO)
    left, right = ren.render(T_WP, centre((0.1, 0.1)), np.eye(3))
    e = ov.estimate(left, right, centre((-0.1, -0.1)))
    assert e.R is None and not e.ok


def test_test1_path_accuracy():
    """Along the Test 1 path with spin: most frames good, good frames' median < 0.02 rad, none off by 0.1 rad."""
    errs, frames, gross = visual_errors()
    assert len(errs) >= 0.5 * frames
    assert np.median(errs) < 0.02
    assert gross == 0


# ------------------------------------------------------------------------------------------------ fusion
def test_fusion_follows_vision_through_unseen_spin():
    """Odometry cannot see spin; the fused estimate, corrected by (noisy) visual orientations, stays on the
    truth while the odometry-only one drifts away; a wrong visual estimate far off is gated out."""
    rng = np.random.default_rng(0)
    poses = path_poses(spin=0.2, rest=3.0)
    fused = FusedOrientation(np.eye(3), RHO)
    worst_late = 0.0
    for k, (xy, R) in enumerate(poses):
        fused.update(xy)
        fused.predict_to(0.02 * k)
        if k % 2 == 0:   # every other frame seen
            Rv = Rotation.from_rotvec(rng.normal(0.0, 0.02, 3)).as_matrix() @ R
            fused.correct(Rv, 0.02)
        if k * 0.02 > 0.5:
            worst_late = max(worst_late, geodesic_distance(fused.R, R))
    assert worst_late < 0.06
    assert geodesic_distance(fused.odometry.R, poses[-1][1]) > 0.6   # the spin the odometry missed
    assert abs(fused.w - 0.2) < 0.02                                 # the spin rate, learnt
    ahead = fused.ahead(poses[-1][1], 1.0)                           # a goal is reached 1 s later
    assert abs(geodesic_distance(ahead, poses[-1][1]) - 0.2) < 0.02
    before = fused.R.copy()
    flipped = Rotation.from_rotvec([0.0, 0.0, math.pi / 2]).as_matrix() @ poses[-1][1]
    assert not fused.correct(flipped, 0.02)
    assert np.array_equal(fused.R, before)
    d = fused.to_dict()
    again = FusedOrientation.from_dict(d)
    assert np.array_equal(again.R, fused.R) and np.array_equal(again.P, fused.P) and again.w == fused.w
    # unconfirmed by vision for longer than rate_hold, the learnt rate no longer turns the estimate
    t_end = 0.02 * len(poses)
    fused.predict_to(t_end + 1.0)
    R_held = fused.R.copy()
    fused.predict_to(t_end + 3.0)
    assert geodesic_distance(fused.R, R_held) < 1e-12 and abs(fused.w - 0.2) < 0.02


def test_fusion_compares_vision_where_the_ball_is_not_at_the_last_vertex():
    """The odometry integrates between vertices 1 mm apart, so its ``R`` lags the rolling ball by up to 1 mm
    (0.03 rad). ``at`` adds the roll since the vertex; vision, exact and every frame, is taken back to the vertex
    before it is fused: the reported orientation is then on the truth at every frame. Fused as if it were the
    vertex's (before), the roll in between is counted twice and the estimate runs ahead of the ball."""
    poses = path_poses(spin=0.0)
    new, old = FusedOrientation(np.eye(3), RHO), FusedOrientation(np.eye(3), RHO)
    worst_new = worst_old = worst_vertex = 0.0
    for k, (xy, R) in enumerate(poses):
        for f in (new, old):
            f.update(xy)
            f.predict_to(0.02 * k)
        new.correct(new.to_vertex(R, xy), 0.02)
        old.correct(R, 0.02)
        if k * 0.02 > 0.5:
            worst_new = max(worst_new, geodesic_distance(new.at(xy), R))
            worst_old = max(worst_old, geodesic_distance(old.at(xy), R), geodesic_distance(old.R, R))
            worst_vertex = max(worst_vertex, geodesic_distance(new.R, R))
    assert worst_new < 2e-3 < 0.01 < worst_vertex, (worst_new, worst_vertex)
    assert worst_old > 0.01, worst_old
    assert np.array_equal(new.at(None), new.R) and np.array_equal(new.to_vertex(np.eye(3), None), np.eye(3))


def test_fusion_reacquires_after_persistent_disagreement():
    """Confident visual estimates that keep disagreeing (the integration was wrong) re-initialise the filter;
    ones identified only with the filter's own help never do."""
    fused = FusedOrientation(np.eye(3), RHO, reset_after=5)
    truth = Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix()
    assert not any(fused.correct(truth, 0.02, confident=False) for _ in range(20))
    assert geodesic_distance(fused.R, np.eye(3)) < 1e-9
    taken = [fused.correct(truth, 0.02) for _ in range(5)]
    assert taken == [False] * 4 + [True]
    assert geodesic_distance(fused.R, truth) < 1e-9 and fused.resets == 1


def test_spin_outcome_is_the_filters_own_model():
    """The correction's aiming predicts with the model the filter integrates: without spin it reproduces the
    plan's rolling (odometry), with spin it agrees with the filter driven along the same trajectory."""
    from ballplate_common.planner import plan
    from ballplate_common.trajectory import PathTrajectory, TrajectoryLimits
    from services.highlevel.config import HighLevelConfig
    from services.highlevel.fusion import spin_outcome

    G = Rotation.from_rotvec([0.5, 0.2, 0.3]).as_matrix()
    R0 = Rotation.from_rotvec([0.3, 0.1, 0.9]).as_matrix() @ G
    p = plan(np.array([0.08, -0.08]), np.array([0.08, -0.08]), G, R0, mode="shortest", params=PARAMS)
    ref = PathTrajectory(p.waypoints, TrajectoryLimits(**HighLevelConfig().trajectory))
    assert geodesic_distance(spin_outcome(lambda t: ref.sample(t)[0], ref.duration, R0, RHO, 0.0, 0.0), G) < 1e-6
    fused = FusedOrientation(R0, RHO, min_step=0.0, rate_hold=math.inf)
    fused.w, fused.last_seen, fused.seen = 0.1, 0.0, fused.rate_min_seen
    n = int(math.ceil(ref.duration / 0.02))
    for k in range(n + 1):
        t = k * ref.duration / n
        fused.predict_to(t)
        fused.update(ref.sample(t)[0])
    out = spin_outcome(lambda t: ref.sample(t)[0], ref.duration, R0, RHO, 0.1, 0.0)
    assert geodesic_distance(out, fused.R) < 0.01
    assert geodesic_distance(out, G) > 0.3      # the spin matters: aiming at G itself would miss


def test_run_option_reaches_the_robot_and_the_high_level(tmp_path):
    """`--ball marked`: the robot's renderer draws the coded pattern and the high level fuses what it sees;
    `plain` (and an old run.json without the field) leaves both process configs as they were."""
    from ballplate.scenarios import RunConfig, ScenarioError
    from hil_sim.process.config import RobotProcessConfig
    from services.highlevel.config import HighLevelConfig

    plain = RunConfig.build("paper-test-1")
    marked = RunConfig.build("paper-test-1", ball="marked")
    assert "driver_config" not in plain.robot_config(str(tmp_path))
    assert "ball_markers" not in plain.highlevel_config(str(tmp_path))
    robot = RobotProcessConfig.from_dict(marked.robot_config(str(tmp_path)))
    assert robot.driver_settings().ball_pattern == "coded"
    assert HighLevelConfig.from_dict(marked.highlevel_config(str(tmp_path))).ball_markers
    d = marked.as_dict()
    assert RunConfig.from_dict(d).ball == "marked"
    d.pop("ball")
    assert RunConfig.from_dict(d).ball == "plain"
    with pytest.raises(ScenarioError):
        RunConfig.build("paper-test-1", ball="striped")


def run_orientation_errors(run_dir: str) -> str:
    """A run's believed orientation (estimates.csv qw..qz) against the truth (ground_truth.csv), every frame
    from 0.5 s after the ball was first measured."""
    import csv

    with open(f"{run_dir}/ground_truth.csv") as f:
        gt = list(csv.DictReader(f))
    with open(f"{run_dir}/estimates.csv") as f:
        est = list(csv.DictReader(f))
    gt_t = np.array([float(r["t"]) for r in gt])
    gt_q = Rotation.from_quat([[float(r[k]) for k in ("qx", "qy", "qz", "qw")] for r in gt])
    first = next(float(r["t"]) for r in est if r["meas_x"] != "")
    rows = [r for r in est if float(r["t"]) >= first + 0.5]
    idx = [int(np.argmin(np.abs(gt_t - float(r["t"])))) for r in rows]
    believed = Rotation.from_quat([[float(r[k]) for k in ("qx", "qy", "qz", "qw")] for r in rows])
    err = (believed * gt_q[idx].inv()).magnitude()
    seen = np.mean([r["orientation_seen"] == "1" for r in est])
    return (f"{run_dir}: {len(err)} frames, believed vs true orientation max {err.max():.4f} rad at "
            f"t={float(rows[int(np.argmax(err))]['t']):.2f} s, median {np.median(err):.4f} rad, "
            f"{int((err > 0.1).sum())} frames > 0.1 rad; vision fused in {100 * seen:.0f} % of frames")


if __name__ == "__main__":
    if len(sys.argv) > 1:     # run directories: their per-frame orientation errors
        for d in sys.argv[1:]:
            print(run_orientation_errors(d))
        raise SystemExit(0)
    e, n, gross = visual_errors()
    print(f"Test 1 path, {n} frames, vision alone (no prior): good {len(e)} ({100 * len(e) / n:.0f} %), "
          f"median {np.median(e):.4f} rad, p95 {np.percentile(e, 95):.4f} rad, max {e.max():.4f} rad, "
          f"good but > 0.1 rad: {gross}")
