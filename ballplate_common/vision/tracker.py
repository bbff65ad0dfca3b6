"""Frame-to-frame tracking of the ball's silhouette by moving edges and a robust (Tukey IRLS) fit.

The paper (Sec. VI) samples points on the predicted circle, searches along each point's normal for the
strongest edge, and fits the circle's centre and radius by iteratively reweighted least squares with
Tukey's M-estimator. Here the fitted model is the exact perspective silhouette, the cone of rays tangent
to the sphere (:class:`~.stereo.SphereView`): every edge ray ``n_i`` satisfies ``n_i . c = cos(alpha)``,
which is *linear* in ``w = c / cos(alpha)``. So each IRLS step is a 3x3 weighted least-squares solve, as
cheap as a circle fit, but with no ellipse-centre bias (a plain image-circle fit is off by up to ~0.8 px
at the plate's corners with the default rig, i.e. ~2 mm after triangulation).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from ..camera import CameraIntrinsics
from .stereo import Circle, SphereView, has_distortion, normalized_to_pixels

Polarity = Literal["bright", "dark", "any"]


@dataclass(frozen=True)
class TrackerConfig:
    n_points: int = 64              # samples on the silhouette
    search_px: int = 6              # half-length of the search along each normal
    profile_width: int = 3          # parallel profiles averaged across the normal (noise)
    deriv_sigma: float = 1.0        # px, derivative-of-Gaussian along the normal
    min_gradient: float = 4.0       # gray levels / px for an edge to count
    polarity: Polarity = "bright"   # ball brighter than what surrounds it
    passes: int = 5                 # max moving-edge passes (resample around the new estimate)
    irls_iterations: int = 10
    initial_scale_px: float = 2.0   # scale floor of the first IRLS step, shrunk x0.4 per step to min_scale_px
    tukey_c: float = 4.685
    min_scale_px: float = 0.1       # floor of the MAD scale (a perfect image must not reject everything)
    min_inlier_ratio: float = 0.5   # below: track lost
    max_residual_px: float = 0.5    # inlier RMS above: track lost (a converged fit is ~0.1 px)
    min_radius_px: float = 3.0
    converged_px: float = 1.0       # no new pass when the fit moved less (px): edges found along slightly
                                    # misplaced normals are still exact, so a close prediction needs one pass


@dataclass(frozen=True)
class EdgeSamples:
    """Edges found along the normals of a predicted silhouette (ideal-pinhole pixels)."""

    points: np.ndarray        # (N, 2) edge positions (NaN where none was found)
    found: np.ndarray         # (N,) bool
    strength: np.ndarray      # (N,) gradient magnitude at the edge (gray levels / px)
    offset: np.ndarray        # (N,) signed offset along the outward normal from the prediction, px
    scale: np.ndarray         # (N,) px along the normal per rad of cone half-angle


@dataclass(frozen=True)
class TrackResult:
    view: SphereView
    circle: Circle
    inlier_ratio: float       # inliers / sampled points
    residual_px: float        # RMS of the inliers' residuals
    n_edges: int              # points where an edge was found (last pass)
    ok: bool
    passes: int
    edge_points: np.ndarray = field(repr=False)   # (N, 2) last pass, NaN where missing
    inliers: np.ndarray = field(repr=False)       # (N,) bool


def _derivative_kernel(sigma: float) -> np.ndarray:
    """Derivative-of-Gaussian taps, scaled so a unit ramp gives 1 (the output is in gray levels / px)."""
    k = max(1, int(math.ceil(3.0 * sigma)))
    m = np.arange(-k, k + 1, dtype=float)
    g = m * np.exp(-0.5 * (m / sigma) ** 2)     # positive response to an increasing intensity
    return g / float(np.sum(g * m))


class EdgeSampler:
    """Moving-edge search along the normals of a predicted silhouette.

    Each point's profile is sampled (bilinear, one ``cv2.remap``) at integer offsets along the normal on
    ``profile_width`` parallel lines, averaged across them and differentiated along the normal; both steps
    are one precomputed matrix product. The strongest response of the right polarity is the edge, refined
    to sub-pixel by a parabola through its neighbours.
    """

    def __init__(self, intr: CameraIntrinsics, config: TrackerConfig = TrackerConfig()):
        self.intr = intr
        self.config = config
        kernel = _derivative_kernel(config.deriv_sigma)
        kh = (len(kernel) - 1) // 2
        L = config.search_px + kh
        offsets = np.arange(-L, L + 1, dtype=float)
        w = config.profile_width
        tangential = np.arange(w, dtype=float) - (w - 1) / 2.0
        M, S = 2 * config.search_px + 1, len(offsets)
        # (W*S, M): average over the W lines, then correlate with the kernel along the normal
        kmat = np.zeros((S, M))
        for j in range(M):
            kmat[j:j + len(kernel), j] = kernel
        sign = {"bright": -1.0, "dark": 1.0, "any": 1.0}[config.polarity]
        self._kmat = (np.tile(kmat, (w, 1)) * (sign / w)).astype(np.float32)
        self._grid_n = np.tile(offsets, w)              # (W*S,) offset along the normal of each sample
        self._grid_t = np.repeat(tangential, S)         # (W*S,) offset along the tangent
        self._margin = L + abs(tangential).max() + 1.0
        self._phi_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _trig(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) [cos phi, sin phi] and [-sin phi, cos phi] of N equally spaced cone angles."""
        if n not in self._phi_cache:
            phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
            c, s = np.cos(phi), np.sin(phi)
            self._phi_cache[n] = (np.column_stack((c, s)), np.column_stack((-s, c)))
        return self._phi_cache[n]

    def boundary(self, view: SphereView, n_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ideal pixels (N, 2) of the silhouette at N equally spaced cone angles, unit tangents, outward
        unit normals, and the px-per-rad scale of the half-angle along each normal."""
        intr = self.intr
        cs, cs_perp = self._trig(n_points)
        E = np.array(view.basis())                                # (2, 3): e1, e2
        ca, sa = math.cos(view.half_angle), math.sin(view.half_angle)
        radial = cs @ E
        q = ca * view.direction + sa * radial                     # rays on the cone
        dq_phi = cs_perp @ E                                      # (/ sa) tangent direction
        dq_alpha = -sa * view.direction + ca * radial             # outward (d/d alpha)
        z = q[:, 2:3]
        f = np.array([intr.fx, intr.fy])
        p = f * q[:, :2] / z + np.array([intr.cx, intr.cy])
        fz2 = f / (z * z)
        t = fz2 * (dq_phi[:, :2] * z - q[:, :2] * dq_phi[:, 2:3])
        t /= np.hypot(t[:, 0], t[:, 1])[:, None]
        out = fz2 * (dq_alpha[:, :2] * z - q[:, :2] * dq_alpha[:, 2:3])
        n = t[:, ::-1] * np.array([1.0, -1.0])                   # (t_y, -t_x)
        scale = n[:, 0] * out[:, 0] + n[:, 1] * out[:, 1]
        flip = scale < 0
        n[flip] *= -1.0
        return p, t, n, np.abs(scale)

    def sample(self, image: np.ndarray, view: SphereView, n_points: int | None = None) -> EdgeSamples:
        cfg = self.config
        N = cfg.n_points if n_points is None else n_points
        p, t, n, scale = self.boundary(view, N)
        gn, gt = self._grid_n, self._grid_t
        mx = p[:, 0:1] + n[:, 0:1] * gn + t[:, 0:1] * gt        # (N, W*S) ideal pixels
        my = p[:, 1:2] + n[:, 1:2] * gn + t[:, 1:2] * gt
        if has_distortion(self.intr):
            ideal = np.column_stack((((mx - self.intr.cx) / self.intr.fx).ravel(),
                                     ((my - self.intr.cy) / self.intr.fy).ravel()))
            d = normalized_to_pixels(self.intr, ideal)
            mx, my = d[:, 0].reshape(mx.shape), d[:, 1].reshape(my.shape)
        h, w = image.shape[:2]
        inside = ((mx.min(axis=1) >= 0) & (mx.max(axis=1) <= w - 1)
                  & (my.min(axis=1) >= 0) & (my.max(axis=1) <= h - 1))
        vals = cv2.remap(image, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        s = vals.astype(np.float32) @ self._kmat                 # (N, M) signed response, polarity applied
        if cfg.polarity == "any":
            s = np.abs(s)
        j = np.argmax(s[:, 1:-1], axis=1) + 1
        rows = np.arange(N)
        sm, s0, sp = s[rows, j - 1], s[rows, j], s[rows, j + 1]
        found = inside & (s0 >= cfg.min_gradient)
        den = sm - 2.0 * s0 + sp
        ok = den < 0                                             # a peak: the parabola's vertex is its offset
        delta = np.where(ok, np.clip(0.5 * (sm - sp) / np.where(ok, den, -1.0), -0.5, 0.5), 0.0)
        offset = j - cfg.search_px + delta
        pts = p + offset[:, None] * n
        pts[~found] = np.nan
        return EdgeSamples(pts, found, s0.astype(float), offset, scale)


def _tukey_weights(r: np.ndarray, c: float) -> np.ndarray:
    w = np.maximum(1.0 - (r / c) ** 2, 0.0)      # 0 beyond c
    return w * w


def _median(x: np.ndarray) -> float:
    n = len(x)
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, (h - 1, h))
    return 0.5 * float(part[h - 1] + part[h])


def fit_view(rays: np.ndarray, row_scale: np.ndarray, initial: SphereView, config: TrackerConfig
             ) -> tuple[SphereView, np.ndarray, np.ndarray, float]:
    """Tukey-IRLS fit of the silhouette cone to edge rays (M, 3).

    ``row_scale`` converts each ray's algebraic residual ``n.w - 1`` to pixels along its normal. Returns the
    cone, residuals (px), weights, and the robust scale (px, 1.4826 MAD). Weighting starts from the initial
    cone, so a good prediction rejects outliers from the first step.
    """
    w = initial.direction / math.cos(initial.half_angle)
    A0 = rays * row_scale[:, None]
    Ab = np.column_stack((A0, row_scale))          # one product gives the normal equations and their right side
    res = A0 @ w - row_scale
    weights = np.ones(len(rays))
    sigma = floor = config.min_scale_px
    for k in range(config.irls_iterations):
        # graduated scale floor: the first steps tolerate a prediction that is off by a few px (a whole
        # radius or centre offset), later ones sharpen to the MAD of the inliers
        floor = max(config.min_scale_px, config.initial_scale_px * 0.4**k)
        sigma = max(1.4826 * _median(np.abs(res - _median(res))), floor)
        weights = _tukey_weights(res, config.tukey_c * sigma)
        if np.count_nonzero(weights) < 4:
            break
        N = (A0 * weights[:, None]).T @ Ab        # (3, 4): [A^T W A | A^T W b]
        # cv2.solve: a quarter of np.linalg.solve's time on a 3x3 (most of it is numpy's dispatch)
        ok, sol = cv2.solve(N[:, :3], N[:, 3:], flags=cv2.DECOMP_LU)
        w_new = sol[:, 0]
        w2 = float(w_new @ w_new)                  # NaN or inf if any component is
        if not ok or not math.isfinite(w2) or w2 <= 1.0:
            break
        res_new = A0 @ w_new - row_scale
        change = float(np.abs(res_new - res).max())   # methods: no dispatch overhead
        w, res = w_new, res_new
        if change < 1e-3 and floor <= config.min_scale_px:   # px
            break
    nw = math.sqrt(float(w @ w))
    view = SphereView(w / nw, math.acos(min(1.0, 1.0 / nw)) if nw > 1.0 else initial.half_angle)
    weights = _tukey_weights(res, config.tukey_c * sigma)
    return view, res, weights, sigma


class CircleTracker:
    """Moving-edge tracker of the ball's silhouette in one camera."""

    def __init__(self, intr: CameraIntrinsics, config: TrackerConfig = TrackerConfig()):
        self.intr = intr
        self.config = config
        self.sampler = EdgeSampler(intr, config)

    def track(self, image: np.ndarray, prediction: SphereView) -> TrackResult:
        """Refine the predicted silhouette on ``image`` (mono8); ``ok`` is False when the track is lost."""
        cfg = self.config
        intr = self.intr
        view = prediction
        f = 0.5 * (intr.fx + intr.fy)
        samples: EdgeSamples | None = None
        res = np.zeros(0)
        weights = np.zeros(0)
        passes = 0
        for passes in range(1, cfg.passes + 1):
            samples = self.sampler.sample(image, view)
            idx = np.flatnonzero(samples.found)
            if len(idx) < 6:
                return self._lost(view, samples, passes)
            xy = np.column_stack(((samples.points[idx, 0] - intr.cx) / intr.fx,
                                  (samples.points[idx, 1] - intr.cy) / intr.fy))
            rays = np.column_stack((xy, np.ones(len(idx))))
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            row_scale = -samples.scale[idx] / math.tan(view.half_angle)
            new_view, res, weights, _ = fit_view(rays, row_scale, view, cfg)
            moved = f * (float(np.linalg.norm(new_view.direction - view.direction))
                         + abs(new_view.half_angle - view.half_angle))
            view = new_view
            if moved < cfg.converged_px:
                break
        assert samples is not None
        inl = np.zeros(cfg.n_points, dtype=bool)
        idx = np.flatnonzero(samples.found)
        inl[idx] = weights > 0
        ratio = float(inl.sum()) / cfg.n_points
        rms = float(np.sqrt(np.mean(res[weights > 0] ** 2))) if np.any(weights > 0) else math.inf
        circle = view.to_circle(intr)
        ok = (ratio >= cfg.min_inlier_ratio and rms <= cfg.max_residual_px
              and circle.r >= cfg.min_radius_px and view.direction[2] > 0)
        return TrackResult(view, circle, ratio, rms, int(samples.found.sum()), bool(ok), passes,
                           samples.points, inl)

    def _lost(self, view: SphereView, samples: EdgeSamples, passes: int) -> TrackResult:
        return TrackResult(view, view.to_circle(self.intr), 0.0, math.inf, int(samples.found.sum()), False,
                           passes, samples.points, np.zeros(self.config.n_points, dtype=bool))
