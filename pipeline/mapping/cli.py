"""``scan3dmm map-edit MESH_A MESH_B --map MAP --landmarks JSON --out DIR``: local ILSCM edit
of a cross-surface map; ``scan3dmm map-edit-example --out DIR`` writes a ground-truth example
(two ICT identities, B remeshed, a map drifted in one region, landmark pairs)."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..cli import add_common

log = logging.getLogger("scan3dmm.mapping")


def register(sub) -> None:
    p = sub.add_parser("map-edit", help="edit a cross-surface map locally from landmark pairs (ILSCM)",
                       description=__doc__.splitlines()[0])
    p.add_argument("mesh_a")
    p.add_argument("mesh_b")
    p.add_argument("--map", required=True, help="initial cross map (.npz or .json: tri_ab, bary_ab, tri_ba, bary_ba)")
    p.add_argument("--landmarks", required=True, help="landmark pairs grouped into regions (JSON)")
    p.add_argument("--truth", help="optional ground-truth cross map: adds error statistics")
    p.add_argument("--to-mm", type=float, default=1.0, help="scale of the mesh units to millimetres (recorded)")
    p.add_argument("--lambda0", type=float, default=1000.0)
    p.add_argument("--xi", type=float, default=0.001)
    p.add_argument("--mu", type=float, default=1000.0, help="weight of the boundary terms E_B, E_B*")
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--no-report", action="store_true")
    add_common(p)
    p.set_defaults(func=run_map_edit)

    q = sub.add_parser("map-edit-example", help="write a ground-truth map-edit example from the base head")
    q.add_argument("--region", default="nose", choices=["nose", "mouth", "ear"])
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--remesh", default="isotropic", choices=["isotropic", "decimate", "none"])
    q.add_argument("--amplitude", type=float, default=3.0, help="drift of the initial map (mm)")
    add_common(q)
    q.set_defaults(func=run_example)


def run_example(args) -> int:
    import trimesh

    from ..core.io import save_mesh, write_json
    from .maps import save_landmarks, save_map
    from .synthetic import make_case

    out = Path(args.out)
    case = make_case(args.region, args.seed, None if args.remesh == "none" else args.remesh, args.amplitude)
    save_mesh(trimesh.Trimesh(case.VA, case.FA, process=False), out / "mesh_a.ply")
    save_mesh(trimesh.Trimesh(case.VB, case.FB, process=False), out / "mesh_b.ply")
    save_map(out / "map_initial.npz", case.initial)
    save_map(out / "map_truth.npz", case.truth)
    save_landmarks(out / "landmarks.json", case.regions)
    write_json(out / "example.json", {"case": case.name, "region": args.region, "seed": args.seed,
                                      "remesh": args.remesh, "amplitude_mm": args.amplitude, "units": "mm"})
    log.info("example %s written to %s", case.name, out)
    return 0


def run_map_edit(args) -> int:
    from ..core.io import load_mesh
    from ..core.status import run_stage
    from .maps import load_landmarks, load_map

    out = Path(args.out)

    def work(st):
        A = load_mesh(args.mesh_a)
        B = load_mesh(args.mesh_b)
        VA = np.asarray(A.vertices, float) * args.to_mm
        VB = np.asarray(B.vertices, float) * args.to_mm
        FA, FB = np.asarray(A.faces, np.int64), np.asarray(B.faces, np.int64)
        cmap = load_map(args.map)
        try:
            cmap.validate(VA, FA, VB, FB, str(args.map))
        except ValueError as exc:
            raise ValueError(f"{args.map}: does not fit the meshes ({exc})") from None
        regions = load_landmarks(args.landmarks, len(FA), len(FB))
        truth = load_map(args.truth) if args.truth else None
        result = edit_and_write(VA, FA, VB, FB, cmap, regions, out, truth=truth, lambda0=args.lambda0, xi=args.xi,
                                mu=args.mu, max_iter=args.max_iter, report=not args.no_report)
        st.outputs.update(result["outputs"])
        st.metrics.update(result["metrics"])
        st.metrics["to_mm"] = args.to_mm

    run_stage("map-edit", out.name, out, work, args.record_failure)
    return 0


def edit_and_write(VA, FA, VB, FB, cmap, regions, out: Path, truth=None, report: bool = True, **params) -> dict:
    """Run the edit, write the edited map, metrics JSON and the HTML report; ``params``: the
    ``ILSCM`` parameters."""
    from ..core.io import write_json
    from .edit import MapEditor
    from .ilscm import ILSCM
    from .maps import save_map
    from .metrics import geodesic_error, point_distance

    ed = MapEditor(ILSCM(**params)).fit(VA, FA, VB, FB, cmap, regions)
    save_map(out / "map_edited.npz", ed.map_)
    rows, rep_regions = [], []
    seg_a_all = np.zeros(len(VA), bool)
    for info in ed.regions_:
        row = {"region": info.name, "landmarks": info.n_landmarks, "skipped": info.skipped,
               "landmark_err_before_mm": float(info.landmark_error_before.max()), "seconds": info.seconds}
        r = {"name": info.name, "landmarks_a": regions[[x.name for x in regions].index(info.name)].on_a.points(VA, FA)}
        if not info.skipped:
            p, s = info.problem, info.solver
            va, vb = p.patch_a.vid, p.patch_b.vid
            seg_a_all[va] = True
            row.update(source=p.source, faces_source=len(p.src.F), faces_target=len(p.tgt.F),
                       flatten_source=p.src.method, flatten_target=p.tgt.method, iterations=s.n_iter_,
                       final_lambda=s.lambda_, converged=s.converged_, ilscm_seconds=s.seconds_,
                       linear_solves=s.n_solves_, factorizations=s.n_factorizations_,
                       flips_initial=info.flips_initial, flips_final=info.flips_final,
                       landmark_err_after_mm=float(info.landmark_error_after.max()),
                       boundary_star_gap=p.boundary_star_gap)
            r.update(segment_a=va, segment_b=vb, history=s.history_)
        rows.append(row)
        rep_regions.append(r)
    metrics = {"regions": rows, "solver": solver_record(rows)}
    if truth is not None:
        e0 = point_distance(VB, FB, cmap.ab, truth.ab)
        e1 = point_distance(VB, FB, ed.map_.ab, truth.ab)
        inside = np.flatnonzero(seg_a_all)
        g0 = geodesic_error(VB, FB, cmap.ab, truth.ab, inside) if len(inside) else np.zeros(0)
        g1 = geodesic_error(VB, FB, ed.map_.ab, truth.ab, inside) if len(inside) else np.zeros(0)
        metrics["ground_truth"] = {"geodesic_inside_before": float(g0.mean()) if len(g0) else 0.0,
                                   "geodesic_inside_after": float(g1.mean()) if len(g1) else 0.0,
                                   "mean_all_before": float(e0.mean()), "mean_all_after": float(e1.mean()),
                                   "max_outside_change": float(np.abs(e1 - e0)[~seg_a_all].max(initial=0.0))}
    write_json(out / "map_edit.json", metrics)
    outputs = {"map": "map_edited.npz", "metrics": "map_edit.json"}
    if report:
        from .report import build_report

        build_report(VA, FA, VB, FB, cmap, ed.map_, rep_regions, metrics, out / "report.html")
        outputs["report"] = "report.html"
    flat = {k: v for k, v in metrics.get("ground_truth", {}).items()}
    flat["regions_edited"] = sum(not r["skipped"] for r in rows)
    flat["flips_final"] = int(sum(r.get("flips_final", 0) for r in rows))
    flat["solver"] = metrics["solver"]
    if not flat["solver"]["converged"]:
        log.warning("map-edit: ILSCM did not converge in %s (%d iterations, landmark residual %.3g mm)",
                    ", ".join(flat["solver"]["not_converged"]), flat["solver"]["iterations"], flat["solver"]["residual"])
    return {"outputs": outputs, "metrics": flat, "editor": ed}


def solver_record(rows: list[dict]) -> dict:
    """The status record of the ILSCM solves (one per edited region): ``converged`` (every
    region's ILSCM reached its landmark tolerance), ``iterations`` (the most any region used),
    ``residual`` (the largest landmark residual after the edit, mm), ``not_converged`` (regions)."""
    done = [r for r in rows if not r["skipped"]]
    bad = [r["region"] for r in done if not r["converged"]]
    return {"name": "ILSCM (thesis section 3.2)", "converged": not bad,
            "iterations": int(max((r["iterations"] for r in done), default=0)),
            "residual": float(max((r["landmark_err_after_mm"] for r in done), default=0.0)),
            "residual_unit": "mm (landmark)", "not_converged": bad}
