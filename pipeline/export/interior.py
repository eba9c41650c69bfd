"""ICT-FaceKit's head interior (eyeballs, teeth, gums and tongue, mouth and eye sockets, vendored
in ``models/base/interior.npz`` by ``scripts/import_ict_facekit.py``) fitted to a wrapped head.

The wrapped head shares the base topology, so its displacement from the base head is known at
every skin vertex. The rigid parts keep their shape: each eyeball follows the similarity
(Umeyama 1991, scale + rotation + translation) that best maps the base's skin around it (its
``n_eye`` skin vertices nearest to the eyeball's centre: lids, orbit) onto the head's; the upper
teeth and gums follow the similarity of the ``n_mouth`` nearest skin vertices above their centre
(upper lip, philtrum, nose base), the lower teeth, gums and tongue (the vertices ICT's jawOpen
moves) that of the ``n_mouth`` nearest below (lower lip, chin). The soft parts (mouth socket, eye sockets), which are stitched to the lips
and lids, move with the skin: each vertex takes the Gaussian-weighted mean (``sigma_mm``) of the
displacements of its ``k`` nearest base skin vertices, and a vertex that coincides with a skin
vertex (the seams) takes exactly that vertex's displacement, so the seams stay closed.

Expressions: a rigid part's ICT deltas are mapped through its similarity's linear part (s R d);
a soft vertex takes ICT's delta plus the same interpolation of how much the head's transferred
delta differs from ICT's at the skin around it (so the mouth socket follows the transferred lips).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..face.base_model import MODELS_DIR
from ..core.io import load_npz

INTERIOR_FILE = MODELS_DIR / "base" / "interior.npz"
RIGID_GROUPS = ("eyeball_L", "eyeball_R", "upper_teeth", "lower_jaw")


@dataclass(frozen=True)
class Interior:
    vertices: np.ndarray          # (M, 3) mm, base frame
    faces: np.ndarray             # (G, 3)
    part: np.ndarray              # (M,) index into part_names
    part_names: tuple
    iris: np.ndarray              # (M,) bool
    jaw: np.ndarray               # (M,) bool: moves with jawOpen
    expression: np.ndarray        # (E, M, 3) mm
    expression_names: tuple

    def mask(self, name: str) -> np.ndarray:
        return self.part == self.part_names.index(name)


def load_interior(path=INTERIOR_FILE) -> Interior:
    d = load_npz(path, "ICT-FaceKit head interior", "vertices")
    return Interior(d["vertices"].astype(float), d["faces"].astype(np.int64), d["part"].astype(int),
                    tuple(str(n) for n in d["part_names"]), d["iris"].astype(bool), d["jaw"].astype(bool),
                    d["expression"].astype(float), tuple(str(n) for n in d["expression_names"]))


def rigid_groups(interior: Interior) -> dict[str, np.ndarray]:
    """Vertex masks of the rigidly moving groups (RIGID_GROUPS)."""
    mouth = interior.mask("teeth") | interior.mask("gums_tongue")
    return {"eyeball_L": interior.mask("eyeball_L"), "eyeball_R": interior.mask("eyeball_R"),
            "upper_teeth": mouth & ~interior.jaw, "lower_jaw": mouth & interior.jaw}


class InteriorFit:
    """Fit the interior to a head (see module docstring). ``fit(base_vertices, head_vertices,
    skin_mask)``; fitted: ``vertices_`` (M, 3) mm, ``similarity_`` (group -> geometry.rigid
    Similarity), ``W_`` (M, N) sparse interpolation of skin displacements for the soft vertices,
    ``rigid_`` (M,) group index or -1, ``seam_`` (M,) bool (snapped to a skin vertex)."""

    def __init__(self, n_eye: int = 300, n_mouth: int = 600, sigma_mm: float = 4.0, k: int = 12,
                 interior: Interior | None = None):
        self.n_eye = n_eye
        self.n_mouth = n_mouth
        self.sigma_mm = sigma_mm
        self.k = k
        self.interior = interior

    def fit(self, base_vertices: np.ndarray, head_vertices: np.ndarray, skin_mask: np.ndarray) -> "InteriorFit":
        from scipy.spatial import cKDTree

        from ..geometry.rigid import umeyama

        it = self.interior if self.interior is not None else load_interior()
        self.interior_ = it
        B, H = np.asarray(base_vertices, float), np.asarray(head_vertices, float)
        skin = np.where(np.asarray(skin_mask, bool))[0]
        X = it.vertices.copy()
        self.rigid_ = -np.ones(len(X), int)
        self.similarity_ = {}
        for gi, (g, m) in enumerate(rigid_groups(it).items()):
            c = X[m].mean(axis=0)
            sel = skin
            if g == "upper_teeth":
                sel = sel[B[sel, 1] > c[1]]      # the skin above: upper lip, philtrum, nose base
            elif g == "lower_jaw":
                sel = sel[B[sel, 1] < c[1]]      # the skin below: lower lip, chin
            n = self.n_eye if g.startswith("eyeball") else self.n_mouth
            sel = sel[np.argsort(np.linalg.norm(B[sel] - c, axis=1))[:n]]
            sim = umeyama(B[sel], H[sel])
            self.similarity_[g] = sim
            X[m] = sim.apply(it.vertices[m])
            self.rigid_[m] = gi
        soft = np.where(self.rigid_ < 0)[0]
        d, j = cKDTree(B[skin]).query(it.vertices[soft], k=self.k)
        w = np.exp(-0.5 * (d / self.sigma_mm) ** 2)
        self.seam_ = np.zeros(len(X), bool)
        seam = d[:, 0] < 1e-3
        w[seam] = 0.0
        w[seam, 0] = 1.0
        self.seam_[soft[seam]] = True
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        self.W_ = sp.csr_matrix((w.ravel(), (np.repeat(soft, self.k), skin[j].ravel())), shape=(len(X), len(B)))
        X[soft] = it.vertices[soft] + self.W_[soft] @ (H - B)
        self.vertices_ = X
        return self

    def expression_deltas(self, head_deltas: np.ndarray, ict_head_deltas: np.ndarray) -> np.ndarray:
        """(E, M, 3) interior deltas for the head's transferred deltas ``head_deltas`` (E, N, 3) and
        ICT's own deltas of the skin ``ict_head_deltas`` (E, N, 3), in the interior's expression order."""
        it = self.interior_
        out = it.expression.copy()
        for gi, g in enumerate(self.similarity_):
            m = self.rigid_ == gi
            A = self.similarity_[g].scale * self.similarity_[g].rotation
            out[:, m] = it.expression[:, m] @ A.T
        soft = self.rigid_ < 0
        for e in range(len(out)):
            out[e, soft] += self.W_[soft] @ (head_deltas[e] - ict_head_deltas[e])
        return out
