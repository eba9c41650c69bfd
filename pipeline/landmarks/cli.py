"""``scan3dmm landmarks SCAN --out DIR`` and ``scan3dmm landmarks-report``.

SCAN is a cleaned scan's ``status.json`` (or its folder), or any mesh file: a raw scan in any
unit, textured or not, is first cleaned in-process with ``pipeline.clean`` (written to
``DIR/clean/``). Writes ``DIR/landmarks.json`` (data contract), ``DIR/aligned.ply`` (the clean
scan similarity-aligned to the base frame, mm), QA pictures ``views.png`` (the 42-view contact
sheet with detector scores), ``frontal.png`` (canonical view with the 68 points),
``ear_right.png``/``ear_left.png``, and ``DIR/status.json``.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.landmarks")


def _scan_id(path: Path) -> str:
    from ..core.status import scan_id_of

    return scan_id_of(path)


def load_clean_input(scan: str | Path, out: Path):
    """(clean mesh in mm, raw_to_clean 4x4, source description) for a clean status/folder or a
    raw mesh file (cleaned in-process into ``out/clean``)."""
    from ..core.io import load_mesh
    from ..core.status import read_status, require_ok

    p = Path(scan)
    if p.is_dir() or p.name == "status.json":
        st = read_status(p)
        if st.stage != "clean":
            # A demo-data record: its mesh is raw.
            st, folder = require_ok(p)
            return load_clean_input(folder / st.outputs["mesh"], out)
        st, folder = require_ok(p)
        from ..clean.working import working_mesh_path  # a large scan's decimated copy, else the clean mesh

        mesh = load_mesh(working_mesh_path(st, folder))
        M = np.asarray(st.metrics.get("raw_to_clean", np.eye(4)), float)
        return mesh, M, {"clean_status": str(p), "unit": st.metrics.get("unit", "mm")}
    # A raw mesh goes through the clean stage (its unit from ``clean.units.detect_unit``, the
    # house's one unit heuristic), then is read back as a clean record.
    from ..clean.cli import clean_one
    from ..clean.repair import CleanParams

    log.info("%s: raw scan, cleaning it first (%s)", p, out / "clean")
    clean_one(str(p), str(out / "clean"), CleanParams(), record_failure=False, scan_id=_scan_id(p))
    return load_clean_input(out / "clean" / "status.json", out)


def landmarks_one(scan: str, out: str, record_failure: bool = False, scan_id: str | None = None, **params):
    from ..core.io import save_mesh, write_bytes, write_json
    from ..core.report import encode_png
    from ..core.status import run_stage
    from ..face.base_model import load_base
    from .landmarker import ScanLandmarker
    from .qa import contact_sheet, draw_landmarks

    out = Path(out)
    sid = scan_id or _scan_id(Path(scan))

    def work(st):
        mesh, raw_to_clean, src = load_clean_input(scan, out)
        res = ScanLandmarker(**params).fit(mesh).result_
        base = load_base()
        clean_to_raw = np.linalg.inv(raw_to_clean)
        to_raw = lambda X: np.asarray(X, float) @ clean_to_raw[:3, :3].T + clean_to_raw[:3, 3]  # noqa: E731
        sim = res.similarity
        doc = {
            "scan": sid,
            "ibug68": {"scan": to_raw(res.landmarks68), "base": sim.apply(res.landmarks68),
                       "confidence": res.confidence68, "triangles": res.triangles68,
                       "barycentric": res.barycentric68},
            "similarity": sim.to_json(),
            "raw_to_clean": raw_to_clean, "raw_to_base": sim.matrix @ raw_to_clean,
            "views": {"scores": [None if not np.isfinite(s) else float(s) for s in res.view_scores],
                      "best": res.best_view, "roll_deg": res.roll_deg, "refine_scores": res.refine_scores},
            "timings": res.timings, "source": src,
        }
        if res.diagnostics.get("model68") is not None:
            # ICT's 68 landmark vertices on the model fitted to the scan (ICT's convention; the
            # ``ibug68`` points are the detections regularised by that fit)
            m68 = np.asarray(res.diagnostics["model68"], float)
            doc["model68"] = {"scan": to_raw(m68), "base": sim.apply(m68)}
        if res.ears is not None:
            doc["ears"] = {"names": base.ear_landmark_labels(), "scan": to_raw(res.ears), "base": sim.apply(res.ears),
                           "confidence": res.ear_confidence,
                           # per ear (right, left): which step of the fallback order placed it
                           "method": list(res.ear_kinds)}
        write_json(out / "landmarks.json", doc)
        aligned = mesh.copy()
        aligned.apply_transform(sim.matrix)
        # A textured scan keeps its texture (OBJ + MTL + PNG); otherwise PLY with vertex colours.
        aligned_name = "aligned.obj" if getattr(mesh.visual, "kind", None) == "texture" else "aligned.ply"
        save_mesh(aligned, out / aligned_name)
        st.outputs = {"landmarks": "landmarks.json", "aligned": aligned_name}
        if res.view_images:
            write_bytes(out / "views.png", encode_png(contact_sheet(res.view_images, res.view_scores, res.best_view), fast=True))
            st.outputs["views"] = "views.png"
        if res.frontal_image is not None:
            write_bytes(out / "frontal.png", encode_png(draw_landmarks(res.frontal_image, res.frontal_uv), fast=True))
            st.outputs["frontal"] = "frontal.png"
        for name, img in res.ear_images:
            write_bytes(out / f"ear_{name}.png", encode_png(img, fast=True))
            st.outputs[f"ear_{name}"] = f"ear_{name}.png"
        finite = np.asarray([s for s in res.view_scores if np.isfinite(s)])
        from ..core.colour import colour_record  # which modality the views were rendered in

        st.metrics = {"best_score": float(np.max(finite)), "views_with_face": int(len(finite)),
                      "best_view": res.best_view, "roll_deg": res.roll_deg, "scale": sim.scale,
                      "inner51_rms_mm": sim.rms, "timings": res.timings,
                      "ear_confidence": None if res.ear_confidence is None else float(np.mean(res.ear_confidence)),
                      **colour_record(mesh, params.get("use_color", True))}
        log.info("%s: landmarks done, best view %d (score %.2f), inner-51 rms %.2f mm", sid, res.best_view,
                 st.metrics["best_score"], sim.rms)

    return run_stage("landmarks", sid, out, work, record_failure=record_failure)


def _run(args) -> int:
    from ..core.process import long_lived_imports
    from ..core.threads import one_blas_thread

    # the stage's libraries set aside from the cyclic GC (``core.process``); pipeline.core.render
    # before pyrender: it sets PYOPENGL_PLATFORM before OpenGL is imported
    with long_lived_imports("trimesh", "open3d", "pipeline.core.render", "pyrender"), one_blas_thread():
        landmarks_one(args.scan, args.out, record_failure=args.record_failure, scan_id=args.id,
                      n_views=args.views, ears=not args.no_ears, ear_method=args.ear_method,
                      model_fit=args.model_fit, cavity=args.cavity_mm, hole_mm=args.hole_mm)
    return 0


def _report(args) -> int:
    from .report import landmark_report

    landmark_report([Path(p) for p in args.statuses], Path(args.out), truth_root=args.truth)
    return 0


def register(sub) -> None:
    from ..cli import add_common

    p = sub.add_parser("landmarks", help="68 iBUG + ear landmarks and similarity alignment of a scan",
                       description=__doc__.splitlines()[0])
    p.add_argument("scan", help="clean status.json / folder, or a raw mesh file (any unit)")
    p.add_argument("--id", help="scan id (default: from the path)")
    p.add_argument("--views", type=int, default=42, help="cameras on the Fibonacci sphere (default 42)")
    p.add_argument("--model-fit", type=float, default=0.5, metavar="W",
                   help="weight of the base model fitted to the aligned scan against the detections "
                        "(default 0.5; 0: detections only)")
    p.add_argument("--cavity-mm", type=float, default=2.5, metavar="R",
                   help="untextured scans: also render the scan shaded by its concavity at this scale, so lid "
                        "creases and the lip line show (default 2.5 mm; 0: grey renders only)")
    p.add_argument("--hole-mm", type=float, default=3.0, metavar="D",
                   help="a model-fitted landmark farther than this from the scan lies over a hole and keeps the "
                        "model's position (default 3 mm; 0: always snapped onto the scan)")
    p.add_argument("--no-ears", action="store_true", help="skip the ear landmarks")
    p.add_argument("--ear-method", choices=("icp", "ecc"), default="icp",
                   help="icp: 3D registration of the base ear region, ECC fallback (default); ecc: 2D ECC only")
    add_common(p)
    p.set_defaults(func=_run)

    r = sub.add_parser("landmarks-report", help="HTML report over landmark records")
    r.add_argument("statuses", nargs="+", help="landmarks status.json files")
    r.add_argument("--truth", help="demo data folder with ground_truth/{scan}/ground_truth.npz (errors per group)")
    r.add_argument("--out", required=True, help="report HTML path")
    r.set_defaults(func=_report)
