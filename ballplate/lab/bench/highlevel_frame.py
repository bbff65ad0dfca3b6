"""One high-level frame offline (vision to the ``put`` of its outputs) on rendered views of a perfect plant."""
from __future__ import annotations

import time

import numpy as np

from .processes import free_endpoint, spawn_helper, stop_processes
from .samples import stats


def highlevel_frame_ms(n_frames: int, scenario: str = "paper-test-1", seed: int = 0, opencv_threads: int = 1,
                       ball: str = "plain") -> dict:
    """ms per high-level frame (``HighLevel.on_frame``: vision, filter, phase machine, control, allocation,
    plus encoding and ``put`` of its setpoint, estimate and status on a Zenoh session connected to a router
    in another process), offline on rendered views of ``scenario`` as the launcher configures it.

    The views come from a perfect plant, rendered before each frame (untimed): the ball at rest at the start
    until the high level plans, then exactly on its reference (``maneuver.reference``) and rolling without
    slipping; the plate at the previous frame's setpoint tilt through the arm's IK (the joint state the frame
    gets). So acquisition, planning, tracking, settling and corrections all run as in a stack run, without a
    stack. ``wall`` is ``perf_counter`` per frame, ``cpu`` ``process_time`` (all threads of this process: an
    OpenCV pool spinning shows there); ``by_phase`` the wall medians per phase the frame started in.
    ``opencv_threads``: OpenCV's thread count meanwhile (1, as the high-level process sets it; restored after).
    ``ball``: ``plain`` (position vision and odometry) or ``marked`` (``run``'s default: its coded dots are read
    for the orientation every frame too).
    No run directory: estimates.csv and checkpoints (file I/O) are not part of the figure."""
    import cv2
    import zenoh

    from ballplate_common import keys
    from ballplate_common import messages as m
    from ballplate_common.kinematics import rotation_exp
    from ballplate_common.station import StationConfig
    from ballplate_runtime.bus import BusConfig
    from ballplate.scenarios import RunConfig
    from hil_sim.renderer import Appearance, StereoRenderer
    from services.highlevel.config import HighLevelConfig
    from services.highlevel.service import HighLevel

    run = RunConfig.build(scenario, seed=seed, ball=ball)
    cfg = HighLevelConfig.from_dict({**run.highlevel_config(""), "clock": "lockstep", "run_dir": ""})
    station = StationConfig()
    calib = station.stereo_rig().build()
    renderer = StereoRenderer(calib, seed=seed,
                              appearance=Appearance(marker_pattern="coded") if ball == "marked" else None)
    core = HighLevel(cfg)
    if not core.set_calibration(calib.to_msg()):
        raise RuntimeError("the high level refused the rig's calibration")
    arm = core.arm
    names = list(arm.joint_names)
    rho = cfg.params.rho
    period = cfg.frame_period
    q = np.asarray(station.home_q, float)
    ball_p = np.array([*run.start, rho])               # the ball centre, plate frame
    vel = np.zeros(2)
    R_pb = np.asarray(run.initial_rotation, float).reshape(3, 3)   # ball body -> plate
    tilt = (0.0, 0.0)
    endpoint = free_endpoint()
    router = spawn_helper("router_process", endpoint)
    session = None
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(opencv_threads)
    try:
        session = zenoh.open(BusConfig(connect=[endpoint]).zenoh_config())
        ns = BusConfig(connect=[endpoint]).namespace
        pubs = {spec.name: session.declare_publisher(spec.key(ns), congestion_control=zenoh.CongestionControl.BLOCK)
                for spec in (keys.PLATE_SETPOINT, keys.BALL_ESTIMATE, keys.HIGHLEVEL_STATUS)}
        time.sleep(0.3)   # routes established
        wall, cpu, phases = [], [], []
        for k in range(n_frames + 5):
            stamp = (k + 1) * period
            ik = arm.solve_plate_orientation(tilt, q, station.plate_center)
            q = ik.q
            T = arm.world_from_plate(q)
            mnv = core.maneuver
            if mnv is not None and core.phase not in ("acquiring", "planning", "stopped"):
                p, v, _ = mnv.reference.sample(max(0.0, stamp - mnv.t0))
                ball_p[:2], vel = p, v
            else:
                vel = np.zeros(2)
            # rolling without slipping on the plate: body angular velocity (-vy, vx, 0) / rho (plate frame)
            R_pb = rotation_exp(np.array([-vel[1], vel[0], 0.0]) * (period / rho)) @ R_pb
            left, right = renderer.render(T, T[:3, :3] @ ball_p + T[:3, 3], T[:3, :3] @ R_pb)
            img = m.StereoImagePair(stamp=stamp, width=calib.left.width, height=calib.left.height,
                                    left=left.tobytes(), right=right.tobytes())
            js = m.JointState(stamp=stamp, name=names, position=[float(x) for x in q], velocity=[0.0] * len(q),
                              effort=[0.0] * len(q))
            phase = core.phase
            c0, t0 = time.process_time(), time.perf_counter()
            sp = core.on_frame(img, js, stamp)
            if sp is not None:
                pubs[keys.PLATE_SETPOINT.name].put(m.encode(sp))
            if core.last_estimate_msg is not None:
                pubs[keys.BALL_ESTIMATE.name].put(m.encode(core.last_estimate_msg))
            if core.last_status is not None:
                pubs[keys.HIGHLEVEL_STATUS.name].put(m.encode(core.last_status))
            dt, dc = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
            if sp is not None:
                tilt = (float(sp.roll), float(sp.pitch))
            if k >= 5:   # warm-up (first detection, imports, caches)
                wall.append(dt)
                cpu.append(dc)
                phases.append(phase)
        for pub in pubs.values():
            pub.undeclare()
    finally:
        cv2.setNumThreads(threads_before)
        if session is not None:
            session.close()
        stop_processes(router)
    by_phase = {}
    for ph in dict.fromkeys(phases):
        sel = [w for w, p in zip(wall, phases) if p == ph]
        by_phase[ph] = {"n": len(sel), "median": float(np.median(sel))}
    out = {"wall": stats(wall), "cpu": stats(cpu), "by_phase": by_phase, "scenario": scenario,
           "final_phase": core.phase, "image": f"{calib.left.width}x{calib.left.height}", "ball": ball,
           "opencv_threads": opencv_threads}
    return out
