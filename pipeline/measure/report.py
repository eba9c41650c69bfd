"""HTML reports of the measurement stage (``pipeline.core.report.Report``; pictures via
``pipeline.core.render`` through the model stage's ``colored_views``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.report import Report


def edit_picture(res, faces, size: int = 220) -> np.ndarray:
    """Before (grey), after (grey) and the displacement heat map (inferno, 0..max mm), each
    from the front, three-quarter and side; stacked rows, same framing."""
    from ..model.views import colored_views, heat_colors

    from ..face.base_model import load_base

    V0, V1 = res.start, res.vertices
    F = V0[load_base().landmarks68]                 # frame the face, where the edits are
    center = (F.min(0) + F.max(0)) / 2.0
    radius = 0.62 * float(np.linalg.norm(F.max(0) - F.min(0)))
    disp = np.linalg.norm(V1 - V0, axis=1)
    rows = [colored_views(V0, faces, size=size, center=center, radius=radius),
            colored_views(V1, faces, size=size, center=center, radius=radius),
            colored_views(V1, faces, heat_colors(disp, max(disp.max(), 1e-6)), size=size, center=center, radius=radius)]
    return np.concatenate(rows, axis=0)


def edit_rows(results, ms, hold, metrics) -> list[dict]:
    rows = []
    for res, m in zip(results, metrics):
        for n in res.targets:
            j = ms.index(n)
            rows.append({"measurement": n, "unit": ms.measurements[j].unit, "before": res.before[j],
                         "target": res.targets[n], "after": res.after[j], "requested change": m["requested"][n],
                         "achieved change": m["achieved"][n], "error": abs(res.after[j] - res.targets[n]),
                         "max drift of held": m["max_drift_held"], "max |w| (sigma)": m["max_abs_weight"],
                         "disp. in parts (mm)": m.get("displacement_inside_mm", np.nan),
                         "disp. elsewhere (mm)": m.get("displacement_outside_mm", np.nan),
                         "blends": res.blends, "seconds": res.seconds, "ok": m["max_error"] <= 0.1})
    return rows


def _scatter(ms, M_true, M_pred, r2):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    J = len(ms)
    cols = 7
    fig, axes = plt.subplots(int(np.ceil(J / cols)), cols, figsize=(2.2 * cols, 2.1 * np.ceil(J / cols)))
    for j, ax in enumerate(np.ravel(axes)):
        if j >= J:
            ax.axis("off")
            continue
        x, y = M_true[:, j], M_pred[:, j]
        lo, hi = min(x.min(), y.min()), max(x.max(), y.max())
        ax.plot([lo, hi], [lo, hi], color="#bbb", lw=1)
        ax.scatter(x, y, s=10)
        ax.set_title(f"{ms.names[j]}\nR2 {r2[j]:.2f}", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.supxlabel("measured", fontsize=8)
    fig.supylabel("predicted by the binding", fontsize=8)
    fig.tight_layout()
    return fig


def _correlation(ms, C):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    C = np.full((len(ms), len(ms)), np.nan) if C is None else np.asarray(C, float)
    fig, ax = plt.subplots(figsize=(8.5, 7.5))
    im = ax.imshow(C, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(ms)), ms.names, rotation=90, fontsize=6)
    ax.set_yticks(range(len(ms)), ms.names, fontsize=6)
    fig.colorbar(im, ax=ax, shrink=0.8, label="Pearson correlation over the training heads (eq. 4.11)")
    fig.tight_layout()
    return fig


def _selection_plot(selection):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=2, subplot_titles=("D_GE: part rebuilt from the selected measurements (mm)",
                                                        "D_NI: not-included candidates' error (std)"))
    for part, sel in selection["per_part"].items():
        h = sel.history_
        x, txt = [s["step"] for s in h], [s["measurement"] for s in h]
        fig.add_trace(go.Scatter(x=x, y=[s["D_GE_mm"] for s in h], mode="lines+markers", name=part, text=txt,
                                 legendgroup=part), row=1, col=1)
        fig.add_trace(go.Scatter(x=x, y=[s["D_NI"] for s in h], mode="lines+markers", name=part, text=txt,
                                 legendgroup=part, showlegend=False), row=1, col=2)
    fig.update_layout(title="Greedy measurement selection per part (eq. 4.10), cross-validated on the training heads",
                      height=420)
    fig.update_xaxes(title_text="measurements selected")
    return fig


def selection_table(selection) -> pd.DataFrame:
    """Table 4.3's layout: per part the selected measurements in order with D_GE and D_NI at each
    step, then the ones never selected and why."""
    rows = []
    for part, sel in selection["per_part"].items():
        for h in sel.history_:
            rows.append({"part": part, "step": h["step"], "measurement": h["measurement"], "D_GE (mm)": h["D_GE_mm"],
                         "D_NI (std)": h["D_NI"], "gain (mm)": h["gain_mm"], "why not": ""})
        for n, why in sel.never_.items():
            rows.append({"part": part, "step": None, "measurement": n, "D_GE (mm)": None, "D_NI (std)": None,
                         "gain (mm)": None, "why not": why})
    return pd.DataFrame(rows)


def value_table(value) -> pd.DataFrame:
    rows = [{"part": p, **v} for p, v in value["per_part"].items()] + [{"part": "(group, face)", **value["group"]}]
    df = pd.DataFrame(rows)
    return df[["part", "n_selected", "none", "selected", "all", "random_mean", "random_best", "share_beaten"]]


def write_binding_report(path, group: str, ms, res, space, model_ks, edits=(), edit_metrics_=(), faces=None,
                         seconds: dict | None = None, galleries: dict | None = None, comparison: dict | None = None) -> None:
    from .compare import comparison_figure, summarise

    b = res.binding
    sel = res.selection
    rep = Report(f"Anthropometric measurements bound to the model: {group}",
                 subtitle=f"{len(ms)} measurements, {len(res.W_train)} training / {len(res.W_val)} held-out heads, "
                          f"eigenvectors per part {dict(zip(space.names, model_ks))}")
    rep.section("Summary")
    rep.text(f"Selected {len(sel['selected'])} of {len(ms)} measurements as controls: {', '.join(sel['selected'])}. "
             f"Selection: {sel['r2_source']}, candidate pool '{sel.get('pool', 'own')}', R^2 >= {sel.get('min_r2', 0.5)}, "
             f"stop below {100 * sel.get('tol', 0.01):g} % gain; the held-out heads took no part in any choice.")
    if seconds:
        rep.table(pd.DataFrame([seconds]))
    rep.section("Does the selection help? (held-out heads)")
    if res.value:
        g = res.value["group"]
        verdict = "beats" if g["selected"] < g["random_mean"] else "does NOT beat"
        rep.text(f"Each part rebuilt from measurements alone (MAP coefficients from its part binding) on the held-out "
                 f"heads; D_GE median over heads (mm). The selection {verdict} random subsets of the same size "
                 f"({g['selected']:.3f} vs mean {g['random_mean']:.3f} mm, better than {100 * g['share_beaten']:.0f} % "
                 f"of {res.value['draws']} subsets); all {len(ms)} measurements: {g['all']:.3f} mm.")
        rep.table(value_table(res.value))
    else:
        rep.text("Fewer than 2 held-out heads: the selection's value is not scored.")
    rep.section("Measurement selection (Table 4.3 layout)")
    rep.text("Per part, greedy forward selection (eq. 4.10): each step adds the candidate whose use as a constraint "
             "most lowers D_GE (the part's vertices rebuilt from the selected measurements, out-of-fold on the "
             "training heads); D_NI is the error with which the rebuilt part predicts the candidates not included. "
             "Below each part: the measurements never selected and why.")
    rep.plotly(_selection_plot(sel))
    rep.table(selection_table(sel))
    rep.text("Correlation of the measurements over the training heads: the Cor_jk of the propagation (eq. 4.11); "
             "strongly correlated ones add little once one of them is selected.")
    rep.matplotlib(_correlation(ms, getattr(b, "correlation_", None)), caption="Pearson correlation, training heads",
                   width=700)
    rep.section("Binding quality")
    sc = b.score(res.W_val, res.M_val) if len(res.W_val) else {"r2": np.full(len(ms), np.nan),
                                                                 "rmse": np.full(len(ms), np.nan)}
    rows = [{"measurement": m.name, "unit": m.unit, "parts": "+".join(m.parts), "train mean": b.mean_[j],
             "train std": b.scale_[j], "R2 val": sc["r2"][j], "RMSE val": sc["rmse"][j], "R2 LOO train": b.r2_loo_[j],
             "ridge alpha": b.alpha_[j], "selected": m.name in sel["selected"]}
            for j, m in enumerate(ms.measurements)]
    rep.text("Per measurement: linear ridge regression on the (unwhitened) coefficients of its part(s), alpha by "
             "leave-one-out; R^2 / RMSE on the held-out heads and leave-one-out R^2 on the training heads.")
    rep.table(pd.DataFrame(rows))
    if len(res.W_val) >= 2:
        rep.matplotlib(_scatter(ms, res.M_val, b.predict(res.W_val), sc["r2"]),
                       caption="held-out heads: measured vs predicted", width=1150)
    else:
        rep.matplotlib(_scatter(ms, res.M_train, b.predict(res.W_train), b.r2_loo_),
                       caption="training heads (no held-out heads): measured vs predicted (R2 leave-one-out)", width=1150)
    if len(edits):
        rep.section("Editing by measurement")
        rep.text("From the model's mean head: each selected measurement in turn changed by the demo change; the other "
                 "selected measurements are held; local: only the measurement's parts move; |w| <= 3 sigma.")
        hold = sel["selected"]
        rep.table(pd.DataFrame(edit_rows(edits, ms, hold, edit_metrics_)), fail_column="ok")
    for kind, items in (galleries or {}).items():
        if faces is None or not items:
            continue
        rep.section(f"Gallery: {kind} edits")
        rep.text("Rows: before, after, per-vertex distance (inferno, 0..max mm); " + {
            "local": "only the measurement's parts move.",
            "global": "the parts whose selection holds the measurement follow through their part binding.",
        }.get(kind, "correlated measurements follow by Cor_jk times the change (eq. 4.11)."))
        rep.gallery([(edit_picture(r, faces, 160),
                      ", ".join(f"{k} {r.after[ms.index(k)] - r.before[ms.index(k)]:+.2f}" for k in r.targets)
                      + (f"; propagated to {len(r.propagated)}" if r.propagated else "")
                      + f" (heat 0..{np.linalg.norm(r.vertices - r.start, axis=1).max():.2f} mm)")
                     for r, _ in items[:6]], width=420)
    if comparison:
        from .compare import REGIMES, ranking

        rep.section("Random edits on the held-out heads: ours against the baselines")
        rep.text("Same edits for every method (held-out head; one selected measurement or three of one part, each "
                 "changed by +-[0.25, 1.5] or +-[1.5, 3.5] training std: " + ", ".join(REGIMES) + "), same binding "
                 "code, held set and solver. Errors in std: request = largest |achieved - prescribed| of the requested "
                 "measurements, whole vector = RMS over the selected measurements (request, propagated targets, the "
                 "rest kept); off-part = outside / inside movement of edits of eye/nose/mouth/ear measurements.")
        summ = {k: summarise(v) for k, v in comparison.items()}
        rep.table(regime_table(summ), float_format="{:.4f}")
        chosen = bench_choice()
        if chosen and all(v in summ for v in chosen.values()):
            from .compare import frozen_ranking

            rep.text("The target's test with ours per regime as chosen on DEV_SEED by scripts/bench_measure.py ("
                     + ", ".join(f"{q}: {v}" for q, v in chosen.items()) + "):")
            rep.table(ranking_table(frozen_ranking(summ, chosen)))
            rep.text("Oracle, not a result: the best of our four variants per comparison, picked on these edits:")
        rep.table(ranking_table(ranking(summ)))
        rep.matplotlib(comparison_figure(comparison), caption="random edits per method", width=1200)
    bench_comparison(rep)
    rep.section("Measurement definitions")
    rep.text("After Farkas (1994); landmark points are means of iBUG-68 / ear landmark vertices of the base mesh.")
    rep.table(pd.DataFrame(ms.table()))
    rep.write(path)


BENCH_DIR = Path(__file__).resolve().parents[2] / "reports" / "bench"


RANK_COLUMNS = {"mean_error_std": "request", "mean_joint_error_std": "whole vector"}


def bench_choice(bench_dir: Path = BENCH_DIR) -> dict | None:
    """{regime: variant}: which of our variants stands for "ours" per regime, as
    ``scripts/bench_measure.py`` chose it on DEV_SEED (``measure.json``); None without one."""
    try:
        return json.loads((Path(bench_dir) / "measure.json").read_text())["ours_choice"]["chosen"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def regime_table(summary: dict) -> pd.DataFrame:
    """Per regime and method: mean request error, mean whole-vector error (std), held drift,
    share at the bound, off-part movement (small-part edits), seconds per edit."""
    keys = {"mean_error_std": "request error (std, mean)", "mean_joint_error_std": "whole vector (std, mean)",
            "median_drift_held_std": "drift held (std)", "share_at_bound": "at bound",
            "median_outside_over_inside_small_parts": "off-part (small parts)", "median_seconds": "s / edit"}
    rows = [{"regime": q, "method": k, **{v: x.get(c, float("nan")) for c, v in keys.items()}}
            for k, s in summary.items() for q, x in s.get("by_regime", {}).items()]
    return pd.DataFrame(rows).sort_values(["regime", "method"], kind="stable") if rows else pd.DataFrame()


def ranking_table(rank: dict) -> pd.DataFrame:
    """``compare.ranking`` as rows: regime, error, per baseline the verdict of the best of our
    variants with equal or lower off-part movement."""
    rows = []
    for q, R in rank.items():
        for key, name in RANK_COLUMNS.items():
            rows.append({"regime": q, "error": name, **{b: f"{v['verdict']}: {v['ours'][0]} {v['ours'][1]:.4f} vs "
                                                          f"{v['baseline']:.4f}" for b, v in R[key].items()},
                         "met (lower or tie)": "yes" if R["met"] else "no"})
    return pd.DataFrame(rows)


def bench_comparison(rep, bench_dir: Path = BENCH_DIR) -> bool:
    """The 1,000-edit comparison of ``scripts/bench_measure.py`` (thesis Fig. 4.17 and beyond:
    synthetic groups of 60 heads, REPORT_SEED, every method with the same binding and solver, in
    four regimes) as a report section: per bench group the target's verdicts, the per-regime
    table and the plots, read from ``bench_dir/measure.json`` and ``measure_<group>.png``. A demo
    group has too few heads for 1,000 meaningful edits, so the report shows the benchmark beside
    its own random edits. False (and a note) when the benchmark files are not there (an installed
    package without the repository's reports, or a benchmark of an older layout)."""
    path = Path(bench_dir) / "measure.json"
    rep.section("1,000 random edits per method (scripts/bench_measure.py)")
    if not path.exists():
        rep.text(f"{path}: not found (the benchmark's results live in the repository's reports/bench).")
        return False
    res = json.loads(path.read_text())
    if "regimes" not in res:
        rep.text(f"{path}: an older benchmark layout (no edit regimes); rerun scripts/bench_measure.py.")
        return False
    rep.text(f"{res['edits']} random edits per group on {res['n_val']} held-out heads of synthetic groups of "
             f"{res['n']} heads (REPORT_SEED), the same binding code, held set and Gauss-Newton solver for every "
             f"method, hold weight per method chosen on DEV_SEED; regimes: " + "; ".join(
                 f"{q}: {k} measurement(s), +-[{lo}, {hi}] std" for q, (k, lo, hi) in res["regimes"].items())
             + ". The target (ours has the lowest achieved error at equal or lower off-part movement), per baseline: "
             "the variant of ours chosen per regime on DEV_SEED, compared when it moves outside its part no more "
             "than the baseline. Full tables: "
             "reports/bench/measure.md.")
    for g, r in res["groups"].items():
        rep.text(f"Group '{g}' ({r['n_train']} training / {r['n_val']} held-out heads, {len(r['selected'])} selected "
                 f"measurements):")
        if "ranking_frozen" in r:
            rep.text("Ours per regime chosen on DEV_SEED and frozen (" + ", ".join(
                f"{q}: {v}" for q, v in r["ours_per_regime"].items()) + "):")
            rep.table(ranking_table(r["ranking_frozen"]))
            rep.text("Oracle, not a result: the best of our four variants per comparison, picked on the report "
                     "heads themselves:")
        rep.table(ranking_table(r["ranking"]))
        rep.table(regime_table(r["summary"]), float_format="{:.4f}")
        png = Path(bench_dir) / r.get("plot", f"measure_{g.replace(' ', '_')}.png")
        if png.exists():
            rep.image(png, caption=f"{res['edits']} random edits per method, group '{g}'", width=1200)
    return True


def write_edit_report(path, ms, res, metrics, hold, faces) -> None:
    rep = Report("Face edit by measurement", subtitle=", ".join(f"{k} -> {v:.2f}" for k, v in res.targets.items()))
    rep.section("Result").table(pd.DataFrame(edit_rows([res], ms, hold, [metrics])), fail_column="ok")
    dmax = float(np.linalg.norm(res.vertices - res.start, axis=1).max())
    rep.image(edit_picture(res, faces), caption=f"rows: before / after / displacement (inferno, 0..{dmax:.2f} mm)")
    rows = [{"measurement": n, "unit": ms.measurements[j].unit, "before": res.before[j], "after": res.after[j],
             "change": res.after[j] - res.before[j], "held": n in hold} for j, n in enumerate(ms.names)]
    rep.section("All measurements").table(pd.DataFrame(rows))
    rep.write(path)
