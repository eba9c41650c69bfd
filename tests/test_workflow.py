"""End-to-end: the Snakemake workflow on a tiny dataset with one bad scan (later stages extend
the targets)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from builds import PER_SCAN_DIRS, seed_scans

ROOT = Path(__file__).resolve().parents[1]


def _snakemake(config: Path, *targets: str, cwd: Path = ROOT):
    # Targets first: --configfile takes several values and would swallow them.
    # Each build works in its config's own folder (its own .snakemake: locks, incomplete markers,
    # metadata), so builds running at once on the two test workers cannot clear each other's locks.
    cmd = [sys.executable, "-m", "snakemake", *targets, "--snakefile", str(ROOT / "Snakefile"), "--directory",
           str(config.parent), "--cores", "2", "--keep-going", "--configfile", str(config)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=900)


@pytest.mark.slow
def test_workflow_manifest_with_a_bad_scan(tmp_path, demo_dir):
    data = tmp_path / "scans"
    data.mkdir()
    rows = ["scan_id,file,group,split"]
    for sid in ("s000", "s001"):
        src = next((demo_dir / "scans" / sid).glob("scan.*"))
        shutil.copy(src, data / f"{sid}{src.suffix}")
        rows.append(f"{sid},{sid}{src.suffix},female,train")
    (data / "broken.obj").write_text("this is not a mesh\n")
    rows.append("broken,broken.obj,female,train")
    (data / "manifest.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    cfg = tmp_path / "config.yaml"
    cfg.write_text(f"out: {out}\ninput:\n  manifest: {data / 'manifest.csv'}\n")
    r = _snakemake(cfg, str(out / "reports" / "clean.html"))
    assert r.returncode == 0, r.stderr[-3000:]
    st = {s: json.loads((out / "clean" / s / "status.json").read_text()) for s in ("s000", "s001", "broken")}
    assert st["s000"]["ok"] and st["s001"]["ok"]
    assert not st["broken"]["ok"] and "broken.obj" in st["broken"]["reason"]
    html = (out / "reports" / "clean.html").read_text()
    # The report lists the failure and why.
    assert "broken.obj" in html and "no triangle mesh" in st["broken"]["reason"]
    assert html.count(st["broken"]["reason"].split(": ", 1)[1]) >= 1
    for s in ("s000", "s001", "broken"):
        assert (out / "logs" / "clean" / f"{s}.log").is_file()
    # The build's QA table names the scan that failed, the stage and the reason (partial build).
    from pipeline.cli import main

    assert main(["qa-summary", str(out), "--out", str(out / "index.html"), "-q"]) == 0
    import pandas as pd

    qa = pd.read_csv(out / "qa.csv").set_index("scan")
    assert bool(qa.loc["s000", "ok"]) and bool(qa.loc["s001", "ok"])
    assert not bool(qa.loc["broken", "ok"]) and qa.loc["broken", "failed stage"] == "clean"
    assert qa.loc["broken", "reason"] == st["broken"]["reason"]
    assert "reports/clean.html" in (out / "index.html").read_text()


def test_config_is_validated(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("out: /tmp/x\ninput:\n  demo:\n    n_scans: -3\n")
    r = _snakemake(cfg, "-n")
    assert r.returncode != 0
    assert "n_scans" in (r.stdout + r.stderr)


_BUILT: dict = {}   # the folder build of test_builds_of_any_size, reused as the uninterrupted reference


def _records(out: Path, pattern: str) -> dict:
    return {p.parent.name if p.parent.name != "export" else p.parent.parent.name + "/export":
            json.loads(p.read_text()) for p in sorted(out.glob(pattern))}


@pytest.mark.slow
def test_builds_of_any_size(tmp_path, demo_build):
    """1, 2 and 3 demo scans, then a folder of those 3 scans without groups or splits: every build
    ends with the index page and exit 0; groups too small for a model are recorded with the
    reason; build outputs stay under `out`; the demo-only examples run only when asked for.
    The builds share one `out` (mtime rerun triggers), so each adds only what changed; the
    scans' per-scan outputs come from the shared 6-scan ``demo_build`` (same seed: scans s000-s002
    are the same scans), so these builds run the group, model, measurement, report and summary
    rules around them."""
    out = tmp_path / "out"
    repo_models = sorted(p.name for p in (ROOT / "models").iterdir())
    for n in (1, 2, 3):
        seed_scans(demo_build, out, (f"s{n - 1:03d}",))    # the scan this build adds
        cfg = tmp_path / f"demo{n}.yaml"
        cfg.write_text(f"out: {out}\nexamples: false\ninput:\n  demo:\n    n_scans: {n}\n")
        r = _snakemake(cfg, "--rerun-triggers", "mtime")
        assert r.returncode == 0, f"{n} scans: " + r.stderr[-3000:]
        assert (out / "index.html").is_file()
        qa = json.loads(json.dumps(__import__("pandas").read_csv(out / "qa.csv").to_dict("records")))
        assert len(qa) == n and all(row["ok"] for row in qa), qa
        models = _records(out, "model/*/status.json")
        # demo groups alternate female/male: with 3 scans female has 2 heads, male 1
        assert set(models) == ({"female"} if n == 1 else {"female", "male"})
        for g, st in models.items():
            assert not st["ok"] and "a part-based model needs >= 3" in st["reason"], (g, st)
        for g, st in _records(out, "measure/*/status.json").items():
            assert st["reason"].startswith("upstream model failed"), (g, st)
        assert n < 3 or "only 2 usable heads" in (out / "index.html").read_text()
    assert not (out / "rig").exists() and not (out / "map_edit").exists()
    # A folder of the same 3 scans (no groups, no splits): one group "all" of 3 heads.
    folder = tmp_path / "folder"
    folder.mkdir()
    for sid in ("s000", "s001", "s002"):
        src = next((out / "data" / "scans" / sid).glob("scan.*"))
        shutil.copy2(src, folder / f"{sid}{src.suffix}")   # keep the mtime: per-scan results are reused
    cfg = tmp_path / "folder.yaml"
    cfg.write_text(f"out: {out}\ninput:\n  folder: {folder}\n")
    r = _snakemake(cfg, "--rerun-triggers", "mtime")
    assert r.returncode == 0, r.stderr[-3000:]
    model = json.loads((out / "model" / "all" / "status.json").read_text())
    assert model["ok"] and model["metrics"]["n_heads"] == 3, model
    assert (out / "models" / "all" / "model.npz").is_file() and (out / "models" / "all" / "model.glb").is_file()
    bind = json.loads((out / "measure" / "all" / "status.json").read_text())
    assert bind["ok"] and bind["metrics"]["n_val"] == 0 and "no validation heads given" in bind["metrics"]["split"]
    assert not (out / "rig").exists() and not (out / "map_edit").exists()
    assert sorted(p.name for p in (ROOT / "models").iterdir()) == repo_models   # nothing written into the repo
    # nor into the working directory (the builds run in tmp_path): only the configs, out, the folder
    assert {p.name for p in tmp_path.iterdir()} <= {"out", "folder", ".snakemake", "folder.yaml",
                                                    *(f"demo{n}.yaml" for n in (1, 2, 3))}
    html = (out / "index.html").read_text()
    assert "measure/all/report.html" in html and "model/all/report.html" in html
    _BUILT["folder"] = (out, folder)


def _build_cmd(config: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "snakemake", "--snakefile", str(ROOT / "Snakefile"), "--directory", str(config.parent),
            "--cores", "2", "--keep-going", "--configfile", str(config), *extra]


def _run_and_kill(config: Path, log_file: Path, done_file: Path, timeout: float = 900, first: Path | None = None) -> bool:
    """Start a build and ``kill -9`` its whole process group (Snakemake and the running job) once
    ``log_file`` exists (the job has started) while ``done_file`` does not; True if it was killed.
    ``first``: a target the scheduler starts before anything else it could run (one core and
    ``--prioritize``), so a kill point is reached before a job that could run beside it is done."""
    import os
    import signal
    import time

    order = ["--cores", "1", "--prioritize", str(first)] if first else []
    p = subprocess.Popen(_build_cmd(config, "--rerun-incomplete", *order), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, cwd=ROOT, start_new_session=True)
    t0 = time.perf_counter()
    while p.poll() is None and time.perf_counter() - t0 < timeout:
        if log_file.exists() and not done_file.exists():
            time.sleep(0.5)   # into the job, not at its first byte
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return True
        time.sleep(0.05)
    p.wait()
    return False


def _numbers(out: Path) -> dict:
    """The numeric content of a build: landmarks, wrapped vertices, the model's arrays."""
    import numpy as np

    from pipeline.core.io import load_mesh

    got = {}
    for s in ("s000", "s001", "s002"):
        lm = json.loads((out / "landmarks" / s / "landmarks.json").read_text())
        got[f"landmarks/{s}"] = {k: lm[k] for k in ("ibug68", "similarity", "raw_to_base", "ears")}
        got[f"wrap/{s}"] = np.asarray(load_mesh(out / "wrap" / s / "wrapped.obj").vertices)
        got[f"stabilize/{s}"] = np.asarray(load_mesh(out / "stabilize" / s / "stabilized.obj").vertices)
    with np.load(out / "models" / "all" / "model.npz") as d:
        got.update({f"model/{k}": d[k] for k in d.files})
    return got


@pytest.mark.slow
def test_interrupted_build_resumes_to_the_same_result(tmp_path):
    """kill -9 during a scan job, during a report and during the model build; after --unlock the
    rerun rebuilds what is missing and the result equals the uninterrupted build's."""
    import numpy as np

    if "folder" not in _BUILT:
        pytest.skip("needs the uninterrupted folder build of test_builds_of_any_size (run the module)")
    ref_out, folder = _BUILT["folder"]
    out = tmp_path / "out"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"out: {out}\ninput:\n  folder: {folder}\n")
    # Scans s000 and s002 done, s001 cleaned only: the build runs s001's landmarks (the first kill
    # point) and everything after it, then the reports and the model (the other two).
    # (a folder build has no demo-data stage: its records stay behind)
    seed_scans(ref_out, out, ("s000", "s002"), stages=PER_SCAN_DIRS[2:])
    seed_scans(ref_out, out, ("s001",), stages=("clean",))
    kills = [(out / "logs" / "landmarks" / "s001.log", out / "landmarks" / "s001" / "status.json"),
             (out / "logs" / "wrap_report.log", out / "reports" / "wrap.html"),
             (out / "logs" / "build_model" / "all.log", out / "model" / "all" / "status.json")]
    killed = []
    for log_file, done in kills:
        # the wrap report waits for every texture, the model only for the stabilized heads: ask
        # for the report first, or the model could be done before its kill point comes
        first = out / "reports" / "wrap.html" if log_file.name == "wrap_report.log" else None
        killed.append(_run_and_kill(cfg, log_file, done, first=first))
        if killed[-1]:
            # the killed job's record is absent: the QA table says "missing", never ok
            r = subprocess.run(_build_cmd(cfg, "--unlock"), capture_output=True, text=True, cwd=ROOT, timeout=300)
            assert r.returncode == 0, r.stderr[-2000:]
    assert all(killed), f"kill points reached: {killed}"
    r = subprocess.run(_build_cmd(cfg, "--rerun-incomplete"), capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    # a second run finds nothing left to do
    r2 = subprocess.run(_build_cmd(cfg, "-n"), capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert "Nothing to be done" in r2.stdout + r2.stderr, (r2.stdout + r2.stderr)[-2000:]
    import pandas as pd

    qa = pd.read_csv(out / "qa.csv")
    assert len(qa) == 3 and qa["ok"].all(), qa.to_dict("records")
    a, b = _numbers(ref_out), _numbers(out)
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            nan = a[k].dtype.kind in "fc"   # e.g. validation curves: NaN without validation heads
            assert a[k].shape == b[k].shape and np.array_equal(a[k], b[k], equal_nan=nan), k
        else:
            assert a[k] == b[k], k
