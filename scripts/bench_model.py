"""Benchmark of the part-based model against global PCA, clustered PCA (Tena 2011) and SPLOCS
(Neumann 2013): same heads, same error measures, several training-set sizes.

    nice python scripts/bench_model.py [--heads 200] [--sizes 16 40 160] [--scale 40 200 1000] [--quick]

Two synthetic data sets of ``--heads`` heads each (ICT identity modes; see ``pipeline.model.synth``).
A fixed 20% are the validation heads; the training set is the first n of the other heads for
every n in ``--sizes`` (nested, same validation set). Every method is measured on its own
reconstruction of the same heads with both measures of ``pipeline.model.evaluate``: per-part
D_GE (per-part rigid alignment, eq. 4.2-4.4) and whole-head error (one global rigid alignment).
Training errors use the first min(40, n) training heads. All methods run in this process.
Writes reports/bench/model.json and reports/bench/model.md.
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np

from pipeline.face.base_model import load_base
from pipeline.core.io import write_json, write_text
from pipeline.model import evaluate as ev
from pipeline.model.baselines import align_global
from pipeline.model.build import BuildParams, build_model
from pipeline.model.baseline_curves import baseline_curves, support_fraction
from pipeline.model.parts import load_parts
from pipeline.model.selection import EigenvectorSelector
from pipeline.model.synth import sample_heads, sample_part_mixed_heads

log = logging.getLogger("scan3dmm.model")
OUT = Path(__file__).resolve().parents[1] / "reports" / "bench"
LEVELS = (3.0, 2.0, 1.5, 1.0, 0.75)
BUDGET = 250                      # most eigenvectors any curve is followed to
BLEND_BUDGETS = (10, 20, 40, 60, 80, 120, 160, 250)
N_TRAIN_EVAL = 40


def split(n: int) -> np.ndarray:
    return np.arange(n) % 5 == 4


def summarize(ks, curve) -> dict:
    c = np.asarray(curve, float)
    i = int(np.nanargmin(c))
    return {**{f"{t}": ev.needed(ks, c, t) for t in LEVELS}, "floor": float(c[i]), "floor_k": int(ks[i])}


def evaluate_size(train_heads, val_heads, base, parts, seed) -> dict:
    n = len(train_heads)
    heads = np.concatenate([train_heads, val_heads])
    is_val = np.r_[np.zeros(n, bool), np.ones(len(val_heads), bool)]
    te = slice(0, min(N_TRAIN_EVAL, n))
    t0 = time.perf_counter()
    res = build_model(heads, is_val, parts, base.vertices, base.faces, BuildParams(threshold_mm=1.0, seed=seed))
    fit_ours = time.perf_counter() - t0
    pca = res.pca
    # the model stops at D_GE_all <= 1 mm; to find where each level is reached, the same seeded
    # selection is continued (identical choices up to the stop), plus two variants
    sels = {
        "ours": EigenvectorSelector(0.0, BUDGET, seed).fit(pca, res.train_aligned, res.val_aligned).selection_,
        "ours, selection on train only": EigenvectorSelector(0.0, BUDGET, seed).fit(pca, res.train_aligned, None).selection_,
        "ours, argmax selection": EigenvectorSelector(0.0, BUDGET, seed, deterministic=True).fit(
            pca, res.train_aligned, res.val_aligned).selection_,
    }
    assert sels["ours"].order[: len(res.selection.order)] == res.selection.order
    tab_val = ev.part_error_tables(pca, res.val_aligned)
    tab_tr = ev.part_error_tables(pca, [y[te] for y in res.train_aligned])
    curves = {}
    for name, s in sels.items():
        cv, ct = ev.selection_curves(tab_val, s.order, parts), ev.selection_curves(tab_tr, s.order, parts)
        curves[name] = {"k": cv["k"], "val": cv, "train": ct}
    order = sels["ours"].order
    budgets = [b for b in BLEND_BUDGETS if b < len(order)] + [len(order)]
    t = time.perf_counter()
    curves["ours blended"] = {"val": ev.blended_curves(res.model, pca, res.val_aligned, val_heads, order, budgets)}
    curves["ours blended"]["k"] = curves["ours blended"]["val"]["k"]
    blend_s = time.perf_counter() - t
    bl = baseline_curves(heads, is_val, base.vertices, base.faces, BUDGET, seed)
    A = align_global(heads, base.vertices.astype(float))
    for name, b in bl.items():
        m = b["model"]
        ks = ev.eval_grid(min(len(m.basis_), BUDGET))
        curves[name] = {"k": ks.tolist(), "val": ev.basis_curves(A[is_val], m.mean_, m.basis_, ks, parts),
                        "train": ev.basis_curves(A[~is_val][te], m.mean_, m.basis_, ks, parts)}
        log.info("size %d: %s evaluated at %d counts", n, name, len(ks))
    rows = []
    for name, c in curves.items():
        row = {"method": name, "eigenvectors available": int(c["k"][-1])}
        row["per_part_val"] = summarize(c["k"], c["val"]["D_GE"])
        if "train" in c:
            row["per_part_train"] = summarize(c["k"], c["train"]["D_GE"])
        if "whole_head" in c["val"]:
            row["whole_head_val"] = summarize(c["k"], c["val"]["whole_head"])
            if "train" in c:
                row["whole_head_train"] = summarize(c["k"], c["train"]["whole_head"])
        row["fit_seconds"] = round(bl[name]["fit_seconds"], 1) if name in bl else (
            round(fit_ours, 1) if name == "ours" else (round(blend_s, 1) if name == "ours blended" else None))
        rows.append(row)
    rng = np.random.default_rng(seed)
    rand = [res.model.generate(res.model.random_weights(rng)) for _ in range(10)]
    locality = {"ours": float(np.mean([support_fraction(_embed(res, d, k)) for d in range(parts.n_parts)
                                       for k in range(min(2, res.model.n_eigenvectors[d]))]))}
    for name, b in bl.items():
        rows_ = b["model"].components_ if name == "splocs" else b["model"].basis_
        locality[name] = float(np.mean([support_fraction(r) for r in rows_[:10]]))
    return {
        "n_train": n, "n_val": len(val_heads), "n_train_eval": te.stop,
        "model": {"eigenvectors": len(res.selection.order), "counts": dict(zip(parts.names, res.selection.counts.tolist())),
                  "stopped": res.selection.stopped, "seconds": {k: round(v, 2) for k, v in res.seconds.items()}},
        "selection_lengths": {k: len(s.order) for k, s in sels.items()},
        "rows": rows, "curves": curves,
        "blending": {"random_faces": {"n": 10, "iterations_max": int(max(r.iterations for r in rand)),
                                      "iterations_mean": float(np.mean([r.iterations for r in rand])),
                                      "converged": int(sum(r.converged for r in rand))},
                     "val_iterations_max": int(max(curves["ours blended"]["val"]["iterations_max"]))},
        "locality_support_fraction": locality,
    }


def _embed(res, d, k):
    full = np.zeros((len(res.model.base_vertices), 3))
    full[res.model.regions[d]] = res.model.eigenvectors[d][k].reshape(-1, 3)
    return full


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=200)
    ap.add_argument("--sizes", type=int, nargs="*", default=[16, 40, 160])
    ap.add_argument("--scale", type=int, nargs="*", default=[40, 200, 1000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="60 heads, sizes 16 40, scale 40 (smoke run)")
    ap.add_argument("--out", default=str(OUT), help="folder for model.json / model.md (default reports/bench)")
    args = ap.parse_args()
    out = Path(args.out)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("scan3dmm.model").setLevel(logging.INFO)
    if args.quick:
        args.heads, args.sizes, args.scale = 60, [16, 40], [40]
    load = [os.getloadavg()[0]]
    base = load_base()
    parts = load_parts(n_vertices=base.n_vertices)
    is_val = split(args.heads)
    datasets = {
        "ict_global": ("ICT identity modes (100, N(0,1)) + random rigid pose <= 8 deg / 8 mm",
                       sample_heads(args.heads, seed=args.seed)),
        "part_mixed": ("ICT identities mixed per facial feature (independent N(0,1) weights for eyes, nose, "
                       "mouth, ears, rest; Gaussian geodesic blend 20 mm, not the model's parts) + pose",
                       sample_part_mixed_heads(args.heads, seed=args.seed + 1)),
    }
    result = {"data": {"heads": args.heads, "val": int(is_val.sum()), "sizes": args.sizes, "seed": args.seed,
                       "levels": list(LEVELS), "n_train_eval": N_TRAIN_EVAL}, "datasets": {}}
    for key, (desc, heads) in datasets.items():
        pool, val = heads[~is_val], heads[is_val]
        runs = []
        for n in args.sizes:
            if n > len(pool):
                raise SystemExit(f"--sizes {n} exceeds the {len(pool)} training heads of --heads {args.heads}")
            log.info("dataset %s, %d training heads", key, n)
            runs.append(evaluate_size(pool[:n], val, base, parts, args.seed))
            load.append(os.getloadavg()[0])
        result["datasets"][key] = {"source": desc, "sizes": runs}
    scale = []
    for n in args.scale:   # our build only (align + PCA + selection + blended mean; loading excluded)
        H = sample_heads(n, seed=args.seed + n)
        t = time.perf_counter()
        r = build_model(H, split(n), parts, base.vertices, base.faces, BuildParams(threshold_mm=1.0, seed=args.seed))
        s = time.perf_counter() - t
        scale.append({"heads": n, "seconds": round(s, 1), **{k: round(v, 1) for k, v in r.seconds.items()},
                      "eigenvectors": int(len(r.selection.order)), "final D_GE_all": r.selection.history[-1]["D_GE_all"],
                      "load": round(os.getloadavg()[0], 2)})
        log.info("scale %d heads: %.1f s", n, s)
        del H, r
    load.append(os.getloadavg()[0])
    result["scale"] = scale
    result["load_average_1min"] = {"min": round(min(load), 2), "max": round(max(load), 2)}
    result["targets"] = targets(result)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "model.json", result)
    write_text(out / "model.md", markdown(result))
    print((out / "model.md").read_text())


def _row(run, method):
    return next(r for r in run["rows"] if r["method"] == method)


def targets(r) -> dict:
    """Ours / global PCA, eigenvectors to each validation level (per-part measure), per size."""
    out = {}
    for key, ds in r["datasets"].items():
        for run in ds["sizes"]:
            o, g = _row(run, "ours")["per_part_val"], _row(run, "global_pca")["per_part_val"]
            out[f"{key} n={run['n_train']}"] = {
                f"{t} mm": ("ours only" if o[f"{t}"] and not g[f"{t}"] else
                            "global only" if g[f"{t}"] and not o[f"{t}"] else
                            None if not o[f"{t}"] else round(o[f"{t}"] / g[f"{t}"], 2)) for t in LEVELS}
    out["blend_max_iterations"] = max(max(run["blending"]["random_faces"]["iterations_max"],
                                          run["blending"]["val_iterations_max"])
                                      for ds in r["datasets"].values() for run in ds["sizes"])
    out["seconds_1000_heads"] = next((s["seconds"] for s in r["scale"] if s["heads"] == 1000), None)
    return out


def _f(v):
    if v is None:
        return "-"
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def _table(ds, measure, L):
    L.append("| n train | method | " + " | ".join(f"{t} mm" for t in LEVELS) + " | floor mm (at k) |")
    L.append("|---" * (len(LEVELS) + 3) + "|")
    for run in ds["sizes"]:
        for row in run["rows"]:
            s = row.get(measure)
            if s is None:
                continue
            L.append(f"| {run['n_train']} | {row['method']} | " + " | ".join(_f(s[f'{t}']) for t in LEVELS) +
                     f" | {s['floor']:.2f} ({s['floor_k']}) |")
    L.append("")


def markdown(r) -> str:
    d = r["data"]
    L = ["# Model benchmark", "",
         f"{d['heads']} synthetic heads per data set; {d['val']} fixed validation heads; training sets of "
         f"{', '.join(map(str, d['sizes']))} heads (nested). Seed {d['seed']}. Load average (1 min) during the run "
         f"{r['load_average_1min']['min']}-{r['load_average_1min']['max']} on 2 shared cores.", "",
         "Every method is measured on its own reconstruction of the same heads (`pipeline/model/evaluate.py`):",
         "* **per-part D_GE** (Tables A): each part of the reconstruction rigidly aligned onto the true head's part; "
         "D_GE = (median D_GE_all + mean over parts of median D_GE_part) / 2 (eq. 4.2-4.4).",
         "* **whole-head error** (Tables B): one rigid alignment for the whole head; median over heads of the mean "
         "vertex distance.", "",
         "Cells: eigenvectors needed to reach the validation error ('-' = never); floor = lowest validation error "
         "over all eigenvectors the method has (k where reached). 'ours' = the thesis's seeded PDF selection "
         "(train+val medians) continued past the model's 1 mm stop; 'selection on train only' = the same without "
         "validation heads in the selection (no leakage); 'argmax' = the ablation without sampling; 'ours blended' = "
         "Laplacian-blended heads at k = " + ", ".join(map(str, BLEND_BUDGETS)) + " (so its counts are rounded up "
         "to that grid). Baselines are evaluated at every k up to 100, then every 2nd to 200, every 5th beyond. "
         "Global PCA has at most n-1 eigenvectors, each of our five parts too.", ""]
    for key, ds in r["datasets"].items():
        L += [f"## {key}: {ds['source']}", "", "### A. per-part D_GE, validation", ""]
        _table(ds, "per_part_val", L)
        L += ["### B. whole-head error (global alignment), validation", ""]
        _table(ds, "whole_head_val", L)
        L += ["Training error floors (first min(40, n) training heads, per-part D_GE / whole-head): " +
              "; ".join(f"n={run['n_train']}: " + ", ".join(
                  f"{row['method']} {row['per_part_train']['floor']:.2f}" +
                  (f"/{row['whole_head_train']['floor']:.2f}" if 'whole_head_train' in row else "")
                  for row in run["rows"] if "per_part_train" in row) for run in ds["sizes"]), ""]
        for run in ds["sizes"]:
            m, b = run["model"], run["blending"]
            L.append(f"* n={run['n_train']}: model stops at {m['eigenvectors']} eigenvectors {m['counts']} "
                     f"({m['stopped']}); blending iterations max {max(b['random_faces']['iterations_max'], b['val_iterations_max'])} "
                     f"(10 random faces: mean {b['random_faces']['iterations_mean']:.1f}, converged "
                     f"{b['random_faces']['converged']}/10); mode support (share of vertices with 90% of a mode's energy): " +
                     ", ".join(f"{k} {100 * v:.0f}%" for k, v in run["locality_support_fraction"].items()))
        L.append("")
    L += ["## Ours / global PCA: eigenvectors to reach the validation per-part D_GE (< 1: ours needs fewer)", "",
          "| data, n train | " + " | ".join(f"{t} mm" for t in LEVELS) + " |", "|---" * (len(LEVELS) + 1) + "|"]
    for k, v in r["targets"].items():
        if isinstance(v, dict):
            L.append(f"| {k} | " + " | ".join(_f(v[f'{t} mm']) for t in LEVELS) + " |")
    L += ["", f"Blending: max iterations over all blends {r['targets']['blend_max_iterations']} (target <= 6).", "",
          "## Build time of ours (ict_global heads; align + PCA + selection + blended mean; 2 shared cores, nice)", "",
          "| heads | total s | align | pca | selection | eigenvectors | final D_GE_all mm | load |",
          "|---|---|---|---|---|---|---|---|"]
    for s in r["scale"]:
        L.append(f"| {s['heads']} | {s['seconds']} | {s['align']} | {s['pca']} | {s['selection']} | "
                 f"{s['eigenvectors']} | {s['final D_GE_all']:.3f} | {s['load']} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
