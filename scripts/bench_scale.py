"""Scale benchmark: time and peak memory of clean -> landmarks -> wrap -> texture at 0.1-5 M vertices.

Probe scans are made from one demo head (``pipeline.data.synth``, its defects included: sensor
noise, floating junk, small holes, duplicate vertices, non-manifold fins, degenerate faces) by
conforming longest-edge midpoint subdivision (``densify``: every edge longer than a threshold is
split at its midpoint, each face is split red/green by how many of its edges were split, so no
T-junction opens a crack), with fresh sensor noise along the normal after each pass (same
displacement for coincident vertices, so the demo's duplicated vertices stay duplicates). The
defects keep their size in millimetres, so a clean at every size has the same work to do.

Each stage runs as the workflow runs it: one ``scan3dmm`` subprocess per stage; peak RSS from
``/usr/bin/time -v`` (fallback: ``resource.getrusage(RUSAGE_CHILDREN)``). The landed clean
(before the scale work) is run side by side at the sizes where it finishes in reasonable time,
from a git worktree of ``--baseline-rev`` (``scan3dmm clean`` of that revision).

    python scripts/bench_scale.py --sizes 0.1 0.5 1 2 5 --baseline-max 1 --out reports/bench/scale
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

QUALITY = ["duplicate_vertices", "degenerate_faces", "duplicate_faces", "non_manifold_edges",
           "non_manifold_vertices", "unreferenced_vertices", "floating_components", "small_holes",
           "inconsistent_normals", "components", "holes"]


def _split_longest_edges(V, F, C, n_new):
    """One pass of conforming midpoint subdivision: the ``n_new`` longest (undirected) edges are
    split at their midpoints; a face with 1, 2 or 3 split edges becomes 2, 3 or 4 triangles."""
    E = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1).reshape(-1, 2)
    lo, hi = E.min(1).astype(np.int64), E.max(1).astype(np.int64)
    key = lo * len(V) + hi
    ukey, first, inv = np.unique(key, return_index=True, return_inverse=True)
    ue = np.c_[lo[first], hi[first]]
    length = np.linalg.norm(V[ue[:, 0]] - V[ue[:, 1]], axis=1)
    n_new = min(int(n_new), int((length > 0).sum()))
    split = np.zeros(len(ukey), bool)
    split[np.argpartition(-length, n_new - 1)[:n_new]] = True
    split &= length > 0
    mid = np.full(len(ukey), -1, np.int64)
    mid[split] = len(V) + np.arange(split.sum())
    V2 = np.vstack([V, 0.5 * (V[ue[split, 0]] + V[ue[split, 1]])])
    C2 = None if C is None else np.vstack([C, ((C[ue[split, 0]].astype(float) + C[ue[split, 1]]) / 2).astype(C.dtype)])
    M = mid[inv].reshape(-1, 3)            # midpoint of edge k = (v_k, v_k+1), -1 if not split
    s = M >= 0
    pat = s.sum(1)
    out = [F[pat == 0]]
    # one split edge: rotate it to edge 0 -> (v0, m, v2), (m, v1, v2)
    f1 = np.where(pat == 1)[0]
    if len(f1):
        k = s[f1].argmax(1)
        r = (k[:, None] + np.arange(3)) % 3
        v, m = np.take_along_axis(F[f1], r, 1), M[f1, k]
        out += [np.c_[v[:, 0], m, v[:, 2]], np.c_[m, v[:, 1], v[:, 2]]]
    # two split edges: rotate the unsplit one to edge 2 -> (m01, v1, m12), (v0, m01, m12), (v0, m12, v2)
    f2 = np.where(pat == 2)[0]
    if len(f2):
        j = (~s[f2]).argmax(1)
        r = (j[:, None] + 1 + np.arange(3)) % 3
        v, m = np.take_along_axis(F[f2], r, 1), np.take_along_axis(M[f2], r, 1)
        out += [np.c_[m[:, 0], v[:, 1], m[:, 1]], np.c_[v[:, 0], m[:, 0], m[:, 1]], np.c_[v[:, 0], m[:, 1], v[:, 2]]]
    f3 = np.where(pat == 3)[0]
    if len(f3):
        v, m = F[f3], M[f3]
        out += [np.c_[v[:, 0], m[:, 0], m[:, 2]], np.c_[m[:, 0], v[:, 1], m[:, 1]],
                np.c_[m[:, 2], m[:, 1], v[:, 2]], np.c_[m[:, 0], m[:, 1], m[:, 2]]]
    return V2, np.vstack(out), C2


def densify(V, F, C, n_target: int, noise_mm: float, rng) -> tuple:
    """Subdivide (``_split_longest_edges`` passes) until ``n_target`` vertices, adding sensor noise
    N(0, ``noise_mm``) along the vertex normal after each pass (one draw per distinct position)."""
    import trimesh

    V, F = np.asarray(V, float), np.asarray(F, np.int64)
    while len(V) < n_target:
        n_edges = len(F) * 3 // 2
        V, F, C = _split_longest_edges(V, F, C, min(n_target - len(V), n_edges))
        N = trimesh.Trimesh(V, F, process=False).vertex_normals
        _, first, pinv = np.unique(V, axis=0, return_index=True, return_inverse=True)
        d = rng.normal(0.0, noise_mm, len(first))[pinv.ravel()]
        V = V + N[first][pinv.ravel()] * d[:, None]
    return V, F, C


def make_probes(sizes_m, out: Path, seed: int = 0) -> dict:
    """Demo head (seed ``seed``, scan 0, in mm) densified to each size (M vertices): binary PLY."""
    import trimesh

    from pipeline.core.io import load_mesh

    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    base = None
    for s in sizes_m:
        p = out / f"probe_{s:g}M.ply"
        paths[s] = p
        if p.exists():
            continue
        if base is None:
            demo = out / "demo"
            if not (demo / "scans" / "s000" / "status.json").exists():
                subprocess.run([str(Path(sys.executable).with_name("scan3dmm")), "demo-data", "--out", str(demo),
                                "--n", "1", "--seed", str(seed), "-q"], check=True)
            st = json.loads((demo / "scans" / "s000" / "status.json").read_text())
            base = load_mesh(demo / "scans" / "s000" / st["outputs"]["mesh"])
            base.vertices = np.asarray(base.vertices) * {"mm": 1.0, "cm": 10.0, "m": 1000.0}[st["metrics"]["unit"]]
        V, F = np.asarray(base.vertices), np.asarray(base.faces)
        C = np.asarray(base.visual.vertex_colors)
        V, F, C = densify(V, F, C, int(s * 1e6), 0.05, np.random.default_rng(seed + 1))
        tm = trimesh.Trimesh(V, F, vertex_colors=C, process=False)
        tmp = p.with_suffix(".tmp.ply")
        tm.export(tmp)
        tmp.replace(p)
        print(f"probe {s:g}M: {len(V)} vertices, {len(F)} faces -> {p}", flush=True)
    return paths


def run_stage(cmd: list[str], log: Path, timeout: float) -> dict:
    """One stage as a subprocess: wall seconds, peak RSS (MB), exit code."""
    timev = Path("/usr/bin/time")
    full = ([str(timev), "-v"] if timev.exists() else []) + cmd
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    with open(log, "w") as fh:
        try:
            rc = subprocess.run(full, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    sec = time.perf_counter() - t0
    txt = log.read_text(errors="replace")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", txt)
    if m:
        rss = int(m.group(1)) / 1024
    else:  # RUSAGE_CHILDREN is a running maximum: only meaningful when it grew
        rss = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before) / 1024
    return {"seconds": round(sec, 1), "peak_rss_mb": round(rss), "rc": rc}


def _status(folder: Path) -> dict:
    try:
        return json.loads((folder / "status.json").read_text())
    except (OSError, ValueError):
        return {}


def run_chain(scan: Path, work: Path, exe: str, stages, timeout: float) -> dict:
    sid = "probe"
    work.mkdir(parents=True, exist_ok=True)
    res = {}
    prev = None
    for stage in stages:
        out = work / stage
        if stage == "clean":
            cmd = [exe, "clean", str(scan), "--out", str(out), "--id", sid, "--record-failure", "-q"]
        else:
            cmd = [exe, stage, str(prev / "status.json"), "--out", str(out), "--id", sid, "--record-failure", "-q"]
        r = run_stage(cmd, work / f"{stage}.log", timeout)
        st = _status(out)
        r["ok"] = bool(st.get("ok")) and r["rc"] == 0
        if not r["ok"]:
            r["reason"] = st.get("reason") or f"exit {r['rc']}"
        if stage == "clean" and st:
            q = st.get("metrics", {}).get("qa_after", {})
            r["defects_left"] = {k: q.get(k) for k in QUALITY}
            r["n_vertices"] = st.get("metrics", {}).get("n_vertices")
        res[stage] = r
        print(f"  {stage}: {r}", flush=True)
        if not r["ok"]:
            break
        prev = out
    return res


def baseline_exe(rev: str, where: Path) -> str:
    """``scan3dmm`` of the landed revision: a git worktree run with this venv's python."""
    if not (where / "pipeline").exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), rev], check=True)
    wrapper = where / "scan3dmm_baseline"
    wrapper.write_text(f"#!/bin/sh\ncd {where} && exec env PYTHONPATH={where} {sys.executable} -m pipeline.cli \"$@\"\n")
    wrapper.chmod(0o755)
    return str(wrapper)


def ratios(rows, key):
    """Growth per doubling of the vertex count between consecutive sizes: (t2/t1)^(1/log2(n2/n1))."""
    out = []
    for a, b in zip(rows, rows[1:]):
        if a.get(key) and b.get(key):
            out.append(round((b[key] / a[key]) ** (1 / np.log2(b["n"] / a["n"])), 2))
        else:
            out.append(None)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[0.1, 0.5, 1, 2, 5], help="M vertices")
    ap.add_argument("--stages", nargs="+", default=["clean", "landmarks", "wrap", "texture"])
    ap.add_argument("--baseline-rev", default="d7af7d2", help="landed clean to compare against")
    ap.add_argument("--baseline-max", type=float, default=1.0, help="run the baseline clean up to this size (M)")
    ap.add_argument("--work", default="/tmp/scale/bench")
    ap.add_argument("--timeout", type=float, default=1800)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench" / "scale"))
    args = ap.parse_args(argv)

    work = Path(args.work)
    probes = make_probes(args.sizes, work / "probes")
    exe = str(Path(sys.executable).with_name("scan3dmm"))
    base_exe = baseline_exe(args.baseline_rev, work / "baseline_tree") if args.baseline_max > 0 else None
    rows = []
    for s in args.sizes:
        print(f"size {s:g}M", flush=True)
        row = {"size_m": s, "new": run_chain(probes[s], work / f"new_{s:g}M", exe, args.stages, args.timeout)}
        if base_exe and s <= args.baseline_max:
            row["landed"] = run_chain(probes[s], work / f"landed_{s:g}M", base_exe, ["clean"], args.timeout)
        import trimesh  # noqa: F401 - vertex count of the probe from its header

        with open(probes[s], "rb") as fh:
            head = fh.read(400).decode("latin-1")
        row["n_vertices_raw"] = int(re.search(r"element vertex (\d+)", head).group(1))
        tot = [v for v in row["new"].values()]
        row["new_total_seconds"] = round(sum(v["seconds"] for v in tot), 1)
        row["new_peak_rss_mb"] = max(v["peak_rss_mb"] for v in tot)
        rows.append(row)
    out = Path(args.out)
    result = {"benchmark": "scale", "stages": args.stages, "baseline_rev": args.baseline_rev,
              "target": {"total_seconds": 180, "peak_rss_mb": 4096, "size_m": 5},
              "load_average": os.getloadavg(), "rows": rows}
    from pipeline.core.io import write_text

    write_text(out.with_suffix(".json"), json.dumps(result, indent=1))
    write_text(out.with_suffix(".md"), table(result))
    print(table(result))
    return 0


def table(result) -> str:
    rows = result["rows"]
    stages = result["stages"]
    lines = ["# Scale benchmark: clean -> landmarks -> wrap -> texture", "",
             f"Probe scans: one demo head densified (conforming midpoint subdivision + noise), its defects kept. "
             f"Each stage a `scan3dmm` subprocess; peak RSS from `/usr/bin/time -v`. Landed clean = "
             f"`{result['baseline_rev']}`. Load average at the end {result['load_average'][0]:.1f} on 2 cores "
             f"(shared machine: wall times are inflated by the load).", ""]
    hdr = "| vertices | " + " | ".join(f"{s} s / MB" for s in stages) + " | total s | peak MB | landed clean s / MB | defects left (new) | defects left (landed) |"
    lines += [hdr, "|" + "---|" * (hdr.count("|") - 1)]

    def dl(d):
        if not d:
            return "-"
        keys = ["floating_components", "small_holes", "non_manifold_edges", "non_manifold_vertices",
                "duplicate_vertices", "degenerate_faces", "inconsistent_normals"]
        bad = {k: d[k] for k in keys if d.get(k)}
        return (", ".join(f"{k} {v}" for k, v in bad.items()) or "none") + f" ({d.get('components')} comp.)"

    for r in rows:
        cells = []
        for s in stages:
            v = r["new"].get(s)
            cells.append(f"{v['seconds']:.0f} / {v['peak_rss_mb']}" + ("" if v["ok"] else " FAIL") if v else "-")
        lc = r.get("landed", {}).get("clean")
        lines.append(f"| {r['n_vertices_raw'] / 1e6:.2f} M | " + " | ".join(cells)
                     + f" | {r['new_total_seconds']:.0f} | {r['new_peak_rss_mb']} | "
                     + (f"{lc['seconds']:.0f} / {lc['peak_rss_mb']}" if lc else "-") + " | "
                     + dl(r["new"].get("clean", {}).get("defects_left")) + " | "
                     + (dl(lc.get("defects_left")) if lc else "-") + " |")
    lines += ["", "Growth per doubling of the vertex count (between consecutive sizes; 2.0 = linear):", ""]
    series = {}
    for s in stages + ["total"]:
        pts_t, pts_m = [], []
        for r in rows:
            if s == "total":
                pts_t.append({"n": r["n_vertices_raw"], "v": r["new_total_seconds"]})
                pts_m.append({"n": r["n_vertices_raw"], "v": r["new_peak_rss_mb"]})
            elif s in r["new"]:
                pts_t.append({"n": r["n_vertices_raw"], "v": r["new"][s]["seconds"]})
                pts_m.append({"n": r["n_vertices_raw"], "v": r["new"][s]["peak_rss_mb"]})
        series[s] = (ratios(pts_t, "v"), ratios(pts_m, "v"))
    lt = [{"n": r["n_vertices_raw"], "v": r["landed"]["clean"]["seconds"]} for r in rows if "landed" in r]
    lm = [{"n": r["n_vertices_raw"], "v": r["landed"]["clean"]["peak_rss_mb"]} for r in rows if "landed" in r]
    series["landed clean"] = (ratios(lt, "v"), ratios(lm, "v"))
    steps = [f"{a['n_vertices_raw'] / 1e6:.1f}->{b['n_vertices_raw'] / 1e6:.1f} M" for a, b in zip(rows, rows[1:])]
    lines += ["| stage | time x per doubling (" + ", ".join(steps) + ") | memory x per doubling |", "|---|---|---|"]
    for s, (t, m) in series.items():
        lines.append(f"| {s} | {', '.join('-' if x is None else str(x) for x in t)} | "
                     f"{', '.join('-' if x is None else str(x) for x in m)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
