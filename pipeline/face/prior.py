"""The ICT shape prior fitted to a scan: the base model's identity modes, expression blendshapes
and a similarity pose (thesis section 4.4; the classic 3DMM fitting step, Blanz & Vetter 1999).
The wrap starts non-rigid ICP from it, the landmark stage's model fit and the ear fit use it with
their own settings; it lives here, below every stage (issue 16), not in ``wrap``.

Model: V(w, e, s, R, t) = s R (V0 + B w + E e) + t, with B the identity modes (N(0,1) weights)
and E the expression shapes (ICT's ARKit-style blendshapes, weight 1 = the full expression).
MAP estimate under w ~ N(0, I), alternating with closest-point matching; each round is one
Gauss-Newton step linearised in (w, e, log s, rotation vector, t):

    min  sum_i rho( n_i . (V_i - u_i) )  +  lambda_L(k) sum_l c_l ||V_l - p_l||^2  +  ||w||^2
         + lambda_e ||e||^2 + lambda_1 sum_k e_k + (log s / sigma_s)^2 + (|omega| / sigma_R)^2
                                                                             [s.t. 0 <= e <= 1]

* Expressions (the wrap fits all 53; the landmark model fit and the ear fit keep the default,
  jawOpen alone, unbounded): a smile or a grimace is not in the identity span, and without its
  blendshapes the identity modes bend the whole face to imitate it (1.2-1.7 mm mean error on
  smiling ICT heads vs 0.15-0.24 mm with them). Their weights are box-constrained to [0, 1] as
  ARKit weights are (``expression_bounds``): a negative smile is no expression a face can make,
  and the stabilizer removes exactly these weights, so they must mean what the blendshapes mean.
  Each Gauss-Newton step is then a bounded QP solved exactly (``_bounded_step``) rather than
  clamped, so the other weights re-balance against a weight held at its bound. A lasso
  (``expression_l1``) keeps out-of-span differences from being imitated: without it, on ICT heads
  with smooth bumps added, eyeLookIn + eyeLookOut and brow weights went to ~1 together and the
  face error rose from 0.75 to 0.99 mm (dev seed 1201).

* Dense rows are point-to-plane (n_i the scan normal at the closest point u_i) with the
  rejections of ``correspondence`` (scan boundary, normals > 90 degrees apart, too far) and a
  Geman-McClure weight rho'(r)/r = 1 / (1 + (r / tau)^2)^2 (iteratively reweighted): a scan
  region the modes cannot represent, or a wrong match, loses its pull instead of bending the
  whole face.
* The pose is fitted with the shape because the landmark alignment that defines the base frame
  is off by degrees and percent of scale when the landmarks are detected; without it the
  identity modes absorb the misalignment and tangential placement suffers.
* Landmarks steer only the first rounds: lambda_L decays geometrically from
  ``landmark_weight_start`` to ``landmark_weight`` over the first ``landmark_iterations``
  rounds, then dense rounds follow with the final (small) weight. Detected landmarks are off by
  millimetres; dense correspondences are not, once the face is roughly in place. Per-landmark
  confidences ``c_l`` (landmarks.json) and the jaw-contour scale (silhouette points) weight
  them.

Written here because it is a few lines of least squares on our model; no package fits ICT modes
with a pose to meshes.
"""
from __future__ import annotations

import logging

import numpy as np

from scipy.spatial.transform import Rotation

from ..geometry.topology import vertex_normals
from .surface import ScanSurface

log = logging.getLogger("scan3dmm.face")


def _cross_matrix(x: np.ndarray) -> np.ndarray:
    """(N, 3, 3) matrices [x]_x with [x]_x v = x cross v."""
    z = np.zeros(len(x))
    return np.stack([np.c_[z, -x[:, 2], x[:, 1]], np.c_[x[:, 2], z, -x[:, 0]], np.c_[-x[:, 1], x[:, 0], z]], axis=1)


def fit_shape_prior(base, surface: ScanSurface, landmarks: np.ndarray | None, n_modes: int = 100,
                    expressions=("jawOpen",), landmark_weight: float = 0.02, landmark_weight_start: float = 20.0,
                    landmark_iterations: int = 4, sigma_mm: float = 1.0, robust_mm: float = 2.0,
                    iterations: int = 10, max_distance_mm: float = 10.0, landmark_confidence=None,
                    landmark_index=None, fit_pose: bool = True, pose_sigma_scale: float = 0.1,
                    pose_sigma_deg: float = 10.0, expression_bounds=None, expression_prior: float = 0.1,
                    expression_l1: float = 0.0):
    """Return (vertices, coefficients dict) of the model fitted to ``surface`` (base frame, mm).

    ``coefficients`` holds the mode weights by name plus ``scale``, ``rotation_deg`` (angle of
    the fitted rotation), ``rx, ry, rz`` (its rotation vector, radians) and ``tx, ty, tz``: the
    fit is V = scale R(r) (V0 + B w) + t.

    ``expressions``: names of ``base.expression`` shapes fitted with the identity, or ``"all"``
    (ICT's 53 ARKit-style blendshapes). ``expression_prior`` is the weight lambda_e of the
    penalty lambda_e ||e||^2 on their weights (default 0.1, a weak pull to neutral).
    ``expression_bounds`` ``(lo, hi)`` box-constrains them (ARKit weights live in [0, 1]; a
    negative smile is not a face): each Gauss-Newton step then solves the bounded quadratic
    program

        min_d  1/2 d^T H d - g^T d    s.t.  lo - e <= d_e <= hi - e

    as the bounded least-squares problem min ||L^T d - L^{-1} g||^2 (H = L L^T, Cholesky) with
    scipy's ``lsq_linear`` (BVLS, Stark & Parker 1995). None (the default) keeps the unbounded
    solve of H d = g, bit for bit the fit before these options existed. ``expression_l1`` (with
    bounds from 0 only) adds lambda_1 sum_k e_k, a lasso on the non-negative weights: a
    blendshape enters only when it explains more than lambda_1 of the (weighted, mm^2) residual
    gradient, so small out-of-span differences are not imitated by many spurious weights."""
    V0 = base.vertices.astype(float)
    n = len(V0)
    F = base.faces.astype(np.int64)
    k_id = min(n_modes, base.identity.shape[0])
    if isinstance(expressions, str):
        if expressions != "all":
            raise ValueError(f"expressions must be a list of names or 'all', got {expressions!r}")
        expressions = base.expression_names
    expressions = tuple(expressions)
    cols = [base.identity[k].astype(float) for k in range(k_id)]
    names = [f"identity{k:02d}" for k in range(k_id)]
    for e in expressions:
        cols.append(base.expression[base.expression_names.index(e)].astype(float))
        names.append(e)
    B3 = np.stack(cols, axis=2) if cols else np.zeros((n, 3, 0))  # (n, 3, K) model frame
    K = B3.shape[2]
    prior = np.r_[np.ones(k_id), np.full(len(expressions), float(expression_prior))]
    P = K + 7  # + log-scale, rotation vector, translation
    lm_idx = np.asarray(base.landmarks68 if landmark_index is None else landmark_index, np.int64)
    conf = np.ones(len(lm_idx)) if landmark_confidence is None else np.asarray(landmark_confidence, float)
    x = np.zeros(K)
    s, R, t = 1.0, np.eye(3), np.zeros(3)
    omega_total = np.zeros(3)
    M = V0.copy()  # model-frame shape V0 + B x
    V = M.copy()
    for it in range(iterations):
        tgt, valid, d = surface.match(V, vertex_normals(V, F), max_distance_mm)
        nv = surface.last_normals[valid]
        r = np.einsum("ij,ij->i", nv, tgt[valid] - V[valid])  # point-to-plane residuals
        w_r = 1.0 / (1.0 + (r / robust_mm) ** 2) ** 2          # Geman-McClure IRLS weights
        # Jacobian of n . V_i w.r.t. (dx, dlog s, domega, dt): s (R^T n) . B_i, n . sRM_i,
        # (sRM_i x n), n.
        nm = nv @ R  # rows R^T n_i
        SRM = s * (M[valid] @ R.T)
        J = np.empty((len(nv), P))
        J[:, :K] = s * np.einsum("ij,ijk->ik", nm, B3[valid])
        J[:, K] = np.einsum("ij,ij->i", nv, SRM)
        J[:, K + 1:K + 4] = np.cross(SRM, nv)
        J[:, K + 4:] = nv
        Jw = J * (w_r / sigma_mm ** 2)[:, None]
        H = J.T @ Jw
        g = Jw.T @ r
        H[:K, :K] += np.diag(prior)
        g[:K] -= prior * x
        if fit_pose:
            H[K, K] += 1.0 / pose_sigma_scale ** 2
            g[K] -= np.log(s) / pose_sigma_scale ** 2
            ws = 1.0 / np.deg2rad(pose_sigma_deg) ** 2
            H[K + 1:K + 4, K + 1:K + 4] += ws * np.eye(3)
            g[K + 1:K + 4] -= ws * omega_total
        else:  # translation only
            H[K:K + 4, K:K + 4] += 1e12 * np.eye(4)
        lw = 0.0
        if landmarks is not None and len(lm_idx):
            frac = min(it / max(landmark_iterations - 1, 1), 1.0)
            lw = landmark_weight_start ** (1 - frac) * landmark_weight ** frac
            L = V[lm_idx]
            SRL = s * (M[lm_idx] @ R.T)
            JL = np.zeros((len(lm_idx), 3, P))
            JL[:, :, :K] = s * np.einsum("ab,lbk->lak", R, B3[lm_idx])
            JL[:, :, K] = SRL
            JL[:, :, K + 1:K + 4] = -_cross_matrix(SRL)   # omega x y = -[y]_x omega
            JL[:, :, K + 4:] = np.eye(3)
            JL = JL.reshape(-1, P)
            wl = lw * np.repeat(conf, 3) / sigma_mm ** 2
            H += JL.T @ (wl[:, None] * JL)
            g += JL.T @ (wl * (np.asarray(landmarks, float) - L).reshape(-1))
        if expression_bounds is None or not expressions:
            step = np.linalg.solve(H, g)
        else:
            g[k_id:K] -= expression_l1
            step = _bounded_step(H, g, x[k_id:], k_id, expression_bounds)
        x = x + step[:K]
        M = V0 + B3 @ x
        if fit_pose:
            s = s * float(np.exp(step[K]))
            dR = Rotation.from_rotvec(step[K + 1:K + 4]).as_matrix()
            R = dR @ R
            omega_total = omega_total + step[K + 1:K + 4]
        t = t + step[K + 4:]
        V = s * (M @ R.T) + t
        ex = {e: round(float(x[k_id + j]), 3) for j, e in enumerate(expressions) if abs(x[k_id + j]) > 0.05}
        log.info("shape prior: iter %d, landmark weight %.3g, %.1f%% matched, median %.3f mm, scale %.4f, %s", it, lw,
                 100 * valid.mean(), float(np.median(d[valid])) if valid.any() else float("nan"), s, ex)
    rv = Rotation.from_matrix(R).as_rotvec()
    angle = float(np.rad2deg(np.linalg.norm(rv)))
    coef = dict(zip(names, x.tolist()))
    coef.update({"scale": s, "rotation_deg": angle, "tx": float(t[0]), "ty": float(t[1]), "tz": float(t[2]),
                 "rx": float(rv[0]), "ry": float(rv[1]), "rz": float(rv[2])})  # rotation vector, radians
    return V, coef


def _bounded_step(H: np.ndarray, g: np.ndarray, e: np.ndarray, k_id: int, bounds) -> np.ndarray:
    """Gauss-Newton step d minimising 1/2 d^T H d - g^T d with the expression weights e + d_e
    kept in ``bounds`` (the other parameters free).

    Solved by the primal-dual active-set method for box-constrained QPs (Hintermueller, Ito,
    Kunisch 2002; Kunisch & Rendl 2003): with multipliers mu = g - H d, guess the active sets
    A+ = {d_i + mu_i / c_i > hi_i}, A- = {d_i + mu_i / c_i < lo_i} (c_i = H_ii), fix those d_i at their bound,
    solve the free block H_II d_I = g_I - H_IA d_A (one Cholesky of at most 160 x 160), repeat
    until the sets no longer change; the result satisfies the KKT conditions exactly (checked).
    Hand-written (a dozen lines): scipy has no dense box-QP solver, and its BVLS
    (``lsq_linear(method="bvls")`` on the Cholesky factor of H, Stark & Parker 1995), which gives
    the same unique minimiser, calls an SVD least squares ~25 times per step: it was half of the
    wrap's shape-prior CPU. BVLS stays the fallback should the active sets cycle."""
    from scipy.linalg import cho_factor, cho_solve

    lo_e, hi_e = (float(b) for b in bounds)
    P = len(g)
    lo, hi = np.full(P, -np.inf), np.full(P, np.inf)
    ne = len(e)
    lo[k_id:k_id + ne] = lo_e - e
    hi[k_id:k_id + ne] = hi_e - e
    lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
    d = cho_solve(cho_factor(H), g)
    mu = np.zeros(P)
    c = np.diag(H)  # per-variable c_i = H_ii (a scalar c cycles: H's diagonal spans 1e-1..1e5)
    up = lw = np.zeros(P, bool)
    for _ in range(50):
        up_new, lw_new = d + mu / c > hi, d + mu / c < lo
        if _ > 0 and np.array_equal(up_new, up) and np.array_equal(lw_new, lw):
            break
        up, lw = up_new, lw_new
        act = up | lw
        d = np.where(up, hi, np.where(lw, lo, 0.0))
        free = ~act
        if free.any():
            Hf = H[np.ix_(free, free)]
            d[free] = cho_solve(cho_factor(Hf), g[free] - H[np.ix_(free, act)] @ d[act])
        mu = np.where(act, g - H @ d, 0.0)
    scale = max(float(np.abs(g).max()), 1e-12)
    kkt = (np.all(d <= hi + 1e-12) and np.all(d >= lo - 1e-12) and np.all(mu[up] >= -1e-9 * scale)
           and np.all(mu[lw] <= 1e-9 * scale) and np.array_equal(d + mu / c > hi, up) and np.array_equal(d + mu / c < lo, lw))
    if kkt:
        return d
    log.debug("shape prior: active-set QP did not settle, BVLS fallback")
    return _bounded_step_bvls(H, g, lo, hi)


def _bounded_step_bvls(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The same step by BVLS: lsq_linear on the Cholesky factor of H (H = L L^T)."""
    from scipy.linalg import cho_factor, solve_triangular
    from scipy.optimize import lsq_linear

    L, _ = cho_factor(H, lower=True)
    L = np.tril(L)
    rhs = solve_triangular(L, g, lower=True)
    return lsq_linear(L.T, rhs, bounds=(lo, hi), method="bvls", tol=1e-12).x
