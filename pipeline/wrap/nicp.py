"""Optimal-step non-rigid ICP (Amberg, Romdhani, Vetter 2007) with landmark terms.

Every template vertex i carries an affine transform X_i (4x3). For a stiffness alpha the
energy is (Amberg eq. 1-6; thesis section 4.4, the wrapping step):

    E(X) = || W (D X - U) ||^2  +  alpha^2 || (M (x) G) X ||^2  +  beta^2 || D_L X - U_L ||^2

with D the (n x 4n) matrix of homogeneous template vertices, U the closest scan points, M the
edge-vertex incidence matrix, G = diag(1, 1, 1, gamma), D_L the landmark rows and U_L the
landmark positions. E is quadratic in X; its normal equations A X = B are sparse SPD
(4n x 4n, three right-hand sides) and solved by CHOLMOD in a nested-dissection order of the
template's vertex graph (``OptimalStepNICP._block_factor``; without CHOLMOD
``pipeline.geometry.solve.spd_factor``'s SuperLU fallback).

Speed (our addition, not in Amberg): a rejected correspondence (hole border, normal flip, too
far) or a low-confidence landmark is not given weight 0, which would change A each iteration;
instead its target is blended towards the vertex's current position, U_i = w_i u_i +
(1 - w_i) v_i. The gradient of that term vanishes exactly where w_i (v_i - u_i) does, so the
fixed point of each stiffness level is the weighted Amberg solution, while A depends only on the
template, alpha and beta: it is factorized once per stiffness level and reused for every
iteration and every scan (the factors are cached per template). The price: a rejected region
converges to its fixed point only as fast as stiffness spreads the surrounding motion into it,
slowly at low stiffness, so a hole keeps roughly the shape reached at the stiffer levels (the
behaviour one wants over missing data).

Bidirectional correspondences (Amberg et al. 2007 section 3.2 uses template->scan only; Li,
Sumner, Pauly 2008 and Li et al. 2009 add scan->template closest points): at the levels where
``backward_weight`` mu > 0, every scan sample s_j (off the scan boundary) is matched to its
closest point p_j on the current template (triangle t_j, barycentric b_jk), rejected when the
template normal there and the scan normal differ by more than ``max_angle_deg`` or when it is
farther than the level's ``max_distance_mm``. The term mu sum_j ||sum_k b_jk v_k - s_j||^2 is
linearised per vertex by moving the triangle rigidly: vertex k collects weight
m_k = r sum_j b_jk (r = accepted template matches / accepted scan samples, so mu = 1 weighs
both directions alike) and target v_k + sum_j b_jk (s_j - p_j) / sum_j b_jk. It is merged with
the template->scan target u_k (weight w_k in {0, 1}) into one row,
t_k = (w_k u_k + mu m_k q_k) / (w_k + mu m_k), blended with weight min(1, w_k + mu m_k) as
above, so the factorization stays the template's. Scan regions the template->scan matches miss
(a bump's tip, the far side of a crease) then pull the nearest template vertices.

Final projection (``projection_smoothness`` lambda, None: off; the last step of Li et al. 2009
and of commercial wrappers): after the last level the vertices V0 are moved to
argmin_V sum_i w_i ||v_i - c_i||^2 + lambda ||L (V - V0)||^2, c_i the closest scan point (the
same rejections; rejected rows keep v_i), L the uniform graph Laplacian of the template
(``relax.uniform_laplacian``): each vertex goes onto the scan while the Laplacian term keeps
the NICP result's local shape and vertex distribution. (I + lambda L^T L) is factorized once per
template; ``projection_iterations`` rounds re-query the closest points.

Coordinates are normalised internally (template centroid, RMS radius 1) so the stiffness
schedule does not depend on the unit or head size.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..geometry.topology import vertex_normals
from ..core.progress import progress
from ..face.surface import ScanSurface
from ..geometry.closest import ClosestPointIndex
from ..geometry.solve import spd_factor

log = logging.getLogger("scan3dmm.wrap")


@dataclass
class NICPResult:
    vertices: np.ndarray            # (n, 3) registered template, scan frame
    valid: np.ndarray               # (n,) last iteration's accepted correspondences
    distance: np.ndarray            # (n,) last closest-point distances (scan units)
    iterations: list = field(default_factory=list)  # per iteration: level, alpha, moved, valid fraction
    seconds: float = 0.0
    setup_seconds: float = 0.0


def edge_incidence(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Edge-vertex incidence matrix M (one row per unique edge, -1 / +1), Amberg eq. 4."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    e = np.unique(e, axis=0)
    r = np.arange(len(e))
    return sp.csr_matrix((np.r_[-np.ones(len(e)), np.ones(len(e))], (np.r_[r, r], np.r_[e[:, 0], e[:, 1]])),
                         shape=(len(e), n_vertices))


class OptimalStepNICP:
    """Register a template mesh onto scans (scikit-learn style: ``fit`` the template once,
    ``register`` many scans).

    Parameters
    ----------
    stiffness : decreasing alphas of the coarse-to-fine schedule (normalised units).
    landmark_weight : beta per level (same length as ``stiffness``).
    max_iter : ICP iterations per level at most.
    tol_mm : stop a level when no vertex moved more than this (template units, mm).
    max_distance_mm : per-level rejection distance (template units, mm).
    max_angle_deg : reject matches whose normals disagree by more than this.
    gamma : weight of the translation column in G (Amberg's gamma).
    boundary_rings : scan boundary faces grown by this many rings are rejected.
    reject_boundary : reject matches on scan boundary faces (off only to show why it is on).
    refactor_fraction : None keeps the template factorizations (blended targets for rejected
        matches, fast, cached across scans). A fraction f re-weights instead: at the start of each
        level (and again when more than f of the vertices changed acceptance since) the matrix is
        rebuilt with weight 0 for rejected matches and factorized for this scan (Amberg's
        weighting), so unmatched regions (a neck cut off by the scan, holes) follow the stiffness
        freely instead of staying where they were. Costs one factorization per level and scan.
    point_to_plane : pull each vertex to its projection on the scan's tangent plane at the
        closest point instead of the closest point itself (our variant: the same fixed matrix,
        but tangential placement is left to stiffness and landmarks, which stops sliding).
    landmark_robust_mm : None (landmarks weighted by their confidence alone) or the scale tau of
        a Geman-McClure weight per landmark and iteration, c_l / (1 + (r_l / tau)^2)^2 with r_l
        the landmark's current distance to its target: a landmark that disagrees with where the
        surface fit put its vertex by much more than tau loses its pull (detected landmarks
        millimetres off) while agreeing ones keep steering the tangential placement at the fine
        levels. It enters through the same target blending as the confidence (no new
        factorization). Meant for a template already placed (a shape-prior start): far from the
        scan every landmark is "far" and would lose its pull.
    backward_weight : None or mu per level: weight of the scan->template correspondences
        (0 at a level: template->scan only). Needs ``refactor_fraction=None`` (an error otherwise).
    backward_samples : at most this many scan samples (a fixed random subset) per iteration.
    backward_point_to_plane : move the template point towards the scan sample only along the scan
        normal there, n_j n_j^T (s_j - p_j) (no tangential pull: the point-to-point pull slides
        vertices towards where the scan happens to be sampled densely).
    projection_smoothness : None or lambda of the final per-vertex projection.
    projection_iterations : closest-point rounds of the final projection.
    """

    def __init__(self, stiffness=(30.0, 10.0, 3.0, 1.0), landmark_weight=(3.0, 2.0, 1.0, 0.5),
                 max_iter=5, tol_mm=0.02, max_distance_mm=(20.0, 10.0, 5.0, 3.0), max_angle_deg=90.0,
                 gamma=1.0, boundary_rings=1, point_to_plane=True, reject_boundary=True, refactor_fraction=None,
                 landmark_robust_mm=None, backward_weight=None, backward_samples=20000,
                 projection_smoothness=None, projection_iterations=2, backward_point_to_plane=False):
        if not (len(stiffness) == len(landmark_weight) == len(max_distance_mm)):
            raise ValueError("stiffness, landmark_weight and max_distance need one value per level")
        self.stiffness = tuple(float(a) for a in stiffness)
        self.landmark_weight = tuple(float(b) for b in landmark_weight)
        self.max_iter = int(max_iter)
        self.tol_mm = float(tol_mm)
        self.max_distance_mm = tuple(float(d) for d in max_distance_mm)
        self.max_angle_deg = float(max_angle_deg)
        self.gamma = float(gamma)
        self.boundary_rings = int(boundary_rings)
        self.point_to_plane = bool(point_to_plane)
        self.reject_boundary = bool(reject_boundary)
        self.refactor_fraction = None if refactor_fraction is None else float(refactor_fraction)
        self.landmark_robust_mm = None if landmark_robust_mm is None else float(landmark_robust_mm)
        if backward_weight is not None and len(backward_weight) != len(stiffness):
            raise ValueError("backward_weight needs one value per level")
        if backward_weight is not None and refactor_fraction is not None and any(float(m) > 0 for m in backward_weight):
            # the scan->template rows enter through the fixed template factorization's blended targets
            raise ValueError("backward_weight needs refactor_fraction=None (the re-weighted factorizations "
                             "have no rows for the scan->template correspondences)")
        self.backward_weight = None if backward_weight is None else tuple(float(m) for m in backward_weight)
        self.backward_samples = int(backward_samples)
        self.backward_point_to_plane = bool(backward_point_to_plane)
        self.projection_smoothness = None if projection_smoothness is None else float(projection_smoothness)
        self.projection_iterations = int(projection_iterations)

    # -- template -----------------------------------------------------------------------
    def fit(self, vertices: np.ndarray, faces: np.ndarray, landmark_index=None, landmark_scale=None):
        """Precompute the template's matrices; the per-level factorizations are built lazily
        and kept. ``landmark_scale`` (per landmark, default 1) multiplies beta."""
        V = np.asarray(vertices, float)
        self.faces_ = np.asarray(faces, np.int64)
        self.center_ = V.mean(axis=0)
        self.scale_ = float(np.sqrt(((V - self.center_) ** 2).sum(axis=1).mean()))
        self.V_ = (V - self.center_) / self.scale_
        n = len(V)
        self.n_ = n
        self.Vh_ = np.c_[self.V_, np.ones(n)]
        M = edge_incidence(self.faces_, n)
        G = sp.diags([1.0, 1.0, 1.0, self.gamma])
        self.K_ = sp.kron((M.T @ M).tocsr(), G @ G, format="csr")
        rows = np.repeat(np.arange(n), 4)
        self.D_ = sp.csr_matrix((self.Vh_.ravel(), (rows, np.arange(4 * n))), shape=(n, 4 * n))
        self.DtD_ = (self.D_.T @ self.D_).tocsr()
        self.lm_ = np.asarray([] if landmark_index is None else landmark_index, np.int64)
        self.lm_scale_ = np.ones(len(self.lm_)) if landmark_scale is None else np.asarray(landmark_scale, float)
        DL = self.D_[self.lm_] if len(self.lm_) else sp.csr_matrix((0, 4 * n))
        self.DL_ = sp.diags(self.lm_scale_) @ DL if len(self.lm_) else DL
        self.DLtDL_ = (self.DL_.T @ self.DL_).tocsr()
        self._factors = {}
        self._block_symbolic = None   # (permutation, inverse, CHOLMOD analysis) shared by the levels
        return self

    def _factor(self, level: int):
        if level not in self._factors:
            t0 = time.perf_counter()
            a, b = self.stiffness[level], self.landmark_weight[level]
            A = (a * a * self.K_ + self.DtD_ + b * b * self.DLtDL_).tocsc()
            self._factors[level] = self._block_factor(A)
            log.info("wrap: factorized level %d (alpha %.3g, beta %.3g) in %.2f s", level, a, b,
                     time.perf_counter() - t0)
        return self._factors[level]

    def _block_factor(self, A: sp.csc_matrix):
        """Solve function of one level's A (same sparsity pattern at every level and for every
        weighting). CHOLMOD factorizes it in a fill-reducing order of the template's vertex graph
        (nested dissection, CHOLMOD's ``nesdis``, of the n-vertex edge graph), expanded to each
        vertex's block of 4 unknowns, with the symbolic analysis done once for all levels.

        Why not ``geometry.solve.spd_factor`` (AMD on the 4n x 4n matrix, a new analysis per
        call): A is the vertex graph's pattern times a dense 4 x 4 block, so the vertex graph's
        nested dissection is a good ordering of A (on the ICT head: L 6.6 M -> 4.8 M nonzeros),
        found on a 16x smaller graph, and the 4 levels share it: their factorization took
        4.8 s -> 2.4 s CPU (``scripts/bench_stage_speed.py``), solves ~1.2x faster. Same matrix, same
        Cholesky solve; only the elimination order, so the solutions differ by round-off (~1e-13
        relative). Without CHOLMOD (or if it rejects A) ``spd_factor``'s fallback is used."""
        from ..geometry.solve import cholmod

        mod = cholmod()
        if mod is None:
            return spd_factor(A)
        try:
            if self._block_symbolic is None:
                n = self.n_
                G = (abs(self.K_[::4, ::4]) + sp.identity(n)).tocsc()   # the vertex graph, with the diagonal
                p = mod.analyze(G, ordering_method="nesdis", mode="simplicial").P()
                p4 = (4 * p[:, None] + np.arange(4)).ravel()
                inv = np.empty_like(p4)
                inv[p4] = np.arange(len(p4))
                self._block_symbolic = (p4, inv, mod.analyze(A[p4][:, p4].tocsc(), ordering_method="natural",
                                                               mode="supernodal"))
            p4, inv, symbolic = self._block_symbolic
            f = symbolic.cholesky(A[p4][:, p4].tocsc())
        except mod.CholmodError as exc:   # not positive definite (round-off), no METIS: the fallback
            log.debug("CHOLMOD block factorization failed (%s); spd_factor", exc)
            return spd_factor(A)
        return lambda b: f(np.asarray(b, float)[p4])[inv]

    def _factor_weighted(self, level: int, w: np.ndarray):
        """Factorize A = alpha^2 K + D^T W D + beta^2 D_L^T D_L for this scan's weights W."""
        a, b = self.stiffness[level], self.landmark_weight[level]
        Dw = sp.diags(w) @ self.D_
        A = (a * a * self.K_ + (Dw.T @ self.D_) + b * b * self.DLtDL_).tocsc()
        return spd_factor(A)

    def prepare(self):
        """Factorize every level now (setup cost paid once per template; none when re-weighting,
        whose factorizations are per scan)."""
        t0 = time.perf_counter()
        if self.refactor_fraction is not None:
            return 0.0
        for k in range(len(self.stiffness)):
            self._factor(k)
        return time.perf_counter() - t0

    def _rhs(self, U: np.ndarray, UL: np.ndarray, alpha: float, beta: float, KX0) -> np.ndarray:
        B = (self.Vh_[:, :, None] * U[:, None, :]).reshape(4 * self.n_, 3)
        if KX0 is not None:
            B = B + alpha * alpha * KX0
        if len(self.lm_):
            B = B + beta * beta * (self.DL_.T @ (self.lm_scale_[:, None] * UL))
        return B

    def _backward(self, surface: ScanSurface, cur: np.ndarray, nrm: np.ndarray, dmax: float, n_forward: int):
        """Scan->template correspondences as per-vertex weights ``m`` (n,) and targets ``q``
        (n, 3) (see the module docstring)."""
        S, SN = surface.samples(self.backward_samples)
        idx = ClosestPointIndex(cur, self.faces_)
        d, tri, bary, P = idx.query(S)
        fv = self.faces_[tri]
        tn = np.einsum("nk,nkd->nd", bary, nrm[fv])
        tn /= np.maximum(np.linalg.norm(tn, axis=1, keepdims=True), 1e-12)
        ok = (d <= dmax) & (np.einsum("ij,ij->i", tn, SN) >= np.cos(np.deg2rad(self.max_angle_deg)))
        n = self.n_
        m = np.zeros(n)
        q = np.zeros((n, 3))
        if not ok.any():
            return m, cur
        b, f, r = bary[ok], fv[ok], (S - P)[ok]
        if self.backward_point_to_plane:
            nj = SN[ok]
            r = nj * np.einsum("ij,ij->i", nj, r)[:, None]
        np.add.at(m, f.ravel(), b.ravel())
        for k in range(3):
            np.add.at(q, f[:, k], b[:, k:k + 1] * r)
        q = cur + q / np.maximum(m, 1e-12)[:, None]
        m *= max(n_forward, 1) / ok.sum()
        return m, q

    def _project(self, surface: ScanSurface, V0: np.ndarray, dmax: float) -> np.ndarray:
        """Final per-vertex projection with a Laplacian smoothness term (module docstring)."""
        lam = self.projection_smoothness
        key = ("projection", lam)
        if key not in self._factors:
            from .relax import uniform_laplacian

            L = uniform_laplacian(self.faces_, self.n_)
            self._lap = L
            self._factors[key] = spd_factor((sp.identity(self.n_) + lam * (L.T @ L)).tocsc())
        L, lu = self._lap, self._factors[key]
        LtLV0 = lam * (L.T @ (L @ V0))
        V = V0
        for _ in range(self.projection_iterations):
            tgt, valid, _ = surface.match(V, vertex_normals(V, self.faces_), dmax, self.max_angle_deg,
                                          self.reject_boundary)
            C = np.where(valid[:, None], tgt, V)
            V = lu(C + LtLV0)
        return V

    # -- registration -------------------------------------------------------------------
    def register(self, scan_vertices: np.ndarray, scan_faces: np.ndarray, landmarks=None,
                 landmark_confidence=None, init_vertices=None, surface: ScanSurface | None = None) -> NICPResult:
        """Deform the fitted template onto a scan given in the template's frame.

        ``landmarks`` (L, 3) are scan positions of the template's landmark vertices;
        ``landmark_confidence`` in [0, 1] scales each (0 ignores it). ``init_vertices`` (e.g. a
        shape-prior fit) is the starting shape; stiffness then penalises only the deformation
        added to it. ``surface``: the scan already prepared (``ScanSurface`` of the same scan, same
        frame), reused instead of built again.
        """
        t0 = time.perf_counter()
        c, s = self.center_, self.scale_
        if surface is None:
            surface = ScanSurface(np.asarray(scan_vertices, float), scan_faces, self.boundary_rings)
        surface = surface.normalized(c, s)
        n = self.n_
        X = np.zeros((n, 4, 3))
        X[:, :3, :] = np.eye(3)
        if init_vertices is not None:  # start from a given shape: per-vertex translation only
            X[:, 3, :] = (np.asarray(init_vertices, float) - c) / s - self.V_
        X = X.reshape(4 * n, 3)
        # Stiffness acts on the deformation added to the initial one: ||(M (x) G)(X - X0)||^2.
        KX0 = self.K_ @ X if init_vertices is not None else None
        UL = np.zeros((0, 3)) if landmarks is None else (np.asarray(landmarks, float) - c) / s
        if len(UL) != len(self.lm_):
            raise ValueError(f"{len(UL)} landmarks given, template has {len(self.lm_)}")
        conf = np.ones(len(UL)) if landmark_confidence is None else np.clip(np.asarray(landmark_confidence, float), 0, 1)
        cur = self.V_ + (X.reshape(n, 4, 3)[:, 3, :])
        surface.orient_to(cur, vertex_normals(cur, self.faces_))
        records = []
        t_setup = 0.0
        valid = np.zeros(n, bool)
        dist = np.zeros(n)
        for level, (alpha, beta, dmax) in progress(enumerate(zip(self.stiffness, self.landmark_weight, self.max_distance_mm)),
                                                   "wrap levels", total=len(self.stiffness), unit="level"):
            dmax = dmax / s
            tf = time.perf_counter()
            lu = self._factor(level) if self.refactor_fraction is None else None
            t_setup += time.perf_counter() - tf
            w_fact = None  # acceptance mask the current per-scan factorization was built with
            for it in range(self.max_iter):
                cur = np.einsum("ij,ijk->ik", self.Vh_, X.reshape(n, 4, 3))
                nrm = vertex_normals(cur, self.faces_)
                tgt, valid, dist = surface.match(cur, nrm, dmax, self.max_angle_deg, self.reject_boundary)
                if self.point_to_plane:  # target = current vertex projected on the scan's tangent plane
                    nn = surface.last_normals
                    tgt = cur - nn * np.einsum("ij,ij->i", nn, cur - tgt)[:, None]
                if self.refactor_fraction is not None and (
                        w_fact is None or np.mean(w_fact != valid) > self.refactor_fraction):
                    w_fact = valid.copy()
                    lu = self._factor_weighted(level, w_fact.astype(float))
                    log.debug("wrap: level %d iter %d re-factorized (%.1f%% matched)", level, it, 100 * valid.mean())
                mu = 0.0 if self.backward_weight is None else self.backward_weight[level]
                if mu > 0 and w_fact is None:
                    m, q = self._backward(surface, cur, nrm, dmax, int(valid.sum()))
                    wf = valid.astype(float)
                    ctot = wf + mu * m
                    tgt = np.where((ctot > 0)[:, None], (wf[:, None] * tgt + (mu * m)[:, None] * q)
                                   / np.maximum(ctot, 1e-12)[:, None], cur)
                    w = np.minimum(ctot, 1.0)[:, None]
                    U = w * tgt + (1.0 - w) * cur
                elif w_fact is None:
                    w = valid.astype(float)[:, None]
                    U = w * tgt + (1.0 - w) * cur
                else:  # rows of weight 0 in A ignore U; newly rejected rows blend to the vertex
                    w = (valid & w_fact).astype(float)[:, None]
                    U = np.where(w_fact[:, None], w * tgt + (1.0 - w) * cur, 0.0)
                c_l = conf
                if self.landmark_robust_mm is not None and len(UL):
                    r_l = np.linalg.norm(cur[self.lm_] - UL, axis=1) * s / self.landmark_robust_mm
                    c_l = conf / (1.0 + r_l ** 2) ** 2
                ULk = c_l[:, None] * UL + (1.0 - c_l[:, None]) * cur[self.lm_] if len(UL) else UL
                X_new = lu(self._rhs(U, ULk, alpha, beta, KX0))
                new = np.einsum("ij,ijk->ik", self.Vh_, X_new.reshape(n, 4, 3))
                moved = float(np.linalg.norm(new - cur, axis=1).max())
                X = X_new
                rec = {"level": level, "alpha": alpha, "iteration": it, "moved_mm": moved * s,
                       "valid": float(valid.mean()), "median_distance_mm": float(np.median(dist[valid]) * s)
                       if valid.any() else float("nan")}
                records.append(rec)
                log.info("wrap: level %d alpha %.3g iter %d: moved %.3f mm, %.1f%% matched, median %.3f mm",
                         level, alpha, it, rec["moved_mm"], 100 * rec["valid"], rec["median_distance_mm"])
                if moved * s < self.tol_mm:
                    break
        cur = np.einsum("ij,ijk->ik", self.Vh_, X.reshape(n, 4, 3))
        if self.projection_smoothness is not None:
            cur = self._project(surface, cur, self.max_distance_mm[-1] / s)
        _, valid, dist = surface.match(cur, vertex_normals(cur, self.faces_), self.max_distance_mm[-1] / s,
                                       self.max_angle_deg)
        out = cur * s + c
        return NICPResult(out, valid, dist * s, records, time.perf_counter() - t0, t_setup)


def coherent_warp(vertices: np.ndarray, faces: np.ndarray, surface: ScanSurface, beta_mm: float = 25.0,
                  smoothness: float = 1.0, spacing_mm: float | None = None, iterations: int = 5,
                  max_distance_mm: float = 10.0, max_angle_deg: float = 90.0, robust_mm: float | None = 2.0,
                  rows: int = 8000, seed: int = 0, region: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """A smooth space warp of a template shape onto a scan, regularised by motion coherence
    (Yuille & Grzywacz 1989; the Gaussian-kernel displacement field of Coherent Point Drift,
    Myronenko & Song 2010, and of MeshMonk's visco-elastic smoothing, White et al. 2019):

        d(x) = sum_j c_j exp(-|x - x_j|^2 / (2 beta^2)),
        min_c  sum_i w_i (n_i . (v_i + d(v_i) - u_i))^2  +  lambda sum_jk c_j . c_k G_jk

    with control points x_j (the matched template vertices inside ``region``, default all, one per
    ``spacing_mm`` voxel; default 0.75 beta), G_jk = exp(-|x_j - x_k|^2 / (2 beta^2)) (the field's RKHS norm, CPD's
    regulariser), u_i / n_i the scan's closest point / normal (``ScanSurface.match`` rejections),
    w_i Geman-McClure weights of scale ``robust_mm``, re-matched ``iterations`` times (the energy
    is quadratic in c once the matches are fixed: one (3m x 3m) solve per iteration).

    Why (issue 12 item 4, wrap outside the span): point-to-plane rows only see the normal part of
    a shape difference; which way the surface slid is the regulariser's choice. NICP's per-vertex
    affine stiffness leaves the sliding where the shape prior put it; a field that is smooth in
    space moves a region as one (a bump pushed along one direction moves its flanks along it too),
    the motion coherence assumption. Written here: scipy has no kernel-regularised point-to-plane
    fit; it is one dense solve per iteration on our arrays. Returns (warped vertices, info)."""
    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    h = float(spacing_mm) if spacing_mm else 0.75 * float(beta_mm)
    _, valid, _ = surface.match(V, vertex_normals(V, F), max_distance_mm, max_angle_deg)
    if valid.sum() < 10:
        return V, {"control_points": 0, "iterations": 0}
    cand = np.flatnonzero(valid if region is None else valid & np.asarray(region, bool))
    if len(cand) < 10:
        return V, {"control_points": 0, "iterations": 0}
    _, first = np.unique(np.floor(V[cand] / h).astype(np.int64), axis=0, return_index=True)
    C = V[cand[np.sort(first)]]
    m = len(C)
    inv2b2 = 1.0 / (2.0 * float(beta_mm) ** 2)
    sq = lambda A, B: ((A[:, None, :] - B[None, :, :]) ** 2).sum(-1)  # noqa: E731
    G = np.exp(-sq(C, C) * inv2b2)
    Phi = np.exp(-sq(V, C) * inv2b2)  # (n, m), fixed: the field is a function of the start shape
    Phi[Phi < 1e-6] = 0.0
    support = Phi.max(axis=1) > 1e-3  # rows the field reaches (beyond ~3.7 beta of every control point: none)
    rng = np.random.default_rng(seed)
    c = np.zeros((m, 3))
    cur = V
    R = np.kron(np.eye(3), G) * float(smoothness)  # coordinates stacked: [c_x; c_y; c_z]
    info = {"control_points": int(m), "iterations": 0}
    for it in range(int(iterations)):
        tgt, ok, _ = surface.match(cur, vertex_normals(cur, F), max_distance_mm, max_angle_deg)
        idx = np.flatnonzero(ok & support)
        if len(idx) < 10:
            break
        if len(idx) > rows:
            idx = np.sort(rng.choice(idx, rows, replace=False))
        n = surface.last_normals[idx]
        b = np.einsum("ij,ij->i", n, tgt[idx] - V[idx])      # residual from the start shape
        w = np.ones(len(idx))
        if robust_mm:
            r = np.einsum("ij,ij->i", n, tgt[idx] - cur[idx])
            w = 1.0 / (1.0 + (r / float(robust_mm)) ** 2) ** 2
        A = np.concatenate([Phi[idx] * n[:, a:a + 1] for a in range(3)], axis=1)  # (k, 3m)
        Aw = A * w[:, None]
        H = A.T @ Aw + R
        cv = np.linalg.solve(H + 1e-9 * np.trace(H) / len(H) * np.eye(len(H)), Aw.T @ b)
        c = np.stack([cv[a * m:(a + 1) * m] for a in range(3)], axis=1)
        new = V + Phi @ c
        moved = float(np.linalg.norm(new - cur, axis=1).max())
        cur = new
        info["iterations"] = it + 1
        log.info("wrap: coherent warp iter %d: %d rows, moved %.3f mm", it, len(idx), moved)
        if moved < 0.02:
            break
    info["max_displacement_mm"] = float(np.linalg.norm(cur - V, axis=1).max())
    return cur, info
