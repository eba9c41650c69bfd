"""Geometric refinement of detected landmarks: the features a scan's surface itself carries.

dlib sees renders; on a grey (untextured) scan the renders show shading only, and its points
drift by millimetres from where the surface puts them (eye corners, mouth corners, the nose).
Some iBUG-68 points are defined by the geometry alone, and those are found on the scan near the
fused detection, in the base frame of the landmark similarity (y up, face toward +z):

* **pronasale** (iBUG 30): the most prominent point of the nose, the maximum of the forward
  coordinate ``z`` within ``search_mm`` of the detection (Farkas 1994: the most anterior point
  of the nasal tip with the head in the base orientation).
* **pits** (endocanthion 39/42, exocanthion 36/45, cheilion 48/54, subnasale 33, alar base
  31/35): points where the surface is most concave at scale ``r``. With ``c_r(p)`` the
  area-weighted centroid of the surface within the ball ``B_r(p)`` and ``n_r(p)`` the normal of
  the plane fitted to it (smallest principal axis of the area-weighted covariance, oriented
  along the vertex normal), the *ball height* is ``h_r(p) = n_r . (p - c_r)``. On a surface
  ``z = (k1 x^2 + k2 y^2) / 2`` the centroid of the disc of radius ``r`` lies at
  ``(k1 + k2) r^2 / 8``, so ``h_r = -H r^2 / 4`` with ``H = (k1 + k2) / 2`` the mean curvature
  (sign: positive on a cap such as the nose tip, negative in a pit): an integral-invariant
  mean-curvature estimate (Pottmann et al. 2009, "Integral invariants for robust geometry
  processing"), robust to scanner noise because it averages over the ball. The refined point is
  the candidate vertex within ``search_mm`` minimising ``h_r`` plus a quadratic pull towards the
  detection, ``h_r(v) + lam |v - p0|^2 r^2 / (4 search^2)`` (the pull costs as much as a
  curvature of ``lam`` 1/mm at the search radius). A minimum on the rim of the search disc is
  no pit there (the feature is farther, or absent: a hole, an open mouth), and one shallower
  than ``min_depth_mm`` is scanner noise: the point keeps its detection.
* **carry**: the eyelid points follow their eye's two corners, the other lip points their two
  mouth corners, by the displacement field interpolated linearly along the corner axis
  (``d(p) = (1 - t) d_a + t d_b``, ``t`` the projection of ``p`` on the axis, clamped to
  [0, 1]); the shape dlib predicted between the corners stays.
* **symmetry**: optionally each mirror pair (iBUG left/right) is averaged with its partner
  reflected about the mid-sagittal plane fitted to the pairs (the plane with normal the
  principal axis of the pair differences ``p_i - p_m(i)``, through their midpoints), weight
  ``symmetry``; midline points are pulled towards the plane by the same weight.

The refined points are returned in the scan frame, snapped to the surface by the caller.
Which points use which rule is a setting (``points``) chosen on the development seed of the
evaluation sets (``scripts/bench_landmarks.py``), not on any single scan.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("scan3dmm.landmarks")

# iBUG-68 (0-based) -> rule. "forward": most anterior point; "pit": most concave point.
PRONASALE = 30
PITS = {39: "endocanthion_r", 42: "endocanthion_l", 36: "exocanthion_r", 45: "exocanthion_l",
        48: "cheilion_r", 54: "cheilion_l", 33: "subnasale", 31: "alare_r", 35: "alare_l"}
# Points carried along by two refined anchors (anchor a, anchor b, carried points).
CARRY = ((36, 39, (37, 38, 40, 41)), (42, 45, (43, 44, 46, 47)),
         (48, 54, (49, 50, 51, 52, 53, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67)))
MIDLINE = (8, 27, 28, 29, 30, 33, 51, 57, 62, 66)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Barycentric vertex areas: a third of each incident triangle's area (mm^2)."""
    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    a = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    out = np.zeros(len(V))
    for k in range(3):
        np.add.at(out, F[:, k], a / 3.0)
    return out


class LocalSurface:
    """Per-vertex measures of a mesh evaluated only where asked (a few hundred vertices near
    the landmarks, not the whole scan): neighbours, ball centroids, ball heights."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from scipy.spatial import cKDTree

        from ..geometry.topology import vertex_normals

        self.V = np.asarray(vertices, float)
        self.F = np.asarray(faces, np.int64)
        self.area = vertex_areas(self.V, self.F)
        self.normal = vertex_normals(self.V, self.F)
        used = self.area > 0
        self.index = np.where(used)[0]
        self.tree = cKDTree(self.V[self.index])

    def near(self, p: np.ndarray, radius: float) -> np.ndarray:
        """Vertex indices within ``radius`` of ``p``."""
        return self.index[np.asarray(self.tree.query_ball_point(p, radius), int)]

    def ball_height(self, idx: np.ndarray, r: float) -> np.ndarray:
        """``h_r`` (mm) at vertices ``idx`` (module docstring): positive on caps, negative in
        pits; NaN where the ball holds fewer than 6 vertices."""
        out = np.full(len(idx), np.nan)
        balls = self.tree.query_ball_point(self.V[idx], r)
        for k, (i, nb) in enumerate(zip(idx, balls)):
            if len(nb) < 6:
                continue
            j = self.index[np.asarray(nb, int)]
            w = self.area[j]
            if w.sum() <= 0:
                continue
            X = self.V[j]
            c = (w[:, None] * X).sum(0) / w.sum()
            D = X - c
            C = (w[:, None] * D).T @ D
            _, vec = np.linalg.eigh(C)
            n = vec[:, 0]
            if n @ self.normal[i] < 0:
                n = -n
            out[k] = float(n @ (self.V[i] - c))
        return out


@dataclass
class GeometricRefiner:
    """Refine fused detections on the scan's own geometry (module docstring).

    ``points``: the iBUG indices refined (pronasale 30 by the forward extremum, the rest by
    the pit rule); ``scale_mm``: ball radius ``r`` of ``h_r``; ``search_mm``: how far from the
    detection a feature is looked for; ``pull``: ``lam`` of the pull towards the detection;
    ``carry``: eyelids and lips follow their refined corners; ``symmetry``: weight of the
    mirror-pair averaging (0: off)."""

    points: tuple = (30, 39, 42, 36, 45, 48, 54, 33)
    scale_mm: float = 3.0
    search_mm: float = 4.0
    nose_search_mm: float = 6.0
    nose_rule: str = "forward"
    min_depth_mm: float = 0.1
    nose_scale_mm: float = 5.0
    pull: float = 0.05
    carry: bool = True
    symmetry: float = 0.0
    info: dict = field(default_factory=dict)

    def refine(self, surface: LocalSurface, P: np.ndarray) -> np.ndarray:
        """(68, 3) refined points; ``surface`` and ``P`` in the base frame of the landmark
        similarity (face toward +z). NaN points stay NaN."""
        P = np.asarray(P, float)
        out = P.copy()
        moved = {}
        for i in self.points:
            p0 = P[i]
            if not np.isfinite(p0).all():
                continue
            if i == PRONASALE and self.nose_rule == "forward":
                q = self._forward(surface, p0)
            elif i == PRONASALE:
                q = self._pit(surface, p0, cap=True)
            else:
                q = self._pit(surface, p0)
            if q is not None:
                out[i] = q
                moved[i] = float(np.linalg.norm(q - p0))
        if self.carry:
            for a, b, carried in CARRY:
                if a in moved or b in moved:
                    out[list(carried)] = carry_points(P, out, a, b, carried)
        if self.symmetry > 0:
            out = symmetrise(out, self.symmetry)
        self.info = {"moved_mm": moved}
        return out

    def _forward(self, surface: LocalSurface, p0: np.ndarray):
        idx = surface.near(p0, self.nose_search_mm)
        if len(idx) < 3:
            return None
        z = surface.V[idx, 2]
        k = int(np.argmax(z))
        q = surface.V[idx[k]]
        if np.linalg.norm(q - p0) > 0.95 * self.nose_search_mm:   # on the rim: no tip here
            return None
        return q

    def _pit(self, surface: LocalSurface, p0: np.ndarray, cap: bool = False):
        """The pit (or, ``cap``, the cap at scale ``nose_scale_mm``) nearest ``p0``."""
        rho = self.nose_search_mm if cap else self.search_mm
        r = self.nose_scale_mm if cap else self.scale_mm
        idx = surface.near(p0, rho)
        if len(idx) < 3:
            return None
        h = surface.ball_height(idx, r)
        if not np.isfinite(h).any():
            return None
        d2 = ((surface.V[idx] - p0) ** 2).sum(1)
        cost = (-h if cap else h) + self.pull * d2 * r ** 2 / (4.0 * rho ** 2)
        k = int(np.nanargmin(cost))
        q = surface.V[idx[k]]
        if (h[k] if cap else -h[k]) < self.min_depth_mm:   # too shallow: noise, not a feature
            return None
        if np.sqrt(d2[k]) > 0.95 * rho:   # on the rim: no pit within reach
            return None
        return q


def carry_points(P: np.ndarray, Q: np.ndarray, a: int, b: int, carried) -> np.ndarray:
    """New positions of ``carried`` points when anchors ``a``, ``b`` moved from ``P`` to ``Q``:
    displacement interpolated linearly along the anchor axis (module docstring)."""
    carried = list(carried)
    da, db = Q[a] - P[a], Q[b] - P[b]
    axis = P[b] - P[a]
    L2 = float(axis @ axis)
    if not np.isfinite(L2) or L2 <= 0:
        return P[carried]
    t = np.clip((P[carried] - P[a]) @ axis / L2, 0.0, 1.0)[:, None]
    return P[carried] + (1.0 - t) * np.nan_to_num(da) + t * np.nan_to_num(db)


def midsagittal_plane(P: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit normal ``n`` and offset ``d`` (plane ``n . x = d``) of the mid-sagittal plane of
    iBUG-68 points: ``n`` the principal axis of the mirror-pair differences, the plane through
    the pairs' midpoints."""
    from .detect import MIRROR

    i = np.arange(68)
    pair = (MIRROR != i) & np.isfinite(P).all(1) & np.isfinite(P[MIRROR]).all(1)
    D = P[pair] - P[MIRROR[pair]]
    _, _, vt = np.linalg.svd(D, full_matrices=False)
    n = vt[0] / np.linalg.norm(vt[0])
    if n[0] < 0:
        n = -n
    mid = 0.5 * (P[pair] + P[MIRROR[pair]])
    return n, float(np.mean(mid @ n))


def symmetrise(P: np.ndarray, weight: float) -> np.ndarray:
    """Mirror pairs averaged with their reflected partners, midline points pulled onto the
    mid-sagittal plane, by ``weight`` in [0, 1]."""
    from .detect import MIRROR

    n, d = midsagittal_plane(P)
    refl = P - 2.0 * ((P @ n) - d)[:, None] * n[None]
    out = P.copy()
    i = np.arange(68)
    pair = MIRROR != i
    out[pair] = (1 - weight) * P[pair] + weight * 0.5 * (P[pair] + refl[MIRROR[pair]])
    mid = np.asarray(MIDLINE)
    out[mid] = P[mid] - weight * ((P[mid] @ n) - d)[:, None] * n[None]
    return np.where(np.isfinite(out), out, P)


def smoothed_height(vertices: np.ndarray, faces: np.ndarray, scale_mm: float) -> np.ndarray:
    """Whole-mesh stand-in for ``h_r``: ``n . (p - S^k p)`` with ``S`` the uniform vertex
    averaging over the 1-ring (itself included) and ``k = ceil((scale_mm / e)^2)`` for mean edge
    length ``e`` (``k`` averaging steps diffuse a point over a disc of radius ~``e sqrt(k)``;
    Taubin 1995). Sparse matrix products: fast on the render copy of a scan (~10^5 vertices)."""
    import scipy.sparse as sp

    from ..geometry.topology import vertex_normals

    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    n = len(V)
    E = np.r_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]
    e = float(np.mean(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1))) if len(E) else 1.0
    A = sp.coo_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    A = A + sp.identity(n, format="csr")
    S = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
    k = int(min(200, np.ceil((scale_mm / max(e, 1e-6)) ** 2)))
    X = V.copy()
    for _ in range(k):
        X = S @ X
    return np.einsum("ij,ij->i", vertex_normals(V, F), V - X)


def cavity_colors(vertices: np.ndarray, faces: np.ndarray, scale_mm: float = 3.0, strength: float = 0.85,
                  tone=(205, 170, 150)) -> np.ndarray:
    """(n, 4) uint8 vertex colours for a curvature-shaded render of an untextured scan
    (accessibility shading, Miller 1994): a skin tone darkened where the surface is concave at
    ``scale_mm`` (``smoothed_height`` < 0: eye openings, lid creases, the lip line, nostrils,
    alar creases), by up to ``strength`` at the 97th percentile of the concavity. dlib was
    trained on photographs, where those creases are dark; on a plain Lambert render they are
    barely visible."""
    h = smoothed_height(vertices, faces, scale_mm)
    c = np.clip(-h, 0, None)
    ref = float(np.percentile(c[c > 0], 95)) if (c > 0).any() else 1.0
    dark = 1.0 - strength * np.clip(c / max(ref, 1e-9), 0.0, 1.0)
    rgb = np.clip(np.asarray(tone, float)[None] * dark[:, None], 0, 255)
    return np.c_[rgb, np.full(len(rgb), 255)].astype(np.uint8)
