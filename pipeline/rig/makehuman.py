"""MakeHuman rig input: ``base.obj`` (hm08), ``.mhskel`` skeleton, ``.mhw`` skin weights.

MakeHuman defines every joint as the mean of a list of mesh vertices (mostly vertices of the
helper ``joint-*`` cubes inside the body), so a body morphed by MakeHuman targets has exact
joint positions: the mean of the morphed vertices. Its files are in decimetres, y up, the
character faces +z; we convert to millimetres on input.

``load_makehuman()`` reads the vendored, compact copy (``models/vendor/makehuman/``, built by
``scripts/vendor_makehuman.py``); ``parse_obj`` / ``parse_mhskel`` / ``parse_mhw`` read the
upstream files.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..face.base_model import MODELS_DIR
from .rig import Rig, bone_frames, normalize_weights

DM_TO_MM = 100.0
N_BODY = 13380  # hm08: the skin is vertices 0..13379; the rest is helper geometry
VENDOR = MODELS_DIR / "vendor" / "makehuman"
VENDOR_NPZ = VENDOR / "makehuman_body.npz"


def parse_obj(path: str | Path, group: str = "body") -> tuple[np.ndarray, np.ndarray]:
    """All vertices (N, 3) of an OBJ and the faces of one group split into triangles.

    Quads (a, b, c, d) become (a, b, c), (a, c, d). Raises ``ValueError`` naming the file.
    """
    path = Path(path)
    verts, faces, current = [], [], None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("g "):
                current = line[2:].strip()
            elif line.startswith("f ") and current == group:
                idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    if not verts:
        raise ValueError(f"{path}: no vertices")
    if not faces:
        raise ValueError(f"{path}: no faces in group '{group}'")
    return np.asarray(verts, float), np.asarray(faces, np.int64)


def parse_mhskel(path: str | Path) -> dict:
    """The ``.mhskel`` JSON: ``bones`` {name: head, tail, parent, rotation_plane},
    ``joints`` {joint: [vertex indices]}, ``planes`` {plane: [3 joint names]}."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable .mhskel JSON file ({exc})") from None
    for key in ("bones", "joints"):
        if key not in data:
            raise ValueError(f"{path}: .mhskel has no '{key}' section")
    return data


def parse_mhw(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """The ``.mhw`` JSON ``weights`` section: {bone: [(vertex, weight), ...]}."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable .mhw JSON file ({exc})") from None
    if "weights" not in data:
        raise ValueError(f"{path}: .mhw has no 'weights' section")
    return {k: [(int(i), float(w)) for i, w in v] for k, v in data["weights"].items()}


def bone_order(bones: dict) -> list[str]:
    """Bone names with every parent before its children (breadth-first from the roots)."""
    children: dict[str | None, list[str]] = {}
    for name, b in bones.items():
        children.setdefault(b.get("parent"), []).append(name)
    order, queue = [], sorted(children.get(None, []))
    while queue:
        name = queue.pop(0)
        order.append(name)
        queue.extend(sorted(children.get(name, [])))
    if len(order) != len(bones):
        raise ValueError("skeleton has bones whose parent chain does not reach a root")
    return order


def joint_matrix(joints: dict[str, list[int]], names: list[str], n_vertices: int) -> sp.csr_matrix:
    """Sparse (len(names), n_vertices) averaging matrix: joint = mean of its listed vertices."""
    rows, cols, vals = [], [], []
    for r, name in enumerate(names):
        idx = joints[name]
        rows += [r] * len(idx)
        cols += list(idx)
        vals += [1.0 / len(idx)] * len(idx)
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(names), n_vertices))


def load_makehuman(morph: str | None = None, path: str | Path = VENDOR_NPZ) -> tuple[Rig, dict]:
    """The MakeHuman default rig on the base body (``morph=None``) or on a vendored morphed body.

    Returns ``(rig, extra)``; ``extra`` holds ``markers`` (vertex indices of the default marker
    set, with names) and ``morphs`` (names available). A morphed body keeps the base topology and
    weights, and its joints are recomputed exactly from the morphed helper vertices.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: vendored MakeHuman data missing (run scripts/vendor_makehuman.py)")
    z = np.load(path, allow_pickle=False)
    points = z["vertices"].astype(float)       # body vertices then helper joint vertices, mm
    morphs = [str(m) for m in z["morph_names"]]
    if morph is not None:
        if morph not in morphs:
            raise ValueError(f"unknown MakeHuman morph '{morph}' (have {', '.join(morphs)})")
        points = points + z["morph_offsets"][morphs.index(morph)].astype(float)
    n_body = int(z["n_body"])
    names = [str(b) for b in z["bone_names"]]
    J = sp.csr_matrix((z["joint_w"], (z["joint_row"], z["joint_col"])), shape=(int(z["n_joints"]), len(points)))
    jp = J @ points
    heads, tails = jp[z["bone_head"]], jp[z["bone_tail"]]
    plane = z["bone_plane"]                    # (B, 3) joint rows spanning the roll plane, -1 = none
    normals = np.full((len(names), 3), np.nan)
    ok = plane[:, 0] >= 0
    a, b, c = (jp[plane[ok, k]] for k in range(3))
    normals[ok] = np.cross(b - a, c - b)
    # stored float32: renormalize in float64 so rows sum to one to machine precision
    W = normalize_weights(sp.csr_matrix((z["w_val"].astype(float), (z["w_vertex"], z["w_bone"])), shape=(n_body, len(names))))
    rig = Rig(vertices=points[:n_body], faces=z["faces"].astype(np.int64), joint_names=names,
              parents=z["bone_parent"].astype(np.int64), joints=heads, tails=tails,
              orientations=bone_frames(heads, tails, normals), weights=W,
              metadata={"source": "MakeHuman default skeleton (CC0)", "morph": morph or "base"})
    extra = {"markers": z["marker_vertices"].astype(np.int64), "marker_names": [str(m) for m in z["marker_names"]],
             "morphs": morphs, "points": points}
    return rig, extra
