"""Wrap one scan: shape-prior fit, then optimal-step non-rigid ICP (thesis section 4.4).

Landmark error must not bias the final surface (detected landmarks are off by ~2 mm inside the
face and ~5 mm on the jaw contour, and the similarity they define is off by degrees and
percent): landmarks, weighted by their confidence (``landmarks.json``) and with the jaw contour
scaled down (silhouette points), steer only the first rounds of the prior fit and the coarsest
NICP level. The prior is then fitted, with a similarity pose, to dense robust point-to-plane
correspondences (iterated, normal/boundary rejection, Geman-McClure weights; ``prior``), and the
fine NICP level follows the dense term alone.

Expressions (issue 12): the prior fits ICT's 53 expression blendshapes with the identity modes,
weights box-constrained to [0, 1] with a small ridge and a lasso (``prior.fit_shape_prior``), so a
smiling or grimacing scan starts NICP from a face with its expression instead of an identity bent
to imitate it; the weights are recorded (``WrapResult.prior``, ``metrics["expressions"]``,
``wrap.npz``) and the stabilizer removes them.

``Wrapper`` holds the settings and the template's factorizations (so a process wrapping many
scans factorizes once); ``Wrapper.wrap(mesh, landmarks)`` returns a ``WrapResult``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.base_model import load_base
from .correspondence import ScanSurface
from .frames import ScanLandmarks
from .nicp import OptimalStepNICP
from .prior import fit_shape_prior

log = logging.getLogger("scan3dmm.wrap")

# Fitted registrations (their factorizations) shared by every Wrapper of this process.
_NICP_CACHE: dict = {}

DEFAULTS = {
    "prior_modes": 100,            # identity modes in the initial fit (0: none, NICP alone)
    "prior_iterations": 10,
    # Landmarks steer the first prior rounds only (weight 20 decaying to the final weight over
    # ``prior_landmark_iterations``), then dense rounds: detected landmarks are off by
    # millimetres, the dense term with the shape prior places the face better once roughly there.
    "prior_landmark_weight": 0.02,
    "prior_landmark_iterations": 4,
    "prior_fit_pose": True,        # fit a similarity with the modes (the landmark alignment is rough)
    "prior_robust_mm": 0.5,        # Geman-McClure scale of the dense point-to-plane residuals
    "prior_sigma_mm": 1.0,         # noise of one dense row against the N(0,1) mode prior
    # Expressions fitted with the identity (``prior.fit_shape_prior``): ICT's 53 ARKit-style
    # blendshapes, weights box-constrained to [0, 1], with a weak ridge lambda_e ||e||^2.
    "prior_expressions": "all",
    "prior_expression_bounds": [0.0, 1.0],
    "prior_expression_prior": 0.1,
    # Lasso lambda_1 sum e_k on the (non-negative) weights. Dev seed 1201, GT landmarks, face mean
    # (0 / 10 / 30): ICT expression 0.200 / 0.177 / 0.212 mm, neutral 0.211 / 0.181 / 0.175,
    # neutral + bumps 0.99 / 0.75 / 0.77 (without it, eyeLookIn + eyeLookOut and brow weights
    # near 1 imitate the bumps).
    "prior_expression_l1": 10.0,
    # Four stiffness levels after the prior, down to alpha 0.3 (issue 12: alpha 1 stopped too
    # stiff for heads outside the ICT span). Dev seed 1201, GT landmarks, [10, 1] -> [10, 3, 1, 0.3]:
    # Surrey heads surface error 0.170 -> 0.093 mm mean (p95 0.41 -> 0.14), scan-to-wrap p95
    # 0.48 -> 0.21; real MeshMonk face scan-to-wrap p95 1.10 -> 0.49, surface 0.93 -> 0.60;
    # ICT + bumps 0.75 -> 0.73; in-span ICT heads pay 0.18 -> 0.22 mm (p95 0.43 -> 0.59: a
    # softer last level lets vertices slide along the surface). Landmarks only at the coarse
    # level: the finer levels follow the dense term alone.
    "stiffness": [10.0, 3.0, 1.0, 0.3],
    "landmark_weight": [3.0, 0.0, 0.0, 0.0],
    "max_distance_mm": [10.0, 5.0, 3.0, 3.0],
    "max_iter": 5,
    "max_angle_deg": 90.0,
    "boundary_rings": 1,
    "reject_boundary": True,
    "jaw_landmark_scale": 0.5,     # iBUG jaw points follow the silhouette: trust them less
    "ear_landmark_scale": 1.0,
    "refactor_fraction": None,     # None: template factorizations (fast); f: re-weight per level
}

# NICP alone (no shape prior, for heads outside the ICT span): a longer coarse-to-fine schedule
# starting stiffer, with a decaying landmark weight, replaces the prior's placement. (Re-weighting,
# ``refactor_fraction``, measured 1.68 vs 1.71 mm on the demo scans at 4x the time: not used.)
NICP_ALONE = {
    "prior_modes": 0,
    "stiffness": [100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0],
    "landmark_weight": [10.0, 8.0, 6.0, 5.0, 4.0, 3.0, 3.0],
    "max_distance_mm": [20.0, 15.0, 10.0, 8.0, 5.0, 4.0, 3.0],
    "max_iter": 8,
}


def face_core_mask(base) -> np.ndarray:
    """Base vertices of the face proper: the face group inside the box of the iBUG landmarks
    (jaw-contour width + 5 mm, chin - 10 mm up to the brows + 30 mm for the forehead, in front of
    the jaw contour's back end - 5 mm). A face-only
    scan (MeshMonk, Surrey) covers this region but not the head, neck or ears of the template."""
    V = base.vertices.astype(float)
    L = V[base.landmarks68]
    x0, x1 = L[:17, 0].min() - 5.0, L[:17, 0].max() + 5.0
    y0, y1 = L[8, 1] - 10.0, L[17:27, 1].max() + 30.0
    z0 = L[:17, 2].min() - 5.0  # in front of the ears
    return (base.face_mask & (V[:, 0] >= x0) & (V[:, 0] <= x1) & (V[:, 1] >= y0) & (V[:, 1] <= y1)
            & (V[:, 2] >= z0))


@dataclass
class WrapResult:
    vertices: np.ndarray       # base topology, base frame, mm
    distance: np.ndarray       # per-vertex distance to the scan surface (mm)
    valid: np.ndarray          # per-vertex accepted match in the last iteration
    prior: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)


class Wrapper:
    def __init__(self, **params):
        unknown = set(params) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"unknown wrap parameters: {sorted(unknown)}")
        # Without a prior (prior_modes 0) the NICP-alone schedule is the default; explicit values win.
        defaults = {**DEFAULTS, **NICP_ALONE} if params.get("prior_modes", DEFAULTS["prior_modes"]) == 0 else DEFAULTS
        self.params = {**defaults, **params}
        self.base = load_base()
        self.face_core = face_core_mask(self.base)

    def landmark_index(self, with_ears: bool) -> tuple[np.ndarray, np.ndarray]:
        b, p = self.base, self.params
        idx = [b.landmarks68]
        scale = [np.where(np.arange(68) < 17, p["jaw_landmark_scale"], 1.0)]
        if with_ears:
            idx.append(b.ear_landmarks.reshape(-1))
            scale.append(np.full(b.ear_landmarks.size, p["ear_landmark_scale"]))
        return np.concatenate(idx), np.concatenate(scale)

    def nicp(self, with_ears: bool) -> OptimalStepNICP:
        p = self.params
        key = (with_ears, *(repr(p[k]) for k in ("stiffness", "landmark_weight", "max_iter", "max_distance_mm",
                                               "max_angle_deg", "boundary_rings", "reject_boundary", "jaw_landmark_scale",
                                               "ear_landmark_scale", "refactor_fraction")))
        if key not in _NICP_CACHE:
            idx, scale = self.landmark_index(with_ears)
            _NICP_CACHE[key] = OptimalStepNICP(
                stiffness=p["stiffness"], landmark_weight=p["landmark_weight"], max_iter=p["max_iter"],
                max_distance_mm=p["max_distance_mm"], max_angle_deg=p["max_angle_deg"],
                boundary_rings=p["boundary_rings"], reject_boundary=p["reject_boundary"],
                refactor_fraction=p["refactor_fraction"]).fit(self.base.vertices, self.base.faces, idx, scale)
        return _NICP_CACHE[key]

    def wrap(self, vertices: np.ndarray, faces: np.ndarray, lms: ScanLandmarks) -> WrapResult:
        """Register the base head onto a scan given in the base frame (mm)."""
        t0 = time.perf_counter()
        p = self.params
        with_ears = lms.ears_base is not None and len(lms.ears_base) == self.base.ear_landmarks.size
        targets = np.r_[lms.base68, lms.ears_base] if with_ears else lms.base68
        conf = np.r_[lms.confidence68, lms.ears_confidence] if with_ears else lms.confidence68
        idx, _ = self.landmark_index(with_ears)
        init, coef = None, {}
        surface = ScanSurface(vertices, faces, p["boundary_rings"])
        if p["prior_modes"] > 0:
            _, scale = self.landmark_index(with_ears)
            init, coef = fit_shape_prior(self.base, surface, targets, n_modes=p["prior_modes"],
                                         iterations=p["prior_iterations"], landmark_confidence=conf * scale,
                                         landmark_weight=p["prior_landmark_weight"],
                                         landmark_iterations=p["prior_landmark_iterations"],
                                         fit_pose=p["prior_fit_pose"], robust_mm=p["prior_robust_mm"],
                                         sigma_mm=p["prior_sigma_mm"], expressions=p["prior_expressions"],
                                         expression_bounds=p["prior_expression_bounds"],
                                         expression_prior=p["prior_expression_prior"],
                                         expression_l1=p["prior_expression_l1"],
                                         landmark_index=idx, max_distance_mm=p["max_distance_mm"][0])
        t_prior = time.perf_counter() - t0
        res = self.nicp(with_ears).register(vertices, faces, targets, conf, init_vertices=init, surface=surface)
        d = res.distance
        lm_err = np.linalg.norm(res.vertices[idx] - targets, axis=1)
        metrics = {
            "seconds_prior": round(t_prior, 3), "seconds_nicp": round(res.seconds - res.setup_seconds, 3),
            "seconds_factorize": round(res.setup_seconds, 3),
            "matched_fraction": float(res.valid.mean()),
            "matched_fraction_face": float(res.valid[self.face_core].mean()),
            "distance_median_mm": float(np.median(d[res.valid])) if res.valid.any() else float("nan"),
            "distance_p95_mm": float(np.percentile(d[res.valid], 95)) if res.valid.any() else float("nan"),
            "landmark_error_mean_mm": float(np.average(lm_err, weights=np.maximum(conf, 1e-9))),
            "jaw_open_prior": float(coef.get("jawOpen", float("nan"))) if coef else None,
            # Expression weights the prior found (those above 0.01; all are in wrap.npz): the
            # stabilizer removes them to give the neutral face.
            "expressions": {k: round(float(v), 4) for k, v in coef.items()
                            if k in self.base.expression_names and abs(v) > 0.01},
            # The similarity the prior fit added to the landmark alignment (its error, for QA).
            "prior_scale": float(coef["scale"]) if "scale" in coef else None,
            "prior_rotation_deg": float(coef["rotation_deg"]) if "rotation_deg" in coef else None,
            "iterations": len(res.iterations), "with_ears": bool(with_ears),
        }
        # A face-only scan leaves the template's head and neck unmatched: judge the face proper.
        if metrics["matched_fraction_face"] < 0.5:
            from ..core.status import StageError

            raise StageError(f"wrap matched only {100 * metrics['matched_fraction_face']:.0f}% of the template's face "
                             f"({100 * metrics['matched_fraction']:.0f}% of all of it) to the scan "
                             "(landmarks or alignment wrong?)")
        return WrapResult(res.vertices, d, res.valid, coef, metrics)
