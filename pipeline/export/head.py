"""An animation-ready head: the stabilized wrapped head with its baked texture, ICT's interior
fitted to it (``interior.py``) and ICT's 53 ARKit-named expressions carried over by deformation
transfer (``transfer.py``) as morph targets on every part (contract: ``README.md``)."""
from __future__ import annotations

import logging
import time

import numpy as np

from ..geometry.topology import vertex_normals
from .gltf import Material, MeshNode, Primitive, split_by_uv
from .interior import InteriorFit
from .transfer import CORRECTIVE, DeformationTransfer, deformation_gradients, inverted_triangles, naive_transfer

log = logging.getLogger("scan3dmm.export")

MATERIALS = {  # linear base colours of the untextured parts
    "skin": (0.8, 0.7, 0.62, 1.0), "sclera": (0.9, 0.9, 0.88, 1.0), "iris": (0.22, 0.13, 0.07, 1.0),
    "teeth": (0.9, 0.87, 0.78, 1.0), "gums_tongue": (0.7, 0.28, 0.28, 1.0), "mouth_socket": (0.42, 0.1, 0.1, 1.0),
    "eye_sockets": (0.7, 0.42, 0.42, 1.0),
}
LID_CONTACT_MM = 0.5  # blinks leave at most this visible opening (issue 13; ICT's own leave 0.85 / 0.90 mm)
LIP_CONTACT_MM = 0.5  # jawOpen + mouthClose leaves at most this between the lips (ICT's own 1.90 mm)
DELTA_TOL_MM = 0.01   # expression rows moving less are written as zero (a fifth of a 4K pixel; gltf.py)
INTERIOR_MESHES = {"eyeballs": ("eyeball_L", "eyeball_R"), "teeth": ("teeth",), "gums_tongue": ("gums_tongue",),
                   "mouth_socket": ("mouth_socket",), "eye_sockets": ("eye_socket_L", "eye_socket_R")}


def combined(deltas: np.ndarray, names: list[str], i: int) -> np.ndarray:
    """The delta an engine shows for expression i: correctives (mouthClose) on top of their base
    shape (jawOpen), the others alone."""
    n = names[i]
    return deltas[i] + deltas[names.index(CORRECTIVE[n])] if n in CORRECTIVE and CORRECTIVE[n] in names else deltas[i]


def expression_metrics(base_vertices, head_vertices, faces, source_deltas, target_deltas, names, dt) -> dict:
    """Per expression: inverted triangles (against the source's deformation gradient), and for
    eyeBlink_L/R and jawOpen + mouthClose the visible opening (mm) left along the lid / lip line,
    with ICT's own on the base head for reference."""
    V, H = np.asarray(base_vertices, float), np.asarray(head_vertices, float)
    inv = {}
    for i, n in enumerate(names):
        src = V + combined(source_deltas, names, i)
        inv[n] = inverted_triangles(H, H + combined(target_deltas, names, i), faces,
                                  deformation_gradients(V, src, faces, dt.source_inv_))
    holes = {"eyeBlink_L": 1, "eyeBlink_R": 2, "mouthClose": 0}   # hole order of hole_loops: mouth, left, right
    gaps = {}
    for n, h in holes.items():
        if n in names:
            i = names.index(n)
            gaps[n if n != "mouthClose" else "jawOpen+mouthClose"] = {
                "gap_mm": dt.gaps(H + combined(target_deltas, names, i))[h],
                "source_gap_mm": dt.gaps(V + combined(source_deltas, names, i))[h],
                "neutral_gap_mm": dt.gaps(H)[h]}
    return {"inverted_triangles": inv, "inverted_total": int(sum(inv.values())), "closure": gaps}


def transfer_expressions(base, head_vertices: np.ndarray, method: str = "deformation"):
    """(deltas (E, N, 3) mm, names, DeformationTransfer) of ICT's expressions on the head."""
    V = base.vertices.astype(float)
    names = list(base.expression_names)
    S = V[None] + base.expression
    dt = DeformationTransfer(lid_contact_mm=LID_CONTACT_MM, lip_contact_mm=LIP_CONTACT_MM).fit(V, head_vertices, base.faces, S)
    if method == "naive":
        return naive_transfer(V, head_vertices, S), names, dt
    return dt.transfer_shapes(S, names), names, dt


def _sub(vertices, faces, mask):
    """Vertices and faces of the faces whose vertices are all in ``mask``, reindexed."""
    F = faces[mask[faces].all(axis=1)]
    ids = np.unique(F)
    loc = -np.ones(len(vertices), np.int64)
    loc[ids] = np.arange(len(ids))
    return ids, loc[F]


def head_meshes(base, head_vertices: np.ndarray, deltas: np.ndarray, names: list[str], texture_png: bytes | None,
                fit: InteriorFit) -> tuple[list[MeshNode], list[Material]]:
    """The GLB's meshes and materials (README: head GLB)."""
    H = np.asarray(head_vertices, float)
    F = np.asarray(base.faces, np.int64)
    extras = [{"name": n, "kind": "expression", "part": "all", "unit": "weight", "mean": 0.0, "std": 1.0,
               "range": [0.0, 1.0]} for n in names]
    mats = [Material("skin", (1.0, 1.0, 1.0, 1.0) if texture_png else MATERIALS["skin"], 0.7, texture_png)]
    vid, tid, Fs = split_by_uv(F, base.faces_uv)
    uv = np.asarray(base.uv, np.float64)[tid].copy()
    uv[:, 1] = 1.0 - uv[:, 1]   # glTF's texture origin is top-left
    N0 = vertex_normals(H, F)
    TN = np.stack([vertex_normals(H + d, F) - N0 for d in deltas])
    meshes = [MeshNode("head", [Primitive(H[vid], Fs, 0, uv=uv, normals=N0[vid], targets=deltas[:, vid],
                                          target_normals=TN[:, vid], name="skin")], names, extras,
                      delta_tol_mm=DELTA_TOL_MM)]
    # interior: ICT's deltas in the base's expression order
    it = fit.interior_
    order = [it.expression_names.index(n) for n in names]
    full = fit.expression_deltas(_reorder(deltas, names, it), _reorder(base.expression, names, it))[order]
    X = fit.vertices_
    for mesh_name, parts in INTERIOR_MESHES.items():
        mask = np.isin(it.part, [it.part_names.index(p) for p in parts])
        prims = []
        groups = [("sclera", mask & ~it.iris), ("iris", mask & it.iris)] if mesh_name == "eyeballs" else [(mesh_name, mask)]
        for mat_name, m in groups:
            ids, Fl = _sub(X, it.faces, m)
            colors = None
            if mat_name == "sclera":   # drop the cornea, then the vertices only it used
                Fl = ids[Fl[~cornea_faces(X[ids], Fl, it, X)]]
                ids = np.unique(Fl)
                Fl = np.searchsorted(ids, Fl)
            elif mat_name == "iris":
                colors = eye_colours(X, ids, it)
            colour = (1.0, 1.0, 1.0, 1.0) if colors is not None else MATERIALS[mat_name]
            mats.append(Material(mat_name, colour, 0.3 if mat_name in ("sclera", "iris", "teeth") else 0.6))
            prims.append(Primitive(X[ids], Fl, len(mats) - 1, targets=full[:, ids], name=mat_name, colors=colors))
        meshes.append(MeshNode(mesh_name, prims, names, extras, delta_tol_mm=DELTA_TOL_MM))
    return meshes, mats


IRIS_DEG, PUPIL_DEG = 32.0, 12.0   # angular radii around the gaze axis (iris ~12 mm, pupil ~4 mm wide)


def _eye_frames(X: np.ndarray, it):
    """Per eyeball: (mask, centre, gaze axis): the centre of ICT's inner eye sphere (upstream's
    iris material covers a whole sphere, painted by a texture upstream) and the direction to its
    front-most point (the neutral gaze looks along +z)."""
    out = []
    for side in ("eyeball_L", "eyeball_R"):
        eye = it.mask(side)
        inner = X[eye & it.iris]
        c = inner.mean(axis=0)
        front = inner[np.argmax(inner[:, 2])] - c
        out.append((eye, c, front / np.linalg.norm(front)))
    return out


def _angle(P: np.ndarray, c: np.ndarray, axis: np.ndarray) -> np.ndarray:
    d = P - c
    return np.degrees(np.arccos(np.clip((d @ axis) / np.maximum(np.linalg.norm(d, axis=1), 1e-9), -1.0, 1.0)))


def cornea_faces(Vs: np.ndarray, Fs: np.ndarray, it, X: np.ndarray) -> np.ndarray:
    """(F,) bool: the outer eye shell's faces over the iris (ICT's transparent cornea, which an
    untextured opaque material would draw over the iris): within IRIS_DEG of the gaze axis."""
    C = Vs[Fs].mean(axis=1)
    cut = np.zeros(len(Fs), bool)
    for _, c, axis in _eye_frames(X, it):
        cut |= (np.linalg.norm(C - c, axis=1) < 20.0) & (_angle(C, c, axis) < IRIS_DEG)
    return cut


def eye_colours(X: np.ndarray, ids: np.ndarray, it) -> np.ndarray:
    """(n, 4) vertex colours of the inner eye spheres: pupil, iris and sclera by the angle from the
    gaze axis (upstream paints them with a texture that is not vendored)."""
    col = np.tile(np.array(MATERIALS["sclera"]), (len(ids), 1))
    for eye, c, axis in _eye_frames(X, it):
        on = eye[ids]
        a = _angle(X[ids[on]], c, axis)
        sub = col[on]
        sub[a < IRIS_DEG] = MATERIALS["iris"]
        sub[a < PUPIL_DEG] = (0.02, 0.02, 0.02, 1.0)
        col[on] = sub
    return col


def _reorder(deltas: np.ndarray, names: list[str], it) -> np.ndarray:
    """Deltas in ``names`` order -> the interior's expression order."""
    return deltas[[names.index(n) for n in it.expression_names]]


def build_head(base, head_vertices: np.ndarray, texture_png: bytes | None = None, method: str = "deformation"):
    """(meshes, materials, metrics) of the head GLB."""
    t0 = time.perf_counter()
    H = np.asarray(head_vertices, float)
    deltas, names, dt = transfer_expressions(base, H, method)
    t1 = time.perf_counter()
    fit = InteriorFit().fit(base.vertices, H, np.ones(len(H), bool))
    meshes, mats = head_meshes(base, H, deltas, names, texture_png, fit)
    metrics = expression_metrics(base.vertices, H, base.faces, base.expression, deltas, names, dt)
    metrics.update({"transfer": method, "transfer_seconds": round(t1 - t0, 2), "n_expressions": len(names),
                    "interior_scale": {g: round(float(s.scale), 4) for g, s in fit.similarity_.items()},
                    "interior_rms_mm": {g: round(float(s.rms), 3) for g, s in fit.similarity_.items()}})
    log.info("export-head: %d expressions by %s transfer in %.1f s, %d inverted triangles", len(names), method,
             t1 - t0, metrics["inverted_total"])
    return meshes, mats, metrics
