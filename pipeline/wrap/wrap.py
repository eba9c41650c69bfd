"""Wrap one scan: shape-prior fit, then optimal-step non-rigid ICP (thesis section 4.4).

Landmark error must not bias the final surface (detected landmarks are off by ~2 mm inside the
face and ~5 mm on the jaw contour, and the similarity they define is off by degrees and
percent): landmarks, weighted by their confidence (``landmarks.json``) and with the jaw contour
scaled down (silhouette points), steer only the first rounds of the prior fit and the coarsest
NICP level. The prior is then fitted, with a similarity pose, to dense robust point-to-plane
correspondences (iterated, normal/boundary rejection, Geman-McClure weights; ``pipeline.face.prior``), and the
fine NICP level follows the dense term alone.

Expressions (issue 12): the prior fits ICT's 53 expression blendshapes with the identity modes,
weights box-constrained to [0, 1] with a small ridge and a lasso (``prior.fit_shape_prior``), so a
smiling or grimacing scan starts NICP from a face with its expression instead of an identity bent
to imitate it; the weights are recorded (``WrapResult.prior``, ``metrics["expressions"]``,
``wrap.npz``) and the stabilizer removes them.

``Wrapper(**settings).fit()`` holds the settings and the template; the template's
factorizations are cached per setting (bounded LRU, so a process wrapping many scans factorizes
once); ``Wrapper.wrap(vertices, faces, landmarks)`` returns a ``WrapResult``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from ..face.base_model import load_base
from ..geometry.topology import vertex_normals
from ..face.prior import fit_shape_prior
from ..face.surface import ScanSurface
from .frames import ScanLandmarks
from .nicp import OptimalStepNICP, coherent_warp

log = logging.getLogger("scan3dmm.wrap")

# Fitted registrations (their factorizations, ~0.3 s and ~100 MB a level on the ICT head) shared
# by the Wrappers of this process, least recently used first out: a process wrapping many scans
# with one setting factorizes once, a benchmark comparing settings keeps only the last few.
_NICP_CACHE: "OrderedDict[tuple, OptimalStepNICP]" = OrderedDict()
NICP_CACHE_SIZE = 4

# The stiffness schedule with a shape prior. Four levels down to alpha 0.3 (issue 12: alpha 1
# stopped too stiff for heads outside the ICT span). Dev seed 1201, GT landmarks, [10, 1] ->
# [10, 3, 1, 0.3]: Surrey heads surface error 0.170 -> 0.093 mm mean (p95 0.41 -> 0.14),
# scan-to-wrap p95 0.48 -> 0.21; real MeshMonk face scan-to-wrap p95 1.10 -> 0.49, surface 0.93
# -> 0.60; ICT + bumps 0.75 -> 0.73; in-span ICT heads pay 0.18 -> 0.22 mm (p95 0.43 -> 0.59: a
# softer last level lets vertices slide along the surface). Landmarks only at the coarse level:
# the finer levels follow the dense term alone.
# Scan->template correspondences (``backward_weight``), point-to-point (issue 12 round 6, not kept):
# chosen on the dev seed
# (1201, GT landmarks, mu 0 / 0.5 / 1 / 2 at alpha 1, 0.3: ICT expression head face mean 0.217 /
# 0.213 / 0.211 / 0.210 mm, neutral 0.217 -> 0.211, + bumps 0.676 -> 0.676 and 0.952 -> 0.952),
# on the report seed (1202, 3 heads a set) mu 2 gains 0.003-0.005 mm in the ICT face means but
# loses in p95 (ICT neutral 0.484 -> 0.491, expression 0.541 -> 0.561), in the wrapped landmark
# vertices (0.24 -> 0.30 mm: the point-to-point pull of the scan samples slides vertices) and on
# Surrey heads (0.086 -> 0.092), for +1.1-1.4 s CPU a scan; it halves the scan-to-wrap p95 on
# MeshMonk (0.487 -> 0.243) and leaves the bump rows (0.829 -> 0.825) (reports/bench/wrap.md).
# Point-to-plane scan->template rows (the template point moves towards the scan sample along the
# scan normal only; no tangential pull), mu 4 at alpha 1, 0.3, the default: dev seed ICT
# expression 0.217 -> 0.202 mm (p95 0.592 -> 0.556), neutral 0.217 -> 0.204 (0.628 -> 0.601),
# + bumps 0.676 -> 0.669 and 0.952 -> 0.942 (mu 2: 0.205, 0.207, 0.671, 0.944); report seed: every
# ICT row better by 0.006-0.014 mm, but every Surrey row worse (surface 0.078 -> 0.084, p95 0.098
# -> 0.126 on s000), which the dev choice (ICT sets only) did not see: an option, off
# (``Wrapper(backward_weight=[0, 0, 4, 4])``), pending a dev run with the Surrey sets.
PRIOR_SCHEDULE = {
    "stiffness": [10.0, 3.0, 1.0, 0.3],
    "landmark_weight": [3.0, 0.0, 0.0, 0.0],
    "max_distance_mm": [10.0, 5.0, 3.0, 3.0],
    "max_iter": 5,
}

# NICP alone (no shape prior, for heads outside the ICT span): a longer coarse-to-fine schedule
# starting stiffer, with a decaying landmark weight, replaces the prior's placement. (Re-weighting,
# ``refactor_fraction``, measured 1.68 vs 1.71 mm on the demo scans at 4x the time: not used.)
NICP_ALONE = {
    "stiffness": [100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0],
    "landmark_weight": [10.0, 8.0, 6.0, 5.0, 4.0, 3.0, 3.0],
    "max_distance_mm": [20.0, 15.0, 10.0, 8.0, 5.0, 4.0, 3.0],
    "max_iter": 8,
}


NICP_KEYS = ("stiffness", "landmark_weight", "max_iter", "max_distance_mm", "max_angle_deg", "boundary_rings",
             "reject_boundary", "jaw_landmark_scale", "ear_landmark_scale", "refactor_fraction", "landmark_robust_mm",
             "backward_weight", "backward_samples", "projection_smoothness", "projection_iterations",
             "backward_point_to_plane")


def _hashable(v):
    """A cache key part: lists/tuples as tuples of floats, scalars as they are."""
    if isinstance(v, (list, tuple, np.ndarray)):
        return tuple(float(x) for x in v)
    return v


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
    prior_vertices: np.ndarray | None = None  # the shape-prior fit NICP started from (base frame, mm)


class Wrapper:
    """Wrap scans with the base head: shape-prior fit, NICP, optional tangential relaxation
    (scikit-learn convention: hyper-parameters in ``__init__``, ``fit()`` loads the template and
    returns self, fitted state in ``base_``, ``face_core_``, ``params_``; ``wrap(...)`` registers
    one scan and returns a ``WrapResult``).

    Shape prior (``pipeline.face.prior.fit_shape_prior``): ``prior_modes`` identity modes (0:
    none, NICP alone with the ``NICP_ALONE`` schedule); landmarks steer the first
    ``prior_landmark_iterations`` rounds (weight 20 decaying to ``prior_landmark_weight``), then
    dense rounds (detected landmarks are off by millimetres, the dense term with the prior places
    the face better once roughly there); ``prior_fit_pose`` fits a similarity with the modes (the
    landmark alignment is rough); ``prior_robust_mm`` the Geman-McClure scale of the dense
    point-to-plane residuals, ``prior_sigma_mm`` the noise of one dense row against the N(0, 1)
    mode prior. Expressions: ICT's 53 ARKit-style blendshapes (``prior_expressions``), weights
    box-constrained to ``prior_expression_bounds`` with a weak ridge ``prior_expression_prior``
    and a lasso ``prior_expression_l1`` (dev seed 1201, GT landmarks, face mean for lambda_1 0 /
    10 / 30: ICT expression 0.200 / 0.177 / 0.212 mm, neutral 0.211 / 0.181 / 0.175, neutral +
    bumps 0.99 / 0.75 / 0.77; without it, eyeLookIn + eyeLookOut and brow weights near 1 imitate
    the bumps).

    NICP (``nicp.OptimalStepNICP``): ``stiffness``, ``landmark_weight``, ``max_distance_mm``,
    ``max_iter`` per level (None: ``PRIOR_SCHEDULE``, or ``NICP_ALONE`` without a prior);
    ``jaw_landmark_scale`` (iBUG jaw points follow the silhouette: trusted less),
    ``ear_landmark_scale``, ``refactor_fraction`` (None: template factorizations; f: re-weight
    per level), ``landmark_robust_mm`` (Geman-McClure landmark weights, None: off),
    ``backward_weight`` (scan->template correspondences per level, None: off; ``backward_samples``
    scan samples; ``backward_point_to_plane`` along the scan normal only), ``projection_smoothness``
    (final per-vertex projection with a Laplacian term,
    None: off; ``projection_iterations`` rounds).
    Relaxation (``relax.tangential_relax``): ``relax_iterations`` (0: off) towards the Laplacian
    coordinates of ``relax_reference`` ("prior" fit or "template"), step ``relax_step``.
    Motion-coherence warp (``nicp.coherent_warp``, issue 12 round 7): ``warp_beta_mm`` (None: off)
    the Gaussian kernel width of a smooth displacement field fitted between the prior and NICP
    (control points on the face proper, ``face_core_``), ``warp_smoothness`` its RKHS-norm weight,
    ``warp_iterations`` closest-point rounds, ``warp_robust_mm`` its Geman-McClure scale. Dev seed
    1201 (2 heads a set, GT landmarks), off -> beta 25 mm, lambda 30: ICT neutral + bumps 0.724 ->
    0.660 mm (p95 1.615 -> 1.408), expression + bumps 0.799 -> 0.736 (1.743 -> 1.624), Surrey 0.094
    -> 0.093, but in-span ICT neutral 0.201 -> 0.215 and expression 0.223 -> 0.227 (lambda 100:
    0.692, 0.771, 0.206, 0.224; beta 40, lambda 30: 0.680, 0.772, 0.210, 0.225). Report seed 1202:
    bumps 0.825 / 1.947 -> 0.755 / 1.704 and 0.784 / 1.826 -> 0.733 / 1.833 (targets 0.5 / 1.5 not
    met; from the true head the warp + NICP reach 0.24 / 0.63: the prior's own sliding is what is
    left), in-span ICT +0.008..0.012, Surrey -0.001, MeshMonk landmark vertices 3.10 -> 3.05 (stage
    3.05), +0.8-2.6 s CPU a scan. Off by default (``scripts/bench_wrap.py`` runs it as ``new``;
    reports/bench/wrap.md).
    """

    def __init__(self, prior_modes=100, prior_iterations=10, prior_landmark_weight=0.02, prior_landmark_iterations=4,
                 prior_fit_pose=True, prior_robust_mm=0.5, prior_sigma_mm=1.0, prior_expressions="all",
                 prior_expression_bounds=(0.0, 1.0), prior_expression_prior=0.1, prior_expression_l1=10.0,
                 stiffness=None, landmark_weight=None, max_distance_mm=None, max_iter=None, max_angle_deg=90.0,
                 boundary_rings=1, reject_boundary=True, jaw_landmark_scale=0.5, ear_landmark_scale=1.0,
                 refactor_fraction=None, landmark_robust_mm=None, backward_weight=None, backward_samples=20000,
                 projection_smoothness=None, projection_iterations=2, backward_point_to_plane=True,
                 relax_iterations=0, relax_reference="prior",
                 relax_step=0.5, warp_beta_mm=None, warp_smoothness=30.0, warp_iterations=5, warp_robust_mm=2.0):
        self.prior_modes = prior_modes
        self.prior_iterations = prior_iterations
        self.prior_landmark_weight = prior_landmark_weight
        self.prior_landmark_iterations = prior_landmark_iterations
        self.prior_fit_pose = prior_fit_pose
        self.prior_robust_mm = prior_robust_mm
        self.prior_sigma_mm = prior_sigma_mm
        self.prior_expressions = prior_expressions
        self.prior_expression_bounds = prior_expression_bounds
        self.prior_expression_prior = prior_expression_prior
        self.prior_expression_l1 = prior_expression_l1
        self.stiffness = stiffness
        self.landmark_weight = landmark_weight
        self.max_distance_mm = max_distance_mm
        self.max_iter = max_iter
        self.max_angle_deg = max_angle_deg
        self.boundary_rings = boundary_rings
        self.reject_boundary = reject_boundary
        self.jaw_landmark_scale = jaw_landmark_scale
        self.ear_landmark_scale = ear_landmark_scale
        self.refactor_fraction = refactor_fraction
        self.landmark_robust_mm = landmark_robust_mm
        self.backward_weight = backward_weight
        self.backward_samples = backward_samples
        self.projection_smoothness = projection_smoothness
        self.projection_iterations = projection_iterations
        self.backward_point_to_plane = backward_point_to_plane
        self.relax_iterations = relax_iterations
        self.relax_reference = relax_reference
        self.relax_step = relax_step
        self.warp_beta_mm = warp_beta_mm
        self.warp_smoothness = warp_smoothness
        self.warp_iterations = warp_iterations
        self.warp_robust_mm = warp_robust_mm

    @classmethod
    def param_names(cls) -> list[str]:
        return [k for k in inspect.signature(cls.__init__).parameters if k != "self"]

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in self.param_names()}

    def fit(self, base=None):
        """Load the template (``base``, default the package's base head) and resolve the schedule."""
        if self.relax_reference not in ("prior", "template"):
            raise ValueError(f"relax_reference must be 'prior' or 'template', got {self.relax_reference!r}")
        p = self.get_params()
        schedule = NICP_ALONE if p["prior_modes"] == 0 else PRIOR_SCHEDULE
        if p["stiffness"] is not None and p["backward_weight"] is None:
            p["backward_weight"] = [0.0] * len(p["stiffness"])  # a schedule of one's own: no backward rows
        p.update({k: schedule[k] for k in schedule if p[k] is None})
        if p["prior_expression_bounds"] is not None:
            p["prior_expression_bounds"] = [float(b) for b in p["prior_expression_bounds"]]
        self.params_ = p
        self.base_ = load_base() if base is None else base
        self.face_core_ = face_core_mask(self.base_)
        # The template's identity in the factorization cache: a digest of its mesh.
        self.template_key_ = hashlib.sha1(np.ascontiguousarray(self.base_.vertices).tobytes()
                                          + np.ascontiguousarray(self.base_.faces).tobytes()).hexdigest()
        return self

    def landmark_index(self, with_ears: bool) -> tuple[np.ndarray, np.ndarray]:
        b, p = self.base_, self.params_
        idx = [b.landmarks68]
        scale = [np.where(np.arange(68) < 17, p["jaw_landmark_scale"], 1.0)]
        if with_ears:
            idx.append(b.ear_landmarks.reshape(-1))
            scale.append(np.full(b.ear_landmarks.size, p["ear_landmark_scale"]))
        return np.concatenate(idx), np.concatenate(scale)

    def nicp(self, with_ears: bool) -> OptimalStepNICP:
        p = self.params_
        key = (self.template_key_, bool(with_ears), *(_hashable(p[k]) for k in NICP_KEYS))
        if key in _NICP_CACHE:
            _NICP_CACHE.move_to_end(key)
        else:
            idx, scale = self.landmark_index(with_ears)
            _NICP_CACHE[key] = OptimalStepNICP(
                stiffness=p["stiffness"], landmark_weight=p["landmark_weight"], max_iter=p["max_iter"],
                max_distance_mm=p["max_distance_mm"], max_angle_deg=p["max_angle_deg"],
                boundary_rings=p["boundary_rings"], reject_boundary=p["reject_boundary"],
                refactor_fraction=p["refactor_fraction"],
                landmark_robust_mm=p["landmark_robust_mm"], backward_weight=p["backward_weight"],
                backward_samples=p["backward_samples"], projection_smoothness=p["projection_smoothness"],
                projection_iterations=p["projection_iterations"],
                backward_point_to_plane=p["backward_point_to_plane"]).fit(self.base_.vertices, self.base_.faces, idx, scale)
            while len(_NICP_CACHE) > NICP_CACHE_SIZE:
                _NICP_CACHE.popitem(last=False)
        return _NICP_CACHE[key]

    PRIOR_KEYS = ("prior_modes", "prior_iterations", "prior_landmark_weight", "prior_landmark_iterations",
                  "prior_fit_pose", "prior_robust_mm", "prior_sigma_mm", "prior_expressions", "prior_expression_bounds",
                  "prior_expression_prior", "prior_expression_l1", "boundary_rings", "jaw_landmark_scale",
                  "ear_landmark_scale")

    def prior_key(self) -> str:
        """The settings the shape-prior fit depends on (two Wrappers with the same key fit the same
        prior on the same scan; ``max_distance_mm[0]`` enters too)."""
        p = self.params_
        return json.dumps([p[k] for k in self.PRIOR_KEYS] + [float(p["max_distance_mm"][0])], default=str)

    def wrap(self, vertices: np.ndarray, faces: np.ndarray, lms: ScanLandmarks, prior=None) -> WrapResult:
        """Register the base head onto a scan given in the base frame (mm). ``prior``: the
        ``(prior_vertices, prior)`` of an earlier ``WrapResult`` on the same scan and landmarks by a
        Wrapper with the same ``prior_key()`` (a benchmark comparing NICP settings), reused instead
        of fitted again."""
        if not hasattr(self, "params_"):
            raise RuntimeError("Wrapper is not fitted: call Wrapper(...).fit() before wrap()")
        t0, c0 = time.perf_counter(), time.process_time()
        p = self.params_
        with_ears = lms.ears_base is not None and len(lms.ears_base) == self.base_.ear_landmarks.size
        targets = np.r_[lms.base68, lms.ears_base] if with_ears else lms.base68
        conf = np.r_[lms.confidence68, lms.ears_confidence] if with_ears else lms.confidence68
        idx, _ = self.landmark_index(with_ears)
        init, coef = None, {}
        surface = ScanSurface(vertices, faces, p["boundary_rings"])
        if prior is not None:
            init, coef = prior
        elif p["prior_modes"] > 0:
            _, scale = self.landmark_index(with_ears)
            init, coef = fit_shape_prior(self.base_, surface, targets, n_modes=p["prior_modes"],
                                         iterations=p["prior_iterations"], landmark_confidence=conf * scale,
                                         landmark_weight=p["prior_landmark_weight"],
                                         landmark_iterations=p["prior_landmark_iterations"],
                                         fit_pose=p["prior_fit_pose"], robust_mm=p["prior_robust_mm"],
                                         sigma_mm=p["prior_sigma_mm"], expressions=p["prior_expressions"],
                                         expression_bounds=p["prior_expression_bounds"],
                                         expression_prior=p["prior_expression_prior"],
                                         expression_l1=p["prior_expression_l1"],
                                         landmark_index=idx, max_distance_mm=p["max_distance_mm"][0])
        t_prior, c_prior = time.perf_counter() - t0, time.process_time() - c0
        start, warp_info = init, None
        if p["warp_beta_mm"] and init is not None:
            start, warp_info = coherent_warp(init, self.base_.faces, surface, beta_mm=p["warp_beta_mm"],
                                             smoothness=p["warp_smoothness"], iterations=p["warp_iterations"],
                                             max_distance_mm=p["max_distance_mm"][0], max_angle_deg=p["max_angle_deg"],
                                             robust_mm=p["warp_robust_mm"], region=self.face_core_)
        res = self.nicp(with_ears).register(vertices, faces, targets, conf, init_vertices=start, surface=surface)
        if p["relax_iterations"] > 0:
            from .relax import tangential_relax

            ref = init if (p["relax_reference"] == "prior" and init is not None) else self.base_.vertices
            V = tangential_relax(res.vertices, self.base_.faces, ref, surface, res.valid, p["relax_iterations"],
                                 p["relax_step"], p["max_distance_mm"][-1])
            _, valid, dist = surface.match(V, vertex_normals(V, self.base_.faces.astype(np.int64)),
                                           p["max_distance_mm"][-1], p["max_angle_deg"])
            res = dataclasses.replace(res, vertices=V, valid=valid, distance=dist)
        d = res.distance
        lm_err = np.linalg.norm(res.vertices[idx] - targets, axis=1)
        metrics = {
            "seconds_prior": round(t_prior, 3), "cpu_seconds_prior": round(c_prior, 3), "seconds_nicp": round(res.seconds - res.setup_seconds, 3),
            "seconds_factorize": round(res.setup_seconds, 3),
            "matched_fraction": float(res.valid.mean()),
            "matched_fraction_face": float(res.valid[self.face_core_].mean()),
            "distance_median_mm": float(np.median(d[res.valid])) if res.valid.any() else float("nan"),
            "distance_p95_mm": float(np.percentile(d[res.valid], 95)) if res.valid.any() else float("nan"),
            "landmark_error_mean_mm": float(np.average(lm_err, weights=np.maximum(conf, 1e-9))),
            "jaw_open_prior": float(coef.get("jawOpen", float("nan"))) if coef else None,
            # Expression weights the prior found (those above 0.01; all are in wrap.npz): the
            # stabilizer removes them to give the neutral face.
            "expressions": {k: round(float(v), 4) for k, v in coef.items()
                            if k in self.base_.expression_names and abs(v) > 0.01},
            # The similarity the prior fit added to the landmark alignment (its error, for QA).
            "prior_scale": float(coef["scale"]) if "scale" in coef else None,
            "prior_rotation_deg": float(coef["rotation_deg"]) if "rotation_deg" in coef else None,
            "iterations": len(res.iterations), "with_ears": bool(with_ears),
        }
        if warp_info is not None:
            metrics["coherent_warp"] = warp_info
        # A face-only scan leaves the template's head and neck unmatched: judge the face proper.
        if metrics["matched_fraction_face"] < 0.5:
            from ..core.status import StageError

            raise StageError(f"wrap matched only {100 * metrics['matched_fraction_face']:.0f}% of the template's face "
                             f"({100 * metrics['matched_fraction']:.0f}% of all of it) to the scan "
                             "(landmarks or alignment wrong?)")
        return WrapResult(res.vertices, d, res.valid, coef, metrics, init)
