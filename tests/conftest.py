"""Shared fixtures: the base head and its parts (loaded once), and small real demo scans made
once per session by the real generator."""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def base():
    """The base head (ICT face + head/neck, mm). test_rig.py's ``base`` is the MakeHuman rig."""
    from pipeline.face.base_model import load_base

    return load_base()


@pytest.fixture(scope="session")
def parts(base):
    """The model's part labels and transition rings on the base head."""
    from pipeline.model.parts import PARTS_FILE, load_parts

    return load_parts(PARTS_FILE, base.n_vertices)


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory):
    """Three demo scans (default generator settings except fewer points), units vary."""
    from pipeline.data.cli import write_manifest, write_scan
    from pipeline.data.synth import SynthConfig

    out = tmp_path_factory.mktemp("demo")
    cfg = SynthConfig()  # the demo defaults
    for i in range(3):
        write_scan(i, out, seed=7, n_scans=3, cfg=cfg)
    write_manifest(out, 3)
    return out


@pytest.fixture(scope="session")
def demo_build(tmp_path_factory):
    """One small real demo build through Snakemake (README command 1's workflow, 6 scans: two groups
    of 3 heads, so both group models, bindings, exports and the demo examples are built), made once
    per session and shared by the tests that need a whole build's outputs (browser, SLURM, export
    validation). Returns the build's ``out`` folder; tests must not modify it."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    base = tmp_path_factory.mktemp("demo_build")
    out = base / "results"
    cfg = base / "config.yaml"
    cfg.write_text(f"out: {out}\ninput:\n  demo:\n    n_scans: 6\n    seed: 0\n")
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(root / "Snakefile"), "--directory", str(root),
           "--cores", "2", "--keep-going", "--configfile", str(cfg)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=root, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    return out
