"""Mouth stabilization: detect an open mouth on a wrapped head and close it with Laplacian
surface editing (Sorkine et al. 2004; thesis section 4.5.3, Fig. 4.19-4.20).

* Inner lip contours: the base head's mouth opening is a boundary loop; its upper and lower
  halves are the inner lip contours, paired vertex to vertex by proximity on the neutral base.
  The mouth is open when the contours are farther apart than on the neutral base by more than
  ``open_threshold_mm`` (median over the central pairs, so the corners do not decide) and the
  model fit below confirms it: e times the jawOpen field's contour gap (the opening the jaw
  weight implies at the lips, mm) exceeds the same threshold. Lips thicker than the base's part
  the contours without any jaw motion; the confirmation keeps those closed mouths unchanged.
* Jaw opening: the wrapped head is in the base topology, so the base model can be fitted to it
  directly (no correspondence search): a MAP least-squares fit of the identity modes (N(0,1)),
  the ``jawOpen`` weight e, translation and a linearised similarity (small rotation, scale) over
  the face region. e is the mouth's opening in the model's own terms; it uses the whole face, so
  it is not fooled by lips thicker or thinner than the base's (the contour gap is).
* Zones from the base's ``jawOpen`` displacement field J: the mandible region (where J moves
  vertices by more than ``free_fraction`` of its maximum) is free; everything else, the region
  little affected by the jaw, is held, so the zone boundary is fixed. The mandible core (more
  than ``handle_fraction``) is a soft handle guided to V - e J, so the chin follows the lips
  instead of stretching.
* Editing (Sorkine 2004): minimise ||L x - delta||^2 over the free vertices, with the held
  vertices as Dirichlet values and soft constraints that pull each lower contour vertex to its
  upper partner (plus the neutral lip offset) while the upper contour stays. ``guidance``
  chooses delta: ``"jaw_field"`` (default) takes the cotangent Laplacian coordinates of the
  closed-jaw guess V - e J, so the head's own surface detail is kept and the closing follows the
  way the base model's mandible moves; ``"rotations"`` takes those of the open head and
  re-estimates a rotation per free vertex from its one-ring (orthogonal Procrustes), a few
  rounds (the rotation-aware variant of Sorkine 2004; session-1 method, kept for comparison).
The matrix depends only on the mesh and the zones: one factorization, 3 right-hand sides per
round (``geometry.solve.spd_factor``). The Laplacian editing is written here (igl gives the cotangent
matrix; the per-vertex Procrustes is ``geometry.rigid``).

Neutralisation (``neutralize=True``, the default; issue 12): "stabilized" means the neutral face
with the mouth closed, not only the jaw closed. The wrap's shape prior fits ICT's 53 expression
shapes E_k with weights e_k in [0, 1] and a similarity (s, R) (``prior.fit_shape_prior``; the
weights are in the wrap record, ``wrap.npz``). The expression is removed in the base frame as

    V_neutral = V - s R sum_k e_k E_k

which keeps the wrapped head's own detail (the NICP residual, identity outside the ICT span) and
takes away exactly the displacement the fitted blendshapes explain; jawOpen is one of them, so
an open mouth closes with it. When no weights are given they are fitted here to the wrapped
vertices directly (same topology, no correspondence search): a MAP fit of the identity modes
(N(0,1)), the 53 weights bounded to [0, 1] (scipy ``lsq_linear``), translation and a linearised
similarity over the face region. ``neutralize_rounds`` (default 1) > 1 repeats the removal with
weights fitted here to the neutralised head: the wrap's weights were fitted to the scan before
NICP, and what NICP added beyond them (the rest of an expression outside ICT's 53 shapes) is
partly explained by a second fit. Dev seed 1201, ground-truth landmarks, mandible region vs the
true neutral: Surrey expression heads 1.53 -> 1.46 mm (4 scans; a third round changes nothing),
ICT expression heads 0.232 -> 0.224 mm; but on the report seed 1202 (3 scans/set,
``reports/bench/wrap.md``) it changed nothing beyond noise (Surrey expression 1.24 -> 1.26 mm with
ground-truth landmarks, 0.968 -> 0.971 detected; ICT expression 0.333 -> 0.342, neutral 0.270 ->
0.263) at three times the stabilizer's time, so the default stays 1. Raising ``min_weight`` to
0.2 helped Surrey on dev (1.42) but doubled the ICT error (0.46); replacing the NICP residual by
the model's fit where the expression acted was worse (1.50-1.58). Not used. If the lips of the neutralised head are still apart (an
expression the blendshapes explain only in part), the Laplacian closing above runs on it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from ..geometry.rigid import rotation_from_covariance
from ..geometry.solve import spd_factor
from ..geometry.topology import boundary_loops

log = logging.getLogger("scan3dmm.wrap")


@dataclass
class MouthContours:
    upper: np.ndarray       # (P,) vertex ids on the upper inner lip
    lower: np.ndarray       # (P,) paired vertex ids on the lower inner lip
    neutral_offset: np.ndarray  # (P, 3) lower - upper on the neutral base (mm)
    central: np.ndarray     # (P,) bool: pairs away from the mouth corners


def mouth_contours(base) -> MouthContours:
    """Upper/lower inner-lip contours of the base head (its mouth boundary loop)."""
    V = base.vertices.astype(float)
    F = base.faces.astype(np.int64)
    lm = V[base.landmarks68]
    mouth_c = lm[60:68].mean(axis=0)
    loops = boundary_loops(F)
    loop = min(loops, key=lambda L: np.linalg.norm(V[L].mean(axis=0) - mouth_c))
    x = V[loop, 0]
    i0, i1 = int(np.argmin(x)), int(np.argmax(x))  # mouth corners split the loop
    a, b = sorted((i0, i1))
    half1, half2 = loop[a:b + 1], np.r_[loop[b:], loop[:a + 1]]
    upper, lower = (half1, half2) if V[half1, 1].mean() > V[half2, 1].mean() else (half2, half1)
    from scipy.spatial import cKDTree

    _, j = cKDTree(V[upper]).query(V[lower])
    width = x.max() - x.min()
    central = np.abs(V[lower, 0] - mouth_c[0]) < 0.3 * width
    return MouthContours(upper[j], lower, V[lower] - V[upper[j]], central)


def mouth_opening(vertices: np.ndarray, contours: MouthContours) -> float:
    """Median extra inner-lip gap over the central pairs (mm) relative to the neutral base."""
    V = np.asarray(vertices, float)
    gap = np.linalg.norm(V[contours.lower] - V[contours.upper] - contours.neutral_offset, axis=1)
    return float(np.median(gap[contours.central]))


@dataclass
class StabilizeResult:
    vertices: np.ndarray
    was_open: bool
    opening_before_mm: float
    opening_after_mm: float
    free: np.ndarray = field(default=None)
    jaw_open: float = 0.0             # model-fitted jawOpen weight
    model_opening_mm: float = 0.0     # lip opening that weight implies (mm)
    expressions: dict = field(default_factory=dict)  # expression weights removed (neutralize)
    expression_source: str = ""       # "wrap" (the wrap's prior fit) or "fit" (fitted here)
    neutralized_mm: float = 0.0       # largest vertex displacement the neutralisation removed


def _procrustes_rotations(V0, V1, edges, w, n):
    """Per-vertex rotation best mapping the one-ring edges of V0 to those of V1 (orthogonal
    Procrustes on the summed edge covariances, ``geometry.rigid.rotation_from_covariance``)."""
    i, j = edges[:, 0], edges[:, 1]
    e0 = V0[i] - V0[j]
    e1 = V1[i] - V1[j]
    C = w[:, None, None] * e0[:, :, None] * e1[:, None, :]
    S = np.zeros((n, 3, 3))
    np.add.at(S, i, C)
    np.add.at(S, j, C)
    return rotation_from_covariance(S)


class MouthStabilizer:
    """Close open mouths on wrapped heads (base topology). Parameters in mm / fractions."""

    def __init__(self, open_threshold_mm: float = 2.0, free_fraction: float = 0.05, contour_weight: float = 10.0,
                 rotation_rounds: int = 3, handle_fraction: float = 0.2, handle_weight: float = 10.0,
                 guidance: str = "jaw_field", jaw_estimate: str = "model", fit_sigma_mm: float = 1.0,
                 contour_target: str = "neutral", neutralize: bool = True, expression_prior: float = 0.01,
                 expression_l1: float = 0.0, min_weight: float = 0.02, neutralize_rounds: int = 1):
        if contour_target not in ("neutral", "closed_guess"):
            raise ValueError(f"contour_target must be 'neutral' or 'closed_guess', got {contour_target!r}")
        self.contour_target = contour_target
        if guidance not in ("jaw_field", "rotations"):
            raise ValueError(f"guidance must be 'jaw_field' or 'rotations', got {guidance!r}")
        if jaw_estimate not in ("model", "contours"):
            raise ValueError(f"jaw_estimate must be 'model' or 'contours', got {jaw_estimate!r}")
        self.guidance = guidance
        self.jaw_estimate = jaw_estimate
        self.fit_sigma_mm = float(fit_sigma_mm)
        self.open_threshold_mm = float(open_threshold_mm)
        self.free_fraction = float(free_fraction)
        self.contour_weight = float(contour_weight)
        self.rotation_rounds = int(rotation_rounds)
        self.handle_fraction = float(handle_fraction)
        self.handle_weight = float(handle_weight)
        self.neutralize = bool(neutralize)
        self.expression_prior = float(expression_prior)
        self.expression_l1 = float(expression_l1)
        self.min_weight = float(min_weight)
        self.neutralize_rounds = int(neutralize_rounds)

    def fit(self, base=None):
        """Fit the stabilizer to the template (``base``, default the package's base head): its
        inner-lip contours (``contours_``), the jawOpen field (``J_``), the mandible region that
        is free (``free_``) and its soft handle (``handle_``). Returns self."""
        from ..face.base_model import load_base

        self.base_ = load_base() if base is None else base
        self.contours_ = mouth_contours(self.base_)
        J = self.base_.expression[self.base_.expression_names.index("jawOpen")]
        m = np.linalg.norm(J, axis=1)
        self.J_ = J.astype(float)
        self.free_ = m > self.free_fraction * m.max()
        self.handle_ = m > self.handle_fraction * m.max()
        self.free_[self.contours_.lower] = True
        self._jaw_fit = None   # normal equations of the model fits, built on first use
        self._expr_fit = None
        return self

    def _check_fitted(self):
        if not hasattr(self, "base_"):
            raise RuntimeError("MouthStabilizer is not fitted: call MouthStabilizer(...).fit() first")

    def _face_design(self, shapes: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
        """(A, k, face): the design matrix of a face-region fit to wrapped vertices (base
        topology) with columns the k identity modes, ``shapes`` (m, n, 3) (expressions), a
        translation, a linearised rotation and a scale about the face centroid, in units of
        ``fit_sigma_mm``."""
        b = self.base_
        V0 = b.vertices.astype(float)
        face = b.face_mask
        X = V0[face] - V0[face].mean(axis=0)
        k, m = b.identity.shape[0], len(shapes)
        E = np.eye(3)
        A = np.concatenate([b.identity[:, face].reshape(k, -1).T.astype(float),
                            np.asarray(shapes)[:, face].reshape(m, -1).T.astype(float),
                            np.tile(E, (int(face.sum()), 1)),                                  # translation
                            np.stack([np.cross(E[a], X).reshape(-1) for a in range(3)], axis=1),  # rotation
                            X.reshape(-1, 1)], axis=1) / self.fit_sigma_mm                     # scale
        return A, k, face

    def _expression_model(self):
        """Normal matrix of the face-region fit of identity modes, all expression shapes (bounded
        later), translation and linearised similarity to wrapped vertices (base topology)."""
        if self._expr_fit is None:
            b = self.base_
            ne = b.expression.shape[0]
            A, k, face = self._face_design(b.expression)
            prior = np.zeros(A.shape[1])
            prior[:k] = 1.0
            prior[k:k + ne] = self.expression_prior
            self._expr_fit = (A, A.T @ A + np.diag(prior), k, ne, face)
        return self._expr_fit

    def fit_expressions(self, vertices: np.ndarray) -> dict:
        """Expression weights (bounded to [0, 1]) best explaining ``vertices`` with the identity
        modes and a similarity (MAP, bounded least squares; see the module docstring)."""
        from scipy.linalg import cho_factor, solve_triangular
        from scipy.optimize import lsq_linear

        A, H, k, ne, face = self._expression_model()
        r = (np.asarray(vertices, float)[face] - self.base_.vertices[face]).reshape(-1) / self.fit_sigma_mm
        L = np.tril(cho_factor(H, lower=True)[0])
        lo, hi = np.full(len(H), -np.inf), np.full(len(H), np.inf)
        lo[k:k + ne], hi[k:k + ne] = 0.0, 1.0
        g = A.T @ r
        g[k:k + ne] -= self.expression_l1  # lasso on the non-negative weights (as prior.fit_shape_prior)
        x = lsq_linear(L.T, solve_triangular(L, g, lower=True), bounds=(lo, hi), method="bvls").x
        return {n: float(x[k + j]) for j, n in enumerate(self.base_.expression_names)}

    def expression_displacement(self, weights: dict, scale: float = 1.0, rotvec=None) -> np.ndarray:
        """s R sum_k e_k E_k: the fitted expression's displacement in the base frame (mm)."""
        b = self.base_
        D = np.zeros((b.n_vertices, 3))
        for name, w in weights.items():
            if name in b.expression_names and abs(w) >= self.min_weight:
                D += float(w) * b.expression[b.expression_names.index(name)]
        R = np.eye(3) if rotvec is None else Rotation.from_rotvec(np.asarray(rotvec, float)).as_matrix()
        return float(scale) * D @ R.T

    def neutral(self, vertices: np.ndarray, expressions: dict | None = None, scale: float = 1.0, rotvec=None):
        """(neutral head, weights removed, source): ``V - s R sum e_k E_k`` with the wrap's
        weights and similarity when given, else weights fitted here (identity rotation)."""
        V = np.asarray(vertices, float)
        source = "wrap"
        if expressions is None:
            expressions, scale, rotvec, source = self.fit_expressions(V), 1.0, None, "fit"
        kept = {n: float(w) for n, w in expressions.items()
                if n in self.base_.expression_names and abs(w) >= self.min_weight}
        return V - self.expression_displacement(kept, scale, rotvec), kept, source

    def _jaw_model(self):
        """Normal equations of the face-region model fit (fixed: the base's topology and modes),
        Cholesky-factorized once."""
        if self._jaw_fit is None:
            from scipy.linalg import cho_factor

            A, k, face = self._face_design(self.J_[None])
            prior = np.zeros(A.shape[1])
            prior[:k] = 1.0          # identity weights ~ N(0, 1)
            prior[k] = 1e-4          # jawOpen: nearly free
            self._jaw_fit = (A, cho_factor(A.T @ A + np.diag(prior)), k, face)
        return self._jaw_fit

    def jaw_open(self, vertices: np.ndarray) -> float:
        """The base model's ``jawOpen`` weight best explaining ``vertices`` (MAP fit, see module)."""
        from scipy.linalg import cho_solve

        A, cf, k, face = self._jaw_model()
        r = (np.asarray(vertices, float)[face] - self.base_.vertices[face]).reshape(-1) / self.fit_sigma_mm
        return float(cho_solve(cf, A.T @ r)[k])

    def transform(self, vertices: np.ndarray, expressions: dict | None = None, scale: float = 1.0,
                  rotvec=None) -> StabilizeResult:
        """Stabilize a wrapped head (base topology, base frame, mm). With ``neutralize``, the
        expression is removed first (``neutral``: the wrap's weights ``expressions`` with its
        prior similarity ``scale``/``rotvec``, or weights fitted here when None), then a mouth
        still open is closed; without it only the open jaw is closed (the session-2 method)."""
        self._check_fitted()
        if not self.neutralize:
            return self._close(vertices)
        V = np.asarray(vertices, float)
        before = mouth_opening(V, self.contours_)
        G, kept, source = self.neutral(V, expressions, scale, rotvec)
        for _ in range(self.neutralize_rounds - 1):  # leftover expression, fitted on the neutralised head
            G, more, _ = self.neutral(G)
            for n_, w_ in more.items():
                kept[n_] = kept.get(n_, 0.0) + w_
        res = self._close(G)
        moved = float(np.linalg.norm(G - V, axis=1).max())
        log.info("stabilize: removed %d expression weights (%s, largest displacement %.2f mm): %s", len(kept), source,
                 moved, {k: round(v, 2) for k, v in kept.items() if v > 0.1})
        free = res.free | (np.linalg.norm(G - V, axis=1) > 1e-6)
        # jaw_open: the whole jaw weight found (removed with the expression + any the closing fitted).
        return StabilizeResult(res.vertices, res.was_open or before > self.open_threshold_mm, before,
                               res.opening_after_mm, free, kept.get("jawOpen", 0.0) + res.jaw_open,
                               res.model_opening_mm, kept, source, moved)

    def _close(self, vertices: np.ndarray) -> StabilizeResult:
        import igl

        V = np.asarray(vertices, float)
        before = mouth_opening(V, self.contours_)
        c = self.contours_
        w_model = self.jaw_open(V)
        Jgap = np.linalg.norm(self.J_[c.lower] - self.J_[c.upper], axis=1)[c.central]
        model_mm = float(w_model * np.median(Jgap))
        if before <= self.open_threshold_mm or model_mm <= self.open_threshold_mm:
            log.info("stabilize: mouth closed (lip gap %.2f mm, model opening %.2f mm, threshold %.2f): unchanged",
                     before, model_mm, self.open_threshold_mm)
            return StabilizeResult(V.copy(), False, before, before, self.free_, w_model, model_mm)
        F = self.base_.faces.astype(np.int64)
        n = len(V)
        L = -igl.cotmatrix(V, F).tocsr()  # positive semi-definite cotangent Laplacian
        free = np.flatnonzero(self.free_)
        held = np.flatnonzero(~self.free_)
        Lf = L[free]
        A = Lf[:, free].tocsc()
        Ac = Lf[:, held]
        pos = -np.ones(n, np.int64)
        pos[free] = np.arange(len(free))
        # Mandible handle: the jaw motion that closes the mouth along the base's jawOpen field.
        if self.jaw_estimate == "model":
            w_jaw = w_model
        else:  # least squares in one weight from the contour gaps
            gap = (V[c.lower] - V[c.upper]) - c.neutral_offset
            Jr = self.J_[c.lower] - self.J_[c.upper]
            w_jaw = float((gap * Jr).sum() / max((Jr * Jr).sum(), 1e-12))
        G = V - w_jaw * self.J_  # closed-jaw guess
        # Lips meeting as on the neutral base, or as on the closed guess (this identity's lips).
        offset = c.neutral_offset if self.contour_target == "neutral" else G[c.lower] - G[c.upper]
        lower_t = V[c.upper] + offset
        rows_c, tgt = [pos[c.lower]], [lower_t]
        up_free = pos[c.upper] >= 0
        if up_free.any():  # the upper contour stays where it is
            rows_c.append(pos[c.upper[up_free]])
            tgt.append(V[c.upper[up_free]])
        handle = np.flatnonzero(self.handle_ & self.free_)
        hw = self.handle_weight / self.contour_weight
        rows_c.append(pos[handle])
        tgt.append(G[handle])
        weights = np.r_[np.ones(sum(len(r) for r in rows_c[:-1])), np.full(len(handle), hw)]
        rows_c = np.concatenate(rows_c)
        tgt = np.concatenate(tgt)
        S = sp.csr_matrix((weights, (np.arange(len(rows_c)), rows_c)), shape=(len(rows_c), len(free)))
        w2 = self.contour_weight ** 2
        N = (A.T @ A + w2 * (S.T @ S)).tocsc()
        solve = spd_factor(N)
        delta = L @ (G if self.guidance == "jaw_field" else V)
        # Cotangent weights of the edges for the rotation fits.
        Lc = sp.triu(-L, k=1).tocoo()
        edges = np.c_[Lc.row, Lc.col]
        we = np.asarray(Lc.data)
        X = V.copy()
        for r in range(self.rotation_rounds + 1 if self.guidance == "rotations" else 1):
            if r > 0:
                R = _procrustes_rotations(V, X, edges, we, n)
                d = np.einsum("nij,nj->ni", np.transpose(R, (0, 2, 1)), delta)  # rotate delta with the ring
            else:
                d = delta
            rhs = A.T @ (d[free] - Ac @ V[held]) + w2 * (S.T @ (weights[:, None] * tgt))
            X = V.copy()
            X[free] = solve(rhs)
            log.info("stabilize: round %d, opening %.2f mm", r, mouth_opening(X, c))
        after = mouth_opening(X, c)
        log.info("stabilize: mouth open %.2f mm -> %.2f mm (%d free vertices, jaw weight %.3f)", before, after,
                 len(free), w_jaw)
        return StabilizeResult(X, True, before, after, self.free_, w_model, model_mm)
