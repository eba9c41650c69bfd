"""The workflow on a real SLURM (issue 14): one ``female`` demo scan's per-scan rules and its group
model, built through ``snakemake --profile profiles/slurm-local`` on the one-node SLURM that
``scripts/slurm_local.sh start`` runs (``.ci/run`` starts it before the tests), then checked against
the local build of the shared ``demo_build`` fixture (same config: 6 demo scans, seed 0). The
group's other two scans are seeded from that local build (``builds.seed_scans``), so SLURM runs
one scan's chain, its texture, the model parts and the group model: every job was a SLURM job
(its id in the executor's log, allocated and completed with exit 0 in slurmctld's log), and the
landmark JSON values, wrapped vertices and model arrays are the local run's. Skipped only where
SLURM cannot run: no ``sinfo`` (not installed) or daemons down.
"""
from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from builds import seed_scans

ROOT = Path(__file__).resolve().parents[1]
FEMALE = ("s000", "s002", "s004")       # group female of the 6-scan demo set (groups alternate)
ON_SLURM = ("s000",)                    # built on SLURM; the others are seeded from the local build
PER_SCAN = ("clean", "landmarks", "wrap", "texture", "stabilize")
SKIP_KEYS = {"timings", "seconds"}      # wall times differ from run to run


def _slurm_state() -> str | None:
    """Why SLURM cannot be used here, or None when the local node is up."""
    if shutil.which("sinfo") is None:
        return ("sinfo not found: SLURM is not installed (bash scripts/slurm_local.sh start installs slurm-wlm + "
                "munge and starts the daemons; .ci/run does this before the tests)")
    try:
        r = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "sinfo timed out: slurmctld is not answering (bash scripts/slurm_local.sh start)"
    states = set(r.stdout.split())
    if r.returncode != 0 or not states & {"idle", "mix", "alloc"}:
        return (f"SLURM daemons are not up (sinfo exit {r.returncode}: {(r.stdout + r.stderr).strip()[:200]!r}); "
                "start them with bash scripts/slurm_local.sh start")
    return None


def _slurmctld_log() -> Path:
    r = subprocess.run(["scontrol", "show", "config"], capture_output=True, text=True, timeout=20, check=True)
    m = re.search(r"^SlurmctldLogFile\s*=\s*(\S+)", r.stdout, re.M)
    assert m, "scontrol show config names no SlurmctldLogFile"
    return Path(m.group(1))


def _numbers(obj, path=""):
    """Flatten a JSON value to {path: number or string}, leaving out timings."""
    out = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k not in SKIP_KEYS:
                out.update(_numbers(v, f"{path}/{k}"))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(_numbers(v, f"{path}[{i}]"))
    else:
        out[path] = obj
    return out


def _obj_vertices(path: Path) -> np.ndarray:
    rows = [ln.split()[1:4] for ln in path.read_text().splitlines() if ln.startswith("v ")]
    return np.array(rows, float)


@pytest.fixture(scope="module")
def slurm_build(demo_build, tmp_path_factory):
    why = _slurm_state()
    if why:
        pytest.skip(why)
    base = tmp_path_factory.mktemp("slurm_build")
    out = base / "results"
    cfg = base / "config.yaml"
    cfg.write_text(f"out: {out}\ninput:\n  demo:\n    n_scans: 6\n    seed: 0\n")     # demo_build's config
    targets = [str(out / st / s / "status.json") for s in FEMALE for st in PER_SCAN]
    targets.append(str(out / "model" / "female" / "status.json"))
    seed_scans(demo_build, out, [s for s in FEMALE if s not in ON_SLURM])
    log_dir = base / "slurm_logs"
    # mtime only: the seeded outputs have no Snakemake metadata (params, code) in this folder
    cmd = ["timeout", "-k", "30", "1500", str(Path(sys.executable).parent / "snakemake"), *targets,
           "--snakefile", str(ROOT / "Snakefile"), "--directory", str(base), "--profile", str(ROOT / "profiles" / "slurm-local"),
           "--configfile", str(cfg), "--slurm-logdir", str(log_dir), "--rerun-triggers", "mtime"]
    ctl_log = _slurmctld_log()
    ctl_before = ctl_log.stat().st_size if ctl_log.exists() else 0
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    executor_log = r.stdout + r.stderr
    assert r.returncode == 0, f"snakemake on SLURM exited {r.returncode} (124: timed out):\n{executor_log[-4000:]}"
    ctl = ctl_log.read_text(errors="replace")[ctl_before:]
    return {"out": out, "local": demo_build, "log": executor_log, "ctl": ctl, "log_dir": log_dir}


def test_every_job_ran_as_a_slurm_job(slurm_build):
    log, ctl = slurm_build["log"], slurm_build["ctl"]
    ids = re.findall(r"has been submitted with SLURM jobid (\d+)", log)
    # the profile groups each scan's chain (demo_scan clean landmarks wrap stabilize) into one
    # SLURM job; texture, model_parts and build_model are jobs of their own
    n_rules = len(ON_SLURM) * (1 + len(PER_SCAN)) + 2
    n_jobs = len(ON_SLURM) * 2 + 2
    assert len(ids) == n_jobs == len(set(ids)), (len(ids), log[-3000:])
    assert f"{n_rules} of {n_rules} steps (100%) done" in log
    for j in ids:
        assert re.search(rf"_slurm_rpc_submit_batch_job: JobId={j}\b", ctl), f"slurmctld never received job {j}"
        # started by the main scheduler or by backfill
        assert re.search(rf"(sched: Allocate JobId={j} NodeList=localhost|_start_job: Started JobId={j} in \S+ on localhost)",
                         ctl), f"slurmctld never started job {j} on localhost"
        assert re.search(rf"_job_complete: JobId={j} WEXITSTATUS 0", ctl), f"slurmctld: job {j} did not exit 0"
    # each job's own SLURM log (kept by the profile) is the rule's Snakemake run inside the allocation
    logs = sorted(slurm_build["log_dir"].rglob("*.log"))
    assert {p.stem for p in logs} >= set(ids)


def test_outputs_equal_the_local_run(slurm_build):
    """Bit-identical: every job is one single-threaded process (one BLAS thread, fixed seeds) on
    the same machine and libraries, so SLURM only changes where and when it runs."""
    out, local = slurm_build["out"], slurm_build["local"]
    for s in ON_SLURM:    # the seeded scans are copies of the local build
        for st in PER_SCAN:
            rec = json.loads((out / st / s / "status.json").read_text())
            assert rec["ok"], f"{st}/{s}: {rec['reason']}"
        # paths inside the record name each build's own folder
        a = _numbers(json.loads((out / "landmarks" / s / "landmarks.json").read_text().replace(str(out), "OUT")))
        b = _numbers(json.loads((local / "landmarks" / s / "landmarks.json").read_text().replace(str(local), "OUT")))
        assert a.keys() == b.keys()
        nums = [k for k in a if isinstance(a[k], (int, float)) and not isinstance(a[k], bool)]
        assert len(nums) > 68 * 3
        diff = [k for k in a if a[k] != b[k] and not (k in nums and math.isnan(a[k]) and math.isnan(b[k]))]
        assert diff == [], f"landmarks/{s}: {len(diff)} values differ, e.g. {diff[:5]}"
        va = _obj_vertices(out / "wrap" / s / "wrapped.obj")
        vb = _obj_vertices(local / "wrap" / s / "wrapped.obj")
        assert va.shape == vb.shape and va.shape[0] > 10000
        assert np.array_equal(va, vb), f"wrap/{s}: max vertex difference {np.abs(va - vb).max():.3g} mm"
    ma = np.load(out / "models" / "female" / "model.npz", allow_pickle=False)
    mb = np.load(local / "models" / "female" / "model.npz", allow_pickle=False)
    assert sorted(ma.files) == sorted(mb.files) and len(ma.files) > 5
    for k in ma.files:
        assert ma[k].shape == mb[k].shape, k
        assert np.array_equal(ma[k], mb[k], equal_nan=ma[k].dtype.kind == "f"), f"model array {k} differs"
