"""``scan3dmm demo-data --out DIR [--n 40] [--seed 0] [--only s003 ...]``

Writes ``DIR/scans/<id>/scan.{obj,ply}`` + ``status.json`` per scan,
``DIR/ground_truth/<id>/ground_truth.npz`` (never read by pipeline stages) and
``DIR/manifest.csv`` (scan_id, file, group, sex, split, unit; ``group`` is the model group, here the sex) once all scans of the dataset exist.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..core.io import save_mesh, save_npz, write_text
from ..core.status import run_stage

log = logging.getLogger("scan3dmm.data")


def write_scan(index: int, out: Path, seed: int, n_scans: int, cfg=None, record_failure: bool = False):
    from .synth import make_scan

    scan_id = f"s{index:03d}"
    sdir = out / "scans" / scan_id

    def work(st):
        s = make_scan(index, seed=seed, n_scans=n_scans, cfg=cfg)
        # Scanner exports differ: alternate OBJ (vertex colours) and binary PLY.
        ext = "obj" if index % 2 == 0 else "ply"
        save_mesh(s.mesh, sdir / f"scan.{ext}")
        gt = dict(s.ground_truth)
        save_npz(out / "ground_truth" / scan_id / "ground_truth.npz", **gt)
        st.outputs = {"mesh": f"scan.{ext}"}
        st.metrics = {"group": s.group, "split": s.split, "unit": s.unit, "n_vertices": len(s.mesh.vertices),
                      "n_faces": len(s.mesh.faces), "jaw_open": gt["jaw_open"], "injected": s.injected,
                      "noise_sigma_mm": gt["noise_sigma_mm"]}

    return run_stage("demo-data", scan_id, sdir, work, record_failure=record_failure)


def ensure_clean_scans(out: Path, n_scans: int, seed: int) -> list[str]:
    """Demo scans ``0..n_scans-1`` of dataset ``seed`` in ``out`` (``scans/``, ``ground_truth/``)
    and their cleaned versions (``clean/``), each made only when missing (benchmarks and the
    landmark calibration reuse a folder across runs). Returns the scan ids."""
    from ..clean.cli import clean_one
    from ..clean.repair import CleanParams

    out = Path(out)
    ids = [f"s{i:03d}" for i in range(n_scans)]
    for i, sid in enumerate(ids):
        if not (out / "scans" / sid / "status.json").exists():
            write_scan(i, out, seed, n_scans)
        if not (out / "clean" / sid / "status.json").exists():
            clean_one(str(out / "scans" / sid / "status.json"), str(out / "clean" / sid), CleanParams(),
                      record_failure=True, scan_id=sid)
    return ids


def write_manifest(out: Path, n_scans: int) -> Path:
    import pandas as pd

    from ..core.status import read_status

    rows = []
    for i in range(n_scans):
        sid = f"s{i:03d}"
        st = read_status(out / "scans" / sid / "status.json")
        if not st.ok:
            continue
        rows.append({"scan_id": sid, "file": f"scans/{sid}/{st.outputs['mesh']}", "group": st.metrics["group"],
                     "sex": st.metrics["group"], "split": st.metrics["split"], "unit": st.metrics["unit"]})
    df = pd.DataFrame(rows)
    return write_text(out / "manifest.csv", df.to_csv(index=False))


def _run(args) -> int:
    from tqdm import tqdm

    from .synth import SynthConfig

    from ..core.process import long_lived_imports

    out = Path(args.out)
    cfg = SynthConfig(open_mouth_fraction=args.open_mouth_fraction, poisson_depth=args.poisson_depth,
                      n_points=args.points)
    idx = [int(s.lstrip("s")) for s in args.only] if args.only else list(range(args.n))
    with long_lived_imports("trimesh", "open3d", "scipy.spatial"):
        for i in tqdm(idx, desc="demo scans", disable=args.quiet or len(idx) < 2):
            write_scan(i, out, args.seed, args.n, cfg, record_failure=args.record_failure)
    if not args.only or args.manifest:
        p = write_manifest(out, args.n)
        log.info("manifest: %s", p)
    return 0


def _manifest(args) -> int:
    write_manifest(Path(args.out), args.n)
    return 0


def register(sub) -> None:
    from ..cli import add_common

    p = add_common(sub.add_parser("demo-data", help="synthetic raw head scans with ground truth (demo dataset)",
                                  description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter))
    p.add_argument("--n", type=int, default=40, help="scans in the dataset (default 40)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", nargs="*", default=None, help="generate only these scan ids (e.g. s003)")
    p.add_argument("--manifest", action="store_true", help="with --only: also (re)write manifest.csv")
    p.add_argument("--open-mouth-fraction", type=float, default=1 / 3)
    p.add_argument("--poisson-depth", type=int, default=8)
    p.add_argument("--points", type=int, default=160_000, help="dense samples before Poisson reconstruction")
    p.set_defaults(func=_run)
    m = add_common(sub.add_parser("demo-manifest", help="write DIR/manifest.csv from generated demo scans"))
    m.add_argument("--n", type=int, default=40)
    m.set_defaults(func=_manifest)
