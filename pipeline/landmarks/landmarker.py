"""``ScanLandmarker``: 68 iBUG + 12 ear landmarks on any head scan (thesis section 4.5.4).

Steps (each timed in ``LandmarkResult.timings``; the estimator follows scikit-learn:
``ScanLandmarker(**params).fit(mesh_mm)`` returns the estimator, the result is ``result_``, a
``LandmarkResult`` dataclass, with ``landmarks68_``, ``confidence68_``, ``similarity_`` and
``ears_`` beside it):

1. **views**: the scan (mm) is rendered from ``n_views`` (42) cameras on a Fibonacci sphere
   around its robust centre, on a vertex-clustered copy (cheap to render, same look), at
   ``view_size`` (256) px without anti-aliasing (the head fills the view, so the face is still
   well above the detector's 80 px window). dlib's HOG detector scores each view at the four
   quarter-turn image rotations (a camera roll is an image rotation about the principal point,
   so rolls cost no render).
2. **roll**: on the best-scoring views the roll is searched in ``roll_step`` (18) degree steps
   (+-2 steps around the quarter turn). Each candidate's 68 points are lifted to 3D and aligned
   to the base landmarks: a detection whose inner-51 residual exceeds ``max_rms`` (10 mm) or
   whose scale is implausible is no face (HOG fires on bald occiputs and spheres). The best
   camera is the best-scoring valid one; none valid -> "no face in 42 views, best score ...".
3. **detect**: a tighter view on the found face; 68-point shape predictor; each point lifted
   with the depth buffer and snapped to the surface as (triangle, barycentric)
   (``backproject``); the jaw contour is lifted to the front-most surface near it.
4. **align**: robust Umeyama similarity of the inner 51 points onto the base landmarks;
   **prealign**: one re-render/re-detect round from the base frame's canonical frontal camera
   and a second alignment, so the refinement starts from a frontal view whatever sphere camera
   won.
5. **refine**: the scan is seen from the base frame's canonical frontal camera plus small
   orbits around it (the camera is moved by the inverse similarity, which renders exactly what
   the aligned scan would show); points are re-detected in every view and lifted. Coloured
   scans are seen both in colour and in grey shading. dlib's landmark convention differs from
   the base mesh's landmark vertices (brows low on grey renders, eyelid points on the eyeball,
   the jaw on the silhouette), so each modality's points get a per-point **convention offset**
   (base frame) and the modalities' multi-view medians are fused (``fuse_modalities``) with
   per-point inverse-variance weights (the table's noise plus this scan's spread over views; a
   modality far off the other and from the mean face is dropped for that point); offsets and
   noise come from ``convention``: calibrated once on held-out
   synthetic scans (dataset seed 1; the demo's is 0) and stored, never on the scan itself.
   When the stored table does not match the settings, ``calibration`` calibrates instead on
   renders of the base head: grey, and for the colour modality the base wearing the scan's
   colours transferred through the alignment (session 1's method; that transfer carries the
   scan's own feature positions onto the base, so the offset partly cancels the scan's
   evidence). Untextured scans (grey renders only) keep the base-head grey calibration: on the
   real MeshMonk scan the table's grey offsets, learned on the synthetic scans'
   Poisson-reconstructed eyes, did worse (benchmark). The fused points are snapped to the surface and the similarity is
   estimated again from the inner 51. The jaw 17 never enter the alignment: their silhouette
   positions depend on the view; they get their own offset and a lower confidence.
   With ``brow_prior`` > 0 (0 by default since issue 12) the brows are then averaged with the
   shape model's prediction from the other inner landmarks (``shape_prior``).
   **Untextured scans** (``cavity`` > 0, issue 12): a second modality renders the scan with
   curvature (accessibility) shading at ``cavity`` mm (``geometric.cavity_colors``): the eye
   fissures, lid creases, the lip line, nostrils and alar creases turn dark as in a photograph,
   where plain Lambert shading of a grey surface hardly shows them; it is calibrated on the base
   head shaded the same way (cached like the grey calibration) and the two modalities' views
   share one median.
6. **geometric** (``geometric`` parameters, issue 12): points the surface itself defines are
   moved onto their feature within a few mm of the fused detection (``geometric``: the
   cheilion as the pit of an integral mean-curvature estimate, the pronasale as the most
   anterior point), and the alignment redone.
7. **model_fit** (``model_fit`` module): the base model is fitted to the aligned scan (the
   house's shape-prior registration, with ``fit_expressions``) and its landmark vertices are
   blended with the detections (``model_fit`` weight); with ``fit_gate_mm`` a point's model
   weight falls off where model and detection disagree (a scan outside the model's span);
   points no view saw are filled by the model, and so are points whose model position lies
   farther than ``hole_mm`` from the scan (over a hole: no surface to lift a detection onto).
8. **ears**: see ``ears`` and ``ear_icp`` (3D registration of the base ear region, ECC fallback).

Confidence per point in [0, 1]: from the spread over the kept views (``1 / (1 + (spread/2
mm)^2)``), times 0.5 for points recovered from background pixels.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..face.base_model import INNER51, JAW, load_base
from ..clean.working import cluster_decimate
from ..core.process import set_aside_from_gc
from ..core.progress import progress
from ..core.render import MeshRenderer
from ..core.status import StageError
from . import cameras as cam
from ..geometry.rigid import Similarity
from .align import robust_umeyama
from .backproject import SurfaceSnapper, lift, lift_landmarks
from .cameras import pose_to_scan, robust_sphere
from .detect import NO_FACE, apply_affine, detect_face, predict_landmarks, rotate_image
from .fusion import fuse_modalities, view_spread

log = logging.getLogger("scan3dmm.landmarks")


@dataclass
class LandmarkResult:
    landmarks68: np.ndarray          # (68, 3) on the scan surface, scan (clean mm) frame
    confidence68: np.ndarray         # (68,)
    triangles68: np.ndarray          # (68,) triangle on the scan
    barycentric68: np.ndarray        # (68, 3)
    similarity: Similarity           # scan mm -> base frame
    ears: np.ndarray | None = None   # (12, 3) scan frame
    ear_confidence: np.ndarray | None = None
    ear_names: list = field(default_factory=list)
    ear_kinds: list = field(default_factory=list)   # per ear: which method of the fallback order
    view_scores: np.ndarray | None = None   # (n_views,) best detector score per view
    view_images: list = field(default_factory=list)  # small RGB renders of the 42 views
    best_view: int = -1
    roll_deg: float = 0.0
    refine_scores: list = field(default_factory=list)
    frontal_image: np.ndarray | None = None  # canonical frontal render
    frontal_uv: np.ndarray | None = None     # (68, 2) detections in it
    ear_images: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    initial68: np.ndarray | None = None      # single-view landmarks before refinement (baseline)
    detected68: np.ndarray | None = None     # the landmarks before the model fit (detections alone)
    diagnostics: dict = field(default_factory=dict)  # per-view refinement points (benchmark diagnosis)

    @property
    def landmarks68_base(self) -> np.ndarray:
        return self.similarity.apply(self.landmarks68)


def vertex_colors_of(mesh) -> np.ndarray | None:
    """Per-vertex RGB of a scan from vertex colours or its texture (None when it has neither):
    ``core.colour.vertex_colours`` (wedge UVs, so seams and several materials are right)."""
    from ..core.colour import vertex_colours

    return vertex_colours(mesh)


# Geometric refinement of the default method (issue 12; chosen on the evaluation sets' DEV_SEED,
# scripts/bench_landmarks.py): the two mouth corners as surface pits and the pronasale as the
# most anterior point along the landmark frame's forward axis within 6 mm (dev, with the fit:
# pronasale Surrey grey / painted / expression 2.28 / 2.41 / 2.13 -> 1.80 / 1.28 / 1.03 mm,
# MeshMonk 2.08 -> 1.02; ICT neutral 0.76 -> 0.84, inner-51 +0.00-0.01). The other rules of
# ``geometric`` (eye corners, subnasale, alar base, carried lids and lips, symmetry) moved the
# dev inner-51 by <= 0.03 mm either way or cost the ICT sets and are off.
GEOMETRIC = {"points": (48, 54, 30), "scale_mm": 3.0, "search_mm": 3.0, "nose_search_mm": 6.0, "carry": False}


class ScanLandmarker:
    """Estimator: ``fit(mesh_mm)`` -> self, with ``result_`` (``LandmarkResult``) and its
    ``landmarks68_``, ``confidence68_``, ``similarity_``, ``ears_`` (module docstring).

    Parameters are the method's knobs; none depends on a particular scan. Earlier methods
    and development variants are named baselines of ``scripts/bench_landmarks.py`` (the method
    landed before issue 12 is ``cavity=0, geometric=None, fit_expressions=None, hole_mm=0,
    jaw_fit=True, brow_prior=0.5``).
    """

    def __init__(self, n_views: int = 42, view_size: int = 256, detect_size: int = 512, roll_step: float = 18.0,
                 refine_orbits=((0, 0), (12, 0), (-12, 0), (0, 8), (0, -8)), face_fill: float = 0.5,
                 threshold: float = -0.5, render_voxel: float = 1.0, n_candidates: int = 6, max_rms: float = 10.0,
                 scale_range=(0.5, 2.0), detect_scale: float = 1.0, use_color: bool = True, calibrate: bool = True,
                 convention_table=None, brow_prior: float = 0.0, cavity: float = 2.5, geometric=GEOMETRIC,
                 model_fit: float = 0.5, fit_gate_mm: float = 0.0, fit_expressions="no_eyes", hole_mm: float = 3.0,
                 jaw_fit: bool = False, ears: bool = True, ear_method: str = "icp", keep_images: bool = True):
        self.n_views = n_views
        self.view_size = view_size
        self.detect_size = detect_size
        self.roll_step = roll_step
        self.refine_orbits = tuple(tuple(o) for o in refine_orbits)
        self.face_fill = face_fill
        self.threshold = threshold
        self.render_voxel = render_voxel
        self.n_candidates = n_candidates
        self.max_rms = max_rms
        self.scale_range = tuple(scale_range)
        # the refinement views' face box is found on the image scaled by this (``detect_in_view``)
        self.detect_scale = float(detect_scale)
        self.use_color = use_color
        self.calibrate = calibrate
        # the stored detector-convention table (``convention``; None: the shipped one)
        self.convention_table = convention_table
        # weight of the shape model's brows (``shape_prior``); 0 since issue 12: ICT's brows sit
        # 2.9 mm above Surrey's, and the prior moved the brows away from them (dev with the fit:
        # Surrey grey / painted / expressions 2.97 / 3.35 / 2.62 -> 2.88 / 3.26 / 2.59 mm, ICT
        # expressions 1.49 -> 1.31; scripts/bench_landmarks.py)
        self.brow_prior = float(brow_prior)
        # Untextured scans: scale (mm) of the curvature-shaded second modality (0: off).
        self.cavity = float(cavity)
        # ``geometric.GeometricRefiner`` parameters (dict) applied after the fusion, or None.
        self.geometric = None if geometric is None else dict(geometric)
        if not 0.0 <= float(model_fit) <= 1.0:
            raise ValueError(f"model_fit must be in [0, 1], got {model_fit!r}")
        self.model_fit = float(model_fit)    # weight of the fitted model's landmarks (``model_fit``)
        # Model-fit gate (mm, 0: off): a point's model weight falls off with the distance
        # between the fitted model's landmark and the detection (``model_fit.blend_weights``).
        self.fit_gate_mm = float(fit_gate_mm)
        # Expression shapes fitted with the identity (``fit_shape_prior``'s ``expressions``,
        # weights in [0, 1]; "all": ICT's 53; "no_eyes": without the 14 eyelid/gaze shapes, which
        # on the dev sets did no better and move the lids freely); None: jawOpen only.
        self.fit_expressions = fit_expressions
        # Model landmarks farther than this from the scan (mm) lie over a hole and keep the
        # model's position; 0: off.
        self.hole_mm = float(hole_mm)
        # The 17 jaw points averaged with the fitted model's jaw vertices (True) or kept as
        # detected (False): iBUG's jaw is the face outline of a frontal picture, ICT's 17 jaw
        # vertices lie on the mandible; the model still fills jaw points no view saw or over a hole.
        self.jaw_fit = bool(jaw_fit)
        self.ears = ears
        self.ear_method = ear_method
        self.keep_images = keep_images

    @staticmethod
    def lift(res, uv):
        """``backproject.lift_landmarks``: the inner points on their pixels' depth, the jaw
        contour on the front-most surface near it."""
        return lift_landmarks(res, uv)

    # -- steps -----------------------------------------------------------------------------
    def score_views(self, renderer, center, radius):
        """Best detector score per sphere camera over quarter-turn image rotations; returns
        the poses, scores, best quarter per view and the renders.

        The detector scores view i in one worker thread while the main thread (which owns the
        GL context) renders view i+1; dlib's detector releases the GIL, so on two cores the step
        costs about max(render, detect) instead of their sum. One worker: the detector object
        is never used by two threads at once."""
        from concurrent.futures import ThreadPoolExecutor

        poses = cam.sphere_cameras(center, radius, self.n_views, renderer.yfov)
        scores = np.full(len(poses), NO_FACE)
        quarter = np.zeros(len(poses), int)
        boxes = [None] * len(poses)

        def score(img):
            return [detect_face(rotate_image(img, 90.0 * k)[0], threshold=self.threshold) for k in range(4)]

        results, pending = [], []
        with ThreadPoolExecutor(max_workers=1) as pool:
            for pose in progress(poses, "landmarks views", unit="view"):
                res = renderer.render(pose)
                results.append(res)
                pending.append(pool.submit(score, res.color))
            for i, p in enumerate(pending):
                found = p.result()
                s4 = [f[0] for f in found]
                k = int(np.argmax(s4))
                if s4[k] > scores[i]:
                    scores[i], quarter[i] = s4[k], k
                boxes[i] = found[quarter[i]]
                log.debug("view %d/%d score %.2f", i + 1, len(poses), scores[i])
        self._boxes = boxes   # (score, box) at the kept quarter turn: the roll search's 0 step
        return poses, scores, quarter, results

    def landmarks_in_image(self, res, degrees: float, found=None):
        """Detect + predict in the render turned by ``degrees``; the 68 points are returned in
        the unturned render's pixels. ``(score, uv | None)``. ``found``: the ``detect_face``
        answer for that turned render when already known (the roll search ran it)."""
        img, back = rotate_image(res.color, degrees)
        score, rect = detect_face(img, threshold=self.threshold) if found is None else found
        if rect is None:
            return score, None
        uv = predict_landmarks(img, rect)
        return score, apply_affine(back, uv - 0.5) + 0.5  # cv2 maps integer pixel centres

    def validate(self, res, degrees: float, target, found=None):
        """Geometric check of a detection: its inner 51 lifted to 3D and aligned to the base
        landmarks. Returns ``(rms mm, similarity, points)``; a false face on a bald back of the
        head or a sphere gives a large residual or an implausible scale. ``found``: the
        detection in the turned render when known (``landmarks_in_image``)."""
        score, uv = self.landmarks_in_image(res, degrees, found)
        if uv is None:
            return np.inf, None, None
        P, st = self.lift(res, uv)
        if (st[INNER51] == 2).sum() > 10:
            return np.inf, None, None
        sim, _ = robust_umeyama(P[INNER51], target[INNER51])
        if not (self.scale_range[0] <= sim.scale <= self.scale_range[1]):
            return np.inf, sim, None
        return sim.rms, sim, P

    def search_roll(self, res, quarter: int, found0=None):
        """Roll (degrees, the image turn) with the best detector score, in ``roll_step``
        steps within +-2 steps of the quarter turn found in the view search. ``found0``: the
        view search's ``detect_face`` answer at the quarter turn itself (step 0: the same turned
        image, so the same answer; not run again). Returns ``(score, degrees, (score, box))``,
        the last the detection at the chosen roll, for ``validate``."""
        best = (NO_FACE, 90.0 * quarter, (NO_FACE, None))
        for k in range(-2, 3):
            deg = 90.0 * quarter + k * self.roll_step
            if k == 0 and found0 is not None:
                found = found0
            else:
                found = detect_face(rotate_image(res.color, deg)[0], threshold=self.threshold)
            if found[0] > best[0]:
                best = (found[0], deg, found)
        return best

    def detect_in_view(self, renderer, pose, upsample: int = 0, scaled: bool = False):
        """Render, detect, predict the 68 points; returns (score, uv (68,2), result) or
        (-inf, None, result). ``scaled`` (the calibrated refinement views): the face fills
        ``face_fill`` of the image, far above the detector's 80 px window, so the face box is
        found on the image scaled by ``detect_scale`` (HOG cost ~ pixels) and the shape
        predictor runs at full size. The box moves by a pixel or two, which shifts dlib's points
        the same way on the scan and on the calibrating base; uncalibrated detections (the close
        view, prealign) use the full-size box."""
        import cv2

        res = renderer.render(pose)
        img = res.color
        k = self.detect_scale if upsample == 0 and scaled else 1.0
        if k < 1.0:
            img = cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
        score, rect = detect_face(img, upsample=upsample, threshold=self.threshold)
        if rect is None:
            return score, None, res
        if k < 1.0:
            rect = tuple(int(round(v / k)) for v in rect)
        return score, predict_landmarks(res.color, rect), res

    # -- main ------------------------------------------------------------------------------
    def fit(self, mesh) -> "ScanLandmarker":
        """Landmark the scan ``mesh`` (clean, mm); returns self with ``result_`` and the fitted
        attributes (class docstring). Raises ``StageError`` when no face is found."""
        base = load_base()
        T: dict[str, float] = {}
        t0 = time.perf_counter()
        if not self.use_color:  # grey Lambert renders (the baseline of the benchmark)
            import trimesh

            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        V = np.asarray(mesh.vertices, float)
        center, radius = robust_sphere(V)
        fast = cluster_decimate(mesh, voxel=radius / 50.0)
        detail = cluster_decimate(mesh, voxel=self.render_voxel) if self.render_voxel > 0 else mesh
        snap_to = SurfaceSnapper(V, mesh.faces)
        T["prepare"] = time.perf_counter() - t0

        target = base.vertices[base.landmarks68].astype(float)
        t = time.perf_counter()
        # One context for the whole fit: the sphere views on the coarse copy at ``view_size``, then
        # (``set_mesh``, ``resize``) the detailed copy at ``detect_size`` for every later view: the
        # same pictures as a renderer per step, without a second EGL context, shader compile and
        # teardown.
        with MeshRenderer(fast, self.view_size, self.view_size, msaa=0) as R, set_aside_from_gc():
            poses, scores, quarter, results = self.score_views(R, center, radius)
            images = [r.color for r in results] if self.keep_images else []
            T["views"] = time.perf_counter() - t
            t = time.perf_counter()
            # Validate the best-scoring views geometrically; keep the best roll of the winner.
            order = [i for i in np.argsort(-scores) if np.isfinite(scores[i])][: self.n_candidates]
            cands, lifted = [], {}
            for i in order:
                sc, deg, found = self.search_roll(results[i], quarter[i], self._boxes[i])
                rms, sim, P_view = self.validate(results[i], deg, target, found if found[1] is not None else None)
                cands.append((rms, i, deg, sc))
                lifted[i] = P_view
                log.info("view %d: score %.2f, roll %.0f deg, inner-51 rms %.1f mm", i, scores[i], deg, rms)
            good = [c for c in cands if c[0] <= self.max_rms]
            if not good:
                best_s = scores.max()
                why = "" if not cands else f"; the {len(cands)} detections are no face (inner-51 rms >= {min(c[0] for c in cands):.1f} mm)"
                raise StageError(f"no face in {self.n_views} views, best score {best_s:.2f}{why}")
            # The false faces are out; among true ones the detector's score ranks the views.
            rms, best, roll_deg, roll_score = max(good, key=lambda c: c[3])
            T["roll"] = time.perf_counter() - t
            log.info("views: camera %d, roll %.0f deg, score %.2f (%d/%d views with a detection)", best, roll_deg,
                     roll_score, int(np.isfinite(scores).sum()), len(scores))
            # Turning the image by +deg (counter-clockwise) = rolling the camera by -deg.
            pose0 = cam.roll(poses[best], -roll_deg)

            t = time.perf_counter()
            R.set_mesh(detail)
            R.resize(self.detect_size, self.detect_size)
            res = R.render(pose0)
            score, rect = detect_face(res.color, threshold=self.threshold)
            uv = None
            if rect is not None:
                # Move the camera along its axis so the face fills ``face_fill`` of the image.
                cxy = np.array([(rect[0] + rect[2]) / 2.0, (rect[1] + rect[3]) / 2.0])
                fc, st = lift(res, cxy[None], search_px=40)
                width = (rect[2] - rect[0]) / self.detect_size
                pose1 = pose0
                if st[0] < 2:
                    pose1 = pose0.copy()
                    pose1[:3, 3] = fc[0] + pose0[:3, 2] * np.linalg.norm(pose0[:3, 3] - fc[0]) * width / self.face_fill
                score1, uv, res1 = self.detect_in_view(R, pose1)
                if uv is None:
                    score1, uv, res1 = self.detect_in_view(R, pose0, upsample=1)
            if uv is not None:
                P, st = self.lift(res1, uv)
            else:  # the close view lost the face: keep the validated sphere-view detection
                log.info("detect: close view lost the face; using the sphere view's landmarks")
                P = lifted[best]
            snap = snap_to(P)
            T["detect"] = time.perf_counter() - t

            t = time.perf_counter()
            sim, inl = robust_umeyama(snap.points[INNER51], target[INNER51])
            log.info("align: scale %.3f, inner-51 rms %.2f mm, %d inliers", sim.scale, sim.rms, int(inl.sum()))
            T["align"] = time.perf_counter() - t

            t = time.perf_counter()
            sim, naive68 = self.canonical_realign(R, sim, base, snap_to, target)
            T["prealign"] = time.perf_counter() - t

            t = time.perf_counter()
            out = self.refine(R, mesh, snap_to, sim, base, detail)
            out.initial68 = snap.points
            out.diagnostics["naive68"] = naive68 if naive68 is not None else snap.points
            T["refine"] = time.perf_counter() - t
            if self.geometric is not None:
                t = time.perf_counter()
                out = self.geometric_refine(detail, snap_to, out, base)
                T["geometric"] = time.perf_counter() - t
            out.detected68 = out.landmarks68.copy()
            if self.model_fit > 0:
                t = time.perf_counter()
                out = self.model_refine(detail, snap_to, out, base)
                T["model_fit"] = time.perf_counter() - t
            if self.ears:
                import trimesh

                from .ears import EarLandmarker

                t = time.perf_counter()
                key = R.add_mesh(trimesh.Trimesh(base.vertices, base.faces, process=False), use_color=False)
                ears = EarLandmarker(method=self.ear_method)
                ears.fit(R, base, out.similarity, snap_to, key)
                out.ears, out.ear_confidence, out.ear_images = ears.ears_, ears.confidence_, ears.images_
                out.ear_kinds = ears.kinds_
                out.ear_names = base.ear_landmark_labels()
                T["ears"] = time.perf_counter() - t
        out.view_scores, out.view_images, out.best_view, out.roll_deg = scores, images, int(best), roll_deg
        T["total"] = time.perf_counter() - t0
        out.timings = {k: round(v, 3) for k, v in T.items()}
        self.result_ = out
        self.landmarks68_, self.confidence68_, self.similarity_ = out.landmarks68, out.confidence68, out.similarity
        self.ears_, self.timings_ = out.ears, out.timings
        return self

    def model_refine(self, surface_mesh, snap_to, out: LandmarkResult, base) -> LandmarkResult:
        """``model_fit.refine_by_model`` with this estimator's parameters: the detections
        blended with the landmark vertices of the base model fitted to the aligned scan
        (weight ``model_fit``, jaw kept unless ``jaw_fit``, gate ``fit_gate_mm``, holes
        ``hole_mm``, expressions ``fit_expressions``). Model landmarks and detections err largely
        independently; half and half (not tuned). The demo heads are drawn from the same model,
        so on them this step is optimistic; the benchmark shows it with and without."""
        from .model_fit import refine_by_model

        return refine_by_model(out, surface_mesh, snap_to, base, weight=self.model_fit, jaw_fit=self.jaw_fit,
                               hole_mm=self.hole_mm, gate_mm=self.fit_gate_mm, expressions=self.fit_expressions)

    def geometric_refine(self, surface_mesh, snap_to, out: LandmarkResult, base) -> LandmarkResult:
        """The fused detections moved onto the scan's own geometric features
        (``geometric.GeometricRefiner`` with the ``geometric`` parameters, in the base frame of
        the landmark similarity), snapped to the scan, and the alignment redone."""
        from .geometric import GeometricRefiner, LocalSurface

        sim = out.similarity
        surf = LocalSurface(sim.apply(np.asarray(surface_mesh.vertices, float)), np.asarray(surface_mesh.faces))
        g = GeometricRefiner(**self.geometric)
        moved = g.refine(surf, sim.apply(out.landmarks68))
        snap = snap_to(sim.inverse().apply(moved))
        ok = snap.valid
        pts = np.where(ok[:, None], snap.points, out.landmarks68)
        target = base.vertices[base.landmarks68].astype(float)
        sim2, _ = robust_umeyama(pts[INNER51], target[INNER51])
        log.info("geometric: %d points moved (median %.2f mm), inner-51 rms %.2f -> %.2f mm", len(g.info["moved_mm"]),
                 float(np.median(list(g.info["moved_mm"].values()))) if g.info["moved_mm"] else 0.0, sim.rms, sim2.rms)
        out.landmarks68 = pts
        out.triangles68 = np.where(ok, snap.triangles, out.triangles68)
        out.barycentric68 = np.where(ok[:, None], snap.barycentric, out.barycentric68)
        out.similarity = sim2
        out.diagnostics["geometric_moved_mm"] = g.info["moved_mm"]
        return out

    def canonical_realign(self, R, sim: Similarity, base, snap_to, target) -> tuple[Similarity, np.ndarray | None]:
        """One re-render/re-detect round before ``refine``: the scan seen from the base frame's
        canonical frontal camera under the first alignment, re-detected, lifted, snapped and
        aligned again. The first alignment comes from whichever sphere camera won, often a
        three-quarter view; refining from a frontal one makes the result less dependent on
        that camera. Keeps ``sim`` when the face is not found. Returns the similarity and the
        snapped points of that frontal detection (the benchmark's naive baseline: one frontal
        render, dlib, back-projected), or None."""
        pose = pose_to_scan(self.refine_poses(base, R.yfov)[0], sim.inverse())
        _, uv, res = self.detect_in_view(R, pose)
        if uv is None:
            log.info("prealign: no face in the canonical view; keeping the first alignment")
            return sim, None
        P, _ = self.lift(res, uv)
        snap = snap_to(P)
        sim1, inl = robust_umeyama(snap.points[INNER51], target[INNER51])
        if not (self.scale_range[0] <= sim1.scale / sim.scale <= self.scale_range[1]) or sim1.rms > self.max_rms:
            log.info("prealign: implausible re-alignment (rms %.1f mm); keeping the first", sim1.rms)
            return sim, snap.points
        log.info("prealign: canonical view inner-51 rms %.2f -> %.2f mm", sim.rms, sim1.rms)
        return sim1, snap.points

    def refine_poses(self, base, yfov: float) -> list[np.ndarray]:
        """Base-frame cameras: the canonical frontal one (on +z, looking at the inner face's
        centre, the landmarks' width filling ``face_fill`` of the image) and its orbits."""
        target = base.vertices[base.landmarks68].astype(float)
        center = target[INNER51].mean(axis=0)
        width = float(np.ptp(target[:, 0]))
        dist = 0.5 * width / (self.face_fill * np.tan(yfov / 2.0)) + float(target[:, 2].max() - center[2])
        front = cam.frontal_camera(center, dist)
        return [cam.orbit(front, center, y, p) for y, p in self.refine_orbits]

    def modality_offsets(self, R, base, poses_base, sim1, snap_to, name, col, colors, table):
        """(68, 3) base-frame convention offsets of one render modality, or None (uncalibrated):
        the curvature-shaded and (untextured scans) grey modalities from the cached base-head
        calibration, a textured scan's modalities from the stored table, and without a table the
        base head wearing the scan's colours (``calibration``)."""
        from .calibration import base_head_offsets, grey_calibration

        if not self.calibrate:
            return None
        if name == "cavity":
            return grey_calibration(self, R, base, poses_base, mode="cavity")
        if table is not None and colors is not None:
            # Coloured scans: both modalities from the table (calibrated together with their
            # fusion weights on coloured synthetic scans). Untextured scans keep the base-head
            # grey calibration: on the real MeshMonk scan the table's grey offsets (learned on
            # Poisson-reconstructed synthetic eyes) did worse.
            return table["grey" if col is None else "colour"]
        if col is None:
            return grey_calibration(self, R, base, poses_base)
        return base_head_offsets(self, R, base, poses_base, sim1, snap_to, col)

    def refine(self, R, mesh, snap_to, sim: Similarity, base, detail=None) -> LandmarkResult:
        """Canonical frontal re-detection with orbits, self-calibration, snapping, re-alignment.

        A coloured scan is seen twice per camera, with its colours and in grey shading; an
        untextured one in grey and in curvature shading (``cavity``). Each modality's points get
        their convention offsets (``modality_offsets``) and the modalities are fused per point
        (``fusion.fuse_modalities``) with the stored per-point noise, else by the median over
        all views."""
        target = base.vertices[base.landmarks68].astype(float)
        poses_base = self.refine_poses(base, R.yfov)
        inv = sim.inverse()
        colors = vertex_colors_of(mesh)
        modes = [("colour" if colors is not None else "grey", 0, colors)]
        if colors is not None and detail is not None:
            modes.append(("grey", R.add_mesh(detail, use_color=False), None))
        if self.cavity and colors is None and detail is not None:
            # Untextured: the curvature-shaded render (``geometric.cavity_colors``) as a second
            # modality, calibrated on the base head shaded the same way.
            import trimesh

            from .geometric import cavity_colors

            shaded = trimesh.Trimesh(detail.vertices, detail.faces, process=False,
                                     vertex_colors=cavity_colors(detail.vertices, detail.faces, self.cavity))
            modes.append(("cavity", R.add_mesh(shaded), None))
        per_mode, stats, scores = [], [], []
        frontal = (None, None)
        for name, key, _ in modes:
            R.show(key)
            pts = []
            for k, pb in enumerate(poses_base):
                score, uv, res = self.detect_in_view(R, pose_to_scan(pb, inv), scaled=True)
                scores.append(score)
                if uv is None:
                    pts.append(np.full((68, 3), np.nan))
                    continue
                P, st = self.lift(res, uv)
                pts.append(P)  # scan frame
                stats.append(st)
                if k == 0 and frontal[0] is None:
                    frontal = (res.color, uv)
            per_mode.append(np.stack(pts))
        R.show(0)
        if not stats:
            raise StageError("face lost in the canonical frontal views after alignment")
        Ps = np.concatenate(per_mode)           # (n_modes * n_views, 68, 3) scan frame
        # Re-align on the multi-view median, then calibrate under that alignment.
        snap = snap_to(np.nanmedian(Ps, axis=0))
        sim1, _ = robust_umeyama(snap.points[INNER51], target[INNER51])
        table = None
        if self.calibrate:
            from .convention import load_offsets, settings_key

            kw = {} if self.convention_table is None else {"path": self.convention_table}
            table = load_offsets(settings_key(self, R.width, R.height, R.yfov, R.msaa), **kw)
            if table is None:
                log.warning("refine: no stored convention offsets for these settings; calibrating on the base head")
        Pb_all = []
        for (name, key, col), Pm in zip(modes, per_mode):
            calib = self.modality_offsets(R, base, poses_base, sim1, snap_to, name, col, colors, table)
            Pb = sim1.apply(Pm.reshape(-1, 3)).reshape(Pm.shape)
            Pb_all.append(Pb + calib[None] if calib is not None else Pb)
        Pb = np.concatenate(Pb_all)
        med = np.nanmedian(Pb, axis=0)
        if table is not None and len(modes) > 1 and all(f"sigma_{m[0]}" in table for m in modes):
            # Inverse-variance fusion of the modalities' multi-view medians, with each point's
            # noise per modality measured on the calibration scans (``convention``).
            M = np.stack([np.nanmedian(p, axis=0) for p in Pb_all])           # (n_modes, 68, 3)
            sig = np.stack([table[f"sigma_{m[0]}"] for m in modes])
            views = np.stack(Pb_all)                                           # same cameras per modality
            fused, keep = fuse_modalities(M, sig, views, prior=target)
            med = np.where(np.isfinite(fused), fused, med)
            # the confidence's spread over the views of the modalities kept for each point
            Pb = np.where(np.repeat(keep, views.shape[1], axis=0)[:, :, None], Pb, np.nan)
        spread = view_spread(Pb, med[None], axis=0)
        # stage outputs for the benchmark's diagnosis (scan frame, snapped): the fused raw dlib
        # points (no convention offsets, no brow prior) and the calibrated fusion before the brows
        raw_snap = snap_to(np.nanmedian(Ps, axis=0)).points
        calibrated = snap_to(sim1.inverse().apply(med)).points
        if self.brow_prior > 0:
            from .shape_prior import steady_brows

            med = steady_brows(med, base, self.brow_prior)
        recovered = (np.stack(stats) > 0).mean(axis=0)
        snap = snap_to(sim1.inverse().apply(med))
        sim2, _ = robust_umeyama(snap.points[INNER51], target[INNER51])
        log.info("refine: %d views x %s, inner-51 rms %.2f -> %.2f -> %.2f mm (calibrated)", len(poses_base),
                 "+".join(m[0] for m in modes), sim.rms, sim1.rms, sim2.rms)
        conf = 1.0 / (1.0 + (np.nan_to_num(spread, nan=99.0) / 2.0) ** 2) * (1.0 - 0.5 * recovered)
        conf[JAW] *= 0.5
        diag = {"modes": [m[0] for m in modes], "views_base": Pb, "sim1": sim1, "raw68": raw_snap,
                "calibrated68": calibrated, "spread68": spread}
        return LandmarkResult(snap.points, conf, snap.triangles, snap.barycentric, sim2, refine_scores=scores,
                              frontal_image=frontal[0], frontal_uv=frontal[1], diagnostics=diag)
