#!/usr/bin/env python3
"""Benchmark the expression transfer of the head export, three methods in one process: ``new``
(deformation transfer per shape on the vertices ICT's shape moves, the flip repair ``untangle``,
the lid / lip contact term and the lid contact correction to <= 0.5 mm), ``deformation`` (the
previous method: one global solve, no repair, contacts to the source's own opening) and ``naive``
(ICT's generic deltas added).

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


METHODS = ("new", "deformation", "naive")
NEW = dict(lid_contact_mm=TOL_MM)                            # support + untangle (defaults) + lid contact
PREVIOUS = dict(support_mm=-1.0, untangle_iterations=0)      # the global solve, no repair (before)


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
    for method, kw in (("new", NEW), ("deformation", PREVIOUS)):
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
            blinks = [names.index(n) for n in ("eyeBlink_L", "eyeBlink_R")]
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
    for k, (m, c) in enumerate((("new", "tab:green"), ("deformation", "tab:blue"), ("naive", "tab:orange"))):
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", default=str(ROOT / "results"), help="a demo build's output folder (stabilize/*)")
    ap.add_argument("--n", type=int, default=20, help="prior heads drawn per seed")
    ap.add_argument("--pick", type=int, default=3, help="heads kept per source: those whose eyes/lips differ most")
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    ap.add_argument("--render", default=None, help="only render this head GLB's expressions to OUT/export_heads.png")
    args = ap.parse_args(argv)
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
              f"{r['new']['max_error_vs_ict_other_shapes_mm']:.2e}), DT {r['deformation']['max_error_vs_ict_mm']:.2e}",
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
                print(f"{set_name} {nm}: diff {diff:.2f} mm; inverted new {r['new']['inverted_total']} DT "
                      f"{r['deformation']['inverted_total']} naive {r['naive']['inverted_total']}; gaps " + "; ".join(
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
    md = ["# Expression transfer: new (per-shape support + flip repair + lid contact) vs deformation transfer "
          "(the previous global solve) vs naive (ICT's deltas added)", "",
          f"On the base head: new max error vs ICT {b['new']['max_error_vs_ict_mm']:.1e} mm, of which the shapes other "
          f"than the two blinks {b['new']['max_error_vs_ict_other_shapes_mm']:.1e} mm (the lid contact closes the blinks "
          f"further than ICT's own); previous DT {b['deformation']['max_error_vs_ict_mm']:.1e} mm, naive "
          f"{b['naive']['max_error_vs_ict_mm']:.1e} mm.", "",
          f"Closure, measured as the issue asks (visible opening along the lid / lip line <= {TOL_MM} mm, frontal "
          f"projection, `transfer.hole_gap`): ICT's own shapes on the base head do NOT meet it: eyeBlink_L "
          f"{b['source_gaps_mm']['eyeBlink_L']:.2f}, eyeBlink_R {b['source_gaps_mm']['eyeBlink_R']:.2f}, jawOpen+mouthClose "
          f"{b['source_gaps_mm']['mouthClose']:.2f} mm (ICT's neutral lips are open, {b['neutral_gaps_mm'][0]:.2f} mm, and "
          f"its closed mouth returns there). The hole border lines themselves stay "
          f"{b['naive']['eyeBlink_L_border_distance_mm']:.1f} mm apart in 3D in ICT's blink (the upper lid folds over in "
          f"front), so a 3D line distance is not a usable measure. The new transfer adds the lid contact correction "
          f"(blinks pulled to <= {TOL_MM} mm by scaling the lid travel); the lips keep ICT's seal (criterion: source + "
          f"{TOL_MM} mm).", "",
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
