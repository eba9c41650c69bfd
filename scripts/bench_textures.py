#!/usr/bin/env python3
"""Benchmark: landmark renders of a low-vertex textured scan, per-vertex colour vs the texture.

A real photogrammetry or decimated scan has few vertices (here 10k, ~4 mm edges) and a detailed
texture: the landmark stage's colour renders either show **per-vertex colours** sampled from
the texture (``core.colour.vertex_colours`` on the render copy, the method before issue 12) or
the **texture itself** (pyrender samples the image per pixel, ``core.render``). Which gives dlib
better landmarks?

Scans: demo heads (``scan3dmm demo-data``: vertex colours with painted brows, lids and lips),
cleaned, decimated to ``--faces`` (quadric edge collapse, pymeshlab) and textured the way MeshLab
does it: a box-projection UV atlas on the decimated mesh and the dense scan's vertex colours
transferred into it (``transfer_attributes_to_texture_per_vertex``, closest point on the dense
scan per texel), saved with ``save_current_mesh`` as OBJ + MTL + PNG and read back through
``core.io.load_mesh``. Ground truth: the demo generator's 68 landmark vertices (inner 51).

Arms, same ``ScanLandmarker`` settings, same scans, same process: ``vertex`` (render copy with
per-vertex colours, the default before) and ``texture`` (the detail render copy is the textured
mesh). ``--model-fit 0`` by default: the detections themselves are what is compared.
Settings are chosen on ``--seed dev`` (dataset seed 7), reported on the report seed (11).
Writes ``reports/bench/textures.json`` and ``.md`` (dev: ``textures_dev.*``).

Result (3 heads each, model fit off): dev 1.42 (vertex) vs 1.37 mm (texture), report 1.89 vs
1.95 mm, texture renders ~20% slower: no consistent gain on these textures (the demo paint is
smooth, so a 10k-vertex sampling keeps what dlib uses), and the landmark stage keeps rendering
per-vertex colour copies. ``core.render`` renders a texture with the same shading as vertex
colours, so the comparison is of resolution only; rerun it on photographic textures.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core.io import write_json, write_text  # noqa: E402

DEV_SEED, REPORT_SEED = 7, 11
GROUPS = {"brows": slice(17, 27), "nose": slice(27, 36), "eyes": slice(36, 48), "mouth": slice(48, 68)}
log = logging.getLogger("scan3dmm.bench")


def box_uv(V: np.ndarray, F: np.ndarray, texel_mm: float = 0.35, pad: int = 3):
    """Box projection (Blender's "cube projection"): each face goes to the axis plane its
    normal is closest to; the faces of one plane that share edges form a chart; the charts'
    bounding boxes are shelf-packed into a square atlas. Returns (wedge UVs (F, 3, 2), side px)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    ax = np.abs(n).argmax(1)
    chart = ax * 2 + (n[np.arange(len(F)), ax] < 0)
    E = np.c_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]].reshape(-1, 2)
    key = np.minimum(E[:, 0], E[:, 1]).astype(np.int64) * len(V) + np.maximum(E[:, 0], E[:, 1])
    fid = np.repeat(np.arange(len(F)), 3)
    o = np.argsort(key, kind="stable")
    k, f = key[o], fid[o]
    same = (k[1:] == k[:-1]) & (chart[f[1:]] == chart[f[:-1]])
    A = sp.coo_matrix((np.ones(same.sum()), (f[1:][same], f[:-1][same])), shape=(len(F), len(F)))
    npc, lab = connected_components(A, directed=False)
    other = {0: (1, 2), 1: (0, 2), 2: (0, 1)}
    W = np.zeros((len(F), 3, 2))
    for c in range(6):
        sel = chart == c
        p = V[F[sel]][:, :, list(other[c // 2])]
        if c % 2:
            p[..., 0] *= -1
        W[sel] = p / texel_mm
    lo = np.full((npc, 2), np.inf)
    hi = np.full((npc, 2), -np.inf)
    np.minimum.at(lo, lab, W.min(1))
    np.maximum.at(hi, lab, W.max(1))
    dim = np.ceil(hi - lo) + 2 * pad
    size = int(2 ** np.ceil(np.log2(np.sqrt(dim.prod(1).sum() * 1.3))))
    while True:
        off = np.zeros((npc, 2))
        x = y = shelf = 0.0
        for i in np.argsort(-dim[:, 1]):
            if x + dim[i, 0] > size:
                x, y, shelf = 0.0, y + shelf, 0.0
            off[i] = (x + pad, y + pad)
            x += dim[i, 0]
            shelf = max(shelf, dim[i, 1])
        if y + shelf <= size:
            break
        size *= 2
    px = W - lo[lab][:, None] + off[lab][:, None]
    return np.stack([px[..., 0] / size, 1.0 - px[..., 1] / size], axis=-1), size


def lowpoly_textured(clean_ply: Path, out: Path, n_faces: int) -> Path:
    """Decimated, box-UV textured OBJ+MTL+PNG of a coloured clean scan, written by pymeshlab."""
    import pymeshlab as ml

    obj = out / "lowpoly.obj"
    if obj.exists():
        return obj
    out.mkdir(parents=True, exist_ok=True)
    ms = ml.MeshSet()
    ms.load_new_mesh(str(clean_ply))
    ms.generate_copy_of_current_mesh()
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(n_faces), preservenormal=True)
    m = ms.current_mesh()
    V, F = m.vertex_matrix(), m.face_matrix()
    W, size = box_uv(V, F)
    ms.add_mesh(ml.Mesh(V, F, w_tex_coords_matrix=W.reshape(-1, 2)), "lowpoly")
    ms.transfer_attributes_to_texture_per_vertex(sourcemesh=0, targetmesh=2, attributeenum="Vertex Color",
                                                 textname="lowpoly_tex.png", textw=size, texth=size)
    ms.save_current_mesh(str(obj), save_vertex_color=False, save_textures=True)
    return obj


def inner51_errors(P: np.ndarray, truth: np.ndarray) -> dict:
    from pipeline.face.base_model import INNER51

    d = np.linalg.norm(P - truth, axis=1)
    row = {"inner51_mm": float(np.nanmean(d[INNER51]))}
    for g, s in GROUPS.items():
        row[g] = float(np.nanmean(d[s]))
    return row


def run(seed: int, n_scans: int, n_faces: int, work: Path, model_fit: float) -> dict:
    import pipeline.landmarks.landmarker as lmk
    from pipeline.face.base_model import load_base
    from pipeline.core.colour import colour_kind
    from pipeline.core.io import load_mesh
    from pipeline.data.cli import ensure_clean_scans

    base = load_base()
    demo = work / f"seed{seed}"
    ids = ensure_clean_scans(demo, n_scans, seed)
    orig = lmk.cluster_decimate
    rows = []
    for sid in ids:
        gt = dict(np.load(demo / "ground_truth" / sid / "ground_truth.npz"))
        truth = gt["vertices"][base.landmarks68] * float(gt["to_mm"])   # clean frame = raw * to_mm
        obj = lowpoly_textured(demo / "clean" / sid / "clean.ply", work / f"lowpoly{seed}" / sid, n_faces)
        mesh = load_mesh(obj)
        assert colour_kind(mesh) == "texture", obj
        for arm in ("vertex", "texture"):
            est = lmk.ScanLandmarker(ears=False, model_fit=model_fit, keep_images=False)

            def detail_copy(m, voxel, _est=est, _arm=arm):
                # the detail render copy (voxel = render_voxel) keeps the texture in the texture arm
                if _arm == "texture" and voxel == _est.render_voxel and colour_kind(m) == "texture":
                    return m
                return orig(m, voxel)

            lmk.cluster_decimate = detail_copy
            t = time.perf_counter()
            try:
                res = est.fit(mesh).result_
                row = inner51_errors(res.landmarks68, truth)
            except Exception as exc:  # noqa: BLE001 - a failed detection is a result
                row = {"inner51_mm": float("nan"), "error": str(exc)}
            finally:
                lmk.cluster_decimate = orig
            row.update({"scan": sid, "arm": arm, "seconds": time.perf_counter() - t,
                        "n_vertices": len(mesh.vertices)})
            rows.append(row)
            log.info("%s %s: inner-51 %.2f mm", sid, arm, row["inner51_mm"])
    return {"seed": seed, "n_faces": n_faces, "model_fit": model_fit, "rows": rows}


def summary(result: dict) -> list[dict]:
    out = []
    for arm in ("vertex", "texture"):
        r = [x for x in result["rows"] if x["arm"] == arm]
        s = {"arm": arm, "scans": len(r)}
        for k in ("inner51_mm", *GROUPS, "seconds"):
            s[k] = float(np.nanmean([x.get(k, np.nan) for x in r]))
        out.append(s)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", default="report", help="'dev' or 'report' (default)")
    ap.add_argument("--n", type=int, default=3, help="scans per set")
    ap.add_argument("--faces", type=int, default=20000, help="faces of the decimated scan (10k vertices)")
    ap.add_argument("--model-fit", type=float, default=0.0)
    ap.add_argument("--work", default="/tmp/scan3dmm_bench_textures")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    from pipeline.core.threads import one_blas_thread

    seed = DEV_SEED if args.seed == "dev" else REPORT_SEED
    with one_blas_thread():
        result = run(seed, args.n, args.faces, Path(args.work), args.model_fit)
    result["summary"] = summary(result)
    name = "textures_dev" if args.seed == "dev" else "textures"
    write_json(ROOT / "reports" / "bench" / f"{name}.json", result)
    lines = [f"# Landmark renders of a {args.faces // 2}-vertex textured scan: per-vertex colour vs texture",
             "", f"Dataset seed {seed}, {args.n} demo heads, decimated to {args.faces} faces, box-UV texture "
             f"from the dense colours (MeshLab export); model fit weight {args.model_fit}. Inner-51 error to "
             "the true landmark vertices, mm (mean over scans).", "",
             "| render | inner-51 | brows | nose | eyes | mouth | s/scan |", "|---|---|---|---|---|---|---|"]
    for s in result["summary"]:
        lines.append(f"| {s['arm']} | {s['inner51_mm']:.2f} | {s['brows']:.2f} | {s['nose']:.2f} | {s['eyes']:.2f} | "
                     f"{s['mouth']:.2f} | {s['seconds']:.1f} |")
    write_text(ROOT / "reports" / "bench" / f"{name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
