"""HTML cleaning report: QA table (defects before/after per class), failures, thumbnails."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..core.report import Report
from ..core.status import read_status
from .repair import DEFECTS
from .working import WORKING_MAX_VERTICES


def qa_table(statuses: list[Path]) -> pd.DataFrame:
    rows = []
    for p in statuses:
        st = read_status(p)
        row = {"scan": st.scan, "ok": st.ok, "reason": st.reason or "", "seconds": st.seconds}
        if st.ok:
            m = st.metrics
            row.update({"unit": m["unit"], "to_mm": m["to_mm"], "vertices_raw": m["n_vertices_raw"],
                        "vertices": m["n_vertices"],
                        # a large scan's repaired, decimated copy for landmarks and wrap (clean/large.py)
                        "working copy vertices": (m.get("working_copy") or {}).get("n_vertices", "-")})
            for k in DEFECTS:
                row[f"{k} before"] = m["qa_before"].get(k, 0)
                row[f"{k} after"] = m["qa_after"].get(k, 0)
            row["small_holes before"] = m["qa_before"].get("small_holes", 0)
            row["small_holes after"] = m["qa_after"].get("small_holes", 0)
        rows.append(row)
    return pd.DataFrame(rows)


def clean_report(statuses: list[Path], out: Path, title: str = "Cleaning report") -> Path:
    df = qa_table(statuses)
    ok = df[df.ok] if len(df) else df
    rep = Report(title, subtitle=f"{len(df)} scans, {int(df.ok.sum()) if len(df) else 0} cleaned, "
                                 f"{int((~df.ok).sum()) if len(df) else 0} failed. All lengths in millimetres "
                                 "after unit conversion.")
    rep.section("Failures")
    fails = df[~df.ok] if len(df) else df
    if len(fails):
        rep.table(fails[["scan", "reason"]], fail_column=None)
    else:
        rep.text("No scan failed.")
    if len(ok):
        rep.section("Defects found and removed (sum over scans)")
        classes = DEFECTS + ["small_holes"]
        summ = pd.DataFrame({"defect": classes,
                             "before": [int(ok[f"{k} before"].sum()) for k in classes],
                             "after": [int(ok[f"{k} after"].sum()) for k in classes]})
        rep.table(summ)
        rep.text("Holes after cleaning are the neck opening and holes longer than the closing limit; "
                 "'small_holes' counts those below the limit, which cleaning closes.")
        rep.text(f"Scans above {WORKING_MAX_VERTICES:,} vertices (the default) are decimated first (quadric edge "
                 "collapse) and repaired at that resolution: their 'after' counts are those of the repaired working "
                 "copy ('working copy vertices'), which the landmark and wrap stages read; the texture bake reads "
                 "the full-resolution mesh ('vertices': merged, bad faces and floating components removed).")
        rep.section("Units detected")
        rep.table(ok.groupby("unit").size().reset_index(name="scans"))
        rep.section("Per scan")
        cols = ["scan", "unit", "vertices_raw", "vertices", "working copy vertices", "seconds"] + [f"{k} {w}" for k in
                                                                            ("duplicate_vertices", "degenerate_faces", "non_manifold_edges", "floating_components", "small_holes") for w in ("before", "after")]
        rep.table(ok[cols])
        rep.section("Thumbnails")
        items = []
        for p in statuses:
            st = read_status(p)
            th = Path(p).parent / st.outputs.get("thumbnail", "")
            if st.ok and th.is_file():
                items.append((th, f"{st.scan} ({st.metrics['unit']})"))
        rep.gallery(items, width=160)
    return rep.write(out)
