"""The part-based morphable model: per-part means, selected eigenvectors and standard
deviations, blended into one head with ``LaplacianBlender`` (thesis sections 4.1-4.2).

File (``model.npz``): ``mean`` (N, 3) blended mean head, ``faces``, ``part_names``, ``label``,
``weight`` (P, N), ``fixed``, and per part ``region_<name>`` (vertex indices), ``mean_<name>``
(n_d*3), ``eigenvectors_<name>`` (k_d, n_d*3, orthonormal rows), ``std_<name>`` (k_d, mm);
``selection_order`` (part index per added eigenvector), ``selection_counts``, ``curve_*``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.io import load_npz, save_npz
from .blend import BlendResult, LaplacianBlender
from .parts import Parts


@dataclass
class PartBasedModel:
    parts: Parts
    faces: np.ndarray
    base_vertices: np.ndarray
    means: list
    eigenvectors: list
    std: list
    extra: dict = field(default_factory=dict)
    mean_head: np.ndarray | None = None

    def __post_init__(self):
        self.blender = LaplacianBlender(self.parts, self.faces, self.base_vertices)
        self.regions = [self.parts.region_index(d) for d in range(self.parts.n_parts)]

    @property
    def n_eigenvectors(self) -> list[int]:
        return [len(e) for e in self.eigenvectors]

    def part_shapes(self, weights: list | None = None) -> list[np.ndarray]:
        """Part shapes for standardised weights (N(0,1) units per eigenvector; None = mean)."""
        out = []
        for d in range(self.parts.n_parts):
            x = self.means[d].astype(np.float64).copy()
            if weights is not None and len(weights[d]):
                w = np.asarray(weights[d], float)
                x += (w * self.std[d][: len(w)]) @ self.eigenvectors[d][: len(w)]
            out.append(x.reshape(-1, 3))
        return out

    def generate(self, weights: list | None = None) -> BlendResult:
        """Blended head for standardised per-part weights."""
        return self.blender.blend(self.part_shapes(weights))

    def random_weights(self, rng: np.random.Generator, sigma: float = 1.0) -> list:
        return [rng.standard_normal(k) * sigma for k in self.n_eigenvectors]

    def mode_weights(self, part: int, mode: int, value: float) -> list:
        w = [np.zeros(k) for k in self.n_eigenvectors]
        w[part][mode] = value
        return w

    def save(self, path: str | Path) -> Path:
        arrays = dict(mean=self.mean_head.astype(np.float32), faces=self.faces.astype(np.int32),
                      part_names=np.array(self.parts.names), label=self.parts.label.astype(np.int8),
                      weight=self.parts.weight.astype(np.float32), beta=self.parts.beta.astype(np.float32),
                      hops=self.parts.hops, region=self.parts.region, fixed=self.parts.fixed,
                      betas=np.array(self.parts.betas), base_vertices=self.base_vertices.astype(np.float32))
        for d, n in enumerate(self.parts.names):
            arrays[f"region_{n}"] = self.regions[d].astype(np.int32)
            arrays[f"mean_{n}"] = self.means[d].astype(np.float32)
            arrays[f"eigenvectors_{n}"] = self.eigenvectors[d].astype(np.float32)
            arrays[f"std_{n}"] = self.std[d].astype(np.float32)
        arrays.update(self.extra)
        return save_npz(path, **arrays)


def model_path_of(path: str | Path) -> Path:
    """The model file an input stands for: a ``model.npz`` itself, or a build-model record
    (``status.json`` or its folder), whose ``outputs["model"]`` names the file. A failed record
    raises ``UpstreamFailed`` ("upstream model failed for <group>: <reason>")."""
    from ..core.status import require_ok

    path = Path(path)
    if path.is_dir() or path.name == "status.json":
        st, folder = require_ok(path)
        if "model" not in st.outputs:
            raise ValueError(f"{path}: record of stage {st.stage} names no model file")
        return (folder / st.outputs["model"]).resolve()
    return path


def group_of(model_input: str | Path) -> str:
    """The group a model input stands for: a build-model record's ``scan`` field, else the model
    file's folder name."""
    from ..core.status import scan_id_of

    p = Path(model_input)
    return scan_id_of(p) if (p.is_dir() or p.name == "status.json") else p.parent.name


def load_model(path: str | Path) -> PartBasedModel:
    """Load a model file (``model.npz``) or the model a build-model record names."""
    path = model_path_of(path)
    d = load_npz(path, "part-based model", "part_names")
    names = tuple(str(n) for n in d["part_names"])
    parts = Parts(label=d["label"].astype(int), hops=d["hops"], beta=d["beta"], weight=d["weight"],
                  region=d["region"], fixed=d["fixed"], names=names, betas=tuple(d["betas"].tolist()))
    core = {"mean", "faces", "part_names", "label", "weight", "beta", "hops", "region", "fixed", "betas",
            "base_vertices"}
    per = {f"{k}_{n}" for n in names for k in ("region", "mean", "eigenvectors", "std")}
    m = PartBasedModel(parts=parts, faces=d["faces"], base_vertices=d["base_vertices"].astype(np.float64),
                       means=[d[f"mean_{n}"] for n in names], eigenvectors=[d[f"eigenvectors_{n}"] for n in names],
                       std=[d[f"std_{n}"] for n in names],
                       extra={k: d[k] for k in d.files if k not in core | per}, mean_head=d["mean"])
    return m
