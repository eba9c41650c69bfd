"""Baseline weight transfers the benchmark compares against (section 2.4 / issue 7).

* ``nearest_point_weights``: each target vertex copies the weights of the nearest vertex of
  the similarity-aligned source.
* barycentric without filtering: ``weights.transfer_weights(..., filtering=False)``.
* ``robust_weights_transfer``: Robust Skin Weights Transfer via Weight Inpainting (Abdrashitov
  et al., SIGGRAPH Asia 2023 technical communications). Target vertices whose closest point on
  the source lies within ``distance`` (fraction of the bounding-box diagonal) and whose normals
  agree within ``angle`` degrees copy the barycentric weights there; the others are inpainted by
  minimising trace(W^T Q W) with Q = -L + L M^-1 L (L cotangent, M Voronoi mass matrix) with the
  matched rows fixed (one sparse SPD solve for all joints, ``geometry.solve.spd_solve``). Written here from the paper: no library
  implements it.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .rig import normalize_weights
from ..geometry.closest import closest_points
from ..geometry.solve import spd_solve
from ..geometry.topology import vertex_normals
from .surface import barycentric_matrix, bbox_diagonal, voronoi_areas


def nearest_point_weights(W_src: sp.spmatrix, Vs: np.ndarray, Vt: np.ndarray) -> sp.csr_matrix:
    _, idx = cKDTree(Vs).query(Vt)
    return normalize_weights(sp.csr_matrix(W_src)[idx])


def robust_weights_transfer(W_src: sp.spmatrix, Vs: np.ndarray, Fs: np.ndarray, Vt: np.ndarray, Ft: np.ndarray,
                            distance: float = 0.05, angle: float = 30.0) -> tuple[sp.csr_matrix, dict]:
    import igl

    diag = bbox_diagonal(Vt)
    d, tri, bary, _ = closest_points(Vt, Vs, Fs)
    Ns = vertex_normals(Vs, Fs, weighting="angle")
    ns = np.einsum("nk,nkd->nd", bary, Ns[Fs[tri]])
    ns /= np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-12)
    nt = vertex_normals(Vt, Ft, weighting="angle")
    matched = (d <= distance * diag) & (np.abs((ns * nt).sum(1)) >= np.cos(np.radians(angle)))
    W_match = barycentric_matrix(tri, bary, Fs, len(Vs)) @ sp.csr_matrix(W_src)
    free = np.flatnonzero(~matched)
    fixed = np.flatnonzero(matched)
    Wd = W_match.toarray()
    if len(free):
        x = Vt / diag
        L = igl.cotmatrix(x, Ft)
        Minv = sp.diags(1.0 / np.maximum(voronoi_areas(x, Ft), 1e-12))
        # tiny mass term keeps free parts that touch no matched vertex solvable
        Q = (-L + L @ Minv @ L + 1e-9 * sp.diags(voronoi_areas(x, Ft))).tocsr()
        Qff = Q[free][:, free].tocsc()
        rhs = -(Q[free][:, fixed] @ Wd[fixed])
        Wd[free] = spd_solve(Qff, rhs)        # -L + L M^-1 L + eps M: SPD (cotan stiffness is PSD)
    Wd = np.clip(Wd, 0.0, 1.0)
    Wd[Wd < 1e-6] = 0.0
    return normalize_weights(sp.csr_matrix(Wd)), {"matched_fraction": float(matched.mean())}
