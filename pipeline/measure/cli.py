"""``scan3dmm measure``, ``scan3dmm bind-measurements``, ``scan3dmm edit-face``: anthropometric
measurements bound to the part-based model (thesis sections 4.3-4.4).

measure INPUT... --out DIR
    INPUT: a base-topology head (mesh file or a stage's status.json/folder with outputs.mesh) or
    a model.npz (its mean head). Writes DIR/measurements.json, measurements.csv (one head: a row
    per measurement; several: a row per head), status.json.
bind-measurements MODEL.npz STATUS... --val SCAN... --out DIR
    Measures the group's heads, fits the binding on the training heads, scores it on the
    validation heads, selects the measurements, edits the mean head by every selected one as a
    demonstration. Writes DIR/binding.npz, selection.csv, report.html, status.json.
edit-face MODEL.npz [--binding B.npz] --set nose_width=+3mm [--set ...] [--head MESH]
          [--mode local|global] [--correlate] --out DIR
    Writes DIR/edited.ply, edit.json, edit.png (before/after/heat map), report.html, status.json.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.measure")


def register(subparsers) -> None:
    from ..cli import add_common

    p = subparsers.add_parser("measure", help="anthropometric measurements of a base-topology head or a model's mean")
    p.add_argument("inputs", nargs="+", help="mesh files, stage status.json/folders (outputs.mesh), or model.npz; "
                                             "several give one table with a row per head")
    p.add_argument("--definitions", default=None, help="measurement definitions (default models/base/measurements.json)")
    add_common(p)
    p.set_defaults(func=run_measure)

    b = subparsers.add_parser("bind-measurements", help="bind measurements to a model's part coefficients, "
                                                        "select the useful ones, report")
    b.add_argument("model", help="model.npz written by build-model, or its status.json / folder")
    b.add_argument("inputs", nargs="+", help="the group's stabilize status.json files (or folders)")
    b.add_argument("--val", nargs="*", default=None,
                   help="validation scans (default: the model's val_scans)")
    b.add_argument("--group", default=None, help="group name for the report (default: the model's folder)")
    b.add_argument("--definitions", default=None)
    b.add_argument("--min-r2", type=float, default=0.5, help="selection candidates need R^2 >= this")
    b.add_argument("--select-tol", type=float, default=0.002,
                   help="selection stops below this relative gain (0.2 %%: the DEV_SEED pick, reports/bench/measure.md)")
    b.add_argument("--pool", choices=("all", "own"), default="all",
                   help="selection candidates per part: every measurement (all) or the part's own (own)")
    b.add_argument("--folds", type=int, default=5, help="selection: folds within the training heads")
    b.add_argument("--demo-change", type=float, default=2.0, help="report: change each selected measurement by this")
    b.add_argument("--max-demo-edits", type=int, default=12, help="report: at most this many demonstration edits")
    b.add_argument("--compare-edits", type=int, default=0,
                   help="report: random edits on the held-out heads, ours vs global PCA / SPLOCS / clustered PCA "
                        "(0: none)")
    b.add_argument("--baselines", nargs="*", default=["global_pca", "clustered_pca", "splocs"],
                   choices=("global_pca", "clustered_pca", "splocs"), help="report: baselines of the random edits")
    add_common(b)
    b.set_defaults(func=run_bind)

    e = subparsers.add_parser("edit-face", help="edit a model head by anthropometric measurements")
    e.add_argument("model", help="model.npz")
    e.add_argument("--binding", default=None, help="binding.npz written by bind-measurements (default: "
                                                   "<model folder>/binding.npz if present, else bound on model samples)")
    e.add_argument("--set", dest="edits", action="append", required=True, metavar="NAME=VALUE",
                   help="e.g. nose_width=+3mm, mouth_width=52, nasolabial_angle=-4deg, nose_width=+10%% (repeat)")
    e.add_argument("--head", default=None, help="start from this base-topology head (projected onto the model); "
                                                "default the model's mean head")
    e.add_argument("--definitions", default=None)
    e.add_argument("--method", choices=("linear", "refine", "binding"), default="linear",
                   help="linear: exact on the linearised blend (fast); refine: exact to --tol on the re-blended "
                        "head; binding: one step of the learned linear map")
    e.add_argument("--mode", choices=("local", "global"), default="local",
                   help="local: only the measurement's parts move; global: also the parts whose selection holds it")
    e.add_argument("--correlate", action="store_true",
                   help="propagate the edit to correlated measurements (Pearson over the training heads, eq. 4.11)")
    e.add_argument("--min-correlation", type=float, default=0.5, help="--correlate: propagate to |Cor| >= this")
    e.add_argument("--blend", choices=("pinned", "full"), default="pinned",
                   help="pinned: a small part's change stays inside its core and transition rings; full: the "
                        "model's whole blend (a nose edit also shifts the eyes and mouth)")
    e.add_argument("--hold-weight", type=float, default=3.0)
    e.add_argument("--max-sigma", type=float, default=3.0, help="plausibility bound on |coefficients|")
    e.add_argument("--tol", type=float, default=0.01, help="requested measurements within this (mm or deg)")
    add_common(e)
    e.set_defaults(func=run_edit)


def _definitions(args, parts=None):
    from .definitions import DEFINITIONS_FILE, load_measurements

    return load_measurements(args.definitions or DEFINITIONS_FILE, parts=parts)


def _input_mesh(path: Path) -> Path:
    if path.is_dir() or path.name == "status.json":
        from ..core.status import require_ok

        st, folder = require_ok(path)
        if "mesh" not in (st.outputs or {}):
            raise ValueError(f"{path}: upstream record has no 'mesh' output")
        return folder / st.outputs["mesh"]
    return path


def run_measure(args: argparse.Namespace) -> int:
    from ..core.status import run_stage

    src = Path(args.inputs[0])
    name = _head_name(src) if len(args.inputs) == 1 else "batch"
    run_stage("measure", name, args.out, lambda st: _measure(args, st), record_failure=args.record_failure)
    return 0


def _head_name(src: Path) -> str:
    return src.parent.name if src.name in ("status.json", "model.npz") else (src.name if src.is_dir() else src.stem)


def _head_vertices(src: Path, base) -> tuple[np.ndarray, str]:
    from ..core.io import load_mesh
    from .definitions import to_base_frame

    if src.suffix == ".npz":
        from ..model.model import load_model

        return load_model(src).mean_head.astype(float), "model mean head"
    mesh_path = _input_mesh(src)
    V = np.asarray(load_mesh(mesh_path).vertices, float)
    if len(V) != base.n_vertices:
        raise ValueError(f"{mesh_path}: {len(V)} vertices, base topology has {base.n_vertices}; "
                         "measure wrapped heads (wrap/stabilize output)")
    return to_base_frame(V, base), "head (rigidly aligned to the base frame)"


def _measure(args, st) -> None:
    import pandas as pd

    from ..face.base_model import load_base
    from ..core.io import write_json, write_text
    from ..model.parts import load_parts

    base = load_base()
    ms = _definitions(args, load_parts(n_vertices=base.n_vertices))
    out = Path(args.out)
    heads = []
    for i, s in enumerate(args.inputs):
        V, what = _head_vertices(Path(s), base)
        heads.append((_head_name(Path(s)), str(s), what, ms.evaluate(V)))
        log.info("measure: %d/%d %s", i + 1, len(args.inputs), s)
    if len(heads) == 1:
        name, src, what, vals = heads[0]
        rows = [dict(r, value=float(v)) for r, v in zip(ms.table(), vals)]
        write_json(out / "measurements.json", {"source": src, "what": what, "measurements": rows})
        write_text(out / "measurements.csv", pd.DataFrame(rows)[["name", "type", "unit", "value", "farkas", "parts"]]
                   .to_csv(index=False))
        st.metrics = {m: round(float(v), 3) for m, v in zip(ms.names, vals)}
    else:
        table = pd.DataFrame([{"head": n, **dict(zip(ms.names, v.tolist()))} for n, _, _, v in heads])
        write_json(out / "measurements.json", {"definitions": ms.table(), "units": {m.name: m.unit for m in ms.measurements},
                                               "heads": {n: {"source": s, "what": w, **dict(zip(ms.names, v.tolist()))}
                                                         for n, s, w, v in heads}})
        write_text(out / "measurements.csv", table.to_csv(index=False))
        st.metrics = {"n_heads": len(heads)}
    st.outputs = {"measurements": "measurements.json", "csv": "measurements.csv"}


def holdout_split(scans: list[str], fraction: float = 0.2, min_train: int = 3) -> tuple[np.ndarray, str]:
    """A validation split for a group that has none: every 5th head (sorted by name, so the split
    is reproducible), as long as >= ``min_train`` heads remain for training; else no
    validation heads (the binding is then fitted on all heads and not scored)."""
    order = np.argsort(scans)
    n_val = int(np.floor(len(scans) * fraction))
    while n_val and len(scans) - n_val < min_train:
        n_val -= 1
    is_val = np.zeros(len(scans), bool)
    if n_val:
        step = len(scans) / n_val
        is_val[order[(np.arange(n_val) * step + step - 1).astype(int)]] = True
        return is_val, (f"no validation heads given: held out {n_val} of {len(scans)} "
                        f"({', '.join(sorted(np.asarray(scans)[is_val]))}) for scoring")
    return is_val, (f"no validation heads given and only {len(scans)} heads: bound on all of them, "
                    "selection not scored on held-out heads")


def run_bind(args: argparse.Namespace) -> int:
    from ..core.status import run_stage

    from ..model.model import group_of

    group = args.group or group_of(args.model)
    run_stage("measure", group, args.out, lambda st: _bind(args, st, group), record_failure=args.record_failure)
    return 0


def _bind(args, st, group) -> None:
    import pandas as pd

    from ..face.base_model import load_base
    from ..core.io import write_text
    from ..core.status import StageError
    from ..model.build import load_heads
    from ..model.model import load_model
    from .build import bind_measurements, save_binding
    from .edit import FaceEditor, edit_metrics
    from .report import write_binding_report
    from .subspace import PartSubspace

    t0 = time.perf_counter()
    base = load_base()
    model = load_model(args.model)
    ms = _definitions(args, model.parts)
    scans, heads, skipped = load_heads(args.inputs, base.n_vertices)
    val = set(args.val) if args.val is not None else {str(s) for s in model.extra.get("val_scans", [])}
    is_val = np.array([s in val for s in scans], bool)
    split_note = None
    if not is_val.any():
        is_val, split_note = holdout_split(scans)
        log.warning("group %s: %s", group, split_note)
    if (~is_val).sum() < 3:
        raise StageError(f"group {group}: measurements not bound, only {(~is_val).sum()} usable training heads "
                         f"({len(skipped)} failed upstream); the binding needs >= 3")
    space = PartSubspace(model)
    res = bind_measurements(space, ms, base, heads[~is_val], heads[is_val], args.min_r2, args.select_tol,
                            args.pool, args.folds)
    out = Path(args.out)
    save_binding(out / "binding.npz", res, ms, model.n_eigenvectors)
    steps = [{"part": p, **s} for p, sel in res.selection["per_part"].items() for s in sel.history_]
    write_text(out / "selection.csv", pd.DataFrame(steps).to_csv(index=False))
    bind_s = time.perf_counter() - t0
    # demonstration edits from the mean head: every selected measurement + demo_change, local,
    # global and local with correlation propagation
    hold = res.selection["selected"]
    editors = {"local": FaceEditor(space, ms, res.binding, hold=hold),
               "global": FaceEditor(space, ms, res.binding, hold=hold, mode="global"),
               "local + correlation": FaceEditor(space, ms, res.binding, hold=hold, correlate=True)}
    w0 = np.zeros(space.n_coefficients)
    V0 = space.generate(w0)
    m0 = ms.evaluate(V0)
    edits, mets, galleries = [], [], {}
    for kind, editor in editors.items():
        galleries[kind] = []
        for n in hold[: args.max_demo_edits]:
            r = editor.edit(w0, {n: m0[ms.index(n)] + args.demo_change}, start_vertices=V0)
            met = edit_metrics(r, ms, hold, model.parts.label, model.parts.names, base.face_mask)
            galleries[kind].append((r, met))
            if kind == "local":
                edits.append(r)
                mets.append(met)
            log.info("edit (%s): %s %+.1f -> error %.4f, %.3f s", kind, n, args.demo_change, met["max_error"], r.seconds)
    comparison = None
    if args.compare_edits and is_val.sum() and (~is_val).sum() >= 3:
        from .compare import baseline_spaces, editors_for, random_edits

        bl = baseline_spaces(heads[~is_val], base.vertices, base.faces, space.n_coefficients, methods=args.baselines)
        comparison = random_edits(editors_for(space, res, ms, base, heads[~is_val], bl), ms, heads[is_val], hold,
                                  model.parts, base.face_mask, n_edits=args.compare_edits) if hold else None
    write_binding_report(out / "report.html", group, ms, res, space, model.n_eigenvectors, edits, mets, model.faces,
                         seconds={"bind_s": round(bind_s, 2), "edits_s": round(sum(r.seconds for r in edits), 2)},
                         galleries=galleries, comparison=comparison)
    sc = res.binding.score(res.W_val, res.M_val) if len(res.W_val) else None
    if split_note:
        st.metrics["split"] = split_note
    st.outputs = {"binding": "binding.npz", "selection": "selection.csv", "report": "report.html"}
    st.metrics = st.metrics | {"group": group, "n_train": int((~is_val).sum()), "n_val": int(is_val.sum()), "skipped": skipped,
                  "selected": hold, "r2_source": res.selection["r2_source"],
                  "median_r2_val": float(np.nanmedian(sc["r2"])) if sc and np.isfinite(sc["r2"]).any() else None,
                  "demo_edit_max_error": max((m["max_error"] for m in mets), default=None),
                  "demo_edits_within_0.1": int(sum(m["max_error"] <= 0.1 for m in mets)),
                  "bind_seconds": round(bind_s, 2),
                  "selection_value_heldout": (res.value or {}).get("group"),
                  "median_edit_seconds": float(np.median([r.seconds for r in edits])) if edits else None}
    if comparison:
        from .compare import summarise

        st.metrics["random_edits"] = {k: summarise(v) for k, v in comparison.items()}


def run_edit(args: argparse.Namespace) -> int:
    from ..core.status import run_stage

    run_stage("edit-face", Path(args.model).parent.name, args.out, lambda st: _edit(args, st),
              record_failure=args.record_failure)
    return 0


def _edit(args, st) -> None:
    from ..face.base_model import load_base
    from ..core.io import load_mesh, save_mesh, write_bytes, write_json
    from ..core.report import encode_png
    from ..model.model import load_model
    from .build import load_binding
    from .edit import FaceEditor, edit_metrics, parse_edit
    from .report import edit_picture, write_edit_report
    from .subspace import PartSubspace

    base = load_base()
    model = load_model(args.model)
    ms = _definitions(args, model.parts)
    space = PartSubspace(model)
    bpath = Path(args.binding) if args.binding else Path(args.model).parent / "binding.npz"
    if args.binding or bpath.exists():
        binding, selected = load_binding(bpath, ms, model.n_eigenvectors)
    else:
        from .build import binding_from_model

        log.warning("edit: no binding given and none beside the model: measurements bound on samples of the "
                    "model's prior; no measurements are held (run bind-measurements for a selected control set)")
        binding, selected = binding_from_model(space, ms), []
    if args.head:
        mesh_path = _input_mesh(Path(args.head))
        Vh = np.asarray(load_mesh(mesh_path).vertices, float)
        if len(Vh) != base.n_vertices:
            raise ValueError(f"{mesh_path}: {len(Vh)} vertices, base topology has {base.n_vertices}")
        w0 = np.clip(space.coefficients(Vh[None])[0], -args.max_sigma, args.max_sigma)
    else:
        w0 = np.zeros(space.n_coefficients)
    V0 = space.generate(w0)
    m0 = ms.evaluate(V0)
    targets = {}
    for spec in args.edits:
        name, _, _ = spec.partition("=")
        j = ms.index(name.strip())
        n, t = parse_edit(spec, float(m0[j]), ms.measurements[j].unit)
        targets[n] = t
    if args.correlate and getattr(binding, "correlation_", None) is None:
        raise ValueError(f"{bpath if bpath.exists() else args.model}: --correlate needs a binding with the training "
                         "heads' correlation matrix (run bind-measurements)")
    editor = FaceEditor(space, ms, binding, hold=selected, hold_weight=args.hold_weight, max_sigma=args.max_sigma,
                        tol=args.tol, method=args.method, mode=args.mode, correlate=args.correlate,
                        min_correlation=args.min_correlation, pin_blend=args.blend == "pinned")
    res = editor.edit(w0, targets, start_vertices=V0)
    met = edit_metrics(res, ms, selected, model.parts.label, model.parts.names, base.face_mask)
    out = Path(args.out)
    save_mesh(base.trimesh(res.vertices), out / "edited.ply")
    save_mesh(base.trimesh(V0), out / "start.ply")
    write_json(out / "edit.json", {"targets": targets, "before": dict(zip(ms.names, res.before.tolist())),
                                   "after": dict(zip(ms.names, res.after.tolist())), "weights": res.weights.tolist(),
                                   "parts_moved": list(res.parts), "mode": args.mode, "correlate": args.correlate,
                                   "propagated": res.propagated, "method": args.method,
                                   "step_errors": res.step_errors, **met})
    write_bytes(out / "edit.png", encode_png(edit_picture(res, model.faces)))
    write_edit_report(out / "report.html", ms, res, met, selected, model.faces)
    st.outputs = {"mesh": "edited.ply", "start": "start.ply", "edit": "edit.json", "picture": "edit.png",
                  "report": "report.html"}
    st.metrics = {k: v for k, v in met.items() if k not in ("requested", "achieved")} | {
        "requested": met["requested"], "achieved": met["achieved"]}
    if met["max_error"] > 0.1:
        log.warning("edit: requested change not reached within 0.1 (max error %.3f); the coefficients hit the "
                    "+-%.1f sigma bound or the parts cannot make this change", met["max_error"], args.max_sigma)
