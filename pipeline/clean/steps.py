"""The repair steps of ``clean`` on numpy arrays, done once on the full-resolution mesh.

Each step is a sort (``np.lexsort`` / 1-D ``np.unique`` on int64 keys) or a sparse graph pass
(``scipy.sparse.csgraph``) over the vertex and face arrays, O(n log n) and no Python loop over
elements, so a 5 M-vertex scan is repaired in seconds and in one copy of the mesh (the
earlier pymeshlab filters held the mesh twice more: in VCG and in the numpy arrays the checks
ran on; 4.8 GB at 5 M vertices). The steps:

1. ``merge_vertices``: vertices at the same position (exactly, or closer than ``merge_tol_mm``:
   float noise of exporters; ``scipy.spatial.cKDTree.query_pairs``) become one, the lowest index
   of the group; vertex order otherwise kept;
2. ``remove_bad_faces``: faces with a repeated vertex, of zero area (< 1e-10 mm^2), or with the
   vertex set of an earlier face (either orientation) removed;
3. ``remove_non_manifold``: every face on an edge with more than two faces, and every face at a
   vertex whose faces do not form one fan (a pinch), removed (not "the best two kept": that
   can keep a fin and drop the surface); repeated while removing them pinches again;
4. ``remove_small_components``: components (``scipy.sparse.csgraph.connected_components`` on
   the vertex graph) with a bounding-box diagonal below ``min_component_fraction`` of the
   largest component's;
5. ``ScanArrays.drop_unreferenced``;
6. ``close_small_holes``: boundary loops below the size limit (``repair.hole_outline_mm``; the
   longest loop, the neck opening, never) triangulated on their own vertices (``fill_loop``);
7. ``orient_coherently``: faces flipped so that every interior edge is run both ways (the
   orientation double cover, ``scipy.sparse.csgraph``), per component the larger class kept.

One edge sort per clean: the faces' edge topology (``repair.edge_topology``: one ``np.unique``
of the undirected edge keys) is computed once, after step 2, and ``ScanArrays`` keeps it up to
date through every later change (faces removed, added, flipped; vertices renumbered) by linear
passes (``np.bincount``, gathers, ``np.searchsorted`` of the few new edges), so steps 3-7, the
defect counts before and after (``repair._repair_elements``, ``repair._count_after``) and every
repeat of the repair loop share it (at 5 M vertices a sort of the 30 M half-edges costs ~6 s,
an update ~1 s).

Hand-written on purpose: pymeshlab's filters do the same per step but need their own copy of
the mesh (a VCG mesh of 5 M vertices ~1.5 GB, and a conversion each way), and trimesh's
``merge_vertices``/``fill_holes`` (triangles and quads only) do not cover the cases.
"""
from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("scan3dmm.clean")

AREA_EPS_MM2 = 1e-10


@dataclass
class ScanArrays:
    """A triangle mesh as arrays, with what cleaning must carry through: ``vc`` vertex colours
    (n, 4) uint8 or None; ``W`` per-wedge texture coordinates (m, 3, 2) or None; ``born`` per face,
    False for faces the repair made (hole filling), which get texture coordinates afterwards;
    ``edges``: the faces' edge arrays (``repair.edge_arrays``) once a step asked for the topology
    (``topology()``), kept up to date by every face and vertex change below without sorting the
    edges again (``repair.edges_keep_faces`` and its siblings); ``found``: counts the steps
    record (the exact duplicate vertices ``merge_vertices`` found)."""
    V: np.ndarray
    F: np.ndarray
    vc: np.ndarray | None = None
    W: np.ndarray | None = None
    born: np.ndarray | None = None
    steps: list = field(default_factory=list)
    edges: tuple | None = None
    found: dict = field(default_factory=dict)
    _topo: dict | None = None

    def __post_init__(self):
        self.V = np.ascontiguousarray(self.V, float)
        self.F = np.ascontiguousarray(self.F, np.int32 if len(self.V) < 2**31 else np.int64)
        if self.born is None:
            self.born = np.ones(len(self.F), bool)

    def topology(self) -> dict:
        """The edge topology of the faces (``repair.edge_topology``): the edges by one sort the
        first time, then kept up to date; the counts derived from them when asked for."""
        from .repair import edge_arrays, topology_from

        if self.edges is None:
            self.edges = edge_arrays(self.F)
            self._topo = None
        if self._topo is None:
            self._topo = topology_from(self.F, len(self.V), *self.edges)
        return self._topo

    def _changed(self, update, *args) -> None:
        self._topo = None
        if self.edges is not None:
            self.edges = update(self.edges, *args)

    def keep_faces(self, keep: np.ndarray) -> int:
        """Keep the faces where ``keep`` (mask); returns how many were removed."""
        from .repair import edges_keep_faces

        n = int(len(self.F) - np.count_nonzero(keep))
        if n:
            self.F = self.F[keep]
            self.born = self.born[keep]
            if self.W is not None:
                self.W = self.W[keep]
            self._changed(edges_keep_faces, keep)
        return n

    def add_faces(self, F_new: np.ndarray) -> None:
        """Append faces made by the repair (``born`` False; wedge UVs NaN until textured)."""
        from .repair import edges_add_faces

        F_new = np.asarray(F_new, self.F.dtype).reshape(-1, 3)
        self.F = np.concatenate([self.F, F_new])
        self.born = np.concatenate([self.born, np.zeros(len(F_new), bool)])
        if self.W is not None:
            self.W = np.concatenate([self.W, np.full((len(F_new), 3, 2), np.nan)])
        self._changed(edges_add_faces, F_new, len(self.V))

    def flip_faces(self, flip: np.ndarray) -> None:
        """Reverse the faces where ``flip`` (mask): (a, b, c) -> (a, c, b)."""
        from .repair import edges_flip_faces

        self.F[flip] = self.F[flip][:, [0, 2, 1]]
        if self.W is not None:
            self.W[flip] = self.W[flip][:, [0, 2, 1]]
        self._changed(edges_flip_faces, flip)

    def remap_vertices(self, new_index: np.ndarray, keep: np.ndarray) -> None:
        """Vertex ``i`` becomes ``new_index[i]``; the kept vertices (mask ``keep``, in order) hold
        the positions and colours. Faces may change (merged vertices): the topology is dropped."""
        self.F = new_index.astype(self.F.dtype)[self.F]
        self.V = self.V[keep]
        if self.vc is not None:
            self.vc = self.vc[keep]
        self.edges = self._topo = None

    def drop_unreferenced(self) -> int:
        """Remove vertices no face uses (order kept); returns how many."""
        from .repair import edges_renumber

        used = np.zeros(len(self.V), bool)
        used[self.F.ravel()] = True
        n = int(len(self.V) - np.count_nonzero(used))
        if n:
            edges = self.edges
            rank = np.cumsum(used) - 1
            self.remap_vertices(rank, used)
            if edges is not None:
                self.edges = edges_renumber(edges, rank)
        return n


@contextmanager
def step(mesh: ScanArrays, name: str):
    """Time (wall, CPU) and memory (resident set at the end, the process's high-water mark) of
    one repair step, logged and kept in ``mesh.steps`` (psutil / ``resource``)."""
    import resource

    import psutil

    proc = psutil.Process()
    t0, c0 = time.perf_counter(), time.process_time()
    yield
    rec = {"step": name, "seconds": round(time.perf_counter() - t0, 2), "cpu_seconds": round(time.process_time() - c0, 2),
           "rss_mb": round(proc.memory_info().rss / 2**20),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
           "n_vertices": int(len(mesh.V)), "n_faces": int(len(mesh.F))}
    mesh.steps.append(rec)
    log.debug("clean step %(step)s: %(seconds).2f s (%(cpu_seconds).2f CPU), RSS %(rss_mb)d MB (peak %(peak_rss_mb)d), "
              "%(n_vertices)d vertices, %(n_faces)d faces", rec)


def merge_vertices(mesh: ScanArrays, tol: float = 1e-4) -> int:
    """Merge vertices at the same position: exact duplicates by one lexicographic sort
    (``repair._unique_rows``), then groups closer than ``tol`` (mm) by ``cKDTree.query_pairs``
    joined with ``connected_components``. Each group becomes its lowest-index vertex (its
    colour kept); the other vertices keep their order. Returns the number merged away.

    ``mesh.found`` records what the QA count of the raw scan (``qa_before``, judged on exact
    duplicates as ``repair.count_defects`` judges them) needs: ``duplicate_vertices`` (exact),
    and the faces that only the ``tol`` merge gives a repeated vertex
    (``tolerance_repeated``, of which ``tolerance_repeated_zero_area`` have zero area at the
    file's positions)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from .repair import _unique_rows

    first, inv = _unique_rows(mesh.V)          # group per vertex, first = lowest index per group
    mesh.found["duplicate_vertices"] = int(len(mesh.V) - len(first))   # exact duplicates (the QA count)
    group = inv
    if tol > 0 and len(first) > 1:
        pairs = cKDTree(mesh.V[first]).query_pairs(tol, output_type="ndarray")
        if len(pairs):
            n = len(first)
            A = sp.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            _, lab = connected_components(A, directed=False)
            lowest = np.full(lab.max() + 1, np.iinfo(np.int64).max)
            np.minimum.at(lowest, lab, first)
            first = lowest
            group = lab[inv]
    mesh.found["tolerance_repeated"] = mesh.found["tolerance_repeated_zero_area"] = 0
    if group is not inv:
        from .repair import _face_areas

        F = mesh.F
        gi, gt = inv[F], group[F]
        extra = np.flatnonzero(((gt[:, 0] == gt[:, 1]) | (gt[:, 1] == gt[:, 2]) | (gt[:, 0] == gt[:, 2]))
                               & ~((gi[:, 0] == gi[:, 1]) | (gi[:, 1] == gi[:, 2]) | (gi[:, 0] == gi[:, 2])))
        del gi, gt
        mesh.found["tolerance_repeated"] = int(len(extra))
        mesh.found["tolerance_repeated_zero_area"] = int((_face_areas(mesh.V, F[extra]) < AREA_EPS_MM2).sum())
    del inv
    keep = np.zeros(len(mesh.V), bool)
    keep[first] = True
    n_merged = int(len(mesh.V) - len(first))
    if n_merged:
        rank = np.cumsum(keep) - 1                 # new index of each kept vertex, order kept
        mesh.remap_vertices(rank[first][group], keep)
    return n_merged


def remove_bad_faces(mesh: ScanArrays) -> dict:
    """Remove faces with a repeated vertex, of zero area (``AREA_EPS_MM2``), and duplicates (the
    same vertex set as an earlier face, either orientation: the first kept)."""
    from .repair import _face_areas, duplicate_face_first

    F = mesh.F
    rep = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    n_rep = mesh.keep_faces(~rep)
    n_zero = mesh.keep_faces(_face_areas(mesh.V, mesh.F) >= AREA_EPS_MM2)
    first = duplicate_face_first(mesh.F, len(mesh.V))
    keep = np.zeros(len(mesh.F), bool)
    keep[first] = True
    n_dup = mesh.keep_faces(keep)
    return {"repeated_vertex": n_rep, "zero_area": n_zero, "duplicate": n_dup}


def remove_non_manifold(mesh: ScanArrays, passes: int = 5) -> tuple[int, dict | None]:
    """Remove the faces on non-manifold edges (> 2 faces) and at non-manifold vertices
    (``mesh.topology()``, ``repair.edge_topology``), repeated while that pinches new vertices
    (at most ``passes``; the topology is updated, not recomputed, after each removal). Returns
    the number of faces removed and the edge topology of the faces left (None if the last pass
    still removed faces)."""
    removed = 0
    for _ in range(passes):
        topo = mesh.topology()
        if not (topo["non_manifold_edges"] or topo["non_manifold_vertices"]):
            return removed, topo
        bad = (topo["count"][topo["inv"]] > 2).reshape(-1, 3).any(axis=1) | topo["nm_vertex"][mesh.F].any(axis=1)
        removed += mesh.keep_faces(~bad)
    topo = mesh.topology()
    return removed, (None if (topo["non_manifold_edges"] or topo["non_manifold_vertices"]) else topo)


def remove_small_components(mesh: ScanArrays, min_component_fraction: float,
                            components: tuple[int, np.ndarray] | None = None) -> int:
    """Remove the components (vertex graph) whose bounding-box diagonal is below
    ``min_component_fraction`` of the largest component's. Returns the number removed.
    ``components``: ``vertex_components(mesh.F, len(mesh.V))`` when the caller has them."""
    from ..geometry.topology import vertex_components
    from .repair import component_bounds

    if len(mesh.F) == 0:
        return 0
    ncomp, lab = components if components is not None else vertex_components(mesh.F, len(mesh.V))
    used = np.zeros(len(mesh.V), bool)
    used[mesh.F.ravel()] = True
    lo, hi = component_bounds(lab[used], mesh.V[used], ncomp)
    present = np.isfinite(lo[:, 0])
    diag = np.where(present, np.linalg.norm(np.where(present[:, None], hi - lo, 0.0), axis=1), 0.0)
    small = present & (diag < min_component_fraction * diag.max())
    if small.any():
        mesh.keep_faces(~small[lab[mesh.F[:, 0]]])
    return int(small.sum())


def ordered_loop(start: int, nxt: dict) -> list[int] | None:
    """Walk boundary half-edges a -> nxt[a] from ``start`` back to it; None when the walk does not
    close (a pinched boundary vertex)."""
    loop = [start]
    v = nxt.get(start)
    while v is not None and v != start and len(loop) <= len(nxt):
        loop.append(v)
        v = nxt.get(v)
    return loop if v == start else None


def fill_loop(p: np.ndarray) -> np.ndarray:
    """Triangles closing the boundary loop ``p`` (vertex ids along the boundary half-edges, so the
    faces beside it run p[k] -> p[k+1]): the polygon q = p reversed (the new faces run each edge
    the other way) is cut into n - 2 triangles by a zigzag strip (q_i, q_i+1, q_j), (q_i, q_j-1, q_j)
    from both ends, which keeps q's orientation and adds no vertex (as ear cutting does; the
    loops filled here are small, near-planar holes, for which the strip gives no folds).
    Hand-written: vectorised per loop, a few lines."""
    q = np.asarray(p)[::-1]
    n = len(q)
    i, j = 0, n - 1
    out = []
    left = True
    while j - i >= 2:
        if left:
            out.append((q[i], q[i + 1], q[j]))
            i += 1
        else:
            out.append((q[i], q[j - 1], q[j]))
            j -= 1
        left = not left
    return np.asarray(out, np.int64).reshape(-1, 3)


def close_small_holes(mesh: ScanArrays, max_hole_mm: float) -> int:
    """Close the boundary loops whose size (``repair.hole_outline_mm``: perimeter at a 1 mm scale)
    is below ``max_hole_mm``, never the longest loop (the neck opening): each is ordered along its
    boundary half-edges and triangulated on its own vertices (``fill_loop``); boundary edges from
    ``mesh.topology()``. Returns the number of loops closed."""
    from .repair import boundary_loop_stats, hole_outline_mm

    bnd, loop, per, _ = boundary_loop_stats(mesh.V, mesh.F, mesh.topology())
    if len(per) < 2:
        return 0
    small = (hole_outline_mm(mesh.V, bnd, loop, per) < max_hole_mm) & (per < per.max())
    if not small.any():
        return 0
    on = small[loop]
    edges, lid = bnd[on], loop[on]
    new, closed = [], 0
    order = np.argsort(lid, kind="stable")
    edges, lid = edges[order], lid[order]
    starts = np.r_[0, np.flatnonzero(lid[1:] != lid[:-1]) + 1, len(lid)]
    for a, b in zip(starts[:-1], starts[1:]):
        e = edges[a:b]
        if len(np.unique(e[:, 0])) != len(e):
            continue                       # a pinched loop: the next pass removes the pinch first
        p = ordered_loop(int(e[0, 0]), dict(zip(e[:, 0].tolist(), e[:, 1].tolist())))
        if p is None or len(p) != len(e):
            continue
        new.append(fill_loop(np.asarray(p)))
        closed += 1
    if new:
        mesh.add_faces(np.concatenate(new))
    return closed


def orient_coherently(mesh: ScanArrays) -> int:
    """Flip faces so that neighbouring faces run their shared edge in opposite directions.

    On the orientation double cover: node (f, s) is face f kept (s = 0) or flipped (s = 1); an
    interior edge whose two faces run it the same way joins (f, s) with (g, 1 - s), otherwise
    (f, s) with (g, s). ``connected_components`` of that graph: a face whose (f, 0) lies in the
    same class as the component's majority keeps its orientation, the others are flipped. A
    non-orientable component (f, 0) ~ (f, 1) is left as is (its conflict faces are then cut by
    the caller). Interior edges from ``mesh.topology()``. Returns the number of faces flipped."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    F = mesh.F
    m = len(F)
    topo = mesh.topology()
    inv, cnt = topo["inv"], topo["count"]
    he = np.flatnonzero(cnt[inv] == 2)                 # half-edges on interior edges
    he = he[np.argsort(inv[he], kind="stable")]
    h1, h2 = he[0::2], he[1::2]                        # the two half-edges of each interior edge
    E = np.c_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]].reshape(-1, 2)
    same = E[h1, 0] == E[h2, 0]                        # both faces run the edge the same way
    f1, f2 = h1 // 3, h2 // 3
    del he, h1, h2, E
    rows = np.r_[f1, f1 + m]
    cols = np.r_[np.where(same, f2 + m, f2), np.where(same, f2, f2 + m)]
    A = sp.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(2 * m, 2 * m))
    _, lab = connected_components(A, directed=False)
    del A, rows, cols
    keep_lab, flip_lab = lab[:m], lab[m:]
    orientable = keep_lab != flip_lab
    # per original component the two classes are {keep_lab, flip_lab}: keep the more frequent
    cls = np.minimum(keep_lab, flip_lab)
    votes = np.bincount(keep_lab, minlength=lab.max() + 1)
    flip = orientable & (votes[keep_lab] < votes[flip_lab])
    tie = orientable & (votes[keep_lab] == votes[flip_lab])
    flip |= tie & (keep_lab != cls)                    # a tie: the class with the lower label stays
    if flip.any():
        mesh.flip_faces(flip)
    return int(flip.sum())


def texture_new_faces(mesh: ScanArrays) -> int:
    """Texture coordinates for the faces the repair made (``born`` False): each corner takes the
    UV its vertex has on an original face; when those three UVs do not form a triangle of the
    scan's usual texel density (UV edge length per mm, the median over the original faces: the
    corners lie in different charts), the whole face takes one corner's UV (a flat colour: a
    filled hole has no photographed colour). Returns the number of new faces."""
    if mesh.W is None:
        return 0
    new = ~mesh.born
    if not new.any():
        return 0
    V, F, W = mesh.V, mesh.F, mesh.W
    old = np.flatnonzero(mesh.born)
    vuv = np.full((len(V), 2), np.nan)
    vuv[F[old].ravel()] = W[old].reshape(-1, 2)
    e3 = np.linalg.norm(V[F[old, 1]] - V[F[old, 0]], axis=1)
    e2 = np.linalg.norm(W[old, 1] - W[old, 0], axis=1)
    ok = e3 > 0
    density = float(np.median(e2[ok] / e3[ok])) if ok.any() else 0.0
    idx = np.flatnonzero(new)
    c = vuv[F[idx]]                                    # (k, 3, 2)
    fin = np.isfinite(c).all(axis=2)
    mean = np.where(fin.any(axis=1)[:, None], np.nanmean(np.where(fin[..., None], c, np.nan), axis=1), 0.5)
    c = np.where(fin[..., None], c, mean[:, None, :])
    d3 = np.linalg.norm(V[F[idx]] - V[F[idx][:, [1, 2, 0]]], axis=2)
    d2 = np.linalg.norm(c - c[:, [1, 2, 0]], axis=2)
    flat = (density > 0) & (d2 > 3.0 * density * d3 + 1e-6).any(axis=1)
    c[flat] = c[flat][:, :1]
    W[idx] = c
    return int(len(idx))
