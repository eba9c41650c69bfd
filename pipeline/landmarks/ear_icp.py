"""Ear landmarks by registering the base mesh's ear region to the scan in 3D.

After the face similarity alignment (scan mapped into the base frame), each ear is fitted
locally, because the face landmarks constrain the ears poorly (head width, ear position and
ear shape vary independently of the face):

1. **ear patch**: the base vertices within ``radius`` mm of that ear's landmark centroid
   (on its side of the head), with their normals.
2. **rigid ICP, point-to-plane** (Chen & Medioni 1992; linearised small-angle step, solved as
   a 6x6 least-squares system): closest scan vertex per patch vertex (scipy ``cKDTree``);
   pairs rejected when farther than an annealed distance or when the normals disagree
   (``n_patch . n_scan < normal_dot``: the ear's front and the skull behind it are close in
   space but face opposite ways, and ICP without this rejection slides the ear onto the skull).
   Open3D's ``registration_icp`` has no normal-compatibility rejection, hence this small loop.
   Five starts (the alignment's pose, tilted +-8 degrees, shifted +-4 mm vertically); the fit
   with the best confidence (below) wins.
3. **non-rigid, low-dimensional**: the patch deforms only along the base model's identity modes
   (``load_base().identity``, the ICT-FaceKit PCA basis in N(0,1) units) restricted to the ear
   patch, ``x = R (m + Phi c) + t``; ``c`` minimises the point-to-plane residual plus
   ``reg * |c|^2`` (a Gaussian prior on the weights, i.e. a MAP fit of the morphable model's
   ear, fitted on its own like one part of the thesis's part-based model, Chapter 4), alternated
   with the rigid step.
4. **snap**: the fitted ear landmark vertices are mapped back to the scan and snapped to its
   surface (``SurfaceSnapper``).

Quality of a fit: inlier fraction of the patch and RMS point-to-plane residual of the inliers.
Per ear the result is taken in this order, the first that passes: non-rigid fit, rigid-only
fit (both need ``min_inliers`` and ``max_rms``), otherwise ``None`` (the caller falls back to
the 2D ECC registration of ``ears``, then to the aligned base ear). Confidence =
inlier fraction * exp(-rms / 1 mm), halved for the rigid-only fit.

Written by hand: the ICP loop (for the normal rejection) and the regional PCA fit, which are the
method; nearest neighbours, normals and least squares come from scipy / trimesh / numpy.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("scan3dmm.landmarks")


@dataclass
class EarFit:
    points: np.ndarray       # (6, 3) ear landmarks, base frame
    confidence: float
    kind: str                # "nonrigid" | "rigid"
    inliers: float
    rms: float
    weights: np.ndarray      # identity weights of the patch fit (zeros for rigid)


def _rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector ``w`` (Rodrigues)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def point_to_plane_step(p: np.ndarray, q: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising sum ((R p + t - q) . n)^2, linearised about the identity."""
    A = np.hstack([np.cross(p, n), n])
    b = -np.einsum("ij,ij->i", p - q, n)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return _rotation(x[:3]), x[3:]


class EarICP:
    """Estimator: ``fit(scan_points_base, scan_normals_base, base, side)`` -> self, ``fit_`` an ``EarFit`` or None.

    Parameters: ``radius`` of the ear patch (mm), ICP iterations, the annealed rejection
    distance (``max_dist`` -> ``min_dist`` mm), ``normal_dot``, number of identity modes and
    their prior weight ``reg``, acceptance thresholds ``min_inliers`` / ``max_rms`` (mm), and
    the spread of the 5 ICP starts (``start_deg``, ``start_mm``)."""

    def __init__(self, radius: float = 38.0, n_iter: int = 30, max_dist: float = 10.0, min_dist: float = 3.0,
                 normal_dot: float = 0.5, n_modes: int = 40, reg: float = 2.0, nonrigid_every: int = 3,
                 min_inliers: float = 0.5, max_rms: float = 1.5, start_deg: float = 8.0, start_mm: float = 4.0):
        self.start_deg = start_deg
        self.start_mm = start_mm
        self.radius = radius
        self.n_iter = n_iter
        self.max_dist = max_dist
        self.min_dist = min_dist
        self.normal_dot = normal_dot
        self.n_modes = n_modes
        self.reg = reg
        self.nonrigid_every = nonrigid_every
        self.min_inliers = min_inliers
        self.max_rms = max_rms

    def patch(self, base, side: int) -> np.ndarray:
        """Indices of the base ear patch for ``side`` (0 right, 1 left)."""
        V = base.vertices.astype(float)
        c = V[base.ear_landmarks[side]].mean(axis=0)
        sign = np.sign(c[0])
        near = np.where((np.linalg.norm(V - c, axis=1) < self.radius) & (V[:, 0] * sign > 0))[0]
        return np.union1d(near, base.ear_landmarks[side])

    def fit(self, Q: np.ndarray, NQ: np.ndarray, base, side: int, base_normals: np.ndarray) -> "EarICP":
        """Register the base ear patch of ``side`` to the scan points ``Q`` (normals ``NQ``, base
        frame); returns self with ``fit_`` (an ``EarFit``, or None when no start is accepted)."""
        self.fit_ = self._fit_side(Q, NQ, base, side, base_normals)
        return self

    def _fit_side(self, Q: np.ndarray, NQ: np.ndarray, base, side: int, base_normals: np.ndarray) -> EarFit | None:
        from scipy.spatial import cKDTree

        idx = self.patch(base, side)
        lm = np.searchsorted(idx, base.ear_landmarks[side])
        M = base.vertices[idx].astype(float)
        Nm = base_normals[idx]
        c0 = M.mean(axis=0)
        near = np.linalg.norm(Q - c0, axis=1) < self.radius + self.max_dist + 10.0
        if near.sum() < 50:
            return None
        Qn, Nn = Q[near], NQ[near]
        tree = cKDTree(Qn)
        # Globally flipped scan normals (inconsistent export): orient them like the base's.
        _, j = tree.query(M)
        if np.median(np.einsum("ij,ij->i", Nm, Nn[j])) < 0:
            Nn = -Nn
        K = min(self.n_modes, base.identity.shape[0])
        for k in ((K, 0) if K > 0 else (0,)):
            Phi = base.identity[:k, idx].astype(float)
            # Several starts (ICP has local minima: the ear's rims are parallel ridges); the fit
            # explaining most of the patch best wins.
            fits = [f for R0, t0 in self.starts(c0) if (f := self._run(M, Nm, lm, Phi, Qn, Nn, tree, R0, t0))]
            if fits:
                fit = max(fits, key=lambda f: f.confidence)
                if k == 0:
                    fit.confidence *= 0.5
                return fit
        return None

    def starts(self, c0: np.ndarray):
        """Initial rigid poses: the face alignment's, +-``start_deg`` about the lateral axis
        (ear tilt) through the patch centre, +-``start_mm`` up/down."""
        out = [(np.eye(3), np.zeros(3))]
        for a in (self.start_deg, -self.start_deg):
            R0 = _rotation(np.array([np.deg2rad(a), 0.0, 0.0]))
            out.append((R0, c0 - R0 @ c0))
        for dy in (self.start_mm, -self.start_mm):
            out.append((np.eye(3), np.array([0.0, dy, 0.0])))
        return out

    def _run(self, M, Nm, lm, Phi, Qn, Nn, tree, R0, t0) -> EarFit | None:
        """ICP from the similarity-aligned base patch moved by (R0, t0); non-rigid steps when
        ``Phi`` has modes."""
        K = len(Phi)
        R, t, w = R0.copy(), t0.copy(), np.zeros(K)
        best = None
        X0 = M + np.tensordot(w, Phi, axes=1)   # the deformed patch: changes only with w
        for it in range(self.n_iter):
            X = X0 @ R.T + t
            NX = Nm @ R.T
            d, j = tree.query(X)
            dmax = self.max_dist + (self.min_dist - self.max_dist) * it / max(self.n_iter - 1, 1)
            ok = (d < dmax) & (np.einsum("ij,ij->i", NX, Nn[j]) > self.normal_dot)
            if ok.sum() < 30:
                return None
            q, n = Qn[j[ok]], Nn[j[ok]]
            if (it + 1) % self.nonrigid_every == 0 and K > 0:
                # Linear in w: n . (R (m + Phi w) + t - q) = 0 with a Gaussian prior on w.
                RPhi = np.einsum("ab,kpb->kpa", R, Phi[:, ok])             # (K, P_ok, 3)
                A = np.einsum("kpa,pa->pk", RPhi, n)
                r0 = np.einsum("pa,pa->p", M[ok] @ R.T + t - q, n)
                # Prior weighted per inlier (mean squared residual + reg/100 |w|^2): its pull
                # does not depend on the scan's density.
                w = np.linalg.solve(A.T @ A + self.reg * ok.sum() / 100.0 * np.eye(K), -A.T @ r0)
                X0 = M + np.tensordot(w, Phi, axes=1)
            else:
                dR, dt = point_to_plane_step(X[ok], q, n)
                R, t = dR @ R, dR @ t + dt
        X = X0 @ R.T + t
        d, j = tree.query(X)
        ok = (d < self.min_dist) & (np.einsum("ij,ij->i", Nm @ R.T, Nn[j]) > self.normal_dot)
        frac = float(ok.mean())
        res = np.einsum("ij,ij->i", X[ok] - Qn[j[ok]], Nn[j[ok]])
        rms = float(np.sqrt(np.mean(res ** 2))) if ok.any() else np.inf
        if frac >= self.min_inliers and rms <= self.max_rms:
            best = EarFit(X[lm], frac * float(np.exp(-rms)), "nonrigid" if K else "rigid", frac, rms, w)
        return best
