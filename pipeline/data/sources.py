"""Evaluation scans with ground truth, from sources that do and do not share the priors.

The demo scans (``pipeline.data.synth``) are ICT-FaceKit heads: the wrap prior, the landmark
model fit and the mouth stabilizer use the same modes, so they measure the prior. This module
is the one way benchmarks get evaluation scans (issue 12):

* ICT heads scanned like the demo scans, neutral, with expression mixes of ICT's 53 shapes, or
  with a scanner hole across one eye;
* Surrey Face Model heads (built from real scans, no ICT modes; ``pipeline.data.surrey``),
  densified, painted or grey, neutral or with its 6 expressions, scanned the same way;
* the real MeshMonk demo face with its 5 reference points.

**Licence**: the Surrey model is non-commercial. It is read from ``../shared`` at run time
(``SCAN3DMM_SURREY`` overrides) and the Surrey sets are skipped when it is absent
(``set_available``). The scans made from it go to the folder the caller gives (a scratch folder
under /tmp, never the repository); nothing derived from it is committed.

API::

    EVAL_SETS: dict[str, str]                     # set name -> description
    DEV_SEED, REPORT_SEED                         # choose settings on DEV_SEED, report on REPORT_SEED
    set_available(name) -> bool                   # False when its source data is absent
    make_eval_set(name, folder, n, seed=DEV_SEED) -> list[Path]   # scan folders, made when missing
    make_eval_scan(name, index, seed) -> EvalScan # in memory (mesh, ext, ground_truth, metrics)
    ground_truth_path(scan_dir) -> Path           # <folder>/ground_truth/<id>/ground_truth.npz
    load_ground_truth(scan_dir) -> dict           # the npz as a dict (strings as str)
    ensure_clean(scan_dirs) -> list[Path]         # <folder>/clean/<id>/status.json, cleaned when missing
    eval_set_dir(name, seed=DEV_SEED, root=None) -> Path # shared cache: $SCAN3DMM_EVALSETS or /tmp/scan3dmm-evalsets
    surface_distance_mm(points, gt) -> (d_mm, on_face)   # raw-frame points to the true surface
    jaw_contour_error_mm(points, gt) -> (n,) mm          # raw-frame jaw points to the contour polyline

Layout (as ``scan3dmm demo-data`` writes it, so the demo readers and ``ensure_clean_scans``-style
loops work): ``folder/scans/<id>/scan.{obj,ply}`` (+ ``scan.mtl`` and a PNG for the textured
form) and ``status.json``; ``folder/ground_truth/<id>/ground_truth.npz`` + ``ground_truth.json``
(the parameters and a summary); ``folder/manifest.csv``; ``folder/eval_set.json``.

Ground truth, every set, in the RAW scan's coordinates and units (``to_mm`` converts):
``landmarks68`` (68, 3; NaN where undefined), ``surface_vertices``/``surface_faces`` (the
noise-free surface the scan was taken from), ``surface_face_mask`` (per surface vertex: the face
region), ``unit``, ``to_mm``, ``expression_names``/``expression_weights``, ``source`` ("ict",
"surrey", "meshmonk"), ``scan_from_base`` (4x4, raw = T @ base-frame mm; exact for ICT, a rigid
Kabsch fit of the head's defined inner-51 landmarks to the ICT base head's for Surrey, of the 5
points for MeshMonk; ``scan_from_base_source`` says which), ``jaw_open`` (ICT's jawOpen weight;
0 for the others), ``mouth_open_mm`` (lip gap iBUG 62-66 on the true head), ``noise_sigma_mm``.
Scan i of ``ict_neutral``, ``ict_expression`` and ``ict_eye_hole`` with one seed is the same
identity and skin (``synth.make_scan``'s random stream up to the sampling), so the three are
paired by identity; pose, unit and junk differ (their draws follow data-dependent ones). ICT sets
add the demo keys (``vertices`` base topology, ``vertices_closed``, ``ear_landmarks``,
``identity``...) and ``vertices_neutral`` (same identity, no expression: the mouth-stabilization
target); ``ict_eye_hole`` adds ``eye_hole`` and ``eye_hole_radius_mm``. ``jaw_contour`` (m, 3)
is the jaw polyline to score the jaw against (``jaw_contour_error_mm``): for Surrey the model's
35 contour vertices on the true surface (``SurreyModel.jaw_contour_vertices``), for ICT the 17
jaw landmarks, for MeshMonk empty. Surrey sets add ``model_vertices``/``model_faces`` (the
3,448-vertex head), ``scan_from_model`` and ``alpha``.

Scanning (the synthetic sets; the demo generator's helpers are called, not copied): dense
samples of the true surface (ICT: 160k over head, eyeballs and teeth as the demo; Surrey: 100k
over the Loop-subdivided face, ~0.6 mm apart), holes (ICT: nostrils, under the chin, behind the
ears, random occlusions; Surrey: nostrils, under the chin, a hairline cut 25-50 mm above the
brows with p=0.6, 1-3 occlusions of 8-20 mm radius kept 5 mm off the inner 51), sensor noise
N(0, sigma) along the normal with sigma ~ U(0.08, 0.25) mm per scan, colour noise 4/255,
screened Poisson (depth 8, density-trimmed, trimmed 2.5 mm from the data: a new topology,
75-150k vertices), junk (``synth.add_junk``: floating blobs, duplicated and unreferenced
vertices, non-manifold fins, degenerate faces), a uniform random rotation, a N(0, 200 mm)
translation and the unit mm, cm or m.

Example::

    from pipeline.data.sources import (EVAL_SETS, DEV_SEED, ensure_clean, eval_set_dir, make_eval_set,
                                       load_ground_truth, set_available, jaw_contour_error_mm)
    for name in EVAL_SETS:
        if not set_available(name):
            continue                                          # e.g. no ../shared in a fresh clone
        dirs = make_eval_set(name, eval_set_dir(name, DEV_SEED), n=3, seed=DEV_SEED)
        for scan_dir, clean_status in zip(dirs, ensure_clean(dirs)):
            gt = load_ground_truth(scan_dir)
            L_mm = gt["landmarks68"] * gt["to_mm"]            # raw frame in mm (NaN where undefined)
            # ... run a stage on clean_status, map its points back to the raw frame, then e.g.
            # jaw_contour_error_mm(points_raw[:17], gt)
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import trimesh

from ..core.io import read_json, save_mesh, save_npz, write_bytes, write_json, write_text
from . import synth

log = logging.getLogger("scan3dmm.data")

ROOT = Path(__file__).resolve().parents[2]
MESHMONK_DIR = Path(os.environ.get("SCAN3DMM_MESHMONK", ROOT.parent / "shared" / "data" / "meshmonk"))
MESHMONK_IBUG = (39, 42, 30, 48, 54)  # DemoFaceLandmarks.csv rows: endocanthion r/l, pronasale, cheilion r/l

# Seeds disjoint from the demo datasets the benchmarks use (0; 1 = the landmark calibration; 5, 7).
DEV_SEED = 1201
REPORT_SEED = 1202
GENERATOR_VERSION = 2  # bump when every set's scans change: folders made by another version are remade
# Bump one set's scans only. surrey_painted 1: photo noise on the texture; 2 (and
# surrey_expression 1): skin tones from the Monk Skin Tone scale.
SET_REVISION = {"surrey_painted": 2, "surrey_expression": 1}

# Monk Skin Tone scale (Google, 2022; CC-BY 4.0), tones 3-9 of 10: the skin colour of the painted
# Surrey faces is interpolated along it (synth's demo palette draws R, G, B independently, which
# also gives greenish skin; kept there for the demo scans' bit-identity).
MONK_SKIN_TONES = np.array([[0xF7, 0xEA, 0xD0], [0xEA, 0xDA, 0xBA], [0xD7, 0xBD, 0x96], [0xA0, 0x7E, 0x56],
                            [0x82, 0x5C, 0x43], [0x60, 0x41, 0x34], [0x3A, 0x31, 0x2A]], float)

EVAL_SETS = {
    "ict_neutral": "ICT heads from the demo generator (neutral, a third with the jaw slightly open), "
                   "noise, holes, junk, any pose, mm/cm/m; OBJ/PLY vertex colours",
    "ict_expression": "ICT heads with expression mixes of ICT's 53 shapes (smile, grimace/mouthStretch, "
                      "jawOpen, brows, squint, mixed; random weights), scanned like the demo; the neutral "
                      "head of the same identity is in the ground truth",
    "ict_eye_hole": "ICT demo heads with a scanner hole (16-20 mm radius) across one eye "
                    "(specular eye, glasses); scan i of the three ICT sets is the same identity (paired)",
    "surrey": "Surrey Face Model identities (real-scan PCA, no ICT modes), neutral, grey (no colour), "
              "Loop-densified, sampled + Poisson, noise, holes, hair cut-off, junk, any pose, mm/cm/m",
    "surrey_painted": "Surrey identities painted (skin with variation, brows, lips, eye whites/iris/pupil, "
                      "lash lines from the iBUG points); even scans PLY with vertex colours, odd scans "
                      "OBJ+MTL+PNG texture baked through the Surrey texcoords",
    "surrey_expression": "Surrey identities with the 6 Surrey expressions (anger, disgust, fear, happiness, "
                         "sadness, surprise with open mouth; weight 0.7-1.0), painted, vertex colours",
    "meshmonk": "the real MeshMonk DemoFace_10K.obj (mm, no colour) with its 5 reference points "
                "(iBUG 39, 42, 30, 48, 54; the other 63 NaN); one scan",
}
_SET_CODE = {name: i + 1 for i, name in enumerate(EVAL_SETS)}  # a per-set stream for the random numbers


@dataclass
class EvalScan:
    scan_id: str
    mesh: trimesh.Trimesh            # raw scan, own units and pose
    ext: str                          # "obj" or "ply"
    ground_truth: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    raw_bytes: bytes | None = None    # a real scan is written byte-exact (MeshMonk)


def set_available(name: str) -> bool:
    """False when the set's source data is absent (Surrey model, MeshMonk face)."""
    if name not in EVAL_SETS:
        raise KeyError(f"unknown evaluation set {name!r} (have {', '.join(EVAL_SETS)})")
    if name.startswith("surrey"):
        from .surrey import surrey_available

        return surrey_available()
    if name == "meshmonk":
        return (MESHMONK_DIR / "DemoFace_10K.obj").is_file() and (MESHMONK_DIR / "DemoFaceLandmarks.csv").is_file()
    return True


def eval_set_dir(name: str, seed: int = DEV_SEED, root: str | Path | None = None) -> Path:
    """The shared cache folder of a set: ``root/<name>-<seed>`` with ``root`` the environment's
    ``SCAN3DMM_EVALSETS`` or ``/tmp/scan3dmm-evalsets``, so the benchmarks reuse each other's
    scans (never inside the repository: Surrey-derived data must not be committed)."""
    root = Path(root or os.environ.get("SCAN3DMM_EVALSETS", "/tmp/scan3dmm-evalsets"))
    return root / f"{name}-{int(seed)}"


def scan_ids(n: int) -> list[str]:
    return [f"s{i:03d}" for i in range(n)]


def ground_truth_path(scan_dir: str | Path) -> Path:
    scan_dir = Path(scan_dir)
    return scan_dir.parent.parent / "ground_truth" / scan_dir.name / "ground_truth.npz"


def load_ground_truth(scan_dir: str | Path) -> dict:
    """The ground truth of a scan folder from ``make_eval_set`` as a dict (0-d string arrays -> str)."""
    p = ground_truth_path(scan_dir)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no ground truth for scan folder {scan_dir}")
    with np.load(p, allow_pickle=False) as z:
        out = {}
        for k in z.files:
            a = z[k]
            out[k] = str(a) if a.dtype.kind == "U" and a.ndim == 0 else a
    return out


# --------------------------------------------------------------------------------------------
# Helpers shared by the sets


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid 4x4 ``T`` minimising sum |T src - dst|^2 over the rows finite in both (Kabsch:
    ``geometry.rigid.fit_similarity`` without scale)."""
    from ..geometry.rigid import fit_similarity

    ok = np.isfinite(src).all(1) & np.isfinite(dst).all(1)
    R, t, _ = fit_similarity(src[ok], dst[ok], scale=False)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _apply(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return np.asarray(X, float) @ T[:3, :3].T + T[:3, 3]


def _pose(rng: np.random.Generator, units=("mm", "cm", "m")) -> tuple[np.ndarray, str]:
    """Random similarity scan = s R x_mm + s t (uniform rotation, t ~ N(0, 200 mm)), as the demo."""
    unit = units[int(rng.integers(len(units)))]
    s = synth.UNITS[unit]
    R = synth.random_rotation(rng)
    t = rng.normal(scale=200.0, size=3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, s * t
    return T, unit


def _mouth_open_mm(L: np.ndarray, to_mm) -> float:
    """Lip gap: distance between the inner-lip midpoints iBUG 62 and 66 (NaN if undefined)."""
    return float(np.linalg.norm(L[62] - L[66]) * float(to_mm))


def _expression_arrays(expr: dict) -> dict:
    names = sorted(expr)
    return {"expression_names": np.array(names, dtype=str),
            "expression_weights": np.array([float(expr[k]) for k in names], float)}


# --------------------------------------------------------------------------------------------
# ICT sets (the demo generator with its options)

# Expression mixes: a leading action per scan (cycled over the index so a handful of scans
# covers all) plus 2 small random extras. Names are ICT-FaceKit's (ARKit-style) shapes.
ICT_MIXES = ("smile", "grimace", "jaw_open", "brows", "squint", "mixed")
_ICT_EXTRAS = ("browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "cheekPuff_L", "cheekPuff_R",
               "cheekSquint_L", "cheekSquint_R", "mouthDimple_L", "mouthDimple_R", "mouthFrown_L", "mouthFrown_R",
               "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L", "mouthPress_R", "mouthPucker",
               "mouthRollLower", "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L",
               "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L", "noseSneer_R", "jawOpen",
               "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R")


def ict_expression_mix(rng: np.random.Generator, kind: str) -> dict:
    """Random ICT expression weights for one of ``ICT_MIXES``."""
    u = rng.uniform
    w: dict[str, float] = {}
    if kind == "smile":
        a = u(0.5, 1.0)
        lo = a * u(0.6, 1.0)  # asymmetric smiles too
        w.update(mouthSmile_L=a, mouthSmile_R=lo) if rng.random() < 0.5 else w.update(mouthSmile_L=lo, mouthSmile_R=a)
        w.update(cheekSquint_L=u(0, 0.5) * a, cheekSquint_R=u(0, 0.5) * a)
    elif kind == "grimace":
        w.update(mouthStretch_L=u(0.5, 1.0), mouthStretch_R=u(0.5, 1.0), mouthLowerDown_L=u(0, 0.5),
                 mouthLowerDown_R=u(0, 0.5), noseSneer_L=u(0, 0.4), noseSneer_R=u(0, 0.4))
    elif kind == "jaw_open":
        w.update(jawOpen=u(0.35, 0.8), mouthFunnel=u(0, 0.3))
    elif kind == "brows":
        if rng.random() < 0.5:
            w.update(browInnerUp_L=u(0.5, 1.0), browInnerUp_R=u(0.5, 1.0), browOuterUp_L=u(0.3, 1.0),
                     browOuterUp_R=u(0.3, 1.0))
        else:
            w.update(browDown_L=u(0.5, 1.0), browDown_R=u(0.5, 1.0))
    elif kind == "squint":
        w.update(eyeSquint_L=u(0.5, 1.0), eyeSquint_R=u(0.5, 1.0), cheekSquint_L=u(0.2, 0.7),
                 cheekSquint_R=u(0.2, 0.7))
    elif kind == "mixed":
        for name in rng.choice(_ICT_EXTRAS, size=4, replace=False):
            w[str(name)] = u(0.3, 0.8)
    else:
        raise KeyError(f"unknown ICT expression mix {kind!r} (have {ICT_MIXES})")
    for name in rng.choice([n for n in _ICT_EXTRAS if n not in w], size=2, replace=False):
        w[str(name)] = u(0.0, 0.3)
    return {k: float(v) for k, v in w.items()}


def _make_ict(name: str, index: int, seed: int) -> EvalScan:
    from ..face.base_model import load_base

    base = load_base()
    rng = np.random.default_rng([seed, index, _SET_CODE[name]])
    kw, extra = {}, {}
    if name == "ict_expression":
        kind = ICT_MIXES[index % len(ICT_MIXES)]
        kw["expression"] = ict_expression_mix(rng, kind)
        extra["expression_mix"] = kind
    elif name == "ict_eye_hole":
        kw["eye_hole"] = ("right", "left")[int(rng.integers(2))]
        kw["eye_hole_radius_mm"] = float(rng.uniform(16.0, 20.0))
    s = synth.make_scan(index, seed=seed, base=base, **kw)
    gt = dict(s.ground_truth)
    expr = kw.get("expression") or ({"jawOpen": float(gt["jaw_open"])} if float(gt["jaw_open"]) > 0 else {})
    gt.update(_expression_arrays(expr))
    gt.update({
        "source": "ict", "set": name, "vertices_neutral": gt["vertices_closed"],
        "surface_vertices": gt["vertices"], "surface_faces": np.asarray(base.faces, np.int64),
        "surface_face_mask": np.asarray(base.face_mask, bool), "scan_from_base_source": "exact",
        "jaw_contour": gt["landmarks68"][:17], "mouth_open_mm": _mouth_open_mm(gt["landmarks68"], gt["to_mm"]),
    })
    ext = "obj" if index % 2 == 0 else "ply"
    metrics = {"unit": s.unit, "group": s.group, "injected": s.injected, "expression": expr, **extra,
               "noise_sigma_mm": float(gt["noise_sigma_mm"])}
    if "eye_hole" in gt:
        metrics.update(eye_hole=gt["eye_hole"], eye_hole_radius_mm=gt["eye_hole_radius_mm"])
    return EvalScan(s.scan_id, s.mesh, ext, gt, metrics)


# --------------------------------------------------------------------------------------------
# Surrey sets


@dataclass
class SurreyScanConfig:
    subdivisions: int = 2              # Loop subdivisions of the 3,448-vertex model: 54k-vertex true surface
    n_points: int = 100_000            # samples on the face before Poisson (~0.6 mm spacing)
    poisson_depth: int = 8
    density_quantile: float = 0.03
    noise_mm: tuple = (0.08, 0.25)     # sensor noise sigma range along the normal (as the demo)
    hair_cut_probability: float = 0.6  # forehead cut at a random hairline
    hair_cut_above_brows_mm: tuple = (25.0, 50.0)
    texture_size: int = 1024
    junk: bool = True


_SURREY_CACHE: dict = {}


def _surrey():
    from .surrey import load_surrey

    if "model" not in _SURREY_CACHE:
        _SURREY_CACHE["model"] = load_surrey()
    return _SURREY_CACHE["model"]


def _loop(V: np.ndarray, F: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Loop subdivision (trimesh); the first ``len(V)`` output vertices are the input vertices
    moved by the even-vertex rule, so vertex indices of the model stay valid."""
    return trimesh.remesh.subdivide_loop(V, F, iterations=iterations)


def _inside(points2: np.ndarray, poly2: np.ndarray) -> np.ndarray:
    return synth._inside_polygon_2d(points2, poly2)


def surrey_face_mask(V: np.ndarray, sfm, L: np.ndarray) -> np.ndarray:
    """Face region on a Surrey head in its model frame (y up, +z front): inside the frontal
    (x-y) outline of the jaw contour polyline, closed across the top between the temples."""
    jaw = V[sfm.jaw_contour_vertices, :2]
    return _inside(V[:, :2], np.r_[jaw, jaw[:1]])


def paint_face_points(P: np.ndarray, L: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """RGB (float 0-255) of points ``P`` of a face in a frontal model frame (y up, +z front) from
    its 68 landmarks ``L`` (NaN allowed on the jaw and inner mouth corners): skin, brows, lips and
    lash lines by ``synth.paint_head`` (called on ``P`` + the landmarks), re-toned to a skin colour
    drawn along ``MONK_SKIN_TONES``, then the eye opening
    between the lash lines: sclera, iris (radius ``synth.IRIS_RADIUS_MM`` about the opening's
    centre, clipped by the lids), darker limbus, pupil."""
    tone = float(rng.uniform(0, len(MONK_SKIN_TONES) - 1))
    k = min(int(tone), len(MONK_SKIN_TONES) - 2)
    skin_rgb = MONK_SKIN_TONES[k] + (tone - k) * (MONK_SKIN_TONES[k + 1] - MONK_SKIN_TONES[k])
    Lf = L.copy()
    bad = ~np.isfinite(Lf).all(1)
    Lf[bad] = Lf[8] if np.isfinite(Lf[8]).all() else np.nanmean(Lf, axis=0)
    X = np.r_[np.asarray(P, float), Lf]
    head = SimpleNamespace(landmarks68=np.arange(len(P), len(X)), vertex_group=np.zeros(len(X), int))
    col = synth.paint_head(head, X, rng).astype(float)[: len(P)]
    # Re-tone: paint_head's skin (the median colour, most points are skin) -> the drawn tone; brows,
    # lips and lash lines keep their ratios to the skin.
    col *= skin_rgb / np.maximum(np.median(col, axis=0), 1.0)
    iris_rgb = rng.uniform(30, 110) * np.array([1.0, 0.8, 0.6])
    xy = P[:, :2]
    for upper, lower in (([36, 37, 38, 39], [39, 40, 41, 36]), ([42, 43, 44, 45], [45, 46, 47, 42])):
        E = Lf[upper + lower[1:3]]
        near = P[:, 2] > E[:, 2].min() - 6.0
        inside = near & _inside(xy, Lf[upper + lower[1:3], :2])
        inside &= synth._distance_to_polyline_2d(xy, Lf[upper, :2]) >= 1.0   # keep the lash line
        c = E[:, :2].mean(0)
        r = np.linalg.norm(xy - c, axis=1)
        eye = np.where(r < synth.PUPIL_RADIUS_MM, 0, np.where(r < synth.IRIS_RADIUS_MM, 1,
                       np.where(r < synth.IRIS_RADIUS_MM + synth.LIMBUS_MM, 2, 3)))
        pal = np.array([[15.0, 12.0, 12.0], iris_rgb, 0.6 * iris_rgb, [235.0, 235.0, 230.0]])
        col[inside] = pal[eye[inside]]
    return np.clip(col, 0, 255)


def _surrey_holes(pts: np.ndarray, nrm: np.ndarray, L: np.ndarray, rng, cfg: SurreyScanConfig) -> np.ndarray:
    """True for samples a scanner misses on a face (model frame): nostrils (downward-facing near
    the nose base), under the chin, a hairline cut across the forehead, 1-3 random occlusions
    (hair, hands) kept 5 mm clear of the inner-51 landmarks."""
    drop = np.zeros(len(pts), bool)
    for k in (31, 35):
        c = 0.5 * (L[k] + L[33]) + [0, 2.0, -4.0]
        drop |= (np.linalg.norm(pts - c, axis=1) < 7.0) & (nrm[:, 1] < -0.2)
    chin = L[8]  # SFM's chin point sits on the chin's lower curve: the hole starts 3 mm below it
    if rng.random() < 0.8:
        drop |= (pts[:, 1] < chin[1] - 3.0) & (nrm[:, 1] < -0.45)
    if rng.random() < cfg.hair_cut_probability:
        drop |= pts[:, 1] > L[17:27, 1].max() + rng.uniform(*cfg.hair_cut_above_brows_mm)
    inner = L[17:68][np.isfinite(L[17:68]).all(1)]
    for _ in range(int(rng.integers(1, 4))):
        c = pts[rng.integers(len(pts))]
        r = rng.uniform(8.0, 20.0)
        if np.linalg.norm(inner - c, axis=1).min() < r + 5.0:  # the face is small: keep off the inner 51
            continue
        drop |= np.linalg.norm(pts - c, axis=1) < r
    return drop


def _closest_on(Vs: np.ndarray, Fs: np.ndarray, X: np.ndarray):
    """Closest points of ``X`` on the triangle mesh (Vs, Fs): (triangle ids, barycentric (n, 3),
    distances), through ``geometry.closest.ClosestPointIndex``."""
    from ..geometry.closest import ClosestPointIndex

    d, tri, bary, _ = ClosestPointIndex(Vs, Fs).query(np.asarray(X, float))
    return tri, bary, d


def _bake_texture(UVd: np.ndarray, Vd: np.ndarray, L: np.ndarray, size: int, rng) -> np.ndarray:
    """A (size, size, 3) uint8 texture in OBJ convention (v up: row 0 is v = 1): each texel's 3D
    point on the face is interpolated linearly over the Delaunay triangulation of the dense UVs
    (the UV layout is one chart without flips), then painted by ``paint_face_points``, plus
    N(0, 4) photo noise per channel."""
    from scipy.interpolate import LinearNDInterpolator

    g = (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(g, 1.0 - g)
    q = np.c_[uu.ravel(), vv.ravel()]
    P = LinearNDInterpolator(UVd, Vd)(q)
    ok = np.isfinite(P).all(1)
    col = np.empty((len(q), 3))
    col[ok] = paint_face_points(P[ok], L, rng)
    col[~ok] = np.median(col[ok], axis=0)
    col += rng.normal(scale=4.0, size=col.shape)  # photo noise, as the vertex colours get
    return np.clip(col, 0, 255).astype(np.uint8).reshape(size, size, 3)


def _make_surrey(name: str, index: int, seed: int, cfg: SurreyScanConfig | None = None) -> EvalScan:
    from ..face.base_model import load_base
    from .surrey import EXPRESSION_NAMES

    cfg = cfg or SurreyScanConfig()
    sfm = _surrey()
    rng = np.random.default_rng([seed, index, _SET_CODE[name]])
    if name == "surrey_expression":
        ex = EXPRESSION_NAMES[index % len(EXPRESSION_NAMES)]
        V, info = sfm.sample(rng, expression=ex, expression_weight=float(rng.uniform(0.7, 1.0)))
    else:
        V, info = sfm.sample(rng)
    painted = name in ("surrey_painted", "surrey_expression")
    textured = name == "surrey_painted" and index % 2 == 1
    # True surface: the model head Loop-subdivided (smooth, ~54k vertices); model vertex
    # indices (iBUG map, contours) are the first vertices of the subdivided mesh.
    Vd, Fd = _loop(V, sfm.triangles, cfg.subdivisions)
    L = sfm.landmarks68(Vd[: sfm.n_vertices])
    true = trimesh.Trimesh(Vd, Fd, process=False)
    if painted:
        col = paint_face_points(Vd, L, np.random.default_rng([seed, index, _SET_CODE[name], 1]))
    else:
        col = np.full((len(Vd), 3), 180.0)
    pts, nrm, c = synth._sample(true, col, cfg.n_points, rng)
    drop = _surrey_holes(pts, nrm, L, rng, cfg)
    pts, nrm, c = pts[~drop], nrm[~drop], c[~drop]
    sigma = float(rng.uniform(*cfg.noise_mm))
    pts = pts + nrm * rng.normal(scale=sigma, size=(len(pts), 1))
    c = np.clip(c + rng.normal(scale=4.0, size=c.shape), 0, 255)
    surf = synth.poisson_surface(pts, nrm, c, cfg.poisson_depth, cfg.density_quantile)
    spacing = np.sqrt(true.area / len(pts))
    surf = synth._trim_far_from_data(surf, pts, max_dist=max(2.5, 3.0 * spacing))
    injected = {}
    if cfg.junk:
        surf, injected = synth.add_junk(surf, rng)
    T, unit = _pose(rng)
    Vs = np.asarray(surf.vertices, float)
    if textured:
        UVd, _ = _loop(np.c_[sfm.texcoords, np.zeros(sfm.n_vertices)], sfm.triangles, cfg.subdivisions)
        UVd = UVd[:, :2]
        from PIL import Image

        img = _bake_texture(UVd, Vd, L, cfg.texture_size, np.random.default_rng([seed, index, _SET_CODE[name], 1]))
        tri, bary, _ = _closest_on(Vd, Fd, Vs)
        uv = np.einsum("nk,nkc->nc", bary, UVd[Fd[tri]])
        # White diffuse (Kd 1, no specular): OBJ readers multiply map_Kd by Kd.
        mat = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(img), diffuse=(255, 255, 255, 255),
                                                     ambient=(255, 255, 255, 255), specular=(0, 0, 0, 255))
        mesh = trimesh.Trimesh(_apply(T, Vs), surf.faces, process=False, validate=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, material=mat))
        form = "obj+mtl+png"
    elif painted:
        mesh = trimesh.Trimesh(_apply(T, Vs), surf.faces, vertex_colors=surf.visual.vertex_colors, process=False,
                               validate=False)
        form = "vertex colours"
    else:
        mesh = trimesh.Trimesh(_apply(T, Vs), surf.faces, process=False, validate=False)
        form = "grey"
    # grey: OBJ/PLY alternating as the demo; painted: even PLY, odd OBJ (texture or vertex colours).
    ext = ("obj" if index % 2 == 0 else "ply") if name == "surrey" else ("ply" if index % 2 == 0 else "obj")
    base = load_base()
    model_from_base = np.linalg.inv(_kabsch(L[17:68], base.vertices[base.landmarks68][17:68]))
    jaw = Vd[sfm.jaw_contour_vertices]
    gt = {
        "source": "surrey", "set": name, "landmarks68": _apply(T, L), "jaw_contour": _apply(T, jaw),
        "surface_vertices": _apply(T, Vd), "surface_faces": np.asarray(Fd, np.int64),
        "surface_face_mask": surrey_face_mask(Vd, sfm, L),
        "model_vertices": _apply(T, V), "model_faces": np.asarray(sfm.triangles, np.int64),
        "alpha": info["alpha"], "scan_from_model": T, "scan_from_base": T @ model_from_base,
        "scan_from_base_source": "rigid Kabsch of the head's inner-51 landmarks to the ICT base head's",
        "unit": unit, "to_mm": 1.0 / synth.UNITS[unit], "noise_sigma_mm": sigma, "jaw_open": 0.0,
        "group": "surrey", "texture": form, **_expression_arrays(info["expression"]),
        "mouth_open_mm": _mouth_open_mm(L, 1.0),
    }
    metrics = {"unit": unit, "group": "surrey", "injected": injected, "expression": info["expression"],
               "noise_sigma_mm": sigma, "form": form}
    log.info("%s s%03d: %d vertices, %s, %s, %s, noise %.2f mm", name, index, len(mesh.vertices), unit, form,
             info["expression"] or "neutral", sigma)
    return EvalScan(f"s{index:03d}", mesh, ext, gt, metrics)


# --------------------------------------------------------------------------------------------
# MeshMonk


def _make_meshmonk(name: str, index: int, seed: int) -> EvalScan:
    from ..face.base_model import load_base
    from ..core.io import load_mesh

    if index != 0:
        raise ValueError("meshmonk has one scan (index 0)")
    obj = MESHMONK_DIR / "DemoFace_10K.obj"
    csv = MESHMONK_DIR / "DemoFaceLandmarks.csv"
    if not obj.is_file() or not csv.is_file():
        raise FileNotFoundError(f"MeshMonk demo face not found in {MESHMONK_DIR} (DemoFace_10K.obj, "
                                "DemoFaceLandmarks.csv; set SCAN3DMM_MESHMONK)")
    mesh = load_mesh(obj)
    ref = np.loadtxt(csv, delimiter=",")
    if ref.shape != (len(MESHMONK_IBUG), 3):
        raise ValueError(f"{csv}: expected {len(MESHMONK_IBUG)} rows of x,y,z, got {ref.shape}")
    L = np.full((68, 3), np.nan)
    L[list(MESHMONK_IBUG)] = ref
    base = load_base()
    model_from_base = np.linalg.inv(_kabsch(ref, base.vertices[base.landmarks68[list(MESHMONK_IBUG)]]))
    V = np.asarray(mesh.vertices, float)
    gt = {
        "source": "meshmonk", "set": name, "landmarks68": L, "surface_vertices": V,
        "surface_faces": np.asarray(mesh.faces, np.int64), "surface_face_mask": np.ones(len(V), bool),
        "scan_from_base": model_from_base, "scan_from_base_source": "rigid Kabsch of the 5 reference points",
        "jaw_contour": np.zeros((0, 3)), "unit": "mm", "to_mm": 1.0, "noise_sigma_mm": float("nan"),
        "jaw_open": 0.0, "group": "real", **_expression_arrays({}), "mouth_open_mm": float("nan"),
    }
    return EvalScan("s000", mesh, "obj", gt, {"unit": "mm", "group": "real", "file": str(obj)},
                    raw_bytes=obj.read_bytes())


# --------------------------------------------------------------------------------------------


def make_eval_scan(name: str, index: int, seed: int = DEV_SEED) -> EvalScan:
    """Scan ``index`` of evaluation set ``name`` with ``seed``, in memory (deterministic)."""
    if name not in EVAL_SETS:
        raise KeyError(f"unknown evaluation set {name!r} (have {', '.join(EVAL_SETS)})")
    if name.startswith("ict_"):
        return _make_ict(name, index, seed)
    if name.startswith("surrey"):
        return _make_surrey(name, index, seed)
    return _make_meshmonk(name, index, seed)


def _params(name: str, seed: int, index: int) -> dict:
    rev = SET_REVISION.get(name, 0)
    return {"set": name, "seed": int(seed), "index": int(index),
            "generator": GENERATOR_VERSION if not rev else f"{GENERATOR_VERSION}.{rev}"}


def write_eval_scan(name: str, index: int, folder: str | Path, seed: int = DEV_SEED) -> Path:
    """Make scan ``index`` and write it into ``folder`` (layout in the module docstring)."""
    from ..core.status import run_stage

    folder = Path(folder)
    sid = f"s{index:03d}"
    sdir = folder / "scans" / sid

    def work(st):
        s = make_eval_scan(name, index, seed)
        path = sdir / f"scan.{s.ext}"
        if s.raw_bytes is not None:
            write_bytes(path, s.raw_bytes)
        else:
            save_mesh(s.mesh, path)
        gdir = folder / "ground_truth" / sid
        save_npz(gdir / "ground_truth.npz", **s.ground_truth)
        summary = {**_params(name, seed, index), **s.metrics, "file": f"scans/{sid}/scan.{s.ext}",
                   "n_vertices": len(s.mesh.vertices), "n_faces": len(s.mesh.faces)}
        write_json(gdir / "ground_truth.json", summary)
        st.outputs = {"mesh": path.name}
        st.metrics = {k: v for k, v in summary.items() if k != "file"}

    run_stage("eval-data", sid, sdir, work)
    return sdir


def _is_current(folder: Path, name: str, seed: int, index: int) -> bool:
    from ..core.status import read_status

    sid = f"s{index:03d}"
    st, gj = folder / "scans" / sid / "status.json", folder / "ground_truth" / sid / "ground_truth.json"
    if not (st.is_file() and gj.is_file() and ground_truth_path(folder / "scans" / sid).is_file()):
        return False
    try:
        s = read_status(st)
        meta = read_json(gj)
    except Exception:  # noqa: BLE001 - an unreadable record is remade
        return False
    return bool(s.ok) and all(meta.get(k) == v for k, v in _params(name, seed, index).items()) \
        and (folder / "scans" / sid / s.outputs.get("mesh", "")).is_file()


def make_eval_set(name: str, folder: str | Path, n: int, seed: int = DEV_SEED) -> list[Path]:
    """Scans ``0..n-1`` of set ``name`` with ``seed`` in ``folder`` (one folder per scan,
    ``folder/scans/<id>``), each made only when missing or made with other parameters; also
    writes ``folder/manifest.csv`` and ``folder/eval_set.json``. ``meshmonk`` has one scan.
    Raises ``FileNotFoundError`` when the set's source data is absent (see ``set_available``)
    and ``ValueError`` when ``folder`` holds another set or seed."""
    import pandas as pd

    if name not in EVAL_SETS:
        raise KeyError(f"unknown evaluation set {name!r} (have {', '.join(EVAL_SETS)})")
    folder = Path(folder)
    if folder.resolve() == ROOT or ROOT in folder.resolve().parents:
        raise ValueError(f"{folder} is inside the repository {ROOT}: evaluation scans (Surrey-derived, "
                         "non-commercial) must be written outside it, e.g. eval_set_dir(name, seed)")
    if name == "meshmonk":
        n = min(n, 1)
    info = folder / "eval_set.json"
    if info.is_file():
        have = read_json(info)
        if have.get("set") != name or have.get("seed") != int(seed):
            raise ValueError(f"{folder} holds evaluation set {have.get('set')!r} seed {have.get('seed')}, "
                             f"not {name!r} seed {seed}: use another folder")
    write_json(info, {"set": name, "seed": int(seed), "generator": GENERATOR_VERSION,
                      "description": EVAL_SETS[name]})
    out = []
    for i in range(n):
        if not _is_current(folder, name, seed, i):
            write_eval_scan(name, i, folder, seed)
        out.append(folder / "scans" / f"s{i:03d}")
    rows = []
    for p in out:
        meta = read_json(ground_truth_path(p).with_suffix(".json"))
        rows.append({"scan_id": p.name, "file": meta["file"], "group": meta["group"], "sex": "",
                     "split": "test", "unit": meta["unit"]})
    write_text(folder / "manifest.csv", pd.DataFrame(rows).to_csv(index=False))
    return out


def surface_distance_mm(points: np.ndarray, gt: dict) -> tuple[np.ndarray, np.ndarray]:
    """Distance (mm) of raw-frame ``points`` to the true noise-free surface of ``gt`` and whether
    the closest surface point lies in the face region (all three vertices of its triangle in
    ``surface_face_mask``): a wrap or a landmark set scored against the surface, not a vertex
    correspondence."""
    tri, _, d = _closest_on(gt["surface_vertices"], gt["surface_faces"], np.asarray(points, float))
    on_face = np.asarray(gt["surface_face_mask"], bool)[np.asarray(gt["surface_faces"])[tri]].all(1)
    return d * float(gt["to_mm"]), on_face


def jaw_contour_error_mm(points: np.ndarray, gt: dict) -> np.ndarray:
    """Distance (mm) of raw-frame jaw points (e.g. iBUG 0-16) to the ground-truth jaw contour
    polyline ``gt["jaw_contour"]`` (Surrey: the model's contour vertices on the true surface;
    ICT: the 17 jaw landmarks; MeshMonk: none, all NaN). Point-to-segment distance, min over
    the segments."""
    P = np.asarray(points, float)
    J = np.asarray(gt["jaw_contour"], float)
    if len(J) < 2:
        return np.full(len(P), np.nan)
    a, b = J[:-1], J[1:]
    ab = b - a
    t = np.clip(np.einsum("psk,sk->ps", P[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(P[:, None] - q, axis=2).min(1) * float(gt["to_mm"])


def ensure_clean(scan_dirs: list[str | Path]) -> list[Path]:
    """Clean each scan folder of ``make_eval_set`` into ``<folder>/clean/<id>`` (``scan3dmm
    clean`` with default parameters) when missing; returns the clean ``status.json`` paths, the
    layout ``ensure_clean_scans`` gives the demo benchmarks."""
    from ..clean.cli import clean_one
    from ..clean.repair import CleanParams

    out = []
    for d in map(Path, scan_dirs):
        cdir = d.parent.parent / "clean" / d.name
        if not (cdir / "status.json").exists():
            clean_one(str(d / "status.json"), str(cdir), CleanParams(), record_failure=True, scan_id=d.name)
        out.append(cdir / "status.json")
    return out


__all__ = ["EVAL_SETS", "DEV_SEED", "REPORT_SEED", "EvalScan", "set_available", "make_eval_set", "make_eval_scan",
           "write_eval_scan", "ensure_clean", "eval_set_dir", "surface_distance_mm", "jaw_contour_error_mm",
           "ground_truth_path", "load_ground_truth", "ict_expression_mix", "ICT_MIXES", "paint_face_points",
           "SurreyScanConfig", "MESHMONK_DIR", "MESHMONK_IBUG"]
