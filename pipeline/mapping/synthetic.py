"""Ground-truth map-editing cases built from the base head (benchmark, tests, demo example).

Two ICT identities share one topology, so vertex i of one corresponds to vertex i of the
other: the identity map is exact. Mesh B can be remeshed (pymeshlab isotropic remeshing or
quadric decimation) so the topologies differ; its ground-truth maps then come from closest
point projection onto the original same-topology surface. The initial map is corrupted in one
region the way mapping methods drift: a smooth tangential displacement field (Gaussian bump)
slides the images along B, then they are projected back onto B. Its gradient stays below 1,
so the corrupted map is still injective. Landmark pairs sit in that region (ICT landmark
vertices on A, their true images on B).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..geometry.topology import components, vertex_normals
from .maps import CrossMap, LandmarkRegion, SurfaceMap, project_to_surface, vertex_map

REGION_SIGMA_MM = {"nose": 14.0, "mouth": 14.0, "ear": 12.0}


VIEW_DIRECTIONS = np.array([[np.sin(y) * np.cos(p), np.sin(p), np.cos(y) * np.cos(p)]
                            for yaw in (-70, -35, 0, 35, 70)
                            for pitch in ((-30, 0, 30) if yaw in (-35, 0, 35) else (0,))
                            for y, p in [(np.radians(yaw), np.radians(pitch))]])  # 9 views, frontal hemisphere
VISIBILITY_TOL_MM = 2.5   # surface this close in front of a vertex does not hide it (thin rims, slopes)


@lru_cache(maxsize=1)
def visible_face_mask() -> np.ndarray:
    """Base-head vertices of the face region seen from outside: the ICT face group also holds
    the nostril cavities and the inner lips, which fold onto themselves when flattened and are
    not part of a scanned face. A vertex is seen when, for one of 9 pinhole cameras over the
    frontal hemisphere (framed as ``core.render`` frames a sphere), the first surface hit by the
    ray from the camera to it lies less than ``VISIBILITY_TOL_MM`` in front of it.

    Ray casting (open3d's RaycastingScene, Embree) rather than depth renders: the mask decides
    the benchmark meshes, and a GL depth test (rasterisation, depth ties, MSAA, the platform
    picked at import) is not guaranteed to give the same pixels on every run and machine; each
    ray here is an exact, independent float32 query, so the mask is identical across runs."""
    import open3d as o3d

    from ..face.base_model import load_base
    from ..core.render import framing_distance

    base = load_base()
    fm = base.face_mask
    V = base.vertices.astype(float)
    F = base.faces[fm[base.faces].all(axis=1)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    center = V[fm].mean(axis=0)
    radius = float(np.linalg.norm(V[fm] - center, axis=1).max())
    dist = framing_distance(radius, np.deg2rad(30.0))   # core.render's default field of view
    seen = np.zeros(len(V), bool)
    for d in VIEW_DIRECTIONS:
        eye = center + dist * d
        ray = V - eye
        length = np.linalg.norm(ray, axis=1)
        rays = np.c_[np.broadcast_to(eye, V.shape), ray / length[:, None]].astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen |= t_hit >= length - VISIBILITY_TOL_MM
    return seen & fm


def face_region(identity=None, visible_only: bool = True):
    """The base head's face region (vertex group 0), optionally only its outside-visible part
    (largest connected piece, border evened by ``smooth_border``), as (V mm, F, original vertex indices)."""
    from ..face.base_model import load_base

    base = load_base()
    V = base.shape(identity=identity)
    fm = visible_face_mask() if visible_only else base.face_mask
    F = base.faces[fm[base.faces].all(axis=1)]
    if visible_only:  # keep the largest edge-connected piece
        from .segmentation import edge_face_adjacency, largest_component

        F_all = base.faces[base.face_mask[base.faces].all(axis=1)]
        adj = edge_face_adjacency(F_all)
        keep = fm[F_all].all(axis=1)
        keep = largest_component(adj, keep)
        # refill small unseen specks (<= 60 faces: grazing views); cavities stay open
        out = np.flatnonzero(~keep)
        lab = components(adj, ~keep)[out]
        cnt = np.bincount(lab)
        keep[out[cnt[lab] <= 60]] = True
        keep = smooth_border(keep, adj)
        F = F_all[keep]
        fm = np.zeros(len(fm), bool)
        fm[F.ravel()] = True
    idx = -np.ones(len(fm), np.int64)
    idx[fm] = np.arange(int(fm.sum()))
    return V[fm], idx[F].astype(np.int64), np.flatnonzero(fm)


def smooth_border(keep: np.ndarray, adj, max_rounds: int = 10) -> np.ndarray:
    """Even out a face selection's border: add faces with two or more selected edge
    neighbours (notches), then drop selected faces with at most one (spikes), until stable.
    A visibility cut is jagged where it follows a fold (the inner lips); strip-closing such a
    ragged slit for ABF++ (``abf.fill_holes_with_strips``) gave corner targets Newton could not
    reach (mouth seed 0: ABF++ stalled at |grad L| 6.4 on both segments), a scan's rim is
    smooth."""
    for _ in range(max_rounds):
        new = keep | (adj @ keep.astype(float) >= 2)
        new &= adj @ new.astype(float) >= 2
        if np.array_equal(new, keep):
            break
        keep = new
    return keep


def region_landmarks(name: str) -> np.ndarray:
    """Base-head vertex indices of the landmarks of a region (nose, mouth, ear)."""
    from ..face.base_model import load_base

    base = load_base()
    if name == "nose":
        return base.landmarks68[27:36]
    if name == "mouth":
        return base.landmarks68[48:60]
    if name == "ear":
        return base.ear_landmarks[0]
    raise ValueError(f"unknown region '{name}' (expected nose, mouth or ear)")


def remesh(V: np.ndarray, F: np.ndarray, method: str = "isotropic", factor: float = 1.25):
    """A different topology of the same surface (pymeshlab; one OpenMP thread, so the case is
    the same on a loaded machine)."""
    import pymeshlab

    from ..core.threads import one_openmp_thread

    if method not in ("isotropic", "decimate"):
        raise ValueError(f"unknown remesh method '{method}'")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(V, float), np.asarray(F, np.int32)))
    with one_openmp_thread():
        if method == "isotropic":
            e = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).mean()
            ms.meshing_isotropic_explicit_remeshing(iterations=4, targetlen=pymeshlab.PureValue(float(e * factor)))
        else:
            ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(len(F) / factor**2), preserveboundary=True,
                                                        preservetopology=True)
        ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), float), np.asarray(m.face_matrix(), np.int64)


@dataclass
class MapCase:
    name: str
    VA: np.ndarray
    FA: np.ndarray
    VB: np.ndarray
    FB: np.ndarray
    truth: CrossMap
    initial: CrossMap
    regions: list          # [LandmarkRegion]
    corrupted_a: np.ndarray  # mask of A vertices whose image drifted more than 0.1 mm


def drift_map(VA, FA, VB, FB, truth_ab: SurfaceMap, center: np.ndarray, amplitude: float, sigma: float,
              direction: np.ndarray) -> tuple[CrossMap, np.ndarray]:
    """Corrupt a map near ``center`` with a Gaussian tangential slide of ``amplitude`` mm and
    return both directions (B -> A by projecting B onto A's drifted image)."""
    Y = truth_ab.points(VB, FB)
    w = np.exp(-np.sum((VA - center) ** 2, axis=1) / (2 * sigma**2))
    d = direction / np.linalg.norm(direction)
    # slide within each point's tangent plane (a normal component would fold the projection)
    nrm = vertex_normals(VA, FA, weighting="angle")
    d_t = d[None, :] - np.einsum("ij,j->i", nrm, d)[:, None] * nrm
    Yd = Y + amplitude * w[:, None] * d_t
    ab = project_to_surface(Yd, VB, FB)
    Xd = ab.points(VB, FB)                  # A's connectivity laid on B
    ba = project_to_surface(VB, Xd, FA)
    drift = np.linalg.norm(Xd - Y, axis=1)
    return CrossMap(ab, ba), drift > 0.1


def make_case(region: str = "nose", seed: int = 0, remesh_b: str | None = "isotropic", amplitude: float = 3.0,
              sigma: float | None = None, n_modes: int = 20, subdivide: int = 0) -> MapCase:
    """A pair of random ICT identities (A, B), B optionally remeshed, the true cross map, a map
    corrupted around ``region`` and the region's landmark pairs. ``subdivide`` midpoint-splits
    both identities that many times first (4x faces each; same connectivity, so the identity
    map stays exact and the original vertices keep their indices): segments of the thesis'
    sizes (Table 3.1: 11K faces)."""
    import trimesh

    rng = np.random.default_rng(seed)
    wA, wB = rng.standard_normal(n_modes), rng.standard_normal(n_modes)
    VA, FA, keep = face_region(wA)
    VB0, FB0, _ = face_region(wB)
    for _ in range(subdivide):
        VA, FA_new = trimesh.remesh.subdivide(VA, FA)
        VB0, FB0 = trimesh.remesh.subdivide(VB0, FB0)
        FA, FB0 = np.asarray(FA_new, np.int64), np.asarray(FB0, np.int64)
    if remesh_b:
        VB, FB = remesh(VB0, FB0, remesh_b)
        ab_true = project_to_surface(VB0, VB, FB)
        ba0 = project_to_surface(VB, VB0, FB0)  # same topology as A: reuse (tri, bary)
        truth = CrossMap(ab_true, ba0)
    else:
        VB, FB = VB0, FB0
        truth = CrossMap(vertex_map(np.arange(len(VA)), FB), vertex_map(np.arange(len(VB)), FA))
    pos = {v: i for i, v in enumerate(keep)}
    lm = np.array([pos[int(v)] for v in region_landmarks(region) if int(v) in pos])  # hidden ones dropped
    if len(lm) < 3:
        raise ValueError(f"region '{region}': fewer than 3 landmarks on the visible face region")
    center = VA[lm[np.argmin(np.linalg.norm(VA[lm] - VA[lm].mean(axis=0), axis=1))]]  # a landmark at the middle
    # drift direction: tangent to A near the centre (PCA of the neighbourhood's normal plane)
    near = np.linalg.norm(VA - center, axis=1) < 15.0
    _, _, vt = np.linalg.svd(VA[near] - VA[near].mean(0), full_matrices=False)
    direction = vt[0] * np.cos(seed) + vt[1] * np.sin(seed)
    sg = sigma or REGION_SIGMA_MM.get(region, 9.0)
    initial, corrupted = drift_map(VA, FA, VB, FB, truth.ab, center, amplitude, sg, direction)
    on_a = vertex_map(lm, FA)
    on_b = SurfaceMap(truth.ab.tri[lm], truth.ab.bary[lm])
    return MapCase(f"{region}-s{seed}-{remesh_b or 'same'}" + (f"-sub{subdivide}" if subdivide else ""), VA, FA, VB, FB, truth, initial,
                   [LandmarkRegion(region, on_a, on_b)], corrupted)


def disk_mesh(h: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """A 2D unit disk triangulated (Delaunay) from concentric rings spaced ``h``, faces oriented
    counter-clockwise: the planar case where LSCM with hard constraints flips triangles."""
    from scipy.spatial import Delaunay

    pts = [[0.0, 0.0]]
    for r in np.arange(h, 1.0 + 1e-9, h):
        k = int(2 * np.pi * r / h)
        a = np.linspace(0, 2 * np.pi, k, endpoint=False) + r
        pts += list(np.c_[r * np.cos(a), r * np.sin(a)])
    P = np.array(pts)
    F = Delaunay(P).simplices.astype(np.int64)
    a = (P[F[:, 1], 0] - P[F[:, 0], 0]) * (P[F[:, 2], 1] - P[F[:, 0], 1]) - (P[F[:, 1], 1] - P[F[:, 0], 1]) * (P[F[:, 2], 0] - P[F[:, 0], 0])
    F[a < 0] = F[a < 0][:, [0, 2, 1]]
    return P, F
