"""Camera geometry of the ball, stereo triangulation, and the plate constraint.

The perspective image of a sphere is not a circle centred on the projection of its centre: it is the
section of the *silhouette cone* (apex at the camera, axis towards the centre, half-angle
``alpha = asin(rho / distance)``) by the image plane, an ellipse whose centre is shifted outwards from the
centre's projection (0.3-0.8 px at the plate's corners with the default rig; triangulating ellipse centres
costs ~2 mm, ~0.5 mm even on the plate plane).
So the vision works with :class:`SphereView` (the cone: a unit direction and a half-angle) and triangulates
the cone axes, which is exact. :class:`Circle` is the 2-D summary used by Hough and in reports.

Pixel convention: the one of :class:`~ballplate_common.camera.CameraIntrinsics` (pixel centres at integers).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraIntrinsics, StereoCalibration

SIDES: tuple[str, str] = ("left", "right")
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)


@dataclass(frozen=True)
class Circle:
    """A circle in an image, pixels: for a :class:`SphereView`, ``(u, v)`` is the projection of the sphere
    centre (not the ellipse centre) and ``r`` the equivalent radius ``f tan(alpha)``."""

    u: float
    v: float
    r: float

    def as_array(self) -> np.ndarray:
        return np.array([self.u, self.v, self.r])


# ------------------------------------------------------------------------------------- pixels <-> rays
def has_distortion(intr: CameraIntrinsics) -> bool:
    return any(abs(k) > 0.0 for k in intr.distortion)


def pixels_to_normalized(intr: CameraIntrinsics, px: np.ndarray) -> np.ndarray:
    """Ideal normalized coordinates (x/z, y/z), (N, 2), of pixels (N, 2) (undistorted if needed)."""
    px = np.asarray(px, dtype=float).reshape(-1, 2)
    if has_distortion(intr):
        und = cv2.undistortPoints(px.reshape(-1, 1, 2), intr.K, np.asarray(intr.distortion, float), None, None,
                                  None, _UNDISTORT_CRITERIA)
        return und.reshape(-1, 2)
    return np.column_stack(((px[:, 0] - intr.cx) / intr.fx, (px[:, 1] - intr.cy) / intr.fy))


def normalized_to_pixels(intr: CameraIntrinsics, xy: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of ideal normalized coordinates (N, 2) (distorted if the camera has distortion)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if has_distortion(intr):
        pts = np.column_stack((xy, np.ones(len(xy))))
        px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.distortion, float))
        return px.reshape(-1, 2)
    return np.column_stack((intr.fx * xy[:, 0] + intr.cx, intr.fy * xy[:, 1] + intr.cy))


def pixels_to_rays(intr: CameraIntrinsics, px: np.ndarray) -> np.ndarray:
    """Unit ray directions (N, 3) in the camera frame through pixels (N, 2)."""
    xy = pixels_to_normalized(intr, px)
    d = np.column_stack((xy, np.ones(len(xy))))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


_INVERSES: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # id(pose) -> (pose, its inverse): a few per rig


def cam_from_world(calib: StereoCalibration, side: str) -> np.ndarray:
    """The camera's pose inverted (cached per pose array, which the calibration never changes; ~6 calls a
    frame). A copy: callers may modify it."""
    T = calib.world_from_left if side == "left" else calib.world_from_right
    hit = _INVERSES.get(id(T))
    if hit is None or hit[0] is not T:
        if len(_INVERSES) > 64:
            _INVERSES.clear()
        hit = _INVERSES[id(T)] = (T, np.linalg.inv(T))
    return hit[1].copy()


def intrinsics(calib: StereoCalibration, side: str) -> CameraIntrinsics:
    return calib.left if side == "left" else calib.right


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors, written out: np.cross costs ~20-30 us of argument handling on 3-vectors."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


# ----------------------------------------------------------------------------------- sphere silhouette
@dataclass(frozen=True)
class SphereView:
    """The silhouette cone of a sphere seen by one camera (camera frame, OpenCV axes)."""

    direction: np.ndarray     # unit (3,), from the camera centre towards the sphere centre
    half_angle: float         # alpha, rad: sin(alpha) = rho / distance

    @classmethod
    def from_point(cls, center_cam: np.ndarray, rho: float) -> "SphereView":
        c = np.asarray(center_cam, dtype=float)
        d = float(np.linalg.norm(c))
        return cls(c / d, math.asin(min(rho / d, 0.999)))

    @classmethod
    def from_circle(cls, intr: CameraIntrinsics, circle: Circle) -> "SphereView":
        """Approximate cone of an image circle (Hough output): axis through its centre, radius as f tan(alpha).
        The ellipse-centre offset it neglects is what the tracker's exact fit then removes."""
        ray = pixels_to_rays(intr, np.array([[circle.u, circle.v]]))[0]
        f = 0.5 * (intr.fx + intr.fy)
        # an off-axis circle of radius r subtends ~ r cos(theta) / f (the ray meets the image plane obliquely)
        alpha = math.atan(circle.r * ray[2] / f)
        return cls(ray, alpha)

    def distance(self, rho: float) -> float:
        return rho / math.sin(self.half_angle)

    def center(self, rho: float) -> np.ndarray:
        """The sphere centre in the camera frame (monocular depth from the apparent size; coarse)."""
        return self.direction * self.distance(rho)

    def center_px(self, intr: CameraIntrinsics) -> np.ndarray:
        d = self.direction
        return normalized_to_pixels(intr, np.array([[d[0] / d[2], d[1] / d[2]]]))[0]

    def to_circle(self, intr: CameraIntrinsics) -> Circle:
        u, v = self.center_px(intr)
        return Circle(float(u), float(v), float(0.5 * (intr.fx + intr.fy) * math.tan(self.half_angle)))

    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        """Two unit vectors completing ``direction`` to an orthonormal frame (e1 ~ image x, e2 ~ image y)."""
        c = self.direction
        e1 = np.array([1.0, 0.0, 0.0]) - c[0] * c
        e1 /= np.linalg.norm(e1)
        return e1, cross3(c, e1)

    def to_dict(self) -> dict:
        return {"direction": [float(v) for v in self.direction], "half_angle": float(self.half_angle)}

    @classmethod
    def from_dict(cls, d: dict) -> "SphereView":
        v = np.asarray(d["direction"], dtype=float)
        n = float(np.linalg.norm(v))
        return cls(v if abs(n - 1.0) < 1e-12 else v / n, float(d["half_angle"]))   # exact round trip


def sphere_view(calib: StereoCalibration, side: str, center_world: np.ndarray, rho: float) -> SphereView:
    """The cone of a sphere at ``center_world`` seen by camera ``side``."""
    T = cam_from_world(calib, side)
    return SphereView.from_point(T[:3, :3] @ np.asarray(center_world, float) + T[:3, 3], rho)


# ----------------------------------------------------------------------------- expected image of the ball
def ball_radius_range_px(intr: CameraIntrinsics, rho: float, d_min: float, d_max: float,
                         max_off_axis: float = 0.0) -> tuple[float, float]:
    """Smallest / largest semi-axis (px) of the ball's image between distances d_min and d_max, up to
    ``max_off_axis`` rad from the optical axis (the radial semi-axis grows off-axis)."""
    f_lo, f_hi = min(intr.fx, intr.fy), max(intr.fx, intr.fy)
    a_lo = math.asin(min(rho / d_max, 0.999))
    a_hi = math.asin(min(rho / d_min, 0.999))
    r_min = f_lo * math.tan(a_lo)
    th = min(max_off_axis, math.radians(80.0))
    r_max = 0.5 * f_hi * (math.tan(th + a_hi) - math.tan(th - a_hi))
    return r_min, max(r_max, f_hi * math.tan(a_hi))


@dataclass(frozen=True)
class ViewBounds:
    """Where the ball can appear in one image given the plate pose: distances, off-axis angle, ROI."""

    d_min: float
    d_max: float
    max_off_axis: float
    roi: tuple[int, int, int, int]      # x0, y0, x1, y1 (exclusive), clipped to the image
    r_min_px: float
    r_max_px: float


def plate_view_bounds(calib: StereoCalibration, side: str, world_from_plate: np.ndarray, rho: float,
                      plate_half: float, margin_px: float = 6.0) -> ViewBounds:
    """Bounds of the ball's image when its centre is anywhere on the plate (z = rho in the plate frame)."""
    intr = intrinsics(calib, side)
    h = plate_half
    grid = np.linspace(-h, h, 5)
    gx, gy = np.meshgrid(grid, grid)
    pts_plate = np.column_stack((gx.ravel(), gy.ravel(), np.full(gx.size, rho), np.ones(gx.size)))
    T = cam_from_world(calib, side) @ np.asarray(world_from_plate, float)
    pc = (T @ pts_plate.T)[:3].T
    pc = pc[pc[:, 2] > rho]
    if len(pc) == 0:
        return ViewBounds(0.0, 0.0, 0.0, (0, 0, 0, 0), 0.0, 0.0)
    dist = np.linalg.norm(pc, axis=1)
    off = np.arccos(np.clip(pc[:, 2] / dist, -1.0, 1.0))
    d_min, d_max, th = float(dist.min()), float(dist.max()), float(off.max())
    r_min, r_max = ball_radius_range_px(intr, rho, d_min, d_max, th)
    px = normalized_to_pixels(intr, pc[:, :2] / pc[:, 2:3])
    m = r_max + margin_px
    x0 = int(max(0, math.floor(px[:, 0].min() - m)))
    y0 = int(max(0, math.floor(px[:, 1].min() - m)))
    x1 = int(min(intr.width, math.ceil(px[:, 0].max() + m) + 1))
    y1 = int(min(intr.height, math.ceil(px[:, 1].max() + m) + 1))
    return ViewBounds(d_min, d_max, th, (x0, y0, max(x0, x1), max(y0, y1)), r_min, r_max)


# ------------------------------------------------------------------------------------------ triangulation
def ideal_pixels(intr: CameraIntrinsics, px: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) with the lens distortion removed (what the calibration's projection matrices predict)."""
    xy = pixels_to_normalized(intr, px)
    return np.column_stack((intr.fx * xy[:, 0] + intr.cx, intr.fy * xy[:, 1] + intr.cy))


def triangulate(calib: StereoCalibration, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """World point (3,) from a pixel in each image (the projections of the same point), by DLT."""
    ul = ideal_pixels(calib.left, uv_left)[0]
    ur = ideal_pixels(calib.right, uv_right)[0]
    X = cv2.triangulatePoints(calib.projection_matrix("left"), calib.projection_matrix("right"),
                              ul.reshape(2, 1), ur.reshape(2, 1))
    return (X[:3, 0] / X[3, 0]).astype(float)


def view_center_px_ideal(view: SphereView, intr: CameraIntrinsics) -> np.ndarray:
    """Ideal-pinhole pixel of the cone axis (what the projection matrices of the calibration predict)."""
    d = view.direction
    return np.array([intr.fx * d[0] / d[2] + intr.cx, intr.fy * d[1] / d[2] + intr.cy])


def triangulate_views(calib: StereoCalibration, left: SphereView, right: SphereView) -> np.ndarray:
    """World position (3,) of the sphere centre from its two cones (their axes, triangulated)."""
    X = cv2.triangulatePoints(calib.projection_matrix("left"), calib.projection_matrix("right"),
                              view_center_px_ideal(left, calib.left).reshape(2, 1),
                              view_center_px_ideal(right, calib.right).reshape(2, 1))
    return (X[:3, 0] / X[3, 0]).astype(float)


def to_plate(world_from_plate: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """A world point (3,) in the plate frame."""
    T = np.asarray(world_from_plate, float)
    return T[:3, :3].T @ (np.asarray(p_world, float) - T[:3, 3])


def to_world(world_from_plate: np.ndarray, p_plate: np.ndarray) -> np.ndarray:
    T = np.asarray(world_from_plate, float)
    return T[:3, :3] @ np.asarray(p_plate, float) + T[:3, 3]


@dataclass(frozen=True)
class PlaneFit:
    """The ball centre constrained to z = rho in the plate frame, fitted to the cone axes of the views."""

    position_plate: np.ndarray      # (3,), z = rho
    position_world: np.ndarray      # (3,)
    reprojection_px: dict[str, float]  # per view, distance between the fitted and the measured centre


def plate_constrained(calib: StereoCalibration, world_from_plate: np.ndarray, rho: float,
                      views: dict[str, SphereView], weights: dict[str, float] | None = None,
                      initial_xy: np.ndarray | None = None, iterations: int = 5) -> PlaneFit:
    """Minimize the (weighted) reprojection error of the centre over the plane z = rho (2 parameters).

    With one view this is the ray / plane intersection; with two it averages the views' errors where the
    unconstrained triangulation would turn a fraction of a pixel of disparity into millimetres of depth.
    """
    if not views:
        raise ValueError("plate_constrained needs at least one view")
    T_wp = np.asarray(world_from_plate, float)
    cams = []
    for side, view in views.items():
        intr = intrinsics(calib, side)
        T_cp = cam_from_world(calib, side) @ T_wp
        w = 1.0 if weights is None else float(weights.get(side, 1.0))
        cams.append((side, intr, T_cp[:3, :3], T_cp[:3, 3], view_center_px_ideal(view, intr), w))

    if initial_xy is None:
        # intersect the first view's axis with the plane, expressed in the plate frame
        _, intr, R, t, _, _ = cams[0]
        d_p = R.T @ views[cams[0][0]].direction
        o_p = -R.T @ t
        s = (rho - o_p[2]) / d_p[2] if abs(d_p[2]) > 1e-9 else 0.0
        xy = (o_p + s * d_p)[:2]
    else:
        xy = np.asarray(initial_xy, float)[:2].copy()

    # Gauss-Newton on 2 parameters in plain floats: numpy's per-call overhead on 2x2 and 3x3 arrays was
    # ~5x the arithmetic (a consistency check runs it at least once a frame)
    rows = [(tuple(map(float, R.ravel())), tuple(map(float, t)), float(intr.fx), float(intr.fy), float(intr.cx),
             float(intr.cy), float(meas[0]), float(meas[1]), w) for _, intr, R, t, meas, w in cams]
    x, y = float(xy[0]), float(xy[1])
    for _ in range(iterations):
        a11 = a12 = a22 = g1 = g2 = 0.0
        for (r00, r01, r02, r10, r11, r12, r20, r21, r22), (t0, t1, t2), fx, fy, cx, cy, m0, m1, w in rows:
            X0 = r00 * x + r01 * y + r02 * rho + t0
            X1 = r10 * x + r11 * y + r12 * rho + t1
            iz = 1.0 / (r20 * x + r21 * y + r22 * rho + t2)
            e0 = fx * X0 * iz + cx - m0                 # reprojection residual, px
            e1 = fy * X1 * iz + cy - m1
            u, v = X0 * iz, X1 * iz
            j00, j01 = fx * iz * (r00 - u * r20), fx * iz * (r01 - u * r21)   # d(proj)/d(x, y)
            j10, j11 = fy * iz * (r10 - v * r20), fy * iz * (r11 - v * r21)
            a11 += w * (j00 * j00 + j10 * j10)
            a12 += w * (j00 * j01 + j10 * j11)
            a22 += w * (j01 * j01 + j11 * j11)
            g1 += w * (j00 * e0 + j10 * e1)
            g2 += w * (j01 * e0 + j11 * e1)
        a11 += 1e-12
        a22 += 1e-12
        det = a11 * a22 - a12 * a12
        if not det > 0.0 or not math.isfinite(det):
            break
        s0, s1 = (a12 * g2 - a22 * g1) / det, (a12 * g1 - a11 * g2) / det
        x, y = x + s0, y + s1
        if max(abs(s0), abs(s1)) < 1e-9:
            break
    xy = np.array([x, y])

    p = np.array([xy[0], xy[1], rho])
    errs: dict[str, float] = {}
    for side, intr, R, t, meas, _ in cams:
        X = R @ p + t
        proj = np.array([intr.fx * X[0] / X[2] + intr.cx, intr.fy * X[1] / X[2] + intr.cy])
        errs[side] = float(np.linalg.norm(proj - meas))
    return PlaneFit(p, to_world(T_wp, p), errs)
