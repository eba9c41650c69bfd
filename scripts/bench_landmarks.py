#!/usr/bin/env python3
"""Benchmark of the landmarks stage on evaluation sets that do and do not share the priors
(issue 12).

Rows (``pipeline.data.sources.make_eval_set``, a handful of scans each, made and cleaned in
``--work`` when missing): ``ict_neutral`` (the demo generator's heads), ``ict_expression``,
``ict_eye_hole``, ``surrey`` (grey), ``surrey_painted`` (vertex colours / OBJ+MTL+PNG),
``surrey_expression`` and the real ``meshmonk`` face (5 reference points). Settings are chosen on
``DEV_SEED`` (``--seed dev``), the tables reported on ``REPORT_SEED`` (default).

Methods side by side in the same process, on the same cleaned scans (``METHODS``: constructor
parameters of ``ScanLandmarker``): ``current`` (the method landed before issue 12) and ``new``;
each is measured with the model fit (its final landmarks) and without it (``detected68``, the
landmarks of the same run before the model fit), so a method costs one fit per scan.

Per set and method: inner-51 mean / p95 / max (mm; mean over scans of the per-scan mean, p95 and
max over all points of all scans), per group (brows 17-26, nose 27-35, eyes 36-47, mouth 48-67),
the jaw contour (ICT: distance to the 17 jaw landmark vertices; Surrey: distance of the 17
predicted jaw points to the true jaw-contour polyline), the ears (ICT rows, 12 points), the
detection rate and seconds per scan. MeshMonk has 5 reference points only: its means are over
those. Writes ``reports/bench/landmarks.json`` and ``.md`` (``--seed dev``: ``landmarks_dev.*``).

Note on conventions: Surrey's ground truth is its iBUG-68 vertex map, ICT's its 68 landmark
vertices; both aim at iBUG-68 but differ on some points by a millimetre or two (lids, brows):
the per-group columns show it.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core.io import read_json, write_json, write_text  # noqa: E402

SETS = ("ict_neutral", "ict_expression", "ict_eye_hole", "surrey", "surrey_painted", "surrey_expression", "meshmonk")
TARGETS = {"detection_rate": 1.0, "inner51_mm": 2.0, "ears_mm": 3.0, "seconds_per_scan": 10.0}
# Stage outputs recorded per method besides its final landmarks and ``no_fit`` (``detected68``):
# ``naive`` one frontal render, dlib, back-projected; ``raw`` the fused multi-view dlib points
# without convention offsets or brow prior; ``calibrated`` with the offsets, before the brow prior.
STAGES = ("naive", "raw", "calibrated")
FLOOR = "ict_vertices_on_truth"   # ``ict_convention_floor``: non-ICT rows only
GROUPS = {"brows": slice(17, 27), "nose": slice(27, 36), "eyes": slice(36, 48), "mouth": slice(48, 68)}
log = logging.getLogger("scan3dmm.bench")
DEV_DUMP = bool(os.environ.get("SCAN3DMM_BENCH_DUMP"))  # per-scan points in the JSON (development only)

# The new method: the landed one with the pronasale as the most anterior point (chosen on DEV_SEED).
NEW = {"cavity": 2.5, "geometric": {"points": (48, 54, 30), "scale_mm": 3.0, "search_mm": 3.0, "nose_search_mm": 6.0,
                                    "carry": False},
       "fit_gate_mm": 0.0, "fit_expressions": "no_eyes", "hole_mm": 3.0, "jaw_fit": False, "brow_prior": 0.0}
# The landed method before this session (mouth corners the only geometric rule).
LANDED = {**NEW, "geometric": {"points": (48, 54), "scale_mm": 3.0, "search_mm": 3.0, "carry": False}}
# The method landed before issue 12 (its constructor defaults then).
CURRENT = {"cavity": 0.0, "geometric": None, "fit_gate_mm": 0.0, "fit_expressions": None, "hole_mm": 0.0,
           "jaw_fit": True, "brow_prior": 0.5}
METHODS = {
    "current": LANDED,
    "new": NEW,
    "pre_issue12": CURRENT,
    # Development variants (``--methods``): one change at a time.
    "cavity_only": {**CURRENT, "cavity": 2.5},
    "cavity_2": {**CURRENT, "cavity": 2.0},
    "cavity_uncalibrated": {**CURRENT, "cavity": 2.5, "calibrate": False},
    "geometric_only": {**CURRENT, "geometric": NEW["geometric"]},
    "gate_only": {**CURRENT, "fit_gate_mm": 3.0},
    "new_all_expressions": {**NEW, "fit_expressions": "all"},
    "new_gate3": {**NEW, "fit_gate_mm": 3.0},
    "new_no_hole": {**NEW, "hole_mm": 0.0},
    "new_jaw_only": {**NEW, "fit_expressions": None},
    "new_jaw_fit": {**NEW, "jaw_fit": True},
    "new_brow_prior": {**NEW, "brow_prior": 0.5},   # this session's method before the brow prior went
    "new_no_eye_expressions": {**NEW, "fit_expressions": "no_eyes"},
    "current_uncalibrated": {**CURRENT, "calibrate": False},
}


def clean_scans(name: str, work: Path | None, n: int, seed: int):
    """(scan id, clean mesh mm, truth dict in the clean frame) for ``n`` scans of set ``name``
    (made and cleaned in the shared evaluation-set cache, or in ``work``, when missing)."""
    from pipeline.data.sources import ensure_clean, eval_set_dir, load_ground_truth, make_eval_set
    from pipeline.landmarks.cli import load_clean_input

    folder = eval_set_dir(name, seed, root=work)
    dirs = make_eval_set(name, folder, n, seed=seed)
    for sdir, status in zip(dirs, ensure_clean(dirs)):
        gt = load_ground_truth(sdir)
        mesh, M, _ = load_clean_input(status, status.parent)
        to_clean = lambda X, M=M: np.asarray(X, float) @ M[:3, :3].T + M[:3, 3]  # noqa: E731 - raw -> clean mm
        Minv = np.linalg.inv(M)
        # error vectors clean -> true base frame (mm): raw = T base, so base = T^-1 raw
        B = np.linalg.inv(np.asarray(gt["scan_from_base"], float))[:3, :3] @ Minv[:3, :3]
        truth = {"landmarks68": to_clean(gt["landmarks68"]), "source": gt["source"], "gt": gt, "to_base": B,
                 "jaw_contour": to_clean(np.asarray(gt["jaw_contour"], float).reshape(-1, 3)), "to_clean": to_clean,
                 "to_raw": lambda X, Minv=Minv: np.asarray(X, float) @ Minv[:3, :3].T + Minv[:3, 3]}
        if "ear_landmarks" in gt:   # (12, 3) raw frame, as the demo ground truth
            truth["ears"] = to_clean(gt["ear_landmarks"])
        yield sdir.name, mesh, truth


def jaw_outline_error_mm(jaw_points: np.ndarray, truth) -> np.ndarray:
    """Distance (mm) of the 17 jaw points to the true jaw contour in the frontal image plane of
    the true face (its base frame with the depth axis dropped): iBUG's jaw is the face outline
    in a frontal picture, and along a silhouette the surface runs with the view ray, so a
    sub-millimetre shift in the picture is a centimetre in depth. Point-to-polyline in 2D
    (``sources.jaw_contour_error_mm``'s formula on the projected points): the like-with-like
    comparison of a detected outline with Surrey's contour vertices (which lie on the face mesh's
    cut edge, 40-70 mm behind the eye corners at the temples) and with ICT's 17 jaw vertices."""
    B = truth["to_base"]
    J = truth["jaw_contour"] @ B.T
    P = np.asarray(jaw_points, float) @ B.T
    if len(J) < 2:
        return np.full(len(P), np.nan)
    a, b, P = J[:-1, :2], J[1:, :2], P[:, :2]
    ab = b - a
    t = np.clip(np.einsum("psk,sk->ps", P[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
    return np.linalg.norm(P[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)


def ict_convention_floor(truth) -> np.ndarray | None:
    """(68, 3) clean frame: ICT's landmark vertices on ICT fitted to the true, noise-free surface
    of a non-ICT scan (the wrap's ``fit_shape_prior`` with the landmark stage's expression set,
    the true landmarks steering only its first rounds as detections do, then the surface alone).
    Scored against the source's own landmarks this is the convention difference between ICT's
    landmark vertices and the source's (Surrey: its iBUG-68 vertex map): the error a perfect
    ICT-convention landmarker would still have. None for ICT scans (0 by construction)."""
    from pipeline.face.base_model import INNER51, load_base
    from pipeline.geometry.rigid import umeyama
    from pipeline.face.surface import ScanSurface
    from pipeline.face.prior import fit_shape_prior

    if truth["source"] == "ict":
        return None
    base = load_base()
    gt = truth["gt"]
    L = truth["landmarks68"]
    Vc = truth["to_clean"](gt["surface_vertices"])
    ok = np.isfinite(L).all(axis=1)
    use = np.intersect1d(np.flatnonzero(ok), INNER51)
    s = umeyama(L[use], base.vertices[base.landmarks68][use].astype(float))   # clean -> ICT base frame
    ex = tuple(n for n in base.expression_names if not n.startswith("eye"))
    fitted, _ = fit_shape_prior(base, ScanSurface(s.apply(Vc), np.asarray(gt["surface_faces"])), s.apply(L[ok]),
                                landmark_index=np.asarray(base.landmarks68)[ok], expressions=ex,
                                expression_bounds=(0.0, 1.0))
    return s.inverse().apply(fitted[base.landmarks68])


def errors(points68, ears, truth) -> dict:
    L = truth["landmarks68"]
    e = np.linalg.norm(points68 - L, axis=1)          # NaN where the truth is undefined
    inner = e[17:68]
    out = {"inner51_mm": float(np.nanmean(inner)), "inner51_points": np.round(inner, 3).tolist(),
           "error_vectors_base": np.round((points68 - L) @ truth["to_base"].T, 3).tolist()}
    for g, sl in GROUPS.items():
        v = e[sl]
        out[f"{g}_mm"] = float(np.nanmean(v)) if np.isfinite(v).any() else None
    from pipeline.data.sources import jaw_contour_error_mm

    jaw = jaw_contour_error_mm(truth["to_raw"](points68[:17]), truth["gt"])
    if np.isfinite(jaw).any():
        out["jaw_mm"] = float(np.nanmean(jaw))
        out["jaw_2d_mm"] = float(np.nanmean(jaw_outline_error_mm(points68[:17], truth)))
    if ears is not None and "ears" in truth:
        out["ears_mm"] = float(np.mean(np.linalg.norm(ears - truth["ears"], axis=1)))
    return out


# Parameters of the steps after the fusion (geometric refinement, model fit): methods that differ
# only in these share the first such method's detections in the same scan (``shared_fit``).
AFTER_FUSION = ("geometric", "model_fit", "fit_gate_mm", "fit_expressions", "hole_mm", "jaw_fit")


def recording_landmarker(**params):
    """A ``ScanLandmarker`` that keeps the input of its geometric step (the fused detections, the
    render copy of the scan, the snapper) as ``fused_``, for ``shared_fit``."""
    import copy

    from pipeline.landmarks.landmarker import ScanLandmarker

    class Recording(ScanLandmarker):
        def geometric_refine(self, surface_mesh, snap_to, out, base):
            self.fused_ = (surface_mesh, snap_to, copy.deepcopy(out), base)
            return super().geometric_refine(surface_mesh, snap_to, out, base)

    return Recording(**params)


def shared_fit(est, recorded, first):
    """``est`` finished from another method's recorded fusion (``recording_landmarker``): its
    geometric step and model fit on a copy of the same fused detections; ears, views and the
    earlier timings are the first method's (``first``: its ``LandmarkResult``). Exact for methods
    that differ only in ``AFTER_FUSION``, at the cost of those two steps instead of a whole run
    (the machine is shared: a whole second run per scan doubled the benchmark's time)."""
    import copy

    surface_mesh, snap_to, out0, base = recorded
    out = copy.deepcopy(out0)
    T = {k: v for k, v in first.timings.items() if k not in ("geometric", "model_fit", "total")}
    t = time.perf_counter()
    if est.geometric is not None:
        out = est.geometric_refine(surface_mesh, snap_to, out, base)
    T["geometric"] = time.perf_counter() - t
    out.detected68 = out.landmarks68.copy()
    t = time.perf_counter()
    if est.model_fit > 0:
        out = est.model_refine(surface_mesh, snap_to, out, base)
    T["model_fit"] = time.perf_counter() - t
    out.ears, out.ear_confidence, out.ear_kinds = first.ears, first.ear_confidence, first.ear_kinds
    T["total"] = sum(T.values())
    out.timings = {k: round(v, 3) for k, v in T.items()}
    return out


def _shares(a: dict, b: dict) -> bool:
    keys = (set(a) | set(b)) - set(AFTER_FUSION)
    return a.get("geometric") is not None and all(a.get(k) == b.get(k) for k in keys)


def run(sets, methods, work: Path, n: int, seed: int, partial: Path | None = None) -> list[dict]:
    """Rows per scan; with ``partial`` the rows so far are written there after every scan (a run
    cut short still leaves its scans, joined with ``--merge``)."""
    from pipeline.core.status import StageError
    from pipeline.data.sources import DEV_SEED, REPORT_SEED, set_available

    rows = []
    for name in sets:
        if not set_available(name):
            log.warning("%s: source data absent; row skipped", name)
            continue
        for sid, mesh, truth in clean_scans(name, work, 1 if name == "meshmonk" else n, seed):
            row = {"set": name, "scan": sid}
            floor = ict_convention_floor(truth)
            if floor is not None:
                row["ict_vertices_on_truth"] = {"ok": True, "seconds": 0.0, **errors(floor, None, truth)}
                log.info("%s %s: ICT landmark vertices on the true surface: inner51 %.2f mm", name, sid,
                         row["ict_vertices_on_truth"]["inner51_mm"])
            shared = {}   # method -> (its recorder, its result): the fusion other methods can share
            for m in methods:
                t = time.perf_counter()
                params = {"keep_images": False, "ears": truth["source"] == "ict", **METHODS[m]}
                src = next((k for k in shared if _shares(METHODS[k], METHODS[m])), None)
                try:
                    if src is not None:
                        r = shared_fit(recording_landmarker(**params), shared[src][0].fused_, shared[src][1])
                        dt = time.perf_counter() - t + sum(v for k, v in shared[src][1].timings.items()
                                                           if k not in ("geometric", "model_fit", "total"))
                    else:
                        est = recording_landmarker(**params)
                        r = est.fit(mesh).result_
                        if hasattr(est, "fused_"):
                            shared[m] = (est, r)
                        dt = time.perf_counter() - t
                except StageError as exc:
                    row[m] = {"ok": False, "reason": str(exc), "seconds": time.perf_counter() - t}
                    log.info("%s %s %s: failed (%s)", name, sid, m, exc)
                    continue
                row[m] = {"ok": True, "seconds": dt, "timings": r.timings, **errors(r.landmarks68, r.ears, truth)}
                row[f"{m}/no_fit"] = {"ok": True, "seconds": dt - r.timings.get("model_fit", 0.0),
                                      **errors(r.detected68, r.ears, truth)}
                for stage in STAGES:   # the stage outputs before the fusion's end (diagnosis, issue 12)
                    if r.diagnostics.get(f"{stage}68") is not None:
                        # seconds: the naive baseline's own steps (views, roll, close view, prealign)
                        t_st = sum(r.timings.get(k, 0.0) for k in ("prepare", "views", "roll", "detect", "align", "prealign"))
                        row[f"{m}/{stage}"] = {"ok": True, "seconds": t_st if stage == "naive" else dt,
                                               **errors(r.diagnostics[f"{stage}68"], None, truth)}
                if "model68" in r.diagnostics:   # the fitted model's own landmarks, for the diagnosis
                    row[m]["model_points_mm"] = np.round(np.linalg.norm(r.diagnostics["model68"] - truth["landmarks68"],
                                                                        axis=1), 3).tolist()
                    row[m]["detected_model_gap_mm"] = np.round(np.linalg.norm(r.diagnostics["model68"] - r.detected68,
                                                                              axis=1), 3).tolist()
                    row[m]["_dev"] = {"det": r.detected68.tolist(), "model": r.diagnostics["model68"].tolist(),
                                      "truth": truth["landmarks68"].tolist(), "final": r.landmarks68.tolist(),
                                      "to_base": truth["to_base"].tolist(), "jaw_contour": truth["jaw_contour"].tolist(),
                                      **{k: np.asarray(r.diagnostics[k]).tolist() for k in
                                         ("raw68", "calibrated68", "naive68", "spread68") if k in r.diagnostics}
                                      } if DEV_DUMP else None
                if src is not None:
                    row[m]["shared_detections_of"] = src
                log.info("%s %s %s: inner51 %.2f (no fit %.2f) mm, %.1f s%s", name, sid, m, row[m]["inner51_mm"],
                         row[f"{m}/no_fit"]["inner51_mm"], dt, f" (detections of {src})" if src else "")
            rows.append(row)
            if partial is not None:
                write_json(partial, {"seed": seed, "seed_name": {REPORT_SEED: "report", DEV_SEED: "dev"}.get(seed, "other"), "n": n, "methods": {m: METHODS[m] for m in methods},
                                     "scans": rows, "targets": TARGETS, "load_average": os.getloadavg()[0],
                                     "wall_seconds": 0.0})
    return rows


def variants_of(methods) -> list[str]:
    """Every recorded result per scan: each method with the fit, without it, its stages, and
    the ICT convention floor."""
    return [v for m in methods for v in (m, f"{m}/no_fit", *(f"{m}/{st}" for st in STAGES))] + [FLOOR]


def summarize(rows, variants) -> dict:
    out = {}
    for name in dict.fromkeys(r["set"] for r in rows):
        rs = [r for r in rows if r["set"] == name]
        out[name] = {}
        for v in variants:
            src = [r[v] for r in rs if v in r]
            ok = [s for s in src if s.get("ok")]
            m = {"n": len(src), "detection_rate": len(ok) / max(len(src), 1)}
            if ok:
                pts = np.concatenate([s["inner51_points"] for s in ok]).astype(float)
                pts = pts[np.isfinite(pts)]
                m.update({"inner51_mm": float(np.mean([s["inner51_mm"] for s in ok])),
                          "inner51_p95_mm": float(np.percentile(pts, 95)), "inner51_max_mm": float(pts.max()),
                          "seconds": float(np.mean([s["seconds"] for s in ok]))})
                for k in (*(f"{g}_mm" for g in GROUPS), "jaw_mm", "jaw_2d_mm", "ears_mm"):
                    vals = [s[k] for s in ok if s.get(k) is not None]
                    if vals:
                        m[k] = float(np.mean(vals))
            E = np.array([s["error_vectors_base"] for s in ok if "error_vectors_base" in s], float)
            if len(E) >= 2:
                # bias = |mean error vector| per point over the scans (a convention offset shows
                # here), spread = mean distance of the scans' error vectors to it; per group.
                with warnings.catch_warnings():   # points a source leaves undefined (NaN) stay NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    b = np.nanmean(E, axis=0)
                    bias = np.linalg.norm(b, axis=1)
                    spread = np.nanmean(np.linalg.norm(E - b[None], axis=2), axis=0)
                for g, sl in GROUPS.items():
                    if np.isfinite(bias[sl]).any():
                        m[f"{g}_bias_mm"] = float(np.nanmean(bias[sl]))
                        m[f"{g}_spread_mm"] = float(np.nanmean(spread[sl]))
            if "/" not in v and v != FLOOR:   # scans on which the model fit made the inner 51 worse
                m["fit_worse_scans"] = sum(1 for r in rs if r.get(v, {}).get("ok") and r.get(f"{v}/no_fit", {}).get("ok")
                                           and r[v]["inner51_mm"] > r[f"{v}/no_fit"]["inner51_mm"])
            out[name][v] = m
    return out


LABELS = {"current": "current (landed)", "new": "new", "new_brow_prior": "new with brow prior"}

NOTES = """**What changed (issue 12 item 3 / issue 16, session 4, L).** `new` = the landed method (`current`)
with the **pronasale as the most anterior point** of the nose along the landmark frame's forward axis
(within 6 mm of the fused detection; `geometric.GeometricRefiner`, rule `forward`). `new` shares
`current`'s detections in the same process (they differ only after the fusion: `shared_fit`), so the
two columns differ by that rule alone. Rules chosen offline on the dev seed's stored per-scan fusions
(1201, 5 scans per set; the rule applied to the same fused points, the fit emulated as the landed
half-and-half blend with the run's fitted model), inner-51 with the fit, surrey / painted /
expression / meshmonk / ict_neutral / ict_expression / ict_eye_hole:
  landed 2.97 / 3.23 / 2.70 / 3.12 / 1.01 / 1.24 / 1.81; + pronasale 2.96 / 3.21 / 2.68 / 2.91 / 1.01 /
  1.25 / 1.81 (pronasale itself 2.28 / 2.41 / 2.13 / 2.08 -> 1.80 / 1.28 / 1.03 / 1.02; ICT 0.76 -> 0.84).
  Measured and left off (dev, same protocol): endocanthion pits (3 mm) 2.97 / 3.25 / 2.72 / 3.12 /
  1.02; exocanthion pits 2.97 / 3.23 / 2.70 / 3.12 / 1.00; subnasale, alar pits +-0.01; symmetry about
  the fitted mid-sagittal plane (0.3, 0.5) 2.96-2.97 / 3.23-3.24 / 2.70-2.71 / 3.16-3.17 / 1.00-1.01
  (MeshMonk worse); pronasale along an axis pitched 5 or 10 degrees 2.96-2.97 / 3.22-3.23 / 2.68-2.69
  / 2.99 / 1.00 (ICT's own pronasale fits a 5-14 degree pitch, Surrey's 0-5).
* **Why the earlier rule set cost ICT** (session 2: demo 1.44 -> 2.59): not the pronasale. Its parts
  on dev, ICT neutral with the fit: all rules (pits at 4 mm with eyelids and lips carried along)
  1.14 vs landed 1.01; without the carry 1.03; without the eye corners 1.13; without the pronasale
  1.14. The carry (lids and lips moved with their corners) costs ICT's mouth 0.81 -> 1.13 and eyes;
  eye-corner pits cost the eyes on ICT (0.86 -> 1.08) and on Surrey expression (2.12 -> 2.67). On
  the true noise-free surfaces the surface pit lies 2.0-2.7 mm from Surrey's annotated endocanthion
  (0.7-0.9 mm from ICT's): the lid corner's deepest point is not where Surrey's map puts en. The
  pronasale's cost on ICT is a convention: ICT's vertex 30 is 3.2 mm above the most anterior base
  vertex along the base frame's forward axis (it is the most anterior along an axis pitched 15 deg).
* **The fit as a regulariser** (dev, the same stored runs' detections, which still had the brow
  prior, so the levels differ from the lines above; scans made worse by the fit in brackets, surrey / painted / expression / meshmonk / ict_neutral / ict_eye_hole): half-and-half
  3.01[0] / 3.29[2] / 2.79[0] / 3.12 / 0.94 / 1.81; Cauchy gate on the model-detection gap 4 mm 3.20[0]
  / 3.27[0] / 3.01[0] / 3.31 / 1.18 / 2.60; hard outlier test (gap > 6 mm keeps the detection)
  3.15[1] / 3.30[2] / 2.89[0] / 3.12 / 0.96 / 2.48; view-spread weights w = s^2/(s^2+s0^2), s0 = 2 mm
  2.95[1] / 3.23[2] / 2.76[0] / 3.03 / 1.04 / 1.44; spread with a 6 mm gate 3.02[0] / 3.23[0] / 2.93[0]
  / 3.12 / 1.17 / 2.40; no model on one group: brows 3.05 / 3.34 / 3.06, eyes 3.34 / 3.28 / 2.81,
  mouth 3.04 / 3.27 / 2.97. Only the gated blends never made a dev scan worse, and they cost ICT
  0.2-0.8 mm and Surrey expression 0.14-0.22 mm: not landed; the half-and-half blend stays (the two
  painted dev scans it made worse lost 0.09 mm each).
* **Report seed (tables below), new vs current with the fit**: surrey 3.12 -> 3.10, painted 3.03 ->
  3.02, expression 2.67 -> 2.63, MeshMonk 3.01 -> 2.88 (its pronasale 1.86 -> 1.11), ICT neutral 1.03
  -> 1.04, ICT eye hole 1.50 -> 1.52, ICT expression 1.24 -> 1.24 mm (nose group on ICT +0.04-0.08:
  ICT's pronasale convention, see
  above); the fit made 1 of 10 non-ICT scans worse (surrey s002 2.55 -> 2.62; current 2.54 -> 2.63), none of the ICT scans.
  Run: 3 scans per set (ict_expression 2), not 5 (at load 32-39 one fit took 160-470 s); niced per-set processes
  written per scan (`*.partial.json`) and joined with `--merge`; seconds per scan are load-bound.
* **Why <= 2.0 mm is not reached, per group** (report, Surrey grey, `new` +fit; mean / bias / spread,
  mm): brows 4.89 / 3.60 / 3.48, eyes 3.30 / 3.11 / 1.24, nose 2.72 / 2.36 / 1.28, mouth 2.17 / 1.91 /
  1.04. The error is systematic (bias > spread on eyes, nose and mouth) and at the convention floor
  (ICT's landmark vertices fitted to the true noise-free surface: brows 5.10, eyes 3.07, nose 2.81,
  mouth 2.48; inner-51 3.22 vs our 3.10). Surface geometry fixes single well-defined points (the
  pronasale, the cheilion) but not the brows (no surface feature; ICT's brow vertices lie 2.9 mm
  above Surrey's) nor the endocanthion (the lid-corner pit lies 2.0-2.7 mm from Surrey's map even
  on the noise-free surface). Reaching 2.0 mm on Surrey needs the brow and eye biases (3.6 and
  3.1 mm) removed: a convention table learned on annotated real scans of the target convention,
  which this repository does not have (learning it on Surrey would be derived non-commercial data
  and tuning to the evaluation source).
* **Issue 16 inside landmarks**: `ScanLandmarker.fit` returns the estimator (`result_`,
  `landmarks68_`, `confidence68_`, `similarity_`, `ears_`); the constructor lost its benchmark-only
  knobs (34 -> 26: view/detect MSAA and upsampling, the render/detect thread overlap, test-time
  augmentation, the `base`/`colour_table`/`table_all` conventions, median fusion, refine rounds,
  eyelid depth, the second ear method, the curvature modality alone, one-modality renders,
  uncached calibration; their variants are gone from `METHODS`); `landmarker.py` (762 lines) split
  into `fusion.py`, `calibration.py`, `model_fit.py`, helpers into `cameras.py` / `detect.py`;
  Umeyama on `pipeline.geometry.rigid` (1e-15 against the old code), closest points on
  `pipeline.geometry.closest` (exact: the old k-nearest-vertex candidate search missed the closest
  triangle on 2 of 68 points of one dev scan by 0.3 mm; inner-51 2.990 -> 2.994 mm there); the CLI's
  ImportError fallback and its own unit guess are gone (a raw mesh is always cleaned, unit by
  `clean.units`).

Issue 12 item 3/5, session 3 (L): where the Surrey error comes from, measured on the dev seed (1201,
5 scans per set, method `new`; `/tmp` dumps, the decisions below), reported on the report seed (tables).

* **Stages on/off** (dev inner-51 mean, mm; surrey / surrey_painted / surrey_expression / meshmonk /
  ict_neutral): naive baseline 6.13 / 3.93 / 4.08 / 5.32 / 3.62; fused raw dlib (no offsets, no brow
  prior) 4.95 / 3.90 / 4.11 / 3.07 / 3.62; + convention offsets 3.46 / 3.29 / 3.19 / 3.74 / 1.82; + brow
  prior and geometric 3.45 / 3.35 / 3.31 / 3.74 / 1.73; + model fit 3.01 / 3.29 / 2.81 / 3.12 / 0.94.
  The raw dlib points are not closer to Surrey's iBUG-68 vertices than the calibrated ones: dlib on
  renders of a scan has its own bias (mouth raw bias 4.0 / 3.7 / 4.1 mm on the Surrey sets, 2.9 on ICT),
  which the offsets remove (mouth bias 1.8 / 2.0 / 2.2). The offsets cost on one group only: the brows of
  painted scans (bias 3.25 -> 5.35 painted, 4.38 -> 4.90 expression; on grey they help, 6.53 -> 2.59); the
  same raw brows on painted ICT heads are 1.6 mm worse (3.29 -> 4.93): the two sources' brow conventions
  disagree, no choice serves both. MeshMonk (5 anthropometric points, one real scan) prefers raw
  (3.07 vs 3.74 calibrated; 3.12 with the fit).
* **The residual is the convention difference between ICT's landmark vertices and Surrey's vertex
  map** (`ICT vertices on truth` rows: ICT fitted to the true noise-free surface, landmarks steering
  its first rounds only): dev surrey 3.12 mm inner-51 (brows 4.96, bias 3.34: ICT's brows 2.9 mm above
  Surrey's; nose 2.93 / 2.61; eyes 2.69 / 2.42, ICT's 1.2 mm lower and 1.0 mm deeper; mouth 2.47 / 2.19).
  The stage's output (3.01) is at that floor: a method whose points follow ICT's vertices cannot reach
  2.0 mm on Surrey, and moving to Surrey's convention would need a table learned on Surrey (derived
  data, not allowed in the repository, and a tuning to the evaluation source).
* **The fit as a regulariser of iBUG-convention points, not their source** (the fit's correction added
  to the raw fused dlib points; outlier rejection where the calibrated point and the model disagree by
  4 / 6 mm, the model minus the offset there): dev surrey 4.34 / 4.33 / 4.63, painted 3.69 / 3.85 /
  3.88, expression 3.66 / 3.94 / 4.06, all worse than the calibrated fit (3.01 / 3.29 / 2.81): not landed
  (MeshMonk 2.54 / 2.64 / 3.07 would gain, one scan). **Per-point weights from the view spread**
  (w = s^2 / (s^2 + s0^2)): surrey 2.98, painted 3.24, expression 2.79 at s0 = 2 mm (+0.02-0.05), ICT
  neutral 0.94 -> 1.01, expression 1.34 -> 1.46: not landed.
* **Jaw** (item 5): Surrey's 35 contour vertices lie on the face mesh's cut edge, 40-70 mm behind the
  eye corners at the temples and 18 mm behind the chin point under it; ICT's 17 jaw vertices lie on the
  mandible. iBUG's jaw is the outline of a frontal picture, so the like-with-like comparison is the
  jaw point's distance to the true contour in the frontal image plane (`jaw 2D`); in 3D (`jaw 3D`) the
  depth along the silhouette dominates (Surrey 10-13 mm at 2-4 mm in the picture). The model fit pulls
  the detected outline toward ICT's mandible vertices: dev jaw 2D detected / fitted surrey 2.66 / 3.33,
  painted 2.79 / 3.70, expression 2.10 / 2.77 mm (ICT rows, against ICT's own jaw vertices: 1.19 / 0.57).
  **New: `jaw_fit=False`**: the 17 jaw points keep their detected outline (the model still fills jaw
  points no view saw or over a hole); ICT's fitted jaw vertices are written as `model68` in
  `landmarks.json`.
* **New: no brow prior** (`brow_prior=0`; `new_brow_prior` = this session's method with it): the
  prior (`steady_brows`, ICT's model predicting the brows from the other points) moves the brows
  toward ICT's, 2.9 mm above Surrey's: dev (3 scans per set, with the fit) surrey 2.97 -> 2.88, painted
  3.35 -> 3.26, expression 2.62 -> 2.59, ICT expression 1.49 -> 1.31 mm. Before the fit on the report
  seed: surrey_expression 2.96 -> 3.24 with the prior (brow bias 3.47 -> 5.50).
* Report run of this file: the Surrey sets and MeshMonk with 5 scans (1), the ICT sets with 3;
  `current` + `new_brow_prior` and `new` in four processes (two at a time, load 27-43), joined per
  scan with `--merge` (seconds per scan are inflated by the load).
* Earlier changes of this issue stay (session 2, `landmarks_dev.md`): curvature-shaded modality for
  untextured scans (`cavity=2.5`), mouth corners as surface pits (`geometric`), the fit with ICT's
  expressions (`fit_expressions="no_eyes"`), landmarks over a hole from the model (`hole_mm=3`).
  Geometric rules measured then and left off: eye corners as pits, subnasale, alar base, pronasale as
  the most anterior point (Surrey better, ICT demo 1.44 -> 2.59).
"""


STAGE_LABELS = {"naive": "naive baseline: 1 frontal render, dlib, back-projected",
                "raw": "fused multi-view dlib (no offsets, no brow prior)",
                "calibrated": "+ convention offsets", "no_fit": "+ brow prior (when on), geometric (no fit)",
                "": "+ model fit (output)"}


def markdown(summary, seed_name: str, seed: int, n: int, load: float, methods, rows=None) -> str:
    f = lambda m, k: f"{m[k]:.2f}" if m.get(k) is not None else "-"  # noqa: E731
    lines = ["# Landmarks benchmark", "",
             f"Evaluation sets of `pipeline.data.sources` ({seed_name} seed {seed}, {n} scans per set, MeshMonk 1), "
             f"cleaned; 2 shared cores, load average {load:.1f}. Targets: inner-51 <= 2.0 mm on every set, the "
             "model fit never worse than without it on scans outside its span, ears <= 3.0 mm (ICT rows). "
             "`+fit` = with the ICT model fit (`model_refine`), `no fit` = the same run's detections before it; "
             "`naive` = the same run's one frontal render (the canonical view after the first alignment), dlib, "
             "back-projected, nothing else. MeshMonk: 5 reference points (endocanthion r/l, pronasale, cheilion "
             "r/l) only. `ICT vertices on truth` (non-ICT rows): ICT fitted to the true noise-free surface, its "
             "landmark vertices scored against the source's landmarks = the convention difference, the floor of "
             "any method whose points follow ICT's landmark vertices. Jaw: `jaw 3D` to the true contour "
             "polyline (ICT: its 17 jaw vertices; Surrey: its model contour, which lies on the face mesh's cut "
             "edge), `jaw 2D` the same in the frontal image plane of the true face (iBUG's jaw is the outline "
             "of a frontal picture; see below).", "", NOTES, "",
             "| set | method | fit | scans | detection | inner-51 mean | p95 | max | brows | nose | eyes | mouth "
             "| jaw 3D | jaw 2D | ears | s/scan |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def row(name, label, fit, s):
        lines.append(f"| {name} | {label} | {fit} | {s['n']} | {100 * s['detection_rate']:.0f} % | "
                     f"{f(s, 'inner51_mm')} | {f(s, 'inner51_p95_mm')} | {f(s, 'inner51_max_mm')} | "
                     f"{f(s, 'brows_mm')} | {f(s, 'nose_mm')} | {f(s, 'eyes_mm')} | {f(s, 'mouth_mm')} | "
                     f"{f(s, 'jaw_mm')} | {f(s, 'jaw_2d_mm')} | {f(s, 'ears_mm')} | {f(s, 'seconds')} |")

    for name, per in summary.items():
        if per.get(f"{methods[0]}/naive"):
            row(name, "naive baseline", "-", per[f"{methods[0]}/naive"])
        for m in methods:
            for v, fit in ((m, "+fit"), (f"{m}/no_fit", "no fit")):
                if per.get(v):
                    row(name, LABELS.get(m, m), fit, per[v])
        if per.get(FLOOR, {}).get("n"):
            row(name, "ICT vertices on truth", "-", per[FLOOR])
    m0 = "new" if "new" in methods else methods[-1]
    lines += ["", f"Stages of `{m0}` (item 1: each step on/off, the same run): inner-51 mean, then bias / spread "
              "per group (mm; error vectors in the true base frame over the set's scans: bias = |mean error "
              "vector| per point, spread = mean distance of the scans' errors to it; a large bias at a small "
              "spread is a systematic offset, e.g. a landmark convention that differs between sources):", "",
              "| set | stage | inner-51 | brows | nose | eyes | mouth |", "|---|---|---|---|---|---|---|"]
    for name, per in summary.items():
        for st, label in STAGE_LABELS.items():
            v = m0 if not st else f"{m0}/{st}"
            s = per.get(v)
            if s:
                cell = lambda g: (f"{s[g + '_bias_mm']:.2f} / {s[g + '_spread_mm']:.2f}"  # noqa: E731
                                  if g + "_bias_mm" in s else "-")
                lines.append(f"| {name} | {label} | {f(s, 'inner51_mm')} | {cell('brows')} | {cell('nose')} | "
                             f"{cell('eyes')} | {cell('mouth')} |")
        s = per.get(FLOOR)
        if s and s.get("n"):
            cell = lambda g: (f"{s[g + '_bias_mm']:.2f} / {s[g + '_spread_mm']:.2f}"  # noqa: E731
                              if g + "_bias_mm" in s else "-")
            lines.append(f"| {name} | ICT landmark vertices on the true surface | {f(s, 'inner51_mm')} | "
                         f"{cell('brows')} | {cell('nose')} | {cell('eyes')} | {cell('mouth')} |")
    if "current" in methods and "new" in methods:
        lines += ["", "Ratio new / current (inner-51 mean, with the fit): " + ", ".join(
            f"{name} {per['new']['inner51_mm'] / per['current']['inner51_mm']:.2f}" for name, per in summary.items()
            if per.get("new", {}).get("inner51_mm") and per.get("current", {}).get("inner51_mm")) + "."]
        lines += ["", "Ratio new / naive baseline (inner-51 mean): " + ", ".join(
            f"{name} {per['new']['inner51_mm'] / per['new/naive']['inner51_mm']:.2f}" for name, per in summary.items()
            if per.get("new", {}).get("inner51_mm") and per.get("new/naive", {}).get("inner51_mm")) + "."]
    if "new" in methods:
        met = [n for n, per in summary.items() if per.get("new", {}).get("inner51_mm", np.inf) <= TARGETS["inner51_mm"]]
        miss = [f"{n} {per['new']['inner51_mm']:.2f}" + (f" (ICT-vertex floor {per[FLOOR]['inner51_mm']:.2f})"
                                                          if per.get(FLOOR) else "")
                for n, per in summary.items() if per.get("new", {}).get("inner51_mm", -np.inf) > TARGETS["inner51_mm"]]
        lines += ["", f"Target inner-51 <= {TARGETS['inner51_mm']:.1f} mm (new, with the fit): met on "
                  f"{', '.join(met) or 'none'}; not met on {', '.join(miss) or 'none'} (mm)."]
    lines += ["", "Scans on which the model fit made inner-51 worse than the same run's detections: " + "; ".join(
        f"{LABELS.get(m, m)} " + ", ".join(f"{name} {per[m].get('fit_worse_scans', 0)}/{per[m]['n']}"
                                           for name, per in summary.items() if per.get(m, {}).get("n")) for m in methods) + "."]
    if rows:   # issue 12 item 3: the fit on/off per scan (inner-51 mm), every method side by side
        lines += ["", "The model fit on/off per scan (inner-51 mean, mm; `worse` where the fit lost):", "",
                  "| set | scan | " + " | ".join(f"{LABELS.get(m, m)} no fit | +fit" for m in methods) + " |",
                  "|---|---|" + "---|---|" * len(methods)]
        for r in rows:
            cells = []
            for m in methods:
                if r.get(m, {}).get("ok") and r.get(f"{m}/no_fit", {}).get("ok"):
                    a, b = r[f"{m}/no_fit"]["inner51_mm"], r[m]["inner51_mm"]
                    cells += [f"{a:.2f}", f"{b:.2f}" + (" worse" if b > a else "")]
                else:
                    cells += ["-", "-"]
            lines.append(f"| {r['set']} | {r['scan']} | " + " | ".join(cells) + " |")
    lines += ["", "Methods (ScanLandmarker parameters): " + "; ".join(f"`{m}` {METHODS[m]}" for m in methods) + "."]
    return "\n".join(lines) + "\n"


def stage_figure(summary, path: Path, method: str = "new") -> bool:
    """Bar chart: inner-51 mean per set for each stage of ``method`` (naive baseline, raw fused
    dlib, + offsets, no fit, + fit) beside the ICT-vertex convention floor and the target line;
    written as PNG (``core.io.write_bytes``). False when nothing to plot."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.core.io import write_bytes

    keys = [(f"{method}/naive", "naive baseline"), (f"{method}/raw", "raw fused dlib"),
            (f"{method}/calibrated", "+ offsets"), (f"{method}/no_fit", "+ geometric (no fit)"),
            (method, "+ model fit (output)"), (FLOOR, "ICT vertices on truth")]
    sets = [n for n, per in summary.items() if per.get(method, {}).get("inner51_mm") is not None]
    if not sets:
        return False
    fig, ax = plt.subplots(figsize=(1.4 * len(sets) + 2, 3.6))
    w = 0.8 / len(keys)
    for k, (v, label) in enumerate(keys):
        vals = [summary[n].get(v, {}).get("inner51_mm", np.nan) for n in sets]
        ax.bar(np.arange(len(sets)) + (k - len(keys) / 2 + 0.5) * w, vals, w, label=label)
    ax.axhline(TARGETS["inner51_mm"], color="k", ls="--", lw=1, label="target")
    ax.set_xticks(np.arange(len(sets)), sets, rotation=20, fontsize=8)
    ax.set_ylabel("inner-51 mean (mm)")
    ax.set_ylim(0, 1.45 * np.nanmax([summary[n].get(v, {}).get("inner51_mm", np.nan) for n in sets for v, _ in keys]))
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return True


def main(argv=None):
    from pipeline.data.sources import DEV_SEED, REPORT_SEED

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", default="report", help="'report' (REPORT_SEED, default), 'dev' (DEV_SEED) or a number")
    ap.add_argument("--n", type=int, default=5, help="scans per set (MeshMonk has one)")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--methods", default="current,new", help=f"comma-separated, among {', '.join(METHODS)}")
    ap.add_argument("--work", default=None, help="root of the evaluation scans (default: the shared cache of "
                    "pipeline.data.sources.eval_set_dir)")
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    ap.add_argument("--name", help="output file stem (default landmarks, landmarks_dev for the dev seed)")
    ap.add_argument("--markdown-only", metavar="JSON", help="re-render the table of a stored result and exit")
    ap.add_argument("--merge", metavar="JSON", nargs="+", help="with --markdown-only: first join these results "
                    "(runs of the same seed and methods on other sets, e.g. in parallel) into that JSON")
    args = ap.parse_args(argv)
    if args.merge and args.markdown_only:
        parts = [read_json(p) for p in args.merge]
        # the same scans measured by other methods in another run: one row per scan, methods joined
        joined = {}
        for part in parts:
            for r in part["scans"]:
                joined.setdefault((r["set"], r["scan"]), {}).update(r)
        res = {**parts[0], "scans": list(joined.values()),
               "methods": {m: c for part in parts for m, c in part["methods"].items()},
               "n": "/".join(sorted({str(p["n"]) for p in parts}, reverse=True)), "load_average": float(np.mean([p["load_average"] for p in parts])),
               "wall_seconds": max(p["wall_seconds"] for p in parts)}
        write_json(args.markdown_only, res)
    if args.markdown_only:
        res = read_json(args.markdown_only)
        res["summary"] = summarize(res["scans"], variants_of(res["methods"]))
        md = markdown(res["summary"], res["seed_name"], res["seed"], res["n"], res["load_average"], list(res["methods"]),
                      res["scans"])
        png = Path(args.markdown_only).with_name(Path(args.markdown_only).stem + "_stages.png")
        if stage_figure(res["summary"], png):
            md += f"\n![stages]({png.name})\n"
        write_text(Path(args.markdown_only).with_suffix(".md"), md)
        print(md)
        return
    seed = {"report": REPORT_SEED, "dev": DEV_SEED}.get(args.seed)
    seed = int(args.seed) if seed is None else seed
    seed_name = "report" if seed == REPORT_SEED else "dev" if seed == DEV_SEED else "other"
    methods = args.methods.split(",")
    if any(m not in METHODS for m in methods):
        ap.error(f"--methods must name only {', '.join(METHODS)}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    stem = args.name or ("landmarks" if seed_name == "report" else f"landmarks_{seed_name}")
    rows = run(args.sets.split(","), methods, args.work and Path(args.work), args.n, seed,
               partial=Path(args.out) / f"{stem}.partial.json")
    summary = summarize(rows, variants_of(methods))
    load = 0.5 * (load0 + os.getloadavg()[0])
    res = {"seed": seed, "seed_name": seed_name, "n": args.n, "methods": {m: METHODS[m] for m in methods},
           "summary": summary, "scans": rows, "targets": TARGETS, "load_average": load,
           "wall_seconds": time.perf_counter() - t0}
    out = Path(args.out)
    write_json(out / f"{stem}.json", res)
    md = markdown(summary, seed_name, seed, args.n, load, methods, rows)
    if stage_figure(summary, out / f"{stem}_stages.png"):
        md += f"\n![stages]({stem}_stages.png)\n"
    write_text(out / f"{stem}.md", md)
    print(md)


if __name__ == "__main__":
    from pipeline.core.threads import one_blas_thread

    with one_blas_thread():  # as the landmarks CLI runs
        main()
