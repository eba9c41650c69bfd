#!/usr/bin/env python3
"""Benchmark the expression transfer of the head export, three methods in one process: ``new``
(deformation transfer per shape on the vertices ICT's shape moves, the flip repair ``untangle``,
the local injectivity step ``inject``, the lid contact correction and the lip contact, both to
<= 0.5 mm), ``current`` (the method before this change: the same without the injectivity step and
the lip contact) and ``naive`` (ICT's generic deltas added).

Heads: the base head itself (the transfer must reproduce ICT's shapes exactly); ICT identities
drawn from the prior (N(0,1) weights, 100 modes) with DEV_SEED (where the contact settings were
chosen) and REPORT_SEED (reported), of which the ``--pick`` whose eye and lip regions differ most
from the base are kept; and the stabilized heads of a demo build (``--build``, its
``stabilize/*/stabilized.obj``), when given or found under ``results/``. Wrapped Surrey heads
need the wrap stage on the Surrey eval sets (pipeline/data/sources.py); not run here (see the md).

Per head and method, over ICT's 53 shapes: inverted triangles (the transferred triangle's normal
points away from where the source's deformation gradient takes it; ``transfer.inverted_triangles``),
the visible lid gap of eyeBlink_L / eyeBlink_R and the lip gap of jawOpen + mouthClose
(``transfer.hole_gap``: the frontal-projection opening left, mm; ICT's own shapes on the base head
leave 0.85 / 0.90 / 1.90 mm: both the issue's absolute 0.5 mm and the source's gap + 0.5 mm are
reported), the largest move outside ICT's support, and the error against ICT's shapes on the
base head. Writes reports/bench/export.json and export.md (+ a figure).

    nice python scripts/bench_export.py [--build results] [--n 20] [--pick 3]

``--sliders MODEL.npz BINDING.npz [...]`` instead measures the model GLB's slider error figure
(``export.model_glb.slider_error``, default mode, +-1 / +-2 std) two ways in one process: the
previous exact reference (the editor's refined edit, ``exact="refine"``) and the new one (the
blended head at the slider's coefficients, ``exact="blend"``, one blend per step): seconds and
the figures side by side; writes reports/bench/export_sliders.json / .md.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from pipeline.face.base_model import LANDMARK_GROUPS, load_base  # noqa: E402
from pipeline.core.threads import one_blas_thread  # noqa: E402
from pipeline.data.sources import DEV_SEED, REPORT_SEED  # noqa: E402
from pipeline.export.head import combined  # noqa: E402
from pipeline.export.transfer import DeformationTransfer, deformation_gradients, inverted_triangles  # noqa: E402

CLOSURE = {"eyeBlink_L": 1, "eyeBlink_R": 2, "mouthClose": 0}   # hole index (mouth, left eye, right eye)
TOL_MM = 0.5


def region_difference(base, H: np.ndarray) -> float:
    """RMS (mm) of the head's difference from the base around the eyes and the lips, after a rigid
    fit on the whole face (geometry.rigid.align_to)."""
    from pipeline.geometry.rigid import align_to

    V = base.vertices.astype(float)
    A = align_to(H, V, base.face_mask.astype(float))
    lm = base.landmarks68[np.concatenate([LANDMARK_GROUPS["eyes"], LANDMARK_GROUPS["mouth"]])]
    near = np.min(np.linalg.norm(V[:, None] - V[lm][None], axis=2), axis=1) < 12.0
    return float(np.sqrt(np.mean(np.sum((A - V)[near] ** 2, axis=1))))


METHODS = ("new", "current", "naive")
NEW = dict(lid_contact_mm=TOL_MM, lip_contact_mm=TOL_MM)     # support + untangle + inject (defaults) + contacts
PREVIOUS = dict(lid_contact_mm=TOL_MM, inject_rings=0)       # current: support + untangle + lid contact


def line_distance(X: np.ndarray, up: np.ndarray, lo: np.ndarray, core: float = 0.1) -> float:
    """Largest 3D distance (mm) from the upper border line's vertices (central part, ``core`` cut
    at each corner) to the lower border polyline: the hole's border curves themselves (reported to
    show why the visible opening is the measure: ICT's closed blink leaves its border lines 9 mm
    apart, the upper lid folding over in front of the lower)."""
    x0, x1 = X[up, 0].min(), X[up, 0].max()
    P = X[up[(X[up, 0] > x0 + core * (x1 - x0)) & (X[up, 0] < x1 - core * (x1 - x0))]]
    A, B = X[lo[:-1]], X[lo[1:]]
    d = B - A
    t = np.clip(((P[:, None] - A[None]) * d[None]).sum(2) / np.maximum((d * d).sum(1), 1e-12)[None], 0, 1)
    return float(np.linalg.norm(P[:, None] - (A[None] + t[..., None] * d[None]), axis=2).min(1).max())


def evaluate(base, H: np.ndarray, name: str) -> dict:
    V = base.vertices.astype(float)
    F = base.faces
    names = list(base.expression_names)
    S = V[None] + base.expression
    out = {"head": name}
    deltas = {}
    for method, kw in (("new", NEW), ("current", PREVIOUS)):
        t0 = time.perf_counter()
        dt = DeformationTransfer(**kw).fit(V, H, F, S)
        deltas[method] = dt.transfer_shapes(S, names)
        out[f"{method}_seconds"] = round(time.perf_counter() - t0, 2)
    deltas["naive"] = S - V
    src_gaps = {n: dt.gaps(V + combined(base.expression, names, names.index(n)))[h] for n, h in CLOSURE.items()}
    for method in METHODS:
        D = deltas[method]
        inv = []
        for i in range(len(names)):
            Q = deformation_gradients(V, V + combined(base.expression, names, i), F, dt.source_inv_)
            inv.append(inverted_triangles(H, H + combined(D, names, i), F, Q))
        if method == "current" and sum(inv):   # what the triangles left inverted by the current method are
            from pipeline.export.transfer import face_normals, frames

            area = 0.5 * np.linalg.norm(face_normals(H, F), axis=1)
            cond = np.linalg.cond(frames(H, F))
            bad = np.concatenate([dt.flipped(H + combined(D, names, i), deformation_gradients(
                V, V + combined(base.expression, names, i), F, dt.source_inv_)) for i in np.nonzero(inv)[0]])
            out["current_inverted_triangles"] = {
                "area_mm2_median": round(float(np.median(area[bad])), 4), "area_mm2_all_median": round(float(np.median(area)), 3),
                "frame_condition_median": round(float(np.median(cond[bad])), 2),
                "frame_condition_all_median": round(float(np.median(cond)), 2)}
        r = {"inverted_total": int(sum(inv)), "inverted_max": int(max(inv)),
             "inverted_shapes": {names[i]: int(inv[i]) for i in np.nonzero(inv)[0]}}
        for n, h in CLOSURE.items():
            X = H + combined(D, names, names.index(n))
            g = dt.gaps(X)[h]
            key = "jawOpen+mouthClose" if n == "mouthClose" else n
            r[f"{key}_gap_mm"] = round(float(g), 3)
            r[f"{key}_excess_mm"] = round(float(g - src_gaps[n]), 3)
            r[f"{key}_border_distance_mm"] = round(line_distance(X, *dt.lines_[h]), 2)
        ict = np.linalg.norm(base.expression, axis=2) <= 1e-6
        r["moves_outside_ict_support_mm"] = round(float(np.linalg.norm(D, axis=2)[ict].max()), 3)
        r["rows_over_0.01mm"] = int((np.linalg.norm(D, axis=2) > 0.01).sum(1).mean())
        if name == "base":
            err = np.abs(D - base.expression).max(axis=(1, 2))
            r["max_error_vs_ict_mm"] = float(err.max())
            blinks = [names.index(n) for n in ("eyeBlink_L", "eyeBlink_R", "mouthClose")]
            r["max_error_vs_ict_other_shapes_mm"] = float(np.delete(err, blinks).max())
        out[method] = r
    out["source_gaps_mm"] = {k: round(float(v), 3) for k, v in src_gaps.items()}
    out["neutral_gaps_mm"] = [round(float(g), 3) for g in dt.gaps(H)]
    return out


def prior_heads(base, n: int, seed: int, pick: int) -> list[tuple[str, np.ndarray, float]]:
    rng = np.random.default_rng(seed)
    heads = [(f"ict{seed}_{i:02d}", base.shape(rng.standard_normal(base.identity.shape[0]))) for i in range(n)]
    scored = sorted(((nm, H, region_difference(base, H)) for nm, H in heads), key=lambda t: -t[2])
    return scored[:pick]


def build_heads(base, build: Path, pick: int) -> list[tuple[str, np.ndarray, float]]:
    from pipeline.core.io import load_mesh

    files = sorted(build.glob("stabilize/*/stabilized.obj"))
    heads = [(f"demo_{p.parent.name}", load_mesh(p).vertices.astype(float)) for p in files]
    heads = [(nm, H) for nm, H in heads if len(H) == base.n_vertices]
    scored = sorted(((nm, H, region_difference(base, H)) for nm, H in heads), key=lambda t: -t[2])
    return scored[:pick]


def closes(x: dict, absolute: bool) -> bool:
    keys = ("eyeBlink_L", "eyeBlink_R", "jawOpen+mouthClose")
    return all(x[f"{k}_gap_mm" if absolute else f"{k}_excess_mm"] <= TOL_MM for k in keys)


def eyes_close(x: dict) -> bool:
    return all(x[f"{k}_gap_mm"] <= TOL_MM for k in ("eyeBlink_L", "eyeBlink_R"))


def table(rows: list[dict]) -> str:
    lines = ["| head | set | eye/lip diff mm | method | inverted (total / max per shape) | eyeBlink_L gap | eyeBlink_R gap "
             "| jawOpen+mouthClose gap | blinks <= 0.5 mm | all <= source + 0.5 mm | largest move where ICT's shape moves nothing, mm (new: only in its 2-ring slack, 0 beyond) |",
             "|" + "---|" * 11]
    for r in rows:
        for m in METHODS:
            x = r[m]
            lines.append(f"| {r['head']} | {r['set']} | {r.get('region_mm', 0):.2f} | {m} | {x['inverted_total']} / "
                         f"{x['inverted_max']} | {x['eyeBlink_L_gap_mm']:.2f} | {x['eyeBlink_R_gap_mm']:.2f} | "
                         f"{x['jawOpen+mouthClose_gap_mm']:.2f} | {'yes' if eyes_close(x) else 'no'} | "
                         f"{'yes' if closes(x, False) else 'no'} | {x['moves_outside_ict_support_mm']:.2f} |")
    return "\n".join(lines)


def figure(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.arange(len(rows))
    for k, (m, c) in enumerate((("new", "tab:green"), ("current", "tab:blue"), ("naive", "tab:orange"))):
        ax[0].bar(x + 0.27 * k, [r[m]["inverted_total"] for r in rows], 0.27, label=m, color=c)
        ax[1].bar(x + 0.27 * k, [max(r[m][f"{g}_gap_mm"] for g in ("eyeBlink_L", "eyeBlink_R")) for r in rows], 0.27,
                  label=m, color=c)
    ax[1].axhline(TOL_MM, color="k", lw=0.8, ls="--")
    for a, t in zip(ax, ("inverted triangles (53 shapes)", "worst blink opening (mm)")):
        a.set_xticks(x + 0.27, [r["head"] for r in rows], rotation=60, fontsize=7)
        a.set_title(t, fontsize=9)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


RENDER_POSES = [("neutral", {}), ("jawOpen", {"jawOpen": 1.0}), ("eyeBlink_L+R", {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0}),
                ("jawOpen+mouthClose", {"jawOpen": 1.0, "mouthClose": 1.0}), ("mouthSmile_L+R", {"mouthSmile_L": 1.0,
                                                                                         "mouthSmile_R": 1.0})]
PART_COLOURS = {"head": (200, 170, 150), "sclera": (240, 240, 236), "iris": (70, 45, 25), "teeth": (250, 245, 220),
                "gums_tongue": (200, 80, 80), "mouth_socket": (120, 30, 30), "eye_sockets": (180, 100, 100)}


def render_glb(glb: Path, png: Path) -> None:
    """Front renders (pyrender) of a head GLB at a few expressions, every part, targets applied as
    an engine does (base + sum w delta): the picture of the report."""
    import imageio.v2 as imageio
    import pyrender
    import trimesh

    from pipeline.export.gltf import read_glb

    g = read_glb(glb)
    names = g["head"]["target_names"]
    r = pyrender.OffscreenRenderer(360, 420)
    tiles = []
    for _, weights in RENDER_POSES:
        sc = pyrender.Scene(bg_color=[40, 40, 60, 255], ambient_light=[0.3, 0.3, 0.3])
        for mesh_name, m in g.items():
            for k, p in enumerate(m["primitives"]):
                V = p["positions"].copy()
                for n, w in weights.items():
                    V += w * p["targets"][names.index(n)]
                part = ("sclera", "iris")[k] if mesh_name == "eyeballs" else mesh_name
                tm = trimesh.Trimesh(V * 1000.0, p["faces"], process=False)
                tm.visual.vertex_colors = (np.tile(list(PART_COLOURS[part]) + [255], (len(V), 1)) if p["colors"] is None
                                           else np.round(255 * p["colors"] ** (1 / 2.2)).astype(np.uint8))
                sc.add(pyrender.Mesh.from_trimesh(tm, smooth=True))
        T = np.eye(4)
        T[:3, 3] = [0.0, 15.0, 400.0]
        sc.add(pyrender.PerspectiveCamera(yfov=0.5), pose=T)
        sc.add(pyrender.DirectionalLight(intensity=3.0), pose=T)
        tiles.append(np.ascontiguousarray(r.render(sc)[0]))
    r.delete()
    imageio.imwrite(png, np.concatenate(tiles, axis=1))


def sliders_markdown(groups: list[dict], rows: list[dict]) -> list[str]:
    """export_sliders.md's lines from the figures of ``bench_sliders`` (its JSON's groups and rows),
    the comparison paragraph included: how many sliders move nothing, on how many the two
    references' max distances agree within 10 %, and the largest refine / blend ratios."""
    moving = [r for r in rows if max(r["pm2_refine_exact_max_mm"], r["pm2_blend_exact_max_mm"]) > 0]
    still = [r["slider"] for r in rows if r not in moving]
    close = [r for r in moving if abs(r["pm2_refine_exact_max_mm"] - r["pm2_blend_exact_max_mm"])
             <= 0.1 * max(r["pm2_refine_exact_max_mm"], r["pm2_blend_exact_max_mm"])]
    far = sorted(moving, key=lambda r: -r["pm2_refine_exact_max_mm"] / max(r["pm2_blend_exact_max_mm"], 1e-9))[:3]
    summary = (f"What the two references measure: blend = how far the GLB's linear slider is from the model's own blended "
               f"head at the same coefficients (the linearisation of the Laplacian blend, eq. 4.5); refine = from the "
               f"blended head that meets the measurement exactly (also the measurement's own nonlinearity). Max vertex "
               f"distances at +-2 std agree within 10 % on {len(close)} of the {len(moving)} sliders that move "
               f"({len(still)} move nothing: {', '.join(still) or 'none'}); the largest refine / blend ratios: "
               + "; ".join(f"{r['slider']} {r['pm2_refine_exact_max_mm']} vs {r['pm2_blend_exact_max_mm']} mm" for r in far)
               + ". `exact=\"refine\"` stays available (`export.model_glb.slider_error`).")
    md = ["# Model GLB slider error: exact reference refine (previous) vs blend (new)", "",
          "Per selected measurement slider (default mode local), the linear slider mean + t d at t = +-1 / +-2 std "
          "against the exact head: previous = the editor's refined edit to value + t (Broyden on the blended head, "
          "~4.5 blends per step); new = the blended head at the slider's own coefficients t * dw (one blend per step). "
          "CPU seconds of the figure for all sliders of a group, one process:", "",
          "| group | sliders | refine s | blend s | ratio |", "|---|---|---|---|---|"] + [
          f"| {g['group']} | {g['sliders']} | {g['refine_s']} | {g['blend_s']} | {g['ratio']} |" for g in groups] + [
          "", summary, "", "Per slider at +-2 std (worse sign): max vertex distance (mm) and the exact head's measurement error "
          "(unit of the measurement), refine vs blend; the linear head's own measurement error:", "",
          "| group | slider | unit | std | max mm refine | max mm blend | rms mm refine | rms mm blend | "
          "exact meas. err refine | exact meas. err blend | linear meas. err |",
          "|---|---|---|---|---|---|---|---|---|---|---|"] + [
          f"| {r['group']} | {r['slider']} | {r['unit']} | {r['std']} | {r['pm2_refine_exact_max_mm']} | "
          f"{r['pm2_blend_exact_max_mm']} | {r['pm2_refine_exact_rms_mm']} | {r['pm2_blend_exact_rms_mm']} | "
          f"{r['pm2_refine_exact_measure_error']} | {r['pm2_blend_exact_measure_error']} | "
          f"{r['linear_measure_error_pm2']} |" for r in rows]
    return md


def bench_sliders(pairs: list[str], out: Path) -> int:
    """The slider-error figure, refine (previous) vs blend (new), per group model (module docstring)."""
    from pipeline.core.io import write_json, write_text
    from pipeline.export.model_glb import slider_error
    from pipeline.measure.api import bound_editor, edit_directions
    from pipeline.model.model import load_model

    rows, groups = [], []
    for model_path, binding in zip(pairs[::2], pairs[1::2]):
        model = load_model(model_path)
        group = Path(model_path).parent.name
        d = edit_directions(model, binding, mode="local")
        ed, ms, _ = bound_editor(model, binding, mode="local")
        secs = {}
        res = {}
        for exact in ("refine", "blend"):
            t0 = time.process_time()
            res[exact] = [slider_error(ed, ms, n, d["directions"][i].astype(float), d["mean_head"],
                                       float(d["value_at_mean"][i]), float(d["std"][i]), exact, d["coefficients"][i])
                          for i, n in enumerate(d["names"])]
            secs[exact] = time.process_time() - t0
            print(f"{group}: {exact} {secs[exact]:.1f} s CPU for {len(d['names'])} sliders", flush=True)
        for i, n in enumerate(d["names"]):
            r, b = res["refine"][i], res["blend"][i]
            rows.append({"group": group, "slider": n, "unit": d["units"][i], "std": round(float(d["std"][i]), 4),
                         **{f"{k}_{e}_{m}": x[k][m] for e, x in (("refine", r), ("blend", b)) for k in ("pm1", "pm2")
                            for m in ("exact_max_mm", "exact_rms_mm", "exact_measure_error")},
                         "linear_measure_error_pm2": b["pm2"]["measure_error"]})
        groups.append({"group": group, "sliders": len(d["names"]), "refine_s": round(secs["refine"], 2),
                       "blend_s": round(secs["blend"], 2), "ratio": round(secs["refine"] / max(secs["blend"], 1e-9), 2)})
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "export_sliders.json", {"groups": groups, "rows": rows})
    md = sliders_markdown(groups, rows)
    write_text(out / "export_sliders.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", default=str(ROOT / "results"), help="a demo build's output folder (stabilize/*)")
    ap.add_argument("--n", type=int, default=20, help="prior heads drawn per seed")
    ap.add_argument("--pick", type=int, default=3, help="heads kept per source: those whose eyes/lips differ most")
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    ap.add_argument("--render", default=None, help="only render this head GLB's expressions to OUT/export_heads.png")
    ap.add_argument("--sliders", nargs="+", default=None, metavar="MODEL BINDING",
                    help="only the slider-error bench: pairs of model.npz and binding.npz")
    args = ap.parse_args(argv)
    if args.sliders:
        with one_blas_thread():
            return bench_sliders(args.sliders, Path(args.out))
    if args.render:
        render_glb(Path(args.render), Path(args.out) / "export_heads.png")
        return 0
    base = load_base()
    rows = []
    with one_blas_thread():
        r = evaluate(base, base.vertices.astype(float), "base")
        r.update(set="base", region_mm=0.0)
        rows.append(r)
        print(f"base: new max error {r['new']['max_error_vs_ict_mm']:.2e} mm (other than the blinks "
              f"{r['new']['max_error_vs_ict_other_shapes_mm']:.2e}), current {r['current']['max_error_vs_ict_mm']:.2e}",
              flush=True)
        sources = [("dev", prior_heads(base, args.n, DEV_SEED, args.pick)),
                   ("report", prior_heads(base, args.n, REPORT_SEED, args.pick))]
        if Path(args.build).is_dir():
            sources.append(("demo build", build_heads(base, Path(args.build), args.pick)))
        for set_name, heads in sources:
            for nm, H, diff in heads:
                r = evaluate(base, H, nm)
                r.update(set=set_name, region_mm=round(diff, 3))
                rows.append(r)
                print(f"{set_name} {nm}: diff {diff:.2f} mm; inverted new {r['new']['inverted_total']} current "
                      f"{r['current']['inverted_total']} naive {r['naive']['inverted_total']}; gaps " + "; ".join(
                          f"{m} {r[m]['eyeBlink_L_gap_mm']:.2f}/{r[m]['eyeBlink_R_gap_mm']:.2f}/"
                          f"{r[m]['jawOpen+mouthClose_gap_mm']:.2f}" for m in METHODS), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from pipeline.core.io import write_json, write_text

    summary = {}
    rep = [r for r in rows if r["set"] != "base"]
    for m in METHODS:
        summary[m] = {"inverted_total": int(sum(r[m]["inverted_total"] for r in rep)),
                      "heads_with_inversions": int(sum(r[m]["inverted_total"] > 0 for r in rep)),
                      "blinks_close_heads": int(sum(eyes_close(r[m]) for r in rep)),
                      "closure_all_within_0.5_heads": int(sum(closes(r[m], True) for r in rep)),
                      "closure_within_source_plus_0.5_heads": int(sum(closes(r[m], False) for r in rep)),
                      "n_heads": len(rep)}
    write_json(out / "export.json", {"rows": rows, "summary": summary,
                                     "settings": {"new": NEW, "previous": PREVIOUS, "untangle": {
                                         k: getattr(DeformationTransfer(), k) for k in (
                                             "untangle_iterations", "untangle_rings", "untangle_boost",
                                             "untangle_max_weight", "support_mm", "support_rings")},
                                         "chosen_on": f"DEV_SEED {DEV_SEED} prior heads"}})
    figure(rows, out / "export.png")
    b = rows[0]
    sm = summary
    diag = [r["current_inverted_triangles"] for r in rows if "current_inverted_triangles" in r]
    why = ("" if not diag else
           f"Why the current method leaves triangles inverted: they are the smallest triangles of the mesh, not "
           f"degenerate ones (median area {np.median([d['area_mm2_median'] for d in diag]):.3f} mm^2 against "
           f"{np.median([d['area_mm2_all_median'] for d in diag]):.2f} mm^2 for all triangles; frame condition number "
           f"{np.median([d['frame_condition_median'] for d in diag]):.1f} against "
           f"{np.median([d['frame_condition_all_median'] for d in diag]):.1f}), inside the lips and at the jaw's "
           f"mouth corners; on every shape where some were left the flip repair `untangle` ran into its pass cap "
           f"(12 passes, row weights capped at x100): weighting a tiny triangle's gradient rows cannot turn it back "
           f"when its much larger neighbours' gradients place its corners. The new transfer adds "
           f"`DeformationTransfer.inject` after it: every cluster still inverted is projected to the nearest shape "
           f"(least squares on its vertices and one ring) in which each triangle touching the patch keeps at least "
           f"1 % of its neutral |n| along the normal the source's gradient gives it (SLSQP); the projection only "
           f"changes constrained triangles, so it never adds an inversion.")
    md = ["# Expression transfer: new (per-shape support + flip repair + injectivity step + lid and lip contact) vs "
          "current (the same without the injectivity step and the lip contact) vs naive (ICT's deltas added)", "",
          why, "",
          f"On the base head: new max error vs ICT {b['new']['max_error_vs_ict_mm']:.1e} mm, of which the shapes other "
          f"than the two blinks and mouthClose {b['new']['max_error_vs_ict_other_shapes_mm']:.1e} mm (the lid and lip "
          f"contacts close them further than ICT's own); current {b['current']['max_error_vs_ict_mm']:.1e} mm, naive "
          f"{b['naive']['max_error_vs_ict_mm']:.1e} mm.", "",
          f"Closure, measured as the issue asks (visible opening along the lid / lip line <= {TOL_MM} mm, frontal "
          f"projection, `transfer.hole_gap`): ICT's own shapes on the base head do NOT meet it: eyeBlink_L "
          f"{b['source_gaps_mm']['eyeBlink_L']:.2f}, eyeBlink_R {b['source_gaps_mm']['eyeBlink_R']:.2f}, jawOpen+mouthClose "
          f"{b['source_gaps_mm']['mouthClose']:.2f} mm (ICT's neutral lips are open, {b['neutral_gaps_mm'][0]:.2f} mm, and "
          f"its closed mouth returns there). The hole border lines themselves stay "
          f"{b['naive']['eyeBlink_L_border_distance_mm']:.1f} mm apart in 3D in ICT's blink (the upper lid folds over in "
          f"front), so a 3D line distance is not a usable measure. The new transfer adds the lid contact correction "
          f"(blinks pulled to <= {TOL_MM} mm by scaling the lid travel) and the lip contact for jawOpen + mouthClose (the "
          f"contact rows between the upper and lower lip line ask for zero height offset, keeping the source's "
          f"sideways and depth offsets, weight from the ladder 1 / 10 / 100 of a gradient row until <= {TOL_MM} mm; "
          f"`lip_contact_mm`), so on the base head mouthClose differs from ICT's too: ICT's inner lip lines are 7.5 mm "
          f"apart in its closed mouth, meeting moves them by up to 4.7 mm (the base head's max error).", "",
          f"Summary over {sm['new']['n_heads']} heads (inverted triangles over 53 shapes; heads whose blinks close to "
          f"<= {TOL_MM} mm; heads within source + {TOL_MM} mm on all three):", "",
          "| method | inverted | heads with inversions | blinks <= 0.5 mm | all <= 0.5 mm | all <= source + 0.5 mm |",
          "|---|---|---|---|---|---|"] + [
          f"| {m} | {sm[m]['inverted_total']} | {sm[m]['heads_with_inversions']} | {sm[m]['blinks_close_heads']} | "
          f"{sm[m]['closure_all_within_0.5_heads']} | {sm[m]['closure_within_source_plus_0.5_heads']} |" for m in METHODS] + [
          "", table(rows), "",
          "![inverted triangles and blink opening](export.png)", "",
          "A demo head's GLB (`--render`: neutral, jawOpen, both blinks, jawOpen + mouthClose, smile):", "",
          "![demo head expressions](export_heads.png)", "",
          "Wrapped Surrey heads: not run (needs the wrap stage on the Surrey eval sets, minutes per head)."]
    write_text(out / "export.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
