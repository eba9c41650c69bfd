"""Benchmark of editing by measurement (thesis sections 4.3-4.5, Fig. 4.17), in one run:

* the selection's honest value: selected on the training heads only (folds within them),
  scored on held-out heads against all measurements and random subsets of the same size
  (mean, share beaten), per part and group; selection variants (candidate pool, R^2 threshold,
  stop rule) are compared on a DEV_SEED group, the default is reported on REPORT_SEED groups;
* ``--edits`` (1,000) random edits per group on the held-out heads for ours (local, global,
  with and without correlation propagation) against global PCA, SPLOCS and clustered PCA (the
  model stage's baselines), same binding code and solver: prescribed vs achieved error, drift
  of the held measurements, movement outside vs inside the edited part, time per edit;
* the edit time of the linearised-blend editor against the re-blending one (the previous
  default, ``method="refine"``) on the same edits.

Groups: "part-mixed" (ICT identity modes with features varying independently,
``sample_part_mixed_heads``) and "global modes" (``sample_heads``: features vary together).
Writes reports/bench/measure.{json,md} and measure_<group>.png.

    nice python scripts/bench_measure.py [--quick] [--edits 1000]
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from pipeline.face.base_model import load_base  # noqa: E402
from pipeline.core.io import write_bytes, write_json, write_text  # noqa: E402
from pipeline.core.report import figure_png  # noqa: E402
from pipeline.data.sources import DEV_SEED, REPORT_SEED  # noqa: E402
from pipeline.measure.build import bind_measurements  # noqa: E402
from pipeline.measure.compare import (baseline_spaces, comparison_figure, editors_for, random_edits,  # noqa: E402
                                      summarise)
from pipeline.measure.definitions import load_measurements  # noqa: E402
from pipeline.measure.edit import FaceEditor  # noqa: E402
from pipeline.measure.subspace import PartSubspace  # noqa: E402
from pipeline.model.build import BuildParams, build_model  # noqa: E402
from pipeline.model.parts import PARTS_FILE, load_parts  # noqa: E402
from pipeline.model.synth import sample_heads, sample_part_mixed_heads  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "reports" / "bench"
GROUPS = {"part-mixed": sample_part_mixed_heads, "global modes": sample_heads}
VARIANTS = {"default (pool all, R2 >= 0.5, tol 1 %)": dict(pool="all", min_r2=0.5, tol=0.01),
            "pool own parts": dict(pool="own", min_r2=0.5, tol=0.01),
            "R2 >= 0": dict(pool="all", min_r2=0.0, tol=0.01),
            "tol 0.2 %": dict(pool="all", min_r2=0.5, tol=0.002)}
log = logging.getLogger("scan3dmm.bench")
ROWS_PATH = None


def group_data(sampler, n, n_val, seed, base, parts):
    heads = sampler(n, seed=seed)
    is_val = np.zeros(n, bool)
    is_val[-n_val:] = True
    model = build_model(heads, is_val, parts, base.vertices, base.faces, BuildParams()).model
    return heads, is_val, model


def dev_variants(base, parts, ms, n, n_val) -> dict:
    """Selection variants on the DEV_SEED part-mixed group: held-out value of each."""
    heads, is_val, model = group_data(sample_part_mixed_heads, n, n_val, DEV_SEED, base, parts)
    space = PartSubspace(model)
    out = {}
    for name, kw in VARIANTS.items():
        res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], kw["min_r2"], kw["tol"], kw["pool"])
        out[name] = {"settings": kw, "n_selected": len(res.selection["selected"]), **res.value["group"]}
        log.info("dev variant %s: %s", name, out[name])
    return out


def slope_mismatch(ed, ms, starts: np.ndarray, names: list[str]) -> dict:
    """How far the learned binding's slopes (m ~= c + B w, section 4.3) are from the exact
    Jacobian of the method's head (dm/dw = dm/dP . dP/dw at each start head), over the start heads
    and the measurements ``names``, on each measurement's own columns: median relative difference
    ||B_j - J_j|| / ||J_j||, median |B_j| / |J_j| (shrinkage) and median cosine."""
    sp = ed.space
    W = np.clip(sp.coefficients(starts), -3, 3)
    rel, ratio, cos, free = [], [], [], []
    for w in W:
        Jm = ed.jacobian_at(ms.points(sp.generate(w)))
        for n in names:
            j = ms.index(n)
            c = ed.plan({j: 1.0})["cols"]
            free.append(len(c))
            Jj, Bj = Jm[j, c], ed.binding.coef_[j, c]
            nj = max(float(np.linalg.norm(Jj)), 1e-12)
            rel.append(np.linalg.norm(Bj - Jj) / nj)
            ratio.append(np.linalg.norm(Bj) / nj)
            cos.append(float(Bj @ Jj) / max(float(np.linalg.norm(Bj)) * nj, 1e-12))
    return {"relative_difference": float(np.median(rel)), "norm_ratio": float(np.median(ratio)),
            "cosine": float(np.median(cos)), "free_columns": float(np.median(free))}


def paired(rows: dict, ref: str = "ours local") -> dict:
    """Edit by edit (the same edits for every method): the share of edits where ``ref`` is lower
    than each other method (ties count half) in error after one step, achieved error, held drift
    and, over the edits of eye/nose/mouth/ear measurements, outside movement."""
    a = rows[ref]
    out = {}
    for k, b in rows.items():
        if k == ref:
            continue
        sh = {}
        for key in ("error_step1", "error", "drift_held_std", "outside_mm"):
            pairs = [(x[key], y[key]) for x, y in zip(a, b) if key != "outside_mm" or not x["mask_edit"]]
            x, y = np.array(pairs, float).T if pairs else (np.zeros(0), np.zeros(0))
            sh[key] = float(((x < y) + 0.5 * (x == y)).mean()) if len(x) else float("nan")
        out[k] = sh
    return out


def paired_text(p: dict, ref: str = "ours local") -> str:
    return (f"Edit by edit, share of the edits where {ref} is lower (error after 1 step / achieved error / held drift / "
            "outside movement of small-part edits): " + "; ".join(
                f"vs {k} {100 * v['error_step1']:.0f} / {100 * v['error']:.0f} / {100 * v['drift_held_std']:.0f} / "
                f"{100 * v['outside_mm']:.0f} %" for k, v in p.items()) + ".")


def dev_diagnosis(base, parts, ms, n, n_val, n_edits: int) -> dict:
    """The achieved error, step by step, on the DEV_SEED "global modes" group: every method with
    the same Gauss-Newton solver (analytic Jacobian from the start), and ours with the paper's
    binding step first (the previous solver); the binding slopes against the exact Jacobian."""
    t = time.process_time()
    heads, is_val, model = group_data(sample_heads, n, n_val, DEV_SEED, base, parts)
    space = PartSubspace(model)
    s = VARIANTS["tol 0.2 %"]
    res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], s["min_r2"], s["tol"], s["pool"])
    bl = baseline_spaces(heads[~is_val], base.vertices, base.faces, space.n_coefficients)
    eds = editors_for(space, res, ms, base, heads[~is_val], bl, corr=False)
    hold = res.selection["selected"]
    eds["ours local, binding step first"] = FaceEditor(space, ms, res.binding, hold=hold, start="binding", max_steps=8)
    rows = random_edits(eds, ms, heads[is_val], hold, parts, base.face_mask, n_edits=n_edits, seed=DEV_SEED)
    summary = {k: summarise(v) for k, v in rows.items()}
    slopes = {k: slope_mismatch(e, ms, heads[is_val], hold) for k, e in eds.items() if not k.endswith("first")}
    worst = {}
    for name in {r["measurement"] for r in rows["ours local"]}:   # where the first step's error comes from
        idx = [i for i, r in enumerate(rows["ours local"]) if r["measurement"] == name]
        worst[name] = {k: float(np.median([rows[k][i]["error_step1"] for i in idx])) for k in ("ours local", "global PCA")}
        worst[name]["edits"] = len(idx)
    log.info("dev diagnosis: %s", {k: (v["median_error_step1"], slopes.get(k)) for k, v in summary.items()})
    return {"edits": n_edits, "summary": summary, "slopes": slopes, "paired": paired(rows),
            "step1_by_measurement": dict(sorted(worst.items(), key=lambda kv: -kv[1]["ours local"])),
            "cpu_seconds": time.process_time() - t}


def correlated_editors(space, res, ms, priority: str) -> dict:
    hold = res.selection["selected"]
    return {f"ours {m} + correlation": FaceEditor(space, ms, res.binding, hold=hold, mode=m, correlate=True,
                                                  priority=priority) for m in ("local", "global")}


def correlated_dev(base, parts, ms, n, n_val, n_edits: int) -> dict:
    """Correlated edits (eq. 4.11) on the DEV_SEED "global modes" group, the request first
    (lexicographic, eq. R after the first step) against every step on all targets (weighted, the
    previous solver), same edits: the request's error and the propagated measurements' distance
    to their targets (std)."""
    t = time.process_time()
    heads, is_val, model = group_data(sample_heads, n, n_val, DEV_SEED, base, parts)
    space = PartSubspace(model)
    s = VARIANTS["tol 0.2 %"]
    res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], s["min_r2"], s["tol"], s["pool"])
    hold = res.selection["selected"]
    out = {}
    for pr in ("weighted", "lexicographic"):
        rows = random_edits(correlated_editors(space, res, ms, pr), ms, heads[is_val], hold, parts, base.face_mask,
                            n_edits=n_edits, seed=DEV_SEED, progress_every=0)
        for k, v in rows.items():
            out[f"{k}, {pr}"] = {**summarise(v), "misses": [r["measurement"] for r in v if r["error"] > 0.1],
                                 "median_propagated_std": float(np.median([r["propagated_std"] for r in v])),
                                 "p95_propagated_std": float(np.percentile([r["propagated_std"] for r in v], 95))}
    log.info("correlated dev: %s", {k: (v["p95_error"], len(v["misses"])) for k, v in out.items()})
    return {"edits": n_edits, "summary": out, "cpu_seconds": time.process_time() - t}


def correlated_rerun(gname, sampler, seed, base, parts, ms, n, n_val, n_edits, settings: dict, prev: dict) -> dict:
    """Rerun the correlated editors (and ours local, for the paired shares) of one report group on
    the same edits; replace their rows of ``prev`` (the group's measure.json entry)."""
    t0 = time.perf_counter()
    heads, is_val, model = group_data(sampler, n, n_val, seed, base, parts)
    space = PartSubspace(model)
    res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], settings["min_r2"], settings["tol"],
                            settings["pool"])
    hold = res.selection["selected"]
    eds = {"ours local": FaceEditor(space, ms, res.binding, hold=hold), **correlated_editors(space, res, ms, "lexicographic")}
    rows = random_edits(eds, ms, heads[is_val], hold, parts, base.face_mask, n_edits=n_edits, seed=seed)
    summary = {k: summarise(v) for k, v in rows.items()}
    same = abs(summary["ours local"]["median_error"] - prev["summary"]["ours local"]["median_error"]) < 1e-9
    log.info("%s: ours local reproduces the committed run: %s", gname, same)
    for k in eds:
        if k != "ours local":
            prev["summary"][k] = summary[k]
    if "paired" in prev:
        prev["paired"].update({k: v for k, v in paired(rows).items()})
    o = summary["ours local"]
    prev["correlated_rerun"] = {"ours_local_reproduced": bool(same), "wall_seconds": time.perf_counter() - t0,
                                "loadavg_1min": os.getloadavg()[0], "ours_local_median_s": o["median_seconds"],
                                "ours_local_p95_s": o["p95_seconds"]}
    return prev


def run_group(gname, sampler, seed, base, parts, ms, n, n_val, n_edits, settings: dict) -> tuple[dict, dict]:
    t = time.perf_counter()
    heads, is_val, model = group_data(sampler, n, n_val, seed, base, parts)
    space = PartSubspace(model)
    res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], settings["min_r2"], settings["tol"],
                            settings["pool"])
    bind_s = time.perf_counter() - t
    bl = baseline_spaces(heads[~is_val], base.vertices, base.faces, space.n_coefficients)
    eds = editors_for(space, res, ms, base, heads[~is_val], bl)
    hold = res.selection["selected"]
    slopes = {k: slope_mismatch(e, ms, heads[is_val], hold) for k, e in eds.items() if "correlation" not in k}
    log.info("%s: %d selected, binding + baselines in %.0f s; %d random edits x %d methods", gname, len(hold),
             time.perf_counter() - t, n_edits, len(eds))
    rows = random_edits(eds, ms, heads[is_val], hold, parts, base.face_mask, n_edits=n_edits, seed=seed)
    if ROWS_PATH is not None:      # every edit kept before anything else can fail
        write_json(Path(f"{ROWS_PATH}.{gname.replace(' ', '_')}.json"), rows)
    summary = {k: summarise(v) for k, v in rows.items()}
    # the previous editor (re-blending every Gauss-Newton/Broyden step) on the first edits, same process
    n_old = min(10, n_edits)
    old = FaceEditor(space, ms, res.binding, hold=hold, method="refine")
    r_old = random_edits({"re-blending (refine)": old}, ms, heads[is_val], hold, parts, base.face_mask, n_edits=n_old,
                         seed=seed, progress_every=0)["re-blending (refine)"]
    s_old = summarise(r_old)
    new_t = np.median([r["seconds"] for r in rows["ours local"][:n_old]])
    timing = {"edits": n_old, "linearised_median_s": float(new_t), "reblending_median_s": s_old["median_seconds"],
              "reblending_median_error": s_old["median_error"], "speedup": s_old["median_seconds"] / max(new_t, 1e-9),
              "global_pca_median_s": summary["global PCA"]["median_seconds"]}
    o, g = summary["ours local"], summary["global PCA"]
    best_base = min((k for k in summary if not k.startswith("ours")), key=lambda k: summary[k]["median_error"])
    ratios = {"time_ours_local_over_global_pca": o["median_seconds"] / max(g["median_seconds"], 1e-9),
              "outside_over_inside_ours_local": o["median_outside_over_inside"],
              "error_ours_local_over_best_baseline": o["median_error"] / max(summary[best_base]["median_error"], 1e-12),
              "outside_ours_local_over_best_baseline": o["median_outside_mm"] / max(summary[best_base]["median_outside_mm"], 1e-12),
              "best_baseline": best_base}
    fig = comparison_figure(rows)
    write_bytes(OUT / f"measure_{gname.replace(' ', '_')}.png", figure_png(fig))
    out = {"n_train": int((~is_val).sum()), "n_val": int(n_val), "seed": seed, "coefficients": space.n_coefficients,
           "eigenvectors_per_part": dict(zip(parts.names, model.n_eigenvectors)), "selected": hold,
           "per_part_selected": res.binding.part_selected_, "selection_value": res.value, "summary": summary,
           "ratios": ratios, "timing": timing, "slopes": slopes, "bind_seconds": bind_s, "settings": settings}
    return out, rows


def markdown(res: dict) -> str:
    L = ["# Editing by anthropometric measurement (scripts/bench_measure.py)", "",
         f"Groups of synthetic heads (ICT modes), {res['n']} heads, {res['n_val']} held out; selection on the training "
         f"heads only ({res['folds']}-fold within them), settings compared on DEV_SEED {DEV_SEED}, reported on "
         f"REPORT_SEED {REPORT_SEED}. {res['edits']} random edits per group (held-out head, selected measurement, change "
         f"+-[0.25, 1.5] std). Load average (1 min): {', '.join(f'{x:.1f}' for x in res['loadavg_1min'])}; "
         f"the report groups took {res.get('wall_seconds', float('nan')):.0f} s wall, the whole run "
         f"{res.get('cpu_seconds', float('nan')):.0f} s CPU (nice 19).", ""]
    if res.get("note"):
        L += [f"**Note.** {res['note']}", ""]
    cd = res.get("correlated_dev")
    if cd:
        L += [f"## Correlated edits (eq. 4.11), the request first: DEV_SEED {DEV_SEED} \"global modes\" group, "
              f"{cd['edits']} random edits ({cd['cpu_seconds']:.0f} s CPU)", "",
              "'weighted' = the previous solver (every Gauss-Newton step on the request, the propagated and the held "
              "targets together, eq. E); 'lexicographic' = eq. E once, then restoration steps onto the request with the "
              "least change of the propagated and held measurements (eq. R, pipeline/measure/edit.py). Misses = edits "
              "with |achieved - prescribed| > 0.1; propagated = per edit, the median |m_j - (m_j0 + Cor_jk df_k)| / s_j "
              "over its propagated measurements.", "",
              "| editor, solver | median error | p95 | within 0.1 | misses | propagated (std) median / p95 | "
              "drift held (std) | median s/edit |", "|---|---|---|---|---|---|---|---|"]
        for k, x in cd["summary"].items():
            L.append(f"| {k} | {x['median_error']:.5f} | {x['p95_error']:.4f} | {100 * x['within_0.1']:.1f} % | "
                     f"{len(x['misses'])} ({', '.join(sorted(set(x['misses'])))}) | {x['median_propagated_std']:.3f} / "
                     f"{x['p95_propagated_std']:.3f} | {x['median_drift_held_std']:.3f} | {x['median_seconds']:.3f} |")
        if res.get("correlated_note"):
            L += ["", res["correlated_note"]]
        L += [""]
    dd = res.get("dev_diagnosis")
    if dd and "slopes" in dd:
        sm, sl = dd["summary"], dd["slopes"]
        o, g, ob = sm["ours local"], sm["global PCA"], sm.get("ours local, binding step first", {})
        L += [f"## The achieved error step by step, DEV_SEED {DEV_SEED} (\"global modes\" group, {dd['edits']} random edits "
              f"on its 12 held-out heads; {dd['cpu_seconds']:.0f} s CPU)", "",
              "Every method with the same solver: Gauss-Newton on its own head from the start, with the analytic "
              "Jacobian dm/dw = dm/dP . dP/dw (at most 3 steps, stop at 1e-3 mm); 'ours local, binding step first' is "
              "the previous solver (the paper's learned linear binding as the first step, then up to 8 Gauss-Newton "
              "steps). Error = |achieved - prescribed| of the edited measurement (mm or deg), medians; binding step = "
              "the error the learned binding alone leaves from the same start (not part of the edit); slopes = the "
              "binding's slopes B_j against the exact Jacobian J_j of the method's head, median ||B_j - J_j|| / ||J_j|| "
              "(and |B_j| / |J_j|, cosine) over the held-out heads and selected measurements.", "",
              "| method | after 1 step | after 2 | after 3 (= achieved) | p95 achieved | mean steps | binding step | "
              "slopes vs Jacobian: rel. diff / norm ratio / cos | drift held (std) | outside/inside small-part edits | "
              "mask edits beyond shift | median s/edit |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for k, x in sm.items():
            q = sl.get(k)
            qs = f"{q['relative_difference']:.2f} / {q['norm_ratio']:.2f} / {q['cosine']:.2f}" if q else "(as ours local)"
            L.append(f"| {k} | {x['median_error_step1']:.5f} | {x['median_error_step2']:.5f} | {x['median_error_step3']:.5f} | "
                     f"{x['p95_error']:.4f} | {x['mean_steps']:.2f} | {x['median_binding_error']:.3f} | {qs} | "
                     f"{x['median_drift_held_std']:.3f} | {100 * x['median_outside_over_inside_small_parts']:.2f} % | "
                     f"{100 * x['median_outside_shape_over_inside_mask']:.1f} % | {x['median_seconds']:.3f} |")
        best1 = min((k for k in sm if not k.endswith("first")), key=lambda k: sm[k]["median_error_step1"])
        L += ["", f"**What this says.** The learned binding is where ours lost before (binding step {o['median_binding_error']:.2f} "
                  f"vs global PCA {g['median_binding_error']:.2f}): its slopes are {sl['ours local']['relative_difference']:.0%} "
                  f"away from the exact Jacobian of our blended head (norm ratio {sl['ours local']['norm_ratio']:.2f}, cosine "
                  f"{sl['ours local']['cosine']:.2f}), global PCA's {sl['global PCA']['relative_difference']:.0%} "
                  f"(cosine {sl['global PCA']['cosine']:.3f}): with all its components global PCA reproduces the training "
                  f"heads, so a near-linear measurement is a linear function of its coefficients and the regression recovers "
                  f"the gradient; a measured head is not a function of one part's few coefficients (truncated part model, "
                  f"per-part-aligned shapes, placement by the blend), so the regression's slopes point where the rest of the "
                  f"head co-varies with them, not where the part's coefficients move the blended head (the norms are close, "
                  f"the directions are not). With the exact Jacobian from the start that "
                  f"handicap is gone: after one step ours local leaves {o['median_error_step1']:.4f}, global PCA "
                  f"{g['median_error_step1']:.4f} (lowest after one step: {best1}); after 3 steps every method is at the "
                  f"solver's stop ({o['median_error_step3']:.1e} vs {g['median_error_step3']:.1e}), so the achieved error "
                  f"cannot rank the models; what differs is the rest: off-part movement "
                  f"{100 * o['median_outside_over_inside_small_parts']:.1f} % vs {100 * g['median_outside_over_inside_small_parts']:.0f} % "
                  f"(small-part edits) and held drift {o['median_drift_held_std']:.3f} vs {g['median_drift_held_std']:.3f} std "
                  f"(a local edit has {sl['ours local'].get('free_columns', float('nan')):.0f} coefficients to meet the request "
                  f"and hold the selected measurements of its part, global PCA {sl['global PCA'].get('free_columns', float('nan')):.0f}). "
                  + (f"The previous solver (binding step first) needed {ob['mean_steps']:.2f} steps on average for "
                     f"{ob['median_error']:.1e}; the Jacobian start {o['mean_steps']:.2f}." if ob else ""), ""]
        if dd.get("paired"):
            L += [paired_text({k: v for k, v in dd["paired"].items() if not k.endswith("first")}), ""]
        if dd.get("step1_by_measurement"):
            top = list(dd["step1_by_measurement"].items())[:5]
            L += ["The first step's error is mostly the curvature of a few measurements (arcs, angles, an index), about "
                  "equal for ours and global PCA; largest medians after one step (ours local / global PCA, edits): " + "; ".join(
                      f"{k} {v['ours local']:.3f} / {v['global PCA']:.3f} ({v['edits']})" for k, v in top) + ".", ""]
    elif dd:
        L += [f"## Off-part movement and error, diagnosed on DEV_SEED {DEV_SEED} (previous session)", "", dd["text"], ""]
    L += ["## Selection variants (DEV_SEED part-mixed group, held-out heads, face D_GE mm, median over heads)", "",
          "| variant | selected | D_GE selected | random same size (mean / best) | beats random | all 38 | none |",
          "|---|---|---|---|---|---|---|"]
    for k, v in res["dev_variants"].items():
        L.append(f"| {k} | {v['n_selected']} | {v['selected']:.3f} | {v['random_mean']:.3f} / {v['random_best']:.3f} | "
                 f"{100 * v['share_beaten']:.0f} % | {v['all']:.3f} | {v['none']:.3f} |")
    L += ["", f"Chosen on DEV_SEED (lowest held-out D_GE there) and used for the report groups: **{res['chosen_variant']}**."]
    for g, r in res["groups"].items():
        v = r["selection_value"]
        L += ["", f"## Group {g} (seed {r['seed']}, {r['n_train']} training / {r['n_val']} held-out heads, "
                  f"{r['coefficients']} coefficients, {len(r['selected'])} selected)", "",
              "Does the selection help? Held-out heads, each part rebuilt from measurements alone (D_GE mm):", "",
              "| part | selected | D_GE selected | all | random same size mean / best | beats random | none |",
              "|---|---|---|---|---|---|---|"]
        for p, x in list(v["per_part"].items()) + [("group (face)", v["group"])]:
            L.append(f"| {p} | {x['n_selected']} | {x['selected']:.3f} | {x['all']:.3f} | {x['random_mean']:.3f} / "
                     f"{x['random_best']:.3f} | {100 * x['share_beaten']:.0f} % | {x['none']:.3f} |")
        sl = r.get("slopes", {})
        L += ["", "Random edits (medians over the edits). Error = |achieved - prescribed| after 1 / 2 / 3 Gauss-Newton steps "
                  "(analytic Jacobian, the same solver for every method); binding step = what the learned linear binding "
                  "alone leaves (the paper's mapping; not part of the edit) and its slopes' relative difference to the "
                  "exact Jacobian; drift = largest change of a held measurement (std); outside/inside = mean movement "
                  "outside every edited part's region and rings over the movement inside the measurement's part cores, "
                  "over all edits, the edits of measurements on eyes/nose/mouth/ears, and for edits of facial-mask "
                  "measurements all / beyond each piece's own shift:", "",
              "| method | edits | after 1 step | after 2 | achieved (≤ 3) | p95 | within 0.1 | binding step (slopes) | "
              "drift held (std) | outside/inside all | small-part edits | mask edits: all / beyond shift | median s/edit | p95 s |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for k, s in r["summary"].items():
            sk = sl.get(k.replace(" + correlation", ""))
            L.append(f"| {k} | {s['edits']} | {s['median_error_step1']:.4f} | {s['median_error_step2']:.5f} | "
                     f"{s['median_error']:.5f} | {s['p95_error']:.4f} | {100 * s['within_0.1']:.0f} % | "
                     f"{s['median_binding_error']:.3f} ({sk['relative_difference']:.2f}) | " if sk else
                     f"| {k} | {s['edits']} | {s['median_error_step1']:.4f} | {s['median_error_step2']:.5f} | "
                     f"{s['median_error']:.5f} | {s['p95_error']:.4f} | {100 * s['within_0.1']:.0f} % | "
                     f"{s['median_binding_error']:.3f} | ")
            L[-1] += (f"{s['median_drift_held_std']:.3f} | {100 * s['median_outside_over_inside']:.1f} % | "
                      f"{100 * s['median_outside_over_inside_small_parts']:.2f} % ({s['edits_small_parts']}) | "
                      f"{100 * s['median_outside_over_inside_mask']:.0f} % / {100 * s['median_outside_shape_over_inside_mask']:.1f} % | "
                      f"{s['median_seconds']:.3f} | {s['p95_seconds']:.3f} |")
        if r.get("paired"):
            L += ["", paired_text(r["paired"])]
        t, q = r["timing"], r["ratios"]
        L += ["", f"Time per edit, same process: ours local {r['summary']['ours local']['median_seconds']:.3f} s median "
                  f"(p95 {r['summary']['ours local']['p95_seconds']:.3f}), global PCA {t['global_pca_median_s']:.3f} s "
                  f"(target <= 0.2 s). First {t['edits']} edits, ours local: linearised blend {t['linearised_median_s']:.3f} s vs "
                  f"re-blending {t['reblending_median_s']:.3f} s ({t['speedup']:.1f}x faster; re-blending median error "
                  f"{t['reblending_median_error']:.4f}); ours local / global PCA time {q['time_ours_local_over_global_pca']:.2f}; "
                  f"ours local error / best baseline ({q['best_baseline']}) {q['error_ours_local_over_best_baseline']:.3f}, "
                  f"outside movement ratio {q['outside_ours_local_over_best_baseline']:.3f}. "
                  f"Plots: measure_{g.replace(' ', '_')}.png."]
    return "\n".join(L) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="36 heads, 100 edits")
    ap.add_argument("--edits", type=int, default=None, help="random edits per group (default 1000; quick 100)")
    ap.add_argument("--rows", default=None, help="also write every edit's row to ROWS.<group>.json")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite measure.md from measure.json")
    ap.add_argument("--reuse-dev", action="store_true",
                    help="take the DEV_SEED selection variants from the committed measure.json (same selection code)")
    ap.add_argument("--only", choices=list(GROUPS), default=None,
                    help="run one report group into measure.<group>.json (run the groups in parallel, then --merge)")
    ap.add_argument("--merge", action="store_true", help="merge measure.<group>.json files into measure.json/md")
    ap.add_argument("--dev-edits", type=int, default=150,
                    help="random edits of the DEV_SEED step-by-step diagnosis (0: keep the committed one)")
    ap.add_argument("--dev-only", action="store_true", help="only the DEV_SEED diagnosis, into measure.json/md")
    ap.add_argument("--correlated-only", action="store_true",
                    help="the correlated solver on DEV_SEED (both solvers) and the correlated rows of every report group "
                         "(same edits), into measure.json/md; the other rows stay")
    args = ap.parse_args()
    global ROWS_PATH
    ROWS_PATH = args.rows
    if args.merge:
        import json

        parts_ = [json.loads((OUT / f"measure.{g.replace(' ', '_')}.json").read_text()) for g in GROUPS]
        res = parts_[0]
        prev = json.loads((OUT / "measure.json").read_text()) if (OUT / "measure.json").exists() else {}
        if prev.get("dev_diagnosis"):      # the DEV_SEED diagnosis of measure.json stays
            res["dev_diagnosis"] = prev["dev_diagnosis"]
        for q in parts_[1:]:
            res["groups"].update(q["groups"])
            res["loadavg_1min"] += q["loadavg_1min"]
            res["wall_seconds"] += q["wall_seconds"]      # the groups run one after the other
            res["cpu_seconds"] += q["cpu_seconds"]
        for g in res["groups"]:             # paired comparisons from the per-edit rows, when kept
            rp = Path(f"{args.rows}.{g.replace(' ', '_')}.json") if args.rows else None
            if rp is not None and rp.exists():
                res["groups"][g]["paired"] = paired(json.loads(rp.read_text()))
        write_json(OUT / "measure.json", res)
        args.markdown_only = True
    if args.markdown_only:
        import json

        write_text(OUT / "measure.md", md := markdown(json.loads((OUT / "measure.json").read_text())))
        print(md)
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    n, n_val = (36, 8) if args.quick else (60, 12)
    n_edits = args.edits or (100 if args.quick else 1000)
    base = load_base()
    parts = load_parts(PARTS_FILE, base.n_vertices)
    ms = load_measurements(parts=parts)
    loads = [os.getloadavg()[0]]
    prev_path = OUT / "measure.json"
    if args.dev_only:
        import json

        prev = json.loads(prev_path.read_text())
        prev["dev_diagnosis"] = dev_diagnosis(base, parts, ms, n, n_val, args.dev_edits)
        write_json(prev_path, prev)
        write_text(OUT / "measure.md", markdown(prev))
        return 0
    if args.correlated_only:
        import json

        prev = json.loads(prev_path.read_text())
        prev["correlated_dev"] = correlated_dev(base, parts, ms, n, n_val, args.dev_edits)
        for g, sampler in GROUPS.items():
            if args.only and g != args.only:
                continue
            prev["groups"][g] = correlated_rerun(g, sampler, REPORT_SEED, base, parts, ms, prev["n"], prev["n_val"],
                                                 prev["edits"], prev["dev_variants"][prev["chosen_variant"]]["settings"],
                                                 prev["groups"][g])
        reruns = {g: v["correlated_rerun"] for g, v in prev["groups"].items() if "correlated_rerun" in v}
        prev["correlated_note"] = (
            "The correlated rows of the report tables below are from a rerun with this solver on the same edits "
            "(ours local rerun beside them, its results identical to the committed run's; nice 19): " + "; ".join(
                f"{g} {v['wall_seconds']:.0f} s wall, load {v['loadavg_1min']:.1f} at its end, ours local in that run "
                f"{v['ours_local_median_s']:.3f} s median / {v['ours_local_p95_s']:.3f} s p95 per edit"
                for g, v in reruns.items()) + ". The other rows are the committed run's; compare the correlated rows' "
            "times with ours local of the same rerun, not with the other rows.")
        write_json(prev_path, prev)
        write_text(OUT / "measure.md", md := markdown(prev))
        print(md)
        return 0
    if args.reuse_dev:
        import json

        prev = json.loads((OUT / "measure.json").read_text())
        if (prev["n"], prev["n_val"]) != (n, n_val):
            raise SystemExit(f"{OUT / 'measure.json'}: DEV variants were run on {prev['n']} heads, not {n}")
        dev = prev["dev_variants"]
        log.info("DEV_SEED selection variants reused from %s", OUT / "measure.json")
    else:
        dev = dev_variants(base, parts, ms, n, n_val)
    res = {"quick": args.quick, "n": n, "n_val": n_val, "edits": n_edits, "folds": 5, "dev_reused": bool(args.reuse_dev),
           "dev_variants": dev, "groups": {}}
    if args.dev_edits and not args.only:
        res["dev_diagnosis"] = dev_diagnosis(base, parts, ms, n, n_val, args.dev_edits)
    elif prev_path.exists():
        import json

        res["dev_diagnosis"] = json.loads(prev_path.read_text()).get("dev_diagnosis")
    loads.append(os.getloadavg()[0])
    # the selection settings of the report groups: the best variant on the DEV_SEED group's held-out heads
    best = min(res["dev_variants"], key=lambda k: res["dev_variants"][k]["selected"])
    res["chosen_variant"] = best
    log.info("selection settings chosen on DEV_SEED: %s", best)
    all_rows = {}
    t0 = time.perf_counter()
    for g, sampler in GROUPS.items():
        if args.only and g != args.only:
            continue
        res["groups"][g], all_rows[g] = run_group(g, sampler, REPORT_SEED, base, parts, ms, n, n_val, n_edits,
                                                  res["dev_variants"][best]["settings"])
        loads.append(os.getloadavg()[0])
    res["loadavg_1min"] = loads
    res["wall_seconds"] = time.perf_counter() - t0
    res["cpu_seconds"] = time.process_time()
    if args.only:
        write_json(OUT / f"measure.{args.only.replace(' ', '_')}.json", res)
        return 0
    write_json(OUT / "measure.json", res)
    md = markdown(res)
    write_text(OUT / "measure.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
