"""A plain (non-editable) install works: build the wheel, install it outside the repository, run
stages from a folder outside the clone, with the repository's own source NOT on the path.

The wheel is built from a copy of the files a build reads (pyproject.toml, setup.py, README.md,
pipeline/, models/) so the clone stays untouched; it is installed with ``--no-deps --target``
(no dependency is downloaded again: the test venv already has them) and run with
``PYTHONPATH`` = that folder, which comes before the venv's editable-install hook.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

ROOT = Path(__file__).resolve().parents[1]
BUILD_INPUTS = ("pyproject.toml", "setup.py", "README.md", "pipeline", "models")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(target folder, environment) of the wheel installed with pip --target."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "gltf-samples")
    for name in BUILD_INPUTS:
        p = ROOT / name
        (shutil.copytree(p, src / name, ignore=ignore) if p.is_dir() else shutil.copy2(p, src / name))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "-w", str(tmp / "wheel"), str(src)], check=True, cwd=tmp)
    wheels = list((tmp / "wheel").glob("scan3dmm-*.whl"))
    assert len(wheels) == 1, wheels
    target = tmp / "site"
    subprocess.run(pip + ["install", "--no-deps", "--target", str(target), str(wheels[0])], check=True, cwd=tmp)
    env = {**os.environ, "PYTHONPATH": str(target), "PYTHONNOUSERSITE": "1"}
    return target, env


def _run(target, env, cwd, *args):
    r = subprocess.run([str(target / "bin" / "scan3dmm"), *args], cwd=cwd, env=env, capture_output=True, text=True)
    assert r.returncode == 0, f"scan3dmm {args[0]} failed:\n{r.stderr[-2000:]}"
    return r


def test_wheel_ships_the_model_data(installed):
    target, env = installed
    shipped = target / "pipeline" / "_models"
    for rel in ("base/base_head.npz", "base/parts.npz", "base/expressions.npz", "base/measurements.json",
                "vendor/makehuman/makehuman_body.npz"):
        assert (shipped / rel).is_file(), f"{rel} not in the wheel"
        assert (shipped / rel).read_bytes() == (ROOT / "models" / rel).read_bytes(), rel
    assert (target / "pipeline" / "workflow" / "clean.smk").is_file()
    # the installed package, not the clone, is what Python imports
    probe = ("import pipeline, pipeline.face.base_model as b, pipeline.model.parts as p, "
             "pipeline.rig.makehuman as m, pipeline.measure.definitions as d; "
             "print(pipeline.__file__, b.MODELS_DIR, p.PARTS_FILE, m.VENDOR, d.DEFINITIONS_FILE, sep='\\n')")
    out = subprocess.run([sys.executable, "-c", probe], cwd=target.parent, env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert len(out) == 5
    for path in out:
        assert Path(path).resolve().is_relative_to(target.resolve()), f"{path} is not from the installed package"


def test_installed_demo_data_and_clean(installed, tmp_path):
    """demo-data (loads the shipped base head) then clean, from a folder outside the clone."""
    target, env = installed
    assert not tmp_path.resolve().is_relative_to(ROOT)
    _run(target, env, tmp_path, "demo-data", "--out", "demo", "--n", "2", "--only", "s000", "-q")
    scan = tmp_path / "demo" / "scans" / "s000" / "status.json"
    assert scan.is_file()
    _run(target, env, tmp_path, "clean", str(scan), "--out", "clean", "-q")
    rec = json.loads((tmp_path / "clean" / "status.json").read_text())
    assert rec["ok"] is True and rec["stage"] == "clean" and rec["scan"] == "s000"
    assert rec["metrics"]["unit"] == "mm" and rec["metrics"]["to_mm"] == 1.0
    mesh = trimesh.load(tmp_path / "clean" / rec["outputs"]["mesh"], process=False)
    extent = np.sort(np.ptp(mesh.vertices, axis=0))
    # a demo head with neck in millimetres, in its scanner pose: measured 242 / 244 / 340 mm
    assert 200 < extent[0] < 290 and 290 < extent[2] < 400, extent
    assert len(mesh.faces) > 10000
