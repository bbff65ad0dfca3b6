"""Issue 14's cheap cuts keep their results: the closed-form quaternion and geodesic distance against scipy, the
buffered ground_truth.csv writer against the former flush-per-row one (byte for byte) and across SIGTERM, the
vision's caches and written-out forms against the numpy calls they replace (bit for bit: a lockstep run's
trajectory stays identical), and the process settings
(:mod:`ballplate_runtime.realtime`: paced gc, scheduling with its fallbacks) in child processes."""
from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ballplate_common.rotations import geodesic_distance, quaternion_wxyz
from hil_sim.driver import GroundTruthSample
from hil_sim.ground_truth import HEADER, GroundTruthWriter, read_ground_truth


# ------------------------------------------------------------------------------------------- rotations
def _rotations() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    Rs = list(Rotation.random(3000, random_state=1).as_matrix())
    Rs += [Rotation.from_rotvec(v).as_matrix() for v in rng.normal(size=(300, 3)) * 1e-5]          # near identity
    Rs += [Rotation.from_rotvec(v / np.linalg.norm(v) * math.pi * (1 - 1e-9)).as_matrix()         # near pi
           for v in rng.normal(size=(300, 3))]
    Rs += [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    return Rs


def _scipy_wxyz(R: np.ndarray) -> np.ndarray:
    """What SimulatedDriver.ground_truth computed before (scipy, w >= 0)."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def test_quaternion_is_scipys_bit_for_bit():
    for R in _rotations():
        q = np.array(quaternion_wxyz(R))
        assert q[0] >= 0
        np.testing.assert_array_equal(q, _scipy_wxyz(R))


def test_geodesic_distance_matches_the_scipy_form():
    def old(R, Rd):
        q = Rotation.from_matrix(np.asarray(R).T @ np.asarray(Rd)).as_quat()
        return 2.0 * math.atan2(float(np.linalg.norm(q[:3])), abs(float(q[3])))
    Rs = _rotations()
    for A, B in zip(Rs, Rs[1:] + Rs[:1]):
        assert geodesic_distance(A, B) == old(A, B)          # bit for bit on rotation matrices
        assert geodesic_distance(A, A) == old(A, A)


# ------------------------------------------------------------------------------------------- ground truth
class _FlushPerRowWriter:
    """The writer as it was before issue 14 (one write and one flush per row), as the reference."""

    def __init__(self, path: Path):
        self._f = open(path, "w", buffering=1, newline="")
        self._f.write(HEADER + "\n")
        self._f.flush()

    def write(self, s: GroundTruthSample) -> None:
        vals = (s.stamp, *s.position, *s.quaternion, s.plate_roll, s.plate_pitch)
        self._f.write(",".join(repr(float(v)) if math.isfinite(float(v)) else "nan" for v in vals) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _samples(n: int) -> list[GroundTruthSample]:
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        pos = rng.normal(scale=0.1, size=3)
        if k % 97 == 5:
            pos[1] = math.nan
        if k % 89 == 7:
            pos[0] = -0.0
        if k % 83 == 11:
            pos[2] = 1e-300
        q = np.array(quaternion_wxyz(Rotation.random(random_state=k).as_matrix()))
        out.append(GroundTruthSample(0.005 * k, pos, q, float(rng.normal(scale=0.1)), float(rng.normal(scale=0.1)),
                                     np.eye(4), np.zeros(3)))
    return out


def test_buffered_writer_writes_the_same_bytes(tmp_path):
    samples = _samples(1234)
    old, new = _FlushPerRowWriter(tmp_path / "old.csv"), GroundTruthWriter(tmp_path / "new.csv", flush_every=200)
    for s in samples:
        old.write(s)
        new.write(s)
    old.close()
    new.close()
    assert (tmp_path / "new.csv").read_bytes() == (tmp_path / "old.csv").read_bytes()
    table = read_ground_truth(tmp_path / "new.csv")
    assert len(table) == len(samples) == new.rows


def test_buffered_writer_flushes_every_n_rows(tmp_path):
    w = GroundTruthWriter(tmp_path / "gt.csv", flush_every=10)
    samples = _samples(25)
    for s in samples[:9]:
        w.write(s)
    assert (tmp_path / "gt.csv").read_text() == HEADER + "\n"      # buffered
    w.write(samples[9])
    assert len(read_ground_truth(tmp_path / "gt.csv")) == 10       # the 10th row flushed all ten, whole
    for s in samples[10:]:
        w.write(s)
    assert len(read_ground_truth(tmp_path / "gt.csv")) == 20
    w.close()
    assert len(read_ground_truth(tmp_path / "gt.csv")) == 25       # close writes the rest


_WRITER_UNTIL_SIGTERM = textwrap.dedent("""
    import sys, numpy as np
    from ballplate_runtime.bus import stop_on_signals
    from hil_sim.driver import GroundTruthSample
    from hil_sim.ground_truth import GroundTruthWriter
    stop = stop_on_signals()          # what the robot process uses: the loop ends between rows
    w = GroundTruthWriter(sys.argv[1])
    k = 0
    while not stop.is_set():
        w.write(GroundTruthSample(0.005 * k, np.array([k, 0.0, 0.035]), np.array([1.0, 0, 0, 0]), 0.0, 0.0,
                                  np.eye(4), np.zeros(3)))
        k += 1
        if k == 500:
            print("ready", flush=True)
        stop.wait(0.0002)
    w.close()
    print(k, flush=True)
""")


def test_rows_survive_sigterm(tmp_path):
    path = tmp_path / "gt.csv"
    p = subprocess.Popen([sys.executable, "-c", _WRITER_UNTIL_SIGTERM, str(path)], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "ready"
    p.terminate()
    out, _ = p.communicate(timeout=60)
    written = int(out.strip())
    table = read_ground_truth(path)
    assert written >= 500 and len(table) == written              # every row, none partial
    np.testing.assert_array_equal(table.position[:, 0], np.arange(written))


# ------------------------------------------------------------------------------------------- vision
def test_sphere_basis_cross_product_is_numpys_bit_for_bit():
    from ballplate_common.vision.stereo import SphereView

    rng = np.random.default_rng(4)
    for _ in range(2000):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.1
        v = SphereView(d / np.linalg.norm(d), 0.05)
        e1, e2 = v.basis()
        np.testing.assert_array_equal(e2, np.cross(v.direction, e1))


def test_cam_from_world_cached_inverse_is_a_copy():
    from ballplate_common.station import StationConfig
    from ballplate_common.vision.stereo import cam_from_world

    calib = StationConfig().stereo_rig().build()
    a = cam_from_world(calib, "left")
    np.testing.assert_array_equal(a, np.linalg.inv(calib.world_from_left))
    a[:] = 0.0                                          # a caller's changes never reach the cache
    np.testing.assert_array_equal(cam_from_world(calib, "left"), np.linalg.inv(calib.world_from_left))
    np.testing.assert_array_equal(cam_from_world(calib, "right"), np.linalg.inv(calib.world_from_right))


def test_the_dot_searchs_ray_grid_is_pixels_to_rays_bit_for_bit():
    """The marked ball's dot search slices one per-camera grid of pixel rays instead of undistorting its window
    anew each frame: the same values, with and without lens distortion, in any window."""
    from ballplate_common.camera import CameraIntrinsics
    from ballplate_common.vision.orientation import _ray_grid
    from ballplate_common.vision.stereo import pixels_to_rays

    rng = np.random.default_rng(5)
    for dist in ((), (-0.12, 0.05, 0.001, -0.0008, 0.0)):
        intr = CameraIntrinsics(640, 480, 600.0, 601.0, 319.5, 239.5, dist)
        grid = _ray_grid(intr)
        assert grid.shape == (480, 640, 3) and not grid.flags.writeable and _ray_grid(intr) is grid
        for _ in range(30):
            x0, y0 = int(rng.integers(0, 560)), int(rng.integers(0, 400))
            x1, y1 = x0 + int(rng.integers(8, 80)), y0 + int(rng.integers(8, 80))
            uu, vv = np.meshgrid(np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float))
            np.testing.assert_array_equal(grid[y0:y1, x0:x1].reshape(-1, 3),
                                          pixels_to_rays(intr, np.column_stack((uu.ravel(), vv.ravel()))))


def test_filter_matrices_cached_per_dt():
    from ballplate_common.vision.filter import BallFilter, FilterConfig

    for model in ("cv", "ca"):
        f = BallFilter(FilterConfig(model=model))
        for dt in (0.02, 0.02, 0.013, 0.0):
            for got, want in zip(f._matrices(dt), f._compute_matrices(dt)):
                np.testing.assert_array_equal(got, want)
        assert f._matrices(0.02)[0] is f._matrices(0.02)[0]


# ------------------------------------------------------------------------------------------- process settings
def _child(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout + r.stderr


def test_paced_gc_freezes_and_collects_only_when_stepped():
    out = _child("""
        import gc, logging
        logging.basicConfig(level="INFO")
        from ballplate_runtime import realtime
        p = realtime.pace_gc(logging.getLogger("t"), every=10, full_every=30)
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        for _ in range(30):
            [[] for _ in range(1000)]          # allocations that would trigger automatic collections
            realtime.gc_step()
        assert p.collections == 3, p.collections
        summary = realtime.end_gc()
        assert gc.isenabled() and summary["collections"] == 3 and summary["steps"] == 30
        realtime.gc_step()                     # no pacer: a no-op
        print("ok")
    """)
    assert "ok" in out and "start-up heap frozen" in out and "3 paced collections over 30 loop steps" in out


def test_scheduling_applies_or_falls_back_with_a_log_line():
    out = _child("""
        import logging, os
        logging.basicConfig(level="INFO")
        from ballplate_runtime.realtime import apply_scheduling
        log = logging.getLogger("t")
        off = apply_scheduling(log, "servo", priority=10, cpus=[0], clock="lockstep")
        assert off == {"priority": 0, "policy": "other", "cpus": None}
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
        bad = apply_scheduling(log, "servo", cpus=[4096])            # no such CPU: stays on all of them
        assert bad["cpus"] is None
        import zenoh
        quiet = zenoh.Config.from_json5('{"scouting": {"multicast": {"enabled": false}, "gossip": {"enabled": '
                                        'false}}, "listen": {"endpoints": []}}')   # alone: nothing to find
        session = zenoh.open(quiet)                                  # its runtime threads: app-0, net-0, ...
        from ballplate_runtime.realtime import BUS_THREAD_NAMES
        def bus():
            return [int(t) for t in os.listdir("/proc/self/task")
                    if open(f"/proc/self/task/{t}/comm").read().strip().startswith(BUS_THREAD_NAMES)]
        import time
        deadline = time.monotonic() + 30
        while not bus() and time.monotonic() < deadline:             # (spawned as the runtime starts)
            time.sleep(0.05)
        before = bus()
        on = apply_scheduling(log, "servo", priority=5)
        if on["priority"]:                                           # root / CAP_SYS_NICE here
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 5
            assert before and on["bus_threads"] >= len(before)
            assert all(os.sched_getscheduler(t) == os.SCHED_FIFO for t in before)
        else:
            assert os.sched_getscheduler(0) == os.SCHED_OTHER
        session.close()
        print("applied" if on["priority"] else "refused")
    """)
    assert "real-time scheduling and CPU affinity are off in lockstep" in out
    assert "CPU affinity [4096] not applied" in out
    assert ("loop thread under SCHED_FIFO priority 5" in out) if "applied" in out else ("not permitted" in out)


def test_a_background_thread_is_niced_alone():
    """The recorders' writer threads in a realtime run: that thread's nice goes up, the process's other
    threads (and the processes it starts) keep theirs."""
    out = _child("""
        import logging, os, threading
        logging.basicConfig(level="INFO")
        from ballplate_runtime.realtime import BACKGROUND_NICE, background_thread
        base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        seen = {}
        def work():
            seen["ok"] = background_thread(logging.getLogger("t"), "writer")
            seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        t = threading.Thread(target=work)
        t.start(); t.join()
        assert seen["ok"] and seen["nice"] == max(BACKGROUND_NICE, base), seen
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base
        print("nice", seen["nice"], "main", base)
    """)
    assert "writer: background thread (nice" in out and "main" in out


def test_single_thread_opencv():
    out = _child("""
        import logging, cv2
        logging.basicConfig(level="INFO")
        from ballplate_runtime.realtime import single_thread_opencv
        assert single_thread_opencv(logging.getLogger("t"))
        assert cv2.getNumThreads() == 1
        print("ok")
    """)
    assert "OpenCV threads:" in out and "-> 1" in out
