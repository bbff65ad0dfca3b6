"""The fast renderer against pybullet's TinyRenderer for the same scene and the same StereoCalibration.

pybullet is the reference: its camera is built from the calibration (OpenCV camera axes -> OpenGL's, intrinsics
-> an OpenGL projection), its segmentation mask gives the ball's and the plate's pixels, and their image
centre and size must agree with ours.  Two details make the comparison fair:

* TinyRenderer rasterises at integer window coordinates, i.e. at pixel corners, not centres: with the plain
  OpenGL projection its image is shifted by (+0.5, -0.5) px (row 0 at the top) against the pinhole model.  The
  projection used here moves the principal point by (-0.5, +0.5) px to cancel it (checked below).
* pybullet's built-in sphere visual is a coarse mesh that renders ~3 % small (~1 px of radius at 640x480), so
  the ball is given to pybullet as a fine icosphere mesh (5120 triangles, < 0.03 px from a true sphere here).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterator

import numpy as np
import pybullet as pb
import pytest
from scipy.spatial.transform import Rotation

from ballplate_common.camera import CameraIntrinsics, StereoCalibration, StereoRigConfig
from ballplate_common.params import DEFAULT_PARAMS
from ballplate_common.plate import plate_rotation
from hil_sim.renderer import Appearance, StereoRenderer

RHO = DEFAULT_PARAMS.rho
FLAT = Appearance(ambient=1.0, marker_radius_rad=0.0, vignetting=0.0)   # ball 250, plate 100, background 20
DARK_PLATE = replace(FLAT, plate_albedo=FLAT.background)
NEAR, FAR = 0.05, 5.0


def gl_view_matrix(world_from_cam: np.ndarray) -> list[float]:
    """pybullet viewMatrix (column-major 4x4) of an OpenCV-axes camera: OpenGL's camera has y up, z backwards."""
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    return (gl_from_cv @ np.linalg.inv(world_from_cam)).T.ravel().tolist()


def gl_projection_matrix(intr: CameraIntrinsics, near: float, far: float, *, tiny_renderer: bool = True) -> list[float]:
    """pybullet projectionMatrix (column-major) equivalent to the intrinsics, pixel (i, j) centred at (i, j).

    NDC x = -1 is the left edge of pixel 0 and NDC y = +1 the top edge of row 0, so u maps to 2 (u + 0.5) / W - 1
    and v to 1 - 2 (v + 0.5) / H.  With ``tiny_renderer`` the principal point is moved by (-0.5, +0.5) px to cancel
    TinyRenderer's sampling at pixel corners.
    """
    if tiny_renderer:
        intr = replace(intr, cx=intr.cx - 0.5, cy=intr.cy + 0.5)
    w, h = intr.width, intr.height
    P = np.zeros((4, 4))
    P[0, 0], P[0, 2] = 2.0 * intr.fx / w, 1.0 - 2.0 * (intr.cx + 0.5) / w
    P[1, 1], P[1, 2] = 2.0 * intr.fy / h, 2.0 * (intr.cy + 0.5) / h - 1.0
    P[2, 2], P[2, 3] = -(far + near) / (far - near), -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.ravel().tolist()


def icosphere(radius: float, subdivisions: int) -> tuple[list[list[float]], list[int]]:
    """Vertices and triangle indices of a geodesic sphere (each subdivision splits a triangle in four)."""
    g = (1.0 + math.sqrt(5.0)) / 2.0
    verts = [np.array(v, float) for v in [(-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0), (0, -1, g), (0, 1, g),
                                          (0, -1, -g), (0, 1, -g), (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1)]]
    verts = [v / np.linalg.norm(v) for v in verts]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        mids: dict[tuple[int, int], int] = {}

        def mid(i: int, j: int) -> int:
            key = (min(i, j), max(i, j))
            if key not in mids:
                m = verts[i] + verts[j]
                verts.append(m / np.linalg.norm(m))
                mids[key] = len(verts) - 1
            return mids[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return [list(radius * v) for v in verts], [i for f in faces for i in f]


@dataclass
class PybulletScene:
    client: int
    plate: int
    ball: int

    def place(self, world_from_plate: np.ndarray, ball_center: np.ndarray) -> None:
        R, t = world_from_plate[:3, :3], world_from_plate[:3, 3]
        box_center = R @ np.array([0.0, 0.0, -DEFAULT_PARAMS.plate_thickness / 2.0]) + t
        pb.resetBasePositionAndOrientation(self.plate, box_center.tolist(), Rotation.from_matrix(R).as_quat().tolist(),
                                           physicsClientId=self.client)
        pb.resetBasePositionAndOrientation(self.ball, list(map(float, ball_center)), [0.0, 0.0, 0.0, 1.0],
                                           physicsClientId=self.client)

    def segmentation(self, world_from_cam: np.ndarray, intr: CameraIntrinsics, *,
                     tiny_renderer: bool = True) -> np.ndarray:
        w, h, _, _, seg = pb.getCameraImage(intr.width, intr.height, gl_view_matrix(world_from_cam),
                                            gl_projection_matrix(intr, NEAR, FAR, tiny_renderer=tiny_renderer),
                                            renderer=pb.ER_TINY_RENDERER, shadow=0, physicsClientId=self.client)
        return np.asarray(seg).reshape(h, w)


@pytest.fixture(scope="module")
def scene() -> Iterator[PybulletScene]:
    client = pb.connect(pb.DIRECT)
    h, t = DEFAULT_PARAMS.plate_half, DEFAULT_PARAMS.plate_thickness
    plate_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[h, h, t / 2.0], rgbaColor=[0.5, 0.5, 0.5, 1.0],
                                     physicsClientId=client)
    verts, idx = icosphere(RHO, 4)
    ball_vis = pb.createVisualShape(pb.GEOM_MESH, vertices=verts, indices=idx, rgbaColor=[1.0, 1.0, 1.0, 1.0],
                                    physicsClientId=client)
    plate = pb.createMultiBody(0.0, -1, plate_vis, physicsClientId=client)
    ball = pb.createMultiBody(0.0, -1, ball_vis, physicsClientId=client)
    yield PybulletScene(client, plate, ball)
    pb.disconnect(client)


def moments(weight: np.ndarray) -> tuple[float, float, float]:
    """Centroid (u, v) and area-equivalent radius of a mask or coverage map."""
    w = weight.astype(np.float64)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    area = w.sum()
    return float((w * xs).sum() / area), float((w * ys).sum() / area), math.sqrt(area / math.pi)


def pose(look_at: tuple[float, float, float], roll: float, pitch: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = plate_rotation(roll, pitch)
    T[:3, 3] = look_at
    return T


def cam_pose(calib: StereoCalibration, side: str) -> tuple[np.ndarray, CameraIntrinsics]:
    return (calib.world_from_left, calib.left) if side == "left" else (calib.world_from_right, calib.right)


def our_coverage(calib: StereoCalibration, side: str, T: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(coverage of the visible ball, coverage of the plate without the ball) read back from flat renders."""
    hidden = calib.world_from_left[:3, 3] - calib.world_from_left[:3, 2]       # behind the cameras
    dark = StereoRenderer(calib, noise_sigma=0.0, appearance=DARK_PLATE)      # plate as dark as the background
    flat = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    ball = (dark.render_view(side, T, c, noise=False).astype(np.float64) - 20.0) / (250.0 - 20.0)
    plate = (flat.render_view(side, T, hidden, noise=False).astype(np.float64) - 20.0) / (100.0 - 20.0)
    return ball, plate


def test_matrices_match_pybullet_helpers() -> None:
    """Without the TinyRenderer offset, our matrices are pybullet's own for a centred principal point."""
    calib = StereoRigConfig(width=320, height=240).build()
    T = calib.world_from_left
    eye, target, up = T[:3, 3], T[:3, 3] + T[:3, 2], -T[:3, 1]
    np.testing.assert_allclose(gl_view_matrix(T), pb.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist()),
                               atol=1e-6)
    np.testing.assert_allclose(gl_projection_matrix(calib.left, NEAR, FAR, tiny_renderer=False),
                               pb.computeProjectionMatrixFOV(40.0, 320 / 240, NEAR, FAR), atol=1e-6)


def test_tiny_renderer_samples_pixel_corners(scene: PybulletScene) -> None:
    """The half-pixel correction is real: without it pybullet's ball is offset by (+0.5, -0.5) px."""
    rig = StereoRigConfig(width=320, height=240)
    calib = rig.build()
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = pose(rig.look_at, 0.0, 0.0)
    c = T[:3, :3] @ np.array([0.02, -0.03, RHO]) + T[:3, 3]
    scene.place(T, c)
    u, v, _ = r.ball_image_circle("left", c)
    raw = moments(scene.segmentation(calib.world_from_left, calib.left, tiny_renderer=False) == scene.ball)
    fixed = moments(scene.segmentation(calib.world_from_left, calib.left) == scene.ball)
    assert raw[0] - u == pytest.approx(0.5, abs=0.1) and raw[1] - v == pytest.approx(-0.5, abs=0.1)
    assert abs(fixed[0] - u) < 0.1 and abs(fixed[1] - v) < 0.1


# (roll, pitch, ball x, y, z in the plate frame): level; tilted with the ball near corners; a falling ball
POSES = [
    (0.0, 0.0, 0.0, 0.0, RHO),
    (0.1, -0.15, 0.15, 0.15, RHO),
    (-0.2, 0.1, -0.16, 0.16, RHO),
    (0.05, 0.12, 0.16, -0.16, RHO),
    (0.0, 0.0, -0.12, -0.165, RHO),
]


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("roll,pitch,x,y,z", POSES)
def test_ball_and_plate_agree_320x240(scene: PybulletScene, side: str, roll: float, pitch: float, x: float,
                                      y: float, z: float) -> None:
    check_pose(scene, StereoRigConfig(width=320, height=240), side, roll, pitch, x, y, z)


def test_ball_and_plate_agree_640x480(scene: PybulletScene) -> None:
    check_pose(scene, StereoRigConfig(), "left", 0.1, -0.15, 0.15, 0.15, RHO)


def check_pose(scene: PybulletScene, rig: StereoRigConfig, side: str, roll: float, pitch: float, x: float,
               y: float, z: float) -> None:
    calib = rig.build()
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = pose(rig.look_at, roll, pitch)
    c = T[:3, :3] @ np.array([x, y, z]) + T[:3, 3]
    scene.place(T, c)
    world_from_cam, intr = cam_pose(calib, side)
    seg = scene.segmentation(world_from_cam, intr)
    ball_cov, plate_cov = our_coverage(calib, side, T, c)
    pb_u, pb_v, pb_r = moments(seg == scene.ball)
    u, v, rad = moments(ball_cov)
    cu, cv, crad = r.ball_image_circle(side, c)
    # the brief's tolerance is 1 px; both agree far better, and a half-pixel convention slip must fail
    for ours in ((u, v, rad), (cu, cv, crad)):
        assert abs(ours[0] - pb_u) < 0.25 and abs(ours[1] - pb_v) < 0.25, (ours, (pb_u, pb_v))
        assert abs(ours[2] - pb_r) < 0.25, (ours[2], pb_r)
    # the plate silhouette (where the ball does not hide it): same centroid and area
    visible_plate = seg == scene.plate
    ours_plate = plate_cov * (1.0 - ball_cov)
    pu, pv, pr = moments(visible_plate)
    ou, ov, orad = moments(ours_plate)
    assert abs(ou - pu) < 0.3 and abs(ov - pv) < 0.3
    assert orad**2 == pytest.approx(pr**2, rel=0.01)


def test_falling_ball_partly_hidden_agrees(scene: PybulletScene) -> None:
    """A ball past the far edge, below the plate: the visible part matches pybullet's depth-buffered result."""
    rig = StereoRigConfig(width=320, height=240)
    calib = rig.build()
    r = StereoRenderer(calib, noise_sigma=0.0, appearance=FLAT)
    T = pose(rig.look_at, 0.0, 0.1)
    h = DEFAULT_PARAMS.plate_half
    c = T[:3, :3] @ np.array([h + RHO + 0.002, 0.03, -0.03]) + T[:3, 3]
    scene.place(T, c)
    seg = scene.segmentation(calib.world_from_left, calib.left)
    ball_cov, _ = our_coverage(calib, "left", T, c)
    _, _, full = r.ball_image_circle("left", c)
    pb_u, pb_v, pb_r = moments(seg == scene.ball)
    u, v, rad = moments(ball_cov)
    assert 0.2 < (pb_r / full) ** 2 < 0.9              # really partly hidden
    assert abs(u - pb_u) < 0.3 and abs(v - pb_v) < 0.3
    # the hiding edge is nearly horizontal, where pybullet's point sampling aliases by up to half a pixel over
    # the whole chord (ours is coverage): ~0.3 px of equivalent radius at most here
    assert abs(rad - pb_r) < 0.35
