"""Small mesh geometry shared by stages (numpy in, numpy out)."""
from __future__ import annotations

import numpy as np


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (sum of incident face cross products); an unreferenced
    vertex gets a zero normal."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    nrm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(nrm > 0, nrm, 1.0)


def cluster_decimate(mesh, voxel: float):
    """Vertex clustering (Rossignac & Borrel 1993): vertices merged per ``voxel`` cube at their
    mean, colours averaged, collapsed faces dropped. A render-only copy; a few lines of numpy
    because open3d's ``simplify_vertex_clustering`` takes seconds on a 1M-face scan."""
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
    from .colour import vertex_colours

    col = vertex_colours(mesh)
    if col is not None:
        C = np.stack([np.bincount(inv, col[:, k].astype(float), n) for k in range(3)], axis=1) / cnt[:, None]
        kw["vertex_colors"] = np.c_[np.clip(C, 0, 255), np.full(n, 255)].astype(np.uint8)
    return trimesh.Trimesh(Vn, Fn, process=False, **kw)
