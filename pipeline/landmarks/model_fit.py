"""The model fit as a regulariser of the detections (thesis section 4.5.4; issue 12).

The base model (ICT identity modes, the chosen expression shapes and a similarity) is fitted to
the aligned scan by the house's shape-prior registration (``pipeline.face.prior.fit_shape_prior``
with its own defaults: robust point-to-plane, the detections steering its first rounds), and its
landmark vertices are blended with the detections point by point:

    p_i = (1 - w_i) d_i + w_i m_i,    w_i = w  (``weight``)

with ``w_i = 0`` on the jaw unless ``jaw_fit`` (iBUG's jaw is the outline of a frontal picture,
ICT's 17 jaw vertices lie on the mandible), optionally a Cauchy gate on the model-detection gap
``w_i = w / (1 + (|m_i - d_i| / g)^2)`` (``gate_mm``: the outlier test, a point where the scan is
outside the model's span keeps its detection), ``w_i = 1`` where the model landmark lies farther
than ``hole_mm`` from the scan (over a hole: no surface to lift a detection onto) and ``p_i = m_i``
for points no view saw. The blended points are snapped to the scan (not those over a hole) and
the landmark similarity is estimated again from the inner 51.
"""
from __future__ import annotations

import logging

import numpy as np

from ..face.base_model import INNER51, JAW
from .align import robust_umeyama

log = logging.getLogger("scan3dmm.landmarks")


def fit_model_landmarks(base, vertices: np.ndarray, faces: np.ndarray, detected_base: np.ndarray,
                        confidence: np.ndarray, expressions="no_eyes") -> np.ndarray:
    """(68, 3) the fitted model's landmark vertices (base frame) for detections ``detected_base``
    (base frame, NaN for unseen points) on the scan (``vertices`` already in the base frame).
    ``expressions``: ICT's expression shapes fitted with the identity ("no_eyes": without the
    14 eyelid/gaze shapes; "all"; a tuple of names; None: jawOpen only, unbounded). Raises
    ``ValueError`` / ``LinAlgError`` when the fit fails."""
    from ..face.prior import fit_shape_prior
    from ..face.surface import ScanSurface

    seen = np.isfinite(detected_base).all(axis=1)   # a point no view could lift is not a target
    surface = ScanSurface(np.asarray(vertices, float), np.asarray(faces))
    ex = expressions
    if ex == "no_eyes":
        ex = tuple(n for n in base.expression_names if not n.startswith("eye"))
    kw = {} if ex is None else {"expressions": ex, "expression_bounds": (0.0, 1.0)}
    fitted, _ = fit_shape_prior(base, surface, detected_base[seen], landmark_confidence=confidence[seen],
                                landmark_index=np.asarray(base.landmarks68)[seen], **kw)
    if not np.isfinite(fitted).all():
        raise ValueError("the model fit diverged")
    return fitted[base.landmarks68]


def blend_weights(model68: np.ndarray, detected: np.ndarray, weight: float, jaw_fit: bool = False,
                  gate_mm: float = 0.0, hole: np.ndarray | None = None) -> np.ndarray:
    """(68,) per-point model weights ``w_i`` of the module docstring."""
    w = np.full(68, float(weight))
    if gate_mm > 0:
        dis = np.linalg.norm(model68 - np.nan_to_num(detected), axis=1)
        w = w / (1.0 + (dis / gate_mm) ** 2)
    if not jaw_fit:
        w[JAW] = 0.0
    if hole is not None:
        w = np.where(hole, 1.0, w)
    return w


def refine_by_model(result, surface_mesh, snap_to, base, weight: float = 0.5, jaw_fit: bool = False,
                    hole_mm: float = 3.0, gate_mm: float = 0.0, expressions="no_eyes"):
    """``result`` (a ``LandmarkResult``) with its landmarks blended with the fitted model's
    (module docstring), snapped, re-aligned; ``result.diagnostics["model68"]`` holds the model's
    landmark vertices (scan frame). A fit that fails leaves the detections as they are (logged)."""
    sim = result.similarity
    detected = sim.apply(result.landmarks68)
    seen = np.isfinite(detected).all(axis=1)
    try:
        model68 = fit_model_landmarks(base, sim.apply(np.asarray(surface_mesh.vertices, float)),
                                      np.asarray(surface_mesh.faces), detected, result.confidence68, expressions)
    except (ValueError, IndexError, np.linalg.LinAlgError) as exc:
        log.warning("model fit failed (%s); keeping the detections", exc)
        return result
    inv = sim.inverse()
    result.diagnostics["model68"] = inv.apply(model68)   # scan frame (benchmark diagnosis, landmarks.json)
    hole = np.zeros(68, bool)
    if hole_mm > 0:
        # A model landmark farther than ``hole_mm`` from the scan lies over a hole (an eye the
        # scanner missed): no detection can be lifted there (its views put it on the rim), so
        # the model alone places it and it is not snapped onto the rim (as the ears do).
        hole = snap_to(inv.apply(model68)).distance > hole_mm
    w = blend_weights(model68, detected, weight, jaw_fit, gate_mm, hole)
    # the model fills what no view saw (its confidence stays the detection's, ~0)
    blend = np.where(seen[:, None], (1.0 - w[:, None]) * np.nan_to_num(detected) + w[:, None] * model68, model68)
    snap = snap_to(inv.apply(blend))
    if hole.any():
        snap.points[hole] = inv.apply(blend[hole])
        result.confidence68 = np.where(hole, 0.5 * result.confidence68, result.confidence68)
        log.info("model fit: %d landmarks over a hole keep the model's position", int(hole.sum()))
    target = base.vertices[base.landmarks68].astype(float)
    sim2, _ = robust_umeyama(snap.points[INNER51], target[INNER51])
    moved = np.linalg.norm(snap.points[seen] - result.landmarks68[seen], axis=1)
    log.info("model fit: landmarks moved %.2f mm (median), %d filled, inner-51 rms %.2f -> %.2f mm",
             float(np.median(moved)), int((~seen).sum()), sim.rms, sim2.rms)
    result.landmarks68, result.triangles68, result.barycentric68, result.similarity = (
        snap.points, snap.triangles, snap.barycentric, sim2)
    return result
