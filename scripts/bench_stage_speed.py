#!/usr/bin/env python3
"""Benchmark: CPU seconds of every per-scan stage, landed code (baseline) against this tree.

Issue 14: the 40-scan demo build (README command 1) must finish in <= 20 min on the 2-core
machine; the per-scan stages are most of it. This script runs each per-scan stage's real
command line (the workflow's own, from ``snakemake -n -p`` on this tree's Snakefile, so the
defaults of ``config/`` are the build's) twice per scan: once on the baseline code (a git
worktree of an earlier commit, ``--base``, put first on ``PYTHONPATH``) and once on this tree,
on the same inputs (a reference chain made once with the baseline code), interleaved and
alternating which goes first, ``--repeats`` times. Each run is a fresh process, as a Snakemake
job is, so its CPU (user + sys of the process and its children, ``os.wait4``) includes the
imports; the figure is the median over the repeats, summed over the scans.

Outputs are compared file by file (the two sides' output folders of each stage): identical
bytes, else per kind: meshes (OBJ / PLY) max vertex difference (mm; same vertex count), PNG
PSNR (dB), JSON (run-time fields ``timings`` / ``seconds`` left out: a JSON equal but for them
counts as identical) / NPZ max absolute numeric difference; ``status.json`` files are skipped
(timings). Scans: the demo dataset's (seed 0 of the build); the settings changed here were
chosen on s000-s001 (dev), the table is measured on ``--scans`` (default s002 s003, report).

Writes ``reports/bench/stage_speed.json`` and ``.md``.

    git worktree add /tmp/base <commit>
    nice -n 19 python scripts/bench_stage_speed.py --base /tmp/base --work /tmp/stage_speed
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core.io import write_json, write_text  # noqa: E402

# Per-scan rules in data-flow order (export_head last: it reads stabilize and texture).
STAGES = ("demo_scan", "clean", "landmarks", "wrap", "stabilize", "texture", "export_head")


def workflow_commands(scan: str, work: Path) -> dict[str, list[str]]:
    """The shell command of every per-scan rule for ``scan`` (``snakemake -n -p -F`` on this
    tree's Snakefile in ``work``), as argument lists without the log redirection."""
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "config").exists():
        shutil.copytree(ROOT / "config", work / "config")
    snakemake = Path(sys.executable).with_name("snakemake")
    out = subprocess.run([str(snakemake), "-s", str(ROOT / "Snakefile"), "--directory", str(work), "-n", "-p", "-F",
                          "--cores", "1", f"results/export/{scan}/status.json"],
                         capture_output=True, text=True, cwd=work, env=dict(os.environ, PATH=f"{snakemake.parent}:{os.environ['PATH']}"))
    if out.returncode != 0:
        raise SystemExit(f"snakemake dry run in {work} failed:\n{out.stderr[-2000:]}")
    cmds, rule = {}, None
    for line in out.stdout.splitlines():
        m = re.match(r"^(?:local)?rule (\w+):", line.strip())
        if m:
            rule = m.group(1)
        if line.startswith("Shell command: ") and rule in STAGES:
            argv = shlex.split(line[len("Shell command: "):])
            cut = next(i for i, a in enumerate(argv) if a.startswith(">"))
            cmds[rule] = argv[:cut]
    missing = set(STAGES) - set(cmds)
    if missing:
        raise SystemExit(f"no command found for {sorted(missing)} in the dry run")
    return cmds


def with_out(argv: list[str], out: Path) -> list[str]:
    a = list(argv)
    a[a.index("--out") + 1] = str(out)
    return a


def run(argv: list[str], code: Path, cwd: Path, log: Path) -> float:
    """Run ``scan3dmm`` ARGV on the code tree ``code``; returns CPU seconds (user + sys)."""
    env = dict(os.environ, PYTHONPATH=str(code), PYOPENGL_PLATFORM="egl", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.argv[0] = 'scan3dmm'; sys.exit(main())",
           *argv[1:]]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} on {code} failed (exit {p.returncode}); see {log}")
    return ru.ru_utime + ru.ru_stime


def record_of(stage: str, out: Path, scan: str) -> Path:
    """The stage record a command with ``--out out`` writes (demo-data: a dataset folder)."""
    return out / "scans" / scan / "status.json" if stage == "demo_scan" else out / "status.json"


def check_ok(record: Path) -> None:
    st = json.loads(record.read_text()) if record.exists() else {"ok": False, "reason": "no record written"}
    if not st.get("ok"):
        raise SystemExit(f"{record}: stage failed: {st.get('reason')}")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _mesh_vertices(path: Path) -> np.ndarray:
    import trimesh

    m = trimesh.load(str(path), process=False, force="mesh")
    return np.asarray(m.vertices, float)


RUN_TIME_KEYS = ("timings", "seconds")   # how long a run took: differs between any two runs


def _numbers(obj) -> list[float]:
    """The numbers of a JSON value in order, the run-time fields (``RUN_TIME_KEYS``) left out."""
    if isinstance(obj, dict):
        return [x for k, v in obj.items() if k not in RUN_TIME_KEYS for x in _numbers(v)]
    if isinstance(obj, list):
        return [x for v in obj for x in _numbers(v)]
    return [float(obj)] if isinstance(obj, (int, float)) and not isinstance(obj, bool) else []


def compare_outputs(a: Path, b: Path) -> dict:
    """File-by-file comparison of two output folders (``status.json`` skipped)."""
    res = {"files": 0, "identical": 0, "differ": {}}
    for fa in sorted(p for p in a.rglob("*") if p.is_file() and p.name != "status.json" and ".tmp" not in p.name):
        rel = fa.relative_to(a)
        fb = b / rel
        res["files"] += 1
        if not fb.exists():
            res["differ"][str(rel)] = "missing in the new output"
            continue
        if _sha(fa) == _sha(fb):
            res["identical"] += 1
            continue
        ext = fa.suffix.lower()
        try:
            if ext in (".obj", ".ply", ".stl", ".off"):
                va, vb = _mesh_vertices(fa), _mesh_vertices(fb)
                what = (f"max vertex difference {np.abs(va - vb).max():.3g}" if va.shape == vb.shape
                        else f"vertex counts {len(va)} vs {len(vb)}")
            elif ext == ".png":
                import cv2

                ia = cv2.imread(str(fa), cv2.IMREAD_UNCHANGED).astype(float)
                ib = cv2.imread(str(fb), cv2.IMREAD_UNCHANGED).astype(float)
                mse = float(((ia - ib) ** 2).mean()) if ia.shape == ib.shape else float("nan")
                what = ("pixels identical (PNG bytes differ)" if mse == 0 else
                        f"PSNR {10 * np.log10(255.0 ** 2 / mse):.1f} dB, {(ia != ib).any(-1).mean() * 100 if ia.ndim == 3 else (ia != ib).mean() * 100:.3f}% of pixels differ")
            elif ext == ".json":
                na, nb = _numbers(json.loads(fa.read_text())), _numbers(json.loads(fb.read_text()))
                if len(na) != len(nb):
                    what = "different structure"
                elif na == nb:
                    res["identical"] += 1   # equal but for the run-time fields
                    continue
                else:
                    what = f"max numeric difference {np.abs(np.subtract(na, nb)).max():.3g}"
            elif ext == ".npz":
                za, zb = np.load(fa, allow_pickle=False), np.load(fb, allow_pickle=False)
                d = [float(np.abs(za[k].astype(float) - zb[k].astype(float)).max()) for k in za.files
                     if za[k].dtype.kind in "fiub" and za[k].shape == zb[k].shape and za[k].size]
                what = f"max array difference {max(d) if d else float('nan'):.3g}"
            else:
                what = "bytes differ"
        except Exception as exc:  # a comparison that cannot be made is reported, not fatal
            what = f"bytes differ ({type(exc).__name__}: {exc})"
        res["differ"][str(rel)] = what
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="worktree of the baseline commit (git worktree add DIR COMMIT)")
    ap.add_argument("--work", default="/tmp/stage_speed", help="scratch folder (reference chain, outputs)")
    ap.add_argument("--scans", nargs="+", default=["s002", "s003"], help="demo scans (report set; dev was s000 s001)")
    ap.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench" / "stage_speed"))
    ap.add_argument("--l-table", help="optional markdown file with the landmark helper's own table, appended")
    args = ap.parse_args()
    base, work = Path(args.base).resolve(), Path(args.work).resolve()
    ref = work / "ref"
    if not (base / "pipeline" / "cli.py").exists():
        raise SystemExit(f"{base}: not a scan3dmm tree (no pipeline/cli.py)")
    base_commit = subprocess.run(["git", "-C", str(base), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    new_commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "pipeline"], capture_output=True,
                                text=True).stdout.strip())
    rows, checks = [], {}
    for scan in args.scans:
        cmds = workflow_commands(scan, ref)
        # Reference chain (baseline code, the workflow's own paths): every stage's input.
        for stage in STAGES:
            if not record_of(stage, ref / cmds[stage][cmds[stage].index("--out") + 1], scan).exists():
                print(f"{time.strftime('%H:%M:%S')} reference {stage} {scan}", flush=True)
                run(cmds[stage], base, ref, ref / "logs" / f"{stage}_{scan}.log")
                check_ok(record_of(stage, ref / cmds[stage][cmds[stage].index("--out") + 1], scan))
        for stage in args.stages:
            cpu, failed = {"base": [], "new": []}, None
            for r in range(args.repeats):
                order = ("base", "new") if r % 2 == 0 else ("new", "base")
                for side in order:
                    out = work / side / stage / scan
                    if out.exists():
                        shutil.rmtree(out)
                    code = base if side == "base" else ROOT
                    try:
                        cpu[side].append(run(with_out(cmds[stage], out), code, ref,
                                             work / "logs" / f"{side}_{stage}_{scan}_{r}.log"))
                        check_ok(record_of(stage, out, scan))
                    except SystemExit as exc:   # one stage failing on one side: recorded, the rest goes on
                        failed = f"{side}: {exc}"
                        break
                if failed:
                    break
            if failed:
                print(f"{time.strftime('%H:%M:%S')} {stage} {scan} FAILED: {failed}", flush=True)
                rows.append({"stage": stage, "scan": scan, "failed": failed})
                continue
            cmp = compare_outputs(work / "base" / stage / scan, work / "new" / stage / scan)
            checks[f"{stage}/{scan}"] = cmp
            rows.append({"stage": stage, "scan": scan, "base_cpu_s": cpu["base"], "new_cpu_s": cpu["new"],
                         "base_median_s": float(np.median(cpu["base"])), "new_median_s": float(np.median(cpu["new"]))})
            print(f"{time.strftime('%H:%M:%S')} {stage:11s} {scan}: base {rows[-1]['base_median_s']:.2f} s, "
                  f"new {rows[-1]['new_median_s']:.2f} s CPU; outputs {cmp['identical']}/{cmp['files']} identical "
                  f"{cmp['differ'] or ''}", flush=True)
    per_stage = {}
    for stage in args.stages:
        rs = [r for r in rows if r["stage"] == stage and "failed" not in r]
        if not rs:
            continue
        b, n = sum(r["base_median_s"] for r in rs), sum(r["new_median_s"] for r in rs)
        per_stage[stage] = {"base_cpu_s": round(b, 2), "new_cpu_s": round(n, 2), "ratio": round(n / b, 3),
                            "per_scan_base_s": round(b / len(rs), 2), "per_scan_new_s": round(n / len(rs), 2)}
    tb, tn = sum(v["base_cpu_s"] for v in per_stage.values()), sum(v["new_cpu_s"] for v in per_stage.values())
    res = {"base_commit": base_commit, "new_commit": new_commit, "new_tree_modified": dirty, "scans": args.scans,
           "repeats": args.repeats, "cpu": "user+sys of each stage process (imports included), median over repeats",
           "per_stage": per_stage, "total": {"base_cpu_s": round(tb, 2), "new_cpu_s": round(tn, 2),
                                              "ratio": round(tn / tb, 3)},
           "runs": rows, "outputs": checks, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    out = Path(args.out)
    write_json(out.with_suffix(".json"), res)
    lines = [f"# Per-scan stage CPU: {base_commit[:7]} (base) vs {new_commit[:7]}{' + working tree' if dirty else ''} (new)",
             "", f"{res['date']}; scans {', '.join(args.scans)} (demo seed 0); CPU = user+sys of the stage process "
             f"(a Snakemake job: imports included), median of {args.repeats} interleaved runs, summed over the scans.", "",
             "| stage | base s/scan | new s/scan | new/base | outputs |", "|---|---:|---:|---:|---|"]
    for stage, v in per_stage.items():
        diffs = {k: c for k, c in checks.items() if k.startswith(stage + "/")}
        nid = sum(c["identical"] for c in diffs.values())
        nf = sum(c["files"] for c in diffs.values())
        notes = "; ".join(f"{f}: {w}" for c in diffs.values() for f, w in c["differ"].items())
        lines.append(f"| {stage} | {v['per_scan_base_s']:.2f} | {v['per_scan_new_s']:.2f} | {v['ratio']:.2f} | "
                     f"{nid}/{nf} files identical{'; ' + notes if notes else ''} |")
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['stage']} ({r['scan']}) | failed | | | {r['failed'][:200]} |")
    ns = len(args.scans)
    lines.append(f"| **total** | {tb / ns:.2f} | {tn / ns:.2f} | {tn / tb:.2f} | |")
    if args.l_table and Path(args.l_table).exists():
        lines += ["", Path(args.l_table).read_text().strip()]
    write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
