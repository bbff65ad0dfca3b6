"""The run's 3D/time-series record: a bus listener in the launcher process that streams to ``recording.rrd``.

It subscribes to ground truth, joint states, the stereo calibration, estimates, high-level status, plate
setpoints and the stereo images; it is not a lockstep participant (it never slows the simulated clock). Zenoh
callbacks only enqueue (bounded: when the writer falls behind, samples are dropped and counted, never queued
without limit; the 200 Hz joint states and the 50 Hz images are thinned in the callback); one writer thread
owns the rerun stream, so the time line (thread-local in rerun) is consistent. :meth:`Recorder.close` drains
the queue, logs the final path and flushes/closes the file, so a stopped run leaves a complete ``.rrd``.
The file carries a blueprint (:func:`blueprint`): it opens on the 3D scene, both cameras and the errors.

Entities (world frame = the arm's base, metres):
``world/arm/<link>`` (each URDF link's pose, forward kinematics of the measured joint states; its
``visual`` child is the URDF's mesh when the mesh files are installed (pybullet_data), else a capsule to the
next joint), ``world/camera/left|right`` (the camera's pose and pinhole: the run's calibration file when it has one
(``run --calibration``, what the vision uses), else the published calibration, the station's nominal head until
it arrives; ``image`` under each), ``world/plate`` (the plate: its centre from
the arm's kinematics, its tilt from ground truth; children are in the plate frame), ``world/plate/box``,
``world/plate/ball/true`` (sphere wireframe + body axes, the marked ball's dots when the run has it),
``world/plate/ball/estimate`` (the high level's position and odometry orientation), ``world/plate/reference``,
``world/plate/plan`` (thin red line on top), ``world/plate/plan/corrections``, ``world/plate/path`` (the actual
path, a wide translucent band under the plan: both stay visible where they coincide), ``errors/*``,
``plate/roll``, ``plate/pitch``, ``setpoint/*``, ``arm/joints``, ``log/phase``.
"""
from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ballplate_common import keys
from ballplate_common import messages as msgs
from ballplate_common.camera import StereoCalibration
from ballplate_common.params import DEFAULT_PARAMS, BallPlateParams
from ballplate_common.plate import plate_rotation
from ballplate_common.rotations import geodesic_distance
from ballplate_common.station import DEFAULT_STATION, StationConfig

from ballplate_runtime.bus import Event, Node
from ballplate_runtime.realtime import background_thread
from .report import load_plan_polylines

log = logging.getLogger("ballplate.recorder")

_STOP = object()
TIMELINE = "sim_time"
SIDES = ("left", "right")
MESH_TYPES = {".stl": "model/stl", ".obj": "model/obj", ".glb": "model/gltf-binary", ".gltf": "model/gltf+json"}
LINK_RADIUS = 0.06          # m, capsule radius of a link drawn without its mesh (the iiwa's links are ~12 cm wide)
IMAGE_PLANE = 0.12          # m, how far in front of each camera its frustum's image is drawn in 3D


def _quat_xyzw(q_wxyz: list[float]) -> list[float]:
    w, x, y, z = q_wxyz
    return [x, y, z, w]


def _quat_matrix(q_wxyz: list[float]) -> np.ndarray:
    w, x, y, z = q_wxyz
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def blueprint() -> rrb.Blueprint:
    """The layout the recording opens in: the 3D scene (arm, plate, ball, cameras) on the left; the two camera
    views (images with the plate's entities projected onto them) over the time series on the right."""
    overlay = ["$origin/**", "/world/plate/**"]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="stack"),
            rrb.Vertical(
                rrb.Horizontal(rrb.Spatial2DView(origin="world/camera/left", contents=overlay, name="left camera"),
                               rrb.Spatial2DView(origin="world/camera/right", contents=overlay, name="right camera")),
                rrb.Tabs(rrb.TimeSeriesView(origin="errors", name="errors"),
                         rrb.TimeSeriesView(origin="/", contents=["/plate/**", "/setpoint/**"], name="plate angles"),
                         rrb.TimeSeriesView(origin="arm", name="joints")),
                row_shares=[1, 1]),
            column_shares=[3, 2]),
        collapse_panels=True)


def link_visuals(urdf: str | Path, links: list[str]) -> dict[str, tuple[np.ndarray, Path | None]]:
    """Per link: (link_from_visual 4x4, mesh file or None). The URDF's visual mesh, or its STL sibling (the
    collision mesh of the same shape, which rerun reads without the OBJ's material file); None when the mesh
    files are not installed (the bundled URDF of a core install has none beside it)."""
    from ballplate_common.kinematics import rpy_matrix

    root = ET.parse(str(urdf)).getroot()
    base = Path(urdf).parent
    out: dict[str, tuple[np.ndarray, Path | None]] = {}
    for link in root.findall("link"):
        name = link.get("name", "")
        if name not in links:
            continue
        T, mesh = np.eye(4), None
        vis = link.find("visual")
        if vis is not None:
            o = vis.find("origin")
            if o is not None:
                T[:3, :3] = rpy_matrix(*(float(v) for v in o.get("rpy", "0 0 0").split()))
                T[:3, 3] = [float(v) for v in o.get("xyz", "0 0 0").split()]
            m = vis.find("geometry/mesh")
            if m is not None and m.get("filename"):
                f = base / m.get("filename", "").removeprefix("package://")
                for cand in (f.with_suffix(".stl"), f):
                    if cand.suffix.lower() in MESH_TYPES and cand.is_file():
                        mesh = cand
                        break
        out[name] = (T, mesh)
    return out


class Recorder:
    """Streams a run to ``<run_dir>/recording.rrd``. ``attach(node)`` subscribes; ``close()`` finishes the file."""

    def __init__(self, run_dir: str | Path, *, image_every: int = 10, gt_every: int = 4, path_every: int = 10,
                 arm_every: int = 10, path_points: int = 3000, queue_size: int = 4000,
                 params: BallPlateParams = DEFAULT_PARAMS, station: StationConfig = DEFAULT_STATION,
                 app_id: str = "ballplate", background: bool = False):
        self.run_dir = Path(run_dir)
        self.background = background      # the writer thread niced behind the stack (realtime runs)
        self.path = self.run_dir / "recording.rrd"
        self.params = params
        self.station = station
        self.image_every, self.gt_every, self.path_every = max(1, image_every), max(1, gt_every), max(1, path_every)
        self.arm_every = max(1, arm_every)
        self.dropped = 0
        self.logged: dict[str, int] = {"ground_truth": 0, "ball_estimate": 0, "highlevel_status": 0,
                                       "stereo_images": 0, "plate_setpoint": 0, "plan": 0, "joint_state": 0,
                                       "calibration": 0}
        self.cpu_time = 0.0               # s of CPU the writer thread spent (rerun's own threads not included)
        self._n_gt = self._n_img = self._n_js = 0
        self._q: "queue.Queue[Any]" = queue.Queue(maxsize=queue_size)
        self._path: deque[tuple[float, float]] = deque(maxlen=path_points)
        self._path_logged_at = -math.inf
        self._true_xy: tuple[float, float] | None = None
        self._reference: tuple[float, float] | None = None
        self._phase: str | None = None
        self._plan_mtime: float | None = None
        self._closed = False
        self._lock = threading.Lock()
        self.arm = station.arm_model()
        self._plate_center = np.asarray(station.plate_center, float)   # until a joint state gives it
        self._goal_R, self._marked, self._cal_file = self._run_config()
        # lockstep runs are often far slower than the wall clock: rerun's default 200 ms flush would write a
        # small chunk (each with its Arrow schema) per entity every 200 ms of wall time; 2 s cuts the file
        # (measured: docs in the report) at no cost to a file nobody watches live
        self.rec = rr.RecordingStream(app_id, batcher_config=rr.ChunkBatcherConfig(flush_tick=2.0,
                                                                                  flush_num_bytes=4 << 20))
        self.rec.save(str(self.path))          # before logging: the file is streamed to as we go
        self.rec.send_blueprint(blueprint())
        self._log_static()
        self._thread = threading.Thread(target=self._work, name="recorder", daemon=True)
        self._thread.start()

    def _run_config(self) -> tuple[np.ndarray | None, bool, StereoCalibration | None]:
        """From the run's ``run.json`` (written before the recorder): the goal orientation, whether the ball is
        the marked one, and the calibration file the vision uses (``run --calibration``), if any."""
        try:
            cfg = json.loads((self.run_dir / "run.json").read_text())
        except (OSError, json.JSONDecodeError):
            return None, False, None
        R = cfg.get("goal_rotation")
        cal = None
        if cfg.get("calibration"):     # a StereoCalibration message as a dict, as the high level's config has it
            import msgspec

            try:
                cal = StereoCalibration.from_msg(msgspec.convert(cfg["calibration"], msgs.StereoCalibrationMsg))
            except (msgspec.ValidationError, ValueError) as exc:   # `run` checked it; fall back to the bus's
                log.warning("recorder: the run's calibration is not drawn: %s", exc)
        return (np.asarray(R, float).reshape(3, 3) if R is not None else None), cfg.get("ball") == "marked", cal

    # ------------------------------------------------------------------ bus side (Zenoh threads)
    def attach(self, node: Node) -> None:
        for spec in (keys.GROUND_TRUTH, keys.BALL_ESTIMATE, keys.HIGHLEVEL_STATUS, keys.PLATE_SETPOINT,
                     keys.STEREO_CALIBRATION):
            node.subscribe(spec, self.offer)
        node.subscribe(keys.STEREO_IMAGES, lambda ev: self._offer_every(ev, "_n_img", self.image_every))
        node.subscribe(keys.JOINT_STATE, lambda ev: self._offer_every(ev, "_n_js", self.arm_every))

    def offer(self, ev: Event) -> None:
        """Hand one event to the writer (drops and counts when the writer is behind)."""
        if self._closed:
            return
        try:
            self._q.put_nowait(ev)
        except queue.Full:
            with self._lock:
                self.dropped += 1

    def _offer_every(self, ev: Event, counter: str, every: int) -> None:
        """Offer the 1st, (every+1)th, ... sample of a stream counted in attribute ``counter``."""
        with self._lock:
            n = getattr(self, counter) + 1
            setattr(self, counter, n)
            keep = (n - 1) % every == 0
        if keep:
            self.offer(ev)

    # ------------------------------------------------------------------ writer thread
    def _work(self) -> None:
        if self.background:
            background_thread(log, "rerun recorder")
        next_plan_check = 0.0
        try:
            while True:
                try:
                    item = self._q.get(timeout=0.25)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    try:  # last plan version and the whole path, at the last time logged
                        self._check_plan()
                        self._log_path()
                    except Exception:
                        log.exception("recorder: final log failed")
                    break
                try:
                    if item is not None:
                        self._handle(item)
                    if time.monotonic() >= next_plan_check:
                        next_plan_check = time.monotonic() + 0.5
                        self._check_plan()
                except Exception:  # a recording problem must never take the run down
                    log.exception("recorder: failed to log an event")
        finally:
            self.cpu_time = time.thread_time()

    def _handle(self, ev: Event) -> None:
        msg = ev.msg
        if isinstance(msg, msgs.StereoCalibrationMsg):   # static: the cameras do not move
            if self._cal_file is None:                    # else the vision's own calibration file is drawn
                self._log_cameras(StereoCalibration.from_msg(msg))
            self.logged["calibration"] += 1
            return
        self.rec.set_time(TIMELINE, duration=float(msg.stamp))
        if isinstance(msg, msgs.GroundTruth):
            self._on_ground_truth(msg)
        elif isinstance(msg, msgs.JointState):
            self._on_joints(msg)
        elif isinstance(msg, msgs.BallEstimate):
            self._on_estimate(msg)
        elif isinstance(msg, msgs.HighLevelStatus):
            self._on_status(msg)
        elif isinstance(msg, msgs.StereoImagePair):
            self._on_images(msg)
        elif isinstance(msg, msgs.PlateSetpoint):
            self.rec.log("setpoint/roll", rr.Scalars(msg.roll))
            self.rec.log("setpoint/pitch", rr.Scalars(msg.pitch))
            self.logged["plate_setpoint"] += 1

    def _log_static(self) -> None:
        p = self.params
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world/plate/box", rr.Boxes3D(half_sizes=[[p.plate_half, p.plate_half, p.plate_thickness / 2]],
                                                   centers=[[0.0, 0.0, -p.plate_thickness / 2]],
                                                   colors=[[150, 150, 160]]), static=True)
        w = p.workspace_half
        square = [[-w, -w, 0.0005], [w, -w, 0.0005], [w, w, 0.0005], [-w, w, 0.0005], [-w, -w, 0.0005]]
        self.rec.log("world/plate/workspace", rr.LineStrips3D([square], colors=[[90, 90, 90]], radii=0.0008),
                     static=True)
        # a wireframe sphere turns with the ball (a point would not show its rotation)
        self.rec.log("world/plate/ball/true/sphere", rr.Ellipsoids3D(half_sizes=[[p.rho] * 3], colors=[[40, 90, 220]],
                                                                     fill_mode="MajorWireframe"), static=True)
        axes = np.eye(3) * p.rho * 1.4
        rgb = [[230, 40, 40], [40, 200, 40], [40, 40, 230]]
        self.rec.log("world/plate/ball/true/axes", rr.Arrows3D(vectors=axes, colors=rgb), static=True)
        self.rec.log("world/plate/ball/estimate/axes", rr.Arrows3D(vectors=axes * 0.8, colors=rgb, radii=0.0006),
                     static=True)
        if self._marked:
            from ballplate_common.vision.orientation import MARKERS

            self.rec.log("world/plate/ball/true/markers", rr.Points3D(
                [m.direction * p.rho for m in MARKERS], radii=[p.rho * m.radius_rad * 0.8 for m in MARKERS],
                colors=[[int(255 * m.gain)] * 3 for m in MARKERS], labels=[m.name for m in MARKERS],
                show_labels=False), static=True)
        self._log_arm_geometry()
        base = self.arm.base
        self.rec.log(f"world/arm/{self.arm.link_names[0]}", rr.Transform3D(translation=base[:3, 3],
                                                                           mat3x3=base[:3, :3]), static=True)
        self.rec.log("world/plate/ball/estimate/centre", rr.Points3D([[0.0, 0.0, 0.0]], radii=p.rho * 0.3,
                                                                     colors=[[250, 160, 20]]), static=True)
        # the calibration file the vision uses, else the nominal head until the published calibration replaces it
        self._log_cameras(self._cal_file or self.station.stereo_rig().build())
        self.rec.log("arm/joints", rr.SeriesLines(names=self.arm.joint_names), static=True)

    def _log_arm_geometry(self) -> None:
        """Each link's shape, static, in its own frame: the URDF's mesh, else a capsule from the link's origin
        to the next joint's (the last to the flange)."""
        visuals = link_visuals(self.arm.urdf_path, self.arm.link_names)
        q0 = np.asarray(self.station.home_q, float)
        frames = self.arm.link_frames(q0)
        flange = frames[-1] @ self.station.tool
        for i, name in enumerate(self.arm.link_names):
            T, mesh = visuals.get(name, (np.eye(4), None))
            path = f"world/arm/{name}/visual"
            if mesh is not None:
                if not np.allclose(T, np.eye(4)):
                    self.rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
                self.rec.log(path, rr.Asset3D(path=mesh, media_type=MESH_TYPES[mesh.suffix.lower()],
                                              albedo_factor=[235, 120, 40] if i % 2 else [200, 200, 205]),
                             static=True)
                continue
            nxt = frames[i + 1] if i + 1 < len(frames) else flange
            d = (np.linalg.inv(frames[i]) @ nxt)[:3, 3]        # the next joint's origin in this link's frame
            length = float(np.linalg.norm(d))
            if length < 1e-6:
                continue
            z = d / length   # rotate the capsule's +z onto d (half-way quaternion; d = -z is not an iiwa link)
            h = np.array([0.0, 0.0, 1.0]) + z
            q = np.r_[np.cross([0.0, 0.0, 1.0], h), np.dot([0.0, 0.0, 1.0], h)]
            self.rec.log(path, rr.Capsules3D(lengths=[length], radii=[LINK_RADIUS], translations=[[0.0, 0.0, 0.0]],
                                             quaternions=[q / np.linalg.norm(q)],
                                             colors=[[235, 120, 40] if i % 2 else [200, 200, 205]]), static=True)

    def _log_cameras(self, cal: StereoCalibration) -> None:
        for side in SIDES:
            intr, T = (cal.left, cal.world_from_left) if side == "left" else (cal.right, cal.world_from_right)
            path = f"world/camera/{side}"
            self.rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
            self.rec.log(path, rr.Pinhole(image_from_camera=intr.K, resolution=[intr.width, intr.height],
                                          camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=IMAGE_PLANE),
                         static=True)

    def _on_joints(self, msg: msgs.JointState) -> None:
        if len(msg.position) != self.arm.dof:
            return
        q = np.asarray(msg.position, float)
        frames = self.arm.link_frames(q)
        for name, T in zip(self.arm.link_names[1:], frames[1:]):    # the base link's pose is static
            self.rec.log(f"world/arm/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self._plate_center = (frames[-1] @ self.station.tool)[:3, 3]
        self.rec.log("arm/joints", rr.Scalars(q))
        self.logged["joint_state"] += 1

    def _on_ground_truth(self, msg: msgs.GroundTruth) -> None:
        self._n_gt += 1
        x, y, z = msg.position
        self._true_xy = (x, y)
        if (self._n_gt - 1) % self.path_every == 0:
            self._path.append((x, y))
        if (self._n_gt - 1) % self.gt_every:
            return
        self.rec.log("world/plate", rr.Transform3D(translation=self._plate_center,
                                                   mat3x3=plate_rotation(msg.plate_roll, msg.plate_pitch)))
        self.rec.log("world/plate/ball/true", rr.Transform3D(translation=[x, y, z],
                                                             quaternion=_quat_xyzw(msg.quaternion)))
        self.rec.log("plate/roll", rr.Scalars(msg.plate_roll))
        self.rec.log("plate/pitch", rr.Scalars(msg.plate_pitch))
        if self._reference is not None:
            self.rec.log("errors/position_true", rr.Scalars(math.dist((x, y), self._reference)))
        if self._goal_R is not None:   # the true d_r to the goal (the high level's own is errors/orientation)
            self.rec.log("errors/orientation_true", rr.Scalars(geodesic_distance(_quat_matrix(msg.quaternion),
                                                                                 self._goal_R)))
        self.logged["ground_truth"] += 1
        if msg.stamp - self._path_logged_at >= 0.5:
            self._log_path()
            self._path_logged_at = msg.stamp

    def _log_path(self) -> None:
        if len(self._path) >= 2:
            rho = self.params.rho
            self.rec.log("world/plate/path", rr.LineStrips3D([[(px, py, rho) for px, py in self._path]],
                                                             colors=[[40, 90, 220, 110]], radii=0.004))

    def _on_estimate(self, msg: msgs.BallEstimate) -> None:
        self.rec.log("world/plate/ball/estimate", rr.Transform3D(
            translation=[msg.x, msg.y, self.params.rho], mat3x3=np.asarray(msg.orientation, float).reshape(3, 3)))
        if self._true_xy is not None:
            self.rec.log("errors/estimate", rr.Scalars(math.dist((msg.x, msg.y), self._true_xy)))
        self.logged["ball_estimate"] += 1

    def _on_status(self, msg: msgs.HighLevelStatus) -> None:
        if len(msg.reference) == 2:
            self._reference = (msg.reference[0], msg.reference[1])
            self.rec.log("world/plate/reference", rr.Points3D([[*self._reference, self.params.rho]],
                                                              radii=0.004, colors=[[220, 30, 30]]))
        self.rec.log("errors/tracking", rr.Scalars(msg.tracking_error))
        self.rec.log("errors/orientation", rr.Scalars(msg.orientation_error))
        if msg.phase != self._phase:
            self._phase = msg.phase
            self.rec.log("log/phase", rr.TextLog(f"{msg.phase} {msg.detail}".strip(), level="INFO"))
        self.logged["highlevel_status"] += 1

    def _on_images(self, msg: msgs.StereoImagePair) -> None:
        for side, data in (("left", msg.left), ("right", msg.right)):
            img = np.frombuffer(data, np.uint8).reshape(msg.height, msg.width)
            ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), 80])
            if ok:
                self.rec.log(f"world/camera/{side}/image", rr.EncodedImage(contents=buf.tobytes(),
                                                                           media_type="image/jpeg"))
        self.logged["stereo_images"] += 1

    def _check_plan(self) -> None:
        f = self.run_dir / "plan.json"
        try:
            mtime = f.stat().st_mtime
        except FileNotFoundError:
            return
        if mtime == self._plan_mtime:
            return
        try:
            plan = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            return  # being written: try again next time
        self._plan_mtime = mtime
        pts, corrections = load_plan_polylines(plan)
        z = self.params.rho + 0.0005     # just above the actual path's band: drawn on top of it
        if len(pts) >= 2:
            self.rec.log("world/plate/plan", rr.LineStrips3D([[(x, y, z) for x, y in pts]],
                                                             colors=[[220, 30, 30]], radii=0.0008))
        if corrections:
            self.rec.log("world/plate/plan/corrections",
                         rr.LineStrips3D([[(x, y, z) for x, y in c] for c in corrections],
                                         colors=[[240, 120, 30]], radii=0.0008))
        self.logged["plan"] += 1

    # ------------------------------------------------------------------ end
    def close(self, timeout: float = 10.0) -> None:
        """Drain what is queued, log the final path and plan, flush and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._q.put(_STOP, timeout=0.2)
                break
            except queue.Full:
                if time.monotonic() > deadline:
                    break
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.warning("recorder: writer did not finish in %.0f s; closing the file anyway", timeout)
        # rerun's flush and disconnect can block on a full disk: both run on a daemon thread bounded by the
        # deadline, so the launcher goes on to report.json (held in reserve) whatever the file's state.
        def finish() -> None:
            try:
                self.rec.flush(timeout_sec=max(1.0, deadline - time.monotonic()))
                self.rec.disconnect()
            except Exception:
                log.exception("recorder: flush failed")
        closer = threading.Thread(target=finish, name="recorder-close", daemon=True)
        closer.start()
        closer.join(max(2.0, deadline - time.monotonic() + 1.0))
        if closer.is_alive():
            log.warning("recorder: %s not closed within %.0f s (disk full?); left as written", self.path.name, timeout)

    def stats(self) -> dict[str, Any]:
        return {"file": self.path.name, "logged": dict(self.logged), "dropped": self.dropped,
                "writer_cpu_time": round(self.cpu_time, 3)}
