"""Short exact paths inside the workspace (beyond the paper): a vectorised numerical search.

Unknowns are the segment displacements in units of ``rho``, ``u_i = v_i / rho`` (``|u_i|`` is the roll angle,
``w_i = z x u_i`` its rotation vector). The constraints are

    sum_i u_i = (goal - start) / rho                       (2 equations)
    log(R_rel^T exp(w_k) ... exp(w_1)) = 0                  (3 equations)

so ``k`` segments leave a ``(2k - 5)``-parameter family of solutions (FACTS: with 3 segments, exact paths
inside the square existed in every case tried; 4 segments are shorter still and converge more easily).
From many fixed random seeds at once (numpy batches; at these sizes numpy's per-call overhead dominates,
so extra seeds are nearly free) we run damped Gauss-Newton onto the constraint manifold, then
projected-gradient descent of the total length plus a penalty pulling intermediate waypoints into the
square, then Newton polishing to machine precision. Candidates are re-verified on their actual waypoints
(orientation within 1e-9 rad through :func:`integrate_path`, every waypoint inside the square) and the
shortest verified one wins; if none verifies, :class:`PlanningError` — never an inexact path.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ballplate_common.planner.paper import (
    EXACT_ROTATION_TOL,
    INSIDE_TOL,
    Plan,
    PlanningError,
    Request,
    finish,
    inside,
    plan_paper,
    rotation_error,
)


@dataclass(frozen=True)
class SearchSettings:
    """Sizes of the numerical search. Fixed seed: the same request always gives the same plan."""

    segments: tuple[int, ...] = (5,)
    seeds: int = 64                  # per segment count
    feasibility_iters: int = 8
    descent_iters: int = 40
    polish_iters: int = 4
    step_start: float = 0.25         # projected-gradient step (rad of roll) at the start of the descent
    step_end: float = 0.002
    margin: float = 0.002            # m: the penalty aims this far inside the square
    penalty: float = 20.0
    candidates: int = 8              # shortest candidates re-verified through integrate_path
    fallback: tuple[tuple[int, int], ...] = ((4, 256), (6, 256))   # (segments, seeds) if nothing verified
    seed: int = 20240611


DEFAULT_SETTINGS = SearchSettings()


def _quaternion_tables() -> tuple[np.ndarray, np.ndarray]:
    """Constant tables that make the quaternion product and the quaternion-to-matrix map one matmul each
    on the flattened outer product (the batches are small: numpy's per-call overhead is what costs).

    ``T[i, j, k]``: ``(a * b)_i = sum_jk T[i, j, k] a_j b_k``; ``C[:, :, k, m]``: ``R(q) = sum_km C q_k q_m``.
    """
    basis = np.eye(4)

    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
        return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])

    def mat(q: np.ndarray) -> np.ndarray:   # the quadratic form that equals R(q) for unit q
        w, v = q[0], q[1:]
        K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        return (w * w - v @ v) * np.eye(3) + 2.0 * np.outer(v, v) + 2.0 * w * K

    T = np.array([[[mul(basis[j], basis[k])[i] for k in range(4)] for j in range(4)] for i in range(4)])
    C = np.zeros((3, 3, 4, 4))
    for k in range(4):
        for m in range(4):                  # polarisation of the symmetric bilinear form
            C[:, :, k, m] = 0.25 * (mat(basis[k] + basis[m]) - mat(basis[k] - basis[m]))
    return T, C


_T, _C = _quaternion_tables()
_QMUL = np.ascontiguousarray(_T.reshape(4, 16).T)      # (a outer b).flat @ _QMUL = a * b
_QMAT = np.ascontiguousarray(_C.reshape(9, 16).T)      # (q outer q).flat @ _QMAT = R(q).flat


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternion batches (..., 4), scalar first."""
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(outer.shape[:-2] + (16,)) @ _QMUL


def _qmatrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    outer = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    return (outer @ _QMAT).reshape(q.shape[:-1] + (3, 3))


def _qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of unit quaternions, angle in [0, pi] (robust at 0 and pi)."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 0])
    tiny = s <= 1e-12
    scale = np.where(tiny, 2.0 / np.maximum(q[..., 0], 1e-300), ang / np.where(tiny, 1.0, s))
    return v * scale[..., None]


def _rolls(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions (..., 4) of the rolls along u (..., 2) (rho units) and ``J_l(w) dw/du`` (..., 3, 2).

    The roll along ``u`` has rotation vector ``w = z x u = (-u_y, u_x, 0)``; ``J_l`` is the left Jacobian
    of SO(3), so the second result says how a change of ``u`` moves the roll (left perturbation).
    """
    ux, uy = u[..., 0], u[..., 1]
    t2 = ux * ux + uy * uy
    th = np.sqrt(t2)
    sh, ch = np.sin(0.5 * th), np.cos(0.5 * th)
    small = th < 1e-2
    safe = np.where(small, 1.0, th)
    h = np.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, sh / safe)          # sin(th/2) / th
    b = 2.0 * h * h                                                               # (1 - cos th) / th^2
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (safe - 2.0 * sh * ch) / safe**3)
    wx, wy = -uy, ux
    q = np.zeros(u.shape[:-1] + (4,))
    q[..., 0], q[..., 1], q[..., 2] = ch, h * wx, h * wy
    # J_l = I + b K + c K^2 with K = hat(wx, wy, 0); dw/du_x = e_y, dw/du_y = -e_x.
    cxy = c * wx * wy
    Ju = np.empty(u.shape[:-1] + (3, 2))
    Ju[..., 0, 0], Ju[..., 1, 0], Ju[..., 2, 0] = cxy, 1.0 - c * wx * wx, b * wx
    Ju[..., 0, 1], Ju[..., 1, 1], Ju[..., 2, 1] = c * wy * wy - 1.0, -cxy, b * wy
    return q, Ju


class _Problem:
    """The constraint system of one request for a batch of k-segment candidates."""

    def __init__(self, req: Request, k: int, margin: float) -> None:
        x, y, z, w = Rotation.from_matrix(req.R_rel).as_quat()
        qRc = np.array([w, -x, -y, -z])                      # conjugate of R_rel, scalar first
        self.left = np.einsum("ijk,j->ik", _T, qRc).T          # a @ left = qRc * a
        self.D = (req.goal - req.start) / req.rho
        self.s0 = req.start / req.rho
        self.half = (req.workspace_half - margin) / req.rho
        self.k = k
        self.top = np.tile(np.eye(2), (1, k))

    def residual(self, u: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Residual c (B, 5) and Jacobian (B, 5, 2k) of u (B, k, 2). The rotation rows are the left
        perturbation of ``R_rel^T P``, so ``J du = -c`` cancels the (log) error to first order."""
        B, k = u.shape[0], self.k
        q, Ju = _rolls(u)
        a = np.empty_like(q)                                # a[:, i] = q_{k-1} ... q_{i+1}
        a[:, k - 1] = (1.0, 0.0, 0.0, 0.0)
        for i in range(k - 2, -1, -1):
            a[:, i] = _qmul(a[:, i + 1], q[:, i + 1])
        c = np.concatenate([u.sum(axis=1) - self.D, _qlog(_qmul(a[:, 0], q[:, 0]) @ self.left)], axis=1)
        if not jacobian:
            return c, None
        M = _qmatrix(a @ self.left)                          # R_rel^T A_i, (B, k, 3, 3)
        J = np.empty((B, 5, 2 * k))
        J[:, :2, :] = self.top
        J[:, 2:, :] = (M @ Ju).transpose(0, 2, 1, 3).reshape(B, 3, 2 * k)
        return c, J

    def length_gradient(self, u: np.ndarray, penalty: float) -> np.ndarray:
        """Gradient (B, 2k) of sum |u_i| + penalty * sum (excess of intermediate waypoints over the square)^2."""
        g = u / np.sqrt(np.sum(u * u, axis=-1, keepdims=True) + 1e-6)
        p = self.s0 + np.cumsum(u, axis=1)[:, :-1]
        gp = 2.0 * penalty * np.maximum(np.abs(p) - self.half, 0.0) * np.sign(p)
        g[:, :-1] += np.cumsum(gp[:, ::-1], axis=1)[:, ::-1]
        return g.reshape(len(u), 2 * self.k)


def _limit(dx: np.ndarray, limit: float) -> np.ndarray:
    """Scale each row of dx down to norm <= limit (keeps far-off seeds from jumping around)."""
    n = np.sqrt(np.sum(dx * dx, axis=1, keepdims=True))
    return dx * np.minimum(1.0, limit / np.maximum(n, 1e-300))


def _search(req: Request, k: int, cfg: SearchSettings, rng: np.random.Generator) -> np.ndarray:
    """Converged candidates (M, k, 2) in rho units, inside the square, shortest first; possibly empty."""
    prob = _Problem(req, k, cfg.margin)
    n = cfg.seeds
    ang = rng.uniform(-np.pi, np.pi, size=(n, k))
    mag = rng.uniform(0.2, np.pi, size=(n, k))
    x = (np.stack([mag * np.cos(ang), mag * np.sin(ang)], axis=-1) + prob.D / k).reshape(n, 2 * k)
    eye5 = np.eye(5)
    for _ in range(cfg.feasibility_iters):
        c, J = prob.residual(x.reshape(-1, k, 2))
        Jt = J.transpose(0, 2, 1)
        x = x + _limit(-(Jt @ np.linalg.solve(J @ Jt + 1e-6 * eye5, c[..., None]))[..., 0], 1.0)
    c, _ = prob.residual(x.reshape(-1, k, 2), jacobian=False)
    x = x[np.sqrt(np.sum(c * c, axis=1)) < 1e-3]
    if len(x) == 0:
        return np.empty((0, k, 2))
    for alpha in np.geomspace(cfg.step_start, cfg.step_end, cfg.descent_iters):
        u = x.reshape(-1, k, 2)
        c, J = prob.residual(u)
        g = prob.length_gradient(u, cfg.penalty)
        Jt = J.transpose(0, 2, 1)
        y = np.linalg.solve(J @ Jt + 1e-12 * eye5, np.stack([c, (J @ g[..., None])[..., 0]], axis=-1))
        newton, tangent = -(Jt @ y[..., :1])[..., 0], g - (Jt @ y[..., 1:])[..., 0]
        x = x + _limit(newton - alpha * tangent, 1.0)
    for _ in range(cfg.polish_iters):
        c, J = prob.residual(x.reshape(-1, k, 2))
        r = np.max(np.abs(c), axis=1)
        if np.all((r < 1e-14) | (r > 1e-6)):      # converged, or hopeless (dropped below)
            break
        Jt = J.transpose(0, 2, 1)
        x = x - (Jt @ np.linalg.solve(J @ Jt + 1e-14 * eye5, c[..., None]))[..., 0]
    else:
        c, _ = prob.residual(x.reshape(-1, k, 2), jacobian=False)
    u = x.reshape(-1, k, 2)
    pts = req.start + req.rho * np.cumsum(u, axis=1)[:, :-1]
    ok = (np.sqrt(np.sum(c * c, axis=1)) < 1e-11) & np.all(np.abs(pts) <= req.workspace_half + INSIDE_TOL, axis=(1, 2))
    u = u[ok]
    return u[np.argsort(np.sqrt(np.sum(u * u, axis=-1)).sum(axis=1))]


def plan_shortest(req: Request, settings: SearchSettings = DEFAULT_SETTINGS) -> Plan:
    """The shortest verified exact path inside the workspace square that the search finds."""
    half = req.workspace_half
    if not (inside(req.start[None], half) and inside(req.goal[None], half)):
        raise PlanningError(
            f"start {req.start.tolist()} or goal {req.goal.tolist()} lies outside the workspace |x|, |y| <= {half:g} m"
        )
    direct = finish("shortest", [req.start, req.goal], req)
    if rotation_error(direct.waypoints, req) <= EXACT_ROTATION_TOL:
        return direct                       # one straight roll (or nothing at all) already does it
    paper = plan_paper(req)
    best = Plan("shortest", paper.waypoints, paper.length_m, True) if paper.inside_workspace else None
    rng = np.random.default_rng(settings.seed)
    tiers = [[(k, settings.seeds) for k in settings.segments]] + [[t] for t in settings.fallback]
    for tier in tiers:
        found: list[Plan] = []
        for k, n in tier:
            for u in _search(req, k, replace(settings, seeds=n), rng)[: settings.candidates]:
                W = np.vstack([req.start, req.start + req.rho * np.cumsum(u, axis=0)])
                W[-1] = req.goal              # the end point is the goal up to rounding: make it exact
                found.append(finish("shortest", W, req))
        shortest = next((p for p in sorted(found, key=lambda p: p.length_m) if _admissible(p, req)), None)
        if shortest is not None:
            return shortest if best is None or shortest.length_m < best.length_m else best
    if best is not None:
        return best                           # the paper's own path happens to stay inside
    raise PlanningError("no exact path inside the workspace was found")


def _admissible(plan: Plan, req: Request) -> bool:
    return plan.inside_workspace and rotation_error(plan.waypoints, req) <= EXACT_ROTATION_TOL
