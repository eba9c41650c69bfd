"""The base head (ICT-FaceKit face + head/neck, millimetres) that every scan is wrapped with.

Frame: y up, the face looks toward +z, the subject's right is -x, origin as upstream.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

def _models_dir() -> Path:
    """The model data folder: ``pipeline/_models`` inside an installed package (``pip install .``
    copies ``models/base`` and ``models/vendor/makehuman`` there, see setup.py), else the
    repository's ``models/`` (a clone or an editable install)."""
    shipped = Path(__file__).resolve().parents[1] / "_models"
    return shipped if (shipped / "base").is_dir() else Path(__file__).resolve().parents[2] / "models"


MODELS_DIR = _models_dir()
BASE_FILE = MODELS_DIR / "base" / "base_head.npz"
EXTRAS_FILE = MODELS_DIR / "base" / "demo_extras.npz"
EXPRESSIONS_FILE = MODELS_DIR / "base" / "expressions.npz"

# iBUG-68 index groups.
JAW = np.arange(0, 17)
INNER51 = np.arange(17, 68)
LANDMARK_GROUPS = {
    "jaw": JAW, "brows": np.arange(17, 27), "nose": np.arange(27, 36), "eyes": np.arange(36, 48),
    "mouth": np.arange(48, 68),
}


@dataclass(frozen=True)
class BaseHead:
    vertices: np.ndarray        # (N, 3) float32 mm
    faces: np.ndarray           # (F, 3) int32
    uv: np.ndarray              # (T, 2) float32
    faces_uv: np.ndarray        # (F, 3) int32 into uv
    vertex_group: np.ndarray    # (N,) 0 face, 1 head/neck
    landmarks68: np.ndarray     # (68,) vertex indices, iBUG order
    jaw_substitutes: np.ndarray  # (17,) jaw vertices nearer the silhouette (upstream)
    ear_landmarks: np.ndarray   # (2, 6): [right, left] x ear_landmark_names
    ear_landmark_names: tuple
    identity: np.ndarray        # (K, N, 3) mm per unit N(0,1) weight
    expression: np.ndarray      # (E, N, 3) mm at weight 1: jawOpen, mouthClose, then ICT's other 51
    expression_names: tuple
    boundary_neck: np.ndarray   # vertex indices on the neck opening

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def face_mask(self) -> np.ndarray:
        return self.vertex_group == 0

    def ear_landmark_labels(self) -> list[str]:
        return [f"{side}_{n}" for side in ("right", "left") for n in self.ear_landmark_names]

    def shape(self, identity=None, expression: dict | None = None) -> np.ndarray:
        """Vertices for identity weights (N(0,1) units) and named expression weights."""
        V = self.vertices.astype(np.float64).copy()
        if identity is not None:
            w = np.asarray(identity, float)
            V += np.tensordot(w, self.identity[: len(w)], axes=1)
        for name, w in (expression or {}).items():
            V += w * self.expression[self.expression_names.index(name)]
        return V

    def trimesh(self, vertices=None):
        import trimesh

        return trimesh.Trimesh(self.vertices if vertices is None else vertices, self.faces, process=False)


@lru_cache(maxsize=2)
def load_base(path: str | Path = BASE_FILE) -> BaseHead:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: base model missing; run scripts/import_ict_facekit.py")
    d = np.load(path)
    expression, names = d["expression"], [str(n) for n in d["expression_names"]]
    if path == BASE_FILE and EXPRESSIONS_FILE.exists():
        # ICT's 53 expression shapes (ARKit blendshapes, weight 1 = full expression), appended
        # after the two the base file keeps, so the first two indices stay jawOpen, mouthClose
        # (the demo generator indexes the demo extras' two shapes by those positions).
        e = np.load(EXPRESSIONS_FILE)
        more = [i for i, n in enumerate(str(n) for n in e["expression_names"]) if n not in names]
        expression = np.concatenate([expression, e["expression"][more]])
        names += [str(e["expression_names"][i]) for i in more]
    return BaseHead(
        vertices=d["vertices"], faces=d["faces"], uv=d["uv"], faces_uv=d["faces_uv"],
        vertex_group=d["vertex_group"], landmarks68=d["landmarks68"], jaw_substitutes=d["jaw_substitutes"],
        ear_landmarks=d["ear_landmarks"], ear_landmark_names=tuple(str(n) for n in d["ear_landmark_names"]),
        identity=d["identity"], expression=expression, expression_names=tuple(names),
        boundary_neck=d["boundary_neck"],
    )


@lru_cache(maxsize=1)
def load_demo_extras(path: str | Path = EXTRAS_FILE) -> dict:
    d = np.load(path)
    return {k: d[k] for k in d.files}
