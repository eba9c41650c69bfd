#!/usr/bin/env python
"""Benchmark of ILSCM local map editing against LSCM with hard constraints (libigl) and SLIM
(libigl, symmetric Dirichlet, soft constraints), on the same patches and constraints.

SLIM is run at several soft-constraint weights (libigl ``soft_p``), with 20 and if needed 200
iterations; the residual comparison uses the first run whose landmarks reach ILSCM's tolerance
(the same problem solved to the same accuracy); the session-1 setting (1e5, 20 it) is a row.

Cases with ground truth: pairs of ICT identities (the identity map is exact), B remeshed
(pymeshlab isotropic), the initial map drifted in one region (nose, mouth, ear); and 2D disk
cases where hard-constrained LSCM flips (one near the thesis' 11K-face segment size for timing);
the face cases once more with both identities subdivided (source segments of 1.5-6.6K faces).

Writes reports/bench/ilscm.json and reports/bench/ilscm.md.
    python scripts/bench_ilscm.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import logging
import os
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from pipeline.core.io import write_json, write_text
from pipeline.geometry.topology import boundary_vertices
from pipeline.mapping.embeddings import tutte_embedding
from pipeline.mapping.holes import fill_holes_with_strips
from pipeline.mapping.edit import apply_solution, prepare_region
from pipeline.mapping.ilscm import ILSCM, PointConstraints
from pipeline.mapping.lscm_step import lscm_step_matrix, vertex_areas
from pipeline.mapping.metrics import conformal_distortion, flipped, geodesic_error, lscm_residual, signed_areas
from pipeline.mapping.synthetic import disk_mesh, make_case, visible_face_mask

log = logging.getLogger("scan3dmm.bench")
ROOT = Path(__file__).resolve().parents[1]
THESIS_SECONDS, THESIS_FACES, THESIS_ITERS = 8.67, 11000, 27   # thesis Table 3.1 (MATLAB)
SLIM_ITERS = 20
SLIM_WEIGHTS = (1e3, 1e5, 1e7, 1e9)   # libigl soft_p sweep
SLIM_ITERS_LONG = 200                 # SLIM needs many iterations to pull stiff soft constraints home


def lscm_hard(V3, F, b, bc):
    import igl

    uv, _ = igl.lscm(np.ascontiguousarray(V3, float), np.ascontiguousarray(F, np.int64), np.asarray(b, np.int64),
                     np.ascontiguousarray(bc, float))
    return np.asarray(uv)


def slim(V3, F, U0, b, bc, soft_p=1e5, iters=SLIM_ITERS):
    import igl

    data = igl.slim_precompute(np.asfortranarray(V3, float), np.asfortranarray(F, np.int32), np.asfortranarray(U0, float),
                               igl.MappingEnergyType.SYMMETRIC_DIRICHLET, np.asarray(b, np.int32),
                               np.asfortranarray(bc, float), soft_p)
    return np.asarray(igl.slim_solve(data, iters))[:, :2]


def flip_free_start(V3, F, U0):
    """SLIM's own initialisation (Rabinovich et al. 2017, sec. 5; libigl's SLIM tutorial): Tutte's
    barycentric embedding (``mapping.embeddings.tutte_embedding``: longest boundary loop on a circle,
    uniform weights; flip-free on a disk by Tutte's theorem, so the segment's inner holes are
    first closed by ``fill_holes_with_strips`` as for ABF++), mirrored if needed to the input
    layout's orientation and similarity-fitted to it (least squares over all vertices, no
    reflection) so the soft constraints start near their targets. SLIM's symmetric Dirichlet
    energy is infinite on a folded triangle: started from the input map's folds it cannot
    recover (the session-1..3 baseline did that)."""
    F_closed = np.r_[F, fill_holes_with_strips(np.asarray(V3, float), F)]   # holes (nostrils) closed: a disk
    uv = tutte_embedding(np.asarray(V3, float), F_closed)
    s0 = np.sign(signed_areas(U0, F).sum()) or 1.0
    if np.sign(signed_areas(uv, F).sum()) != s0:
        uv[:, 0] = -uv[:, 0]
    a, b = uv - uv.mean(0), U0 - U0.mean(0)
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    c = np.vdot(za, zb) / np.vdot(za, za)          # complex least squares: rotation + scale
    z = c * za
    return np.c_[z.real, z.imag] + U0.mean(0)


def ilscm_as_written(U0, F, landmarks: PointConstraints, boundary: PointConstraints, boundary_star: PointConstraints,
                     lambda0=1000.0, mu=1000.0, xi=0.001, stop_ratio=250.0, max_iter=200, min_lambda=1e-6):
    """The thesis's ILSCM (section 3.2.3) as written, the speed baseline run in this process:
    every iteration assembles the whole real 2n x 2n normal matrix of
    lambda E_L + mu (E_B + E_B*) + E_D + xi E_xi by sparse products (E_D from the previous layout,
    ``lscm_step_matrix``) and solves it from scratch (SciPy ``spsolve``, SuperLU); a step that
    flips a triangle is redone with lambda halved; stop when the largest landmark distance falls
    below dist0 / ``stop_ratio``. Same energy, normalisation, constants and flip rule as
    ``pipeline.mapping.ilscm.ILSCM`` (triangles the input inverts or collapses cannot flip, as
    there), without its fixed-pattern assembly, complex form, reused factor, CG and Woodbury
    update. Returns (uv, iterations, solves, seconds)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    t0 = time.perf_counter()
    U0 = np.asarray(U0, float)
    n = len(U0)
    center = U0.mean(axis=0)
    scale = float(np.sqrt(np.abs(signed_areas(U0, F)).sum())) or 1.0
    norm = lambda X: (X - center) / scale  # noqa: E731
    U = norm(U0)
    lm = PointConstraints(landmarks.idx, landmarks.w, norm(landmarks.target))
    bc = [PointConstraints(c.idx, c.w, norm(c.target)) for c in (boundary, boundary_star) if len(c.idx)]
    two = lambda C: sp.block_diag([C, C]).tocsr()  # noqa: E731
    flat = lambda T: np.concatenate([T[:, 0], T[:, 1]])  # noqa: E731
    CL, tL = two(lm.matrix(n)), flat(lm.target)
    CB = two(sp.vstack([c.matrix(n) for c in bc]).tocsr())
    tB = flat(np.concatenate([c.target for c in bc]))
    LtL, Ltt = CL.T @ CL, CL.T @ tL
    BtB, Btt = mu * (CB.T @ CB), mu * (CB.T @ tB)
    A = signed_areas(U, F)
    sign = 1.0 if A.sum() >= 0 else -1.0
    fixed = (A * sign <= 0) | (np.abs(A) <= 1e-10 * np.abs(A).mean())
    dist0 = float(lm.residual(U).max())
    lam, it, solves = float(lambda0), 0, 0
    done = dist0 * scale < 1e-9
    while not done and it < max_iter and lam >= min_lambda:
        D = lscm_step_matrix(U, F)
        X = sp.diags(xi * np.concatenate([vertex_areas(U, F, A)] * 2))
        u_prev = flat(U)
        H = (D.T @ D + X + lam * LtL + BtB).tocsc()
        x = spsolve(H, X @ u_prev + lam * Ltt + Btt)
        solves += 1
        Un = np.stack([x[:n], x[n:]], axis=1)
        An = signed_areas(Un, F)
        if np.count_nonzero((An * sign <= 0) & ~fixed) or not np.isfinite(Un).all():
            lam /= 2.0
            continue
        it += 1
        U, A = Un, An
        done = float(lm.residual(U).max()) < dist0 / stop_ratio
    return U * scale + center, it, solves, time.perf_counter() - t0


def vertex_constraints(lm: PointConstraints, U0, bnd_idx, bnd_pos):
    """libigl's LSCM and SLIM take vertex constraints only: boundary vertices, plus the three
    corners of each landmark's triangle translated with it onto the landmark's target (so the
    barycentric point lands exactly on its target; session 1 sent the dominant corner itself
    to the target, which left the point a corner offset, 1-2 mm, away)."""
    b = dict(zip(map(int, bnd_idx), np.asarray(bnd_pos, float)))
    shift = lm.target - np.einsum("ij,ijk->ik", lm.w, U0[lm.idx])
    for corners, d in zip(lm.idx, shift):
        for v in corners:
            b[int(v)] = U0[v] + d
    keys = np.array(sorted(b))
    return keys, np.array([b[k] for k in keys])


def layout_stats(V3, F, uv, U0, lm: PointConstraints):
    f0 = set(flipped(U0, F, 1.0).tolist())
    A0 = signed_areas(U0, F)
    # triangles the input map collapses onto a line have no orientation to keep (as in ILSCM)
    collapsed = set(np.flatnonzero(np.abs(A0) <= 1e-10 * np.abs(A0).mean()).tolist()) - f0
    ok = np.isfinite(uv).all()
    fl = set(flipped(uv, F, 1.0).tolist()) if ok else set(range(len(F)))
    return {"flips": len(fl), "new_flips": len(fl - f0 - collapsed), "flips_initial": len(f0),
            "collapsed_initial": len(collapsed), "collapsed_now_inverted": len(fl & collapsed),
            "conformal_residual": lscm_residual(V3, F, uv) if ok else float("nan"),
            "conformal_residual_input": lscm_residual(V3, F, U0),
            "conformal_mean": conformal_distortion(V3, F, uv)["mean"] if ok else float("nan"),
            "landmark_max": float(lm.residual(uv).max()) if ok else float("nan"),
            "landmark_max_input": float(lm.residual(U0).max())}


SPEED_REPEATS, SPEED_REPEAT_MAX_S = 3, 5.0


def run_methods(V3, F, U0, lm, bnd_idx, bnd_pos, ilscm_fit, written_fit=None):
    """ILSCM, the thesis's ILSCM as written (``written_fit``), hard LSCM and the SLIM sweep (from
    its flip-free start; one run from the input layout, the earlier baseline) on one patch:
    [(method, uv, seconds, extra)]."""
    out = []
    t = time.perf_counter()
    s = ilscm_fit()
    secs = time.perf_counter() - t
    if written_fit is not None:
        uv_w, it_w, n_w, secs_w = written_fit()
        # the speed ratio from the best of SPEED_REPEATS interleaved runs of each (one run when
        # either takes more than SPEED_REPEAT_MAX_S): single 10-100 ms timings on the shared
        # machine moved the ratio of the same code by 2x between two runs
        reps = 1
        if max(secs, secs_w) <= SPEED_REPEAT_MAX_S:
            for reps in range(2, SPEED_REPEATS + 1):
                t = time.perf_counter()
                ilscm_fit()
                secs = min(secs, time.perf_counter() - t)
                secs_w = min(secs_w, written_fit()[3])
    out.append(("ILSCM", s.uv_, secs, {"backend": s.backend_, "iterations": s.n_iter_, "solves": s.n_solves_, "factorizations": s.n_factorizations_,
                                       "final_lambda": s.lambda_, "converged": s.converged_}))
    if written_fit is not None:
        out.append(("ILSCM as written", uv_w, secs_w, {"iterations": it_w, "solves": n_w, "backend": "superlu (spsolve)",
                                                       "speed_ratio": secs_w / secs, "timing_runs": reps,
                                                       "max_uv_difference": float(np.abs(uv_w - s.uv_).max())}))
    b, bc = vertex_constraints(lm, U0, bnd_idx, bnd_pos)
    t = time.perf_counter()
    try:
        uv = lscm_hard(V3, F, b, bc)
    except Exception as exc:  # noqa: BLE001 - a failing baseline is a result
        log.warning("LSCM-hard failed: %s", exc)
        uv = np.full_like(U0, np.nan)
    out.append(("LSCM-hard", uv, time.perf_counter() - t, {}))
    # the same accuracy as ILSCM: its own stop rule or what it reached, whichever is looser
    tol = max(float(lm.residual(s.uv_).max()), float(lm.residual(U0).max()) / 250)
    t = time.perf_counter()
    try:   # the earlier baseline: SLIM started from the input layout (its folds included)
        uv = slim(V3, F, U0, b, bc, 1e5, SLIM_ITERS)
    except Exception as exc:  # noqa: BLE001
        log.warning("SLIM from input failed: %s", exc)
        uv = np.full_like(U0, np.nan)
    out.append(("SLIM p=1e+05 from input", uv, time.perf_counter() - t, {"iterations": SLIM_ITERS, "soft_p": 1e5}))
    t = time.perf_counter()
    U_start = flip_free_start(V3, F, U0)
    t_start = time.perf_counter() - t
    start_flips = int(len(flipped(U_start, F, float(np.sign(signed_areas(U0, F).sum()) or 1.0))))
    matched = None
    for iters in (SLIM_ITERS, SLIM_ITERS_LONG):   # the long runs only when no short one reaches
        if matched is not None:
            break
        for p in SLIM_WEIGHTS:
            t = time.perf_counter()
            try:
                uv = slim(V3, F, U_start, b, bc, p, iters)
            except Exception as exc:  # noqa: BLE001
                log.warning("SLIM p=%g failed: %s", p, exc)
                uv = np.full_like(U0, np.nan)
            secs = time.perf_counter() - t + t_start
            name = f"SLIM p={p:.0e}" + ("" if iters == SLIM_ITERS else f" it={iters}")
            out.append((name, uv, secs, {"iterations": iters, "soft_p": p, "start": "tutte", "start_flips": start_flips}))
            if matched is None and np.isfinite(uv).all() and lm.residual(uv).max() <= tol:
                matched = (uv, secs, p, iters)
    if matched is not None:
        out.append(("SLIM-matched", matched[0], matched[1], {"iterations": matched[3], "soft_p": matched[2],
                                                             "landmark_tol": tol, "start": "tutte", "start_flips": start_flips}))
    else:
        out.append(("SLIM-matched", np.full_like(U0, np.nan), float("nan"), {"soft_p": None, "landmark_tol": tol,
                                                                             "start": "tutte", "start_flips": start_flips}))
    return out


@lru_cache(maxsize=4)
def face_case(region, seed, subdivide=0):
    return make_case(region, seed=seed, remesh_b="isotropic", subdivide=subdivide)


def run_face_case(region, seed, subdivide=0):
    case = face_case(region, seed, subdivide)
    VA, FA, VB, FB = case.VA, case.FA, case.VB, case.FB
    t0 = time.perf_counter()
    prob = prepare_region(VA, FA, VB, FB, case.initial, case.regions[0])
    t_prep = time.perf_counter() - t0
    src = prob.src
    seg_a = prob.patch_a.vid
    seg_b = prob.patch_b.vid
    out_a = np.setdiff1d(np.arange(len(VA)), seg_a)
    out_b = np.setdiff1d(np.arange(len(VB)), seg_b)
    g_before = geodesic_error(VB, FB, case.initial.ab, case.truth.ab, seg_a)
    out_err = float(np.linalg.norm(case.initial.ab.points(VB, FB)[out_a] - case.truth.ab.points(VB, FB)[out_a], axis=1).mean())
    # the ground-truth map's layout of the same patch: the conformal residual a correct map has
    m_true, F_t = (case.truth.ab, FB) if prob.source == "A" else (case.truth.ba, FA)
    lt = prob.tgt.local_faces(len(F_t))[m_true.tri[src.vid]]
    res_truth = (lscm_residual(src.V, src.F, np.einsum("ij,ijk->ik", m_true.bary[src.vid], prob.tgt.uv[prob.tgt.F[lt]]))
                 if (lt >= 0).all() else float("nan"))
    # timed against the algorithm as written, which logs nothing: no progress lines (ILSCM.verbose)
    fit = lambda: ILSCM(verbose=False).fit(prob.U0, src.F, prob.landmarks, prob.boundary, prob.boundary_star)  # noqa: E731
    written = lambda: ilscm_as_written(prob.U0, src.F, prob.landmarks, prob.boundary, prob.boundary_star)  # noqa: E731
    rows = []
    for method, uv, secs, extra in run_methods(src.V, src.F, prob.U0, prob.landmarks, prob.boundary.idx[:, 0],
                                               prob.boundary.target, fit, written):
        row = {"case": case.name, "method": method, "faces_source": len(src.F), "faces_target": len(prob.tgt.F),
               "segment_faces_a": int(prob.seg_a.faces.sum()), "segment_faces_b": int(prob.seg_b.faces.sum()),
               "mesh_vertices_a": len(VA), "mesh_vertices_b": len(VB), "visible_mask_vertices": int(visible_face_mask().sum()),
               "source": prob.source, "flatten": f"{src.method}/{prob.tgt.method}", "seconds": secs,
               "seconds_prepare": t_prep, "conformal_residual_truth": res_truth, **layout_stats(src.V, src.F, uv, prob.U0, prob.landmarks), **extra}
        if np.isfinite(uv).all():
            new, _ = apply_solution(case.initial, prob, uv)
            g_after = geodesic_error(VB, FB, new.ab, case.truth.ab, seg_a)
            row.update(gt_inside_before=float(g_before.mean()), gt_inside_after=float(g_after.mean()),
                       gt_outside=out_err,
                       outside_unchanged=bool(np.array_equal(new.ab.tri[out_a], case.initial.ab.tri[out_a])
                                              and np.array_equal(new.ab.bary[out_a], case.initial.ab.bary[out_a])
                                              and np.array_equal(new.ba.tri[out_b], case.initial.ba.tri[out_b])
                                              and np.array_equal(new.ba.bary[out_b], case.initial.ba.bary[out_b])))
        rows.append(row)
        log.info("%s %s: %s", case.name, method, {k: row[k] for k in ("flips", "new_flips", "conformal_residual",
                                                                       "landmark_max", "seconds")})
    for name, kw in ED_VARIANTS:   # E_D's reference (issue 6 follow-up): same patch, same constraints
        t = time.perf_counter()
        s = ILSCM(**kw).fit(prob.U0, src.F, prob.landmarks, prob.boundary, prob.boundary_star, V3=src.V)
        secs = time.perf_counter() - t
        new, _ = apply_solution(case.initial, prob, s.uv_)
        g_after = geodesic_error(VB, FB, new.ab, case.truth.ab, seg_a)
        row = {"case": case.name, "method": name, "faces_source": len(src.F), "seconds": secs,
               "iterations": s.n_iter_, "solves": s.n_solves_, "final_lambda": s.lambda_, "converged": s.converged_,
               "final_3d_kept": any(h.get("final_3d") and h["accepted"] for h in s.history_),
               "gt_inside_before": float(g_before.mean()), "gt_inside_after": float(g_after.mean()),
               "conformal_residual_truth": res_truth,
               "outside_unchanged": bool(np.array_equal(new.ab.tri[out_a], case.initial.ab.tri[out_a])
                                         and np.array_equal(new.ab.bary[out_a], case.initial.ab.bary[out_a])
                                         and np.array_equal(new.ba.tri[out_b], case.initial.ba.tri[out_b])
                                         and np.array_equal(new.ba.bary[out_b], case.initial.ba.bary[out_b])),
               **layout_stats(src.V, src.F, s.uv_, prob.U0, prob.landmarks)}
        rows.append(row)
        log.info("%s %s: residual %.4f, new flips %d, GT inside %.3f", case.name, name, row["conformal_residual"],
                 row["new_flips"], row["gt_inside_after"])
    return rows

def stuck_landmark_diagnosis(region, seed):
    """Why a face case stalls under session 2's hole-border rule ("touching"): per variant of
    that rule and of the step-3 growth (1, 2, 4, 6 bands), the ILSCM outcome; and, for the
    landmark left furthest from its target, its drift, its edge-path distance to the mesh's
    border and that border's drift (the held border that pins it)."""
    from scipy.sparse.csgraph import dijkstra

    from pipeline.geometry.topology import edge_graph

    case = face_case(region, seed)
    VA, FA, VB, FB = case.VA, case.FA, case.VB, case.FB
    drift = np.linalg.norm(case.initial.ab.points(VB, FB) - case.truth.ab.points(VB, FB), axis=1)
    hole = boundary_vertices(FA, len(VA))
    lmv = FA[case.regions[0].on_a.tri, np.argmax(case.regions[0].on_a.bary, axis=1)]
    D = dijkstra(edge_graph(VA, FA), indices=lmv)[:, hole]
    hb = np.flatnonzero(hole)
    rows = []
    for rule, bands in (("touching", 1), ("touching", 2), ("touching", 4), ("touching", 6), ("near", 1)):
        prob = prepare_region(VA, FA, VB, FB, case.initial, case.regions[0], free_hole_borders=rule, grow_bands=bands)
        src = prob.src
        s = ILSCM().fit(prob.U0, src.F, prob.landmarks, prob.boundary, prob.boundary_star)
        seg_a = prob.patch_a.vid
        new, _ = apply_solution(case.initial, prob, s.uv_)
        pa = prob.patch_a
        cut_a = pa.vid[boundary_vertices(pa.F, len(pa.V)) & ~hole[pa.vid]]
        res = prob.landmarks.residual(s.uv_)
        k = int(np.argmax(res))
        nb = hb[np.argmin(D[k])]
        lam = [h["lambda"] for h in s.history_ if h["accepted"]]
        rows.append({"case": case.name, "hole_border_rule": rule, "grow_bands": bands, "source": prob.source,
                     "faces_source": len(src.F), "segment_faces_a": int(prob.seg_a.faces.sum()),
                     "segment_faces_b": int(prob.seg_b.faces.sum()), "iterations": s.n_iter_, "solves": s.n_solves_,
                     "halvings": sum(not h["accepted"] for h in s.history_), "final_lambda": s.lambda_,
                     "converged": s.converged_, "landmark_gap_start": float(prob.landmarks.residual(prob.U0).max()),
                     "landmark_gap_end": float(res.max()), "worst_landmark": k, "worst_landmark_drift": float(drift[lmv[k]]),
                     "worst_landmark_to_mesh_border_mm": float(D[k].min()), "that_border_drift": float(drift[nb]),
                     "cut_drift_mean": float(drift[cut_a].mean()) if len(cut_a) else 0.0,
                     "cut_drift_max": float(drift[cut_a].max()) if len(cut_a) else 0.0,
                     "lambda_trace": [lam[i] for i in (0, len(lam) // 4, len(lam) // 2, 3 * len(lam) // 4, len(lam) - 1)],
                     "gap_trace": [h["landmark_max"] for h in s.history_ if h["accepted"]][::max(1, s.n_iter_ // 8)],
                     "gt_inside_before": float(geodesic_error(VB, FB, case.initial.ab, case.truth.ab, seg_a).mean()),
                     "gt_inside_after": float(geodesic_error(VB, FB, new.ab, case.truth.ab, seg_a).mean())})
        log.info("diagnosis %s %s x%d: gap %.3f -> %.3f, %d it", case.name, rule, bands, rows[-1]["landmark_gap_start"],
                 rows[-1]["landmark_gap_end"], s.n_iter_)
    return rows


# unseen cases (issue 6 follow-up): the configurations compared side by side on every case
UNSEEN_VARIANTS = (
    ("ILSCM", {}, {}),   # the defaults (inverted_ed="none")
    ("ILSCM session-2", {"inverted_ed": "layout"}, {}),   # before this fix: E_D keeps input-inverted triangles
    ("ILSCM session-2+backtrack", {"inverted_ed": "layout", "backtrack": True}, {}),
    ("ILSCM session-2+matched borders", {"inverted_ed": "layout"}, {"free_matched_borders": True}),
    ("ILSCM +matched borders", {}, {"free_matched_borders": True}),
)
UNSEEN_SEEDS = tuple(range(2, 10))
UNSEEN_COLS = ["case", "method", "faces_source", "converged", "iterations", "solves", "final_lambda", "landmark_max",
               "landmark_gap_start", "flips_initial", "new_flips", "gt_inside_before", "gt_inside_after",
               "outside_unchanged", "seconds", "seconds_prepare"]


def maps_equal_outside(new, old, out_a, out_b) -> bool:
    return bool(np.array_equal(new.ab.tri[out_a], old.ab.tri[out_a]) and np.array_equal(new.ab.bary[out_a], old.ab.bary[out_a])
                and np.array_equal(new.ba.tri[out_b], old.ba.tri[out_b]) and np.array_equal(new.ba.bary[out_b], old.ba.bary[out_b]))


def run_unseen_case(region, seed, variants=UNSEEN_VARIANTS, lscm_reference=True):
    """One unseen case (a seed the method was not developed on; isotropic remesh, default
    drift): per configuration, segmentation + ABF++ + ILSCM and the outcome; LSCM with hard
    constraints on the default configuration's patch for reference."""
    case = make_case(region, seed=seed, remesh_b="isotropic")
    VA, FA, VB, FB = case.VA, case.FA, case.VB, case.FB
    rows, preps = [], {}
    for name, ilscm_kw, prep_kw in variants:
        key = tuple(sorted(prep_kw.items()))
        if key not in preps:   # configurations differing in ILSCM only share the patch
            t0 = time.perf_counter()
            preps[key] = (prepare_region(VA, FA, VB, FB, case.initial, case.regions[0], **prep_kw), time.perf_counter() - t0)
        prob, t_prep = preps[key]
        src = prob.src
        seg_a = prob.patch_a.vid
        seg_b = prob.patch_b.vid
        out_a = np.setdiff1d(np.arange(len(VA)), seg_a)
        out_b = np.setdiff1d(np.arange(len(VB)), seg_b)
        g_before = float(geodesic_error(VB, FB, case.initial.ab, case.truth.ab, seg_a).mean())
        methods = []
        t = time.perf_counter()
        s = ILSCM(**ilscm_kw).fit(prob.U0, src.F, prob.landmarks, prob.boundary, prob.boundary_star, V3=src.V)
        methods.append((name, s.uv_, time.perf_counter() - t, {
            "converged": s.converged_, "iterations": s.n_iter_, "solves": s.n_solves_, "final_lambda": s.lambda_,
            "halvings": sum(not h["accepted"] for h in s.history_),
            "stalled_on": sorted({f for h in s.history_ if not h["accepted"] for f in h.get("flipped", [])})[:10]}))
        if lscm_reference and name == variants[0][0]:
            b, bc = vertex_constraints(prob.landmarks, prob.U0, prob.boundary.idx[:, 0], prob.boundary.target)
            t = time.perf_counter()
            try:
                uv = lscm_hard(src.V, src.F, b, bc)
            except Exception as exc:  # noqa: BLE001 - a failing baseline is a result
                log.warning("LSCM-hard failed: %s", exc)
                uv = np.full_like(prob.U0, np.nan)
            methods.append(("LSCM-hard", uv, time.perf_counter() - t, {}))
        stalled = methods[0][3]["stalled_on"]
        if stalled:   # what the faces whose flips halved lambda look like in the input layout
            A0 = signed_areas(prob.U0, src.F)
            P = src.V[src.F]
            A3 = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
            share = (A0 / np.abs(A0).sum()) / (A3 / A3.sum())
            inv = np.flatnonzero(A0 < 0)
            touch = np.isin(src.F[inv], src.F[stalled]).any(axis=1)
            F_all = FA if prob.source == "A" else FB
            hole = boundary_vertices(F_all, int(F_all.max()) + 1)
            methods[0][3].update(stalled_area_share=[float(share[f]) for f in stalled],
                                 stalled_inverted_neighbours=int(touch.sum()), input_inverted=len(inv),
                                 stalled_on_mesh_border=bool(hole[src.vid[src.F[stalled]]].any()),
                                 stalled_on_free_border=bool((hole[src.vid] & ~src.cut)[src.F[stalled]].any()))
        for method, uv, secs, extra in methods:
            st = layout_stats(src.V, src.F, uv, prob.U0, prob.landmarks)
            row = {"case": case.name, "region": region, "seed": seed, "method": method, "faces_source": len(src.F),
                   "faces_target": len(prob.tgt.F), "source": prob.source, "flatten": f"{src.method}/{prob.tgt.method}",
                   "seconds": secs, "seconds_prepare": t_prep, "landmark_gap_start": st["landmark_max_input"],
                   "gt_inside_before": g_before, **{k: st[k] for k in ("flips", "new_flips", "flips_initial", "landmark_max")},
                   **extra}
            if method == "LSCM-hard":
                row["converged"] = bool(np.isfinite(st["landmark_max"]))
            else:   # the stop rule's verdict, recomputed from the layout (not the solver's flag)
                row["converged"] = bool(st["landmark_max"] < st["landmark_max_input"] / 250)
            if np.isfinite(uv).all():
                new, _ = apply_solution(case.initial, prob, uv)
                row.update(gt_inside_after=float(geodesic_error(VB, FB, new.ab, case.truth.ab, seg_a).mean()),
                           outside_unchanged=maps_equal_outside(new, case.initial, out_a, out_b))
            rows.append(row)
            log.info("unseen %s %s: converged %s, %s it, lambda %s, new flips %d, GT %.3f -> %s, %.2f s", case.name, method,
                     row["converged"], row.get("iterations"), row.get("final_lambda"), row["new_flips"], g_before,
                     row.get("gt_inside_after"), secs)
    return rows


def unseen_summary(rows, variants=UNSEEN_VARIANTS) -> dict:
    """Per configuration: converged x/N, new flips, GT error inside drops x/N, outside unchanged x/N."""
    out = {}
    for name in [v[0] for v in variants] + ["LSCM-hard"]:
        r = [x for x in rows if x["method"] == name]
        if not r:
            continue
        ok = [x for x in r if "gt_inside_after" in x]
        out[name] = {"cases": len(r), "converged": sum(x["converged"] for x in r),
                     "cases_with_new_flips": sum(x["new_flips"] > 0 for x in r), "new_flips": sum(x["new_flips"] for x in r),
                     "gt_inside_drops": sum(x["gt_inside_after"] < x["gt_inside_before"] for x in ok),
                     "outside_unchanged": sum(bool(x.get("outside_unchanged")) for x in ok),
                     "mean_gt_inside_before": float(np.mean([x["gt_inside_before"] for x in ok])) if ok else float("nan"),
                     "mean_gt_inside_after": float(np.mean([x["gt_inside_after"] for x in ok])) if ok else float("nan"),
                     "not_converged": [x["case"] for x in r if not x["converged"]],
                     "seconds_total": float(sum(x["seconds"] for x in r))}
    return out


BEFORE_COMMIT = "ca0e823"   # ILSCM before the per-iteration speed-up (igl LDLT + scipy cg, full assembly)


def ilscm_before():
    """The ILSCM class of commit BEFORE_COMMIT, loaded from git into this process (None
    outside a git checkout): the per-iteration baseline, run side by side."""
    import importlib.util
    import subprocess

    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BEFORE_COMMIT}:pipeline/mapping/ilscm.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    spec = importlib.util.spec_from_loader("pipeline.mapping._ilscm_before", loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "pipeline.mapping"
    sys.modules[spec.name] = mod   # dataclasses look their module up
    exec(compile(src, f"{BEFORE_COMMIT}:ilscm.py", "exec"), mod.__dict__)  # noqa: S102 - our own history
    return mod.ILSCM


def before_after(fit_with, secs, s_after, repeats=3):
    """Per-solve time of the previous implementation, of the libigl-LDLT fallback (no
    scikit-sparse: real 2n system) and of the default, interleaved ``repeats`` times in this
    process right after the default run; the fastest of each (the machine is shared)."""
    old = ilscm_before()
    variants = [("now", ILSCM, {}), ("igl_fallback", ILSCM, {"backend": "igl"})] + ([("before", old, {})] if old else [])
    best = {}
    for _ in range(repeats):
        for key, cls, kw in variants:
            t = time.perf_counter()
            s = fit_with(cls, kw)
            dt = time.perf_counter() - t
            if dt < best.get(key, (np.inf,))[0]:
                best[key] = (dt, s.n_solves_)
    out = {"backend": s_after.backend_, "ms_per_solve": 1000 * best["now"][0] / best["now"][1], "seconds_best": best["now"][0]}
    for key, (dt, ns) in best.items():
        if key != "now":
            out.update({f"seconds_{key}": dt, f"ms_per_solve_{key}": 1000 * dt / ns, f"solves_{key}": ns,
                        f"speedup_vs_{key}": dt / best["now"][0]})
    return out


def run_disk_case(h, d):
    P, F = disk_mesh(h)
    V3 = np.c_[P, np.zeros(len(P))]
    bnd = np.flatnonzero(boundary_vertices(F, len(P)))
    lm = np.array([int(np.argmin(np.linalg.norm(P - q, axis=1))) for q in ([0.2, 0], [-0.2, 0.3], [0, -0.3])])
    tgt = P[lm] + np.array([[d, 0], [d, 0], [-d / 2, d]])
    one = lambda idx, t: PointConstraints(np.c_[idx, idx, idx], np.tile([1.0, 0, 0], (len(idx), 1)), t)  # noqa: E731
    lmc = one(lm, tgt)
    fit_with = lambda cls, kw: cls(**kw).fit(P, F, lmc, one(bnd, P[bnd]), PointConstraints.empty())  # noqa: E731
    fit = lambda: fit_with(ILSCM, {"verbose": False})  # noqa: E731
    name = f"disk-{len(F)}f-d{d}"
    rows = []
    fit_with(ILSCM, {})   # warm the imports and caches so the timed runs compare like with like
    after = []
    fit_timed = lambda: after.append(fit()) or after[-1]  # noqa: E731
    written = lambda: ilscm_as_written(P, F, lmc, one(bnd, P[bnd]), PointConstraints.empty())  # noqa: E731
    for method, uv, secs, extra in run_methods(V3, F, P, lmc, bnd, P[bnd], fit_timed, written):
        if method == "ILSCM":
            extra.update(before_after(fit_with, secs, after[-1]))
        rows.append({"case": name, "method": method, "faces_source": len(F), "seconds": secs,
                     **layout_stats(V3, F, uv, P, lmc), **extra})
        log.info("%s %s: flips %d, %.2f s", name, method, rows[-1]["flips"], secs)
    for vname, kw in ED_VARIANTS:   # the plane is its own 3D segment: the readings coincide here
        t = time.perf_counter()
        s = ILSCM(**kw).fit(P, F, lmc, one(bnd, P[bnd]), PointConstraints.empty(), V3=V3)
        rows.append({"case": name, "method": vname, "faces_source": len(F), "seconds": time.perf_counter() - t,
                     "iterations": s.n_iter_, "solves": s.n_solves_, "final_lambda": s.lambda_, "converged": s.converged_,
                     "final_3d_kept": any(h.get("final_3d") and h["accepted"] for h in s.history_),
                     **layout_stats(V3, F, s.uv_, P, lmc)})
    return rows


TABLE_METHODS = ("ILSCM", "ILSCM as written", "LSCM-hard", "SLIM p=1e+05 from input", "SLIM p=1e+05", "SLIM-matched")
# readings of E_D's reference (ILSCM docstring): the default first iteration on the input layout
ED_VARIANTS = (("ILSCM ed=source", {"ed_reference": "source"}), ("ILSCM +final3d", {"final_3d": True}),
               ("ILSCM ed=source+final3d", {"ed_reference": "source", "final_3d": True}))


DIAG_COLS = ["case", "hole_border_rule", "grow_bands", "segment_faces_a", "segment_faces_b", "faces_source", "iterations",
             "solves", "halvings", "final_lambda", "converged", "landmark_gap_start", "landmark_gap_end",
             "worst_landmark_drift", "worst_landmark_to_mesh_border_mm", "that_border_drift", "cut_drift_mean",
             "cut_drift_max", "gt_inside_before", "gt_inside_after"]


VARIANT_COLS = ["case", "method", "new_flips", "conformal_residual", "conformal_residual_input", "conformal_residual_truth",
                "landmark_max", "iterations", "final_lambda", "converged", "gt_inside_before", "gt_inside_after",
                "outside_unchanged", "seconds"]


UNSEEN_MD_METHODS = ("ILSCM", "ILSCM session-2", "LSCM-hard")


def unseen_markdown(unseen_rows, seeds) -> list[str]:
    fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    summ = unseen_summary(unseen_rows)
    n_reg = len({r["region"] for r in unseen_rows})
    lines = ["", "## Unseen cases", "",
             f"Every region x seeds {', '.join(map(str, seeds))} ({n_reg * len(seeds)} cases; sessions 1-2 developed the method on seeds 0-1 only, mouth seed 2 is the "
             "stall diagnosed for this fix), B isotropically remeshed, default drift (3 mm, the region's sigma). Per case the whole edit "
             "(segmentation, ABF++, ILSCM) in each configuration: `ILSCM` the defaults (triangles the input inverts "
             "have no E_D rows, `inverted_ed=\"none\"`); `session-2` the previous behaviour (E_D keeps them inverted and "
             "similar); `+backtrack` the flip-free step shortening before halving lambda (beyond the thesis); "
             "`+matched borders` a held mesh-border vertex whose image lies next to the other side's freed mesh border "
             "is freed too; LSCM-hard on the default patch for reference. `converged`: landmark max < dist0/250, "
             "recomputed from the layout; `new_flips` as above; GT errors in mm as above; seconds: the ILSCM solve "
             "(`seconds_prepare`: segmentation + ABF++).", "",
             "| configuration | converged | cases with new flips | new flips | GT inside drops | outside unchanged | "
             "mean GT inside before -> after (mm) | not converged | ILSCM seconds, total |", "|---|---|---|---|---|---|---|---|---|"]
    for name, v in summ.items():
        lines.append(f"| {name} | {v['converged']}/{v['cases']} | {v['cases_with_new_flips']} | {v['new_flips']} | "
                     f"{v['gt_inside_drops']}/{v['cases']} | {v['outside_unchanged']}/{v['cases']} | "
                     f"{v['mean_gt_inside_before']:.3f} -> {v['mean_gt_inside_after']:.3f} | {', '.join(v['not_converged']) or '-'} | "
                     f"{v['seconds_total']:.3f} |")
    lines += ["", f"Per case ({', '.join(UNSEEN_MD_METHODS)}; every configuration in ilscm.json, `unseen`):", "",
              "| " + " | ".join(UNSEEN_COLS) + " |", "|" + "---|" * len(UNSEEN_COLS)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in UNSEEN_COLS) + " |" for r in unseen_rows if r["method"] in UNSEEN_MD_METHODS]
    stalls = [r for r in unseen_rows if r["method"] == "ILSCM session-2" and not r["converged"]]
    if stalls:
        lines += ["", "Stalls of the session-2 configuration, the triangles whose flips halved lambda (patch face ids): "
                  + "; ".join(f"{r['case']}: {r['halvings']} halvings, lambda {r['final_lambda']:.3g}, {r['iterations']} iterations, "
                              f"gap {r['landmark_gap_start']:.3f} -> {r['landmark_max']:.3f} mm, faces {r['stalled_on']} "
                              f"(input layout: area {', '.join(f'{a:.2g}' for a in r['stalled_area_share'])} of their 3D area share; "
                              f"{r['stalled_inverted_neighbours']} of the input's {r['input_inverted']} inverted triangles share a vertex "
                              f"with them; on the mesh border: {r['stalled_on_mesh_border']}, freed: {r['stalled_on_free_border']})"
                              for r in stalls)
                  + ". Reading: the stalling faces border a fold of the input layout; E_D on the folded triangles' inverted "
                  "reference keeps the fold, so the landmark pull squeezes the faces around it flat and every step flips "
                  "them; without E_D rows on inverted triangles (`ILSCM`) the fold can open (iterations above)."]
    return lines


def markdown(rows, summary, load, diagnosis=(), targets=None, repro=None, unseen=None) -> str:
    cols = ["case", "method", "segment_faces_a", "segment_faces_b", "faces_source", "flatten", "flips", "new_flips", "conformal_residual",
            "conformal_residual_input", "conformal_residual_truth", "landmark_max", "soft_p", "start_flips", "iterations", "solves",
            "final_lambda", "seconds", "speed_ratio", "gt_inside_before", "gt_inside_after", "outside_unchanged"]
    fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["# ILSCM benchmark", "",
             "Same patches and constraints for every method; `segment_faces_a/b`: the final segments on A and B (the map outside them must stay bit for bit); ground-truth errors are mean geodesic distances (mm) on "
             "B over A's segment vertices; `new_flips` are flips of triangles the input layout (the current map) "
             "orients, i.e. not already inverted or collapsed to zero area there; "
             "`conformal_residual` is measured against the 3D source segment, `conformal_residual_input` is that of "
             "the input layout (the current map), `conformal_residual_truth` that of the ground-truth map's layout. `SLIM-matched`: the lightest soft weight of "
             f"{', '.join(f'{p:.0e}' for p in SLIM_WEIGHTS)} whose landmarks reach ILSCM's tolerance with {SLIM_ITERS} "
             f"iterations, else with {SLIM_ITERS_LONG}; every SLIM run starts from SLIM's own flip-free initialisation (Tutte's "
             "embedding similarity-fitted to the input layout; `start_flips` its flips) except `SLIM p=1e+05 from input` (the "
             "earlier baseline: the input layout, folds included). `ILSCM as written`: the thesis's algorithm (section 3.2.3) "
             "implemented plainly (whole normal matrix assembled and solved from scratch by SuperLU every iteration), same "
             "energy and constants; `speed_ratio` its seconds over ILSCM's, same process, each the best of 3 interleaved runs (one run when either takes more than 5 s). The other runs are in ilscm.json. Times in seconds on this machine (2 shared cores; load average "
             f"{load[0]:.2f} before, {load[1]:.2f} after the run).", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        if r["method"] in TABLE_METHODS:
            lines.append("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |")
    if diagnosis:
        lines += ["", "## Ear cases: why they stalled (session 2) and the fix", "",
                  "ILSCM alone on the ear segments, same process. `touching`: session 2's rule (a mesh border is "
                  "free only near landmarks whose triangle touches it); `near`: now (free within the step-3 radius of "
                  "any landmark). `grow_bands`: segmentation step 3 applied that many times (1 = the thesis). "
                  "`worst_landmark_*`: the landmark furthest from its target at the end, its drift (mm), its "
                  "edge-path distance to the mesh's border and that border vertex's drift; `cut_drift_*`: drift of "
                  "the A segment's cut (its border inside the mesh). Gaps in mm.", "",
                  "| " + " | ".join(DIAG_COLS) + " |", "|" + "---|" * len(DIAG_COLS)]
        lines += ["| " + " | ".join(fmt(r.get(c)) for c in DIAG_COLS) + " |" for r in diagnosis]
    variant_names = ("ILSCM", "SLIM-matched") + tuple(n for n, _ in ED_VARIANTS)
    lines += ["", "## E_D's reference in the first iteration", "",
              "`ILSCM` (default): E_D's cotangent weights from the input layout (the current map), later iterations "
              "from the previous one; `ed=source`: the first iteration's E_D is the LSCM energy against the 3D source "
              "segment; `+final3d`: one more iteration after the last, E_D against the 3D segment, landmarks (final "
              "lambda) and cut held, kept if it flips nothing. Same patches and constraints as above.", "",
              "| " + " | ".join(VARIANT_COLS) + " |", "|" + "---|" * len(VARIANT_COLS)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in VARIANT_COLS) + " |" for r in rows
              if r["method"] in variant_names and (r["method"] != "SLIM-matched" or np.isfinite(r["conformal_residual"]))]
    if repro:
        p = repro["previous_render_mask"]
        lines += ["", "## Case construction: reproducibility", "",
                  f"Visibility mask by ray casting (open3d RaycastingScene, 9 views), region border evened: mask sha1 "
                  f"{', '.join(repro['mask_sha1_in_process'])} (3x in this process), {', '.join(repro['mask_sha1_fresh_processes'])} "
                  f"(fresh processes); region faces sha1 {repro['region_faces_sha1']} / {', '.join(repro['region_faces_sha1_fresh_processes'])}; "
                  f"identical: {repro['identical']}. Mask {repro['visible_mask_vertices']} vertices, region {repro['region_vertices']} "
                  f"vertices / {repro['region_faces']} faces (before, GL depth renders at {p['commit']}: mask "
                  f"{p['visible_mask_vertices']}, region {p['region_vertices']} / {p['region_faces']})."]
    if unseen:
        lines += unseen_markdown(unseen["rows"], unseen["seeds"])
    if targets:
        lines += ["", "## Targets", ""] + [f"- {k}: {v}" for k, v in targets.items()]
    lines += ["", "## Other measurements", ""] + [f"- {k}: {v}" for k, v in summary.items()] + [""]
    return "\n".join(lines)


PREVIOUS_MASK = {"commit": "52c8292", "visible_mask_vertices": 8757, "region_vertices": 8788, "region_faces": 17001}


def mask_reproducibility(fresh_processes=2):
    """The case construction's visibility mask computed 3x in this process and in fresh
    processes (sha1 of the boolean mask), and the face region it gives."""
    import hashlib
    import subprocess

    from pipeline.mapping import synthetic

    digest = lambda m: hashlib.sha1(np.ascontiguousarray(m).tobytes()).hexdigest()[:16]  # noqa: E731
    here = []
    for _ in range(3):
        synthetic.visible_face_mask.cache_clear()
        here.append(digest(synthetic.visible_face_mask()))
    code = ("import hashlib; from pipeline.mapping.synthetic import visible_face_mask as m, face_region as r; "
            "V, F, _ = r(); print(hashlib.sha1(m().tobytes()).hexdigest()[:16], hashlib.sha1(F.tobytes()).hexdigest()[:16])")
    fresh = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout.split()
             for _ in range(fresh_processes)]
    V, F, _ = synthetic.face_region()
    return {"mask_sha1_in_process": here, "mask_sha1_fresh_processes": [f[0] for f in fresh],
            "region_faces_sha1": digest(F), "region_faces_sha1_fresh_processes": [f[1] for f in fresh],
            "identical": len(set(here + [f[0] for f in fresh])) == 1 and len({digest(F)} | {f[1] for f in fresh}) == 1,
            "visible_mask_vertices": int(synthetic.visible_face_mask().sum()), "region_vertices": len(V),
            "region_faces": len(F), "previous_render_mask": PREVIOUS_MASK}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed, small disk only")
    ap.add_argument("--unseen-only", action="store_true", help="only the unseen-case sweep (printed, not written)")
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"), help="folder for ilscm.json / ilscm.md")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("scan3dmm.mapping").setLevel(logging.WARNING)
    load0 = os.getloadavg()[0]
    t_start = time.perf_counter()
    unseen_seeds = (2,) if args.quick else UNSEEN_SEEDS
    if args.unseen_only:
        ur = [r for reg in ("nose", "mouth", "ear") for sd in unseen_seeds for r in run_unseen_case(reg, sd)]
        print("\n".join(unseen_markdown(ur, unseen_seeds)))
        return
    rows, diagnosis = [], []
    seeds = (0,) if args.quick else (0, 1)
    for region in ("nose", "mouth", "ear"):
        for seed in seeds:
            rows += run_face_case(region, seed)
    for seed in seeds:
        diagnosis += stuck_landmark_diagnosis("ear", seed)
    if not args.quick:   # segments of the thesis' size (Table 3.1: 11K faces): both identities subdivided once
        for region in ("nose", "mouth", "ear"):
            rows += run_face_case(region, 0, subdivide=1)
    for h, d in ([(0.05, 0.15)] if args.quick else [(0.05, 0.15), (0.05, 0.25), (0.0245, 0.15)]):
        rows += run_disk_case(h, d)
    t_unseen = time.perf_counter()
    unseen_rows = [r for reg in ("nose", "mouth", "ear") for sd in unseen_seeds for r in run_unseen_case(reg, sd)]
    t_unseen = time.perf_counter() - t_unseen
    repro = mask_reproducibility()
    load1 = os.getloadavg()[0]
    il = [r for r in rows if r["method"] == "ILSCM"]
    sm = {r["case"]: r for r in rows if r["method"] == "SLIM-matched"}
    s5 = {r["case"]: r for r in rows if r["method"] == "SLIM p=1e+05"}
    face = [r for r in il if "gt_inside_after" in r]
    reached = [r for r in il if np.isfinite(sm[r["case"]]["conformal_residual"])]
    summary = {
        "ILSCM new flips on every case": sum(r["new_flips"] for r in il),
        "ILSCM total flips (incl. flips of the input layout)": sum(r["flips"] for r in il),
        "ILSCM: triangles the input collapses (zero area), inverted after the edit": f"{sum(r['collapsed_now_inverted'] for r in il)} of {sum(r['collapsed_initial'] for r in il)}",
        "LSCM-hard cases with new flips": sum(r["new_flips"] > 0 for r in rows if r["method"] == "LSCM-hard"),
        "SLIM reaches ILSCM's landmark tolerance (some soft weight) on cases": f"{len(reached)}/{len(il)}",
        "ILSCM conformal residual <= SLIM-matched's": f"{sum(r['conformal_residual'] <= sm[r['case']]['conformal_residual'] for r in reached)}/{len(reached)}",
        "ILSCM conformal residual <= SLIM p=1e5's (landmarks not reached by SLIM)": f"{sum(r['conformal_residual'] <= s5[r['case']]['conformal_residual'] for r in il)}/{len(il)}",
        "ILSCM conformal residual / input layout's, median": f"{np.median([r['conformal_residual'] / r['conformal_residual_input'] for r in il if r['conformal_residual_input'] > 0]):.3f}",
        "outside unchanged bit for bit (ILSCM)": all(r["outside_unchanged"] for r in face),
        "GT error inside drops (ILSCM)": f"{sum(r['gt_inside_after'] < r['gt_inside_before'] for r in face)}/{len(face)}",
        "mean GT error inside before -> after (mm)": f"{np.mean([r['gt_inside_before'] for r in face]):.3f} -> {np.mean([r['gt_inside_after'] for r in face]):.3f}",
        "face segments flattened by ABF++ (not the fallback)": f"{sum(f == 'abf++' for r in face for f in r['flatten'].split('/'))}/{2 * len(face)}",
    }
    thesis_it = THESIS_SECONDS / THESIS_ITERS                       # 0.32 s per iteration at 11K faces
    scaled = [THESIS_SECONDS * r["faces_source"] / THESIS_FACES / r["seconds"] for r in il]
    multi = [r for r in il if r["solves"] >= 10]   # one-iteration edits are all set-up: no per-iteration rate
    per_it = [thesis_it * r["faces_source"] / THESIS_FACES / (r["seconds"] / r["solves"]) for r in multi]
    summary["note, not a target: ILSCM vs thesis Table 3.1 (MATLAB, other hardware: 8.67 s for 11K faces, 27 it) scaled to the segment's faces, whole edit, per case"] = (
        ", ".join(f"{r['case']} x{v:.1f}" for r, v in zip(il, scaled)))
    summary["note, not a target: same, per linear solve vs the thesis' per iteration, cases with >= 10 solves"] = (
        ", ".join(f"{r['case']} x{v:.1f}" for r, v in zip(multi, per_it)))
    aw = {r["case"]: r for r in rows if r["method"] == "ILSCM as written"}
    summary["ILSCM as written (thesis 3.2.3, SuperLU from scratch every iteration): same iterations / solves as ILSCM, largest uv difference"] = (
        ", ".join(f"{r['case']} {aw[r['case']]['iterations']}/{aw[r['case']]['solves']} vs {r['iterations']}/{r['solves']}, "
                  f"{aw[r['case']]['max_uv_difference']:.1e}" for r in il if r["case"] in aw))
    sfi = {r["case"]: r for r in rows if r["method"] == "SLIM p=1e+05 from input"}
    summary["SLIM p=1e5, 20 it: cases with a finite, flip-free result, from the input layout (earlier baseline) vs from its flip-free start"] = (
        f"{sum(np.isfinite(sfi[c]['conformal_residual']) and sfi[c]['new_flips'] == 0 for c in sfi)}/{len(sfi)} vs "
        f"{sum(np.isfinite(s5[c]['conformal_residual']) and s5[c]['new_flips'] == 0 for c in s5)}/{len(s5)}")
    big = [r for r in il if r["case"].startswith("disk") and r["faces_source"] > 8000]
    if big:
        r = big[0]
        summary["ILSCM on the ~11K-face disk"] = (
            f"{r['faces_source']} faces, {r['iterations']} iterations ({r['solves']} solves, {r['factorizations']} "
            f"factorisations), {r['seconds']:.2f} s = {1000 * r['seconds'] / r['solves']:.1f} ms per solve "
            f"(thesis {THESIS_SECONDS} s, {1000 * thesis_it:.0f} ms per iteration: x{THESIS_SECONDS / r['seconds']:.1f} whole, "
            f"x{thesis_it / (r['seconds'] / r['solves']):.1f} per iteration)")
    dr = [r for r in il if "speedup_vs_before" in r]
    summary[f"ILSCM per linear solve, before ({BEFORE_COMMIT}: igl LDLT + scipy cg) -> now ({il[0].get('backend') or 'see json'}), same process, per disk case"] = ", ".join(
        f"{r['case']} {r['ms_per_solve_before']:.1f} -> {r['ms_per_solve']:.1f} ms (x{r['speedup_vs_before']:.2f} whole fit; best of 3 interleaved, "
        f"{r['solves_before']} -> {r['solves']} solves)" for r in dr)
    summary["ILSCM with the libigl-LDLT fallback (no scikit-sparse) vs now, per disk case"] = ", ".join(
        f"{r['case']} {r['ms_per_solve_igl_fallback']:.1f} ms per solve (x{r['speedup_vs_igl_fallback']:.2f})" for r in dr
        if "speedup_vs_igl_fallback" in r)
    full = [r["seconds"] + r["seconds_prepare"] for r in face]
    summary["whole edit incl. segmentation + ABF++ + ILSCM (face cases), median s"] = f"{np.median(full):.2f}"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    verdict = lambda ok: "met" if ok else "NOT met"  # noqa: E731
    n_new = sum(r["new_flips"] for r in il)
    res_ok = sum(r["conformal_residual"] <= sm[r["case"]]["conformal_residual"] for r in reached)
    drops = sum(r["gt_inside_after"] < r["gt_inside_before"] for r in face)
    n_abf = sum(f == "abf++" for r in face for f in r["flatten"].split("/"))
    worse = [f"{r['case']} {r['conformal_residual']:.4f} vs {sm[r['case']]['conformal_residual']:.4f} (input layout "
             f"{r['conformal_residual_input']:.4f}, ground-truth layout {r.get('conformal_residual_truth', float('nan')):.4f}; "
             f"GT error inside after: ILSCM {r.get('gt_inside_after', float('nan')):.3f}, SLIM-matched "
             f"{sm[r['case']].get('gt_inside_after', float('nan')):.3f}, before {r.get('gt_inside_before', float('nan')):.3f} mm)"
             for r in reached
             if r["conformal_residual"] > sm[r["case"]]["conformal_residual"]]
    targets = {
        "0 new flips on every case": f"{verdict(n_new == 0)}: {n_new} new flips over {len(il)} cases",
        "conformal residual <= SLIM's (landmark-matched SLIM, cases where SLIM reaches the landmarks)":
            f"{verdict(res_ok == len(reached))}: {res_ok}/{len(reached)}" + (f"; not: {', '.join(worse)}" if worse else ""),
        "map outside the (final) segments unchanged bit for bit": f"{verdict(all(r['outside_unchanged'] for r in face))}: "
            f"{sum(r['outside_unchanged'] for r in face)}/{len(face)} face cases",
        "GT error inside drops": f"{verdict(drops == len(face))}: {drops}/{len(face)}; " + ", ".join(
            f"{r['case']} {r['gt_inside_before']:.3f} -> {r['gt_inside_after']:.3f}" for r in face),
        "faster than the thesis's ILSCM as written (section 3.2.3, same process, same problems), whole fit": (
            lambda ratios: f"{verdict(all(v > 1 for v in ratios.values()))}: " + ", ".join(
                f"{c} x{v:.1f}" for c, v in ratios.items()) + f"; median x{np.median(list(ratios.values())):.1f}")(
            {c: r["speed_ratio"] for c, r in aw.items()}),
        "GT error inside after the edit, ILSCM beside LSCM-hard (hard constraints, no flip guarantee)": (
            lambda lh: f"LSCM-hard lower on {sum(lh[r['case']].get('gt_inside_after', np.nan) < r['gt_inside_after'] for r in face)}/{len(face)} "
                       f"(mean {np.mean([lh[r['case']].get('gt_inside_after', np.nan) for r in face]):.3f} vs ILSCM "
                       f"{np.mean([r['gt_inside_after'] for r in face]):.3f} mm), with new flips on "
                       f"{sum(lh[r['case']]['new_flips'] > 0 for r in face)}/{len(face)}: " + ", ".join(
                f"{r['case']} {r['gt_inside_after']:.3f} vs {lh[r['case']].get('gt_inside_after', np.nan):.3f}"
                + (f" ({lh[r['case']]['new_flips']} flips)" if lh[r['case']]['new_flips'] else "") for r in face))(
            {r["case"]: r for r in rows if r["method"] == "LSCM-hard"}),
        "face segments flattened by ABF++": f"{verdict(n_abf == 2 * len(face))}: {n_abf}/{2 * len(face)}",
    }
    us = unseen_summary(unseen_rows)["ILSCM"]
    n_u = us["cases"]
    targets["unseen cases (every region x seeds " + ",".join(map(str, unseen_seeds)) + "): ILSCM converges, 0 new flips, outside unchanged, GT error inside drops"] = (
        f"{verdict(us['converged'] == n_u and us['new_flips'] == 0 and us['outside_unchanged'] == n_u and us['gt_inside_drops'] == n_u)}: "
        f"converged {us['converged']}/{n_u}, new flips {us['new_flips']}, outside unchanged {us['outside_unchanged']}/{n_u}, "
        f"GT inside drops {us['gt_inside_drops']}/{n_u}" + (f"; not converged: {', '.join(us['not_converged'])}" if us["not_converged"] else ""))
    summary["unseen-case sweep, seconds (whole sweep incl. case construction, all configurations)"] = f"{t_unseen:.0f}"
    for name, _ in ED_VARIANTS:
        v = {r["case"]: r for r in rows if r["method"] == name}
        vr = [c for c in (r["case"] for r in reached) if c in v]
        summary[f"{name}: residual <= SLIM-matched's; GT error inside drops; new flips; landmarks reached (ILSCM's tolerance)"] = (
            f"{sum(v[c]['conformal_residual'] <= sm[c]['conformal_residual'] for c in vr)}/{len(vr)}; "
            f"{sum(v[r['case']]['gt_inside_after'] < r['gt_inside_before'] for r in face)}/{len(face)} "
            f"(mean after {np.mean([v[r['case']]['gt_inside_after'] for r in face]):.3f} mm vs default {np.mean([r['gt_inside_after'] for r in face]):.3f}); "
            f"{sum(v[r['case']]['new_flips'] for r in il)}; "
            f"{sum(v[r['case']]['landmark_max'] <= max(r['landmark_max'], r['landmark_max_input'] / 250) * 1.0001 for r in il)}/{len(il)}")
    summary["benchmark wall time, s"] = f"{time.perf_counter() - t_start:.0f}"
    unseen = {"seeds": list(unseen_seeds), "rows": unseen_rows, "summary": unseen_summary(unseen_rows)}
    write_json(out / "ilscm.json", {"rows": rows, "summary": summary, "targets": targets, "diagnosis": diagnosis,
                                    "reproducibility": repro, "load_average": [load0, load1], "unseen": unseen})
    md = markdown(rows, summary, (load0, load1), diagnosis, targets, repro, unseen)
    write_text(out / "ilscm.md", md)
    print(md)


if __name__ == "__main__":
    main()
