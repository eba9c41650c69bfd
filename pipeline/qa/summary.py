"""Dataset QA summary: every scan through every per-scan stage, from the ``status.json`` records.

A dataset build with ``--keep-going`` lets one bad scan fail alone; this module answers the
questions a person asks afterwards: which scans made it to the end, which failed, in which stage
and why (the root cause, not the ``upstream ... failed`` echoes of later stages), and where the
time went. It reads records only, so it runs on a partial build too.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.io import read_json, write_text
from ..core.report import Report

# Per-scan stages in data-flow order, as (name, folder under OUT holding <scan>/status.json).
SCAN_STAGES = [
    ("data", "data/scans"),
    ("clean", "clean"),
    ("landmarks", "landmarks"),
    ("wrap", "wrap"),
    ("texture", "texture"),
    ("stabilize", "stabilize"),
    ("export-head", "export"),
]

# Metrics worth a column in the QA table (stage, metric key, column name).
KEY_METRICS = [
    ("clean", "unit", "unit"),
    ("clean", "n_vertices", "vertices"),
    ("landmarks", "best_score", "detector score"),
    ("landmarks", "views_with_face", "views with face"),
    ("wrap", "distance_median_mm", "wrap dist median mm"),
    ("wrap", "distance_p95_mm", "wrap dist p95 mm"),
    ("texture", "scan_coverage", "texture coverage"),
    ("stabilize", "was_open", "mouth was open"),
    ("stabilize", "opening_before_mm", "mouth gap mm"),
]


def collect_records(out: str | Path, stages=SCAN_STAGES, scans=None) -> pd.DataFrame:
    """One row per (scan, stage) record found under ``out``: ok, reason, seconds, metrics.
    ``scans``: only these scans (the build's own; records of scans an earlier build of the same
    folder had, which this build no longer lists, are left out)."""
    out = Path(out)
    keep = None if scans is None else set(scans)
    rows = []
    for order, (stage, folder) in enumerate(stages):
        root = out / folder
        if not root.is_dir():
            continue
        for path in sorted(root.glob("*/status.json")):
            if keep is not None and path.parent.name not in keep:
                continue
            try:
                rec = read_json(path)
            except Exception as exc:  # noqa: BLE001 - a broken record is itself a QA finding
                rec = {"ok": False, "reason": f"unreadable record {path}: {exc}", "metrics": {}}
            rows.append({"scan": path.parent.name, "stage": stage, "order": order,
                         "ok": bool(rec.get("ok")), "reason": rec.get("reason") or "",
                         "seconds": float(rec.get("seconds") or 0.0),
                         "metrics": rec.get("metrics") or {}})
    return pd.DataFrame(rows, columns=["scan", "stage", "order", "ok", "reason", "seconds", "metrics"])


MISSING = "no record: the stage was interrupted or has not run for this scan"


def qa_table(records: pd.DataFrame, stages=SCAN_STAGES, scans=None) -> pd.DataFrame:
    """One row per scan: a column per stage ('ok', 'FAILED', or 'missing' when the build ran
    that stage for other scans but this scan has no record, e.g. a job killed after Snakemake
    removed its old record), the root cause (first failing or missing stage and its reason),
    the furthest stage reached, total seconds and a few key metrics. A missing record is never
    a pass. ``scans``: the build's scans, in order; one with no record at all is a row of
    'missing' too."""
    names = [s for s, _ in stages]
    present = [s for s in names if s in set(records["stage"])]
    by_scan = dict(tuple(records.groupby("scan", sort=True)))
    order = sorted(by_scan) if scans is None else list(scans)
    out = []
    for scan in order:
        grp = by_scan.get(scan, records.iloc[:0])
        grp = grp.sort_values("order")
        by_stage = {r.stage: r for r in grp.itertuples()}
        row = {"scan": scan}
        first = None   # (stage, reason) of the root cause
        for s in present:
            r = by_stage.get(s)
            if r is None:
                row[s] = "missing"
                first = first or (s, MISSING)
            else:
                row[s] = "ok" if r.ok else "FAILED"
                if not r.ok:
                    first = first or (s, r.reason)
        ok_stages = grp[grp["ok"]]["stage"].tolist()
        row["ok"] = first is None
        row["failed stage"] = "" if first is None else first[0]
        row["reason"] = "" if first is None else first[1]
        row["reached"] = ok_stages[-1] if ok_stages else ""
        row["seconds"] = round(float(grp["seconds"].sum()), 1)
        for stage, key, col in KEY_METRICS:
            r = by_stage.get(stage)
            v = None if r is None else r.metrics.get(key)
            if v is not None and not isinstance(v, (dict, list)):
                row[col] = v
        out.append(row)
    return pd.DataFrame(out)


# Per-group records (one per model group): (stage, glob under OUT).
GROUP_STAGES = [("model", "model/*/status.json"), ("export", "model/*/export/status.json"),
                ("measure", "measure/*/status.json"), ("map-edit", "map_edit/*/status.json")]


def solver_text(rec: dict) -> str:
    """'converged' / 'NOT converged (n iterations, residual r)' from a record's ``metrics.solver``
    (the model's mean blend, map-edit's ILSCM), '' when the record has none."""
    sv = (rec.get("metrics") or {}).get("solver")
    if not isinstance(sv, dict):
        return ""
    if sv.get("converged"):
        return f"converged ({sv.get('iterations')} it.)"
    return f"NOT converged ({sv.get('iterations')} it., residual {float(sv.get('residual', float('nan'))):.3g})"


def group_records(out: str | Path, groups=None) -> pd.DataFrame:
    """One row per group-level record (model build, engine export, measurement binding);
    ``groups``: only the build's own groups (the map-edit examples are kept)."""
    out = Path(out)
    wanted = None if groups is None else set(groups)
    rows = []
    for stage, pattern in GROUP_STAGES:
        for path in sorted(out.glob(pattern)):
            group_dir = path.parent.parent if path.parent.name == "export" else path.parent
            if wanted is not None and stage != "map-edit" and group_dir.name not in wanted:
                continue
            try:
                rec = read_json(path)
            except Exception as exc:  # noqa: BLE001
                rec = {"ok": False, "reason": f"unreadable record {path}: {exc}"}
            rows.append({"group": rec.get("scan") or path.parent.name, "stage": stage, "ok": bool(rec.get("ok")),
                         "reason": rec.get("reason") or "", "seconds": float(rec.get("seconds") or 0.0),
                         "solver": solver_text(rec)})
    return pd.DataFrame(rows, columns=["group", "stage", "ok", "reason", "seconds", "solver"])


def stage_summary(records: pd.DataFrame, stages=SCAN_STAGES) -> pd.DataFrame:
    """Per stage: scans recorded, ok, failed (root cause here / upstream), median and total s."""
    rows = []
    for stage, _ in stages:
        g = records[records["stage"] == stage]
        if not len(g):
            continue
        bad = g[~g["ok"]]
        upstream = bad["reason"].str.startswith("upstream ").sum()
        rows.append({"stage": stage, "scans": len(g), "ok": int(g["ok"].sum()),
                     "failed here": int(len(bad) - upstream), "failed upstream": int(upstream),
                     "median s": float(np.median(g["seconds"])), "total s": float(g["seconds"].sum())})
    return pd.DataFrame(rows)


def _time_figure(records: pd.DataFrame):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = records[records["ok"]]
    piv = ok.pivot_table(index="scan", columns="stage", values="seconds", aggfunc="sum").fillna(0.0)
    piv = piv[[s for s, _ in SCAN_STAGES if s in piv.columns]]
    fig, ax = plt.subplots(figsize=(max(6, 0.22 * len(piv) + 2), 3.2))
    bottom = np.zeros(len(piv))
    for col in piv.columns:
        ax.bar(piv.index, piv[col].values, bottom=bottom, label=col)
        bottom += piv[col].values
    ax.set_ylabel("seconds")
    ax.set_title("time per scan and stage (successful records)")
    ax.tick_params(axis="x", rotation=90, labelsize=7)
    ax.legend(fontsize=7, ncol=3)
    return fig


def find_reports(out: str | Path) -> list[Path]:
    """Every HTML report under ``out`` (stage reports, per-group model reports, rig, map edits,
    the face editor ``editor/index.html``); not the build's own index page."""
    out = Path(out)
    return sorted(p for p in out.rglob("*.html") if p != out / "index.html")


def write_summary(out: str | Path, html_path: str | Path, csv_path: str | Path | None = None,
                  scans=None, groups=None) -> pd.DataFrame:
    """Write the QA table (CSV) and the build's index page (HTML); return the table. ``scans`` /
    ``groups``: the build's own (the workflow passes them), so what an earlier build left in the
    same folder is not reported as part of this one; None = every record found."""
    out = Path(out)
    html_path = Path(html_path)
    records = collect_records(out, scans=scans)
    if records.empty:
        raise ValueError(f"{out}: no per-scan status.json records found (is this a build output folder?)")
    table = qa_table(records, scans=scans)
    if csv_path is not None:
        write_text(csv_path, table.to_csv(index=False))
    n_ok = int(table["ok"].sum())
    rep = Report("scan3dmm build summary",
                 subtitle=f"{out.resolve()}: {len(table)} scans, {n_ok} through every stage, "
                          f"{len(table) - n_ok} failed")
    rep.section("Stages").table(stage_summary(records), float_format="{:.1f}")
    failed = table[~table["ok"]]
    rep.section(f"Failed scans ({len(failed)})")
    if len(failed):
        rep.table(failed[["scan", "failed stage", "reason", "reached"]])
    else:
        rep.text("None: every scan passed every stage that ran.")
    groups = group_records(out, groups)
    if len(groups):
        rep.section("Models and measurement bindings (per group)")
        rep.table(groups, fail_column="ok", float_format="{:.1f}")
    rep.section("Reports")
    links = []
    for p in find_reports(out):
        rel = p.relative_to(out)
        href = Path(os.path.relpath(p.resolve(), html_path.parent.resolve()))
        links.append(f'<li><a href="{href.as_posix()}">{rel.as_posix()}</a></li>')
    rep.html("<ul>" + "".join(links) + "</ul>" if links else "<p>No reports yet.</p>")
    if records["ok"].any():
        rep.section("Time").matplotlib(_time_figure(records))
    rep.section("Every scan").table(table, fail_column="ok")
    rep.write(html_path)
    return table
