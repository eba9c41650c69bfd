"""Mesh repair for raw scans, with before/after defect counts (QA).

The repair steps run on the scan's arrays (``steps.py``: sorts and sparse graph passes, one
copy of the mesh); what this module adds is the order, the parameters in scan terms (mm), the
neck-opening rule and the counting:

1. duplicate vertices (same position, or closer than 0.1 micrometre) merged;
2. degenerate faces (repeated index / zero area) and duplicate faces removed;
3. non-manifold edges and vertices: the faces on them removed (the small hole is closed later);
4. floating components removed: those with a bounding-box diagonal below
   ``min_component_fraction`` of the largest component's;
5. unreferenced vertices removed;
6. small holes closed: boundary loops whose perimeter, measured at a 1 mm scale
   (``hole_outline_mm``: the same at any sampling density), is below ``max_hole_mm``; the longest
   loop (the neck opening of a head scan) always stays open;
7. faces oriented coherently, outward (most normals point away from the centroid).

The scan is read once by ``core.io.load_mesh``; vertex colours and per-wedge texture
coordinates are carried through every step (``steps.ScanArrays``); faces the repair creates get
texture coordinates from their corners (``steps.texture_new_faces``); the texture image itself
(one atlas) travels beside the arrays and is written with the OBJ.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..geometry.topology import vertex_components

log = logging.getLogger("scan3dmm.clean")

DEFECTS = ["duplicate_vertices", "duplicate_faces", "degenerate_faces", "non_manifold_edges",
           "non_manifold_vertices", "unreferenced_vertices", "floating_components", "holes",
           "inconsistent_normals"]


@dataclass
class CleanParams:
    max_hole_mm: float = 60.0            # close boundary loops shorter than this (perimeter)
    min_component_fraction: float = 0.1  # components smaller than this x the largest are junk
    unit: str | None = None              # force a unit (mm, cm, dm, m) instead of detecting it
    multiple_heads: str = "fail"         # several head-sized components: "fail" or keep the "largest" (heads.py)


def _edges(F: np.ndarray) -> np.ndarray:
    """Directed half-edges (3F, 2) in face order."""
    return np.c_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]].reshape(-1, 2)


def _undirected_keys(E: np.ndarray) -> np.ndarray:
    """One int64 key per undirected edge (fast 1-D unique instead of row-wise unique)."""
    lo, hi = np.minimum(E[:, 0], E[:, 1]), np.maximum(E[:, 0], E[:, 1])
    return lo.astype(np.int64) * (int(E.max()) + 1 if len(E) else 1) + hi


def _index_array(F) -> np.ndarray:
    """Face indices without an int64 copy when they fit int32 (half the memory of every edge
    array at 10M faces); keys built from them are int64 (``_undirected_keys``)."""
    F = np.asarray(F)
    if F.dtype.kind not in "iu":
        F = F.astype(np.int64)
    return F


def _unique_rows(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact duplicate rows: ``(first, inverse)`` like ``np.unique(X, axis=0, return_index=True,
    return_inverse=True)`` (groups in lexicographic order, ``first`` the lowest index of each),
    by a stable ``np.lexsort`` of the columns: O(n log n) on one key array per column instead of
    the structured-dtype sort ``np.unique(axis=0)`` does (several times slower at millions of rows)."""
    X = np.ascontiguousarray(X)
    if len(X) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    X = X + 0.0 if X.dtype.kind == "f" else X   # -0.0 and 0.0 are the same position
    order = np.lexsort(X.T[::-1])
    Xs = X[order]
    new = np.ones(len(X), bool)
    new[1:] = (Xs[1:] != Xs[:-1]).any(axis=1)
    inv = np.empty(len(X), np.int64)
    inv[order] = np.cumsum(new) - 1
    return order[new], inv


def component_bounds(label: np.ndarray, X: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-label bounding boxes ``(lo, hi)`` (n, 3) of the points ``X`` (inf/-inf for empty labels),
    by one stable sort and ``np.minimum.reduceat`` (``ufunc.at`` is slow at millions of points)."""
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    if len(label):
        order = np.argsort(label, kind="stable")
        ls = label[order]
        starts = np.r_[0, np.flatnonzero(ls[1:] != ls[:-1]) + 1]
        Xs = X[order]
        lo[ls[starts]] = np.minimum.reduceat(Xs, starts, axis=0)
        hi[ls[starts]] = np.maximum.reduceat(Xs, starts, axis=0)
    return lo, hi


def boundary_loop_stats(V: np.ndarray, F: np.ndarray, topo: dict | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Boundary loops of a (edge-manifold) triangle mesh: the edges with one face, grouped into
    loops as connected components of the boundary-edge graph (``scipy.sparse.csgraph``, no Python
    walk along the loop). Returns ``(edges (B, 2), loop index per edge, perimeter per loop,
    edge count per loop)``; loops of fewer than 3 edges are dropped (as before: not a hole).
    ``topo``: ``edge_topology(F)`` when the caller has it (saves the edge sort)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    F = _index_array(F)
    if len(F) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
    Eo = _edges(F)
    if topo is None:
        _, inv, cnt = np.unique(_undirected_keys(Eo), return_inverse=True, return_counts=True)
    else:
        inv, cnt = topo["inv"], topo["count"]
    bnd = Eo[cnt[inv.ravel()] == 1]
    nv = int(F.max()) + 1
    A = sp.coo_matrix((np.ones(len(bnd), np.int8), (bnd[:, 0], bnd[:, 1])), shape=(nv, nv)).tocsr()
    _, lab = connected_components(A, directed=False)
    _, loop = np.unique(lab[bnd[:, 0]], return_inverse=True)
    loop = loop.ravel()
    nloop = int(loop.max()) + 1 if len(loop) else 0
    length = np.linalg.norm(V[bnd[:, 0]] - V[bnd[:, 1]], axis=1)
    per = np.bincount(loop, weights=length, minlength=nloop)
    n_e = np.bincount(loop, minlength=nloop)
    keep = n_e >= 3
    remap = np.cumsum(keep) - 1
    on = keep[loop]
    return bnd[on], remap[loop[on]], per[keep], n_e[keep]


HOLE_SCALE_MM = 1.0   # boundary detail finer than this is sensor noise, not the hole's size


def hole_outline_mm(V: np.ndarray, bnd: np.ndarray, loop: np.ndarray, per: np.ndarray,
                    scale_mm: float = HOLE_SCALE_MM) -> np.ndarray:
    """Perimeter of each boundary loop measured at a fixed scale: the loop is smoothed along
    itself by ``k`` lazy random-walk steps x <- x/2 + (x_prev + x_next)/4 (a Gaussian of variance
    k h^2 / 2 for edge length h) with k = floor(2 (scale_mm / h)^2), then its length is summed.
    The length along the raw edges grows with the sampling density (the zigzag of sensor noise
    along the edge), so a limit on it would leave holes of a dense scan open that the same scan
    at normal density gets closed; with edges of ``scale_mm`` or longer (a normal-density scan)
    k = 0 and this is the plain edge length. Sparse matrix-vector products over the boundary edges
    only (``scipy.sparse``)."""
    import scipy.sparse as sp

    if len(bnd) == 0:
        return per.astype(float)
    h = float(np.median(np.linalg.norm(V[bnd[:, 0]] - V[bnd[:, 1]], axis=1)))
    k = int(min(200, np.floor(2.0 * (scale_mm / h) ** 2))) if h > 0 else 0
    if k == 0:
        return per.astype(float)
    vid, e = np.unique(bnd.ravel(), return_inverse=True)
    e = e.reshape(-1, 2)
    nb = len(vid)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(nb, nb)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    W = sp.diags(0.5 / np.maximum(deg, 1)) @ A     # half the weight spread over the neighbours
    X = V[vid].astype(float)
    for _ in range(k):
        X = 0.5 * X + W @ X
    length = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    return np.bincount(loop, weights=length, minlength=len(per))


def edge_topology(F: np.ndarray, n_vertices: int) -> dict:
    """Edge-based topology of a face list in one ``np.unique`` of the undirected edge keys
    (``edge_arrays``): ``non_manifold_edges`` (> 2 faces), ``non_manifold_vertices`` (a manifold
    vertex has as many interior edges as faces, or two boundary edges and one interior edge
    fewer than faces), ``conflict_faces`` (faces on an interior edge both faces traverse the same
    way) and the arrays (``inv`` edge id per half-edge, ``count`` faces per edge, unique edges
    ``ue``) the callers reuse (``topology_from``)."""
    F = _index_array(F)
    return topology_from(F, n_vertices, *edge_arrays(F))


def edge_arrays(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The undirected edges of a face list by one sort of their int64 keys: ``(ue, inv, count)``,
    the unique edges (lo, hi) in lexicographic order, the edge id of each half-edge (3 per face,
    in face order: (v0, v1), (v1, v2), (v2, v0)) and the number of faces on each edge. The sort is
    the only O(n log n) part of the topology: after a repair step changes some faces,
    ``edges_keep_faces`` / ``edges_add_faces`` / ``edges_flip_faces`` / ``edges_renumber`` bring
    these arrays up to date in linear passes (gathers, ``np.bincount``) instead of sorting again."""
    F = _index_array(F)
    E = _edges(F)
    base = int(E.max()) + 1 if len(E) else 1
    keys = _undirected_keys(E)
    del E
    ukeys, inv, ecnt = np.unique(keys, return_inverse=True, return_counts=True)
    del keys
    ue = np.empty((len(ukeys), 2), np.int32 if base < 2**31 else np.int64)
    ue[:, 0] = ukeys // base
    ue[:, 1] = ukeys % base
    del ukeys
    return ue, inv.ravel().astype(np.int32 if len(ue) < 2**31 else np.int64), ecnt


def topology_from(F: np.ndarray, n_vertices: int, ue: np.ndarray, inv: np.ndarray, ecnt: np.ndarray) -> dict:
    """The counts and masks of ``edge_topology`` from the edge arrays (``edge_arrays``; edges
    with 0 faces are allowed: left by removed faces until ``edges_renumber`` drops them)."""
    deg_v = np.bincount(F.ravel(), minlength=n_vertices)
    k_int = np.bincount(ue[ecnt == 2].ravel(), minlength=n_vertices)
    k_bnd = np.bincount(ue[ecnt == 1].ravel(), minlength=n_vertices)
    nm_v = (deg_v > 0) & (((k_bnd == 0) & (k_int != deg_v)) | (k_bnd > 2) | ((k_bnd == 2) & (k_int != deg_v - 1)))
    del k_int, k_bnd
    low = np.empty((len(F), 3), bool)                 # half-edges running low -> high
    np.less(F[:, 0], F[:, 1], out=low[:, 0])
    np.less(F[:, 1], F[:, 2], out=low[:, 1])
    np.less(F[:, 2], F[:, 0], out=low[:, 2])
    s = np.bincount(inv[low.ravel()], minlength=len(ecnt))
    del low
    bad_edge = (ecnt == 2) & (s != 1)
    n_bad = int(bad_edge.sum())
    conflict = np.unique(np.flatnonzero(bad_edge[inv]) // 3) if n_bad else np.zeros(0, np.int64)
    return {"non_manifold_edges": int((ecnt > 2).sum()), "non_manifold_vertices": int(nm_v.sum()),
            "inconsistent_normals": n_bad, "conflict_faces": conflict,
            "inv": inv, "count": ecnt, "ue": ue, "deg_v": deg_v, "nm_vertex": nm_v}


def edges_keep_faces(edges: tuple, keep: np.ndarray) -> tuple:
    """``edge_arrays(F[keep])`` from ``edges = edge_arrays(F)`` without a sort: the kept faces'
    half-edges keep their edge ids, the face counts are recounted (``np.bincount``); edges left
    without faces stay (count 0) until ``edges_renumber``."""
    ue, inv, cnt = edges
    inv = inv.reshape(-1, 3)[keep].ravel()
    return ue, inv, np.bincount(inv, minlength=len(cnt))


def edges_renumber(edges: tuple, rank: np.ndarray) -> tuple:
    """The edge arrays after the vertices were renumbered by an order-keeping map ``rank``
    (``ScanArrays.drop_unreferenced``: old id -> new id, increasing on the kept vertices): the
    edges without faces are dropped and the others renamed; a monotone renaming keeps the
    edges' lexicographic order, so ``ue`` stays sorted (``edges_add_faces`` relies on it)."""
    ue, inv, cnt = edges
    live = cnt > 0
    eid = (np.cumsum(live) - 1).astype(inv.dtype)
    return rank[ue[live]].astype(ue.dtype), eid[inv], cnt[live]


def edges_flip_faces(edges: tuple, flip: np.ndarray) -> tuple:
    """The edge arrays after the faces in ``flip`` (mask) were reversed (a, b, c) -> (a, c, b):
    their half-edges (ab, bc, ca) become (ac, cb, ba), the same edges in reverse order."""
    ue, inv, cnt = edges
    inv = inv.reshape(-1, 3).copy()
    inv[flip] = inv[flip][:, ::-1]
    return ue, inv.ravel(), cnt


def edges_add_faces(edges: tuple, F_new: np.ndarray, n_vertices: int) -> tuple:
    """The edge arrays after the faces ``F_new`` were appended (``ue`` sorted: after
    ``edge_arrays`` or ``edges_renumber``, or with only count-0 edges of removed faces since):
    the new half-edges are looked up in the sorted edge keys (``np.searchsorted``), the edges not
    there inserted in order and the old edge ids shifted past them; linear in the mesh."""
    ue, inv, cnt = edges
    n = max(int(n_vertices), 1)
    En = _edges(np.asarray(F_new))
    kn = np.minimum(En[:, 0], En[:, 1]).astype(np.int64) * n + np.maximum(En[:, 0], En[:, 1])
    uk = ue[:, 0].astype(np.int64) * n + ue[:, 1]
    pos = np.searchsorted(uk, kn)
    found = pos < len(uk)
    found[found] = uk[pos[found]] == kn[found]
    missing = np.unique(kn[~found])
    if len(missing):
        at = np.searchsorted(uk, missing)
        uk = np.insert(uk, at, missing)
        shift = np.zeros(len(ue) + 1, np.int64)
        np.add.at(shift, at, 1)
        inv = (inv + np.cumsum(shift)[inv]).astype(inv.dtype)
        ue = np.empty((len(uk), 2), ue.dtype)
        ue[:, 0] = uk // n
        ue[:, 1] = uk % n
        pos = np.searchsorted(uk, kn)
    inv = np.concatenate([inv, pos.astype(inv.dtype)])
    return ue, inv, np.bincount(inv, minlength=len(ue))


def count_defects(V: np.ndarray, F: np.ndarray, min_component_fraction: float = 0.1,
                  max_hole_mm: float | None = None, to_mm: float = 1.0) -> dict:
    """Count each defect class on raw arrays (positions in any unit; ``to_mm`` converts).

    Duplicate vertices share a position exactly; faces are judged on merged positions
    (degenerate: repeated vertex or zero area; duplicate: same vertex set); non-manifold
    edges have more than two faces; a non-manifold vertex's faces do not form one fan;
    floating components have a bounding-box diagonal under ``min_component_fraction`` of the
    largest; holes are boundary loops (``small_holes``: perimeter below ``max_hole_mm`` and
    not the longest loop, which is the neck opening); inconsistent normals count interior
    edges both of whose faces run the same way.

    Every count is a sort (``np.lexsort`` / 1-D ``np.unique`` on int64 keys) or a sparse
    connected-components pass (``scipy.sparse.csgraph``): O(n log n) in the mesh size, no
    Python loop over elements, so a 5M-vertex scan is counted in seconds.
    """
    V = np.asarray(V, float)
    F = _index_array(F)
    out = {}
    first, vinv = _unique_rows(V)
    n = len(first)
    out["duplicate_vertices"] = int(len(V) - n)
    Vm = V[first]
    Fm = (vinv.astype(np.int32) if n < 2**31 else vinv)[F] if len(F) else F   # int32: half the memory
    del vinv
    rep = (Fm[:, 0] == Fm[:, 1]) | (Fm[:, 1] == Fm[:, 2]) | (Fm[:, 0] == Fm[:, 2])
    deg = rep | (_face_areas(V, F) * to_mm**2 < 1e-10)
    del rep
    out["degenerate_faces"] = int(deg.sum())
    good = Fm[~deg]
    del Fm, deg
    first_f = duplicate_face_first(good, n)
    out["duplicate_faces"] = int(len(good) - len(first_f))
    good = good[first_f]
    del first_f
    referenced = np.zeros(len(V), bool)
    referenced[F.ravel()] = True
    out["unreferenced_vertices"] = int((~referenced).sum())
    del referenced
    out.update(topology_counts(Vm, good, edge_topology(good, n), min_component_fraction, max_hole_mm, to_mm))
    return {k: out[k] for k in QA_ORDER if k in out}


QA_ORDER = ["duplicate_vertices", "degenerate_faces", "duplicate_faces", "non_manifold_edges", "non_manifold_vertices",
            "inconsistent_normals", "unreferenced_vertices", "floating_components", "components", "holes",
            "small_holes", "largest_boundary_mm"]


def topology_counts(V: np.ndarray, F: np.ndarray, topo: dict, min_component_fraction: float = 0.1,
                    max_hole_mm: float | None = None, to_mm: float = 1.0,
                    components: tuple[int, np.ndarray] | None = None) -> dict:
    """The defect counts that follow from the edge topology ``topo = edge_topology(F)`` (``F``
    free of repeated-index, zero-area and duplicate faces; ``V`` in file units, ``to_mm``
    converts): non-manifold edges and vertices, inconsistent normals (``count_defects``), the
    components and the floating ones (``vertex_components``; ``components`` when the caller has
    them), the boundary loops on the edge-manifold faces (``holes``, ``small_holes``,
    ``largest_boundary_mm``). No sort: the topology's arrays are reused (the manifold faces'
    edge counts by one ``np.bincount``)."""
    out = {"non_manifold_edges": topo["non_manifold_edges"], "non_manifold_vertices": topo["non_manifold_vertices"],
           "inconsistent_normals": topo["inconsistent_normals"]}
    used = topo["deg_v"] > 0
    if topo["non_manifold_edges"] == 0:
        bnd, loop, per, _ = boundary_loop_stats(V, F, topo)
    else:   # the boundary of the faces on no non-manifold edge: their own edge counts
        ok = (topo["count"][topo["inv"]] <= 2).reshape(-1, 3).all(axis=1)
        inv = topo["inv"].reshape(-1, 3)[ok].ravel()
        bnd, loop, per, _ = boundary_loop_stats(V, F[ok], {"inv": inv, "count": np.bincount(inv, minlength=len(topo["count"]))})
        del ok, inv
    if len(F):
        ncomp, lab = components if components is not None else vertex_components(F, len(V))
        lo, hi = component_bounds(lab[used], V[used], ncomp)
        present = np.isfinite(lo[:, 0])
        diag = np.linalg.norm(hi[present] - lo[present], axis=1)
        out["floating_components"] = int((diag < min_component_fraction * diag.max()).sum())
        out["components"] = int(present.sum())
    else:
        out["floating_components"] = out["components"] = 0
    per = per * to_mm
    out["holes"] = int(len(per))
    if max_hole_mm is not None:
        longest = per.max() if len(per) else 0.0
        size = hole_outline_mm(V * to_mm if to_mm != 1.0 else V, bnd, loop, per)
        out["small_holes"] = int(((size < max_hole_mm) & (per < longest)).sum())
    out["largest_boundary_mm"] = round(float(per.max()), 1) if len(per) else 0.0
    return out


def clean_scan(path: str, params: CleanParams | None = None):
    """Clean one scan file. Returns ``(mesh, info, colour)``: the cleaned mesh in millimetres as
    ``steps.ScanArrays`` (vertex colours, wedge texture coordinates), a dict with unit, scale,
    QA, the colour form (``colour``: texture / vertex / none), ``warnings`` (e.g. a texture file
    that was not found) and ``steps`` (time and memory of each repair step); ``colour["image"]``
    is a textured scan's image (one atlas, see ``core.colour.pack_atlas``), None otherwise.
    ``mesh_of(mesh, colour)`` turns the result into the trimesh mesh ``core.io.save_mesh`` writes.

    The scan is read once, by ``core.io.load_mesh`` (every form: OBJ+MTL with map options and
    several materials, PLY uchar/float colours, glTF textures / COLOR_0), and repaired on its
    arrays (``steps``): one copy of the mesh, no conversion to another library's mesh. A scan
    above the working-copy threshold takes ``large.clean_large_scan`` instead (``clean.cli``).
    """
    params = params or CleanParams()
    mesh, colour, meta = read_scan(path)
    return clean_arrays(mesh, colour, meta, path, params)


def read_scan(path: str):
    """The scan file read once (``core.io.load_mesh``, which validates and names the file) as
    ``steps.ScanArrays``; returns ``(mesh, colour, metadata)``, the read timed as step ``read``."""
    from ..core.io import load_mesh
    from . import steps as S

    timing = S.ScanArrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    with S.step(timing, "read"):
        raw = load_mesh(path)  # validates: names the file and the problem
        mesh, colour = arrays_from(raw)
    mesh.steps = timing.steps
    meta = dict(raw.metadata)
    del raw
    return mesh, colour, meta


def scan_unit(mesh, params: CleanParams, path: str) -> tuple[str, float, float, str | None]:
    """``(unit, to_mm, size in file units, warning or None)``: the forced unit or the detected
    one (``units.detect_unit``), timed as step ``unit``."""
    from . import steps as S
    from .units import FORCED_UNITS, detect_unit, unit_warning

    unit_note = None
    with S.step(mesh, "unit"):
        if params.unit:
            if params.unit not in FORCED_UNITS:
                raise ValueError(f"{path}: unknown unit '{params.unit}' (use one of {', '.join(FORCED_UNITS)})")
            unit, to_mm, size = params.unit, FORCED_UNITS[params.unit], float("nan")
        else:
            unit, to_mm, size = detect_unit(mesh.V, mesh.F)
            unit_note = unit_warning(size, unit)
            if unit_note:
                log.warning("%s: %s", path, unit_note)
    log.info("%s: %d vertices, %d faces, unit %s (size %.3g -> %.0f mm)", path, len(mesh.V), len(mesh.F), unit, size,
             size * to_mm)
    return unit, to_mm, size, unit_note


def clean_arrays(mesh, colour: dict, meta: dict, path: str, params: CleanParams):
    """``clean_scan`` on a scan already read (``read_scan``): unit, the repair (``repair_arrays``)
    and the record; returns ``(mesh, info, colour)``."""
    n_raw = (len(mesh.V), len(mesh.F))
    unit, to_mm, size, unit_note = scan_unit(mesh, params, path)
    if to_mm != 1.0:
        mesh.V *= to_mm
    before, after, head_warning = repair_arrays(mesh, params, path)
    info = scan_info(mesh, colour, meta, params, n_raw, (unit, to_mm, size), before, after,
                     [unit_note, head_warning])
    return mesh, info, colour


def repair_arrays(mesh, params: CleanParams, path: str, cut_filled_duplicates: bool = False
                  ) -> tuple[dict, dict, str | None]:
    """Steps 1-7 of the module docstring on ``mesh`` (``steps.ScanArrays`` in mm, changed in
    place), repeated until nothing is left to repair, then the several-heads policy and the
    outward orientation. Returns ``(qa_before, qa_after, several-heads warning or None)``.
    ``cut_filled_duplicates`` (the decimated working copy, ``large.py``): a filled face that
    repeats a face's vertex set is cut with it (``_filled_duplicates``); off at normal size, whose
    output it would change (2 of 123k vertices on the demo probe, which had no duplicate left)."""
    from ..core.io import MeshError
    from . import steps as S

    repair = True
    before = None
    for it in range(8):  # closing holes can create new small defects: repeat until clean
        if repair:
            counted = _repair_elements(mesh, params, it)
            before = before or counted
            if len(mesh.F) == 0:
                raise MeshError(path, "nothing left after removing defects")
        with S.step(mesh, f"close_holes_{it}"):
            closed = S.close_small_holes(mesh, params.max_hole_mm)
        conflicts = mesh.topology()["conflict_faces"]
        if len(conflicts):
            with S.step(mesh, f"orient_{it}"):
                S.orient_coherently(mesh)
                conflicts = mesh.topology()["conflict_faces"]
        # Faces that still cannot be oriented consistently with their neighbours (a locally
        # non-orientable patch) and zero-area slivers from hole filling are cut out; the hole
        # they leave is closed on the next pass.
        # (only the faces hole filling made can be slivers: the others passed ``remove_bad_faces``
        # and no vertex moves after the merge)
        made = np.flatnonzero(~mesh.born)
        bad = np.union1d(conflicts, made[_face_areas(mesh.V, mesh.F[made]) < S.AREA_EPS_MM2])
        if cut_filled_duplicates:
            bad = np.union1d(bad, _filled_duplicates(mesh.F, made, len(mesh.V)))
        topo = mesh.topology()
        if len(bad) or topo["non_manifold_edges"] or topo["non_manifold_vertices"]:
            keep = np.ones(len(mesh.F), bool)
            keep[bad] = False
            mesh.keep_faces(keep)
            mesh.drop_unreferenced()
            repair = True
            continue
        if not closed:
            break
        # Hole filling (on the loop's own vertices) adds no vertex, component or non-manifold
        # element (just checked): the next pass only looks for holes left open, on these edges.
        repair = False
    del topo, conflicts
    with S.step(mesh, "heads"):
        comps = vertex_components(mesh.F, len(mesh.V))
        head_warning = _several_heads(mesh, path, params.multiple_heads, comps)
        if head_warning:
            comps = None            # faces dropped: the components are counted again
    with S.step(mesh, "outward"):
        if _mostly_inward(mesh.V, mesh.F):
            mesh.flip_faces(np.ones(len(mesh.F), bool))
    with S.step(mesh, "count_after"):
        after = _count_after(mesh, params, comps)
        del comps
    return before, after, head_warning


def scan_info(mesh, colour: dict, meta: dict, params: CleanParams, n_raw: tuple, unit: tuple, before: dict,
              after: dict, notes: list) -> dict:
    """The clean record's metrics (``clean_scan``); a textured scan's new faces get their texture
    coordinates here (``steps.texture_new_faces``)."""
    from . import steps as S

    unit, to_mm, size = unit
    info = {"unit": unit, "to_mm": to_mm, "size_in_file_units": size,
            "raw_to_clean": (np.diag([to_mm, to_mm, to_mm, 1.0])).tolist(),
            "n_vertices_raw": int(n_raw[0]), "n_faces_raw": int(n_raw[1]),
            "n_vertices": int(len(mesh.V)), "n_faces": int(len(mesh.F)),
            "qa_before": before, "qa_after": after,
            "has_color": colour["kind"] == "vertex",
            "has_texture": colour["image"] is not None,
            "colour": colour["kind"] or "none",
            "warnings": list(meta.get("colour_warnings", [])) + [w for w in notes if w]}
    if colour["image"] is not None:
        info["texture_size"] = list(colour["image"].shape[1::-1])
        info["texture_files"] = list(meta.get("texture_files", []))
        info["filled_faces_textured"] = S.texture_new_faces(mesh)
    info["steps"] = mesh.steps
    return info


def merge_and_count_elements(mesh, prefix: str = "") -> dict:
    """The element steps every clean starts with, and their classes of ``qa_before``: vertices at
    the same position merged (``steps.merge_vertices``) and faces with a repeated vertex, zero
    area or another face's vertex set removed (``steps.remove_bad_faces``), timed as steps
    ``{prefix}merge_vertices`` and ``{prefix}bad_faces``. Returns the counts: duplicate vertices
    (the exact ones the merge found), degenerate faces (as ``count_defects`` judges them, on
    exact duplicates), duplicate faces, unreferenced vertices (those of the file's faces)."""
    from . import steps as S

    with S.step(mesh, f"{prefix}merge_vertices"):
        referenced = np.zeros(len(mesh.V), bool)
        referenced[mesh.F.ravel()] = True
        unreferenced = int(len(mesh.V) - np.count_nonzero(referenced))
        del referenced
        S.merge_vertices(mesh, MERGE_TOL_MM)
    with S.step(mesh, f"{prefix}bad_faces"):
        bad = S.remove_bad_faces(mesh)
    found = mesh.found
    return {"duplicate_vertices": found["duplicate_vertices"],
            "degenerate_faces": bad["repeated_vertex"] + bad["zero_area"] - found["tolerance_repeated"]
            + found["tolerance_repeated_zero_area"],
            "duplicate_faces": bad["duplicate"], "unreferenced_vertices": unreferenced}


def _repair_elements(mesh, params: CleanParams, it: int) -> dict | None:
    """Steps 1-5 of the module docstring on the arrays (``steps``), each timed. After the first
    pass (``it`` > 0) the vertices are the merged ones and the faces the repaired ones plus hole
    fillings on their own loop vertices (no new position, no repeated index; slivers and folds
    were cut by the caller), so only steps 3-5 run again.

    The first pass also counts the scan's defects (the record's ``qa_before``, returned; None on
    later passes) from its own steps instead of a separate ``count_defects`` (which repeats the
    vertex sort, the face sort and the edge sort): duplicate vertices are the exact ones
    ``merge_vertices`` found, degenerate and duplicate faces what ``remove_bad_faces`` removed,
    unreferenced vertices those of the file's faces, the rest ``topology_counts`` on the edge
    topology the non-manifold step then starts from (one edge sort for both)."""
    from . import steps as S

    before = None
    if it == 0:
        before = merge_and_count_elements(mesh)
        with S.step(mesh, "count_before"):
            before.update(topology_counts(mesh.V, mesh.F, mesh.topology(), params.min_component_fraction,
                                          params.max_hole_mm))
            before = {k: before[k] for k in QA_ORDER}
    with S.step(mesh, f"non_manifold_{it}"):
        S.remove_non_manifold(mesh)
        mesh.drop_unreferenced()
    with S.step(mesh, f"components_{it}"):
        S.remove_small_components(mesh, params.min_component_fraction)
        mesh.drop_unreferenced()
    return before


def _count_after(mesh, params: CleanParams, components=None) -> dict:
    """``count_defects`` of the cleaned arrays (mm) without its edge sort: the vertex and face
    checks run as there (exact duplicate positions by ``_unique_rows``, repeated-index and
    zero-area faces, duplicate faces by ``duplicate_face_first``); when they find nothing (the
    clean result), the faces are the ones ``mesh.topology()`` describes and the rest comes from
    ``topology_counts`` on it (and the components the several-heads check counted); otherwise
    the full ``count_defects``."""
    V, F = mesh.V, mesh.F
    first, _ = _unique_rows(V)
    dup_v = int(len(V) - len(first))
    del first
    deg = int(((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])).sum()
              + (_face_areas(V, F) < 1e-10).sum())
    dup_f = int(len(F) - len(duplicate_face_first(F, len(V))))
    if dup_v or deg or dup_f:
        return count_defects(V, F, params.min_component_fraction, params.max_hole_mm, 1.0)
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    out = {"duplicate_vertices": 0, "degenerate_faces": 0, "duplicate_faces": 0,
           "unreferenced_vertices": int(len(V) - np.count_nonzero(used))}
    out.update(topology_counts(V, F, mesh.topology(), params.min_component_fraction, params.max_hole_mm,
                               components=components))
    return {k: out[k] for k in QA_ORDER}


def _filled_duplicates(F: np.ndarray, made: np.ndarray, n_vertices: int) -> np.ndarray:
    """Faces (both copies) whose vertex set a face made by hole filling (``made``) repeats: a lone
    triangle's own three boundary edges are a loop below the hole limit, and filling it puts the
    reversed triangle on top (a two-face pillow, left on the 2 M probe's decimated copy as one
    duplicate face and one small hole). Both are cut; the gap left is then closed from its real rim
    on the next pass."""
    if len(made) == 0:
        return np.zeros(0, np.int64)
    srt = np.sort(F, axis=1).astype(np.int64)
    n = max(int(n_vertices), 1)
    _, pair = np.unique(srt[:, 0] * n + srt[:, 1], return_inverse=True)
    key = pair.ravel() * n + srt[:, 2]
    uk, cnt = np.unique(key, return_counts=True)
    rep = uk[cnt > 1]
    rep = rep[np.isin(rep, key[made])]
    return np.flatnonzero(np.isin(key, rep)) if len(rep) else np.zeros(0, np.int64)


def duplicate_face_first(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """Index of the first face of each distinct vertex set (either orientation), ascending: the
    sorted corner triple (a, b, c) as one int64 in two steps ((a, b) pair id, then c; n**3
    overflows int64 at 2 M vertices), two 1-D ``np.unique``."""
    srt = np.sort(F, axis=1).astype(np.int64)
    n = max(int(n_vertices), 1)
    _, pair = np.unique(srt[:, 0] * n + srt[:, 1], return_inverse=True)
    _, first = np.unique(pair.ravel() * n + srt[:, 2], return_index=True)
    return np.sort(first)


MERGE_TOL_MM = 1e-4   # vertices closer than 0.1 micrometre are one point (float noise of exporters)


def _several_heads(mesh, path, policy: str, components=None) -> str | None:
    """Apply the several-heads policy (``heads.py``) to the repaired mesh: raise naming the file,
    or keep the largest head and return the warning for the record (None: one head)."""
    from ..core.io import MeshError
    from .heads import MULTIPLE_HEADS, head_components

    if policy not in MULTIPLE_HEADS:
        raise ValueError(f"multiple_heads must be one of {', '.join(MULTIPLE_HEADS)}, got {policy!r}")
    heads = head_components(mesh.V, mesh.F, components=components)
    if heads.n_heads < 2:
        return None
    what = f"{heads.n_heads} head-sized surfaces in one file ({heads.describe()})"
    if policy == "fail":
        raise MeshError(path, f"{what}; one scan file must hold one head (clean --multiple-heads largest "
                              "keeps the largest)")
    keep = np.zeros(len(mesh.F), bool)
    keep[heads.faces[0]] = True
    mesh.keep_faces(keep)
    mesh.drop_unreferenced()
    msg = f"{what}: kept the largest, dropped {heads.n_heads - 1}"
    log.warning("%s: %s", path, msg)
    return msg


def arrays_from(raw):
    """``steps.ScanArrays`` of a loaded scan (trimesh, as ``core.io.load_mesh`` gives): positions,
    faces, vertex colours (RGBA uint8) or per-wedge texture coordinates. Returns (arrays, colour
    dict with the image, its format, the colour kind and the source texture file)."""
    from ..core import colour as col
    from .steps import ScanArrays

    kind = col.colour_kind(raw)
    vc = W = image = None
    if kind == "vertex":
        vc = np.asarray(raw.visual.vertex_colors, np.uint8)
    elif kind == "texture":
        uv, fuv = col.wedge_uv(raw)
        W = uv[fuv]
        image = col.texture_image(raw)
    mesh = ScanArrays(np.asarray(raw.vertices, float), _index_array(raw.faces), vc=vc, W=W)
    return mesh, {"image": image, "format": raw.metadata.get("texture_format"), "kind": kind,
                  "file": raw.metadata.get("texture_source_file")}


def mesh_of(mesh, colour: dict | None = None):
    """The cleaned arrays as a trimesh mesh with their colour (texture: one image + wedge UVs in
    ``metadata``, as ``core.io.load_mesh`` gives; vertex colours), ready for ``save_mesh``."""
    import trimesh
    from PIL import Image

    V, F = mesh.V, mesh.F.astype(np.int64)
    colour = colour or {"image": None}
    if colour.get("image") is not None and mesh.W is not None:
        uv, inv = np.unique(np.round(mesh.W.reshape(-1, 2), 9), axis=0, return_inverse=True)
        fuv = inv.reshape(-1, 3)
        per_vertex = np.zeros((len(V), 2))
        per_vertex[F.ravel()] = uv[fuv.ravel()]
        tm = trimesh.Trimesh(V, F, process=False, visual=trimesh.visual.TextureVisuals(
            uv=per_vertex, image=Image.fromarray(colour["image"])))
        tm.metadata.update({"uv": uv, "faces_uv": fuv, "texture_format": colour.get("format") or "PNG"})
        if colour.get("file"):
            tm.metadata["texture_source_file"] = colour["file"]
        return tm
    kw = {}
    if colour.get("kind") == "vertex" and mesh.vc is not None:
        kw["vertex_colors"] = mesh.vc
    return trimesh.Trimesh(V, F, process=False, **kw)



FACE_CHUNK = 1 << 20   # faces per block of the per-face geometry (bounded temporaries at 10M faces)


def _face_cross(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(v1 - v0) x (v2 - v0) per face (twice the area-weighted normal), written out per component
    (the same products and differences as ``np.cross``, bit-identical, without its axis shuffling
    and temporaries) and in blocks of ``FACE_CHUNK`` faces: one (F, 3) result, no (F, 3) gathers."""
    out = np.empty((len(F), 3))
    for s in range(0, len(F), FACE_CHUNK):
        f = F[s:s + FACE_CHUNK]
        a = V[f[:, 0]]
        e1 = V[f[:, 1]] - a
        e2 = V[f[:, 2]] - a
        o = out[s:s + FACE_CHUNK]
        o[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
        o[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
        o[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    return out


def _face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangle areas |(v1 - v0) x (v2 - v0)| / 2 (``_face_cross``)."""
    c = _face_cross(V, F)
    return 0.5 * np.sqrt((c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1]) + c[:, 2] * c[:, 2])


def _mostly_inward(V, F) -> bool:
    """Whether the area-weighted normals point towards the centroid on the whole: sum over faces
    of n_f . (centroid_f - c) < 0 (a flux test; in blocks of ``FACE_CHUNK`` faces)."""
    c = V.mean(0)
    total = 0.0
    for s in range(0, len(F), FACE_CHUNK):
        f = F[s:s + FACE_CHUNK]
        fc = (V[f[:, 0]] + V[f[:, 1]] + V[f[:, 2]]) / 3.0
        total += float(np.sum(np.einsum("ij,ij->i", _face_cross(V, f), fc - c)))
    return total < 0
