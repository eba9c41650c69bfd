"""Tangential relaxation of a wrap on the scan surface (issue 12, sliding outside the span).

After non-rigid ICP the wrapped vertices lie on the scan, but where on it is fixed only by
stiffness and landmarks: a vertex can slide along the surface (a reparametrisation the scan does
not see). This step restores a reference's local vertex distribution (the shape prior's fit or
the template) while keeping every matched vertex on the scan: with the uniform graph Laplacian
L = I - D^-1 A and the reference's differential coordinates delta = L V_ref (Sorkine et al.
2004, Laplacian surface editing), each iteration moves vertex i by the tangential part of the
Laplacian mismatch and projects it back onto the scan,

    v_i <- Pi_S( v_i - lambda (I - n_i n_i^T) ((L V)_i - delta_i) ),

Pi_S the closest point on the scan (``ScanSurface``). It is a Jacobi iteration on
||L V - delta||^2 restricted to the tangent planes: it removes local (high-frequency) sliding,
not a global shift, which only landmarks can see. Unmatched vertices (holes, the head beyond a
face scan) stay where NICP put them. Written here: a few lines of sparse algebra on our own
correspondences; no package relaxes a registration on a target surface.

Measured (dev seed 1201, one ICT head per set with smooth bumps, ground-truth landmarks, 20
iterations after the default wrap): face mean 0.930 -> 0.924 mm (expression + bumps) and 0.602 ->
0.597 (neutral + bumps) towards the prior's coordinates, 0.982 towards the template's: the
sliding on those heads is low-frequency (the prior's placement), which a Laplacian relaxation
does not see. Off by default (``Wrapper(relax_iterations=0)``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..geometry.topology import vertex_normals
from ..geometry.topology import vertex_adjacency


def uniform_laplacian(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """L = I - D^-1 A of the mesh graph (rows sum to zero)."""
    A = vertex_adjacency(faces, n_vertices).astype(float)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.identity(n_vertices, format="csr") - sp.diags(1.0 / np.maximum(deg, 1.0)) @ A).tocsr()


def tangential_relax(vertices: np.ndarray, faces: np.ndarray, reference: np.ndarray, surface, valid: np.ndarray,
                     iterations: int = 10, step: float = 0.5, max_distance: float = 3.0) -> np.ndarray:
    """The wrap ``vertices`` relaxed towards the Laplacian coordinates of ``reference`` (same
    topology) along the scan ``surface``; only ``valid`` (matched) vertices move. Returns the new
    vertices."""
    V = np.asarray(vertices, float).copy()
    F = np.asarray(faces, np.int64)
    L = uniform_laplacian(F, len(V))
    delta = L @ np.asarray(reference, float)
    move = np.asarray(valid, bool)
    for _ in range(int(iterations)):
        n = vertex_normals(V, F)
        d = L @ V - delta
        t = d - np.einsum("ij,ij->i", d, n)[:, None] * n
        cand = V - step * t
        pts, ok, _ = surface.match(cand, n, max_distance)
        ok &= move
        V[ok] = pts[ok]
    return V
