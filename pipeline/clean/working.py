"""The working copy of a large scan, and which mesh each later stage reads.

A structured-light or photogrammetry head of 3-10 M vertices samples the surface every
0.1-0.3 mm. The landmark stage (42 renders at 256-512 px, closest points at the 0.5 mm level)
and the wrap (the ICT base head has ~26k vertices; NICP matches within 3 mm) see nothing of
that resolution, but loading, uploading and indexing the full mesh is most of their time and
memory (5 M vertices: 36 s / 3.3 GB landmarks, 27 s / 3.3 GB wrap). So a scan with more than
``WORKING_MAX_VERTICES`` vertices is decimated first and repaired at that resolution
(``large.py``): ``clean`` writes the repaired ``working.ply`` beside the full-resolution
``clean.ply`` (merged, bad faces and floating components removed: the colour source); the
landmark stage reads the working copy (``working_mesh_path``), the wrap reads the landmark
stage's aligned copy of it, and the texture bake reads the full-resolution mesh moved into the
base frame (``full_resolution_scan``): the colour keeps every texel and vertex of the scan.
Below the threshold there is no working copy and every stage reads what it read before
(bit-identical results).

Decimation (``decimate``) is quadric edge collapse (Garland & Heckbert 1997, "Surface
simplification using quadric error metrics"), Sp. Forstmann's Fast-Quadric-Mesh-Simplification
through the ``fast-simplification`` package: seconds at 5 M vertices, where pymeshlab's
``meshing_decimation_quadric_edge_collapse`` measured 466 s at 2 M vertices on this machine
and vertex clustering (``cluster_decimate``, used for renders only) pinches a head scan at every cell a
thin part crosses (756 non-manifold edges and 354 holes at 30 k vertices of a demo head, against
0 and 3 here). The collapse can fold a few faces onto each other: duplicate faces are dropped
here, and the clean stage's repair (``repair.repair_arrays``) then removes whatever else is not
manifold and closes the holes by its 1 mm-scale rule, so the working copy has the components and
holes of the scan cleaned at normal size. Vertex colours (a texture is sampled per vertex first,
``core.colour.vertex_colours``) are taken from the nearest full-resolution vertex
(``scipy.spatial.cKDTree``, ``transfer_vertex_colours``).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.clean")

WORKING_MAX_VERTICES = 500_000
WORKING_NAME = "working.ply"


SLAB_FACES = 2_500_000   # faces per decimation slab: ~0.7 GB of the decimator's structures
SLAB_PASS_FACTOR = 4     # the slabs are decimated to this many times the target, the final pass does the rest


def decimate(V: np.ndarray, F: np.ndarray, max_vertices: int = WORKING_MAX_VERTICES
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """``(V, F)`` decimated to about ``max_vertices`` vertices by quadric edge collapse (see the
    module docstring), faces the collapse folded onto each other (the same three vertices twice,
    either orientation: the first kept) and faces with a repeated vertex dropped. Returns
    ``(vertices float64, faces int64, folded faces dropped)``; the caller repairs the rest
    (``repair.repair_arrays``: non-manifold faces and the pinholes they leave).

    Above ``SLAB_FACES`` faces, when the slabs' pass would at least halve the mesh (to
    ``SLAB_PASS_FACTOR`` x the target: above 4 M vertices at the default 500k), the mesh is
    decimated in slabs first (``_decimate_slabs``): the decimator holds ~290 bytes per face (its
    quadric, face and reference records, ~2.9 GB at 10 M faces), which would be most of a 5 M-vertex
    clean's memory; in slabs it holds one slab's (one pass at 4 M vertices: ~2.3 GB)."""
    import fast_simplification

    Vd, Fd = np.asarray(V, np.float32), np.asarray(F, np.int32)
    if len(Fd) > SLAB_FACES and 2 * SLAB_PASS_FACTOR * int(max_vertices) < len(Vd):
        Vd, Fd = _decimate_slabs(Vd, Fd, SLAB_PASS_FACTOR * int(max_vertices))
    reduction = 1.0 - float(max_vertices) / len(Vd)
    if reduction > 0:
        Vd, Fd = fast_simplification.simplify(Vd, Fd, target_reduction=reduction, agg=7)
    Vd = np.asarray(Vd, float)
    Fd = np.asarray(Fd, np.int64)
    srt = np.sort(Fd, axis=1)
    _, first = np.unique(srt, axis=0, return_index=True)
    n_dup = int(len(Fd) - len(first))
    Fd = Fd[np.sort(first)]
    Fd = Fd[(Fd[:, 0] != Fd[:, 1]) & (Fd[:, 1] != Fd[:, 2]) & (Fd[:, 0] != Fd[:, 2])]
    return Vd, Fd, n_dup


def _decimate_slabs(V: np.ndarray, F: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """A first decimation in slabs to about ``n_vertices`` vertices in all: the faces cut into
    ``ceil(F / SLAB_FACES)`` slabs of equal face count along the longest axis (by face centroid),
    each decimated on its own with its open border kept (``preserve_border``: the vertices on the
    cut and on the scan's holes are never collapsed, so they keep their exact positions), then
    the slabs joined again by merging the vertices at the same position (the cut's vertices, in
    both slabs). The caller's final pass over the joined mesh decimates the borders too.
    Hand-written around the decimator: the package has no memory bound or out-of-core mode."""
    import fast_simplification

    from .repair import _unique_rows

    k = int(np.ceil(len(F) / SLAB_FACES))
    axis = int(np.argmax(np.ptp(V, axis=0)))
    c = V[F[:, 0], axis].astype(float) + V[F[:, 1], axis] + V[F[:, 2], axis]
    cuts = np.quantile(c, np.arange(1, k) / k)
    slab = np.searchsorted(cuts, c)
    del c
    Vs, Fs, base = [], [], 0
    for i in range(k):
        Fi = F[slab == i]
        used, local = np.unique(Fi, return_inverse=True)
        Vi = V[used]
        Fi = local.reshape(-1, 3).astype(np.int32)
        del local, used
        target = max(1.0 - n_vertices * len(Fi) / len(F) / len(Vi), 0.0)
        Vdi, Fdi = fast_simplification.simplify(Vi, Fi, target_reduction=target, agg=7, preserve_border=True)
        del Vi, Fi
        Vs.append(np.asarray(Vdi, np.float32))
        Fs.append(np.asarray(Fdi, np.int64) + base)
        base += len(Vdi)
    del slab
    Vj = np.concatenate(Vs)
    Fj = np.concatenate(Fs)
    first, inv = _unique_rows(Vj)          # the cut's vertices: the same position in both slabs
    Fj = inv[Fj]
    keep = (Fj[:, 0] != Fj[:, 1]) & (Fj[:, 1] != Fj[:, 2]) & (Fj[:, 0] != Fj[:, 2])
    return np.ascontiguousarray(Vj[first]), np.ascontiguousarray(Fj[keep], np.int32)


def transfer_vertex_colours(mesh, colour: dict, points: np.ndarray) -> np.ndarray | None:
    """RGBA vertex colours (n, 4) uint8 at ``points`` (the working copy's vertices) from the
    full-resolution arrays ``mesh`` (``steps.ScanArrays``): the nearest full-resolution vertex's
    colour (``scipy.spatial.cKDTree``); a texture is sampled per vertex first
    (``core.colour.vertex_colours``). None for a scan without colour."""
    from scipy.spatial import cKDTree

    if colour.get("kind") == "vertex" and mesh.vc is not None:
        col = np.asarray(mesh.vc)[:, :3]
    elif colour.get("image") is not None and mesh.W is not None:
        from ..core.colour import vertex_colours
        from .repair import mesh_of

        col = vertex_colours(mesh_of(mesh, colour))
    else:
        return None
    _, nearest = cKDTree(mesh.V).query(points, k=1, workers=1)
    return np.c_[col[nearest], np.full(len(points), 255, np.uint8)].astype(np.uint8)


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
