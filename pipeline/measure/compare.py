"""Random edits on held-out heads, every method with the same binding code and solver (thesis
Fig. 4.17; movement maps Figs. 4.11-4.14): ours (local, global, each with and without
correlation propagation) against global PCA, SPLOCS and clustered PCA.

One edit (``edit_plan``): a held-out head (projected onto the method's space, |w| <= 3), one
selected measurement drawn at random, or three of one part, each changed by a random amount of
its training standard deviation: +-[0.25, 1.5] (Fig. 4.17's edits) or +-[1.5, 3.5] (large:
the plausibility bound |w| <= 3 binds). Per edit: prescribed and achieved change and their
error, the error of the whole prescribed measurement vector (request + held values), the
largest drift of the held measurements (the selected ones not asked for, not propagated, not
an index of a requested one; in units of their training std), max |w|, mean vertex movement
inside the requested measurements' part cores and outside every edited part's region and
transition rings (face vertices; the thesis's parts for every method, so "local" means the
same thing everywhere), and the time of the edit. ``ranking``: per regime, whether ours has the
lowest error among its variants with equal or lower off-part movement than each baseline.
"""
from __future__ import annotations

import logging
import time

import numpy as np

log = logging.getLogger("scan3dmm.measure")
N_STEPS = 3      # the achieved error is also kept after each of the first solver steps


def baseline_spaces(heads_train: np.ndarray, base_vertices, faces, n_coefficients: int, seed: int = 0,
                    methods=("global_pca", "clustered_pca", "splocs")) -> dict:
    """The model stage's baselines (``pipeline.model.baseline_curves.baseline_curves``: fitted on the
    training heads after a global rigid alignment) as coefficient spaces with ``n_coefficients``
    components each (fewer when the training set is smaller)."""
    from ..model.baselines import ClusteredPCA, GlobalPCA, SPLOCS, align_global
    from .subspace import GlobalPCASubspace, LinearBasisSubspace

    out = {}
    A = align_global(heads_train, np.asarray(base_vertices, float))
    for name in methods:
        t = time.perf_counter()
        if name == "global_pca":
            out["global PCA"] = GlobalPCASubspace(base_vertices, faces, n_coefficients).fit(heads_train)
        elif name == "clustered_pca":
            m = ClusteredPCA(base_vertices, faces, seed=seed).fit(A)
            out["clustered PCA"] = LinearBasisSubspace("clustered PCA", m.mean_, m.basis_[:n_coefficients],
                                                       base_vertices, faces).fit(heads_train)
        elif name == "splocs":
            m = SPLOCS(base_vertices, faces, n_components=int(min(n_coefficients, len(A) - 1))).fit(A)
            out["SPLOCS"] = LinearBasisSubspace("SPLOCS", m.mean_, m.components_, base_vertices, faces).fit(heads_train)
        else:
            raise ValueError(f"unknown baseline {name!r}")
        log.info("compare: baseline %s fitted in %.1f s", name, time.perf_counter() - t)
    return out


def _outside_mask(parts, edited: list[str]) -> np.ndarray:
    """Vertices outside every edited part's region (core + transition rings)."""
    inside = np.zeros(len(parts.label), bool)
    for p in edited:
        inside |= np.asarray(parts.region[list(parts.names).index(p)], bool)
    return ~inside


def _pieces(label: np.ndarray, faces) -> np.ndarray:
    """(N,) id of each vertex's piece: a connected component of its core part (each eye, each
    ear, the nose, the mouth, the mask's pieces)."""
    from ..geometry.topology import components, vertex_adjacency

    adj = vertex_adjacency(np.asarray(faces), len(label))
    out = np.full(len(label), -1)
    for q in np.unique(label):
        c = components(adj, label == q)
        out[label == q] = out.max() + 1 + c[label == q]
    return out


def _shape_change(D: np.ndarray, label: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """Per outside vertex, |displacement - mean displacement of the outside vertices of its
    piece| (``label``: piece ids, ``_pieces``), mm: the movement that is not the piece riding
    along (a translation), e.g. the eyes carried apart by a wider facial mask."""
    out = np.zeros(int(outside.sum()))
    lab = label[outside]
    Do = D[outside]
    for q in np.unique(lab):
        sel = lab == q
        out[sel] = np.linalg.norm(Do[sel] - Do[sel].mean(axis=0), axis=1)
    return out


#: The random edits' regimes (name: (measurements asked for at once, |change| range in training
#: std)). "single" is the thesis's Fig. 4.17 edit: every method meets it to the solver's stop, so
#: it cannot rank them; the others are the edits where a method may not: a large change (the
#: plausibility bound |w| <= max_sigma binds), three measurements of one part at once (they
#: compete for the part's coefficients and with its held measurements), and both.
REGIMES = {"single": (1, 0.25, 1.5), "single, large": (1, 1.5, 3.5),
           "three of one part": (3, 0.25, 1.5), "three of one part, large": (3, 1.5, 3.5)}


def edit_plan(ms, names: list[str], n_starts: int, n_edits: int, seed: int = 0, regimes: dict | None = None) -> list:
    """The random edits, the same for every method: [(regime, head, [(j, change in std), ...])].
    Regimes in turn (``REGIMES``); a multi-measurement edit takes a random selected measurement
    and up to two more selected ones sharing a part with it (not an index of another: asking
    for an index and its terms at once over-determines it)."""
    regimes = REGIMES if regimes is None else regimes
    rng = np.random.default_rng(seed)
    J = [ms.index(n) for n in names]
    M = ms.measurements
    keys = list(regimes)
    linked = (lambda a, b: a in M[b].of or b in M[a].of)       # noqa: E731
    plan = []
    for i in range(n_edits):
        reg = keys[i % len(keys)]
        k, lo, hi = regimes[reg]
        h = int(rng.integers(n_starts))
        first = J[int(rng.integers(len(J)))]
        pick = [first]
        pool = [j for j in J if j != first and set(M[j].parts) & set(M[first].parts)]
        rng.shuffle(pool)
        for j in pool:
            if len(pick) >= k:
                break
            if not any(linked(j, q) for q in pick):
                pick.append(j)
        plan.append((reg, h, [(j, float(rng.choice([-1, 1]) * rng.uniform(lo, hi))) for j in pick]))
    return plan


def random_edits(methods: dict, ms, starts: np.ndarray, names: list[str], parts, face_mask: np.ndarray,
                 n_edits: int = 1000, seed: int = 0, progress_every: int = 100, regimes: dict | None = None) -> dict:
    """``methods``: {label: FaceEditor}. Every method gets the same edits (``edit_plan``: regime,
    head, measurements and their changes in std). Returns {label: [per-edit dict]}.

    Per edit: ``error`` / ``error_std`` the largest |achieved - prescribed| change over the
    requested measurements (mm or deg / in training std); ``joint_error_std`` the RMS over the
    selected measurements of |achieved - prescribed| / std, where prescribed is the request for
    the requested ones, Cor_jk df_k for the propagated ones (eq. 4.11, correlated editors) and the
    start value for the rest (held): the thesis's edit prescribes the whole measurement vector
    (the changed values and the kept ones), so this is the achieved error of the whole request;
    ``drift_held_std`` the largest change of a held one; ``max_abs_w`` and ``at_bound`` (a
    coefficient the edit moved ended at the plausibility bound); movement inside the requested measurements' part
    cores and outside every edited part's region and rings."""
    plan = edit_plan(ms, names, len(starts), n_edits, seed, regimes)
    face = np.asarray(face_mask, bool)
    label = np.asarray(parts.label)
    pieces = _pieces(label, next(iter(methods.values())).space.faces)
    pnames = list(parts.names)
    sel = [ms.index(n) for n in names]
    out, cache = {}, {}
    used = sorted({h for _, h, _ in plan})
    for mname, ed in methods.items():
        sp = ed.space
        if id(sp) not in cache:        # the start heads, projected once per space (ours: four editors, one space)
            W = np.clip(sp.coefficients(starts), -ed.max_sigma, ed.max_sigma)
            cache[id(sp)] = (W, {h: sp.generate(W[h]) for h in used})
        W0, V0s = cache[id(sp)]
        rows = []
        for i, (reg, h, req) in enumerate(plan):
            before = ms.evaluate(V0s[h])
            S = [j for j, _ in req]
            delta = np.array([z * float(ed.scale[j]) for j, z in req])
            r = ed.edit(W0[h], {ms.names[j]: before[j] + d for j, d in zip(S, delta)}, start_vertices=V0s[h],
                        diagnose=True)
            se = list(r.step_errors) + [r.step_errors[-1]] * N_STEPS     # error before / after each step
            own = sorted({p for j in S for p in ms.measurements[j].parts})
            prop = {ms.index(q): tq for q, tq in r.propagated.items()}
            skip = set(S) | set(prop)
            held = [k for k in ed.hold if k not in skip and not ed._linked(k, list(skip))]
            # the whole prescribed vector over the selected measurements (not an index of a requested one)
            presc = {**{k: before[k] for k in sel if not ed._linked(k, S)}, **prop,
                     **{j: before[j] + d for j, d in zip(S, delta)}}
            jk = np.array(list(presc), int)
            jerr = (r.after[jk] - np.array(list(presc.values()))) / ed.scale[jk]
            achieved = r.after[S] - r.before[S]
            err = np.abs(achieved - delta)
            D = r.vertices - r.start
            disp = np.linalg.norm(D, axis=1)
            inside = np.isin(label, [pnames.index(p) for p in own]) & face
            outside = _outside_mask(parts, own) & face
            shape = _shape_change(D, pieces, outside)
            rows.append({"regime": reg, "head": h, "measurement": "+".join(ms.names[j] for j in S),
                         "n_requested": len(S), "prescribed": float(delta[0]), "achieved": float(achieved[0]),
                         "prescribed_std": float(np.abs(delta / ed.scale[S]).max()),
                         "error": float(err.max()), "error_std": float((err / ed.scale[S]).max()),
                         "joint_error_std": float(np.sqrt(np.mean(jerr ** 2))),
                         "drift_held_std": float(np.max(np.abs(r.after[held] - r.before[held]) / ed.scale[held]))
                         if held else 0.0,
                         "max_abs_w": float(np.abs(r.weights).max()),
                         "free_coefficients": int(len(sp.columns(list(r.parts))) if sp.kind == "part-based"
                                                  else sp.n_coefficients),
                         "at_bound": bool(np.any((np.abs(r.weights) >= ed.max_sigma - 1e-6)
                                                 & (np.abs(r.weights - W0[h]) > 1e-9))),
                         "inside_mm": float(disp[inside].mean()) if inside.any() else 0.0,
                         "outside_mm": float(disp[outside].mean()) if outside.any() else 0.0,
                         "outside_shape_mm": float(shape.mean()) if outside.any() else 0.0,
                         "propagated_std": float(np.median([abs(r.after[q] - tq) / ed.scale[q] for q, tq in prop.items()]))
                         if prop else 0.0,
                         "mask_edit": "facial_mask" in own, "binding_error": r.binding_error,
                         "binding_error_std": r.binding_error / float(np.min(ed.scale[S])),
                         **{f"error_step{k}": se[k] for k in range(N_STEPS + 1)},
                         "steps": len(r.step_errors) - 1, "seconds": r.seconds, "converged": bool(r.converged)})
            if progress_every and (i + 1) % progress_every == 0:
                log.info("compare: %s %d/%d edits", mname, i + 1, n_edits)
        out[mname] = rows
    return out


def _stats(rows: list[dict]) -> dict:
    g = {k: np.array([r[k] for r in rows], float) for k in rows[0] if k not in ("measurement", "regime")}
    inside = np.maximum(g["inside_mm"], 1e-12)
    ratio, mask = g["outside_mm"] / inside, g["mask_edit"] > 0
    med = (lambda x: float(np.median(x)) if len(x) else float("nan"))     # noqa: E731
    return {"median_outside_over_inside_small_parts": med(ratio[~mask]), "edits_small_parts": int((~mask).sum()),
            "median_outside_over_inside_mask": med(ratio[mask]),
            "median_outside_shape_over_inside_mask": med((g["outside_shape_mm"] / inside)[mask]),
            "median_binding_error": float(np.median(g["binding_error"])),
            "median_binding_error_std": float(np.median(g["binding_error_std"])),
            "edits": len(rows), "median_error": float(np.median(g["error"])), "p95_error": float(np.percentile(g["error"], 95)),
            "median_error_std": float(np.median(g["error_std"])), "p95_error_std": float(np.percentile(g["error_std"], 95)),
            "mean_error_std": float(np.mean(g["error_std"])),
            "within_0.1": float((g["error"] <= 0.1).mean()), "within_0.1_std": float((g["error_std"] <= 0.1).mean()),
            "median_joint_error_std": float(np.median(g["joint_error_std"])),
            "mean_joint_error_std": float(np.mean(g["joint_error_std"])),
            "p95_joint_error_std": float(np.percentile(g["joint_error_std"], 95)),
            "median_drift_held_std": float(np.median(g["drift_held_std"])),
            "share_at_bound": float(np.mean(g["at_bound"])),
            "mean_free_coefficients": float(np.mean(g["free_coefficients"])) if "free_coefficients" in g else float("nan"), "median_max_abs_w": float(np.median(g["max_abs_w"])),
            "median_inside_mm": float(np.median(g["inside_mm"])), "median_outside_mm": float(np.median(g["outside_mm"])),
            "median_outside_over_inside": float(np.median(ratio)), "mean_outside_over_inside": float(np.mean(ratio)),
            "median_seconds": float(np.median(g["seconds"])), "p95_seconds": float(np.percentile(g["seconds"], 95)),
            **{f"median_error_step{k}": float(np.median(g[f"error_step{k}"])) for k in range(N_STEPS + 1)
               if f"error_step{k}" in g},
            **{f"p95_error_step{k}": float(np.percentile(g[f"error_step{k}"], 95)) for k in range(N_STEPS + 1)
               if f"error_step{k}" in g},
            "mean_steps": float(np.mean(g["steps"])) if "steps" in g else float("nan")}


def summarise(rows: list[dict]) -> dict:
    """Medians (p95s, shares) over one method's edits, and the same per regime (``by_regime``)."""
    if not rows:
        return {}
    regs = list(dict.fromkeys(r.get("regime", "single") for r in rows))
    return {**_stats(rows), "by_regime": {q: _stats([r for r in rows if r.get("regime", "single") == q]) for q in regs}}


#: What ranks the methods (per regime): the achieved error of the request and of the whole
#: prescribed vector (request + held), both in std (so mm, deg and % edits pool), as means over
#: the edits (the misses of the large edits are the tail a median hides), and the off-part movement.
RANK_KEYS = ("mean_error_std", "mean_joint_error_std")
#: The benchmark's control (``editors_for(control=True)``): our space, binding and solver with every
#: part's coefficients free (``FaceEditor(mode="all")``): not a variant of ours (it is not local)
#: nor a baseline; it tells a loss of the restriction to the edited parts from a loss of the model.
CONTROL = "control: ours, every part free"
OFF_KEY = "median_outside_over_inside_small_parts"


def ranking(summary: dict, tol: float = 0.005, tie: float = 1e-3, ours: list | None = None) -> dict:
    """The target's test, per regime and error measure: against each baseline B (the methods not
    named "ours ..."), the lowest error among our variants whose off-part movement (``OFF_KEY``)
    is equal or lower than B's (within ``tol``): "lower", "tie" (within ``tie`` std: the solver
    stops at 1e-3 mm, ~5e-4 std) or "higher". {regime: {key: {baseline: {"verdict", "ours":
    (variant, x), "baseline": x, "off": (ours', B's)}}, "met": bool, "strict": bool}}; ``met``
    when no verdict of the regime is "higher" (ties allowed), ``strict`` when all are "lower".
    ``ours``: the variants that may answer (default every "ours ..." method)."""
    ours = [k for k in summary if k.startswith("ours")] if ours is None else list(ours)
    others = [k for k in summary if not k.startswith(("ours", CONTROL))]
    out = {}
    for q in summary[ours[0]]["by_regime"]:
        R = {k: summary[k]["by_regime"][q] for k in summary}
        out[q] = {}
        for key in RANK_KEYS:
            out[q][key] = {}
            for b in others:
                # no small-part edit in the regime (few edits): no off-part figure, every variant answers
                cand = (list(ours) if np.isnan(R[b][OFF_KEY]) else
                        [o for o in ours if np.isnan(R[o][OFF_KEY]) or R[o][OFF_KEY] <= R[b][OFF_KEY] + tol])
                best = min(cand, key=lambda o: R[o][key]) if cand else None
                x, y = (R[best][key] if best else float("nan")), R[b][key]
                verdict = ("no ours variant moves as little" if best is None else
                           "lower" if x < y - tie else "tie" if x <= y + tie else "higher")
                out[q][key][b] = {"verdict": verdict, "ours": [best, x], "baseline": y,
                                  "off": [R[best][OFF_KEY] if best else float("nan"), R[b][OFF_KEY]]}
        vs = [v["verdict"] for key in RANK_KEYS for v in out[q][key].values()]
        out[q]["met"] = all(v in ("lower", "tie") for v in vs)
        out[q]["strict"] = all(v == "lower" for v in vs)
    return out


def choose_variant(summaries: dict, ours: list | None = None, tol: float = 0.005, tie: float = 1e-3) -> dict:
    """Which one of our variants stands for "ours" in each regime, chosen on DEV_SEED groups
    (``summaries``: {group: {method: summarise(...)}}) and then frozen for the report groups, so
    the target's test there (``frozen_ranking``) makes no choice on the report data. Per regime,
    the variant whose own verdicts (``ranking(summary, ours=[variant])``: its error against each
    baseline's, when it moves off-part no more than the baseline) are "lower" or "tie" in the most
    comparisons over the dev groups, baselines and both error measures; ties broken by the lowest
    sum over the dev groups of mean request + whole-vector error (std). Returns {regime:
    {"chosen": variant, "wins": {variant: n}, "score": {variant: x}, "comparisons": n}}."""
    first = next(iter(summaries.values()))
    ours = [k for k in first if k.startswith("ours")] if ours is None else list(ours)
    rk = {g: {v: ranking(s, tol, tie, ours=[v]) for v in ours} for g, s in summaries.items()}
    out = {}
    for q in first[ours[0]]["by_regime"]:
        wins = {v: sum(x["verdict"] in ("lower", "tie") for g in rk for key in RANK_KEYS
                       for x in rk[g][v][q][key].values()) for v in ours}
        score = {v: float(sum(s[v]["by_regime"][q][key] for s in summaries.values() for key in RANK_KEYS))
                 for v in ours}
        n = sum(len(rk[g][ours[0]][q][key]) for g in rk for key in RANK_KEYS)
        out[q] = {"chosen": min(ours, key=lambda v: (-wins[v], score[v])), "wins": wins, "score": score,
                  "comparisons": n}
    return out


def frozen_ranking(summary: dict, chosen: dict, tol: float = 0.005, tie: float = 1e-3) -> dict:
    """The target's test with "ours" fixed per regime beforehand (``chosen``: {regime: variant},
    e.g. ``choose_variant`` on DEV_SEED): ``ranking`` with that one variant as ours, regime by
    regime. A variant that moves off-part more than a baseline (beyond ``tol``) is not compared
    with it: verdict "moves more" (not met), with the variant's error and off-part movement."""
    out = {}
    for q, v in chosen.items():
        R = ranking(summary, tol, tie, ours=[v])[q]
        x = summary[v]["by_regime"][q]
        for key in RANK_KEYS:
            for b, e in R[key].items():
                if e["ours"][0] is None:
                    e.update(verdict="moves more", ours=[v, x[key]], off=[x[OFF_KEY], e["off"][1]])
        out[q] = R
    return out


def comparison_figure(results: dict):
    """Matplotlib figure (two rows): per regime the mean request error and whole-vector error
    per method (log bars), the error against the off-part movement per method and regime (the
    ranking's plane: lower left is better), prescribed vs achieved change of the large single
    edits, the share of edits ending at the plausibility bound per regime, and the held drift /
    outside-over-inside / time distributions (box plots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(results)
    regs = list(dict.fromkeys(r.get("regime", "single") for r in results[labels[0]]))
    by = {lab: {q: [r for r in results[lab] if r.get("regime", "single") == q] for q in regs} for lab in labels}
    fig, axes = plt.subplots(2, 4, figsize=(24, 9))
    x = np.arange(len(regs))
    wd = 0.8 / len(labels)
    for col, key, title in ((0, "error_std", "mean request error |achieved - prescribed| (std, log)"),
                            (1, "joint_error_std", "mean whole-vector error, request + held (RMS std, log)")):
        ax = axes[0, col]
        for i, lab in enumerate(labels):
            ax.bar(x + i * wd, [max(float(np.mean([r[key] for r in by[lab][q]])), 1e-6) for q in regs], wd, label=lab)
        ax.set_yscale("log")
        ax.set_xticks(x + 0.4 - wd / 2, regs, fontsize=7)
        ax.set_title(title, fontsize=8)
    axes[0, 0].legend(fontsize=6)
    ax = axes[0, 2]
    marks = "osD^v<>p"
    for i, lab in enumerate(labels):
        for qi, q in enumerate(regs):
            rs = [r for r in by[lab][q] if not r["mask_edit"]]
            if not rs:
                continue
            off = float(np.median([r["outside_mm"] / max(r["inside_mm"], 1e-12) for r in rs]))
            e = float(np.mean([r["joint_error_std"] for r in by[lab][q]]))
            ax.scatter(off, e, color=f"C{i}", marker=marks[qi % len(marks)], s=40, label=lab if qi == 0 else None)
    ax.set_xlabel("outside / inside movement, edits of eye/nose/mouth/ear measurements (median)")
    ax.set_ylabel("mean whole-vector error (std)")
    ax.set_title("error against off-part movement (markers: " + ", ".join(
        f"{marks[qi % len(marks)]} {q}" for qi, q in enumerate(regs)) + ")", fontsize=7)
    ax = axes[0, 3]
    big = regs[1] if len(regs) > 1 else regs[0]
    for i, lab in enumerate(labels):
        rs = by[lab][big]
        ax.scatter([r["prescribed_std"] * np.sign(r["prescribed"]) for r in rs],
                   [r["achieved"] / max(abs(r["prescribed"]), 1e-12) * r["prescribed_std"] for r in rs],
                   s=5, alpha=0.5, color=f"C{i}")
    ax.plot([-3.5, 3.5], [-3.5, 3.5], color="#999", lw=1)
    ax.set_xlabel("prescribed change (std)")
    ax.set_ylabel("achieved change (std)")
    ax.set_title(f"prescribed vs achieved, '{big}' edits", fontsize=8)
    ax = axes[1, 2]
    for i, lab in enumerate(labels):
        ax.bar(x + i * wd, [100 * float(np.mean([r["at_bound"] for r in by[lab][q]])) for q in regs], wd, label=lab)
    ax.set_xticks(x + 0.4 - wd / 2, regs, fontsize=7)
    ax.set_title("edits where a moved coefficient ended at the bound |w| = 3 (%)", fontsize=8)
    for ax, key, title in zip(axes[1, [0, 1, 3]], ("drift_held_std", "ratio", "seconds"),
                              ("largest drift of a held measurement (std)", "outside / inside movement (all edits)",
                               "seconds per edit (log)")):
        data = [[(r["outside_mm"] / max(r["inside_mm"], 1e-12)) if key == "ratio" else
                 max(r[key], 1e-7) if key == "seconds" else r[key] for r in results[lab]] for lab in labels]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=60, fontsize=6)
        ax.set_title(title, fontsize=8)
        if key == "seconds":
            ax.set_yscale("log")
    fig.tight_layout()
    return fig


def editors_for(ours_space, res, ms, base, train: np.ndarray, baselines: dict, corr: bool = True,
                hold_weight: dict | None = None, control: bool = False) -> dict:
    """{label: FaceEditor} for the comparison: ours local / global (each with and without
    correlation propagation) on ``res`` (a ``BindingResult``), and every baseline space with its
    own binding (same ridge code, all its coefficients) and the same held set (ours' selection).
    ``hold_weight``: {label: lambda} per method (the editor's default 3 otherwise). ``control``:
    also ``CONTROL`` (ours with every part free, uncorrelated)."""
    from .binding import MeasurementBinding
    from .edit import FaceEditor

    hold = res.selection["selected"]
    hw = (lambda k: {"hold_weight": hold_weight[k]} if hold_weight and k in hold_weight else {})   # noqa: E731
    eds = {}
    for mode in ("local", "global"):
        eds[f"ours {mode}"] = FaceEditor(ours_space, ms, res.binding, hold=hold, mode=mode, **hw(f"ours {mode}"))
        if corr:
            k = f"ours {mode} + correlation"
            eds[k] = FaceEditor(ours_space, ms, res.binding, hold=hold, mode=mode, correlate=True, **hw(k))
    if control:
        eds[CONTROL] = FaceEditor(ours_space, ms, res.binding, hold=hold, mode="all", **hw(CONTROL))
    for name, sp in baselines.items():
        W = sp.coefficients(train)
        b = MeasurementBinding().fit(W, res.M_train, [sp.columns()] * len(ms), sp.std)
        eds[name] = FaceEditor(sp, ms, b, hold=hold, **hw(name))
    return eds
