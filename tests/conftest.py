"""Shared fixtures: the base head and its parts (loaded once), and small real demo scans made
once per session by the real generator.

The suite runs on two pytest-xdist workers (README: ``pytest -q -n 2``; ``--dist loadgroup`` in
pyproject). Each test module is one work unit (its module fixtures are built once), except the
modules that read the shared demo build: those that only read it (browser, export) form the first
unit, so one worker starts the build at once while the other runs the independent modules; the
workflow and the SLURM modules, which also run builds of their own, come last (one unit each, so
the two workers can run them side by side). The session fixtures that make
data (``demo_dir``, ``demo_build``) are made once for all workers, under a file lock."""
from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402

FIRST_UNIT = {"test_browser.py", "test_export.py"}     # read the demo build only
LAST_UNIT = ("test_workflow.py", "test_slurm.py")      # read it and run builds of their own


@pytest.hookimpl(tryfirst=True)   # before xdist reads the marks (pytest-xdist >= 3.9 reads them later anyway)
def pytest_collection_modifyitems(config, items):
    """One xdist work unit per module (``xdist_group``), the demo-build readers first and the
    builders last (run with ``--no-loadscope-reorder``, pytest-xdist >= 3.8, which keeps this order)."""
    def unit(item):
        name = item.path.name
        return "demo_build_readers" if name in FIRST_UNIT else name

    def rank(item):
        name = item.path.name
        return 0 if name in FIRST_UNIT else 2 + LAST_UNIT.index(name) if name in LAST_UNIT else 1   # longest last unit first

    for item in items:
        item.add_marker(pytest.mark.xdist_group(unit(item)))
    items.sort(key=rank)   # stable: file order kept within each rank


def _shared_root(tmp_path_factory) -> Path:
    """The folder every xdist worker of this run shares (each worker's basetemp is a child of it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def _made_once(tmp_path_factory, name: str, make) -> Path:
    """``make(folder)`` run once for all workers of this run, under an exclusive lock: the first
    worker to arrive makes the data, the others wait for it and reuse it. The outcome is recorded
    (``folder/.made.json``), so a failed or timed-out make fails every waiting worker at once
    with the same message instead of being attempted a second time. ``make`` raises on failure."""
    root = _shared_root(tmp_path_factory)
    folder = root / name
    made = folder / ".made.json"
    with open(root / f"{name}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            if not made.exists():
                folder.mkdir(parents=True, exist_ok=True)
                rec = {"ok": False, "error": "interrupted"}
                try:
                    make(folder)
                    rec = {"ok": True, "error": ""}
                except BaseException as exc:   # recorded, then raised for this worker
                    rec = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                    raise
                finally:
                    made.write_text(json.dumps(rec))
            rec = json.loads(made.read_text())
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
    assert rec["ok"], f"{name} was not made: {rec['error']}"
    return folder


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

    def make(out: Path) -> None:
        cfg = SynthConfig()  # the demo defaults
        for i in range(3):
            write_scan(i, out, seed=7, n_scans=3, cfg=cfg)
        write_manifest(out, 3)

    return _made_once(tmp_path_factory, "demo", make)


@pytest.fixture(scope="session")
def demo_build(tmp_path_factory):
    """One small real demo build through Snakemake (README command 1's workflow, 6 scans: two groups
    of 3 heads, so both group models, bindings, exports and the demo examples are built), made once
    per session and shared by the tests that need a whole build's outputs (browser, SLURM, export
    validation). Returns the build's ``out`` folder; tests must not modify it."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]

    def make(base: Path) -> None:
        cfg = base / "config.yaml"
        cfg.write_text(f"out: {base / 'results'}\ninput:\n  demo:\n    n_scans: 6\n    seed: 0\n")
        # its own working folder (.snakemake: locks, metadata), like every test build
        cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(root / "Snakefile"), "--directory", str(base),
               "--cores", "2", "--keep-going", "--configfile", str(cfg)]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, cwd=root, timeout=1500)
        except subprocess.TimeoutExpired as exc:
            raise RuntimeError(f"the demo build timed out after {exc.timeout:.0f} s") from None
        if r.returncode != 0:
            raise RuntimeError(f"the demo build exited {r.returncode}:\n{r.stderr[-3000:]}")

    return _made_once(tmp_path_factory, "demo_build", make) / "results"
