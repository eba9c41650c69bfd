"""Random edits on held-out heads, every method with the same binding code and solver (thesis
Fig. 4.17; movement maps Figs. 4.11-4.14): ours (local, global, each with and without
correlation propagation) against global PCA, SPLOCS and clustered PCA.

One edit: a held-out head (projected onto the method's space, |w| <= 3), one selected
measurement j drawn at random, a change drawn uniformly in +-[0.25, 1.5] training standard
deviations of j. Per edit: prescribed and achieved change, their error, the largest drift of
the held measurements (the selected ones not asked for, not propagated, not an index of j;
in units of their training std), mean vertex movement inside the measurement's part cores and
outside every edited part's region and transition rings (face vertices; the thesis's parts for
every method, so "local" means the same thing everywhere), and the time of the edit.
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


def random_edits(methods: dict, ms, starts: np.ndarray, names: list[str], parts, face_mask: np.ndarray,
                 n_edits: int = 1000, seed: int = 0, progress_every: int = 100) -> dict:
    """``methods``: {label: FaceEditor}. Every method gets the same edits (head, measurement,
    change in std). Returns {label: [per-edit dict]}."""
    rng = np.random.default_rng(seed)
    J = [ms.index(n) for n in names]
    plan = [(int(rng.integers(len(starts))), J[int(rng.integers(len(J)))],
             float(rng.choice([-1, 1]) * rng.uniform(0.25, 1.5))) for _ in range(n_edits)]
    face = np.asarray(face_mask, bool)
    label = np.asarray(parts.label)
    pieces = _pieces(label, next(iter(methods.values())).space.faces)
    pnames = list(parts.names)
    out, cache = {}, {}
    used = sorted({h for h, _, _ in plan})
    for mname, ed in methods.items():
        sp = ed.space
        if id(sp) not in cache:        # the start heads, projected once per space (ours: four editors, one space)
            W = np.clip(sp.coefficients(starts), -3, 3)
            cache[id(sp)] = (W, {h: sp.generate(W[h]) for h in used})
        W0, V0s = cache[id(sp)]
        rows = []
        for i, (h, j, z) in enumerate(plan):
            before = ms.evaluate(V0s[h])
            delta = z * float(ed.scale[j])
            r = ed.edit(W0[h], {ms.names[j]: before[j] + delta}, start_vertices=V0s[h], diagnose=True)
            se = list(r.step_errors) + [r.step_errors[-1]] * N_STEPS     # error before / after each step
            own = list(ms.measurements[j].parts)
            skip = {j} | {ms.index(n) for n in r.propagated}
            held = [k for k in ed.hold if k not in skip and not ed._linked(k, list(skip))]
            D = r.vertices - r.start
            disp = np.linalg.norm(D, axis=1)
            inside = np.isin(label, [pnames.index(p) for p in own]) & face
            outside = _outside_mask(parts, own) & face
            shape = _shape_change(D, pieces, outside)
            rows.append({"head": h, "measurement": ms.names[j], "prescribed": delta,
                         "achieved": float(r.after[j] - r.before[j]),
                         "error": abs(float(r.after[j] - r.before[j]) - delta),
                         "error_std": abs(float(r.after[j] - r.before[j]) - delta) / float(ed.scale[j]),
                         "drift_held_std": float(np.max(np.abs(r.after[held] - r.before[held]) / ed.scale[held]))
                         if held else 0.0,
                         "inside_mm": float(disp[inside].mean()) if inside.any() else 0.0,
                         "outside_mm": float(disp[outside].mean()) if outside.any() else 0.0,
                         "outside_shape_mm": float(shape.mean()) if outside.any() else 0.0,
                         "propagated_std": float(np.median([abs(r.after[ms.index(q)] - tq) / ed.scale[ms.index(q)]
                                                            for q, tq in r.propagated.items()])) if r.propagated else 0.0,
                         "mask_edit": "facial_mask" in own, "binding_error": r.binding_error,
                         "binding_error_std": r.binding_error / float(ed.scale[j]),
                         **{f"error_step{k}": se[k] for k in range(N_STEPS + 1)},
                         "steps": len(r.step_errors) - 1, "seconds": r.seconds, "converged": bool(r.converged)})
            if progress_every and (i + 1) % progress_every == 0:
                log.info("compare: %s %d/%d edits", mname, i + 1, n_edits)
        out[mname] = rows
    return out


def summarise(rows: list[dict]) -> dict:
    """Medians (and the share of edits within 0.1) over one method's edits."""
    g = {k: np.array([r[k] for r in rows], float) for k in rows[0]
         if k not in ("measurement",)} if rows else {}
    if not rows:
        return {}
    inside = np.maximum(g["inside_mm"], 1e-12)
    ratio, mask = g["outside_mm"] / inside, g["mask_edit"] > 0
    med = (lambda x: float(np.median(x)) if len(x) else float("nan"))
    return {"median_outside_over_inside_small_parts": med(ratio[~mask]), "edits_small_parts": int((~mask).sum()),
            "median_outside_over_inside_mask": med(ratio[mask]),
            "median_outside_shape_over_inside_mask": med((g["outside_shape_mm"] / inside)[mask]),
            "median_binding_error": float(np.median(g["binding_error"])),
            "median_binding_error_std": float(np.median(g["binding_error_std"])),
            "edits": len(rows), "median_error": float(np.median(g["error"])), "p95_error": float(np.percentile(g["error"], 95)),
            "median_error_std": float(np.median(g["error_std"])), "within_0.1": float((g["error"] <= 0.1).mean()),
            "median_drift_held_std": float(np.median(g["drift_held_std"])),
            "median_inside_mm": float(np.median(g["inside_mm"])), "median_outside_mm": float(np.median(g["outside_mm"])),
            "median_outside_over_inside": float(np.median(g["outside_mm"] / inside)),
            "median_seconds": float(np.median(g["seconds"])), "p95_seconds": float(np.percentile(g["seconds"], 95)),
            **{f"median_error_step{k}": float(np.median(g[f"error_step{k}"])) for k in range(N_STEPS + 1)
               if f"error_step{k}" in g},
            **{f"p95_error_step{k}": float(np.percentile(g[f"error_step{k}"], 95)) for k in range(N_STEPS + 1)
               if f"error_step{k}" in g},
            "mean_steps": float(np.mean(g["steps"])) if "steps" in g else float("nan")}


def comparison_figure(results: dict):
    """Matplotlib figure: prescribed vs achieved change, the median error after each solver step
    per method, error / drift / outside over inside / time distributions per method (box plots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(results)
    fig, axes = plt.subplots(1, 6, figsize=(24, 4))
    for lab in labels:
        rs = results[lab]
        axes[0].scatter([r["prescribed"] for r in rs], [r["achieved"] for r in rs], s=4, label=lab, alpha=0.5)
    axes[0].set_xlabel("prescribed change")
    axes[0].set_ylabel("achieved change")
    axes[0].legend(fontsize=6)
    ax = axes[1]
    for lab in labels:
        rs = results[lab]
        ks = [k for k in range(N_STEPS + 1) if f"error_step{k}" in rs[0]]
        if ks:
            ax.plot(ks, [max(float(np.median([r[f"error_step{k}"] for r in rs])), 1e-7) for k in ks], "o-", label=lab)
    ax.set_yscale("log")
    ax.set_xlabel("Gauss-Newton step")
    ax.set_title("median |achieved - prescribed| after each step (log)", fontsize=8)
    for ax, key, title in zip(axes[2:], ("error", "drift_held_std", "ratio", "seconds"),
                              ("|achieved - prescribed|", "max drift of held (std)", "outside / inside movement",
                               "seconds per edit")):
        data = [[(r["outside_mm"] / max(r["inside_mm"], 1e-12)) if key == "ratio" else
                 max(r[key], 1e-7) if key in ("error", "seconds") else r[key] for r in results[lab]] for lab in labels]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=60, fontsize=6)
        ax.set_title(title + (" (log, floor 1e-7)" if key == "error" else ""), fontsize=8)
        if key in ("error", "seconds"):
            ax.set_yscale("log")
    fig.tight_layout()
    return fig


def editors_for(ours_space, res, ms, base, train: np.ndarray, baselines: dict, corr: bool = True) -> dict:
    """{label: FaceEditor} for the comparison: ours local / global (each with and without
    correlation propagation) on ``res`` (a ``BindingResult``), and every baseline space with its
    own binding (same ridge code, all its coefficients) and the same held set (ours' selection)."""
    from .binding import MeasurementBinding
    from .edit import FaceEditor

    hold = res.selection["selected"]
    eds = {}
    for mode in ("local", "global"):
        eds[f"ours {mode}"] = FaceEditor(ours_space, ms, res.binding, hold=hold, mode=mode)
        if corr:
            eds[f"ours {mode} + correlation"] = FaceEditor(ours_space, ms, res.binding, hold=hold, mode=mode,
                                                           correlate=True)
    for name, sp in baselines.items():
        W = sp.coefficients(train)
        b = MeasurementBinding().fit(W, res.M_train, [sp.columns()] * len(ms), sp.std)
        eds[name] = FaceEditor(sp, ms, b, hold=hold)
    return eds
