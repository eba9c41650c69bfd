"""Segmentation of a mesh around a region's landmarks (thesis section 3.1.2, steps 1-3).

On each mesh the region's landmarks and their *corresponding positions* (where the current map
sends the other mesh's landmarks) define the segment:

1. grow face rings around every one of these points until its rings hold half plus one of
   them; the segment is the union of the grown sets;
2. flatten that segment, take the 2D convex hull of the points, keep the faces with a vertex
   inside the hull and fill the artificial internal holes (enclosed non-segment faces);
3. grow by twice the largest geodesic distance between a landmark and its corresponding
   position, so the deformation has room to spread.

Geodesic distances here are shortest paths on the edge graph (Dijkstra, scipy): the growth
radius only needs to be conservative, and edge paths never under-estimate.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from ..geometry.topology import boundary_edges, components, edge_graph
from .maps import SurfaceMap

log = logging.getLogger("scan3dmm.mapping")


def face_vertex_incidence(F: np.ndarray, n: int) -> sp.csr_matrix:
    m = len(F)
    return sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), F.ravel())), shape=(m, n))


def grow_ring(FV: sp.csr_matrix, mask: np.ndarray) -> np.ndarray:
    """Add one face ring (faces sharing a vertex with the set)."""
    verts = (FV.T @ mask.astype(float)) > 0
    return (FV @ verts.astype(float)) > 0


def edge_face_adjacency(F: np.ndarray) -> sp.csr_matrix:
    """Faces sharing an edge (symmetric sparse adjacency)."""
    m = len(F)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    f = np.tile(np.arange(m), 3)
    _, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    inv_s, f_s = inv[order], f[order]
    same = inv_s[1:] == inv_s[:-1]
    a, b = f_s[:-1][same], f_s[1:][same]
    A = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(m, m))
    return (A + A.T).tocsr()


def fill_internal_holes(adj: sp.csr_matrix, mask: np.ndarray) -> np.ndarray:
    """Add every non-segment face component except the largest (the outside)."""
    out = ~mask
    if not out.any():
        return mask.copy()
    lab = components(adj, out)
    cnt = np.bincount(lab[out])
    if len(cnt) <= 1:
        return mask.copy()
    return mask | (out & (lab != np.argmax(cnt)))


def largest_component(adj: sp.csr_matrix, mask: np.ndarray) -> np.ndarray:
    if not mask.any():
        return mask.copy()
    lab = components(adj, mask)
    return lab == np.argmax(np.bincount(lab[mask]))


def remove_bowties(F: np.ndarray, FV: sp.csr_matrix, mask: np.ndarray, max_rounds: int = 10) -> np.ndarray:
    """Add the one-ring of vertices where the segment's faces touch only at the vertex (more
    than two boundary edges there): flattening needs a manifold patch."""
    res = mask.copy()
    n = FV.shape[1]
    for _ in range(max_rounds):
        deg = np.bincount(boundary_edges(F[res]).ravel(), minlength=n)   # boundary edges at each vertex
        bad = deg > 2
        if not bad.any():
            break
        res |= (FV @ bad.astype(float)) > 0
    return res


def clean_segment(F, FV, adj, mask):
    mask = largest_component(adj, mask)
    mask = fill_internal_holes(adj, mask)
    return remove_bowties(F, FV, mask)


def point_geodesic(G: sp.csr_matrix, V, F, p: SurfaceMap, q: SurfaceMap) -> np.ndarray:
    """Edge-graph distance between surface points p[i] and q[i] (through their triangles'
    corners)."""
    out = np.empty(len(p))
    P, Q = p.points(V, F), q.points(V, F)
    for i in range(len(p)):
        src = F[p.tri[i]]
        D = dijkstra(G, indices=src, min_only=False)
        dst = F[q.tri[i]]
        # cheapest corner-to-corner path plus the straight pieces inside the end triangles
        off_p = np.linalg.norm(V[src] - P[i], axis=1)
        off_q = np.linalg.norm(V[dst] - Q[i], axis=1)
        tot = off_p[:, None] + D[:, dst] + off_q[None, :]
        out[i] = max(float(tot.min()), float(np.linalg.norm(P[i] - Q[i])))
    return out


@dataclass
class Segment:
    faces: np.ndarray        # face mask on the mesh
    step1: np.ndarray
    step2: np.ndarray
    grow_radius: float       # mm, step 3: twice the largest landmark-to-corresponding distance
    grow_bands: int = 1      # step 3 applied this many times (radius grow_bands * grow_radius)


def segment_region(V: np.ndarray, F: np.ndarray, landmarks: SurfaceMap, corresponding: SurfaceMap,
                   flatten_fn, max_rings: int = 200, grow_bands: int = 1) -> Segment:
    """Steps 1-3 of section 3.1.2 on one mesh. ``flatten_fn(V, F) -> uv`` flattens the step-1
    patch for the convex hull test. ``grow_bands`` > 1 grows step 3 by that many times its
    radius (beyond the thesis, which grows once; kept for the benchmark's diagnosis: a larger
    segment did not free a landmark pinned by a held mesh border, see ``edit.prepare_region``).
    ``Segment.grow_radius`` is the thesis' step-3 radius either way."""
    from matplotlib.path import Path as MPath
    from scipy.spatial import ConvexHull

    V = np.asarray(V, float)
    F = np.asarray(F, np.int64)
    n, m = len(V), len(F)
    FV = face_vertex_incidence(F, n)
    adj = edge_face_adjacency(F)
    pts_tri = np.concatenate([landmarks.tri, corresponding.tri])
    pts_bary = np.concatenate([landmarks.bary, corresponding.bary])
    need = len(pts_tri) // 2 + 1
    # step 1: rings around each point until they hold half plus one of the points
    seg1 = np.zeros(m, bool)
    for t in pts_tri:
        grown = np.zeros(m, bool)
        grown[t] = True
        for _ in range(max_rings):
            if grown[pts_tri].sum() >= need:
                break
            grown = grow_ring(FV, grown)
        seg1 |= grown
    seg1 = clean_segment(F, FV, adj, seg1)
    # step 2: convex hull of the points in the flattened step-1 segment
    fidx = np.flatnonzero(seg1)
    used, Fl = np.unique(F[fidx], return_inverse=True)
    Fl = Fl.reshape(-1, 3)
    uv = flatten_fn(V[used], Fl)
    loc = -np.ones(m, np.int64)
    loc[fidx] = np.arange(len(fidx))
    inside_pts = loc[pts_tri] >= 0
    P2 = np.einsum("ij,ijk->ik", pts_bary[inside_pts], uv[Fl[loc[pts_tri[inside_pts]]]])
    seg2 = seg1.copy()
    if len(P2) >= 3:
        try:
            hull = ConvexHull(P2)
            path = MPath(P2[hull.vertices])
            vin = path.contains_points(uv, radius=1e-9)
            keep = vin[Fl].any(axis=1)
            seg2 = np.zeros(m, bool)
            seg2[fidx[keep]] = True
            seg2[pts_tri] = True
        except Exception as exc:  # noqa: BLE001 - collinear points: the hull is a segment
            log.debug("convex hull failed (%s); keeping step-1 segment", exc)
    seg2 = clean_segment(F, FV, adj, seg2)
    # step 3: grow by twice the largest landmark-to-corresponding geodesic distance
    G = edge_graph(V, F)
    dist = point_geodesic(G, V, F, landmarks, corresponding)
    base = 2.0 * float(dist.max()) if len(dist) else 0.0
    radius = grow_bands * base
    seg3 = seg2.copy()
    if radius > 0:
        src = np.unique(F[seg2])
        D = dijkstra(G, indices=src, min_only=True, limit=radius)
        near = np.isfinite(D)
        seg3 |= near[F].all(axis=1)
    seg3 = clean_segment(F, FV, adj, seg3)
    log.info("segment: step1 %d faces, step2 %d, step3 %d (grow %.2f mm)", seg1.sum(), seg2.sum(), seg3.sum(), radius)
    return Segment(seg3, seg1, seg2, base, grow_bands)


def submesh(V: np.ndarray, F: np.ndarray, face_mask: np.ndarray):
    """(V_sub, F_sub, vertex ids, face ids) of the faces in ``face_mask``."""
    fidx = np.flatnonzero(face_mask)
    vid, Fl = np.unique(F[fidx], return_inverse=True)
    return V[vid], Fl.reshape(-1, 3).astype(np.int64), vid, fidx
