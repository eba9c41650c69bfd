"""``scan3dmm build-model STATUS... --out DIR --group G`` and ``scan3dmm model-parts --out DIR``.

build-model: inputs are stabilized wrapped heads' ``status.json`` records (or their folders);
failed records are skipped and listed. Writes the model file (``--model``, default
``DIR/model.npz``; the workflow puts it in ``models/<group>/model.npz``), ``DIR/report.html``,
``DIR/selection.csv`` and ``DIR/status.json`` (stage ``model``, scan = the group; its
``outputs["model"]`` is the model path relative to DIR).

export-model: in ``pipeline/export/cli.py``.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.model")


def register(subparsers) -> None:
    from ..cli import add_common

    p = subparsers.add_parser("build-model", help="part-based 3DMM per group: parts, PCA, eigenvector selection, "
                                                  "blending, report", description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="+", help="stabilize status.json files (or their folders) of one group")
    p.add_argument("--group", default="all", help="group name (e.g. female, male) used in the report")
    p.add_argument("--val", nargs="*", default=[], help="scan names held out for validation (selection error)")
    p.add_argument("--parts", default=None, help="part label file (default models/base/parts.npz)")
    p.add_argument("--threshold", type=float, default=1.0, help="selection stops at this D_GE_all (mm)")
    p.add_argument("--max-eigenvectors", type=int, default=300)
    p.add_argument("--seed", type=int, default=0, help="seed of the selection's PDF sampling and report faces")
    p.add_argument("--blend-tol", type=float, default=0.01)
    p.add_argument("--blend-max-iter", type=int, default=6)
    p.add_argument("--no-baselines", action="store_true", help="report without global/clustered PCA and SPLOCS")
    p.add_argument("--model", default=None, help="where to write the model file (default DIR/model.npz)")
    add_common(p)
    p.set_defaults(func=run_build)

    q = subparsers.add_parser("model-parts", help="make the part label file (eyes, nose, mouth, ears, mask; rings)")
    q.add_argument("--no-preview", action="store_true")
    add_common(q)
    q.set_defaults(func=run_parts)


def _relative(path: Path, folder: Path) -> str:
    """``path`` relative to a record's folder (status outputs are relative to it)."""
    import os

    return os.path.relpath(Path(path).resolve(), Path(folder).resolve())


def run_parts(args: argparse.Namespace) -> int:
    from ..face.base_model import load_base
    from ..core.io import write_bytes
    from ..core.report import encode_png
    from .parts import make_parts, part_colors
    from .views import colored_views

    out = Path(args.out)
    parts = make_parts()
    parts.save(out / "parts.npz")
    if not args.no_preview:
        b = load_base()
        write_bytes(out / "parts.png", encode_png(colored_views(b.vertices, b.faces, part_colors(parts))))
    return 0


def run_build(args: argparse.Namespace) -> int:
    from ..core.status import run_stage

    run_stage("model", args.group, args.out, lambda st: _build(args, st), record_failure=args.record_failure)
    return 0


def _build(args, st) -> None:
    import pandas as pd

    from ..face.base_model import load_base
    from ..core.io import write_text
    from ..core.status import StageError
    from .build import BuildParams, blend_record, build_model, load_heads
    from .baseline_curves import baseline_curves
    from .evaluate import compare_curves
    from .parts import PARTS_FILE, load_parts
    from .report import write_report

    out = Path(args.out)
    base = load_base()
    parts = load_parts(args.parts or PARTS_FILE, base.n_vertices)
    scans, heads, skipped = load_heads(args.inputs, base.n_vertices)
    if len(scans) < 3:
        # Not an error of the build: a group too small for a PCA model is recorded and skipped.
        st.metrics = {"group": args.group, "n_heads": len(scans), "skipped": skipped}
        why = "; ".join(f"{k['scan']}: {k['reason']}" for k in skipped[:3]) + (" ..." if len(skipped) > 3 else "")
        raise StageError(f"group {args.group}: model not built, only {len(scans)} usable heads "
                         f"({len(skipped)} failed upstream); a part-based model needs >= 3"
                         + (f" (skipped {why})" if skipped else ""))
    is_val = np.array([s in set(args.val) for s in scans])
    unknown = sorted(set(args.val) - set(scans))
    if unknown:
        log.warning("validation scans not among the usable inputs: %s", unknown)
    params = BuildParams(args.threshold, args.max_eigenvectors, args.seed, args.blend_tol, args.blend_max_iter)
    t0 = time.perf_counter()
    res = build_model(heads, is_val, parts, base.vertices, base.faces, params)
    res.model.extra["scans"] = np.array(scans)
    res.model.extra["val_scans"] = np.array([s for s, v in zip(scans, is_val) if v])
    res.model.extra["skipped_scans"] = np.array([s["scan"] for s in skipped])
    model_path = res.model.save(Path(args.model) if args.model else out / "model.npz")
    build_s = time.perf_counter() - t0
    hist = pd.DataFrame([{k: v for k, v in h.items() if k not in ("pdf", "D_GE_part", "counts")} |
                         {f"n_{n}": c for n, c in zip(parts.names, h["counts"])} for h in res.selection.history])
    write_text(out / "selection.csv", hist.to_csv(index=False))
    baselines = None
    budget = max(int(res.selection.counts.sum()), 10)
    if not args.no_baselines:
        baselines = baseline_curves(heads, is_val, base.vertices, base.faces, budget, args.seed)
    comparison = compare_curves(res, heads, is_val, baselines, base.vertices, budget)
    write_report(out / "report.html", res, args.group, scans, skipped, baselines, seed=args.seed,
                 seconds={k: round(v, 2) for k, v in res.seconds.items()}, comparison=comparison)
    st.outputs = {"model": _relative(model_path, out), "report": "report.html", "selection": "selection.csv"}
    st.metrics = {"group": args.group, "n_heads": len(scans), "n_train": int((~is_val).sum()), "n_val": int(is_val.sum()),
                  "skipped": skipped, "eigenvectors": dict(zip(parts.names, res.selection.counts.tolist())),
                  "D_GE_all": res.selection.history[-1]["D_GE_all"], "stopped": res.selection.stopped,
                  "build_seconds": round(build_s, 2), "solver": blend_record(res.blend, params.blend_tol)}
