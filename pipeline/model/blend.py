"""Laplacian blending of reconstructed parts into one head (thesis section 4.2, eq. 4.5).

Every part d gives a shape X_d on its region and its cotangent Laplacian L_d (libigl
``cotmatrix`` on X_d). Per vertex the Laplacians and the rotated Laplacian coordinates are
interpolated with the normalised transition weights w_d (beta = 1, 0.75, 0.5, 0.25):

    sum_d w_d L_d x = sum_d w_d R_d L_d X_d      on free vertices,            (eq. 4.5)
    x = X_mask                                   on the fixed vertices (fixed ring and beyond).

The part rotations R_d (parts were rigidly aligned one by one, so their orientations disagree)
are fitted ARAP-style: alternate a sparse solve for x (one scipy ``splu`` factorisation of the
blended system, reused by every iteration) with a weighted Procrustes fit of each part onto
the current x; stop when every ||R_d - R_d_previous||_F < tol (0.01) or after ``max_iter`` (6).
The mask defines the frame (R_mask = I).

Written by hand: the blended system is the thesis's; Laplacians come from libigl, the sparse
LU from scipy, rotations from ``geometry.rigid`` (weighted Kabsch).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..geometry.rigid import rigid_transform
from .parts import MASK, Parts

log = logging.getLogger("scan3dmm.model")


@dataclass
class BlendResult:
    vertices: np.ndarray
    iterations: int
    rotation_change: list = field(default_factory=list)   # max_d ||R_d - R_d_prev||_F per iteration
    converged: bool = False
    rotations: np.ndarray | None = None


class LaplacianBlender:
    """Parameters: ``parts``, ``faces`` (F, 3), ``fill`` (N, 3) vertices used outside a part's
    region (only to keep ``cotmatrix`` finite; rows that matter never touch them), ``tol``,
    ``max_iter``."""

    def __init__(self, parts: Parts, faces: np.ndarray, fill: np.ndarray, tol: float = 0.01, max_iter: int = 6):
        self.parts = parts
        self.faces = np.asarray(faces, np.int64)
        self.fill = np.asarray(fill, np.float64)
        self.tol = tol
        self.max_iter = max_iter
        self.free = np.flatnonzero(~parts.fixed)
        self.fixed = np.flatnonzero(parts.fixed)
        self.regions = [parts.region_index(d) for d in range(parts.n_parts)]

    def operator(self, part_shapes: list[np.ndarray]) -> tuple[list[np.ndarray], list[sp.csr_matrix], sp.csr_matrix]:
        """(X_d the full-size part shapes (``fill`` outside region d), L_d their cotangent
        Laplacians (libigl), the blended operator L_b = sum_d diag(w_d) L_d), eq. 4.5's left side;
        also what the measurement editor linearises (``measure.subspace.linear_blend_basis``)."""
        import igl

        W = self.parts.weight
        X, Ls, Lb = [], [], None
        for d in range(self.parts.n_parts):
            Xd = self.fill.copy()
            Xd[self.regions[d]] = part_shapes[d]
            L = igl.cotmatrix(Xd, self.faces).tocsr()
            Ld = sp.diags(W[d]) @ L
            Lb = Ld if Lb is None else Lb + Ld
            X.append(Xd)
            Ls.append(L)
        return X, Ls, Lb.tocsr()

    def blend(self, part_shapes: list[np.ndarray]) -> BlendResult:
        """Blend part shapes (``part_shapes[d]`` (n_d, 3) on region d) into a head (N, 3)."""
        P = self.parts.n_parts
        W = self.parts.weight
        U, K = self.free, self.fixed
        X, Ls, Lb = self.operator(part_shapes)
        deltas = [L @ Xd for L, Xd in zip(Ls, X)]
        x = X[MASK].copy()
        lu = splu(Lb[U][:, U].tocsc())
        rhs_fixed = Lb[U][:, K] @ x[K]
        R = np.tile(np.eye(3), (P, 1, 1))
        changes, converged, it = [], False, 0
        for it in range(1, self.max_iter + 1):
            target = sum(W[d][U, None] * (deltas[d][U] @ R[d].T) for d in range(P))
            x[U] = lu.solve(np.asfortranarray(target - rhs_fixed))
            R_new = R.copy()
            for d in range(P):
                if d == MASK:
                    continue
                idx = self.regions[d]
                w = W[d][idx]
                R_new[d] = rigid_transform(X[d][idx], x[idx], weights=w)[:3, :3]
            change = float(np.linalg.norm(R_new - R, axis=(1, 2)).max())
            changes.append(change)
            R = R_new
            log.debug("blend: iteration %d, max rotation change %.4f", it, change)
            if change < self.tol:
                converged = True
                break
        if converged:  # the last R fit changed < tol; x solved with the previous R is final
            pass
        return BlendResult(vertices=x, iterations=it, rotation_change=changes, converged=converged, rotations=R)
