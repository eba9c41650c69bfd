"""HTML report of the wrap stage: per scan the scan-to-wrap distance heat map, the mouth
before/after stabilization, the texture preview; on demo data the error to ground truth."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.wrap")


def heat_colors(values: np.ndarray, vmax: float = 2.0) -> np.ndarray:
    """RGBA uint8 per value (matplotlib 'inferno', 0..vmax mm)."""
    from matplotlib import colormaps

    return (colormaps["inferno"](np.clip(values / vmax, 0, 1)) * 255).astype(np.uint8)


def _submesh(vertices, faces, keep):
    import trimesh

    fmask = keep[faces].all(axis=1)
    return trimesh.Trimesh(vertices, faces[fmask], process=False)


def mouth_view(vertices, base, radius_mm: float = 40.0, size: int = 220) -> np.ndarray:
    from ..core.render import thumbnail

    c = np.asarray(vertices)[base.landmarks68[48:68]].mean(axis=0)
    keep = np.linalg.norm(np.asarray(vertices) - c, axis=1) < radius_mm
    m = _submesh(np.asarray(vertices), base.faces, keep)
    m.remove_unreferenced_vertices()
    return thumbnail(m, size=size)


def ground_truth_errors(gt_file: Path, base, wrapped_base: np.ndarray, raw_to_base: np.ndarray,
                        stabilized: np.ndarray | None = None) -> dict:
    """Per-vertex error (mm) of the wrap on the face region and of the stabilized mouth to the
    ground-truth closed mouth on the mandible region (both in the base frame)."""
    from .frames import apply
    from .stabilize import MouthStabilizer

    gt = np.load(gt_file)
    GV = apply(raw_to_base, gt["vertices"])
    e = np.linalg.norm(wrapped_base - GV, axis=1)[base.face_mask]
    out = {"face_mean_mm": float(e.mean()), "face_p95_mm": float(np.percentile(e, 95)), "face_max_mm": float(e.max()),
           "jaw_open_gt": float(gt["jaw_open"])}
    if stabilized is not None:
        mouth = MouthStabilizer().fit().free_
        GC = apply(raw_to_base, gt["vertices_closed"])
        out["mouth_closed_mean_mm"] = float(np.linalg.norm(stabilized - GC, axis=1)[mouth].mean())
    return out


def wrap_report(status_files: list[Path], out: Path, ground_truth: Path | None = None) -> Path:
    import pandas as pd
    import trimesh

    from ..face.base_model import load_base
    from ..core.io import load_mesh
    from ..core.render import thumbnail
    from ..core.report import Report
    from ..core.status import read_status

    base = load_base()
    by_scan: dict[str, dict] = {}
    for p in status_files:
        p = p / "status.json" if p.is_dir() else p
        st = read_status(p)
        by_scan.setdefault(st.scan, {})[st.stage] = (st, p.parent)
    rep = Report("Wrap report", subtitle=f"{len(by_scan)} scans: non-rigid wrap, texture, mouth stabilization")
    rows = []
    for scan, stages in sorted(by_scan.items()):
        row = {"scan": scan}
        for stage in ("wrap", "texture", "stabilize"):
            if stage in stages:
                st = stages[stage][0]
                row[f"{stage}_ok"] = st.ok
                if not st.ok:
                    row["reason"] = st.reason
        if "wrap" in stages and stages["wrap"][0].ok:
            m = stages["wrap"][0].metrics
            row.update({"median_dist_mm": m.get("distance_median_mm"), "p95_dist_mm": m.get("distance_p95_mm"),
                        "matched": m.get("matched_fraction"), "wrap_s": stages["wrap"][0].seconds})
        if "stabilize" in stages and stages["stabilize"][0].ok:
            m = stages["stabilize"][0].metrics
            row.update({"mouth_open": m.get("was_open"), "opening_before_mm": m.get("opening_before_mm"),
                        "opening_after_mm": m.get("opening_after_mm"), "jaw_open_fit": m.get("jaw_open_fit"),
                        "model_opening_mm": m.get("model_opening_mm")})
        rows.append(row)
    rep.section("Summary").table(pd.DataFrame(rows))
    gt_rows = []
    for scan, stages in sorted(by_scan.items()):
        if "wrap" not in stages or not stages["wrap"][0].ok:
            continue
        wst, wdir = stages["wrap"]
        wrapped = np.asarray(load_mesh(wdir / wst.outputs["mesh"]).vertices)
        arr = np.load(wdir / wst.outputs["arrays"])
        dist, valid = arr["distance"], arr["valid"]
        rep.section(f"{scan}")
        items = []
        col = heat_colors(dist)
        col[~valid] = (110, 160, 110, 255)  # no usable scan data here (hole, boundary, back-facing)
        heat = trimesh.Trimesh(wrapped, base.faces, process=False, vertex_colors=col)
        items.append((thumbnail(heat, size=260), "scan-to-wrap distance, 0 (black) to 2 mm (yellow); green: no scan data"))
        items.append((thumbnail(heat, direction=(1, 0, 0.3), size=260), "same, side"))
        stab = None
        if "stabilize" in stages and stages["stabilize"][0].ok:
            sst, sdir = stages["stabilize"]
            stab = np.asarray(load_mesh(sdir / sst.outputs["mesh"]).vertices)
            items.append((mouth_view(wrapped, base), f"mouth before ({sst.metrics['opening_before_mm']:.1f} mm)"))
            items.append((mouth_view(stab, base), f"mouth after ({sst.metrics['opening_after_mm']:.1f} mm)"))
        if "texture" in stages and stages["texture"][0].ok:
            tst, tdir = stages["texture"]
            items.append((tdir / tst.outputs["preview"], "textured head"))
        rep.gallery(items, width=220)
        if ground_truth is not None:
            gt_file = ground_truth / scan / "ground_truth.npz"
            if gt_file.exists():
                gt_rows.append({"scan": scan, **ground_truth_errors(gt_file, base, wrapped,
                                                                    np.asarray(wst.metrics["raw_to_base"]), stab)})
    if gt_rows:
        df = pd.DataFrame(gt_rows)
        rep.section("Error to ground truth (demo data)").text(
            "Per-vertex distance of the wrapped head to the true head in base topology, on the face region; "
            "stabilized mouths against the true closed mouth on the mandible region.").table(df)
    log.info("wrap report: %d scans -> %s", len(by_scan), out)
    return rep.write(out)
