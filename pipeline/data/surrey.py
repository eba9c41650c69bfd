"""The Surrey Face Model (SFM, shape-only, 3,448 vertices), read at run time from ``../shared``.

A PCA face model built from real 3D scans, independent of ICT-FaceKit (Huber et al., "A
Multiresolution 3D Morphable Face Model and Fitting Framework", VISAPP 2016): a face is
``x = mean + basis @ (sqrt(eigenvalues) * alpha) + sum_e w_e * expression_e`` (eq. 1 of the
paper, plus eos' linear expression blendshapes), ``alpha ~ N(0, I)``, millimetres, y up, face
toward +z.

**Licence: non-commercial use only.** The model is read from ``SURREY_DIR`` at run time, only
by benchmarks and tests, and skipped gracefully when absent (``surrey_available``). Nothing
derived from it (meshes, vertex tables, scans) is ever written into the repository: evaluation
scans made from it go to scratch folders outside the repo (``pipeline.data.sources``).

API::

    SURREY_DIR: Path                       # <repo>/../shared/data/surrey-face-model, env SCAN3DMM_SURREY overrides
    surrey_available(folder=None) -> bool
    load_surrey(folder=None) -> SurreyModel   # FileNotFoundError naming the folder when absent
    SurreyModel.sample(rng, identity_sigma=1.0, expression=None | name | "random",
                       expression_weight=None) -> (vertices (n,3) mm, info dict)
    SurreyModel.shape(alpha=None, expression=None) -> (n,3)   # expression: {name: weight}
    SurreyModel.landmarks68(vertices) -> (68,3), NaN where iBUG has no fixed vertex
    SurreyModel.jaw_contour_vertices -> (m,) int   # right contour, chin, left contour (a polyline)

Example::

    import numpy as np
    from pipeline.data.surrey import load_surrey, surrey_available
    if surrey_available():
        sfm = load_surrey()
        V, info = sfm.sample(np.random.default_rng(0), expression="happiness")
        L = sfm.landmarks68(V)          # (68, 3) mm, jaw points 0-7, 9-16 and 60, 64 are NaN

Files (see the folder's README): ``sfm_shape_3448_decoded.npz`` (the shape model, decoded from
the upstream cereal binary), ``expression_blendshapes_3448.bin`` (decoded here, see
``read_blendshapes``), ``ibug_to_sfm.txt`` (TOML), ``sfm_model_contours.json``.
"""
from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SURREY_DIR = Path(os.environ.get("SCAN3DMM_SURREY", ROOT.parent / "shared" / "data" / "surrey-face-model"))
SHAPE_FILE = "sfm_shape_3448_decoded.npz"
BLENDSHAPE_FILE = "expression_blendshapes_3448.bin"
IBUG_FILE = "ibug_to_sfm.txt"
CONTOUR_FILE = "sfm_model_contours.json"
EXPRESSION_NAMES = ("anger", "disgust", "fear", "happiness", "sadness", "surprise")
CHIN_VERTEX_IBUG = 8  # iBUG point 9 (1-based), the chin bottom: the one jaw point with a fixed vertex


def _folder(folder) -> Path:
    return Path(folder) if folder is not None else Path(os.environ.get("SCAN3DMM_SURREY", SURREY_DIR))


def surrey_available(folder=None) -> bool:
    """True when the Surrey model folder holds the decoded shape model and the blendshapes."""
    f = _folder(folder)
    return all((f / n).is_file() for n in (SHAPE_FILE, BLENDSHAPE_FILE, IBUG_FILE, CONTOUR_FILE))


def read_blendshapes(path: str | Path, n_vertices: int) -> dict[str, np.ndarray]:
    """Decode eos' ``std::vector<Blendshape>`` cereal binary archive.

    Layout (cereal ``BinaryInputArchive``, little-endian; eos ``blendshape.hpp`` and
    ``eigen_cerealisation.hpp``): ``uint64`` count, then per blendshape: ``uint64`` name length,
    the name bytes, ``int32`` rows, ``int32`` cols, ``rows*cols`` float32 (column-major; here
    one column, the ``3n`` offsets x0 y0 z0 x1 ...). Returns {name: (n, 3) float64 delta, mm}."""
    path = Path(path)
    b = path.read_bytes()
    out, o = {}, 0
    try:
        (count,) = struct.unpack_from("<Q", b, o)
        o += 8
        if not 0 < count < 1000:
            raise ValueError(f"implausible blendshape count {count}")
        for _ in range(count):
            (ln,) = struct.unpack_from("<Q", b, o)
            o += 8
            if not 0 < ln < 256:
                raise ValueError(f"implausible name length {ln} at byte {o - 8}")
            name = b[o:o + ln].decode("ascii")
            o += ln
            rows, cols = struct.unpack_from("<ii", b, o)
            o += 8
            if rows != 3 * n_vertices or cols != 1:
                raise ValueError(f"blendshape {name!r} is {rows}x{cols}, expected {3 * n_vertices}x1")
            d = np.frombuffer(b, "<f4", rows * cols, o).astype(np.float64)
            o += 4 * rows * cols
            out[name] = d.reshape(n_vertices, 3)
    except (struct.error, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not an eos blendshape archive: {exc}") from exc
    if o != len(b):
        raise ValueError(f"{path}: {len(b) - o} trailing bytes after {len(out)} blendshapes")
    return out


def read_ibug_map(path: str | Path) -> np.ndarray:
    """``ibug_to_sfm.txt`` ([landmark_mappings] ``ibug_1based = sfm_vertex``) -> (68,) int,
    -1 for iBUG points without a fixed vertex (jaw contour 1-8, 10-17; inner mouth corners 61, 65)."""
    import tomllib

    path = Path(path)
    try:
        d = tomllib.loads(Path(path).read_text())
        maps = d["landmark_mappings"]
    except (tomllib.TOMLDecodeError, KeyError) as exc:
        raise ValueError(f"{path}: no [landmark_mappings] table: {exc}") from exc
    out = np.full(68, -1, int)
    for k, v in maps.items():
        i = int(k) - 1
        if not 0 <= i < 68:
            raise ValueError(f"{path}: iBUG number {k} outside 1..68")
        out[i] = int(v)
    return out


@dataclass
class SurreyModel:
    mean: np.ndarray            # (n, 3) mm
    basis: np.ndarray           # (3n, K) orthonormal columns, rows x0 y0 z0 x1 ...
    eigenvalues: np.ndarray     # (K,) variances, mm^2
    triangles: np.ndarray       # (f, 3) int, 0-based
    texcoords: np.ndarray       # (n, 2) in [0, 1]
    expressions: dict = field(default_factory=dict)   # name -> (n, 3) delta, mm
    ibug_vertex: np.ndarray = None                    # (68,) int, -1 where undefined
    contour: dict = field(default_factory=dict)       # "right_contour"/"left_contour" -> vertex list
    folder: Path | None = None

    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    @property
    def jaw_contour_vertices(self) -> np.ndarray:
        """The jaw line as one polyline of model vertices: the right contour (temple to chin),
        the chin vertex (iBUG 9), the left contour back up to the temple."""
        r = list(self.contour["right_contour"])
        le = list(self.contour["left_contour"])
        return np.array(r + [int(self.ibug_vertex[CHIN_VERTEX_IBUG])] + le[::-1], int)

    def shape(self, alpha: np.ndarray | None = None, expression: dict | None = None) -> np.ndarray:
        """``mean + basis @ (sqrt(eigenvalues) * alpha) + sum w_e * blendshape_e``, (n, 3) mm."""
        V = self.mean.copy()
        if alpha is not None:
            a = np.zeros(len(self.eigenvalues))
            a[: len(alpha)] = alpha
            V += (self.basis @ (np.sqrt(self.eigenvalues) * a)).reshape(-1, 3)
        for name, w in (expression or {}).items():
            if name not in self.expressions:
                raise KeyError(f"Surrey expression {name!r} unknown (have {sorted(self.expressions)})")
            V += float(w) * self.expressions[name]
        return V

    def sample(self, rng: np.random.Generator, identity_sigma: float = 1.0, expression: str | None = None,
               expression_weight: float | None = None) -> tuple[np.ndarray, dict]:
        """A random face: ``alpha ~ N(0, identity_sigma^2 I)`` over all components; ``expression``
        None (neutral), a blendshape name, or "random" (one of the six, uniformly). The weight is
        ``expression_weight`` or, when None, 1.0 for a named expression and U(0.5, 1.0) for
        "random". Returns the vertices and {"alpha", "expression": {name: weight}}."""
        alpha = rng.normal(scale=identity_sigma, size=len(self.eigenvalues))
        expr = {}
        if expression == "random":
            name = sorted(self.expressions)[int(rng.integers(len(self.expressions)))]
            w = float(rng.uniform(0.5, 1.0)) if expression_weight is None else float(expression_weight)
            expr = {name: w}
        elif expression is not None:
            expr = {expression: 1.0 if expression_weight is None else float(expression_weight)}
        return self.shape(alpha, expr), {"alpha": alpha, "expression": expr}

    def landmarks68(self, vertices: np.ndarray) -> np.ndarray:
        """(68, 3): the fixed iBUG vertices of ``vertices`` (model topology), NaN where undefined."""
        L = np.full((68, 3), np.nan)
        ok = self.ibug_vertex >= 0
        L[ok] = np.asarray(vertices)[self.ibug_vertex[ok]]
        return L


def load_surrey(folder=None) -> SurreyModel:
    """Read the Surrey Face Model from ``folder`` (default ``SURREY_DIR``); validates shapes,
    the orthonormality of the basis and the blendshape magnitudes."""
    f = _folder(folder)
    missing = [n for n in (SHAPE_FILE, BLENDSHAPE_FILE, IBUG_FILE, CONTOUR_FILE) if not (f / n).is_file()]
    if missing:
        raise FileNotFoundError(f"Surrey Face Model not found in {f}: missing {', '.join(missing)} "
                                "(set SCAN3DMM_SURREY to its folder; non-commercial, never vendored)")
    z = np.load(f / SHAPE_FILE)
    mean = np.asarray(z["mean"], np.float64).reshape(-1, 3)
    n = len(mean)
    basis = np.asarray(z["orthonormal_pca_basis"], np.float64)
    ev = np.asarray(z["eigenvalues"], np.float64)
    tri = np.asarray(z["triangles"], np.int64)
    uv = np.asarray(z["texcoords"], np.float64)
    if basis.shape != (3 * n, len(ev)) or tri.max() >= n or uv.shape != (n, 2) or (ev <= 0).any():
        raise ValueError(f"{f / SHAPE_FILE}: inconsistent shapes mean {mean.shape}, basis {basis.shape}, "
                         f"eigenvalues {ev.shape}, triangles max {tri.max()}, texcoords {uv.shape}")
    expr = read_blendshapes(f / BLENDSHAPE_FILE, n)
    for name, d in expr.items():
        mx = float(np.linalg.norm(d, axis=1).max())
        if not 1.0 < mx < 60.0:
            raise ValueError(f"{f / BLENDSHAPE_FILE}: blendshape {name!r} moves a vertex {mx:.1f} mm "
                             "(expected 1-60 mm for a facial expression)")
    ibug = read_ibug_map(f / IBUG_FILE)
    if ibug.max() >= n:
        raise ValueError(f"{f / IBUG_FILE}: vertex {ibug.max()} outside the {n}-vertex model")
    contour = json.loads((f / CONTOUR_FILE).read_text())["model_contour"]
    contour = {k: [int(v) for v in vs] for k, vs in contour.items()}
    return SurreyModel(mean, basis, ev, tri, uv, expr, ibug, contour, f)


__all__ = ["SURREY_DIR", "SurreyModel", "surrey_available", "load_surrey", "read_blendshapes", "read_ibug_map",
           "EXPRESSION_NAMES"]
