"""``ballplate calibrate``: the stereo head calibrated in the loop, as a lab does it with a real arm.

A ChArUco board lies on the plate; the arm holds the plate still at a sequence of poses (tilts and plate
positions chosen to separate focal length, principal point, distortion and the rig's pose); at each one the
stereo head takes a pair and the *measured* joints give the plate pose through the arm's nominal kinematics.
:func:`ballplate_common.calibration.estimate` does the rest, twice: the second time on corners found again in
the images undistorted by the first estimate (:func:`refine`). The simulated head is the true one (the realism
keys ``camera.*``), so the estimate is also checked against the truth, which a lab cannot do.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ballplate_common.calibration import (BoardSpec, CalibrationError, StereoResult, View, compare, detect,
                                          detect_undistorted, estimate)
from ballplate_common.realism import Realism

log = logging.getLogger("ballplate.calibrate")

PERIOD = 0.005            # s: the servo period the arm is commanded at
SETTLE_TIMEOUT = 3.0      # s of simulated time a pose may take to reach and settle
SETTLE_TOLERANCE = 2e-5   # rad: every joint this close to its target, and ...
SETTLE_SPEED = 1e-4       # rad/s: ... this slow, before the pair is taken


def calibration_poses(n: int) -> list[tuple[float, float, tuple[float, float, float]]]:
    """``n`` plate poses (roll, pitch, centre offset in m): tilts up to 25 deg in every direction and the plate
    moved towards / away from the head and sideways (depth variety pins the focal length)."""
    tilts = [(0.0, 0.0)] + [(math.radians(a) * math.cos(t), math.radians(a) * math.sin(t))
                            for a in (12.0, 25.0) for t in np.linspace(0.0, 2 * math.pi, 8, endpoint=False)]
    # along the line of sight (the head looks down at 55 deg from -x) and across it
    los = np.array([math.cos(math.radians(55.0)), 0.0, -math.sin(math.radians(55.0))])
    # (+-15 cm along it: focal length and distance are nearly one unknown for a 40 deg lens without it)
    offsets = [(0.0, 0.0, 0.0), tuple(-0.15 * los), tuple(0.15 * los), (0.0, 0.07, 0.0), (0.0, -0.07, 0.0)]
    # 17 tilts and 5 offsets are coprime: cycling both pairs every tilt with every offset over 85 poses
    return [(*tilts[i % len(tilts)], offsets[i % len(offsets)]) for i in range(n)]


def refine(first: StereoResult, nominal, views: list[View], images: list[tuple[np.ndarray, np.ndarray]],
           spec: BoardSpec, *, min_views: int, max_rms: float) -> tuple[StereoResult, str]:
    """Second pass: every board found again in its image straightened by the first estimate's lens
    (:func:`detect_undistorted`), and the head estimated again from those corners. The first estimate stands
    (and the reason is returned) if the second pass fails."""
    again = [View(v.world_from_plate,
                  None if v.left is None else detect_undistorted(im_l, spec, first.calibration.left),
                  None if v.right is None else detect_undistorted(im_r, spec, first.calibration.right))
             for v, (im_l, im_r) in zip(views, images)]
    try:
        return estimate(nominal, again, spec, min_views=min_views, max_rms=max_rms), "undistorted"
    except CalibrationError as exc:
        log.warning("calibrate: second pass failed (%s): the first estimate stands", exc)
        return first, f"none (second pass failed: {exc})"


@dataclass
class CalibrationRun:
    result: StereoResult
    truth_errors: dict[str, float]      # the estimate against the simulated (true) head
    nominal_errors: dict[str, float]    # the nominal calibration against it (what a run believes otherwise)
    skipped: list[str]                  # poses left out, and why


def run(realism: Realism, *, seed: int = 0, driver: str = "pybullet", views: int = 85, min_views: int = 8,
        max_rms: float = 1.0, progress: Callable[[str], None] | None = None) -> CalibrationRun:
    """Drive a simulated robot through ``views`` poses and calibrate; CalibrationError when it fails."""
    from hil_sim.calibration_target import BoardRenderer
    from hil_sim.process.config import RobotProcessConfig
    from hil_sim.simulated import SimulatedDriver

    cfg = RobotProcessConfig(driver=driver, seed=seed, realism=realism.values, publish_images=False)
    d = cfg.make_driver()
    if not isinstance(d, SimulatedDriver):
        raise CalibrationError(f"driver {driver!r} is not simulated: calibrate a real head from its own images")
    spec = BoardSpec()
    imp = d.config.imperfection
    renderer = BoardRenderer(d.true_calibration, d.params, noise_sigma=d.image_noise_sigma, seed=seed,
                             blur_px=imp("image.blur_px"), contrast=imp("image.contrast"), spec=spec)
    st, arm = d.station, d.arm
    centre0 = np.array(st.plate_center, float)
    out: list[View] = []
    images: list[tuple[np.ndarray, np.ndarray]] = []     # kept for the second pass (corners found again)
    skipped: list[str] = []
    d.configure()
    d.activate()
    nominal = d.calibration()     # what the robot publishes, and the services would otherwise believe
    try:
        q_seed = d.read().position
        for i, (roll, pitch, off) in enumerate(calibration_poses(views)):
            res = arm.solve_plate_orientation((roll, pitch), q_seed, centre0 + np.asarray(off), q_comfort=np.array(st.home_q),
                                              max_iterations=200, position_tolerance=1e-9, rotation_tolerance=1e-9)
            if res.position_error > 1e-6 or res.rotation_error > 1e-6:
                skipped.append(f"pose {i}: not reachable")
                continue
            q = res.q
            settled, t = False, 0.0
            while t < SETTLE_TIMEOUT:
                d.write(q, np.zeros_like(q))
                d.step(PERIOD)
                t += PERIOD
                js = d.read()
                if np.max(np.abs(js.position - q)) < SETTLE_TOLERANCE and np.max(np.abs(js.velocity)) < SETTLE_SPEED:
                    settled = True
                    break
            if not settled:
                skipped.append(f"pose {i}: did not settle in {SETTLE_TIMEOUT:g} s")
                continue
            q_seed = q
            measured = d.read().position                     # what the encoders say ...
            T_true = d.ground_truth().world_from_plate       # ... and where the plate really is (images)
            img_l, img_r = renderer.render_board("left", T_true), renderer.render_board("right", T_true)
            left, right = detect(img_l, spec), detect(img_r, spec)
            if left is None and right is None:
                skipped.append(f"pose {i}: board not seen")
            out.append(View(arm.world_from_plate(measured), left, right))
            images.append((img_l, img_r))
            if progress:
                progress(f"calibrate: view {len(out)}/{views} (roll {math.degrees(roll):+.1f}, pitch "
                         f"{math.degrees(pitch):+.1f} deg): {0 if left is None else len(left.ids)} + "
                         f"{0 if right is None else len(right.ids)} corners")
    finally:
        if d.state == "active":
            d.deactivate()
        if d.state in ("inactive", "unconfigured"):
            d.shutdown()
    first = estimate(nominal, out, spec, min_views=min_views, max_rms=max_rms)
    result, refinement = refine(first, nominal, out, images, spec, min_views=min_views, max_rms=max_rms)
    result.meta = {"realism": realism.as_dict(), "seed": seed, "driver": driver, "skipped": skipped,
                   "corner_refinement": refinement}
    return CalibrationRun(result, compare(result.calibration, d.true_calibration),
                          compare(nominal, d.true_calibration), skipped)
