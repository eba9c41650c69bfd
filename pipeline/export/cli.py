"""``scan3dmm export-head STABILIZE [--texture TEXTURE] --out DIR``: the stabilized wrapped head as an
animation-ready GLB (``DIR/head.glb``: baked texture, ICT's interior fitted to it, ICT's 53
expressions by deformation transfer as morph targets; contract in ``pipeline/export/README.md``)
and ``DIR/status.json`` (stage ``export-head``; metrics: per-expression inverted triangles, lid and
lip closure, the glTF validator's summary).

``scan3dmm export-model MODEL [--binding BINDING] --out DIR``: a group's part-based model as GLB
(``--glb``, default ``DIR/model.glb``: one morph target per eigenvector and per selected
measurement; ``pipeline/export/model_glb.py``) and ``DIR/status.json`` (stage ``export-model``)."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("scan3dmm.export")


def register(subparsers) -> None:
    from ..cli import add_common

    p = subparsers.add_parser("export-head", help="a wrapped head as an animation-ready GLB (expressions, eyes, teeth)",
                              description=__doc__.splitlines()[0])
    p.add_argument("stabilized", help="stabilize status.json (or its folder) of one scan")
    p.add_argument("--texture", default=None, help="texture status.json (or folder) of the same scan: baked texture")
    p.add_argument("--method", choices=("deformation", "naive"), default="deformation",
                   help="expression transfer: deformation transfer (default) or ICT's deltas added as they are")
    p.add_argument("--no-validate", action="store_true", help="skip the Khronos glTF validator (needs node)")
    add_common(p)
    p.set_defaults(func=run_export_head)

    e = subparsers.add_parser("export-model", help="export a model as GLB with one morph target per eigenvector")
    e.add_argument("model", help="model.npz written by build-model, or its status.json / folder")
    e.add_argument("--max-per-part", type=int, default=None, help="export at most this many modes per part")
    e.add_argument("--glb", default=None, help="where to write the GLB (default DIR/model.glb)")
    e.add_argument("--binding", default=None, help="measurement binding (binding.npz or the bind-measurements "
                                                   "status.json / folder): adds the measurement sliders")
    add_common(e)
    e.set_defaults(func=run_export_model)


def run_export_model(args: argparse.Namespace) -> int:
    import os

    from ..face.base_model import load_base
    from ..core.status import run_stage
    from ..model.model import group_of, load_model
    from .model_glb import export_gltf

    out = Path(args.out)
    name = group_of(args.model)

    def fn(st):
        model = load_model(args.model)
        base = load_base()
        extra = {}
        path = export_gltf(model, Path(args.glb) if args.glb else out / "model.glb", uv=base.uv,
                           faces_uv=base.faces_uv, max_per_part=args.max_per_part, binding=args.binding, metrics=extra)
        st.outputs = {"glb": os.path.relpath(Path(path).resolve(), out.resolve())}
        st.metrics = {"morph_targets": int(sum(min(k, args.max_per_part or k) for k in model.n_eigenvectors)),
                      "bytes": path.stat().st_size}
        st.metrics.update(extra)

    run_stage("export-model", name, out, fn, args.record_failure)
    return 0


def _texture_png(path: str | None) -> tuple[bytes | None, str]:
    """PNG bytes of the baked texture, and why there is none."""
    if not path:
        return None, "no texture stage given"
    from ..core.status import read_status

    st = read_status(path)
    folder = Path(path) if Path(path).is_dir() else Path(path).parent
    if not st.ok or "texture" not in st.outputs:
        return None, f"texture stage: {st.reason or 'no colour on the scan'}"
    return (folder / st.outputs["texture"]).read_bytes(), ""


def run_export_head(args: argparse.Namespace) -> int:
    from ..face.base_model import load_base
    from ..core.io import load_mesh
    from ..core.status import require_ok, run_stage, scan_id_of
    from ..core.threads import one_blas_thread
    from .gltf import write_glb
    from .head import build_head

    out = Path(args.out)
    scan = scan_id_of(args.stabilized)

    def fn(st):
        ust, folder = require_ok(args.stabilized)
        mesh_path = folder / ust.outputs["mesh"]
        head = load_mesh(mesh_path)
        base = load_base()
        if len(head.vertices) != base.n_vertices:
            raise ValueError(f"{mesh_path}: {len(head.vertices)} vertices, not the base topology ({base.n_vertices})")
        png, why = _texture_png(args.texture)
        with one_blas_thread():
            meshes, mats, metrics = build_head(base, head.vertices, png, args.method)
        path = write_glb(out / "head.glb", meshes, mats, {"scan": scan, "source": "ICT-FaceKit (MIT)",
                                                          "transfer": args.method},
                         generator="scan3dmm export-head")
        st.outputs = {"glb": "head.glb"}
        st.metrics = dict(metrics, textured=png is not None, bytes=path.stat().st_size,
                          meshes=[m.name for m in meshes], morph_targets=len(meshes[0].target_names))
        if why:
            st.metrics["texture_missing"] = why
        if not args.no_validate:
            from ..rig.validate import node_available, require_valid

            st.metrics["validator"] = require_valid(path) if node_available() else "node not installed"

    run_stage("export-head", scan, out, fn, args.record_failure)
    return 0
