"""The working copy of a large clean scan, and which mesh each later stage reads.

A structured-light or photogrammetry head of 3-10 M vertices samples the surface every
0.1-0.3 mm. The landmark stage (42 renders at 256-512 px, closest points at the 0.5 mm level)
and the wrap (the ICT base head has ~26k vertices; NICP matches within 3 mm) see nothing of
that resolution, but loading, uploading and indexing the full mesh is most of their time and
memory (5 M vertices: 36 s / 3.3 GB landmarks, 27 s / 3.3 GB wrap). So ``clean`` writes, beside
the full-resolution ``clean.ply``, a decimated ``working.ply`` when the scan has more than
``WORKING_MAX_VERTICES`` vertices; the landmark stage reads it (``working_mesh_path``), the wrap
reads the landmark stage's aligned copy of it, and the texture bake reads the full-resolution
clean mesh moved into the base frame (``full_resolution_scan``): the colour keeps every texel
and vertex of the scan. Below the threshold there is no working copy and every stage reads
what it read before (bit-identical results).

Decimation is quadric edge collapse (Garland & Heckbert 1997, "Surface simplification using
quadric error metrics"), Sp. Forstmann's Fast-Quadric-Mesh-Simplification through the
``fast-simplification`` package: seconds at 5 M vertices, where pymeshlab's
``meshing_decimation_quadric_edge_collapse`` measured 466 s at 2 M vertices on this machine
and vertex clustering (``cluster_decimate``, used for renders only) pinches a head scan at every cell a
thin part crosses (756 non-manifold edges and 354 holes at 30 k vertices of a demo head, against
0 and 3 here). The collapse can fold a few faces onto each other: duplicate faces are dropped
and the faces on any non-manifold edge or vertex left removed (``steps.remove_non_manifold``), so the
working copy is edge- and vertex-manifold like the clean mesh, and the pinholes this leaves are
closed by the clean stage's own hole rule (same components and holes as the clean mesh). Vertex colours (a texture is
sampled per vertex first, ``core.colour.vertex_colours``) are taken from the nearest full-resolution
vertex (``scipy.spatial.cKDTree``).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.clean")

WORKING_MAX_VERTICES = 500_000
WORKING_NAME = "working.ply"
PINHOLE_EDGES = 16


def working_copy(mesh, max_vertices: int = WORKING_MAX_VERTICES, max_hole_mm: float = 60.0):
    """A decimated copy of ``mesh`` (trimesh, mm) with about ``max_vertices`` vertices (quadric
    edge collapse, see the module docstring), manifold, with vertex colours; the pinholes that
    removing folded faces opens are closed below ``max_hole_mm`` (the clean stage's limit). Returns
    ``(mesh, info)``; info records the method and the counts."""
    import fast_simplification
    import trimesh
    from scipy.spatial import cKDTree

    from ..core.colour import vertex_colours
    from .steps import ScanArrays, remove_non_manifold

    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces)
    reduction = 1.0 - float(max_vertices) / len(V)
    Vd, Fd = fast_simplification.simplify(V.astype(np.float32), F.astype(np.int32), target_reduction=reduction,
                                          agg=7)
    Vd = np.asarray(Vd, float)
    Fd = np.asarray(Fd, np.int64)
    # folded faces: the same three vertices twice (either orientation): keep the first
    srt = np.sort(Fd, axis=1)
    _, first = np.unique(srt, axis=0, return_index=True)
    n_dup = int(len(Fd) - len(first))
    Fd = Fd[np.sort(first)]
    Fd = Fd[(Fd[:, 0] != Fd[:, 1]) & (Fd[:, 1] != Fd[:, 2]) & (Fd[:, 0] != Fd[:, 2])]
    n_pinched = n_closed = 0
    m = ScanArrays(Vd, Fd)    # one edge sort, kept up to date through the loop (steps.ScanArrays)
    for _ in range(3):   # closing can pinch again: check, until nothing is removed or closed
        removed, _ = remove_non_manifold(m, passes=3)
        n_pinched += removed
        closed = _close_pinholes(m, max_hole_mm)
        n_closed += closed
        if not removed and not closed:
            break
    Vd, Fd = m.V, m.F.astype(np.int64)
    del m
    col = vertex_colours(mesh)
    kw = {}
    if col is not None:
        _, nearest = cKDTree(V).query(Vd, k=1, workers=1)
        kw["vertex_colors"] = np.c_[col[nearest], np.full(len(Vd), 255, np.uint8)]
    out = trimesh.Trimesh(Vd, Fd, process=False, **kw)
    info = {"file": WORKING_NAME, "method": "quadric edge collapse (fast-simplification)",
            "max_vertices": int(max_vertices), "n_vertices": int(len(out.vertices)),
            "n_faces": int(len(out.faces)), "folded_faces_removed": n_dup, "pinched_faces_removed": n_pinched,
            "pinholes_closed": int(n_closed), "n_vertices_full": int(len(V))}
    log.info("working copy: %d -> %d vertices (%d folded and %d pinched faces removed, %d pinholes closed)",
             info["n_vertices_full"], info["n_vertices"], n_dup, n_pinched, n_closed)
    return out, info


def _close_pinholes(m, max_hole_mm: float) -> int:
    """Unreferenced vertices dropped and the small holes the removed folds and pinches left closed
    with the clean stage's own rule (``steps.close_small_holes``: perimeter at a 1 mm scale
    below ``max_hole_mm``, never the longest loop), so the working copy keeps the clean mesh's
    holes and no others. ``m``: ``steps.ScanArrays`` (changed in place). Returns the number of
    holes closed."""
    from .repair import boundary_loop_stats
    from .steps import close_small_holes

    m.drop_unreferenced()
    bnd, _, per, _ = boundary_loop_stats(m.V, m.F, m.topology())
    if len(per) == 0:
        return 0
    # a pinhole spans a few edges: at most PINHOLE_EDGES of the copy's boundary edge length (a
    # hole the clean mesh kept open, >= max_hole_mm at full resolution, is measured shorter on
    # the coarser copy and must stay open)
    h = float(np.median(np.linalg.norm(m.V[bnd[:, 0]] - m.V[bnd[:, 1]], axis=1)))
    return close_small_holes(m, min(max_hole_mm, PINHOLE_EDGES * h))


def working_mesh_path(st, folder: Path) -> Path:
    """The mesh the landmark stage reads from a clean record: the working copy when the clean
    stage wrote one (a scan above ``WORKING_MAX_VERTICES``), else the clean mesh."""
    return Path(folder) / st.outputs.get("working", st.outputs["mesh"])


def full_resolution_scan(scan_path: str | Path):
    """The mesh the texture bake reads for ``scan_path`` (the aligned scan a wrap used): when
    that is the landmark stage's aligned working copy, the full-resolution clean mesh moved by
    the same similarity (clean -> base frame: ``raw_to_base @ inv(raw_to_clean)`` from
    ``landmarks.json``); otherwise ``scan_path`` itself, loaded as before."""
    from ..core.io import load_mesh, read_json
    from ..core.status import read_status

    scan_path = Path(scan_path)
    lm = scan_path.parent / "landmarks.json"
    clean_status = None
    if lm.is_file():
        doc = read_json(lm)
        clean_status = (doc.get("source") or {}).get("clean_status")
    if not clean_status:
        return load_mesh(scan_path)
    if not Path(clean_status).exists():
        log.warning("%s: its clean record %s is not there (moved build?): baking from the aligned scan", scan_path,
                    clean_status)
        return load_mesh(scan_path)
    cst = read_status(clean_status)
    if "working" not in cst.outputs:
        return load_mesh(scan_path)
    full = Path(clean_status)
    full = (full if full.is_dir() else full.parent) / cst.outputs["mesh"]
    M = np.asarray(doc["raw_to_base"], float) @ np.linalg.inv(np.asarray(doc["raw_to_clean"], float))
    mesh = load_mesh(full)
    mesh.apply_transform(M)
    log.info("%s: baking from the full-resolution clean mesh %s (%d vertices)", scan_path, full, len(mesh.vertices))
    return mesh


def cluster_decimate(mesh, voxel: float):
    """Vertex clustering (Rossignac & Borrel 1993): vertices merged per ``voxel`` cube at their
    mean, colours averaged, collapsed faces dropped. A render-only copy (the clean thumbnail, the
    landmark stage's renders; it pinches thin parts, so never a working copy, see the module
    docstring); a few lines of numpy because open3d's ``simplify_vertex_clustering`` takes
    seconds on a 1M-face scan."""
    import trimesh

    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces)
    cell = np.floor((V - V.min(axis=0)) / float(voxel)).astype(np.int64)
    dims = cell.max(axis=0) + 1
    # One int64 per cell, in the lexicographic order of (x, y, z): a 1-D unique is ~10x faster
    # than np.unique(axis=0) and numbers the clusters the same way.
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    n = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=n).astype(float)
    Vn = np.stack([np.bincount(inv, V[:, k], n) for k in range(3)], axis=1) / cnt[:, None]
    Fn = inv[F]
    keep = (Fn[:, 0] != Fn[:, 1]) & (Fn[:, 1] != Fn[:, 2]) & (Fn[:, 0] != Fn[:, 2])
    Fn = Fn[keep]
    if n ** 3 < 2 ** 62:  # same 1-D trick for duplicate faces (lexicographic order kept)
        _, first = np.unique((Fn[:, 0] * n + Fn[:, 1]) * n + Fn[:, 2], return_index=True)
        Fn = Fn[first]
    else:
        Fn = np.unique(Fn, axis=0)
    kw = {}
    from ..core.colour import vertex_colours

    col = vertex_colours(mesh)
    if col is not None:
        C = np.stack([np.bincount(inv, col[:, k].astype(float), n) for k in range(3)], axis=1) / cnt[:, None]
        kw["vertex_colors"] = np.c_[np.clip(C, 0, 255), np.full(n, 255)].astype(np.uint8)
    return trimesh.Trimesh(Vn, Fn, process=False, **kw)
