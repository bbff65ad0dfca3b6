"""The ball's orientation seen (beyond the paper): coded markers on the ball, measured in a stereo pair.

The marked ball carries six dots, one on each of its body axes +-x, +-y, +-z (:data:`MARKERS`), each with its
own angular size and gray level, so that whichever dots a camera sees tell which is which. Per stereo pair,
given the ball's centre (the position vision's measurement) and the known radius:

1. per image, the pixels whose rays hit the sphere (the silhouette, its limb excluded) are normalised by the
   ball's own shading (a gray closing wider than the largest dot), so a dot is a dip of ``1 - gain`` whatever
   the lighting; dips are connected components; a noisy image (the noise measured on the ball) is smoothed a
   little first, and a dip too light and too small for any marker is dropped as noise;
2. each pixel's ray is intersected with the sphere; a dot's direction from the centre is the darkness-weighted
   mean of its pixels' surface normals (each pixel weighted by the sphere area it covers), its integrated
   darkness (``(1 - gain) x`` the dot's area on the unit sphere, blur-invariant) and its core contrast are
   its signature; a dot that reaches the limb's unused band is flagged ``truncated`` (its centroid is pulled
   towards the camera, within the plane of the line of sight and the dot); the two views' dots of one marker
   are merged, a whole view of it outweighing a cut one;
3. identification: the two most salient dots about 90 deg apart fix the frame up to the 24 rotations of the
   cube; each hypothesis is fitted (Wahba / Kabsch, as :meth:`scipy.spatial.transform.Rotation.align_vectors`),
   the remaining dots assigned to the nearest marker, and scored by the dots' angular residuals, the
   signatures against the markers', and markers that should have been seen plainly but were not; the best is
   fitted to the whole dots when two or more are seen, else refined (Gauss-Newton) with each cut dot
   constraining only its direction across the plane of its line of sight;
4. quality: the dots used, the angular RMS of the fit, and the score margin to the second-best hypothesis
   (``margin`` small = ambiguous); ``ok`` when all three are good.

Pure: numpy and OpenCV only.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraIntrinsics, StereoCalibration
from ..kinematics import rotation_exp
from .stereo import SIDES, cam_from_world, cross3, intrinsics, pixels_to_rays


@dataclass(frozen=True)
class Marker:
    name: str
    axis: int            # body axis 0, 1, 2
    sign: int            # +1 / -1
    radius_rad: float    # angular radius on the ball
    gain: float          # brightness relative to the bare ball

    @property
    def direction(self) -> np.ndarray:
        e = np.zeros(3)
        e[self.axis] = self.sign
        return e

    @property
    def darkness(self) -> float:
        """Integrated darkness: (1 - gain) x the dot's area on the unit sphere (sr)."""
        return (1.0 - self.gain) * 2.0 * math.pi * (1.0 - math.cos(self.radius_rad))


# two sizes x three gray levels: no two markers share both
MARKERS: tuple[Marker, ...] = (
    Marker("+x", 0, +1, 0.30, 0.15), Marker("-x", 0, -1, 0.18, 0.15),
    Marker("+y", 1, +1, 0.30, 0.40), Marker("-y", 1, -1, 0.18, 0.40),
    Marker("+z", 2, +1, 0.30, 0.65), Marker("-z", 2, -1, 0.18, 0.65),
)
_DIRS = np.array([m.direction for m in MARKERS])
_X, _Y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
_LOG_D = np.log([m.darkness for m in MARKERS])
_CONTRAST = np.array([1.0 - m.gain for m in MARKERS])


@dataclass(frozen=True)
class OrientationConfig:
    min_view_cos: float = 0.15        # pixels seen more obliquely (near the limb) are not used
    dip_threshold: float = 0.93       # normalised brightness below this is dot
    min_pixels: int = 4               # smaller dips are noise
    plain_view_cos: float = 0.55      # a dot seen at least this squarely shows its true size and gray level
    oblique_contrast_loss: float = 0.2  # how much lighter than its marker an oblique dot's core may look
    dot_view_cos: float = 0.25        # a dot centred more obliquely is not used (truncated by the limb)
    # px, Gaussian sigma: a noisy image of the ball (sensor noise above ``presmooth_above_noise`` of the ball's
    # brightness) is smoothed this much first, so that the noise neither forms dips nor frays a dot's edge; a
    # clean one is not (smoothing would lighten the small dots, and they would be told apart less surely)
    presmooth_px: float = 0.5
    presmooth_above_noise: float = 0.015
    # a dip both this light (core contrast) and this small (log of its integrated darkness, sr) is sensor noise:
    # under the paper's image keys such dips were ~3 a view, and one merged with a marker's dot drags it
    noise_contrast: float = 0.15
    noise_log_darkness: float = -4.5
    # an identified dot is taken as cut (it constrains only its direction across its line of sight) when its
    # marker's edge comes within this view cosine of the limb (~4 px on the ball's ~28 px radius): under blur
    # it looks whole there while its centroid is pulled towards the viewer (measured: p95 0.029 -> 0.019 rad)
    limb_edge_cos: float = 0.45
    merge_rad: float = 0.5            # the two views' dots closer than this are one marker (markers: >= 1.57)
    angle_sigma: float = 0.05         # rad, a dot direction's error
    log_darkness_sigma: float = 0.3
    contrast_sigma: float = 0.1
    outlier_cost: float = 16.0        # a dot no marker explains
    unseen_cost: float = 9.0          # a marker facing a camera plainly (view cos >= unseen_view_cos) not seen
    unseen_view_cos: float = 0.75
    pair_tolerance_rad: float = 0.35  # |angle - 90 deg| of the dot pair that seeds the hypotheses
    prior_sigma: float = 0.3          # rad, a prior orientation's weight in the score (tie-breaks only)
    ok_margin: float = 6.0            # score margin of an unambiguous identification
    ok_rms_rad: float = 0.08


@dataclass(frozen=True)
class Dot:
    direction: np.ndarray   # (3,) world, unit, from the ball's centre
    log_darkness: float
    contrast: float
    view_cos: float         # cosine between the dot's normal and the line of sight (the best view's)
    sides: tuple[str, ...]
    truncated: bool = False  # it reaches the limb's unused band: its centroid is pulled towards the viewer


@dataclass(frozen=True)
class OrientationEstimate:
    """``R`` body -> world (None with fewer than two dots), the dots and their markers, and the quality."""

    R: np.ndarray | None
    dots: tuple[Dot, ...]
    labels: tuple[int, ...]       # per dot: index into MARKERS, -1 unexplained (only with R)
    rms_rad: float                # angular RMS of the fitted dots (inf without R)
    margin: float                 # score of the second-best hypothesis minus the best's (0 without R), the
                                  # prior's term included when one was given
    used: int                     # dots in the fit
    margin_images: float = 0.0    # the same margin from the images alone (no prior)

    @property
    def ok(self) -> bool:
        """Good: fitted to two or more dots, closely, and identified beyond doubt (given the prior, if any)."""
        return self.R is not None and self.used >= 2 and self.margin >= OrientationConfig.ok_margin \
            and self.rms_rad <= OrientationConfig.ok_rms_rad

    @property
    def unambiguous(self) -> bool:
        """Good from the images alone: the prior was not needed to tell the markers apart."""
        return self.ok and self.margin_images >= OrientationConfig.ok_margin


@functools.lru_cache(maxsize=8)
def _ray_grid(intr: CameraIntrinsics) -> np.ndarray:
    """Unit rays (height, width, 3) through every pixel of a camera, computed once: the dot search needs the
    rays of a few thousand pixels a view each frame, and undistorting them anew was most of its time. The same
    per-pixel values as :func:`pixels_to_rays` on any subset (each point is undistorted on its own)."""
    uu, vv = np.meshgrid(np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float))
    grid = pixels_to_rays(intr, np.column_stack((uu.ravel(), vv.ravel()))).reshape(intr.height, intr.width, 3)
    grid.setflags(write=False)
    return grid


def _wahba(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum w |a - R b|^2 (Kabsch, by the SVD of the 3x3 attitude profile): what
    ``Rotation.align_vectors(a, b, weights=w)`` returns (to 2e-14 over 2000 random cases of 2-6 dots), in a
    quarter of its time."""
    u, _, vt = np.linalg.svd((a * w[:, None]).T @ b)
    if np.linalg.det(u @ vt) < 0.0:
        u[:, 2] = -u[:, 2]
    return u @ vt


def _across(view: np.ndarray, seen: np.ndarray) -> np.ndarray | None:
    """The unit normal of the plane of the line of sight ``view`` and a dot's direction ``seen``: the one
    direction in which a dot cut by the limb is unbiased (None when the dot is centred on the line of sight)."""
    a = cross3(view, seen)
    na = math.sqrt(float(a @ a))
    return a / na if na >= 1e-6 else None


def _refine_cut(R: np.ndarray, seen: list[np.ndarray], body: list[np.ndarray], cut: list[bool],
                view: list[np.ndarray], weight: list[float], iterations: int = 3) -> np.ndarray:
    """Gauss-Newton on R from the Wahba fit, where a dot cut by the limb constrains only the component of its
    direction across the plane of the line of sight and the dot: a cut cap's centroid is pulled towards the
    viewer within that plane (symmetry), never across it. A dot seen whole constrains both components. Left
    as it was when fewer than three constraints remain."""
    seen_r, body_r, basis_r, w_r = [], [], [], []      # one row per constrained component
    for m, e_b, c, v, wt in zip(seen, body, cut, view, weight):
        if c:
            a = _across(v, m)
            if a is None:
                continue
            basis = [a]
        else:
            e1 = cross3(m, _X if abs(m[0]) < 0.9 else _Y)
            e1 /= math.sqrt(float(e1 @ e1))
            basis = [e1, cross3(m, e1)]
        for b in basis:
            seen_r.append(m)
            body_r.append(e_b)
            basis_r.append(b)
            w_r.append(wt)
    if len(w_r) < 3:
        return R
    M, E_b, B, W = np.array(seen_r), np.array(body_r), np.array(basis_r), np.array(w_r)
    for _ in range(iterations):
        E = E_b @ R.T
        # residual b.(m - e); d e = omega x e, so d(b.e)/d omega = e x b
        J = np.cross(E, B)
        r = np.einsum("ij,ij->i", B, M - E)
        H = J.T @ (J * W[:, None])
        if np.linalg.cond(H) > 1e8:
            return R
        omega = np.linalg.solve(H, J.T @ (W * r))
        if float(np.linalg.norm(omega)) > 0.3:     # not a refinement of the fit: keep what we have
            return R
        R = rotation_exp(omega) @ R
        if float(np.linalg.norm(omega)) < 1e-9:
            break
    return R


def _percentile(x: np.ndarray, q: float) -> float:
    """``np.percentile(x, q)`` (linear), by one partition: numpy's general path costs ~20x more on a dot's few
    hundred pixels, per dot per frame."""
    n = x.size
    pos = q / 100.0 * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    part = np.partition(x, (lo, hi))
    a, b = float(part[lo]), float(part[hi])
    g = pos - lo
    # numpy's lerp, the same rounding: from the nearer end
    return b - (b - a) * (1.0 - g) if g >= 0.5 else a + (b - a) * g


def _noise_ratio(roi: np.ndarray, use: np.ndarray) -> float:
    """The sensor noise of the ball's pixels relative to their brightness: the robust spread (MAD) of the
    4-neighbour Laplacian, which white noise of sigma s gives sqrt(20) s and the smooth shading next to none."""
    lap = cv2.Laplacian(roi, cv2.CV_16S, ksize=1).ravel()[use]
    if lap.size < 50:
        return 0.0
    gray = _percentile(roi.ravel()[use].astype(np.float64), 50.0)
    mad = _percentile(np.abs(lap).astype(np.float64), 50.0)
    return 1.4826 * mad / math.sqrt(20.0) / max(gray, 1.0)


def _view_dots(image: np.ndarray, intr: CameraIntrinsics, T_cw: np.ndarray, center_world: np.ndarray,
               rho: float, cfg: OrientationConfig, side: str) -> list[Dot]:
    C = T_cw[:3, :3] @ center_world + T_cw[:3, 3]
    if C[2] <= rho * 1.5:
        return []
    f = 0.5 * (intr.fx + intr.fy)
    r_px = f * rho / math.sqrt(max(C @ C - rho * rho, 1e-12)) * 1.15 + 3.0   # + margin for the lens
    u0, v0 = f * C[0] / C[2] + intr.cx, f * C[1] / C[2] + intr.cy
    pad = int(math.ceil(0.4 * r_px)) + 2
    x0, y0 = max(int(u0 - r_px) - pad, 0), max(int(v0 - r_px) - pad, 0)
    x1, y1 = min(int(u0 + r_px) + pad + 1, intr.width), min(int(v0 + r_px) + pad + 1, intr.height)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return []
    roi = image[y0:y1, x0:x1]
    h, w = roi.shape
    rays = _ray_grid(intr)[y0:y1, x0:x1].reshape(-1, 3)
    b = rays @ C
    disc = b * b - (C @ C - rho * rho)
    hit = disc > 0.0
    root = np.sqrt(np.maximum(disc, 0.0))
    t = b - root
    # the normal n = (t ray - C) / rho meets the (unit) ray at n.ray = (t - b) / rho: the view cosine is the root's
    view_cos = root / rho
    use = hit & (view_cos >= cfg.min_view_cos)
    if cfg.presmooth_px > 0.0 and _noise_ratio(roi, use) > cfg.presmooth_above_noise:
        roi = cv2.GaussianBlur(roi, (0, 0), cfg.presmooth_px)
    # the bare ball's shading: a closing wider than the largest dot fills the dots with their surroundings
    k = 2 * int(math.ceil(0.42 * r_px)) + 1
    shade = cv2.morphologyEx(roi, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    ratio = roi.astype(np.float64).ravel() / np.maximum(shade.astype(np.float64).ravel(), 1.0)
    dip = (use & (ratio < cfg.dip_threshold)).reshape(h, w).astype(np.uint8)
    count, lab = cv2.connectedComponents(dip, connectivity=8)
    if count <= 1:
        return []
    # pixels next to the ball's unused band (the limb) or off the ball: a dot that reaches them is cut there
    cut = cv2.dilate((~use).reshape(h, w).astype(np.uint8), np.ones((3, 3), np.uint8)).ravel()
    R_wc = T_cw[:3, :3].T
    lab = lab.ravel()
    # only the dips' pixels need their normal and sphere area: a few hundred of the ROI's thousands
    px = np.flatnonzero(lab)
    px = px[np.argsort(lab[px], kind="stable")]
    bounds = np.searchsorted(lab[px], np.arange(1, count + 1))
    n_px = (rays[px] * t[px, None] - C) / rho                       # outward normal, camera axes
    # sphere area per pixel (unit sphere): the pixel's solid angle x depth^2 / (cos x rho^2)
    sr_px = (t[px] * t[px]) / (f * f) / np.maximum(view_cos[px], 1e-3) / (rho * rho)
    ratio_px = ratio[px]
    cut_px = cut[px]
    # one dot can fall apart into several dips (near the limb, in noise): dips whose mean normals are closer
    # than any two markers could be (>= 1 rad apart) are one dot
    groups: list[tuple[np.ndarray, np.ndarray]] = []     # (indices into px, mean normal)
    for i in range(count - 1):
        idx = np.arange(bounds[i], bounds[i + 1])
        m = n_px[idx].mean(axis=0)
        m /= max(math.sqrt(float(m @ m)), 1e-12)
        for g, (gi, gm) in enumerate(groups):
            if float(gm @ m) > math.cos(0.5):
                gi = np.concatenate((gi, idx))
                gm = n_px[gi].mean(axis=0)
                groups[g] = (gi, gm / max(math.sqrt(float(gm @ gm)), 1e-12))
                break
        else:
            groups.append((idx, m))
    dots: list[Dot] = []
    for idx, _ in groups:
        if idx.size < cfg.min_pixels:
            continue
        dark = np.clip(1.0 - ratio_px[idx], 0.0, 1.0)
        wgt = dark * sr_px[idx]
        d = wgt @ n_px[idx]
        norm = math.sqrt(float(d @ d))
        if norm <= 0.0:
            continue
        d /= norm
        e = C + rho * d
        vc = float(-d @ e) / math.sqrt(float(e @ e))
        if vc < cfg.dot_view_cos:
            continue
        log_darkness, contrast = math.log(max(float(wgt.sum()), 1e-6)), _percentile(dark, 85.0)
        if contrast < cfg.noise_contrast and log_darkness < cfg.noise_log_darkness:
            continue
        dots.append(Dot(R_wc @ d, log_darkness, contrast, vc, (side,), bool(cut_px[idx].any())))
    return dots


def _merge(dots: list[Dot], merge_rad: float) -> list[Dot]:
    """The two views' dots of one marker as one: weighted by how squarely each view sees it; a view that sees
    the whole dot outweighs one that sees it cut by the limb (whose centroid is biased) twentyfold."""
    out: list[Dot] = []
    for d in sorted(dots, key=lambda d: -d.view_cos):
        for j, o in enumerate(out):
            if o.sides != d.sides and math.acos(min(1.0, float(o.direction @ d.direction))) < merge_rad:
                w0 = o.view_cos * (0.05 if o.truncated and not d.truncated else 1.0)
                w1 = d.view_cos * (0.05 if d.truncated and not o.truncated else 1.0)
                v = w0 * o.direction + w1 * d.direction
                out[j] = Dot(v / np.linalg.norm(v), (w0 * o.log_darkness + w1 * d.log_darkness) / (w0 + w1),
                             (w0 * o.contrast + w1 * d.contrast) / (w0 + w1), o.view_cos, o.sides + d.sides,
                             o.truncated and d.truncated)
                break
        else:
            out.append(d)
    return out


def _signature_cost(dot: Dot, cfg: OrientationConfig) -> np.ndarray:
    """Per marker: how unlike it the dot looks (chi-square units). A dot seen obliquely is cut by the limb and
    blurred by the foreshortening, so it may look smaller and lighter than its marker, never larger or darker."""
    dd = dot.log_darkness - _LOG_D
    dc = dot.contrast - _CONTRAST
    if dot.view_cos < cfg.plain_view_cos:   # (measured on rendered views: the core's contrast drops <= ~0.2)
        dd = np.maximum(dd, 0.0)
        dc = dc - np.clip(dc, -cfg.oblique_contrast_loss, 0.0)
    return (dd / cfg.log_darkness_sigma) ** 2 + (dc / cfg.contrast_sigma) ** 2


def _frame(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Orthonormal frame (columns) with u first and v in the plane of its first two axes (TRIAD)."""
    w = cross3(u, v)
    w /= np.linalg.norm(w)
    return np.column_stack((u, cross3(w, u), w))


# the 24 ordered pairs of perpendicular markers: R = frame(seen_i, seen_j) @ frame(e_ki, e_kj)^T scores the
# hypothesis "dot i is marker ki, dot j is kj" (TRIAD: cheap; the final fit is Wahba's)
_HYP_BODY_T = np.array([_frame(_DIRS[a], _DIRS[b]).T for a in range(6) for b in range(6)
                        if abs(_DIRS[a] @ _DIRS[b]) < 1e-9])


class OrientationVision:
    """Measures the marked ball's orientation in stereo pairs of one calibrated rig."""

    def __init__(self, calib: StereoCalibration, rho: float, config: OrientationConfig = OrientationConfig()):
        self.calib = calib
        self.rho = float(rho)
        self.cfg = config
        self._T_cw = {s: cam_from_world(calib, s) for s in SIDES}
        self._eye = {s: np.linalg.inv(self._T_cw[s])[:3, 3] for s in SIDES}

    def dots(self, images: dict[str, np.ndarray], center_world: np.ndarray) -> list[Dot]:
        c = np.asarray(center_world, float).reshape(3)
        found: list[Dot] = []
        for s in SIDES:
            if images.get(s) is not None:
                found += _view_dots(images[s], intrinsics(self.calib, s), self._T_cw[s], c, self.rho, self.cfg, s)
        return _merge(found, self.cfg.merge_rad)

    def estimate(self, left: np.ndarray | None, right: np.ndarray | None, center_world: np.ndarray,
                 prior: np.ndarray | None = None) -> OrientationEstimate:
        """The orientation (body -> world) of the ball centred at ``center_world``; ``prior`` (body -> world),
        if given, only breaks ties between hypotheses the images leave about equally likely."""
        c = np.asarray(center_world, float).reshape(3)
        dots = self.dots({"left": left, "right": right}, c)
        none = OrientationEstimate(None, tuple(dots), tuple(-1 for _ in dots), math.inf, 0.0, 0)
        if len(dots) < 2:
            return none
        cfg = self.cfg
        # an oblique dot (near the limb) is foreshortened to a few pixels: its direction and signature blur
        trust = np.array([min(1.0, d.view_cos / 0.6) for d in dots])
        sig = np.array([_signature_cost(d, cfg) for d in dots])                             # (N, 6)
        D = np.array([d.direction for d in dots])
        pairs = sorted(((a, b) for a in range(len(dots)) for b in range(a + 1, len(dots))
                        if abs(math.acos(np.clip(D[a] @ D[b], -1, 1)) - math.pi / 2) < cfg.pair_tolerance_rad),
                       key=lambda ab: -(trust[ab[0]] + trust[ab[1]]))[:3]
        if not pairs:
            return none
        views = [(self._eye[s] - c) / np.linalg.norm(self._eye[s] - c) for s in SIDES]
        V = np.array(views)                                                   # (2, 3)
        # every seed pair's 24 hypotheses at once, in the order (pair, hypothesis): ties keep that order
        Rs = np.concatenate([_frame(D[i], D[j]) @ _HYP_BODY_T for i, j in pairs])   # (H, 3, 3) each one's R
        pred = np.einsum("kc,hrc->hkr", _DIRS, Rs)                          # (H, 6, 3) marker directions
        ang = np.arccos(np.clip(np.einsum("nr,hkr->hnk", D, pred), -1.0, 1.0))   # (H, N, 6)
        cost_nk = (ang * trust[None, :, None] / cfg.angle_sigma) ** 2 + sig[None]
        k_best = np.argmin(cost_nk, axis=2)                                 # (H, N)
        c_best = np.take_along_axis(cost_nk, k_best[..., None], 2)[..., 0]
        a_best = np.take_along_axis(ang, k_best[..., None], 2)[..., 0]
        explained = (a_best < 0.4) & (c_best < cfg.outlier_cost)
        cost = np.where(explained, c_best, cfg.outlier_cost).sum(axis=1)    # (H,)
        labels_h = np.where(explained, k_best, -1)                          # (H, N)
        facing = np.einsum("hkr,vr->hkv", pred, V).max(axis=2) >= cfg.unseen_view_cos   # (H, 6)
        seen = (labels_h[:, :, None] == np.arange(6)[None, None, :]).any(axis=1)         # (H, 6)
        unseen = np.count_nonzero(facing & ~seen, axis=1)
        prior_cost = np.zeros(len(Rs))
        if prior is not None:
            # trace(prior^T R) of each hypothesis
            cosang = (np.einsum("rc,hrc->h", np.asarray(prior, float), Rs) - 1.0) / 2.0
            prior_cost = (np.arccos(np.clip(cosang, -1.0, 1.0)) / cfg.prior_sigma) ** 2
        score = cost + cfg.unseen_cost * unseen + prior_cost
        order = np.argsort(score, kind="stable")
        best = int(order[0])
        best_cost, best_prior, R = float(score[best]), float(prior_cost[best]), Rs[best]
        labels = [int(k) for k in labels_h[best]]
        # the runner-up: the best hypothesis that is a different orientation (several seeds give the same one)
        rest = order[1:]
        other = rest[np.einsum("hrc,rc->h", Rs[rest], R) < 1.0 + 2.0 * math.cos(0.5)]
        margin = float(score[other[0]]) - best_cost if other.size else math.inf
        margin_images = (float(np.min(score[other] - prior_cost[other])) if other.size else math.inf) \
            - (best_cost - best_prior)
        used = [n_ for n_, k in enumerate(labels) if k >= 0 and labels.count(k) == 1]
        if len(used) < 2:
            return OrientationEstimate(None, tuple(dots), tuple(labels), math.inf, margin, len(used), margin_images)
        # a dot is cut where the images show it cut, and also where its marker, at the identified size,
        # reaches close to the limb: there the blur merges its edge with the background before it can touch
        # the unused band (the shading's closing cannot fill a dot open to the background), so it looks whole
        # while its centroid is pulled towards the viewer as a cut one's is
        cut = {n_: dots[n_].truncated or math.cos(math.acos(min(1.0, dots[n_].view_cos))
                                                  + MARKERS[labels[n_]].radius_rad) < cfg.limb_edge_cos
               for n_ in used}
        whole = [n_ for n_ in used if not cut[n_]]
        if len(whole) >= 2:      # the dots seen whole fix the rotation; the cut ones would only bias it
            used = whole
        w = np.array([trust[n_] ** 2 for n_ in used])
        R = _wahba(D[used], _DIRS[[labels[n_] for n_ in used]], w)
        seen_from = [V[SIDES.index(dots[n_].sides[0])] for n_ in used]   # each dot's best view
        if len(whole) < len(used):
            R = _refine_cut(R, [D[n_] for n_ in used], [_DIRS[labels[n_]] for n_ in used],
                            [cut[n_] for n_ in used], seen_from, w.tolist())
        pred_used = _DIRS[[labels[n_] for n_ in used]] @ R.T
        res = np.arccos(np.clip(np.einsum("ij,ij->i", D[used], pred_used), -1, 1))
        for i, n_ in enumerate(used):
            if cut[n_]:
                # a cut dot's centroid is pulled towards the viewer, by less than its marker's radius: within
                # that, only its residual across the plane of its line of sight counts
                v = seen_from[i]
                pull = math.acos(np.clip(float(pred_used[i] @ v), -1, 1)) - math.acos(np.clip(float(D[n_] @ v), -1, 1))
                a = _across(v, D[n_])
                if a is not None and -0.02 <= pull <= MARKERS[labels[n_]].radius_rad:
                    res[i] = min(res[i], abs(float(a @ (D[n_] - pred_used[i]))))
        return OrientationEstimate(R, tuple(dots), tuple(labels), float(np.sqrt(np.mean(res ** 2))), float(margin),
                                   len(used), float(margin_images))
