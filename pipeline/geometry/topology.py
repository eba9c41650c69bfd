"""Mesh topology and connectivity (numpy / scipy.sparse in and out): vertex adjacency, the
length-weighted edge graph, boundary edges and ordered boundary loops, connected components,
one-ring growth and hop distances, vertex normals (area- or angle-weighted).
The clean stage's incremental edge arrays (sorted once, updated through its repair steps) stay
in ``clean.repair``: they serve that loop only."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def vertex_adjacency(F: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric boolean vertex adjacency (the mesh's edges, the 1-ring), CSR."""
    F = np.asarray(F)
    i = F[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = F[:, [1, 2, 0, 0, 1, 2]].ravel()
    A = sp.csr_matrix((np.ones(len(i), bool), (i, j)), shape=(n_vertices, n_vertices))
    A.sum_duplicates()
    return A


def edge_graph(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Symmetric sparse graph of the mesh edges weighted by their length (graph geodesics)."""
    F = np.asarray(F)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    G = sp.csr_matrix((w, (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
    return G.maximum(G.T).tocsr()


def boundary_edges(F: np.ndarray) -> np.ndarray:
    """(B, 2) boundary edges (used by one triangle), each as (smaller, larger) vertex id, sorted.
    The edges are counted by one 1-D sort of int64 keys ``lo * n + hi`` (the same order as the
    rows' lexicographic one): ``np.unique(axis=0)`` over the (3F, 2) rows sorts structured rows,
    several times slower on a dense scan's tens of millions of half-edges."""
    F = np.asarray(F, np.int64)
    if len(F) == 0:
        return np.zeros((0, 2), np.int64)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    n = int(F.max()) + 1
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    uniq, cnt = np.unique(key, return_counts=True)
    b = uniq[cnt == 1]
    return np.stack([b // n, b % n], axis=1)


def boundary_vertices(F: np.ndarray, n: int) -> np.ndarray:
    """Mask of vertices on a boundary edge (an edge used by one triangle)."""
    mask = np.zeros(n, bool)
    mask[boundary_edges(F).ravel()] = True
    return mask


def boundary_loops(F: np.ndarray, V: np.ndarray | None = None) -> list[np.ndarray]:
    """Ordered boundary loops (vertex ids, along the faces' orientation), outer first: by the
    area the loop spans when the vertex positions ``V`` are given (a mouth slit or a nostril
    rim can have more vertices and a longer perimeter than the segment's cut), else by vertex
    count.

    Traced over boundary half-edges, not vertices: where two holes touch at one vertex
    (a pinched vertex, e.g. two nostril openings), the loop leaving that vertex is the one
    reached by turning around it through the faces of the same gap. Written here: libigl's
    ``boundary_loop`` returns the longest loop only and trimesh's outline does not order
    pinched loops this way."""
    F = np.asarray(F, np.int64)
    # after[(a, b)] = c for each face (a, b, c): the corner that follows the edge a -> b
    after = {}
    for a, b, c in F.tolist():
        after[(a, b)], after[(b, c)], after[(c, a)] = c, a, b
    boundary = [(a, b) for (a, b) in after if (b, a) not in after]

    def next_edge(a, b):
        c = after[(a, b)]                   # edge b -> c in the same face
        while (c, b) in after:              # b -> c is interior: cross it, keep turning around b
            c = after[(c, b)]
        return b, c

    loops, used = [], set()
    for e in boundary:
        if e in used:
            continue
        loop = []
        while e not in used:
            used.add(e)
            loop.append(e[0])
            e = next_edge(*e)
        loops.append(np.array(loop, np.int64))
    if V is not None:
        V = np.asarray(V, float)

        def spanned_area(lp):   # |vector area|: a slit's two lips cancel, the outer cut encloses all
            P = V[lp] - V[lp].mean(axis=0)
            if P.shape[1] == 2:
                return abs(0.5 * float(np.sum(P[:, 0] * np.roll(P[:, 1], -1) - P[:, 1] * np.roll(P[:, 0], -1))))
            return 0.5 * float(np.linalg.norm(np.cross(P, np.roll(P, -1, axis=0)).sum(axis=0)))

        return sorted(loops, key=lambda lp: -spanned_area(lp))
    return sorted(loops, key=len, reverse=True)


def components(adj: sp.spmatrix, sel: np.ndarray | None = None) -> np.ndarray:
    """Connected-component label of every vertex of the graph ``adj`` restricted to the
    selection ``sel`` (mask), -1 outside it (scipy ``connected_components``)."""
    from scipy.sparse.csgraph import connected_components

    n = adj.shape[0]
    idx = np.arange(n) if sel is None else np.flatnonzero(sel)
    adj = sp.csr_matrix(adj)
    _, lab = connected_components(adj[idx][:, idx], directed=False)
    out = np.full(n, -1)
    out[idx] = lab
    return out


def vertex_components(F: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of the vertex graph of the faces (``scipy.sparse.csgraph``, linear
    time): ``(count, label per vertex)``; unreferenced vertices are components of their own.
    Faces joined only through a vertex fall in one component (the same as joined through an edge
    once non-manifold vertices are split or removed). Two edges per face, (v0, v1) and (v1, v2),
    connect its three corners: a third fewer graph entries than all three, the same components
    (scipy numbers them by their lowest vertex, whatever the edges)."""
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(F)
    if F.dtype.kind not in "iu":
        F = F.astype(np.int64)   # int32 faces stay int32 (half the memory at 10 M faces)
    rows = np.concatenate([F[:, 0], F[:, 1]])
    cols = np.concatenate([F[:, 1], F[:, 2]])
    A = sp.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_vertices, n_vertices)).tocsr()
    del rows, cols
    return connected_components(A, directed=False)


def grow(adj: sp.spmatrix, mask: np.ndarray) -> np.ndarray:
    """Vertices in ``mask`` or adjacent to it (one ring of growth)."""
    return mask | (adj @ mask.astype(np.int8) > 0)


def hop_distance(adj: sp.spmatrix, source: np.ndarray, max_hops: int) -> np.ndarray:
    """Graph hops from the ``source`` vertex set (0 on it), -1 beyond ``max_hops``."""
    hops = np.full(adj.shape[0], -1, np.int16)
    cur = source.copy()
    hops[cur] = 0
    for h in range(1, max_hops + 1):
        nxt = grow(adj, cur)
        hops[nxt & ~cur] = h
        cur = nxt
    return hops


def vertex_normals(V: np.ndarray, F: np.ndarray, weighting: str = "area") -> np.ndarray:
    """Unit vertex normals, the one implementation every stage uses; an unreferenced vertex gets a
    zero normal (``area``) or trimesh's default (``angle``).

    ``weighting="area"`` (default): n_i = sum over incident faces of (b - a) x (c - a), i.e. each
    face normal weighted by twice its area (hand-written, numpy: three ``np.add.at``; the wrap,
    face prior, landmarks and export use it). ``weighting="angle"``: each face normal weighted by
    the corner angle at the vertex (Thuermer & Wuethrich 1998; trimesh's ``vertex_normals``), the
    weighting the rig correspondence and the mapping's synthetic cases were measured with (up to
    0.22 apart from ``area`` on a noisy icosphere, so each keeps its own: figures unchanged)."""
    if weighting == "angle":
        import trimesh

        return np.asarray(trimesh.Trimesh(V, F, process=False).vertex_normals, float)
    if weighting != "area":
        raise ValueError(f"vertex_normals: weighting must be 'area' or 'angle', got {weighting!r}")
    v = np.asarray(V, float)
    f = np.asarray(F, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    nrm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(nrm > 0, nrm, 1.0)
