"""Expression transfer onto a wrapped head: deformation transfer (Sumner & Popović 2004) on the
shared base topology, with the naive transfer (adding ICT's generic deltas) as the baseline.

Deformation transfer (DT). For a triangle (v1, v2, v3) add the fourth vertex along its normal
(S&P eq. 1) ``v4 = v1 + (v2 - v1) x (v3 - v1) / sqrt(|(v2 - v1) x (v3 - v1)|)`` and the frame
``V = [v2 - v1, v3 - v1, v4 - v1]``; the deformation gradient of a deformed triangle is
``Q = Ṽ V^-1`` (S&P eq. 3-4). The source is ICT's neutral base head and one expression shape of
it; the target is the wrapped head. With the identity correspondence (same topology) the
transfer is (S&P section 5) ``min_x sum_j ||S_j - T_j(x)||_F^2`` over the deformed target's
vertices and fourth vertices ``x``: ``T_j = Ṽ_j V_j^-1`` is linear in x, ``T_j^T = (V_j^-T D) X_j``
with D the 3x4 difference operator, so the problem is ``min ||A x - c||^2`` with one sparse A
shared by x, y and z; the normal equations ``A^T A x = A^T c`` (S&P eq. 8-9) are factorised per expression
(CHOLMOD via scikit-sparse when installed, else SuperLU). Translation is fixed, as S&P fix one
vertex, by holding at the target's neutral positions the vertices the expression does not move
(ICT's delta <= ``support_mm``, two rings away; eliminated from x): an eyeBlink does not move the
neck (the global solve did, by 0.06 mm median and up to 3 mm outside ICT's support), and the
targets are sparse in the GLB.

Inverted triangles (``untangle``, an addition): the least-squares compromise between neighbouring
gradients turns some tiny triangles over (sliver triangles of 0.05 mm^2 median, inside the lips
at 3-8 rings from the mouth opening and on the lid margins, 46-157 per head over 53 shapes); each
flipped neighbourhood is solved again with the flipped triangles' gradient rows weighted up
(x3 per pass up to x100, three rings, Dirichlet at the neighbourhood's border). That leaves some
(9-60 per head over 53 shapes, on every such shape at its 12-pass cap): the triangles it cannot
turn back are the smallest of the mesh (0.04-0.07 mm^2 against 4.5 mm^2 median), not degenerate
(frame condition 3-11 against 2.8), and raising their rows' weight cannot move corners their much
larger neighbours place. ``inject`` (the local injectivity step) then projects each remaining
cluster, on its one-ring patch, to the nearest shape in which every triangle of the patch keeps
a positive area along the normal the source's gradient gives it (SLSQP, scipy): 0 inverted
triangles by construction on every shape the projection converges on (a patch that does not is
retried one ring larger, up to four).

Contacts (an addition to S&P, the role of their marker constraints): DT carries each triangle's
deformation, not where two surfaces meet, so on a head whose eyes open wider than ICT's the
transferred blink stops short of the lower lid. When the source expression closes a hole (eye or
mouth: its visible opening seen from the front, ``hole_gap``, drops to <= ``close_mm`` from the
neutral's, or from jawOpen's for the corrective mouthClose),
every vertex of the upper line gets the soft term ``w ||(x_v - x_p) - (s_v - s_p)||^2`` with p
the point of the lower line at the same x (and vice versa): the target's lids / lips keep the
source's offset from each other, so they meet where ICT's meet. The lip contact (``lip_contact_mm``, an addition: ICT's
own closed mouth leaves 1.90 mm visible on the base head, its neutral lips being 1 mm apart)
asks the lip lines to meet in height (``lip_offsets``: height offset 0, the source's sideways and
depth offsets kept), the weight chosen from ``contact_weights`` as for the lids, until at most
``lip_contact_mm`` stays visible. This changes the matrix, so such
expressions (blinks, the closed mouth) get their own factorisation. The weight is chosen per
target and shape (``transfer``); when no weight closes the hole to within ``close_tol_mm`` of the
source's opening, the lid / lip travel is scaled around that hole (``_scale_travel``): a taller eye
needs a longer blink, which a per-triangle gradient cannot know (on the demo head s002 the
transferred blink left 1.85 mm where ICT's leaves 0.85 mm; travel x1.1 closes it to 1.0 mm). ``jawOpen`` + ``mouthClose`` is one
expression in ARKit's sense: ``mouthClose`` is transferred as DT(jawOpen + mouthClose) minus
DT(jawOpen), so the sum of the two targets is the transferred closed mouth.

On the base head itself the transfer reproduces ICT's shapes exactly (T_j = S_j is reachable,
the contact offsets are the source's), which the benchmark checks.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

log = logging.getLogger("scan3dmm.export")

CORRECTIVE = {"mouthClose": "jawOpen"}   # corrective shape -> the shape it is used on top of


def fourth_vertices(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """S&P eq. 1: v4 = v1 + n / sqrt(|n|) with n = (v2 - v1) x (v3 - v1), per triangle (F, 3)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return V[F[:, 0]] + n / np.sqrt(np.linalg.norm(n, axis=1, keepdims=True) + 1e-30)


def frames(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F, 3, 3) frames V_j = [v2 - v1, v3 - v1, v4 - v1] as columns (S&P eq. 3)."""
    v4 = fourth_vertices(V, F)
    return np.stack([V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]], v4 - V[F[:, 0]]], axis=2)


def deformation_gradients(V0: np.ndarray, V1: np.ndarray, F: np.ndarray, V0_inv: np.ndarray | None = None
                          ) -> np.ndarray:
    """(F, 3, 3) Q_j = Ṽ_j V_j^-1 (S&P eq. 4) of the deformation V0 -> V1 (``V0_inv``: the inverse
    frames of V0, when already known)."""
    return frames(V1, F) @ (np.linalg.inv(frames(V0, F)) if V0_inv is None else V0_inv)


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F, 3) unnormalised triangle normals (v2 - v1) x (v3 - v1)."""
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def inverted_triangles(T0: np.ndarray, T1: np.ndarray, F: np.ndarray, Q: np.ndarray | None = None) -> int:
    """Inverted triangles of the target's expression T0 -> T1: the triangle's normal points away
    (> 90 degrees) from where the source's deformation gradient Q (F, 3, 3) takes the neutral
    normal (normals map by the cofactor, n' ~ Q^-T n). Without Q: from the neutral normal.
    A plain "normal flipped since the neutral" count would call ICT's own expressions inverted
    (eyeBlink_L turns 11 lid-margin triangles over, jawOpen + mouthClose 151 inner-lip ones)."""
    n0, n1 = face_normals(T0, F), face_normals(T1, F)
    if Q is not None:
        n0 = np.linalg.solve(np.transpose(Q, (0, 2, 1)), n0[..., None])[..., 0]
    return int(((n0 * n1).sum(1) < 0).sum())


def _factor(M: sp.spmatrix):
    """Solver for the SPD matrix M (``geometry.solve.spd_factor``: CHOLMOD when installed, else
    SuperLU), CHOLMOD's simplicial factorisation: 2.5x faster than the supernodal one CHOLMOD
    picks for these normal equations (mesh-sparse, ~30k unknowns; measured in spd_factor's doc)."""
    from ..geometry.solve import spd_factor

    return spd_factor(M, mode="simplicial")


def hole_loops(F: np.ndarray, V: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of the mesh (libigl) except the lowest one (the neck opening): the eye and
    mouth holes of the base head, each starting anywhere, in loop order."""
    import igl

    loops = [np.asarray(L, np.int64) for L in igl.boundary_loop_all(np.asarray(F, np.int64))]
    loops.sort(key=lambda L: V[L, 1].mean())
    return loops[1:]


def lid_sides(loop: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a hole border at its corners (the vertices of least and greatest x: the canthi or
    the mouth corners) into the upper and lower line, each sorted by x."""
    a, b = V[loop[np.argmin(V[loop, 0])]], V[loop[np.argmax(V[loop, 0])]]
    t = (V[loop, 0] - a[0]) / (b[0] - a[0])
    above = V[loop, 1] > a[1] + t * (b[1] - a[1])
    up, lo = loop[above], loop[~above]
    return up[np.argsort(V[up, 0])], lo[np.argsort(V[lo, 0])]


def ring_faces(F: np.ndarray, seed: np.ndarray, n_vertices: int, rings: int = 6) -> np.ndarray:
    """Faces whose vertices all lie within ``rings`` edge rings of ``seed`` (the skin around a hole)."""
    import igl

    A = igl.adjacency_matrix(np.asarray(F, np.int64))
    m = np.zeros(n_vertices, bool)
    m[seed] = True
    for _ in range(rings):
        m |= (A @ m.astype(float)) > 0
    return np.asarray(F)[m[F].all(axis=1)]


def hole_gap(V: np.ndarray, faces: np.ndarray, loop: np.ndarray, res: float = 0.05, core: float = 0.1) -> float:
    """Largest visible opening (mm) of a hole seen from the front: the skin triangles around it
    (``faces``) are rasterised in the frontal (x, y) projection on a ``res`` mm grid (OpenCV
    ``fillConvexPoly``); the pixels no triangle covers and that do not reach the raster border are the
    hole seen through; per column over the central part of the hole's width (``core`` cut at each
    corner) the covered height is subtracted and the largest uncovered height is returned.
    0 when the lids / lips meet all along the line (or overlap)."""
    import cv2
    from scipy import ndimage

    P = np.asarray(V, float)[:, :2]
    x0, y0 = P[faces].reshape(-1, 2).min(0) - 1.0
    x1, y1 = P[faces].reshape(-1, 2).max(0) + 1.0
    W, H = int((x1 - x0) / res) + 1, int((y1 - y0) / res) + 1
    img = np.zeros((H, W), np.uint8)
    shift = 4
    pts = np.round((P[faces] - [x0, y0]) / res * (1 << shift)).astype(np.int32)
    for tri in pts:   # one call per triangle: fillPoly on the whole list would fill overlaps even-odd
        cv2.fillConvexPoly(img, tri, 1, lineType=cv2.LINE_8, shift=shift)
    lab, n = ndimage.label(img == 0)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    hole = (lab > 0) & ~np.isin(lab, border)
    lx0, lx1 = P[loop, 0].min(), P[loop, 0].max()
    c0 = int((lx0 + core * (lx1 - lx0) - x0) / res)
    c1 = int((lx1 - core * (lx1 - lx0) - x0) / res)
    cols = hole[:, c0:c1 + 1].sum(axis=0)
    return float(cols.max() * res) if cols.size else 0.0


def opposite_rows(up: np.ndarray, lo: np.ndarray, V: np.ndarray):
    """Rows (k, 3) of vertex ids and (k, 3) coefficients expressing, for every vertex of one line,
    its offset from the point of the other line at the same x (frontal projection) as
    ``x_v - (1 - t) x_a - t x_b``."""
    ids, coef = [], []
    for one, other in ((up, lo), (lo, up)):
        xo = V[other, 0]
        for v in one:
            j = int(np.clip(np.searchsorted(xo, V[v, 0]), 1, len(other) - 1))
            a, b = other[j - 1], other[j]
            t = float(np.clip((V[v, 0] - V[a, 0]) / (V[b, 0] - V[a, 0] + 1e-12), 0.0, 1.0))
            ids.append([v, a, b])
            coef.append([1.0, -(1.0 - t), -t])
    return np.array(ids, np.int64), np.array(coef)


class DeformationTransfer:
    """Deformation transfer of a source's deformations onto a target of the same topology.

    Parameters: ``close_mm`` (a hole the source expression closes: its visible opening,
    ``hole_gap``, is at most this and less than half of the opening in the reference (the
    neutral, or the shape a corrective is used on), which is open (> 2 ``close_mm``; ICT's
    neutral lips are 1 mm apart, so mouthPucker or mouthPress do not count): the contact term
    is added), ``contact_weights`` (weights of a contact row relative to a
    gradient row, in the gradient rows' scale, tried in order; see ``transfer``), ``close_tol_mm``, ``static_mm`` (a vertex every
    source shape moves less than this is held). ``fit(source_neutral, target_neutral, faces,
    source_shapes)`` builds the system; ``transfer(source_deformed)`` returns the
    deformed target (per shape: ``support``, ``_solve``, contacts, ``untangle``). ``support_mm``,
    ``support_rings``: a shape's unknowns; ``untangle_iterations``, ``untangle_rings``,
    ``untangle_boost``: the flip repair (0 iterations: off). ``inject_rings``, ``inject_max_rings``,
    ``inject_eps``: the local injectivity step after it (``inject``; 0 rings: off).
    ``lip_contact_mm``: the lip contact of the closed mouth (None: off;
    module docstring). ``lid_contact_mm``: the lid contact
    correction (None: off): a blink whose lids the source closes must leave at most this visible
    opening (mm), reached by ``_scale_travel`` (ICT's own blinks leave 0.85 / 0.90 mm on the base
    head, so with it on the base head's blinks close further than ICT's). Fitted: ``A_`` (S&P's A),
    ``fixed_``, ``free_``, ``lines_`` (upper, lower line per hole, from the source neutral).
    """

    def __init__(self, close_mm: float = 2.0, contact_weights=(1.0, 10.0, 100.0), close_tol_mm: float = 0.25,
                 static_mm: float = 1e-6, area_weighted: bool = False,
                 travel_scales=(1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6), fade_rings: int = 6,
                 support_mm: float = 1e-6, support_rings: int = 2, untangle_iterations: int = 12,
                 untangle_rings: int = 3, untangle_boost: float = 3.0, untangle_max_weight: float = 1e2,
                 lid_contact_mm: float | None = None, inject_rings: int = 1, inject_max_rings: int = 4,
                 inject_eps: float = 0.01, lip_contact_mm: float | None = None):
        self.lip_contact_mm = lip_contact_mm
        self.inject_rings = inject_rings
        self.inject_max_rings = inject_max_rings
        self.inject_eps = inject_eps
        self.lid_contact_mm = lid_contact_mm
        self.untangle_max_weight = untangle_max_weight
        self.support_mm = support_mm
        self.support_rings = support_rings
        self.untangle_iterations = untangle_iterations
        self.untangle_rings = untangle_rings
        self.untangle_boost = untangle_boost
        self.travel_scales = tuple(travel_scales)
        self.fade_rings = fade_rings
        self.area_weighted = area_weighted
        self.close_mm = close_mm
        self.contact_weights = tuple(contact_weights)
        self.close_tol_mm = close_tol_mm
        self.static_mm = static_mm

    def fit(self, source: np.ndarray, target: np.ndarray, faces: np.ndarray,
            shapes: np.ndarray | None = None) -> "DeformationTransfer":
        S0, T0, F = np.asarray(source, float), np.asarray(target, float), np.asarray(faces, np.int64)
        n, m = len(T0), len(F)
        self.source_, self.target_, self.faces_ = S0, T0, F
        self.loops_ = hole_loops(F, S0)
        self.lines_ = [lid_sides(L, S0) for L in self.loops_]
        self.hole_faces_ = [ring_faces(F, L, n) for L in self.loops_]
        self.hole_verts_ = [np.unique(f) for f in self.hole_faces_]
        self.source_inv_ = np.linalg.inv(frames(S0, F))
        self.source_gaps_ = self.gaps(S0)
        # rows of A: T_j^T = (V_j^-T D) [x1 x2 x3 x4]^T, 3 rows per triangle, 4 columns each
        Vinv = np.linalg.inv(frames(T0, F))                       # (m, 3, 3)
        W = np.transpose(Vinv, (0, 2, 1)) @ np.array([[-1.0, 1, 0, 0], [-1, 0, 1, 0], [-1, 0, 0, 1]])  # (m, 3, 4)
        area = 0.5 * np.linalg.norm(face_normals(T0, F), axis=1)
        self.row_weight_ = np.sqrt(area / area.mean()) if self.area_weighted else np.ones(m)
        W = W * self.row_weight_[:, None, None]
        cols = np.concatenate([F, n + np.arange(m)[:, None]], axis=1)   # (m, 4): x1 x2 x3 x4
        rows = np.repeat(np.arange(3 * m).reshape(m, 3, 1), 4, axis=2)
        self.A_ = sp.csr_matrix((W.ravel(), (rows.ravel(), np.repeat(cols[:, None, :], 3, axis=1).ravel())),
                                shape=(3 * m, n + m))
        moved = (np.zeros(n, bool) if shapes is None
                 else np.abs(np.asarray(shapes) - S0).max(axis=(0, 2)) > self.static_mm)
        fixed = np.where(~moved)[0] if (~moved).any() else np.array([int(np.argmin(T0[:, 1]))])
        free = np.ones(n + m, bool)
        free[fixed] = False
        self.fixed_, self.free_ = fixed, np.where(free)[0]
        self.A_csr_ = self.A_.tocsr()
        self.AtA_ = (self.A_.T @ self.A_).tocsr()   # every unweighted solve's normal matrix is a block of it
        self.cols_ = cols
        self.scale_ = float(np.mean(np.square(W).sum(axis=2)))     # mean squared row norm of A
        self.hold_ = np.concatenate([T0, fourth_vertices(T0, F)])   # held unknowns: the target's neutral
        self.target_normals_ = face_normals(T0, F)
        import igl

        self.adjacency_ = igl.adjacency_matrix(F).astype(float).tocsr()
        log.info("deformation transfer: %d vertices, %d triangles, %d held, %d unknowns", n, m, len(fixed),
                 len(self.free_))
        return self

    def gaps(self, V: np.ndarray, holes=None) -> list[float]:
        """Visible opening (mm, ``hole_gap``) of each hole (mouth, eyes; or of ``holes``) of a shape."""
        return [hole_gap(V, self.hole_faces_[h], self.loops_[h]) if holes is None or h in holes else float("nan")
                for h in range(len(self.loops_))]

    def contact_rows(self, source_deformed: np.ndarray, reference: np.ndarray | None = None):
        """(C, holes, source gaps): rows C (k, N + F) of the contact term for the holes the source
        expression closes (see ``close_mm``; C is None when it closes none), their indices and the
        source's visible openings of all holes."""
        S1 = np.asarray(source_deformed, float)
        # only the holes whose skin this shape moves can close
        moving = [h for h, v in enumerate(self.hole_verts_) if np.abs(S1[v] - self.source_[v]).max() > 0.1]
        g1 = self.gaps(S1, moving)
        g0 = (self.source_gaps_ if reference is None else self.gaps(np.asarray(reference, float), moving))
        ids, coef, holes = [], [], []
        for h, ((up, lo), a, b) in enumerate(zip(self.lines_, g1, g0)):
            if h in moving and a <= self.close_mm and a < 0.5 * b and b > 2 * self.close_mm:
                i, c = opposite_rows(up, lo, S1)
                ids.append(i)
                coef.append(c)
                holes.append(h)
        if not ids:
            return None, holes, g1
        self.contact_hole_ = np.concatenate([np.full(len(i), h) for i, h in zip(ids, holes)])
        ids, coef = np.concatenate(ids), np.concatenate(coef)
        k = len(ids)
        C = sp.csr_matrix((coef.ravel(), (np.repeat(np.arange(k), 3), ids.ravel())),
                          shape=(k, len(self.target_) + len(self.faces_)))
        return C, holes, g1

    def support(self, source_deformed: np.ndarray) -> np.ndarray:
        """(N,) bool: the vertices this source shape moves (> ``support_mm``), dilated by
        ``support_rings`` edge rings: DT's unknowns for that shape (the rest is held at the
        target's neutral; see ``transfer``)."""
        m = np.abs(np.asarray(source_deformed, float) - self.source_).max(axis=1) > self.support_mm
        for _ in range(self.support_rings):
            m |= (self.adjacency_ @ m.astype(float)) > 0
        return m

    def _unknowns(self, verts: np.ndarray) -> np.ndarray:
        """(N + F,) bool over S&P's unknowns: the vertices ``verts`` (not globally held) and the
        fourth vertices of the triangles touching them."""
        free = np.zeros(len(self.target_) + len(self.faces_), bool)
        free[:len(verts)] = verts
        free[self.fixed_] = False
        free[len(verts):] = free[self.faces_].any(axis=1)
        return free

    def _solve(self, free: np.ndarray, c: np.ndarray, x_hold: np.ndarray, face_weight: np.ndarray | None = None,
               C=None, d=None, w: float = 0.0) -> np.ndarray:
        """S&P's least squares ``min sum_j r_j ||A_j x - c_j||^2 + w ||C x - d||^2`` over the unknowns
        ``free`` (N + F bool), the others held at ``x_hold`` (N + F, 3) (Dirichlet), with per-triangle
        row weights ``r_j`` (``face_weight``, default 1). Normal equations, one CHOLMOD factorisation
        (``geometry.solve.spd_factor``) for the three coordinates; only the rows that touch an
        unknown are assembled. Returns the full (N + F, 3) solution."""
        fi, hi = np.where(free)[0], np.where(~free)[0]
        if face_weight is None:
            # A_f^T A_f and A_f^T (c - A_h x_h) are the free rows of A^T A and A^T (c - A x_h'), x_h' the
            # held values with zeros at the unknowns: a block of the matrix made once in ``fit``.
            xh = x_hold.copy()
            xh[fi] = 0.0
            M = self.AtA_[fi][:, fi]
            rhs = (self.A_csr_.T @ c - self.AtA_ @ xh)[fi]
        else:
            rows = np.where(np.repeat(free[self.cols_].any(axis=1), 3))[0]
            r = np.repeat(np.sqrt(face_weight), 3)[rows]
            A = (sp.diags(r) @ self.A_csr_[rows]).tocsc()
            Af, Ah = A[:, fi], A[:, hi]
            b = c[rows] * r[:, None] - Ah @ x_hold[hi]
            M, rhs = Af.T @ Af, Af.T @ b
        if C is not None and w > 0:
            Cc = C.tocsc()
            Cf = Cc[:, fi]
            M = M + w * (Cf.T @ Cf)
            rhs = rhs + w * (Cf.T @ (d - Cc[:, hi] @ x_hold[hi]))
        x = x_hold.copy()
        x[fi] = np.asarray(_factor(M.tocsc())(np.asarray(rhs)))
        return x

    def reference_normals(self, Q: np.ndarray) -> np.ndarray:
        """(F, 3) the target's neutral normals taken by the source's gradients: Q_j^-T n_j, the
        direction ``inverted_triangles`` tests against. Kept for the last ``Q`` (one shape's
        ``untangle`` and ``inject`` test the same Q up to ~20 times)."""
        key = getattr(self, "_n0_key_", None)
        if key is None or key[0] is not Q:
            n0 = np.linalg.solve(np.transpose(Q, (0, 2, 1)), self.target_normals_[..., None])[..., 0]
            self._n0_key_ = (Q, n0)
        return self._n0_key_[1]

    def flipped(self, X: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Indices of the target's inverted triangles in shape X (``inverted_triangles``' test)."""
        return np.where((self.reference_normals(Q) * face_normals(X, self.faces_)).sum(1) < 0)[0]

    def untangle(self, X: np.ndarray, Q: np.ndarray, c: np.ndarray, C=None, d=None, w: float = 0.0):
        """(shape, iterations, inverted before) of the flip-repair post-pass: while some triangles of X
        are inverted (``flipped``), their neighbourhood (``untangle_rings`` edge rings around them) is
        solved again (``_solve``) with Dirichlet conditions at its border (the current shape) and the
        gradient rows of every triangle found inverted so far weighted ``untangle_boost`` ^ k (k: the
        times it was found), which pulls its gradient to the source's (S_j, never inverted by this
        test); the contact rows of the shape are kept. Up to ``untangle_iterations`` passes. A shape
        with no inverted triangle is returned unchanged (so on the base head ICT's shapes stay exact)."""
        F = self.faces_
        bad = self.flipped(X, Q)
        n_bad0 = len(bad)
        if not n_bad0:
            return X, 0, 0
        fw = np.ones(len(F))
        region = np.zeros(len(X), bool)
        k = 0
        for k in range(1, self.untangle_iterations + 1):
            fw[bad] = np.minimum(fw[bad] * self.untangle_boost, self.untangle_max_weight)
            seed = np.zeros(len(X), bool)
            seed[F[bad].ravel()] = True
            for _ in range(self.untangle_rings):
                seed |= (self.adjacency_ @ seed.astype(float)) > 0
            region |= seed
            x_hold = np.concatenate([X, fourth_vertices(X, F)])
            X = self._solve(self._unknowns(region), c, x_hold, fw, C, d, w)[:len(X)]
            bad = self.flipped(X, Q)
            if not len(bad):
                break
        return X, k, n_bad0

    def inject(self, X: np.ndarray, Q: np.ndarray):
        """(shape, triangles repaired, rings used) of the local injectivity step after ``untangle``:
        every cluster of triangles still inverted (``flipped``) is projected to the nearest
        inversion-free shape on its one-ring patch,

            min_x sum_{v in P} ||x_v - X_v||^2   s.t.  n_f(x) . u_f >= eps_f  for every face f touching P,

        P the vertices of the cluster's triangles and ``inject_rings`` rings around them, n_f the
        triangle's (unnormalised) normal, u_f the unit normal the source's gradient takes the
        target's neutral normal to (Q^-T n, the test of ``inverted_triangles``) and eps_f =
        ``inject_eps`` times the neutral triangle's |n_f| (a triangle may shrink to 1 % of its
        area, not through zero). The constraints are quadratic in x with gradients
        dn.u/dx2 = (x3 - x1) x u, dn.u/dx3 = u x (x2 - x1), dn.u/dx1 = -(both); SLSQP (scipy) from
        the current shape. A cluster whose projection does not converge is retried on a patch
        one ring larger (up to ``inject_max_rings``). Only the patch's faces change and all of them
        are constrained, so no triangle elsewhere can turn over: the step never adds inversions.
        Written by hand (a small constrained projection; scipy's SLSQP solves it)."""
        from scipy.optimize import minimize
        from scipy.sparse.csgraph import connected_components

        F = self.faces_
        bad = self.flipped(X, Q)
        if not len(bad):
            return X, 0, 0
        u = self.reference_normals(Q)
        u = u / (np.linalg.norm(u, axis=1, keepdims=True) + 1e-30)
        eps = self.inject_eps * np.linalg.norm(self.target_normals_, axis=1)
        X = np.array(X, float)
        n_bad, used = len(bad), 0
        seed = np.zeros(len(X), bool)
        seed[F[bad].ravel()] = True
        # clusters: triangles whose patches touch are solved together
        patch = seed.copy()
        for _ in range(self.inject_rings):
            patch |= (self.adjacency_ @ patch.astype(float)) > 0
        ids = np.where(patch)[0]
        _, lab = connected_components(self.adjacency_[ids][:, ids], directed=False)
        for c in range(lab.max() + 1):
            core = ids[lab == c][seed[ids[lab == c]]]
            for rings in range(self.inject_rings, self.inject_max_rings + 1):
                P = np.zeros(len(X), bool)
                P[core] = True
                for _ in range(rings):
                    P |= (self.adjacency_ @ P.astype(float)) > 0
                ok, Y = self._project(X, np.where(P)[0], u, eps, minimize)
                if ok:
                    X, used = Y, max(used, rings)
                    break
        left = len(self.flipped(X, Q))
        if left:
            log.warning("injectivity step: %d of %d inverted triangles left", left, n_bad)
        return X, n_bad - left, used

    def _project(self, X: np.ndarray, verts: np.ndarray, u: np.ndarray, eps: np.ndarray, minimize):
        """(feasible, shape): the SLSQP projection of ``inject`` with the vertices ``verts`` free."""
        F = self.faces_
        free = np.zeros(len(X), bool)
        free[verts] = True
        fs = np.where(free[F].any(axis=1))[0]
        loc = -np.ones(len(X), np.int64)
        loc[verts] = np.arange(len(verts))
        Fl, U, E = F[fs], u[fs], eps[fs]
        x0 = X[verts].ravel()
        scale = float(np.mean(np.abs(E))) + 1e-12       # constraints in units of a typical |n|

        def corners(z):
            Y = X.copy()
            Y[verts] = z.reshape(-1, 3)
            return Y[Fl[:, 0]], Y[Fl[:, 1]], Y[Fl[:, 2]]

        def cons(z):
            a, b, c = corners(z)
            return (np.einsum("ij,ij->i", np.cross(b - a, c - a), U) - E) / scale

        def cons_jac(z):
            a, b, c = corners(z)
            g2, g3 = np.cross(c - a, U), np.cross(U, b - a)
            J = np.zeros((len(fs), len(verts), 3))
            for k, g in ((0, -g2 - g3), (1, g2), (2, g3)):
                m = loc[Fl[:, k]] >= 0
                J[np.where(m)[0], loc[Fl[m, k]]] += g[m]
            return J.reshape(len(fs), -1) / scale

        res = minimize(lambda z: 0.5 * np.sum((z - x0) ** 2), x0, jac=lambda z: z - x0, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                       options={"maxiter": 200, "ftol": 1e-10})
        ok = bool(cons(res.x).min() >= -1e-9)
        Y = X.copy()
        Y[verts] = res.x.reshape(-1, 3)
        return ok, Y

    def transfer(self, source_deformed: np.ndarray, contacts: bool = True, reference: np.ndarray | None = None
                 ) -> np.ndarray:
        """Deformed target (N, 3) for one deformed source (N, 3) (S&P section 5, + contacts).

        The unknowns are the vertices this shape moves (``support``; the rest of the head stays
        at its neutral, as in ICT's shape, instead of drifting by the global least squares: on a
        prior head DT moved vertices ICT does not move by 0.06 mm median, up to 3 mm). When the
        source closes a hole, the contact weight is chosen on this target from
        ``contact_weights`` (in order): the first whose visible opening of the closed holes is
        within ``close_tol_mm`` of the source's, else the one with the smallest excess. Then
        ``untangle`` repairs inverted triangles. The choices are in ``last_`` (weight, holes,
        excess, travel, inverted before the repair, repair passes)."""
        S1 = np.asarray(source_deformed, float)
        F, n = self.faces_, len(self.target_)
        Q = deformation_gradients(self.source_, S1, F, self.source_inv_)   # (m, 3, 3)
        c = (np.transpose(Q, (0, 2, 1)) * self.row_weight_[:, None, None]).reshape(-1, 3)  # S_j^T stacked
        free = self._unknowns(self.support(S1))
        X = self._solve(free, c, self.hold_)[:n]
        C, holes, g_src = self.contact_rows(S1, reference) if contacts else (None, [], [])
        self.last_ = {"weight": 0.0, "holes": holes}
        d, w = None, 0.0
        if C is not None:
            Sx = np.concatenate([S1, fourth_vertices(S1, F)])
            d0 = C @ Sx

            goal = list(g_src)   # the opening to reach: the source's, or at most the lid / lip contact's
            for h in holes:
                limit = self.lip_contact_mm if h == 0 else self.lid_contact_mm   # hole 0 is the mouth
                if limit is not None:
                    goal[h] = min(goal[h], limit - self.close_tol_mm)
            seal = self.lip_contact_mm is not None and 0 in holes and g_src[0] > goal[0]
            offsets = [self.lip_offsets(d0)] if seal else [d0]

            def excess(Y):
                g = self.gaps(Y, holes)
                return max(g[h] - goal[h] for h in holes)

            best = (excess(X), 0.0, X, d0)
            for dk in offsets:
                for cw in self.contact_weights:
                    if best[0] <= self.close_tol_mm:
                        break
                    Y = self._solve(free, c, self.hold_, None, C, dk, cw * self.scale_)[:n]
                    e = excess(Y)
                    if e < best[0] - 1e-9:
                        best = (e, float(cw), Y, dk)
            d = best[3]
            X, alpha = best[2], 1.0
            if best[0] > self.close_tol_mm:
                X, alpha, e = self._scale_travel(best[2], holes, goal)
                best = (e,) + best[1:]
            w = best[1] * self.scale_
            self.last_ = {"weight": best[1], "holes": holes, "excess_mm": float(best[0]), "travel": alpha}
        if self.untangle_iterations:
            X, k, nb = self.untangle(X, Q, c, C, d, w)
            self.last_.update(inverted_before=nb, untangle_passes=k)
        if self.inject_rings:
            X, fixed, rings = self.inject(X, Q)
            self.last_.update(injectivity_repaired=fixed, injectivity_rings=rings)
        return X

    def lip_offsets(self, d: np.ndarray) -> np.ndarray:
        """The lip contact's offsets: the source's offsets ``d`` (k, 3) between the lip lines with
        their height offset set to 0 (the lines meet in height; sideways and depth offsets kept).
        Measured on ICT's base head (jawOpen + mouthClose): the inner lip lines are 7.5 mm apart in
        height at the centre and cross by up to 2.9 mm towards the corners; a height shift of the
        central rows alone (by 1-5x the opening to close) left the visible opening at 1.95 mm,
        meeting everywhere closes it to 0.30 mm (contact weight 1) and moves the inner lip line by
        up to 4.7 mm from ICT's own closed mouth (inside the mouth, the lip line's own vertices)."""
        d = d.copy()
        d[self.contact_hole_ == 0, 1] = 0.0
        return d

    def _scale_travel(self, X: np.ndarray, holes: list[int], g_src: list[float]):
        """(shape, alpha, excess): the lids' / lips' travel scaled by the smallest alpha in
        ``travel_scales`` that brings the closed holes within ``close_tol_mm`` of the source's
        opening (else the best one): a taller eye needs a longer blink. The scale applies to the
        skin around the holes (``hole_faces_``'s vertices), fading to 1 over ``fade_rings`` rings
        (neighbour averaging on the mesh adjacency), nowhere else."""
        T0 = self.target_
        if not hasattr(self, "_fade_"):
            import igl

            A = igl.adjacency_matrix(np.asarray(self.faces_, np.int64)).astype(float)
            A = sp.diags(1.0 / np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1)) @ A
            self._fade_ = {}
            for h, v in enumerate(self.hole_verts_):
                f = np.zeros(len(T0))
                f[v] = 1.0
                for _ in range(self.fade_rings):
                    f = 0.5 * (f + A @ f)
                f[v] = 1.0
                self._fade_[h] = f
        fade = np.max([self._fade_[h] for h in holes], axis=0)[:, None]
        best = (np.inf, 1.0, X)
        for a in self.travel_scales:
            Y = T0 + (X - T0) * (1.0 + (a - 1.0) * fade)
            g = self.gaps(Y, holes)
            e = max(g[h] - g_src[h] for h in holes)
            if e < best[0] - 1e-9:
                best = (e, a, Y)
            if e <= self.close_tol_mm:
                break
        return best[2], best[1], best[0]

    def transfer_shapes(self, source_shapes: np.ndarray, names: list[str], contacts: bool = True) -> np.ndarray:
        """Deltas (E, N, 3) of the target for source shapes (E, N, 3), correctives (CORRECTIVE) as
        DT(base + corrective) - DT(base)."""
        names = list(names)
        out = np.empty_like(np.asarray(source_shapes, float))
        done = {}
        for i, name in enumerate(names):
            if name in CORRECTIVE and CORRECTIVE[name] in names:
                b = names.index(CORRECTIVE[name])
                combo = source_shapes[b] + source_shapes[i] - self.source_
                if b not in done:
                    done[b] = self.transfer(source_shapes[b], contacts)
                out[i] = self.transfer(combo, contacts, reference=source_shapes[b]) - done[b]
            else:
                if i not in done:
                    done[i] = self.transfer(source_shapes[i], contacts)
                out[i] = done[i] - self.target_
            log.info("deformation transfer: %s (%d/%d)", name, i + 1, len(names))
        return out


def naive_transfer(source_neutral: np.ndarray, target_neutral: np.ndarray, source_shapes: np.ndarray) -> np.ndarray:
    """The baseline: the target's deltas are ICT's generic deltas unchanged (E, N, 3)."""
    return np.asarray(source_shapes, float) - np.asarray(source_neutral, float)[None]
