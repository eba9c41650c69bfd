"""HTML landmark report: per scan thumbnails, detector scores, overlays; errors to ground truth
per landmark group when the demo data's ground truth is given."""
from __future__ import annotations

from pathlib import Path

import numpy as np

GROUPS = {"jaw 17": np.arange(0, 17), "inner 51": np.arange(17, 68), "brows": np.arange(17, 27),
          "nose": np.arange(27, 36), "eyes": np.arange(36, 48), "mouth": np.arange(48, 68)}


def errors_to_truth(doc: dict, truth_file: Path) -> dict:
    """Mean 3D error (mm) per landmark group of a ``landmarks.json`` against a demo scan's
    ``ground_truth.npz`` (both in raw scan coordinates; ``to_mm`` converts). Ear ground truth is
    recomputed from the base-topology vertices with the current ear indices."""
    from ..face.base_model import load_base

    gt = np.load(truth_file)
    to_mm = float(gt["to_mm"])
    e68 = np.linalg.norm(np.asarray(doc["ibug68"]["scan"], float) - gt["landmarks68"], axis=1) * to_mm
    out = {name: float(np.mean(e68[idx])) for name, idx in GROUPS.items()}
    if "ears" in doc:
        ge = gt["vertices"][load_base().ear_landmarks.reshape(-1)]
        ee = np.linalg.norm(np.asarray(doc["ears"]["scan"], float) - ge, axis=1) * to_mm
        out["ears 12"] = float(np.mean(ee))
        out["ears max"] = float(np.max(ee))
    out["per_point_68"] = e68.tolist()
    return out


def base_ear_pictures(size: int = 360) -> list[tuple[np.ndarray, str]]:
    """Close-ups of the base mesh's ears with the 6 ear landmarks per side (their definition)."""
    from ..face.base_model import load_base
    from ..core.render import MeshRenderer, look_at
    from .ears import SIDES
    from .qa import draw_landmarks

    base = load_base()
    V = base.vertices.astype(float)
    out = []
    with MeshRenderer(base.trimesh(), size, size, yfov=np.deg2rad(20.0), use_color=False) as R:
        for k, (name, side) in enumerate(SIDES):
            idx = base.ear_landmarks[k]
            c = V[idx].mean(axis=0)
            res = R.render(look_at(c + np.array([side * 300.0, 0.0, 0.0]), c))
            img = draw_landmarks(res.color, res.project(V[idx]), color=(220, 30, 30), polylines=False, radius=3,
                                 labels=list(base.ear_landmark_names))
            out.append((img, f"base {name} ear: vertex indices {', '.join(map(str, idx))}"))
    return out


def _small(path: Path, width: int) -> np.ndarray:
    """A QA picture scaled down for embedding (keeps a 40-scan report a few MB)."""
    from PIL import Image

    img = Image.open(path).convert("RGB")
    if img.width > width:
        img = img.resize((width, int(round(img.height * width / img.width))), Image.LANCZOS)
    return np.asarray(img)


def landmark_report(statuses: list[Path], out: Path, truth_root: str | None = None,
                    title: str = "Landmark report") -> Path:
    import pandas as pd

    from ..core.io import read_json
    from ..core.report import Report
    from ..core.status import read_status

    rows, pictures, errs = [], [], []
    for p in statuses:
        st = read_status(p)
        folder = p.parent if p.name == "status.json" else p
        row = {"scan": st.scan, "ok": st.ok, "reason": st.reason or ""}
        if st.ok:
            m = st.metrics
            row.update({"best score": m.get("best_score"), "views with face": m.get("views_with_face"),
                        "roll deg": m.get("roll_deg"), "scale": m.get("scale"),
                        "inner-51 rms mm": m.get("inner51_rms_mm"), "ear conf": m.get("ear_confidence"),
                        "seconds": st.seconds})
            if truth_root:
                tf = Path(truth_root) / "ground_truth" / st.scan / "ground_truth.npz"
                if tf.exists():
                    e = errors_to_truth(read_json(folder / st.outputs["landmarks"]), tf)
                    e.pop("per_point_68")
                    errs.append({"scan": st.scan, **e})
            pics = [(folder / st.outputs[k], f"{st.scan} {k}") for k in ("frontal", "ear_right", "ear_left", "views")
                    if k in st.outputs and (folder / st.outputs[k]).exists()]
            pictures.append((st.scan, pics))
        rows.append(row)
    df = pd.DataFrame(rows)
    n_ok = int(df["ok"].sum()) if len(df) else 0
    rep = Report(title, subtitle=f"{n_ok} of {len(df)} scans landmarked")
    rep.section("Summary").text(
        "Per scan: the best detector score over the 42 Fibonacci cameras, how many views showed a face, the chosen "
        "roll, the similarity scale (scan mm to base mm) and the inner-51 residual of the alignment. Failed scans "
        "show their reason.")
    if len(df):
        rep.table(df, fail_column="ok")
    if errs:
        ed = pd.DataFrame(errs)
        rep.section("Error to ground truth (mm)").text(
            "Mean 3D distance to the demo data's ground-truth landmarks per group (inner 51 = brows + nose + eyes + "
            "mouth; jaw points follow the silhouette in images, the ground truth is fixed base vertices).")
        mean = ed.drop(columns=["scan"]).mean()
        ed = pd.concat([ed, pd.DataFrame([{"scan": "mean", **mean.to_dict()}])], ignore_index=True)
        rep.table(ed)
    rep.section("Ear landmark definitions (base mesh)").text(
        "Defined on the base head from a lateral height map (scripts/import_ict_facekit.py): superaurale = top of "
        "the free helix rim, subaurale = lowest point of the lobe, postaurale = most posterior point, otobasion "
        "superius / inferius = top / bottom of the anterior attachment line, tragion = the notch above the tragus "
        "on that line. On a scan they are found by registering these side views to the scan's (ECC on "
        "normal-shaded depth images).")
    rep.gallery(base_ear_pictures(), width=360)
    for scan, pics in pictures:
        rep.section(f"{scan}")
        rep.gallery([(_small(p, 300), c) for p, c in pics if "views" not in c], width=300)
        for p, c in pics:
            if "views" in c:
                rep.image(_small(p, 640), caption=f"{c}: 42 cameras, detector score per view (best framed green)",
                          width=640)
    return rep.write(out)
