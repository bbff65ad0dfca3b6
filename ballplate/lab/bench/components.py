"""Figures of single components measured in this process, without a stack: the renderer, the vision, the
drivers' physics step and the planner."""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .samples import PERIOD, stats, timed


def bench_scene(n: int, seed: int = 0) -> tuple[Any, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """The robot's stereo calibration and ``n`` scenes of a 50 Hz sequence: the ball rolling on a circle of
    8 cm radius at ~0.15 m/s (3 mm per frame) on a plate tilting by up to 3 deg, the ball turning as it rolls."""
    from ballplate_common.params import DEFAULT_PARAMS as P
    from ballplate_common.plate import plate_rotation, rot_z
    from ballplate_common.station import StationConfig

    station = StationConfig()
    calib = station.stereo_rig().build()
    rng = np.random.default_rng(seed)
    phase = float(rng.uniform(0, 2 * math.pi))
    scenes = []
    for k in range(n):
        a = phase + 0.0375 * k
        roll, pitch = math.radians(3) * math.sin(0.7 * a), math.radians(3) * math.cos(0.5 * a)
        T = np.eye(4)
        T[:3, :3] = plate_rotation(roll, pitch)
        T[:3, 3] = station.plate_center
        xy = 0.08 * np.array([math.cos(a), math.sin(a)])
        c = T[:3, :3] @ np.array([xy[0], xy[1], P.rho]) + T[:3, 3]
        R = T[:3, :3] @ rot_z(a) @ plate_rotation(0.3 * a, -0.2 * a)
        scenes.append((T, c, R))
    return calib, scenes


def render_ms(n: int, seed: int = 0) -> dict:
    """ms per ``StereoRenderer.render()`` of a 640x480 pair (both views, vignetting and noise)."""
    from hil_sim.renderer import StereoRenderer

    calib, scenes = bench_scene(n + 5, seed)
    r = StereoRenderer(calib, seed=seed)
    it = iter(scenes)
    out = stats(timed(lambda: r.render(*next(it)), n, warmup=5))
    out["image"] = f"{calib.left.width}x{calib.left.height}"
    return out


def vision_ms(n_tracking: int, n_detection: int, seed: int = 0) -> dict:
    """ms per ``StereoBallTracker.process()`` (both images, triangulation, filter), tracking and detection.

    Tracking: consecutive pairs of the moving-ball sequence, each tracked from the previous lock; only pairs
    that were tracked in both images without any Hough re-detection are counted. Detection: the tracker is
    reset (``restore`` of its initial state, not timed) before each pair, so every pair is found by Hough
    search + refinement in both images, then triangulated and the filter initialised."""
    from ballplate_common.params import DEFAULT_PARAMS
    from ballplate_common.vision.pipeline import StereoBallTracker, VisionConfig
    from hil_sim.renderer import StereoRenderer

    n = max(n_tracking, n_detection) + 1
    calib, scenes = bench_scene(n, seed)
    r = StereoRenderer(calib, seed=seed)
    pairs = [(r.render(*s), s[0]) for s in scenes]
    period = 0.02

    tracker = StereoBallTracker(calib, DEFAULT_PARAMS, VisionConfig())
    fresh = tracker.to_dict()
    track_ms, lost, redetected = [], 0, 0
    for k, ((left, right), T) in enumerate(pairs[: n_tracking + 1]):
        t0 = time.perf_counter()
        meas = tracker.process(left, right, T, k * period)
        dt = (time.perf_counter() - t0) * 1e3
        if k == 0:
            continue   # the first pair is a detection
        if meas is None:
            lost += 1
        elif meas.reinitialized or not meas.tracking:
            redetected += 1
        else:
            track_ms.append(dt)

    det_ms, det_failed = [], 0
    for k, ((left, right), T) in enumerate(pairs[:n_detection]):
        tracker.restore(fresh)
        t0 = time.perf_counter()
        meas = tracker.process(left, right, T, k * period)
        dt = (time.perf_counter() - t0) * 1e3
        if meas is None or not meas.reinitialized or meas.views != 2:
            det_failed += 1
        else:
            det_ms.append(dt)
    tracking = stats(track_ms)
    tracking.update({"lost": lost, "redetected": redetected})
    detection = stats(det_ms)
    detection.update({"failed": det_failed})
    return {"tracking": tracking, "detection": detection, "image": f"{calib.left.width}x{calib.left.height}"}


def driver_step_ms(n: int, seed: int = 0) -> dict:
    """ms of ``driver.step(5 ms)`` (physics only, no rendering) of the kinematic and the pybullet driver, the
    same seeded joint motion (small random-phase sinusoids about the home posture, the ball rolling on the
    plate), the two drivers stepped alternately so that the machine's load hits both alike; their median
    ratio is the figure that means something on a loaded machine."""
    from hil_sim.kinematic_robot.driver import KinematicDriverConfig, KinematicRobotDriver
    from hil_sim.pybullet_robot.driver import PybulletDriverConfig, PybulletRobotDriver

    rng = np.random.default_rng(seed)
    amp, freq, phase = rng.uniform(0.004, 0.01, 7), rng.uniform(0.3, 0.8, 7), rng.uniform(0, 2 * np.pi, 7)
    drivers = {"kinematic": KinematicRobotDriver(KinematicDriverConfig(ball_start=(0.02, -0.01))),
               "pybullet": PybulletRobotDriver(PybulletDriverConfig(ball_start=(0.02, -0.01)))}
    times: dict[str, list[float]] = {k: [] for k in drivers}
    try:
        for d in drivers.values():
            d.configure()
            d.activate()
        q0 = {k: d.read().position.copy() for k, d in drivers.items()}
        for i in range(n + 5):
            t = i * PERIOD
            for k, d in drivers.items():
                d.write(q0[k] + amp * np.sin(2 * np.pi * freq * t + phase), None)
                t0 = time.perf_counter()
                d.step(PERIOD)
                if i >= 5:                      # warm-up: first contacts, caches
                    times[k].append((time.perf_counter() - t0) * 1e3)
        # the true ball centre still above the plate (|x|, |y| within it, z near rho): the motion stayed the same
        half = drivers["kinematic"].params.plate_half
        on_plate = {k: bool(np.all(np.abs(d.ground_truth().position[:2]) < half)) for k, d in drivers.items()}
    finally:
        for d in drivers.values():
            try:
                d.shutdown()
            except Exception:
                pass
    kin, pyb = stats(times["kinematic"]), stats(times["pybullet"])
    return {"kinematic_step_ms": kin, "pybullet_step_ms": pyb,
            "kinematic_vs_pybullet_median_ratio": kin["median"] / pyb["median"],
            "period_ms": PERIOD * 1e3, "ball_on_plate": on_plate}


def plan_ms(n: int, seed: int = 0) -> dict:
    """ms per ``plan()`` in each mode over ``n`` seeded random (start, goal, goal orientation) problems."""
    from scipy.spatial.transform import Rotation

    from ballplate_common.planner import MODES, PlanningError, plan

    rng = np.random.default_rng(seed)
    problems = [(rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.1, 0.1, 2),
                 Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()) for _ in range(n)]
    out: dict[str, Any] = {"problems": n, "seed": seed}
    for mode in MODES:
        ms, failed = [], 0
        plan(*problems[0], mode=mode)   # warm-up (imports, caches)
        for start, goal, R in problems:
            t0 = time.perf_counter()
            try:
                plan(start, goal, R, mode=mode)
            except PlanningError:
                failed += 1
                continue
            ms.append((time.perf_counter() - t0) * 1e3)
        out[mode] = {**stats(ms), "failed": failed}
    return out


def servo_ik_us(n: int) -> dict:
    """us per servo IK solve (``solve_plate_orientation``, warm-started from the last solution, nullspace
    towards home: the servo's per-tick call) with each kinematics engine, on the iiwa station and on the FR3
    from its description, along the same slowly varying tilt sequence, the engines alternating tick by tick
    so that the machine's load hits both alike; their median ratio is the figure that means something on a
    loaded machine. ``max_joint_difference_rad``: the largest difference between the engines' solutions."""
    from ballplate_common.arm import ArmSetup, station_description
    from ballplate_common.kinematics import rpy_matrix
    from ballplate_common.plate import plate_rotation
    from ballplate_common.station import StationConfig
    from hil_sim.franka_robot.config import fr3_description

    tool = np.eye(4)
    tool[:3, :3] = rpy_matrix(math.pi, 0.0, 0.0)
    arms = {"iiwa": station_description(StationConfig(), "bench"),
            "fr3": fr3_description((0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, 0.0), tool)}
    tilts = [plate_rotation(0.15 * math.sin(0.011 * k), 0.15 * math.cos(0.017 * k)) for k in range(n)]
    out: dict[str, Any] = {"solves": n}
    for name, desc in arms.items():
        setups = {e: ArmSetup.from_description(desc, e) for e in ("numpy", "pinocchio")}
        q = {e: s.home.copy() for e, s in setups.items()}
        times: dict[str, list[float]] = {e: [] for e in setups}
        worst = 0.0
        for R in tilts:
            for e, s in setups.items():
                t0 = time.perf_counter()
                res = s.arm.solve_pose(R, s.plate_center, q[e], q_comfort=s.home, nullspace_gain=0.2,
                                       max_iterations=20)
                times[e].append((time.perf_counter() - t0) * 1e6)
                q[e] = res.q
            worst = max(worst, float(np.max(np.abs(q["numpy"] - q["pinocchio"]))))
        out[name] = {"numpy": stats(times["numpy"]),
                     "numpy_vs_pinocchio_median_ratio": float(np.median(times["numpy"]) / np.median(times["pinocchio"])),
                     "max_joint_difference_rad": worst,
                     "pinocchio": stats(times["pinocchio"]) | {"version": setups["pinocchio"].arm.engine_note}}
    return out
