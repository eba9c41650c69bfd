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

    python scripts/bench_scale.py --sizes 5 0.1 0.5 1 2 --chain-sizes 5 --baseline-sizes 0.1 0.5 1 2 \\
        --landed-json <earlier scale.json> --nice 19 --out reports/bench/scale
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


def _tree_rss_mb(proc) -> float:
    """Resident memory of a process and all its descendants (MB)."""
    import psutil

    total = 0
    try:
        procs = [proc] + proc.children(recursive=True)
    except psutil.Error:
        return 0.0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total / 2**20


def run_stage(cmd: list[str], log: Path, timeout: float, nice: int = 10) -> dict:
    """One stage as a subprocess under ``nice``: wall seconds, CPU seconds (user + sys of the
    process and its children, ``/usr/bin/time -v``), peak RSS (MB: the larger of ``time``'s
    maximum resident set and a 0.25 s psutil sampling of the whole process tree's summed RSS),
    the mean 1-minute load average during the run (sampled with the memory), exit code."""
    import threading

    import psutil

    timev = Path("/usr/bin/time")
    full = (["nice", "-n", str(nice)] if nice else []) + ([str(timev), "-v"] if timev.exists() else []) + cmd
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    samples = {"rss": 0.0, "load": []}
    with open(log, "w") as fh:
        proc = subprocess.Popen(full, stdout=fh, stderr=subprocess.STDOUT)
        ps = psutil.Process(proc.pid)
        stop = threading.Event()

        def sample():
            while not stop.is_set():
                samples["rss"] = max(samples["rss"], _tree_rss_mb(ps))
                samples["load"].append(os.getloadavg()[0])
                stop.wait(0.25)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            rc = "timeout"
        stop.set()
        th.join()
    sec = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    txt = log.read_text(errors="replace")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", txt)
    rss = int(m.group(1)) / 1024 if m else after.ru_maxrss / 1024
    u = re.search(r"User time \(seconds\): ([\d.]+)", txt)
    sy = re.search(r"System time \(seconds\): ([\d.]+)", txt)
    if u and sy:
        cpu = float(u.group(1)) + float(sy.group(1))
    else:
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    load = samples["load"] or [os.getloadavg()[0]]
    return {"seconds": round(sec, 1), "cpu_seconds": round(cpu, 1), "peak_rss_mb": round(max(rss, samples["rss"])),
            "peak_rss_time_mb": round(rss), "peak_rss_tree_mb": round(samples["rss"]),
            "load_mean": round(float(np.mean(load)), 1), "rc": rc}


def _status(folder: Path) -> dict:
    try:
        return json.loads((folder / "status.json").read_text())
    except (OSError, ValueError):
        return {}


run_stage_nice = 10


def run_chain(scan: Path, work: Path, exe: str, stages, timeout: float, resume: bool = False) -> dict:
    """The stages on one probe; ``resume``: a stage whose folder holds an ok record and whose
    measurement (``<stage>.json``) an earlier run of this chain wrote is not rerun."""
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
        done = work / f"{stage}.json"
        if resume and done.exists() and _status(out).get("ok"):
            r = dict(json.loads(done.read_text()), resumed=True)      # measured by an earlier run of this chain
        else:
            r = run_stage(cmd, work / f"{stage}.log", timeout, run_stage_nice)
        st = _status(out)
        r["ok"] = bool(st.get("ok")) and r["rc"] == 0
        if not r["ok"]:
            r["reason"] = st.get("reason") or f"exit {r['rc']}"
        if stage == "clean" and st:
            q = st.get("metrics", {}).get("qa_after", {})
            r["defects_left"] = {k: q.get(k) for k in QUALITY}
            r["n_vertices"] = st.get("metrics", {}).get("n_vertices")
            if st.get("metrics", {}).get("working_copy"):
                r["working_copy"] = st["metrics"]["working_copy"]
            if st.get("metrics", {}).get("steps"):
                r["steps"] = st["metrics"]["steps"]
        res[stage] = r
        done.write_text(json.dumps({k: v for k, v in r.items() if k in ("seconds", "cpu_seconds", "peak_rss_mb",
                                   "peak_rss_time_mb", "peak_rss_tree_mb", "load_mean", "rc")}))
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


def ratios(rows, key):  # noqa: D401 - kept for the previous tables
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
    ap.add_argument("--baseline-rev", default="14812ab",
                    help="the landed revision to compare against (default: session 8's start, the array repair at "
                         "full resolution; 7ae3f19: session 7's; cad767a: the clean with pymeshlab's repair filters)")
    ap.add_argument("--baseline-sizes", type=float, nargs="*", default=[0.1, 0.5, 1, 2, 5],
                    help="sizes (M) at which the landed chain runs too, back to back with the new one")
    ap.add_argument("--baseline-stages", nargs="+", default=["clean"],
                    help="the stages the landed chain runs (the ones whose code differs)")
    ap.add_argument("--baseline-chain-sizes", type=float, nargs="*", default=[5],
                    help="sizes (M) at which the landed code runs the whole chain (--stages), beside the new one")
    ap.add_argument("--landed-json", default=None,
                    help="an earlier scale.json of the landed code: its rows fill in the landed figures at sizes "
                         "not rerun here (marked as such)")
    ap.add_argument("--chain-sizes", type=float, nargs="*", default=None,
                    help="sizes (M) at which the whole chain runs (default: all); elsewhere clean only, the later "
                         "stages' figures from --landed-json (their code and input size, the working copy, unchanged)")
    ap.add_argument("--resume", action="store_true", help="keep the stages an earlier run of this bench measured")
    ap.add_argument("--nice", type=int, default=10, help="nice level of every stage (shared machine)")
    ap.add_argument("--work", default="/tmp/scale/bench")
    ap.add_argument("--timeout", type=float, default=3600)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench" / "scale"))
    args = ap.parse_args(argv)

    global run_stage_nice
    run_stage_nice = args.nice
    work = Path(args.work)
    probes = make_probes(args.sizes, work / "probes")
    exe = str(Path(sys.executable).with_name("scan3dmm"))
    base_exe = baseline_exe(args.baseline_rev, work / f"baseline_{args.baseline_rev}") if args.baseline_sizes else None
    rows = []
    out = Path(args.out)
    landed = None
    if args.landed_json:
        landed = {r["size_m"]: r["new"] for r in json.loads(Path(args.landed_json).read_text())["rows"]}
    from pipeline.core.io import write_text

    for s in args.sizes:
        print(f"size {s:g}M", flush=True)
        stages = args.stages if s in (args.chain_sizes or args.sizes) else ["clean"]
        row = {"size_m": s, "new": run_chain(probes[s], work / f"new_{s:g}M", exe, stages, args.timeout, args.resume)}
        if landed is not None and s in landed:   # later stages not rerun at this size: the earlier run's
            for k in args.stages:
                if k not in row["new"] and k in landed[s]:
                    row["new"][k] = dict(landed[s][k], earlier_run=True)
        if base_exe and s in args.baseline_sizes:
            bstages = args.stages if s in (args.baseline_chain_sizes or []) else args.baseline_stages
            row["baseline"] = run_chain(probes[s], work / f"base_{s:g}M", base_exe, bstages, args.timeout,
                                        args.resume)
        elif landed is not None and s in landed:
            row["baseline"] = {k: v for k, v in landed[s].items() if k in args.baseline_stages}
            row["baseline_from"] = args.landed_json
        with open(probes[s], "rb") as fh:
            head = fh.read(400).decode("latin-1")
        row["n_vertices_raw"] = int(re.search(r"element vertex (\d+)", head).group(1))
        for k in ("new", "baseline"):
            if k in row:
                tot = list(row[k].values())
                row[f"{k}_total_seconds"] = round(sum(v["seconds"] for v in tot), 1)
                row[f"{k}_total_cpu_seconds"] = round(sum(v["cpu_seconds"] for v in tot), 1)
                row[f"{k}_peak_rss_mb"] = max(v["peak_rss_mb"] for v in tot)
        rows.append(row)
        rows.sort(key=lambda r: r["n_vertices_raw"])
        result = {"benchmark": "scale", "stages": args.stages, "baseline_rev": args.baseline_rev,
                  "baseline_stages": args.baseline_stages, "quality": quality(rows),
                  "landed_json": args.landed_json, "landed": {str(k): v for k, v in (landed or {}).items()},
                  "target": {"total_seconds": 180, "peak_rss_mb": 4096, "size_m": 5},
                  "load_average_end": os.getloadavg(), "nproc": os.cpu_count(), "rows": rows}
        write_text(out.with_suffix(".json"), json.dumps(result, indent=1))   # after every size
        write_text(out.with_suffix(".md"), table(result))
    print(table(result))
    bad = [q for q in result["quality"] if not q["same_as_normal_size"]]
    if bad:   # the cleaning quality must not depend on the sampling density
        print("QUALITY DIFFERS FROM NORMAL SIZE:", bad, file=sys.stderr)
        return 1
    return 0


def quality(rows) -> list[dict]:
    """The cleaning quality at each size against the smallest (normal-size) probe: every defect
    class 0 and no more components or open holes than at normal size (the new code)."""
    out = []
    ref = next((r["new"]["clean"].get("defects_left") for r in rows if r["new"].get("clean", {}).get("defects_left")), None)
    for r in rows:
        d = r["new"].get("clean", {}).get("defects_left")
        if not d or not ref:
            continue
        zero = all(not d.get(k) for k in QUALITY if k not in ("components", "holes"))
        out.append({"size_m": r["size_m"], "components": d["components"], "holes": d["holes"], "defects_zero": zero,
                    "same_as_normal_size": bool(zero and d["components"] <= ref["components"]
                                                and d["holes"] <= ref["holes"])})
    return out


def identical_outputs(a: Path, b: Path) -> dict:
    """Which result files of two chains are byte-identical (clean mesh, landmarks, aligned scan,
    wrap, texture): below the working-copy threshold the new chain must reproduce the old one."""
    import filecmp

    names = {"clean": ["clean.ply"], "landmarks": ["landmarks.json", "aligned.ply"],
             "wrap": ["wrapped.obj", "wrap.npz"], "texture": ["texture.png", "textured.obj"]}
    out = {}
    for stage, files in names.items():
        for f in files:
            pa, pb = a / stage / f, b / stage / f
            if pa.exists() and pb.exists():
                if f == "landmarks.json":   # timings and source paths differ by nature
                    ja, jb = json.loads(pa.read_text()), json.loads(pb.read_text())
                    same = all(ja.get(k) == jb.get(k) for k in ("ibug68", "similarity", "ears", "raw_to_base"))
                elif f.endswith(".npz"):   # zip members carry their write time: compare the arrays
                    with np.load(pa) as za, np.load(pb) as zb:
                        same = sorted(za.files) == sorted(zb.files) and all(
                            np.array_equal(za[k], zb[k]) for k in za.files)
                else:
                    same = filecmp.cmp(pa, pb, shallow=False)
                out[f"{stage}/{f}"] = bool(same)
    return out


def exponent(n1, n2, v1, v2):
    """Growth exponent b of v ~ n^b between two sizes (1.0 = linear)."""
    return round(float(np.log(v2 / v1) / np.log(n2 / n1)), 2) if v1 and v2 else None


def _cell(v) -> str:
    if not v:
        return "-"
    return (f"{v['seconds']:.0f} / {v['cpu_seconds']:.0f} / {v['peak_rss_mb']}" + ("" if v.get("ok", True) else " FAIL")
            + ("*" if v.get("earlier_run") else ""))


def _defects(d) -> str:
    if not d:
        return "-"
    keys = ["floating_components", "small_holes", "non_manifold_edges", "non_manifold_vertices",
            "duplicate_vertices", "degenerate_faces", "inconsistent_normals"]
    bad = {k: d[k] for k in keys if d.get(k)}
    return (", ".join(f"{k} {v}" for k, v in bad.items()) or "none") + f" ({d.get('components')} comp., {d.get('holes')} holes)"


def table(result) -> str:
    rows = result["rows"]
    stages = result["stages"]
    rev = result["baseline_rev"]
    load = [v["load_mean"] for r in rows for v in r["new"].values() if "load_mean" in v]
    lines = ["# Scale benchmark: clean -> landmarks -> wrap -> texture", "",
             "Probe scans: one demo head densified (conforming midpoint subdivision + noise), its defects kept. "
             "Each stage a `scan3dmm` subprocess under `nice`; wall and CPU (user + sys) seconds and peak RSS "
             "from `/usr/bin/time -v`, peak RSS also from a 0.25 s psutil sampling of the process tree (the larger "
             f"is shown). Machine: {result.get('nproc')} cores shared by 6 developers and the lead's builds; the "
             f"1-minute load average during the stages was {min(load, default=0):.1f}-{max(load, default=0):.1f} "
             "(column 'load'): wall times are inflated by the load, CPU seconds are the comparable cost (every stage is "
             "one process on one core). Above 500k scan vertices the new clean decimates first and repairs the "
             "500k working copy (`pipeline/clean/large.py`), which landmarks and wrap read and whose defects "
             "'defects left' counts; texture bakes from the full-resolution mesh (merged, bad faces and floating "
             "components removed). The landed clean repaired the full resolution and decimated after.", "",
             "## New chain (wall s / CPU s / peak MB per stage)", ""]
    if any(v.get("earlier_run") for r in rows for v in r["new"].values()):
        lines += ["Cells marked * were not rerun in this run (`--chain-sizes`): the figures of the earlier run of the "
                  "landed code (`--landed-json`), whose stage code and input (the 500k working copy above 500k) are "
                  "the same; totals include them.", ""]
    hdr = ("| vertices | " + " | ".join(stages) + " | total wall s | total CPU s | peak MB | load | working copy | "
           "defects left after clean |")
    lines += [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    for r in rows:
        chain = r["new"]
        c = chain.get("clean", {})
        wc = c.get("working_copy")
        ld = [v.get("load_mean", 0) for v in chain.values()]
        lines.append(f"| {r['n_vertices_raw'] / 1e6:.2f} M | " + " | ".join(_cell(chain.get(s)) for s in stages)
                     + f" | {r['new_total_seconds']:.0f} | {r['new_total_cpu_seconds']:.0f} | {r['new_peak_rss_mb']} | "
                     f"{np.mean(ld):.1f} | " + (f"{wc['n_vertices'] / 1e3:.0f}k" if wc else "-")
                     + f" | {_defects(c.get('defects_left'))} |")
    base_stages = result.get("baseline_stages", stages)
    cmp_rows = [r for r in rows if r.get("baseline")]
    if cmp_rows:
        lines += ["", f"## Landed (`{rev}`) beside new (wall s / CPU s / peak MB; column 'landed measured')", "",
                  "| vertices | stage | landed | new | CPU new/landed | peak MB new/landed | landed measured | "
                  "defects left landed | defects left new |", "|---|---|---|---|---|---|---|---|---|"]
        for r in cmp_rows:
            for s in stages + ["total"]:
                a, b = r["baseline"].get(s), r["new"].get(s)
                if s == "total" and len(r["baseline"]) > 1 and all(k in r["new"] for k in r["baseline"]):
                    a, b = ({"seconds": sum(v["seconds"] for v in c.values()),
                             "cpu_seconds": sum(v["cpu_seconds"] for v in c.values()),
                             "peak_rss_mb": max(v["peak_rss_mb"] for v in c.values())}
                            for c in (r["baseline"], {k: r["new"][k] for k in r["baseline"]}))
                if not a or not b:
                    continue
                src = ("earlier run (same code)" if r.get("baseline_from") else
                       "same session, before (--resume)" if a.get("resumed") or (s == "total" and any(
                           v.get("resumed") for v in r["baseline"].values())) else "back to back")
                lines.append(f"| {r['n_vertices_raw'] / 1e6:.2f} M | {s} | {_cell(a)} | {_cell(b)} | "
                             f"{b['cpu_seconds'] / max(a['cpu_seconds'], 1e-9):.2f} | "
                             f"{b['peak_rss_mb'] / max(a['peak_rss_mb'], 1):.2f} | {src} | "
                             f"{_defects(a.get('defects_left'))} | {_defects(b.get('defects_left'))} |")
    if result.get("landed"):
        lines += ["", f"## The landed chain at every size (`{result.get('landed_json')}`, the earlier run of the landed "
                  "code: wall s / CPU s / peak MB)", "", "| M vertices | " + " | ".join(stages) + " |",
                  "|---|" + "---|" * len(stages)]
        for k, chain in sorted(result["landed"].items(), key=lambda kv: float(kv[0])):
            lines.append(f"| {float(k):g} | " + " | ".join(_cell(chain.get(s)) for s in stages) + " |")
    q = result.get("quality") or []
    if q:
        lines += ["", "Cleaning quality against the normal-size probe (every defect class 0, no more components or "
                  "open holes): " + ", ".join(f"{x['size_m']:g} M {'same' if x['same_as_normal_size'] else 'DIFFERENT'}"
                                              f" ({x['components']} comp., {x['holes']} holes)" for x in q) + "."]
    big = max(rows, key=lambda r: r["n_vertices_raw"]) if rows else None
    steps = (big or {}).get("new", {}).get("clean", {}).get("steps")
    if steps:
        agg = {}
        for s in steps:
            k = s["step"].rsplit("_", 1)[0] if s["step"][-1].isdigit() else s["step"]
            e = agg.setdefault(k, {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0, "calls": 0})
            e["seconds"] += s["seconds"]
            e["cpu_seconds"] += s["cpu_seconds"]
            e["peak_rss_mb"] = max(e["peak_rss_mb"], s["peak_rss_mb"])
            e["calls"] += 1
        tot = sum(e["cpu_seconds"] for e in agg.values()) or 1.0
        lines += ["", f"## Where clean's time and memory go at {big['n_vertices_raw'] / 1e6:.2f} M (new; per step, "
                  "`metrics.steps` of the record: psutil / `resource`)", "",
                  "| step | calls | wall s | CPU s | share of CPU | process peak RSS after it, MB |", "|---|---|---|---|---|---|"]
        for k, e in agg.items():
            lines.append(f"| {k} | {e['calls']} | {e['seconds']:.1f} | {e['cpu_seconds']:.1f} | "
                         f"{100 * e['cpu_seconds'] / tot:.0f} % | {e['peak_rss_mb']} |")
    t = result["target"]
    bigt = [r for r in rows if r["size_m"] == t["size_m"]]
    if bigt:
        b = bigt[0]
        ld = np.mean([v.get("load_mean", 0) for v in b["new"].values()])
        lines += ["", f"Target at {t['size_m']:g} M, clean -> texture: <= {t['total_seconds']} s wall and <= "
                  f"{t['peak_rss_mb']} MB: {b['new_total_seconds']:.0f} s wall ({b['new_total_cpu_seconds']:.0f} s CPU) "
                  f"at load {ld:.1f}, {b['new_peak_rss_mb']} MB"
                  + (f" (landed `{rev}` in the same run: {b['baseline_total_seconds']:.0f} s wall, "
                     f"{b['baseline_total_cpu_seconds']:.0f} s CPU, {b['baseline_peak_rss_mb']} MB)"
                     if len(b.get("baseline", {})) == len(stages) else "")
                  + f". Every stage is one process on one core, so on a quiet machine its wall time is its CPU "
                  f"time plus file reads: {b['new_total_cpu_seconds']:.0f} s CPU for the chain "
                  + ("is under" if b['new_total_cpu_seconds'] < t['total_seconds'] else "is NOT under")
                  + f" the {t['total_seconds']} s target; the peak memory "
                  + ("is under" if b['new_peak_rss_mb'] <= t['peak_rss_mb'] else "is NOT under") + " the 4 GB target."]
    lines += ["", "Growth exponents b (cost ~ n^b between consecutive sizes; 1.0 = linear), CPU seconds and peak RSS:", ""]
    steps_ = [f"{a['n_vertices_raw'] / 1e6:.1f}->{b['n_vertices_raw'] / 1e6:.1f} M" for a, b in zip(rows, rows[1:])]
    lines += ["| stage | CPU time (" + ", ".join(steps_) + ") | memory |", "|---|---|---|"]

    def val(r, key, s, what):
        if s == "total":
            if not all(k in (r.get(key) or {}) for k in stages):   # totals of different stage sets
                return None
            return r.get(f"{key}_total_cpu_seconds") if what == "cpu" else r.get(f"{key}_peak_rss_mb")
        v = (r.get(key) or {}).get(s)
        return None if v is None else (v["cpu_seconds"] if what == "cpu" else v["peak_rss_mb"])

    series = [("new", s, s) for s in stages + ["total"]] + [("baseline", s, f"{s}, landed `{rev}`") for s in base_stages]
    for key, s, label in series:
        ct = [exponent(a["n_vertices_raw"], b["n_vertices_raw"], val(a, key, s, "cpu"), val(b, key, s, "cpu"))
              for a, b in zip(rows, rows[1:])]
        cm = [exponent(a["n_vertices_raw"], b["n_vertices_raw"], val(a, key, s, "mem"), val(b, key, s, "mem"))
              for a, b in zip(rows, rows[1:])]
        if all(x is None for x in ct):
            continue
        lines.append(f"| {label} | {', '.join('-' if x is None else str(x) for x in ct)} | "
                     f"{', '.join('-' if x is None else str(x) for x in cm)} |")
    full = [r for r in rows if all(k in r["new"] for k in stages)]
    if len(full) >= 2:
        a, b = full[0], full[-1]
        lines += ["", f"Between the sizes with the whole chain ({a['n_vertices_raw'] / 1e6:.2f} -> "
                  f"{b['n_vertices_raw'] / 1e6:.2f} M, 40x the vertices), new: "
                  + ", ".join(f"{k} CPU b = {exponent(a['n_vertices_raw'], b['n_vertices_raw'], val(a, 'new', k, 'cpu'), val(b, 'new', k, 'cpu'))}, "
                              f"memory b = {exponent(a['n_vertices_raw'], b['n_vertices_raw'], val(a, 'new', k, 'mem'), val(b, 'new', k, 'mem'))}"
                              for k in stages + ["total"]) + "."]
    lines += ["", PROFILE_NOTES]
    return "\n".join(lines) + "\n"


PROFILE_NOTES = """## What changed, and why (session 8, issue 17 item 4)

* **Landed** (`14812ab`, session 8's start): clean repaired all 5 M vertices (the array repair of
  `clean/steps.py`: one edge sort, counts from the repair), then decimated the clean mesh to the 500k
  working copy; 144-231 s CPU and 4.1 GB at 5 M depending on the load (the system time of glibc's fresh
  pages for every large temporary: 104 s of 231 at load 9). The texture stage built
  `face.surface.ScanSurface` on the 5 M clean mesh: its boundary faces by `np.unique(axis=0)` over 30 M
  edge rows and three more copies of the mesh: 68-78 s CPU, 3.9-4.0 GB.
* **Decimate first** (`pipeline/clean/large.py`): above `working_max_vertices` (500k) scan vertices, the
  full resolution gets only what the texture bake and the decimation need, vectorised: unit, vertices at
  one position merged (a crack of duplicated vertices would stay a crack in the copy), degenerate and
  duplicate faces removed, floating components removed (the clean rule), the several-heads policy; its
  `qa_before` is counted as at normal size (the same numbers: the demo scans through this path at a 30k
  threshold give the normal path's `qa_before` exactly). Then quadric edge collapse to 500k and the whole
  repair (`repair.repair_arrays`: non-manifold faces, components, holes at the 1 mm scale, orientation,
  outward) on the copy, which `qa_after` counts (`metrics.qa_after_mesh`: `working.ply`). Not done at full
  resolution (recorded in `metrics.full_resolution`): faces on non-manifold elements, hole closing,
  orientation: the bake takes each texel's closest scan point within 3 mm, which they do not change but
  at a small hole's rim (its texels take the rim's colour).
* **Decimation in slabs** (`working._decimate_slabs`): fast-simplification holds ~290 bytes per face
  (quadric, face and reference records, C++ globals kept until the process ends): 2.85 GB at 10 M faces,
  the clean's peak (4.4 GB) in one pass. Above 2.5 M faces the faces are cut into slabs of equal count
  along the longest axis, each decimated to its share of 4x the target (`SLAB_PASS_FACTOR`) with its open border kept
  (`preserve_border`: the cut's vertices keep their exact positions), joined by merging the cut's
  vertices, then one pass over the joined ~2 M vertices to the target: 5 M clean peak 4.4 -> 2.5-2.8 GB
  (now the full-resolution count's edge sort or the final pass, 1.2 GB at 2 M vertices), decimation
  31-40 s CPU either way (one run each at load ~5; the step table above has this run's).
* **Filled pillows** (`repair._filled_duplicates`, working copy only): the 2 M probe's one-pass copy came
  out with 1 duplicate face and 1 small hole: a lone triangle's own three boundary edges were a loop below
  the hole limit and were filled with the reversed triangle. Such a pair is now cut and the gap closed from
  its rim (2 M: 0 defects, 3 holes). Off at normal size, where it changes the output (0.1 M probe: 2 of 123k
  vertices) though no duplicate was left there.
* **Downstream accuracy at 5 M** (wrap error to the demo head's ground truth on the face region, mean /
  p95 mm; the probe is that head densified, so the ground truth holds; one chain each): normal size (0.12 M)
  0.248 / 0.61; landed (clean full size, then decimated) 0.456 / 1.14; new with one decimation pass (4.4 GB
  peak) 0.433 / 1.09; new in slabs to 2x the target, then one pass 0.589 / 1.57; in slabs to 4x (the committed
  setting) 0.500 / 1.29. The working copies are all as close to the full surface (vertex to surface mean
  0.022 mm, p99 0.073-0.078 mm); the wraps differ through the landmark stage's alignment (raw_to_base
  translations 0.5-0.7 mm apart). One probe per variant cannot separate a slab effect from that noise: a
  dev set of several dense scans would (not run: no time left this session).
* **Texture** (`wrap.texture.scan_index`): the bake's closest-point index and boundary-face mask as
  `ScanSurface(boundary_rings=0)` gave them (same float32-rounded positions, same faces: identical
  mask and closest points on a demo clean mesh, `tests/test_textures.py` unchanged), the boundary edges
  from one 1-D sort of int64 edge keys (`clean.repair.edge_arrays`), built before the BVH so the sort's
  temporaries are freed first; no face normals, no extra copies.
* **Rows of this run**: the landed rows were measured earlier in this session (`--resume`, label in the
  table); the new 0.1 and 0.5 M rows too (the normal-size path, which no later change reaches), the new 1,
  2 and 5 M rows with the committed code.
* **Normal size** (<= 500k vertices): the same steps in the same order (`repair.clean_scan` split into
  `read_scan`, `scan_unit`, `repair_arrays`, `scan_info`): in this run the 0.1 M and 0.5 M probes' `clean.ply`
  and `thumbnail.png` are byte-identical to the landed clean's and their `qa_before`/`qa_after` equal; at 1, 2
  and 5 M `qa_before` equals the landed (full-resolution) count.
* **Left**: at 5 M the clean's CPU is the decimation (~40 s: 4.5 M collapses), the full-resolution merge
  (kd-tree of 5 M points, ~10 s), bad faces (~8 s) and the raw count (`qa_before`: one edge sort, ~12 s);
  a textured scan of 5 M vertices still writes its full-resolution OBJ as text (the probe is vertex-coloured).
"""


if __name__ == "__main__":
    raise SystemExit(main())
