"""Benchmark of editing by measurement (thesis sections 4.3-4.5, Figs. 4.11-4.17), in one run:

* the selection's honest value: selected on the training heads only (folds within them),
  scored on held-out heads against all measurements and random subsets of the same size
  (mean, share beaten), per part and group; selection variants (candidate pool, R^2 threshold,
  stop rule) are compared on a DEV_SEED group, the best is reported on the REPORT_SEED groups;
* the editor's one free setting, the hold weight lambda (how hard the selected measurements
  not asked for are kept), chosen per method on the DEV_SEED groups (lowest mean error of the
  whole prescribed measurement vector), so every method edits with its own best setting;
* ``--edits`` (1,000) random edits per REPORT_SEED group on the held-out heads for ours
  (local, global, with and without correlation propagation) against global PCA, SPLOCS and
  clustered PCA (the model stage's baselines), the same binding code and solver, in four
  regimes (``pipeline.measure.compare.REGIMES``): one measurement by +-[0.25, 1.5] std (Fig.
  4.17's edit, which every method meets to the solver's stop), one by +-[1.5, 3.5] std (the
  plausibility bound |w| <= 3 binds), three of one part at once, and three at once by large
  changes. Per regime: the request's error, the whole prescribed vector's error (request +
  held values), held drift, the share of edits ending at the bound, movement outside vs inside
  the edited part, time per edit; the target's test (``compare.ranking``): against each
  baseline, does one of our variants with equal or lower off-part movement have the lower error;
* the edit time of the linearised-blend editor against the re-blending one (``method="refine"``)
  on the same edits.

Groups: "part-mixed" (ICT identity modes with features varying independently,
``sample_part_mixed_heads``) and "global modes" (``sample_heads``: features vary together).
Writes reports/bench/measure.{json,md} and measure_<group>.png; every number and sentence of
measure.md comes from this script (``--markdown-only`` rewrites it from measure.json).

    nice -n 19 python scripts/bench_measure.py [--quick] [--edits 1000] [--dev-edits 80]
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from pipeline.core.io import write_bytes, write_json, write_text  # noqa: E402
from pipeline.core.report import figure_png  # noqa: E402
from pipeline.core.threads import one_blas_thread  # noqa: E402
from pipeline.data.sources import DEV_SEED, REPORT_SEED  # noqa: E402
from pipeline.face.base_model import load_base  # noqa: E402
from pipeline.measure.build import bind_measurements  # noqa: E402
from pipeline.measure.compare import (CONTROL, OFF_KEY, REGIMES, baseline_spaces, choose_variant, comparison_figure,  # noqa: E402
                                      editors_for, frozen_ranking, random_edits, ranking, summarise)
from pipeline.measure.definitions import load_measurements  # noqa: E402
from pipeline.measure.edit import FaceEditor  # noqa: E402
from pipeline.measure.subspace import PartSubspace  # noqa: E402
from pipeline.model.build import BuildParams, build_model  # noqa: E402
from pipeline.model.parts import PARTS_FILE, load_parts  # noqa: E402
from pipeline.model.synth import sample_heads, sample_part_mixed_heads  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "reports" / "bench"
GROUPS = {"part-mixed": sample_part_mixed_heads, "global modes": sample_heads}
VARIANTS = {"pool all, R2 >= 0.5, tol 1 %": dict(pool="all", min_r2=0.5, tol=0.01),
            "pool own parts": dict(pool="own", min_r2=0.5, tol=0.01),
            "R2 >= 0": dict(pool="all", min_r2=0.0, tol=0.01),
            "tol 0.2 %": dict(pool="all", min_r2=0.5, tol=0.002)}
HOLD_WEIGHTS = (1.0, 3.0, 10.0, 30.0, 100.0)
UNCORRELATED = ("ours local", "ours global")      # exactly the baselines' solver (no eq. R restoration steps)
log = logging.getLogger("scan3dmm.bench")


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


def dev_groups(base, parts, ms, n, n_val, settings: dict) -> dict:
    """The DEV_SEED groups (both samplers), bound with the chosen selection settings, with every
    method's editor: {group: (held-out heads, held set, editors)}."""
    out = {}
    for g, sampler in GROUPS.items():
        heads, is_val, model = group_data(sampler, n, n_val, DEV_SEED, base, parts)
        space = PartSubspace(model)
        res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], settings["min_r2"], settings["tol"],
                                settings["pool"])
        bl = baseline_spaces(heads[~is_val], base.vertices, base.faces, space.n_coefficients)
        out[g] = (heads[is_val], res.selection["selected"], editors_for(space, res, ms, base, heads[~is_val], bl,
                                                                         control=True))
    return out


def dev_hold_weights(dev: dict, parts, ms, base, n_edits: int) -> dict:
    """The hold weight lambda per method, chosen on the DEV_SEED groups (``dev_groups``) over
    ``n_edits`` random edits per group (all regimes), for every lambda in ``HOLD_WEIGHTS``: the
    lowest mean of request error + whole-vector error (std). The whole-vector error alone would
    push lambda up to the request's weight (it is the unweighted sum the solver minimises when
    lambda = rho) and trade the request away; the request error alone would push it to 0 (the
    held measurements free); their sum keeps both."""
    t = time.process_time()
    err, parts_, per = {}, {}, {}
    for g, (val, hold, eds) in dev.items():
        for lam in HOLD_WEIGHTS:
            for e in eds.values():
                e.hold_weight = lam
            rows = random_edits(eds, ms, val, hold, parts, base.face_mask, n_edits=n_edits, seed=DEV_SEED,
                                progress_every=0)
            for k, v in rows.items():
                for q in REGIMES:       # per group and regime: (mean request, mean whole vector) at this lambda
                    rq = [(r["error_std"], r["joint_error_std"]) for r in v if r["regime"] == q]
                    if rq:
                        per.setdefault(g, {}).setdefault(q, {}).setdefault(k, {})[str(lam)] = np.mean(rq, 0).tolist()
                err.setdefault(k, {}).setdefault(str(lam), []).extend(r["error_std"] + r["joint_error_std"] for r in v)
                parts_.setdefault(k, {}).setdefault(str(lam), []).extend((r["error_std"], r["joint_error_std"]) for r in v)
            log.info("dev hold weight %s, %s: %s", lam, g, {k: round(float(np.mean(v[str(lam)])), 4) for k, v in err.items()})
    table = {k: {lam: float(np.mean(x)) for lam, x in v.items()} for k, v in err.items()}
    split = {k: {lam: np.mean(x, axis=0).tolist() for lam, x in v.items()} for k, v in parts_.items()}
    chosen = {k: float(min(v, key=v.get)) for k, v in table.items()}
    return {"edits_per_group": n_edits, "mean_score": table, "mean_request_and_whole_vector": split, "chosen": chosen,
            "per_regime": per, "cpu_seconds": time.process_time() - t}


def pareto(curve_ours: dict, curve_b: dict) -> list:
    """The hold weights of ours (``{lambda: (request, whole vector)}``) whose point no hold weight of
    B dominates (B no higher in both errors and lower in one): empty when B dominates ours at
    every hold weight, so no choice of lambda would close the gap."""
    return [lo for lo, (a, b) in curve_ours.items()
            if not any(x <= a and y <= b and (x < a or y < b) for x, y in curve_b.values())]


def dev_variant_choice(dev: dict, parts, ms, base, n_edits: int, hold_weight: dict) -> dict:
    """Which of our four variants is "ours" per regime (``compare.choose_variant``), on new
    random edits of the DEV_SEED groups (edit seed ``DEV_SEED + 1``: not the edits the hold
    weights were chosen on), every method at its chosen hold weight; frozen for the report."""
    t = time.process_time()
    summ = {}
    for g, (val, hold, eds) in dev.items():
        for k, e in eds.items():
            e.hold_weight = hold_weight[k]
        rows = random_edits(eds, ms, val, hold, parts, base.face_mask, n_edits=n_edits, seed=DEV_SEED + 1,
                            progress_every=0)
        summ[g] = {k: summarise(v) for k, v in rows.items()}
    choice = choose_variant(summ)
    log.info("ours per regime chosen on DEV_SEED: %s", {q: c["chosen"] for q, c in choice.items()})
    return {"edits_per_group": n_edits, "choice": choice, "chosen": {q: c["chosen"] for q, c in choice.items()},
            "ranking": {g: frozen_ranking(s, {q: c["chosen"] for q, c in choice.items()}) for g, s in summ.items()},
            "summary": summ, "cpu_seconds": time.process_time() - t}


def paired(rows: dict, ref: str = "ours local") -> dict:
    """Edit by edit (the same edits for every method): the share of edits where ``ref`` is lower
    than each other method (ties, within 1e-3 std, count half) in request error and whole-vector
    error (std), per regime."""
    a = rows[ref]
    out = {}
    for k, b in rows.items():
        if k == ref:
            continue
        out[k] = {}
        for q in REGIMES:
            sh = {}
            for key in ("error_std", "joint_error_std"):
                x, y = np.array([(u[key], v[key]) for u, v in zip(a, b) if u["regime"] == q], float).T
                sh[key] = float(((x < y - 1e-3) + 0.5 * (np.abs(x - y) <= 1e-3)).mean())
            out[k][q] = sh
    return out


def run_group(gname, sampler, seed, base, parts, ms, n, n_val, n_edits, settings: dict, hold_weight: dict,
              ours_per_regime: dict, rows_path=None) -> dict:
    t = time.perf_counter()
    heads, is_val, model = group_data(sampler, n, n_val, seed, base, parts)
    space = PartSubspace(model)
    res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], settings["min_r2"], settings["tol"],
                            settings["pool"])
    bind_s = time.perf_counter() - t
    bl = baseline_spaces(heads[~is_val], base.vertices, base.faces, space.n_coefficients)
    eds = editors_for(space, res, ms, base, heads[~is_val], bl, hold_weight=hold_weight, control=True)
    hold = res.selection["selected"]
    log.info("%s: %d selected, binding + baselines in %.0f s; %d random edits x %d methods", gname, len(hold),
             time.perf_counter() - t, n_edits, len(eds))
    rows = random_edits(eds, ms, heads[is_val], hold, parts, base.face_mask, n_edits=n_edits, seed=seed)
    if rows_path is not None:      # every edit kept before anything else can fail
        write_json(Path(f"{rows_path}.{gname.replace(' ', '_')}.json"), rows)
    summary = {k: summarise(v) for k, v in rows.items()}
    # the re-blending editor (every Gauss-Newton/Broyden step re-blends) on the first edits, same process
    n_old = min(12, n_edits)
    old = FaceEditor(space, ms, res.binding, hold=hold, method="refine", hold_weight=hold_weight.get("ours local", 3.0))
    r_old = random_edits({"re-blending (refine)": old}, ms, heads[is_val], hold, parts, base.face_mask, n_edits=n_old,
                         seed=seed, progress_every=0)["re-blending (refine)"]
    new_t = float(np.median([r["seconds"] for r in rows["ours local"][:n_old]]))
    old_t = float(np.median([r["seconds"] for r in r_old]))
    timing = {"edits": n_old, "linearised_median_s": new_t, "reblending_median_s": old_t,
              "reblending_median_error_std": float(np.median([r["error_std"] for r in r_old])),
              "speedup": old_t / max(new_t, 1e-9)}
    fig = comparison_figure(rows)
    png = f"measure_{gname.replace(' ', '_')}.png"
    write_bytes(OUT / png, figure_png(fig))
    return {"n_train": int((~is_val).sum()), "n_val": int(n_val), "seed": seed, "coefficients": space.n_coefficients,
            "eigenvectors_per_part": dict(zip(parts.names, model.n_eigenvectors)), "selected": hold,
            "per_part_selected": res.binding.part_selected_, "selection_value": res.value, "summary": summary,
            "ranking_frozen": frozen_ranking(summary, ours_per_regime), "ours_per_regime": ours_per_regime,
            "ranking": ranking(summary), "ranking_uncorrelated": ranking(summary, ours=UNCORRELATED), "paired": paired(rows), "timing": timing, "bind_seconds": bind_s,
            "settings": settings, "plot": png, "wall_seconds": time.perf_counter() - t}


# -- markdown ----------------------------------------------------------------------------------
def _f(x, d=4):
    return "nan" if x is None or x != x else f"{x:.{d}f}"


def markdown(res: dict) -> str:
    reg_text = "; ".join(f"**{q}**: {k} measurement{'s' if k > 1 else ''}, +-[{lo}, {hi}] std"
                         for q, (k, lo, hi) in res["regimes"].items())
    L = ["# Editing by anthropometric measurement (scripts/bench_measure.py)", "",
         f"Groups of synthetic heads (ICT modes), {res['n']} heads, {res['n_val']} held out; selection on the training "
         f"heads only ({res['folds']}-fold within them). Settings (selection variant, hold weight per method) chosen on "
         f"DEV_SEED {DEV_SEED}, reported on REPORT_SEED {REPORT_SEED}. {res['edits']} random edits per group on the "
         f"held-out heads, the same edits for every method, a quarter in each regime: {reg_text}. Every method: the "
         f"same ridge binding code, the same held set (ours' selection), the same Gauss-Newton solver (analytic "
         f"Jacobian, <= 3 steps, request weight 1000/std, |w| <= 3 sigma). One run: "
         f"{res['wall_seconds']:.0f} s wall, {res['cpu_seconds']:.0f} s CPU (user+sys, nice 19); load average "
         f"(1 min) {', '.join(f'{x:.1f}' for x in res['loadavg_1min'])}.", "",
         "Error measures (in training std of each measurement, so mm, deg and % edits pool): **request** = largest "
         "|achieved - prescribed| change over the requested measurements; **whole vector** = RMS over the selected "
         "measurements of |achieved - prescribed|, prescribed = the request, Cor_jk df_k for the propagated ones "
         "(eq. 4.11, correlated variants) and the start value for every other selected one (the thesis's edit "
         "prescribes the whole measurement vector: the changed values and the kept ones). Off-part = median "
         "outside/inside movement over the edits of eye/nose/mouth/ear measurements (outside = face vertices outside "
         "every edited part's region and rings, inside = the requested measurements' part cores).", ""]
    vc = res["ours_choice"]
    first = next(iter(res["groups"].values()))
    bls = list(first["ranking_frozen"]["single"]["mean_error_std"])
    L += ["## The target: ours has the lowest achieved error at equal or lower off-part movement", "",
          f"**Which variant is ours** (chosen on DEV_SEED {DEV_SEED} only, then frozen): {vc['edits_per_group']} new "
          f"random edits per DEV_SEED group (edit seed {DEV_SEED + 1}, not the hold-weight edits), every method at its "
          "chosen hold weight; per regime, the variant of ours that is lower or tied with the baselines in the most "
          "comparisons over both dev groups, the three baselines and both error measures (a variant that moves "
          "off-part more than a baseline counts as not met against it), ties broken by the lower sum of mean errors.",
          "", "| regime | " + " | ".join(f"{v}: met / score" for v in next(iter(vc["choice"].values()))["wins"])
          + " | chosen |", "|---|" + "---|" * (len(next(iter(vc["choice"].values()))["wins"]) + 1)]
    for q, c in vc["choice"].items():
        L.append(f"| {q} | " + " | ".join(f"{c['wins'][v]} of {c['comparisons']} / {c['score'][v]:.3f}"
                                          for v in c["wins"]) + f" | **{c['chosen']}** |")
    dev_hi = sum(x["verdict"] not in ("lower", "tie") for R0 in vc["ranking"].values() for R in R0.values()
                 for key in ("mean_error_std", "mean_joint_error_std") for x in R[key].values())
    dev_n = sum(len(R[key]) for R0 in vc["ranking"].values() for R in R0.values()
                for key in ("mean_error_std", "mean_joint_error_std"))
    L += ["", f"On the dev edits themselves the frozen choice is not met in {dev_hi} of {dev_n} comparisons.", "",
          f"**REPORT_SEED {REPORT_SEED}, ours as frozen above**, against each baseline B: ours' mean error against "
          "B's when ours moves off-part no more than B (within 0.5 %); lower / tie (within 1e-3 std, the solver's "
          "stop) / higher / 'moves more' (ours moves off-part more than B: not met).", ""]

    def rank_rows(rank):
        out = []
        for q, R in rank.items():
            for key, name in (("mean_error_std", "request"), ("mean_joint_error_std", "whole vector")):
                cells = []
                for v in R[key].values():
                    cells.append(f"{v['verdict']}: {v['ours'][0]} {_f(v['ours'][1])} (off {100 * v['off'][0]:.0f} %) vs "
                                 f"{_f(v['baseline'])} (off {100 * v['off'][1]:.0f} %)")
                out.append((f"| {q} | {name} | " if key == "mean_error_std" else f"| | {name} | ") + " | ".join(cells)
                           + (f" | {'**met**' if R['met'] else '**not met**'} |" if key == "mean_error_std" else " | |"))
        return out

    def misses(rank_by_group):
        return [(g, q, key, b, v) for g, R0 in rank_by_group.items() for q, R in R0.items()
                for key in ("mean_error_std", "mean_joint_error_std") for b, v in R[key].items()
                if v["verdict"] not in ("lower", "tie")]

    for g, r in res["groups"].items():
        L += [f"**{g}**", "", "| regime | error | " + " | ".join(bls) + " | met |", "|---|---|" + "---|" * (len(bls) + 1)]
        L += rank_rows(r["ranking_frozen"]) + [""]
    fz = {g: r["ranking_frozen"] for g, r in res["groups"].items()}
    miss = misses(fz)
    n_cmp = sum(len(R[key]) for R0 in fz.values() for R in R0.values() for key in ("mean_error_std", "mean_joint_error_std"))
    n_low = sum(v["verdict"] == "lower" for R0 in fz.values() for R in R0.values()
                for key in ("mean_error_std", "mean_joint_error_std") for v in R[key].values())
    L += [(f"**Met** in all {n_cmp} comparisons." if not miss else
           f"**Not met in {len(miss)} of {n_cmp} comparisons** (lower in {n_low}, tied in {n_cmp - n_low - len(miss)}). "
           "Each miss with the two methods' share of edits ending at the bound |w| = 3, off-part movement, "
           "coefficients free per edit (mean) and the control's error (our space, binding and solver with every part's "
           "coefficients free: not local, so not a variant of ours; it separates a loss of the restriction to the "
           "edited parts from a loss of the model):"), ""]
    for g, q, key, b, v in miss:
        S = res["groups"][g]["summary"]
        o = v["ours"][0]
        xo, xb = S[o]["by_regime"][q], S[b]["by_regime"][q]
        xc = S[CONTROL]["by_regime"][q] if CONTROL in S else None
        ctrl = ("" if xc is None else
                f"; the control (ours with every part free, off-part {100 * xc[OFF_KEY]:.0f} %) reaches {_f(xc[key])}: " +
                ("the loss is the restriction to the edited parts (a property of the comparison)"
                 if xc[key] <= xb[key] + 1e-3 else
                 f"higher than B even unrestricted (the control at its own DEV_SEED hold weight, lambda "
                 f"{res['hold_weights']['chosen'].get(CONTROL, float('nan')):g}, ours {res['hold_weights']['chosen'][o]:g}"
                 f"), so the restriction alone does not explain it; the whole vector trades against the request "
                 f"through the hold weight (DEV_SEED, {o}: " + ", ".join(
                     f"lambda {float(lam):g} request {x[0]:.3f} / whole {x[1]:.3f}"
                     for lam, x in res["hold_weights"]["mean_request_and_whole_vector"][o].items()) + ")"))
        why = (f"ours moves off-part more than B ({100 * xo[OFF_KEY]:.0f} vs {100 * xb[OFF_KEY]:.0f} %)"
               if v["verdict"] == "moves more" else
               f"{b} moves the face outside the edited part by {100 * xb[OFF_KEY]:.0f} % of the inside movement "
               f"(ours {100 * xo[OFF_KEY]:.0f} %) with {xb['mean_free_coefficients']:.0f} whole-face coefficients "
               f"(ours {xo['mean_free_coefficients']:.1f} of the edited parts)" + ctrl)
        L.append(f"- {g} / {q} / {'request' if key == 'mean_error_std' else 'whole vector'} vs {b}: {o} "
                 f"{_f(xo[key])} vs {_f(xb[key])}; at the bound {100 * xo['share_at_bound']:.0f} vs "
                 f"{100 * xb['share_at_bound']:.0f} %; {why}.")
    pr = res["hold_weights"].get("per_regime")
    if pr and miss:
        L += ["", f"Is a miss only the hold weight's trade-off point? DEV_SEED ({res['hold_weights']['edits_per_group']} "
                  "edits per group, a quarter per regime), every hold weight of the grid: the hold weights at which ours' "
                  "(mean request, mean whole vector) is dominated by no hold weight of B (B no higher in both):", ""]
        seen = set()
        for g, q, key, b, v in miss:
            if (g, q, b) in seen or g not in pr:
                continue
            seen.add((g, q, b))
            o = res["groups"][g]["ours_per_regime"][q]
            free = pareto(pr[g][q][o], pr[g][q][b])
            L.append(f"- {g} / {q}, {o} vs {b}: " + (
                "none: B dominates ours at every hold weight (" + ", ".join(
                    f"lambda {float(lam):g} {x[0]:.3f} / {x[1]:.3f}" for lam, x in pr[g][q][o].items()) + f"; {b} " +
                ", ".join(f"lambda {float(lam):g} {x[0]:.3f} / {x[1]:.3f}" for lam, x in pr[g][q][b].items()) +
                "), so no choice of lambda closes it" if not free else
                "lambda " + ", ".join(f"{float(x):g}" for x in free) + ": a trade-off point B does not dominate"))
    single_tie = all(v["verdict"] == "tie" for r in res["groups"].values()
                     for v in r["ranking_frozen"]["single"]["mean_error_std"].values())
    if single_tie:
        L += ["", "In the 'single' regime (Fig. 4.17's edits) every method meets the request to the solver's stop, so "
                  "the request error there is a tie by construction, not a ranking."]
    # the oracle: best of four on the report seed (a choice made on the report data; not a result)
    orc = {g: r["ranking"] for g, r in res["groups"].items()}
    unc = {g: r.get("ranking_uncorrelated") or ranking(r["summary"], ours=UNCORRELATED) for g, r in res["groups"].items()}
    L += ["", "### Oracle, not a result: the best of our four variants per comparison, picked on REPORT_SEED", "",
          "The same test with, per comparison, the lowest mean error among our four variants whose off-part movement "
          "is no more than B's, chosen on the report data itself (an upper bound on what a variant choice can do): "
          f"not met in {len(misses(orc))} of {n_cmp}; with our uncorrelated variants only (ours local / global: "
          "exactly the baselines' solver and steps; the correlated variants' solver adds up to 2 restoration steps, "
          f"eq. R, pipeline/measure/edit.py) not met in {len(misses(unc))} of {n_cmp}.", ""]
    for g, r in res["groups"].items():
        L += [f"*{g} (oracle)*", "", "| regime | error | " + " | ".join(bls) + " | met |",
              "|---|---|" + "---|" * (len(bls) + 1)]
        L += rank_rows(r["ranking"]) + [""]
    hw = res["hold_weights"]
    L += [f"## Hold weight per method (DEV_SEED {DEV_SEED}, both groups, {hw['edits_per_group']} edits per group, "
          f"{hw['cpu_seconds']:.0f} s CPU)", "",
          "Per hold weight lambda: mean request error + mean whole-vector error (std) = the score (lowest used on the "
          "report groups; the whole-vector error alone would trade the request away, the request error alone would free "
          "the held measurements).", "",
          "| method | " + " | ".join(f"lambda {float(x):g}: request + whole = score" for x in next(iter(hw["mean_score"].values())))
          + " | chosen |",
          "|---|" + "---|" * (len(next(iter(hw["mean_score"].values()))) + 1)]
    for k, v in hw["mean_score"].items():
        sp = hw["mean_request_and_whole_vector"][k]
        L.append(f"| {k} | " + " | ".join(f"{_f(sp[lam][0], 3)} + {_f(sp[lam][1], 3)} = {_f(x, 3)}" for lam, x in v.items())
                 + f" | {hw['chosen'][k]:g} |")
    edge = [k for k, lam in hw["chosen"].items() if lam in (min(HOLD_WEIGHTS), max(HOLD_WEIGHTS))]
    if edge:
        L += ["", f"At the edge of the grid ({min(HOLD_WEIGHTS):g} .. {max(HOLD_WEIGHTS):g}): {', '.join(edge)}."]
    L += ["", "## Selection variants (DEV_SEED part-mixed group, held-out heads, face D_GE mm, median over heads)", "",
          "| variant | selected | D_GE selected | random same size (mean / best) | beats random | all 38 | none |",
          "|---|---|---|---|---|---|---|"]
    for k, v in res["dev_variants"].items():
        L.append(f"| {k} | {v['n_selected']} | {v['selected']:.3f} | {v['random_mean']:.3f} / {v['random_best']:.3f} | "
                 f"{100 * v['share_beaten']:.0f} % | {v['all']:.3f} | {v['none']:.3f} |")
    L += ["", f"Chosen on DEV_SEED (lowest held-out D_GE there) and used for the report groups: **{res['chosen_variant']}**."]
    for g, r in res["groups"].items():
        v = r["selection_value"]
        L += ["", f"## Group {g} (seed {r['seed']}, {r['n_train']} training / {r['n_val']} held-out heads, "
                  f"{r['coefficients']} coefficients, {len(r['selected'])} selected; {r['wall_seconds']:.0f} s wall)", "",
              "Does the selection help? Held-out heads, each part rebuilt from measurements alone (D_GE mm):", "",
              "| part | selected | D_GE selected | all | random same size mean / best | beats random | none |",
              "|---|---|---|---|---|---|---|"]
        for p, x in list(v["per_part"].items()) + [("group (face)", v["group"])]:
            L.append(f"| {p} | {x['n_selected']} | {x['selected']:.3f} | {x['all']:.3f} | {x['random_mean']:.3f} / "
                     f"{x['random_best']:.3f} | {100 * x['share_beaten']:.0f} % | {x['none']:.3f} |")
        L += ["", f"Random edits per regime (errors in std: mean / median / p95; drift = largest change of a held "
                  f"measurement, median; at bound = share of edits where a coefficient the edit moved ended at |w| = 3; "
                  f"off-part median over small-part edits, mask edits all / beyond each piece's own shift; plots: "
                  f"{r['plot']}):", "",
              "| regime | method | request error | whole vector | drift held | at bound | off-part (small parts) | "
              "mask edits | median s/edit | p95 s |", "|---|---|---|---|---|---|---|---|---|---|"]
        for q in res["regimes"]:
            for k, s in r["summary"].items():
                x = s["by_regime"][q]
                L.append(f"| {q} | {k} | {_f(x['mean_error_std'])} / {_f(x['median_error_std'], 5)} / "
                         f"{_f(x['p95_error_std'])} | {_f(x['mean_joint_error_std'], 3)} / "
                         f"{_f(x['median_joint_error_std'], 3)} / {_f(x['p95_joint_error_std'], 3)} | "
                         f"{_f(x['median_drift_held_std'], 3)} | {100 * x['share_at_bound']:.0f} % | "
                         f"{100 * x[OFF_KEY]:.1f} % ({x['edits_small_parts']}) | "
                         f"{100 * x['median_outside_over_inside_mask']:.0f} % / "
                         f"{100 * x['median_outside_shape_over_inside_mask']:.0f} % | {x['median_seconds']:.3f} | "
                         f"{x['p95_seconds']:.3f} |")
        p = r["paired"]
        L += ["", "Edit by edit, share of the edits where ours local is lower (request / whole vector; ties count half): "
              + "; ".join(f"vs {k}: " + ", ".join(f"{q} {100 * x['error_std']:.0f} / {100 * x['joint_error_std']:.0f} %"
                                                  for q, x in v.items()) for k, v in p.items()) + "."]
        t = r["timing"]
        o = r["summary"]["ours local"]
        L += ["", f"Time per edit, all regimes, same process: ours local {o['median_seconds']:.3f} s median (p95 "
                  f"{o['p95_seconds']:.3f}; target <= 0.2 s), global PCA {r['summary']['global PCA']['median_seconds']:.3f} s; "
                  f"first {t['edits']} edits, ours local: linearised blend {t['linearised_median_s']:.3f} s vs re-blending "
                  f"{t['reblending_median_s']:.3f} s ({t['speedup']:.1f}x faster; re-blending median request error "
                  f"{t['reblending_median_error_std']:.4f} std). Local edits' outside/inside movement over small-part "
                  f"edits {100 * o[OFF_KEY]:.1f} % (target <= 5 %)."]
    return "\n".join(L) + "\n"


def main() -> int:
    global OUT
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="36 heads, 100 edits, 20 dev edits")
    ap.add_argument("--edits", type=int, default=None, help="random edits per group (default 1000; quick 100)")
    ap.add_argument("--dev-edits", type=int, default=None,
                    help="random edits per DEV_SEED group and hold weight (default 80; quick 20)")
    ap.add_argument("--choice-edits", type=int, default=None,
                    help="random edits per DEV_SEED group choosing which of our variants is 'ours' per regime "
                         "(default 240; quick 40)")
    ap.add_argument("--rows", default=None, help="also write every edit's row to ROWS.<group>.json")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite measure.md from measure.json")
    ap.add_argument("--out", default=str(OUT), help="output folder (default reports/bench)")
    args = ap.parse_args()
    OUT = Path(args.out)
    if args.markdown_only:
        write_text(OUT / "measure.md", md := markdown(json.loads((OUT / "measure.json").read_text())))
        print(md)
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    n, n_val = (36, 8) if args.quick else (60, 12)
    n_edits = args.edits or (100 if args.quick else 1000)
    dev_edits = args.dev_edits or (20 if args.quick else 80)
    choice_edits = args.choice_edits or (40 if args.quick else 240)
    t0, c0 = time.perf_counter(), os.times()
    loads = [os.getloadavg()[0]]
    with one_blas_thread():
        base = load_base()
        parts = load_parts(PARTS_FILE, base.n_vertices)
        ms = load_measurements(parts=parts)
        dev = dev_variants(base, parts, ms, n, n_val)
        best = min(dev, key=lambda k: dev[k]["selected"])
        log.info("selection settings chosen on DEV_SEED: %s", best)
        dg = dev_groups(base, parts, ms, n, n_val, dev[best]["settings"])
        hw = dev_hold_weights(dg, parts, ms, base, dev_edits)
        log.info("hold weights chosen on DEV_SEED: %s", hw["chosen"])
        vc = dev_variant_choice(dg, parts, ms, base, choice_edits, hw["chosen"])
        del dg
        loads.append(os.getloadavg()[0])
        res = {"quick": args.quick, "n": n, "n_val": n_val, "edits": n_edits, "folds": 5, "regimes": REGIMES,
               "dev_variants": dev, "chosen_variant": best, "hold_weights": hw, "ours_choice": vc, "groups": {}}
        for g, sampler in GROUPS.items():
            res["groups"][g] = run_group(g, sampler, REPORT_SEED, base, parts, ms, n, n_val, n_edits, dev[best]["settings"],
                                         hw["chosen"], vc["chosen"], args.rows)
            loads.append(os.getloadavg()[0])
    c1 = os.times()
    res["loadavg_1min"] = loads
    res["wall_seconds"] = time.perf_counter() - t0
    res["cpu_seconds"] = (c1.user - c0.user) + (c1.system - c0.system)
    write_json(OUT / "measure.json", res)
    write_text(OUT / "measure.md", md := markdown(res))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
