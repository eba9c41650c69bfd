"""Synthetic raw head scans as a scanner would deliver them, with exact ground truth.

A scan is an ICT-FaceKit identity (random N(0,1) identity weights, a group offset on the
first modes so the two ``sex`` groups differ in distribution), optionally with the mouth
slightly open (``jawOpen``), coloured (skin, brows, lips, lash lines, sclera/iris/pupil,
teeth), densely sampled with sensor noise along the normal (of the eyeballs and teeth only what
a frontal scanner sees between the lids and lips), with holes where scanners lose data
(nostrils, under the chin, behind the ears, random occlusions), turned into a new surface unrelated to the base
topology by screened Poisson reconstruction (open3d, density-trimmed), polluted with junk
(floating fragments, duplicated vertices, non-manifold fins, degenerate faces), then posed
with a random rotation/translation and written in mm, cm or m.

Ground truth, in the scan's own coordinates and units: the same head in base topology (and its
closed-mouth version), the 68 iBUG and the ear landmark positions, the identity weights and
the similarity ``scan_from_base``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import trimesh

from ..face.base_model import BaseHead, load_base, load_demo_extras

log = logging.getLogger("scan3dmm.data")

UNITS = {"mm": 1.0, "cm": 0.1, "m": 0.001}  # scale from mm to the unit
GROUPS = ("female", "male")


@dataclass
class SynthConfig:
    n_points: int = 160_000          # dense sample before Poisson
    poisson_depth: int = 8
    noise_mm: tuple = (0.08, 0.25)    # per-scan sensor noise sigma range (along the normal)
    open_mouth_fraction: float = 1 / 3
    jaw_open_range: tuple = (0.15, 0.35)
    group_offset: float = 0.8         # mean shift of identity modes 0..3 between groups (N(0,1) units)
    density_quantile: float = 0.03    # Poisson vertices with density below this quantile are trimmed
    junk: bool = True
    units: tuple = ("mm", "cm", "m")
    val_fraction: float = 0.2


@dataclass
class SynthScan:
    scan_id: str
    mesh: trimesh.Trimesh                 # raw scan in its own units and pose, vertex colours
    group: str
    split: str
    unit: str
    ground_truth: dict = field(default_factory=dict)
    injected: dict = field(default_factory=dict)  # counts of the junk classes added


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _inside_polygon_2d(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MplPath

    return MplPath(poly).contains_points(points)


def paint_head(base: BaseHead, V: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-vertex RGB (uint8) for the base head: skin with some variation, darker brows,
    red lips, lash lines at the lid margins; the regions come from the head's own 68 landmarks
    (frontal x-y projection)."""
    skin = np.array([rng.uniform(150, 235), rng.uniform(110, 180), rng.uniform(85, 150)])
    col = np.tile(skin, (len(V), 1))
    col *= rng.uniform(0.94, 1.06, size=(len(V), 1))  # mottling
    L = V[base.landmarks68]
    front = (base.vertex_group == 0) & (V[:, 2] > L[:, 2].min() - 25.0)
    xy = V[:, :2]
    # Lips: inside the outer lip contour.
    lips = front & _inside_polygon_2d(xy, L[48:60, :2])
    col[lips] = skin * np.array([0.85, 0.55, 0.55])
    # Brows: a band from the brow landmarks up by ~5 mm, down by ~2 mm.
    for sl in (slice(17, 22), slice(22, 27)):
        b = L[sl, :2]
        poly = np.r_[b + [0, 5.0], b[::-1] - [0, 2.5]]
        brow = front & _inside_polygon_2d(xy, poly)
        col[brow] = skin * rng.uniform(0.25, 0.45)
    # Lash lines: dark along the upper lid margin, a faint shade along the lower one (what a
    # photo texture shows at the lid margins and what landmark annotators follow).
    for upper, lower in (([36, 37, 38, 39], [39, 40, 41, 36]), ([42, 43, 44, 45], [45, 46, 47, 42])):
        near = front & (V[:, 2] > L[upper + lower, 2].min() - 6.0)
        d_up = _distance_to_polyline_2d(xy, L[upper, :2])
        d_lo = _distance_to_polyline_2d(xy, L[lower, :2])
        col[near & (d_lo < 0.7)] *= 0.7
        col[near & (d_up < 1.0)] = [45.0, 35.0, 30.0]
    return np.clip(col, 0, 255).astype(np.uint8)


def _distance_to_polyline_2d(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of 2D points to an open polyline (min over its segments)."""
    best = np.full(len(points), np.inf)
    for a, b in zip(poly[:-1], poly[1:]):
        ab = b - a
        t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * ab), axis=1))
    return best


# Typical adult eye: visible iris ~12 mm and pupil ~4 mm across, measured along
# the fitted eyeball sphere from the gaze axis.
IRIS_RADIUS_MM, PUPIL_RADIUS_MM, LIMBUS_MM = 6.0, 2.0, 0.8


def _fit_sphere(X: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points: |x|^2 = 2 c.x + (r^2 - |c|^2), linear in c."""
    A = np.c_[2.0 * X, np.ones(len(X))]
    sol = np.linalg.lstsq(A, np.einsum("ij,ij->i", X, X), rcond=None)[0]
    c = sol[:3]
    return c, float(np.sqrt(sol[3] + c @ c))


def paint_eyes(EV: np.ndarray, part: np.ndarray, iris_rgb: np.ndarray) -> np.ndarray:
    """Per-vertex RGB of the demo extras (eyeballs part 0, teeth part 1).

    Each eyeball is coloured by the angle of a vertex about the eyeball's centre from the gaze
    axis (+z of the base frame): pupil, iris, a darker limbal ring, then sclera. ICT's eyeball is
    two nested shells (sclera and an "iris" shell textured in upstream renders); a scanner sees
    the front of both, so both get the same angular pattern. (Colouring the whole inner shell by
    its material, as before, left the front white: renders showed eyes without irises.)"""
    col = np.where(part[:, None] == 0, [235.0, 235.0, 230.0], [225.0, 215.0, 190.0])
    for side in (EV[:, 0] > 0, EV[:, 0] <= 0):
        m = side & (part == 0)
        if m.sum() < 10:
            continue
        c, r = _fit_sphere(EV[m])
        d = EV[m] - c
        cos = d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        # distance from the gaze axis along the sphere (mm), front hemisphere only
        s = np.where(cos > 0, r * np.arccos(np.clip(cos, -1.0, 1.0)), np.inf)
        c_m = col[m]
        c_m[s < IRIS_RADIUS_MM + LIMBUS_MM] = 0.6 * iris_rgb
        c_m[s < IRIS_RADIUS_MM] = iris_rgb
        c_m[s < PUPIL_RADIUS_MM] = [15.0, 12.0, 12.0]
        col[m] = c_m
    return col


SCANNER_YAWS_DEG = (-30.0, 0.0, 30.0)  # viewing directions of the simulated scanner heads


def seen_from_front(occluder: trimesh.Trimesh, points: np.ndarray, eps: float = 0.05) -> np.ndarray:
    """True for points a frontal scanner sees: the ray towards one of its heads
    (``SCANNER_YAWS_DEG`` about +y from +z) leaves without hitting ``occluder`` (open3d's
    RaycastingScene, as the rest of the project casts rays: trimesh's pure-numpy ray test was
    ~100x slower here without Embree, with the same result on the demo heads)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(occluder.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(occluder.faces, np.uint32)))
    seen = np.zeros(len(points), bool)
    for yaw in np.radians(SCANNER_YAWS_DEG):
        d = np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        rays = np.c_[points + eps * d, np.tile(d, (len(points), 1))].astype(np.float32)
        seen |= ~scene.test_occlusions(o3d.core.Tensor(rays)).numpy().astype(bool)
    return seen


def _sample(mesh: trimesh.Trimesh, colors: np.ndarray, n: int, rng: np.random.Generator):
    pts, fi = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[fi], pts)
    c = np.einsum("nk,nkc->nc", bary, colors[mesh.faces[fi]].astype(float))
    return pts, mesh.face_normals[fi], c


def _hole_mask(base: BaseHead, V: np.ndarray, pts: np.ndarray, nrm: np.ndarray, rng) -> np.ndarray:
    """True for sample points a scanner would miss."""
    L = V[base.landmarks68]
    drop = np.zeros(len(pts), bool)
    # Nostrils: downward-facing points near the nose base sides.
    for k in (31, 35):
        c = 0.5 * (L[k] + L[33]) + [0, 2.0, -4.0]
        drop |= (np.linalg.norm(pts - c, axis=1) < 7.0) & (nrm[:, 1] < -0.2)
    # Under the chin: surface facing down below the jaw.
    chin = L[8]
    under = (pts[:, 1] < chin[1] + 5.0) & (nrm[:, 1] < -0.45) & (pts[:, 2] > chin[2] - 90.0)
    drop |= under & (rng.random() < 0.9)
    # Behind the ears: around the back attachment of each ear.
    for side, sign in ((0, -1.0), (1, 1.0)):
        # The sulcus between the back of the helix and the skull: medial of postaurale.
        post = V[base.ear_landmarks[side, 3]] - [sign * 12.0, 0.0, 0.0]
        drop |= (np.linalg.norm(pts - post, axis=1) < 9.0) & (nrm[:, 2] < 0.3)
    # Random occlusions (hair, hands, props) away from the inner face.
    face_c = L[27:48].mean(0)
    for _ in range(int(rng.integers(1, 4))):
        c = pts[rng.integers(len(pts))]
        if np.linalg.norm(c - face_c) < 80.0:
            continue
        drop |= np.linalg.norm(pts - c, axis=1) < rng.uniform(10.0, 25.0)
    return drop


def poisson_surface(pts, nrm, col, depth: int, density_quantile: float) -> trimesh.Trimesh:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    pc.colors = o3d.utility.Vector3dVector(np.clip(col / 255.0, 0, 1))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, n_threads=1)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    mesh.remove_unreferenced_vertices()
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    C = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8)
    return trimesh.Trimesh(V, F, vertex_colors=np.c_[C, np.full(len(C), 255, np.uint8)], process=False)


def _trim_far_from_data(mesh: trimesh.Trimesh, pts: np.ndarray, max_dist: float) -> trimesh.Trimesh:
    """Drop Poisson faces invented far from any sample (Poisson closes open boundaries): the faces
    whose three vertices all lie within ``max_dist`` of a sample are kept, with the vertices they
    use (in their order) and those vertices' colours.

    The same arrays as ``mesh.submesh([kept], append=True, repair=False)`` (tested), without what
    it also builds and the generator drops (face normals, face colours from the vertex colours,
    copied metadata): ~1 s CPU of a demo scan. The k-d tree query stops at ``max_dist``
    (``distance_upper_bound``): only whether a sample is that near matters."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pts).query(mesh.vertices, k=1, distance_upper_bound=max_dist)
    keep_v = d < max_dist
    F = np.asarray(mesh.faces)
    kept = F[keep_v[F].all(axis=1)]
    used = np.unique(kept.reshape(-1))
    remap = np.arange(len(mesh.vertices))
    remap[used] = np.arange(len(used))
    return trimesh.Trimesh(np.asarray(mesh.vertices)[used], remap[kept],
                           vertex_colors=np.asarray(mesh.visual.vertex_colors)[used], process=False)


def add_junk(mesh: trimesh.Trimesh, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """Scanner/export junk: floating fragments, duplicated vertices, non-manifold fins, degenerate
    faces. Returns the polluted mesh and the count of each class added."""
    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    C = np.asarray(mesh.visual.vertex_colors)
    ext = np.ptp(V, axis=0).max()
    counts = {}
    # Floating fragments: small blobs (dust, hair strands, scanner mount) near the head.
    frags = int(rng.integers(2, 6))
    newV, newF, newC = [V], [F], [C]
    nv = len(V)
    for _ in range(frags):
        blob = trimesh.creation.icosphere(subdivisions=1, radius=rng.uniform(1.0, 4.0))
        off = V.mean(0) + rng.normal(size=3) * ext * 0.6
        newV.append(blob.vertices + off)
        newF.append(blob.faces + nv)
        newC.append(np.tile(C[rng.integers(len(C))], (len(blob.vertices), 1)))
        nv += len(blob.vertices)
    counts["floating_components"] = frags
    V, F, C = np.vstack(newV), np.vstack(newF), np.vstack(newC)
    # Duplicated vertices: copies of a patch of vertices, some faces re-pointed to the copies.
    k = int(rng.integers(200, 800))
    src = rng.choice(len(mesh.vertices), size=k, replace=False)
    dup_idx = np.arange(len(V), len(V) + k)
    V = np.vstack([V, V[src]])
    C = np.vstack([C, C[src]])
    remap = dict(zip(src.tolist(), dup_idx.tolist()))
    face_pick = rng.choice(len(mesh.faces), size=k, replace=False)
    for fi in face_pick:
        F[fi] = [remap.get(int(v), int(v)) for v in F[fi]]
    counts["duplicate_vertices"] = k
    # Non-manifold edges: fins, extra triangles on existing edges (3+ faces per edge).
    nfin = int(rng.integers(20, 60))
    fins_src = rng.choice(len(mesh.faces), size=nfin, replace=False)
    fin_faces, fin_v = [], []
    for j, fi in enumerate(fins_src):
        a, b, c = F[fi]
        apex = (V[a] + V[b]) / 2 + rng.normal(size=3) * 2.0
        fin_v.append(apex)
        fin_faces.append([a, b, len(V) + j])
    V = np.vstack([V, fin_v])
    C = np.vstack([C, np.tile(C[0], (nfin, 1))])
    F = np.vstack([F, fin_faces])
    counts["non_manifold_edges"] = nfin
    # Degenerate faces: repeated indices and collinear (zero-area) triangles.
    ndeg = int(rng.integers(30, 100))
    deg = []
    for _ in range(ndeg):
        a, b = rng.choice(len(mesh.vertices), size=2, replace=False)
        deg.append([a, a, b])
    F = np.vstack([F, deg])
    counts["degenerate_faces"] = ndeg
    out = trimesh.Trimesh(V, F, vertex_colors=C, process=False, validate=False)
    return out, counts


def eye_hole_mask(points: np.ndarray, landmarks68: np.ndarray, side: str, radius_mm: float) -> np.ndarray:
    """True for points within ``radius_mm`` (3D, base frame) of the centre of one eye's six iBUG
    landmarks (``side`` "right" = the subject's right eye, iBUG 36-41; "left" = 42-47): the hole
    a scanner leaves across a specular eye or a pair of glasses."""
    sl = {"right": slice(36, 42), "left": slice(42, 48)}[side]
    return np.linalg.norm(points - landmarks68[sl].mean(0), axis=1) < radius_mm


def make_scan(index: int, seed: int = 0, n_scans: int = 40, cfg: SynthConfig | None = None,
              base: BaseHead | None = None, expression: dict | None = None, eye_hole: str | None = None,
              eye_hole_radius_mm: float = 18.0) -> SynthScan:
    """Deterministic synthetic raw scan number ``index`` of a dataset with ``seed``.

    Options (the defaults give the demo scans, bit-identical): ``expression`` ({ICT expression
    name: weight}) replaces the random ``jawOpen`` draw (the draw is still made, so the rest of
    the scan uses the same random numbers); the eyeballs and teeth follow the same weights.
    ``eye_hole`` ("left"/"right") removes every sample within ``eye_hole_radius_mm`` of that
    eye's centre (``eye_hole_mask``). With either option the ground truth also holds
    ``expression_names``/``expression_weights`` and ``eye_hole``/``eye_hole_radius_mm``."""
    cfg = cfg or SynthConfig()
    base = base or load_base()
    extras = load_demo_extras()
    rng = np.random.default_rng([seed, index])
    scan_id = f"s{index:03d}"
    group = GROUPS[index % 2]
    # Deterministic split: every 1/val_fraction-th scan of each group is validation.
    every = max(2, int(round(1 / cfg.val_fraction))) if cfg.val_fraction > 0 else 0
    split = "val" if every and (index // 2) % every == every - 1 else "train"
    K = base.identity.shape[0]
    w = rng.normal(size=K)
    w[:4] += (1 if group == "male" else -1) * cfg.group_offset
    jaw = float(rng.uniform(*cfg.jaw_open_range)) if rng.random() < cfg.open_mouth_fraction else 0.0
    expr = {"jawOpen": jaw} if jaw > 0 else {}
    if expression is not None:
        expr = {k: float(v) for k, v in expression.items() if float(v) != 0.0}
        jaw = float(expr.get("jawOpen", 0.0))
    V = base.shape(w, expr)
    V_closed = base.shape(w)
    # Extras (eyeballs, front teeth) follow the same identity and expression.
    EV = extras["vertices"].astype(float) + np.tensordot(w, extras["identity"][:K], axes=1)
    if expression is not None:
        # The extras carry only the first expression shapes (jawOpen, mouthClose): eyeballs and
        # teeth do not move with the other, skin-only shapes.
        for name, wt in expr.items():
            k = list(base.expression_names).index(name)
            if k < len(extras["expression"]):
                EV += wt * extras["expression"][k]
    elif jaw > 0:
        EV += jaw * extras["expression"][list(base.expression_names).index("jawOpen")]
    iris_rgb = rng.uniform(30, 110) * np.array([1.0, 0.8, 0.6])  # brown to hazel
    ecol = paint_eyes(EV, extras["part"], iris_rgb)
    col = paint_head(base, V, rng).astype(float)
    head = trimesh.Trimesh(V, base.faces, process=False)
    eyes_teeth = trimesh.Trimesh(EV, extras["faces"], process=False)
    n_head = int(cfg.n_points * 0.9)
    p1, n1, c1 = _sample(head, col, n_head, rng)
    p2, n2, c2 = _sample(eyes_teeth, ecol, cfg.n_points - n_head, rng)
    # Only what a frontal scanner sees of the eyeballs/teeth reaches it: front-facing and not
    # hidden behind the lids or lips (the eyeball behind the lids used to leak into the surface,
    # white, around the eye opening).
    vis = n2[:, 2] > 0.2
    vis[vis] = seen_from_front(head, p2[vis])
    pts, nrm, c = np.r_[p1, p2[vis]], np.r_[n1, n2[vis]], np.r_[c1, c2[vis]]
    drop = _hole_mask(base, V, pts, nrm, rng)
    if eye_hole is not None:
        drop |= eye_hole_mask(pts, V[base.landmarks68], eye_hole, eye_hole_radius_mm)
    pts, nrm, c = pts[~drop], nrm[~drop], c[~drop]
    sigma = float(rng.uniform(*cfg.noise_mm))
    pts = pts + nrm * rng.normal(scale=sigma, size=(len(pts), 1))
    c = np.clip(c + rng.normal(scale=4.0, size=c.shape), 0, 255)
    surf = poisson_surface(pts, nrm, c, cfg.poisson_depth, cfg.density_quantile)
    # Trim invented surface farther than ~3 sample spacings from any sample.
    spacing = np.sqrt((head.area + eyes_teeth.area * 0.5) / len(pts))
    surf = _trim_far_from_data(surf, pts, max_dist=max(2.5, 3.0 * spacing))
    injected = {}
    if cfg.junk:
        surf, injected = add_junk(surf, rng)
    # Pose and units: scan = s * R @ x_mm + t.
    unit = cfg.units[int(rng.integers(len(cfg.units)))]
    s = UNITS[unit]
    R = random_rotation(rng)
    t = rng.normal(scale=200.0, size=3)
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = s * t

    def to_scan(X):
        return X @ T[:3, :3].T + T[:3, 3]

    surf.vertices = to_scan(np.asarray(surf.vertices))
    ear_idx = base.ear_landmarks.reshape(-1)
    gt = {
        "vertices": to_scan(V).astype(np.float64), "vertices_closed": to_scan(V_closed),
        "landmarks68": to_scan(V[base.landmarks68]), "ear_landmarks": to_scan(V[ear_idx]),
        "ear_landmark_names": np.array(base.ear_landmark_labels()),
        "identity": w, "jaw_open": jaw, "scan_from_base": T, "unit": unit, "to_mm": 1.0 / s,
        "noise_sigma_mm": sigma, "group": group,
    }
    if expression is not None:
        gt["expression_names"] = np.array(sorted(expr), dtype=str)
        gt["expression_weights"] = np.array([expr[k] for k in sorted(expr)], float)
    if eye_hole is not None:
        gt["eye_hole"] = eye_hole
        gt["eye_hole_radius_mm"] = float(eye_hole_radius_mm)
    log.info("%s: %s, %d vertices, %s, jawOpen %.2f, noise %.2f mm", scan_id, group, len(surf.vertices), unit,
             jaw, sigma)
    return SynthScan(scan_id, surf, group, split, unit, gt, injected)
