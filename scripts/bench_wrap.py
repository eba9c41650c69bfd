#!/usr/bin/env python
"""Benchmark of the wrap stage (issue 12, "wrap outside the span"): the current method and the
new one side by side, in one process, on the same scans with the same landmarks.

    python scripts/bench_wrap.py [--seed REPORT_SEED] [--n 4] [--root /tmp/wrap/bench]

Scans come from ``pipeline.data.sources.make_eval_set`` (made and cleaned under ``--root`` when
missing, never in the repository): ``ict_neutral`` (the demo generator's heads), ``ict_expression``
(ICT expression mixes: smile, grimace, open jaw, brows, squint, mixed), ``surrey`` and
``surrey_expression`` (Surrey Face Model heads, built from real scans: outside the ICT span;
read from ``../shared`` at run time, rows skipped when absent), ``meshmonk`` (the real
DemoFace_10K). Out-of-span rows also come from the ICT scans plus smooth random bumps
(``smooth_bumps``). Landmarks: ground truth (``pipeline.wrap.demo.ground_truth_landmarks``; the
Surrey jaw points and MeshMonk's 63 undefined points get confidence 0) and the landmarks stage's
detections (``scan3dmm landmarks``, cached under ``--root``; the commit of ``pipeline/landmarks``
they came from is reported).

Methods: ``current`` = the wrap and stabilizer as they were at the start of this round
(``CURRENT``, ``CURRENT_STABILIZER``: identity + ICT's 53 expression shapes in [0, 1], NICP alpha
10, 3, 1, 0.3; stabilizer removes the wrap's expression once), ``new`` = ``NEW`` (the same plus the
motion-coherence warp between prior and NICP) with the same stabilizer; ``--landed`` adds ``landed`` = the wrap before issue 12 (prior:
identity modes + jawOpen, unbounded; stabilizer: jaw closing only). ``--variant NAME=JSON`` adds
Wrapper settings (for choosing on the dev seed). On the bump rows two diagnostics run beside
them: ``oracle_init`` (the new method's warp and NICP started from the true head without its bumps) and
``prior_only`` (the new shape-prior fit with a rigid NICP, alpha 1e4, one iteration).

Metrics (mm, raw-scan frame scaled to mm, so no alignment enters them):
* ``mean/p95/max``: ICT heads, per-vertex error to the true vertices over the face region
  (9409 vertices, incl. the neck below the scan's cut); ``observed_*`` over face vertices whose
  true position lies on the scan. Surrey and MeshMonk heads have no vertex correspondence with
  ICT: there ``mean/p95/max`` are the distances of the wrapped face vertices to the true
  (noise-free) surface, over those seen from the front on the base (``front_visible``: no mouth
  cavity, nostrils or inner lids, which a scanned surface closed across the lips lacks) whose
  closest true point lies inside its face region and off its boundary (tangential sliding is not
  seen by this measure).
* ``surface_*``: that surface measure on every set (ICT too, for comparison).
* ``scan_p95``: scan-to-wrap distance p95 over the face (scan vertices off the scan boundary
  whose closest wrap point lies on the face proper, ``pipeline.wrap.wrap.face_core_mask``).
* ``lm_wrap`` / ``lm_stage``: mean distance of the wrapped head's iBUG landmark vertices / of the
  landmark record's points to the true landmarks (inner 51 where defined; MeshMonk's 5).
* ``mouth``: stabilized head vs the true neutral head of the same identity (ICT sets), mean over
  the mandible region (the jawOpen-affected vertices) and over the face; Surrey expression heads:
  distance of the stabilized mandible region (seen from the front) to the neutral Surrey surface
  of the same identity.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.face.base_model import INNER51, load_base  # noqa: E402
from pipeline.geometry.topology import vertex_normals  # noqa: E402
from pipeline.core.io import load_mesh, write_json, write_text  # noqa: E402
from pipeline.core.status import read_status  # noqa: E402
from pipeline.face.surface import ScanSurface  # noqa: E402
from pipeline.wrap.demo import ground_truth_landmarks  # noqa: E402
from pipeline.wrap.frames import apply, read_landmarks  # noqa: E402
from pipeline.wrap.stabilize import MouthStabilizer  # noqa: E402
from pipeline.wrap.wrap import Wrapper, face_core_mask  # noqa: E402

log = logging.getLogger("bench_wrap")

# The wrap as landed before issue 12 (kept here as the named baseline, not in the package).
LANDED = {"prior_expressions": ["jawOpen"], "prior_expression_bounds": None, "prior_expression_prior": 0.1,
          "stiffness": [10.0, 1.0], "landmark_weight": [3.0, 0.0], "max_distance_mm": [10.0, 3.0], "max_iter": 5,
          "warp_beta_mm": None}
# The wrap and stabilizer at the start of this round (issue 12, second pass): the baseline.
CURRENT = {"stiffness": [10.0, 3.0, 1.0, 0.3], "landmark_weight": [3.0, 0.0, 0.0, 0.0],
           "max_distance_mm": [10.0, 5.0, 3.0, 3.0], "max_iter": 5, "backward_weight": [0.0, 0.0, 0.0, 0.0],
           "warp_beta_mm": None}
CURRENT_STABILIZER = {"neutralize_rounds": 1, "min_weight": 0.02}
# The stabilizer is the current one for both (round 6 compares wraps only).
NEW_STABILIZER = CURRENT_STABILIZER
# The candidate of round 7 (issue 12 item 4): a motion-coherence warp between the shape prior and
# NICP (``pipeline.wrap.nicp.coherent_warp``: a Gaussian-kernel displacement field, kernel width
# beta, RKHS-norm weight lambda, control points on the face proper), so the out-of-span part of a
# head moves the surface as a smooth field in space instead of where NICP's per-vertex stiffness
# leaves the prior's sliding. Chosen on the dev seed 1201 (the note of wrap.md). Round 6's
# candidate (point-to-plane scan->template rows, mu 4 at alpha 1, 0.3), round 5's (fine-level
# robust landmarks), fine-level landmarks (beta 1) and the final projection stay options, run
# with --variant.
NEW = {"warp_beta_mm": 25.0, "warp_smoothness": 30.0}
PRIOR_ONLY = {"stiffness": [1e4], "landmark_weight": [0.0], "max_distance_mm": [3.0], "max_iter": 1,
              "warp_beta_mm": None}
SETS = ("ict_neutral", "ict_expression", "surrey", "surrey_expression", "meshmonk")


def smooth_bumps(points_on_head, normals, rng, n_bumps=12, radius_mm=25.0, amplitude_mm=4.0):
    """A smooth random displacement field outside the ICT identity span: a sum of Gaussian
    bumps u(x) = sum_k a_k n_k exp(-|x - c_k|^2 / (2 r^2)) with centres c_k on the head surface,
    directions n_k its normals there, amplitudes a_k ~ U(-A, A). Returns u as a function of
    space, so the scan and its ground truth move together."""
    k = rng.choice(len(points_on_head), n_bumps, replace=False)
    c, nk, a = points_on_head[k], normals[k], rng.uniform(-amplitude_mm, amplitude_mm, n_bumps)

    def field(X):
        w = np.exp(-((X[:, None, :] - c[None]) ** 2).sum(-1) / (2 * radius_mm ** 2))  # (N, K)
        return (w * a[None]) @ nk

    return field


def landmarks_commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h %cI", "--", "pipeline/landmarks"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except Exception:  # noqa: BLE001 - informative only
        return "unknown"


def prepare(name: str, folder: Path, n: int, seed: int, detect: bool) -> list[dict]:
    """Make, clean and landmark (ground truth; detected when asked) the scans of one set."""
    from pipeline.clean.cli import clean_one
    from pipeline.clean.repair import CleanParams
    from pipeline.data.sources import ground_truth_path, make_eval_set

    out = []
    for sdir in make_eval_set(name, folder, n, seed):
        sid = sdir.name
        clean = folder / "clean" / sid
        if not (clean / "status.json").exists():
            clean_one(str(sdir / "status.json"), str(clean), CleanParams(), record_failure=True, scan_id=sid)
        if not read_status(clean / "status.json").ok:
            log.warning("%s/%s: clean failed: %s", name, sid, read_status(clean / "status.json").reason)
            continue
        gtf = ground_truth_path(sdir)
        recs = {"ground truth": ground_truth_landmarks(clean / "status.json", gtf, folder / "landmarks_gt" / sid, sid)}
        det = folder / "landmarks_detected" / sid
        if detect and not (det / "status.json").exists():
            subprocess.run([str(Path(sys.executable).parent / "scan3dmm"), "landmarks", str(clean / "status.json"), "--out", str(det), "--record-failure",
                            "-q"], check=False)
            write_text(det / "commit.txt", landmarks_commit() + "\n")
        if detect and (det / "status.json").exists() and read_status(det / "status.json").ok:
            recs["detected"] = det / "status.json"
        out.append({"set": name, "scan": sid, "gt": gtf, "records": recs,
                    "detected_commit": (det / "commit.txt").read_text().strip() if (det / "commit.txt").exists() else None})
    return out


class Truth:
    """Ground truth of one scan in raw-frame millimetres."""

    def __init__(self, gtf: Path):
        z = np.load(gtf, allow_pickle=False)
        self.g = {k: z[k] for k in z.files}
        self.to_mm = float(self.g["to_mm"])
        mm = self.to_mm
        self.vertices = self.g["vertices"] * mm if "vertices" in self.g else None
        self.neutral = self.g["vertices_neutral"] * mm if "vertices_neutral" in self.g else None
        self.landmarks = self.g["landmarks68"] * mm
        self.surface = ScanSurface(self.g["surface_vertices"] * mm, self.g["surface_faces"], boundary_rings=2)
        fm = np.asarray(self.g["surface_face_mask"], bool)
        self.surface_face_tri = fm[np.asarray(self.g["surface_faces"])].all(axis=1)
        self.neutral_surface = None
        if str(self.g.get("source")) == "surrey" and "alpha" in self.g and np.any(self.g.get("expression_weights", [])):
            # The neutral Surrey head of the same identity, made as the true surface is (the
            # model read from ../shared at run time, Loop-subdivided the same way).
            from pipeline.data.sources import SurreyScanConfig, _loop, _surrey

            sfm = _surrey()
            Vn, Fn = _loop(sfm.shape(self.g["alpha"]), sfm.triangles, SurreyScanConfig().subdivisions)
            self.neutral_surface = ScanSurface(apply(self.g["scan_from_model"], Vn) * mm, Fn, boundary_rings=2)

    def bumped(self, field_mm):
        """A copy whose head, surface and landmarks moved by the displacement ``field_mm``."""
        t = object.__new__(Truth)
        t.__dict__.update(self.__dict__)
        t.vertices = self.vertices + field_mm(self.vertices)
        t.neutral = None
        t.landmarks = self.landmarks + field_mm(np.nan_to_num(self.landmarks))
        S = self.surface.vertices.astype(float)
        t.surface = ScanSurface(S + field_mm(S), self.surface.faces, boundary_rings=2)
        return t


def front_visible(base, offset_mm=0.3) -> np.ndarray:
    """Base vertices seen from the front (a ray from the vertex toward +z leaves the head):
    without the mouth cavity and inner lips, the nostrils and the eyelids' inner sides, which a
    scanned surface (closed across the lips, as the Surrey model is) has no counterpart of."""
    import open3d as o3d

    V = base.vertices.astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(base.faces.astype(np.uint32)))
    rays = np.c_[V + np.float32([0, 0, offset_mm]), np.tile(np.float32([0, 0, 1]), (len(V), 1))]
    return ~np.isfinite(scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy())


def evaluate(base, V_mm, truth: Truth, scan_surface: ScanSurface, scan_V_mm, lm_record_mm, face, core, visible):
    """The metrics of the module docstring for one wrapped head (raw frame, mm)."""
    out = {}
    if truth.vertices is not None:
        e = np.linalg.norm(V_mm - truth.vertices, axis=1)
        p, tri, _ = scan_surface.closest(truth.vertices)
        seen = face & (np.linalg.norm(p - truth.vertices, axis=1) <= 1.0) & ~scan_surface.on_boundary[tri]
        out.update(mean=float(e[face].mean()), p95=float(np.percentile(e[face], 95)), max=float(e[face].max()),
                   observed_mean=float(e[seen].mean()), observed_p95=float(np.percentile(e[seen], 95)))
        # The error split along the true head's normals: the normal part a surface fit sees, the
        # tangential part (sliding along the surface) only landmarks and the model constrain.
        nt = vertex_normals(truth.vertices, base.faces.astype(np.int64))
        d = V_mm - truth.vertices
        en = np.abs(np.einsum("ij,ij->i", d, nt))
        out.update(normal_mean=float(en[face].mean()),
                   tangential_mean=float(np.linalg.norm(d - np.einsum("ij,ij->i", d, nt)[:, None] * nt, axis=1)[face].mean()))
    p, tri, _ = truth.surface.closest(V_mm)
    cover = face & visible & truth.surface_face_tri[tri] & ~truth.surface.on_boundary[tri]
    d = np.linalg.norm(p - V_mm, axis=1)[cover]
    out.update(surface_mean=float(d.mean()), surface_p95=float(np.percentile(d, 95)), surface_max=float(d.max()),
               surface_vertices=int(cover.sum()))
    if truth.vertices is None:
        out.update(mean=out["surface_mean"], p95=out["surface_p95"], max=out["surface_max"])
    # Scan to wrap over the face.
    wrap = ScanSurface(V_mm, base.faces)
    q, tri, _ = wrap.closest(scan_V_mm)
    on_face = core[base.faces[tri]].all(axis=1) & ~scan_surface.on_boundary_vertex
    out["scan_p95"] = float(np.percentile(np.linalg.norm(q - scan_V_mm, axis=1)[on_face], 95))
    known = np.isfinite(truth.landmarks).all(axis=1)
    pts = np.intersect1d(np.flatnonzero(known), INNER51) if known[INNER51].sum() >= 5 else np.flatnonzero(known)
    out["lm_wrap"] = float(np.linalg.norm(V_mm[base.landmarks68[pts]] - truth.landmarks[pts], axis=1).mean())
    out["lm_stage"] = float(np.linalg.norm(lm_record_mm[pts] - truth.landmarks[pts], axis=1).mean())
    return out


def main(argv=None):
    from pipeline.data.sources import DEV_SEED, REPORT_SEED, set_available

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=REPORT_SEED, help=f"eval-set seed (dev {DEV_SEED}, report {REPORT_SEED})")
    ap.add_argument("--n", type=int, default=4, help="scans per set")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--root", default="/tmp/wrap/bench", help="scratch folder for the eval sets (outside the repo)")
    ap.add_argument("--bumps", type=int, default=2, help="scans per ICT set also run with smooth random bumps")
    ap.add_argument("--bump-mm", type=float, default=4.0, help="bump amplitude (mm)")
    ap.add_argument("--no-detect", action="store_true", help="ground-truth landmarks only")
    ap.add_argument("--variant", action="append", default=[], help="NAME=JSON extra Wrapper settings")
    ap.add_argument("--landed", action="store_true", help="also run the wrap as landed before issue 12")
    ap.add_argument("--prepare-only", action="store_true", help="make, clean and landmark the scans, then stop")
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"), help="folder for wrap.json / wrap.md")
    ap.add_argument("--note", help="markdown file: the 'what changed' paragraph put at the top of wrap.md")
    ap.add_argument("--merge", nargs="+", help="wrap.json files of parallel runs (disjoint --sets) to combine into --out")
    args = ap.parse_args(argv)
    if args.merge:
        print(markdown(merge(args.merge, args.out, args.seed, Path(args.note).read_text().strip() if args.note else None)))
        return 0
    load_start = os.getloadavg()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    t_start = time.perf_counter()
    base = load_base()
    face = base.face_mask
    F = base.faces.astype(np.int64)
    methods = {"landed": (Wrapper(**LANDED).fit(), MouthStabilizer(neutralize=False).fit())} if args.landed else {}
    methods["current"] = (Wrapper(**CURRENT).fit(), MouthStabilizer(**CURRENT_STABILIZER).fit())
    methods["new"] = (Wrapper(**NEW).fit(), MouthStabilizer(**NEW_STABILIZER).fit())
    prior_only = Wrapper(**PRIOR_ONLY).fit()
    for v in args.variant:
        name, js = v.split("=", 1)
        methods[name] = (Wrapper(**json.loads(js)).fit(), MouthStabilizer().fit())
    region = MouthStabilizer(neutralize=False).fit().free_  # mandible region (jawOpen-affected)
    core = face_core_mask(base)  # the face proper (scan-to-wrap distance over the face)
    visible = front_visible(base)  # surface measure: no mouth cavity, nostrils, inner lids
    root = Path(args.root)
    items, skipped = [], []
    for name in args.sets.split(","):
        if not set_available(name):
            skipped.append(name)
            continue
        items += prepare(name, root / f"{name}-{args.seed}", args.n, args.seed, not args.no_detect)
    t_prep = time.perf_counter() - t_start
    if args.prepare_only:
        log.info("prepared %d scans in %.0f s", len(items), t_prep)
        return 0
    rows, n_bumps = [], {}
    for it in items:
        truth0 = Truth(it["gt"])
        for kind, rec in it["records"].items():
            st = read_status(rec)
            folder = Path(rec).parent
            lms = read_landmarks(folder / st.outputs["landmarks"])
            mesh = load_mesh(folder / st.outputs["aligned"])
            Vs, Fs = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
            to_mm = np.diag([truth0.to_mm] * 3 + [1.0]) @ lms.base_to_raw  # record base frame -> raw mm
            cases = [(it["set"], kind, Vs, lms, truth0)]
            if kind == "ground truth" and truth0.vertices is not None and n_bumps.get(it["set"], 0) < args.bumps:
                rng = np.random.default_rng(1000 + 10 * list(SETS).index(it["set"]) + n_bumps.get(it["set"], 0))
                G_rec = apply(np.linalg.inv(to_mm), truth0.vertices)
                field = smooth_bumps(G_rec[face], vertex_normals(G_rec, F)[face], rng, amplitude_mm=args.bump_mm)

                def field_mm(X, _f=field, _T=to_mm):  # the same field in raw-frame mm
                    return apply(_T, apply(np.linalg.inv(_T), X) + _f(apply(np.linalg.inv(_T), X))) - X

                lms_b = dataclasses.replace(lms, base68=lms.base68 + field(lms.base68),
                                            ears_base=None if lms.ears_base is None else lms.ears_base + field(lms.ears_base))
                tb = truth0.bumped(field_mm)
                tb.oracle_init = G_rec  # the true head without the bumps (record base frame)
                cases.append((it["set"] + "+bumps", kind, Vs + field(Vs), lms_b, tb))
                n_bumps[it["set"]] = n_bumps.get(it["set"], 0) + 1
            for set_name, kind_, V0, lm, truth in cases:
                scan_mm = apply(to_mm, V0)
                ss = ScanSurface(scan_mm, Fs)
                bv = np.zeros(len(scan_mm), bool)
                bv[Fs[ss.on_boundary].ravel()] = True
                ss.on_boundary_vertex = bv
                lm_rec = apply(to_mm, lm.base68)
                row = {"set": set_name, "scan": it["scan"], "landmarks": kind_,
                       "detected_commit": it["detected_commit"] if kind_ == "detected" else None}
                done = {}  # methods with the same Wrapper settings share the wrap (timed once)
                priors = {}  # methods with the same prior settings share the prior fit (its CPU counted in each)
                for mname, (w, stab) in methods.items():
                    key = json.dumps(w.params_, sort_keys=True, default=str)
                    t = time.perf_counter()
                    tc = time.process_time()
                    try:
                        if key not in done:
                            pk = w.prior_key()
                            shared = priors.get(pk)
                            r_ = w.wrap(V0, Fs, lm, prior=None if shared is None else shared[:2])
                            if shared is None:
                                priors[pk] = (r_.prior_vertices, r_.prior, r_.metrics["cpu_seconds_prior"],
                                              r_.metrics["seconds_prior"])
                            else:  # count the shared prior fit's time as this method's own
                                r_.seconds_ = time.perf_counter() - t + shared[3]
                                r_.cpu_seconds_ = time.process_time() - tc + shared[2]
                            done[key] = (r_, None)
                    except Exception as exc:  # noqa: BLE001 - a failure is a result
                        done[key] = (None, f"{type(exc).__name__}: {exc}")
                    if done[key][0] is None:
                        row[mname] = {"error": done[key][1]}
                        continue
                    res = done[key][0]
                    if not hasattr(res, "seconds_"):
                        res.seconds_ = time.perf_counter() - t
                        res.cpu_seconds_ = time.process_time() - tc
                    dt = res.seconds_
                    V = apply(to_mm, res.vertices)
                    m = evaluate(base, V, truth, ss, scan_mm, lm_rec, face, core, visible)
                    m["seconds"] = dt
                    m["cpu_seconds"] = res.cpu_seconds_
                    m["expressions"] = {k: round(v, 3) for k, v in res.prior.items()
                                        if k in base.expression_names and abs(v) > 0.05}
                    if truth.neutral is not None:
                        c = res.prior
                        ex = {k: v for k, v in c.items() if k in base.expression_names}
                        t = time.perf_counter()
                        sres = (stab.transform(res.vertices, ex, c["scale"], [c["rx"], c["ry"], c["rz"]])
                                if stab.neutralize else stab.transform(res.vertices))
                        Vn = apply(to_mm, sres.vertices)
                        en = np.linalg.norm(Vn - truth.neutral, axis=1)
                        m.update(mouth=float(en[region].mean()), mouth_face=float(en[face].mean()),
                                 mouth_unstabilized=float(np.linalg.norm(V - truth.neutral, axis=1)[region].mean()),
                                 mouth_opening_after=sres.opening_after_mm, stabilize_seconds=time.perf_counter() - t)
                    if getattr(truth, "neutral_surface", None) is not None:
                        # Surrey expression heads: stabilized wrap vs the neutral Surrey surface
                        # (distance; no vertex correspondence), mandible region seen from the front.
                        c = res.prior
                        ex = {k: v for k, v in c.items() if k in base.expression_names}
                        sres = (stab.transform(res.vertices, ex, c["scale"], [c["rx"], c["ry"], c["rz"]])
                                if stab.neutralize else stab.transform(res.vertices))
                        ns = truth.neutral_surface

                        def to_neutral(X, _ns=ns):
                            p, tri, _ = _ns.closest(X)
                            ok = region & visible & truth.surface_face_tri[tri] & ~_ns.on_boundary[tri]
                            return float(np.linalg.norm(p - X, axis=1)[ok].mean())

                        m.update(mouth=to_neutral(apply(to_mm, sres.vertices)), mouth_unstabilized=to_neutral(V))
                    row[mname] = m
                if getattr(truth, "oracle_init", None) is not None:
                    # Floor of the bump rows: the new NICP schedule started from the true head
                    # without its bumps (a perfect prior fit); what stays is what a registration
                    # that sees only the surface cannot recover (the bumps' tangential motion).
                    w = methods["new"][0]
                    t = time.perf_counter()
                    # the new method's stages after the prior (warp, NICP), started from the true head
                    r = w.wrap(V0, Fs, lm, prior=(truth.oracle_init, {}))
                    row["oracle_init"] = {**evaluate(base, apply(to_mm, r.vertices), truth, ss, scan_mm, lm_rec, face,
                                                     core, visible), "seconds": time.perf_counter() - t}
                    t = time.perf_counter()
                    r = prior_only.wrap(V0, Fs, lm)
                    row["prior_only"] = {**evaluate(base, apply(to_mm, r.vertices), truth, ss, scan_mm, lm_rec, face,
                                                    core, visible), "seconds": time.perf_counter() - t}
                if "expression_names" in truth.g:
                    row["true_expressions"] = {str(k): round(float(v), 3) for k, v in
                                               zip(truth.g["expression_names"], truth.g["expression_weights"])}
                    if truth.vertices is not None:  # ICT: the weights are comparable
                        for mname in methods:
                            if "expressions" not in row.get(mname, {}):
                                continue
                            fit = row[mname]["expressions"]
                            tr = row["true_expressions"]
                            row[mname]["expression_error"] = float(np.mean([abs(fit.get(k, 0.0) - v) for k, v in tr.items()])) if tr else 0.0
                            row[mname]["expression_spurious"] = float(sum(v for k, v in fit.items() if k not in tr))
                log.info("%s", json.dumps(row, default=float))
                rows.append(row)
    out = summarize(rows, methods, args, skipped, load_start, t_prep, time.perf_counter() - t_start)
    if args.note:
        out["note"] = Path(args.note).read_text().strip()
    write_json(Path(args.out) / "wrap.json", out)
    md = markdown(out)
    write_text(Path(args.out) / "wrap.md", md)
    print(md)
    return 0


KEYS = ("mean", "p95", "max", "observed_mean", "observed_p95", "normal_mean", "tangential_mean", "surface_mean", "surface_p95", "scan_p95", "lm_wrap",
        "lm_stage", "mouth", "mouth_face", "mouth_unstabilized", "seconds", "cpu_seconds", "stabilize_seconds", "expression_error",
        "expression_spurious")


def summarize(rows, methods, args, skipped, load_start, t_prep, t_total):
    summary = {}
    for set_name in dict.fromkeys(r["set"] for r in rows):
        for kind in ("ground truth", "detected"):
            rr = [r for r in rows if r["set"] == set_name and r["landmarks"] == kind]
            if not rr:
                continue
            ent = {"scans": len(rr)}
            for m in [*methods, "oracle_init", "prior_only"]:
                if not any(m in r for r in rr):
                    continue
                ok = [r[m] for r in rr if m in r and "error" not in r[m]]
                ent[m] = {k: float(np.mean([x[k] for x in ok])) for k in KEYS if ok and all(k in x for x in ok)}
                ent[m]["failed"] = len(rr) - len(ok)
            summary[f"{set_name} | {kind}"] = ent
    commits = sorted({r["detected_commit"] for r in rows if r.get("detected_commit")})
    named = {"landed": LANDED, "current": {**CURRENT, "stabilizer": CURRENT_STABILIZER},
             "new": {"wrap": NEW or "Wrapper() defaults", "stabilizer": NEW_STABILIZER}}
    return {"seed": args.seed, "n_per_set": args.n, "methods": {m: named.get(m, m) for m in methods},
            "skipped_sets": skipped, "detected_landmarks_commit": commits, "load_average_start": load_start,
            "load_average_end": os.getloadavg(), "seconds_prepare": t_prep, "seconds_total": t_total,
            "summary": summary, "rows": rows, "machine": "2 shared cores (other developers' jobs running), no GPU"}


def markdown(out):
    md = ["# Wrap benchmark (issue 12: wrap outside the span)", "",
          f"Eval sets from `pipeline.data.sources`, seed {out['seed']}, {out['n_per_set']} scans per set; methods side "
          f"by side in one process on the same scans and landmarks"
          + (f" ({len(out['merged_from'])} such processes in parallel, one per set, merged)" if out.get("merged_from") else "")
          + ". Detected landmarks from `scan3dmm landmarks` at "
          f"commit {', '.join(out['detected_landmarks_commit']) or '-'}. "
          + (f"Total {out['seconds_total'] / 60:.1f} min (of which making/cleaning/landmarking scans "
             f"{out['seconds_prepare'] / 60:.1f}); " if out["seconds_total"] is not None else
             "Parallel runs per set, cut at the session deadline: the rows finished (n per row below), read "
             "from their logs (" + "; ".join(f"{', '.join(p['sets'])} {p['first_row']} - {p['last_row']}"
                                               for p in out.get("merged_from", [])) + "); ")
          + f"1-min load {out['load_average_start'][0]:.1f} at the start, {out['load_average_end'][0]:.1f} at the end."
          + (f" Skipped (source absent): {', '.join(out['skipped_sets'])}." if out["skipped_sets"] else ""), "",
          *([out["note"], ""] if out.get("note") else []),
          "| set | landmarks | method | n | face mean | p95 | max | observed mean | normal / tangential | "
          "surface mean / p95 | scan p95 | lm wrap / stage | mouth (face) | s/scan (CPU) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(v, k, fmt="{:.3f}"):
        return fmt.format(v[k]) if k in v else "-"

    for key, ent in out["summary"].items():
        set_name, kind = key.split(" | ")
        for m, v in ent.items():
            if not isinstance(v, dict):
                continue
            if not any(k in v for k in KEYS):
                md.append(f"| {set_name} | {kind} | {m} | {ent['scans']} | failed | | | | | | | | | |")
                continue
            md.append(f"| {set_name} | {kind} | {m} | {ent['scans'] - v['failed']} | {f(v, 'mean')} | {f(v, 'p95')} | "
                      f"{f(v, 'max', '{:.2f}')} | {f(v, 'observed_mean')} | {f(v, 'normal_mean')} / {f(v, 'tangential_mean')} | "
                      f"{f(v, 'surface_mean')} / {f(v, 'surface_p95')} | "
                      f"{f(v, 'scan_p95')} | {f(v, 'lm_wrap', '{:.2f}')} / {f(v, 'lm_stage', '{:.2f}')} | "
                      f"{f(v, 'mouth')} ({f(v, 'mouth_face')}) | {f(v, 'seconds', '{:.1f}')} ({f(v, 'cpu_seconds', '{:.1f}')}) |")
    st = [(k, m, v["stabilize_seconds"]) for k, ent in out["summary"].items() for m, v in ent.items()
          if isinstance(v, dict) and "stabilize_seconds" in v]
    if st:
        md += ["", "Stabilizer seconds per head (ICT sets): " + "; ".join(f"{k} {m} {x:.2f}" for k, m, x in st)]
    md += ["", "Targets (issue 12, deliver 4), `new` method:", ""]
    for key, ent in out["summary"].items():
        v = ent.get("new", {})
        if "mean" not in v:
            continue
        checks = []
        if not key.startswith("meshmonk"):
            checks.append(f"face mean {v['mean']:.3f} <= 0.5 {'met' if v['mean'] <= 0.5 else 'NOT met'}, "
                          f"p95 {v['p95']:.3f} <= 1.5 {'met' if v['p95'] <= 1.5 else 'NOT met'}")
        if key.startswith(("meshmonk", "surrey")):
            checks.append(f"scan p95 {v['scan_p95']:.3f} <= 1 {'met' if v['scan_p95'] <= 1.0 else 'NOT met'}")
        if key.endswith("detected"):
            checks.append(f"landmark vertices {v['lm_wrap']:.2f} vs stage {v['lm_stage']:.2f} "
                          f"{'met' if v['lm_wrap'] <= v['lm_stage'] else 'NOT met'}")
        if "mouth" in v:
            checks.append(f"mouth {v['mouth']:.3f} <= 1 {'met' if v['mouth'] <= 1.0 else 'NOT met'}")
        md.append(f"- {key}: " + "; ".join(checks))
    bumps = [(k, ent) for k, ent in out["summary"].items() if "+bumps" in k and "oracle_init" in ent and "prior_only" in ent]
    if bumps:
        md += ["", "Bump rows, where the per-vertex error is (mean over the face, normal / tangential to the true "
               "head, mm): the shape prior alone -> the wrap -> the oracle (the new method's warp and NICP from the true head without "
               "bumps):", ""]
        for k, ent in bumps:
            a, b, c = ent["prior_only"], ent["new"], ent["oracle_init"]
            md.append(f"- {k}: prior {a['mean']:.3f} ({a['normal_mean']:.3f} / {a['tangential_mean']:.3f}) -> wrap "
                      f"{b['mean']:.3f} ({b['normal_mean']:.3f} / {b['tangential_mean']:.3f}) -> oracle {c['mean']:.3f} "
                      f"({c['normal_mean']:.3f} / {c['tangential_mean']:.3f}); p95 wrap {b['p95']:.2f}, oracle {c['p95']:.2f}; "
                      f"surface (what the scan shows) wrap {b['surface_mean']:.3f} / p95 {b['surface_p95']:.3f}")
        md += ["", "NICP removes the prior's normal error and keeps most of its sliding: the scan does not show it. "
               "What the scan does not show is the regulariser's choice: NICP's per-vertex stiffness keeps the prior's "
               "sliding, the motion-coherence warp moves a region as one smooth field in space (which is how the bumps "
               "were made: a Gaussian-kernel field contains them, so on these rows the warp is favoured by "
               "construction; the real MeshMonk face's landmark vertices are the check that does not share it)."]
    ex = [(k, m, v) for k, ent in out["summary"].items() for m, v in ent.items()
          if isinstance(v, dict) and "expression_error" in v and k.startswith("ict_expression |")]
    if ex:
        md += ["", "Expression weights (ICT expression heads): mean |fitted - true| over the true blendshapes, and the "
               "sum of weights > 0.05 on blendshapes not in the truth:", ""]
        md += [f"- {k.split(' | ')[1]} landmarks, {m}: error {v['expression_error']:.3f}, spurious {v['expression_spurious']:.2f}"
               for k, m, v in ex]
    md += ["", "Columns (mm): ICT rows `face mean/p95/max` = per-vertex error to the true head over the face region "
           "(9409 vertices, incl. the neck below the scan cut), `observed` = the face vertices whose true position is "
           "on the scan; Surrey/MeshMonk rows (no ICT correspondence) `face mean/p95/max` = distance of the wrapped "
           "face vertices to the true noise-free surface inside its face region (`surface`, given for every set; it "
           "does not see tangential sliding). `+bumps` = the same ICT scan and truth plus 12 smooth Gaussian bumps "
           "(radius 25 mm, amplitude up to 4 mm; outside every span), ground-truth landmarks moved with them. "
           "Their per-vertex truth is x + u(x): each bump pushes along the normal at its centre, so away from "
           "the centre it also slides points along the surface, a motion no surface measurement shows (the "
           "scan is the same whichever way points slid); only the 68 landmarks and the model's sense of "
           "correspondence carry it. `normal / tangential` = the per-vertex error split along the true head's "
           "normals. `oracle_init` = the new method's warp and NICP started from the true head without its bumps (a perfect "
           "prior): what a registration that sees only the surface keeps of the sliding; `prior_only` = the "
           "shape-prior fit alone (rigid NICP, alpha 1e4, one iteration). "
           "`scan p95` = scan-to-wrap distance p95 over the face. `lm wrap / stage` = mean distance to the true "
           "landmarks (inner 51 where defined, MeshMonk's 5) of the wrapped head's landmark vertices / of the "
           "landmark record's points (0 with ground-truth landmarks). `mouth` = stabilized head vs the true neutral "
           "head of the same identity, mean over the mandible region (jawOpen-affected vertices) and over the face "
           "(ICT sets); surrey_expression: distance of the stabilized mandible region to the neutral Surrey surface of "
           "the same identity (no vertex correspondence). `landed` (with --landed) = identity + jawOpen prior "
           "(unbounded), NICP alpha 10, 1, jaw-closing stabilizer; `current` = the wrap at the start of this round "
           "(identity + 53 ICT expressions in [0, 1], NICP alpha 10, 3, 1, 0.3) with the stabilizer removing the "
           "wrap's expression once (template->scan correspondences only; the `Wrapper()` defaults); `new` = the same "
           "plus a motion-coherence warp between the prior and NICP (`NEW`: Gaussian-kernel displacement field, beta "
           f"{NEW.get('warp_beta_mm')} mm, lambda {NEW.get('warp_smoothness')}, control points on the face proper), "
           "same stabilizer; both on the active-set prior QP (the same minimiser "
           "as the BVLS of earlier rounds to 1e-12). Methods with the same settings share one wrap, timed once; "
           "methods with the same prior settings share the prior fit (its time counted in each). `s/scan (CPU)` = wrap wall seconds per scan on the loaded 2-core machine (process CPU seconds, all threads, which the load does not inflate).", ""]
    return "\n".join(md)


def merge(json_paths, out_dir, seed=None, note=None):
    """One wrap.json / wrap.md from runs of the same code on disjoint sets run as parallel
    processes (``--sets`` each; a loaded machine): rows concatenated, summary recomputed; the
    total time is the longest run's, the load the extremes."""
    from pipeline.core.io import read_json

    parts = [read_json(p) if str(p).endswith(".json") else rows_from_log(p) for p in json_paths]
    rows = [r for p in parts for r in p["rows"]]
    methods = dict.fromkeys(m for p in parts for m in p["methods"])
    args = argparse.Namespace(seed=seed if seed is not None else parts[0]["seed"], n=max(p["n_per_set"] for p in parts))
    skipped = sorted({s for p in parts for s in p["skipped_sets"]})
    total = [p["seconds_total"] for p in parts]
    out = summarize(rows, methods, args, skipped, max((p["load_average_start"] for p in parts), key=lambda x: x[0]),
                    max(p["seconds_prepare"] for p in parts), max(total) if all(t is not None for t in total) else None)
    out["load_average_end"] = max((p["load_average_end"] for p in parts), key=lambda x: x[0])
    out["merged_from"] = [{"sets": sorted({r["set"] for r in p["rows"]}), "n_per_set": p["n_per_set"],
                           "seconds_total": p["seconds_total"], "log": p.get("log"), "first_row": p.get("first_row"),
                           "last_row": p.get("last_row")} for p in parts]
    if note:
        out["note"] = note
    write_json(Path(out_dir) / "wrap.json", out)
    write_text(Path(out_dir) / "wrap.md", markdown(out))
    return out


def rows_from_log(path):
    """A run's rows from its log (each finished row is logged as one JSON line): for a run cut
    short at a deadline, whose wrap.json was never written. Timing is from the rows' stamps."""
    import datetime

    rows, stamps = [], []
    for line in Path(path).read_text().splitlines():
        if " bench_wrap: {" in line:
            rows.append(json.loads(line.split(" bench_wrap: ", 1)[1]))
            stamps.append(datetime.datetime.strptime(line[:19], "%Y-%m-%d %H:%M:%S"))
    methods = [m for m in dict.fromkeys(k for r in rows for k, v in r.items() if isinstance(v, dict)
                                        and k not in ("oracle_init", "prior_only", "true_expressions"))]
    return {"seed": None, "n_per_set": max([sum(r["set"] == s and r["landmarks"] == "ground truth" for r in rows)
                                            for s in {r["set"] for r in rows}] or [0]),
            "rows": rows, "methods": methods, "skipped_sets": [], "load_average_start": [float("nan")] * 3,
            "load_average_end": list(os.getloadavg()), "seconds_prepare": 0.0, "seconds_total": None,
            "log": str(path), "first_row": str(min(stamps)) if stamps else None, "last_row": str(max(stamps)) if stamps else None}


def rewrite_markdown(json_path, md_path):
    """Regenerate the table from a stored wrap.json (no rerun)."""
    from pipeline.core.io import read_json

    write_text(md_path, markdown(read_json(json_path)))


if __name__ == "__main__":
    from pipeline.core.threads import one_blas_thread

    with one_blas_thread():
        sys.exit(main())
