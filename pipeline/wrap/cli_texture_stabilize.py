"""The subcommands that read a wrap record: ``texture``, ``stabilize`` and ``wrap-report``
(registered by ``wrap.cli``).

``scan3dmm texture WRAP --out DIR [--scan MESH] [--size 1024]``: ``DIR/textured.obj`` (base
topology and UVs), ``textured.mtl``, ``texture.png``, ``preview.png``. WRAP is a wrap
``status.json`` / folder; the colour comes from the aligned scan the wrap used (or ``--scan``,
a coloured mesh in the base frame, mm).

``scan3dmm stabilize WRAP --out DIR``: ``DIR/stabilized.obj`` (base topology, base frame, mm):
the expression the wrap found removed (its 53 blendshape weights, ``wrap.npz``) and a mouth still
open closed: the neutral face with the mouth closed (``--params '{"neutralize": false}'``: only
an open jaw closed, a closed mouth unchanged).

``scan3dmm wrap-report STATUS... --out report.html [--ground-truth DIR]``: per scan a heat
map of the scan-to-wrap distance, the mouth before/after, the texture preview; with the demo
generator's ground-truth folder also the error to ground truth.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.wrap")


def _run_on_wrap(stage: str, args, body, long_lived=("trimesh",)) -> int:
    """Run ``body(st, wrap_status, wrap_dir, out)`` as the recorded stage ``stage`` on the wrap
    record ``args.wrap`` (one BLAS thread, as every per-scan stage; the libraries ``long_lived``
    imported first and set aside from the garbage collector, ``core.process.long_lived_imports``)."""
    from ..core.process import long_lived_imports
    from ..core.status import read_status, require_ok, run_stage
    from ..core.threads import one_blas_thread

    wrap_in = Path(args.wrap)
    out = Path(args.out)
    scan_id = args.id or read_status(wrap_in).scan

    def fn(st):
        wst, wdir = require_ok(wrap_in)
        body(st, wst, wdir, out)

    with long_lived_imports(*long_lived), one_blas_thread():
        run_stage(stage, scan_id, out, fn, args.record_failure)
    return 0


def cmd_texture(args) -> int:
    from ..face.base_model import load_base
    from ..core.io import load_mesh, write_bytes, write_text
    from ..core.render import thumbnail
    from ..core.report import encode_png
    from .texture import bake_texture, has_colour, mtl_text, obj_with_uv

    def fn(st, wst, wdir, out):
        base = load_base()
        wrapped = load_mesh(wdir / wst.outputs["mesh"])
        scan_path = Path(args.scan) if args.scan else Path(wst.metrics["scan_mesh"])
        from ..clean.working import full_resolution_scan  # the full-resolution clean mesh of a large scan

        scan = full_resolution_scan(scan_path)
        texture = None
        if has_colour(scan):
            try:
                img, stats = bake_texture(wrapped.vertices, base.faces, base.uv, base.faces_uv, scan, size=args.size,
                                          max_distance_mm=args.max_distance_mm)
            except ValueError as exc:
                raise ValueError(f"{scan_path}: {exc}") from None
            texture = "texture.png"
            write_bytes(out / texture, encode_png(img, fast=True))
            st.outputs["texture"] = texture
            st.metrics.update(stats)
        else:
            # Geometry-only scanners are common: the head still gets its UV mesh (plain
            # material), and the record says there was nothing to bake instead of failing.
            log.warning("%s: scan has neither a texture nor vertex colours; UV mesh without a texture map", scan_path)
            st.metrics.update({"scan_coverage": 0.0,
                               "note": "scan has neither a texture nor vertex colours: nothing to bake"})
        st.metrics["has_colour"] = texture is not None
        from ..core.colour import colour_kind

        st.metrics["colour_source"] = colour_kind(scan) or "none"  # texture / vertex / none
        if scan.metadata.get("colour_warnings"):  # e.g. a texture file the MTL names is missing
            st.metrics["colour_warnings"] = list(scan.metadata["colour_warnings"])
        write_text(out / "textured.mtl", mtl_text(texture))
        write_text(out / "textured.obj", obj_with_uv(wrapped.vertices, base.faces, base.uv, base.faces_uv, "textured.mtl"))
        write_bytes(out / "preview.png", encode_png(thumbnail(load_mesh(out / "textured.obj"), size=320)))
        st.outputs.update({"mesh": "textured.obj", "material": "textured.mtl", "preview": "preview.png"})
        st.metrics["wrap"] = str(wdir.resolve())

    # core.render before pyrender: it sets PYOPENGL_PLATFORM before OpenGL is imported
    return _run_on_wrap("texture", args, fn, ("trimesh", "open3d", "cv2", "pipeline.core.render", "pyrender"))


def cmd_stabilize(args) -> int:
    import inspect

    import trimesh

    from ..core.io import load_mesh, save_mesh
    from .cli import _params
    from .stabilize import MouthStabilizer

    def fn(st, wst, wdir, out):
        mesh = load_mesh(wdir / wst.outputs["mesh"])
        known = [k for k in inspect.signature(MouthStabilizer.__init__).parameters if k != "self"]
        stab = MouthStabilizer(**_params(args, known, "stabilize")).fit()
        if len(mesh.vertices) != stab.base_.n_vertices:
            raise ValueError(f"{wdir / wst.outputs['mesh']}: {len(mesh.vertices)} vertices, not the base topology")
        # The expression the wrap's prior found (weights and similarity, wrap.npz) is removed;
        # a wrap record without them (older runs) has the weights fitted by the stabilizer.
        expressions, scale, rotvec = None, 1.0, None
        arrays = wdir / wst.outputs.get("arrays", "wrap.npz")
        if arrays.is_file():
            z = np.load(arrays)
            prior = dict(zip((str(n) for n in z["prior_names"]), (float(v) for v in z["prior_values"])))
            if "rx" in prior:
                expressions = {n: w for n, w in prior.items() if n in stab.base_.expression_names}
                scale, rotvec = prior["scale"], [prior["rx"], prior["ry"], prior["rz"]]
        res = stab.transform(np.asarray(mesh.vertices, float), expressions, scale, rotvec)
        save_mesh(trimesh.Trimesh(res.vertices, stab.base_.faces, process=False), out / "stabilized.obj")
        st.outputs["mesh"] = "stabilized.obj"
        st.metrics.update({"was_open": res.was_open, "opening_before_mm": res.opening_before_mm,
                           "opening_after_mm": res.opening_after_mm,
                           "jaw_open_fit": res.jaw_open, "model_opening_mm": res.model_opening_mm,
                           "expressions_removed": {k: round(v, 4) for k, v in res.expressions.items()},
                           "expression_source": res.expression_source, "neutralized_mm": res.neutralized_mm,
                           "max_change_mm": float(np.linalg.norm(res.vertices - mesh.vertices, axis=1).max()),
                           "wrap": str(wdir.resolve())})

    return _run_on_wrap("stabilize", args, fn)


def cmd_report(args) -> int:
    from .report import wrap_report

    wrap_report([Path(p) for p in args.status], Path(args.out),
                Path(args.ground_truth) if args.ground_truth else None)
    return 0


def register(subparsers) -> None:
    from ..cli import add_common

    p = subparsers.add_parser("texture", help="bake the scan colour into the base UV layout (PNG + MTL)")
    p.add_argument("wrap", help="wrap status.json or folder")
    p.add_argument("--scan", help="coloured scan mesh in the base frame (default: the one the wrap used)")
    p.add_argument("--size", type=int, default=1024, help="texture size in pixels (default 1024)")
    p.add_argument("--max-distance-mm", type=float, default=3.0,
                   help="texels farther than this from the scan are inpainted (default 3)")
    p.add_argument("--id", help="scan id for the record")
    add_common(p)
    p.set_defaults(func=cmd_texture)

    p = subparsers.add_parser("stabilize", help="close an open mouth (Laplacian surface editing)")
    p.add_argument("wrap", help="wrap status.json or folder")
    p.add_argument("--params", help="JSON object of MouthStabilizer parameters (open_threshold_mm, ...)")
    p.add_argument("--id", help="scan id for the record")
    add_common(p)
    p.set_defaults(func=cmd_stabilize)

    p = subparsers.add_parser("wrap-report", help="HTML report of wrap, texture and stabilize")
    p.add_argument("status", nargs="+", help="wrap / texture / stabilize status.json files")
    p.add_argument("--ground-truth", help="demo-data ground_truth folder (error to ground truth)")
    add_common(p)
    p.set_defaults(func=cmd_report)
