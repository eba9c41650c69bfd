"""``scan3dmm wrap SCAN --landmarks JSON --out DIR``, ``scan3dmm texture WRAP --out DIR``,
``scan3dmm stabilize WRAP --out DIR``, ``scan3dmm wrap-report STATUS... --out report.html``.

``wrap`` writes ``DIR/wrapped.obj`` (base topology, base frame, mm), ``DIR/wrapped_scan.obj``
(same vertices in the raw scan's coordinates and units), ``DIR/wrap.npz`` (per-vertex distance
to the scan, accepted matches) and ``DIR/status.json``. SCAN is the aligned scan mesh (base
frame, mm) or a landmarks stage ``status.json`` / folder (then ``--landmarks`` is optional).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..core.threads import one_blas_thread

log = logging.getLogger("scan3dmm.wrap")


def _scan_id(args, path: Path) -> str:
    from ..core.status import scan_id_of

    return getattr(args, "id", None) or scan_id_of(path)


def _params(args, known, what: str) -> dict:
    """The ``--params`` JSON object, every key one of ``known``."""
    params = json.loads(args.params) if getattr(args, "params", None) else {}
    unknown = set(params) - set(known)
    if unknown:
        raise ValueError(f"--params: unknown {what} parameters {sorted(unknown)} (known: {', '.join(known)})")
    return params


def cmd_wrap(args) -> int:
    import trimesh

    from ..core.io import load_mesh, save_mesh, save_npz
    from ..core.status import run_stage
    from .frames import apply, read_landmarks, resolve_inputs
    from .wrap import Wrapper

    scan = Path(args.scan)
    out = Path(args.out)

    def fn(st):
        params = _params(args, Wrapper.param_names(), "wrap")
        mesh_path, lm_path = resolve_inputs(scan, args.landmarks)
        mesh = load_mesh(mesh_path)
        lms = read_landmarks(lm_path)
        w = Wrapper(**params).fit()
        res = w.wrap(np.asarray(mesh.vertices, float), np.asarray(mesh.faces), lms)
        faces = w.base_.faces
        save_mesh(trimesh.Trimesh(res.vertices, faces, process=False), out / "wrapped.obj")
        save_mesh(trimesh.Trimesh(apply(lms.base_to_raw, res.vertices), faces, process=False), out / "wrapped_scan.obj")
        save_npz(out / "wrap.npz", distance=res.distance, valid=res.valid,
                 prior_names=np.array(list(res.prior)), prior_values=np.array(list(res.prior.values())))
        st.outputs.update({"mesh": "wrapped.obj", "mesh_scan": "wrapped_scan.obj", "arrays": "wrap.npz"})
        st.metrics.update(res.metrics)
        st.metrics.update({"scan_mesh": str(Path(mesh_path).resolve()), "landmarks": str(Path(lm_path).resolve()),
                           "raw_to_base": lms.raw_to_base})

    from ..core.process import long_lived_imports

    with long_lived_imports("trimesh", "open3d", "scipy.sparse"), one_blas_thread():
        run_stage("wrap", _scan_id(args, scan), out, fn, args.record_failure)
    return 0


def register(subparsers) -> None:
    from ..cli import add_common
    from ..face.stage_cli import scan_stage_parser

    p = scan_stage_parser(subparsers, "wrap", "non-rigid registration of the base head onto an aligned scan",
                          __doc__.splitlines()[0], "aligned scan mesh (base frame, mm) or landmarks status.json / folder")
    p.add_argument("--landmarks", help="landmarks.json (data contract); default: from the landmarks record")
    p.add_argument("--params", help="JSON object overriding wrap parameters (the keywords of pipeline.wrap.wrap.Wrapper)")
    add_common(p)
    p.set_defaults(func=cmd_wrap)
    from . import cli_texture_stabilize

    cli_texture_stabilize.register(subparsers)
