"""``scan3dmm rig-transfer SOURCE TARGET... --out DIR``, ``rig-markers``, ``rig-demo-target``.

SOURCE: ``makehuman`` (the vendored MakeHuman default rig on its base body), a ``.mhskel``
(``base.obj`` and the ``.mhw`` named in it beside it, decimetres), or a skinned ``.glb``/``.gltf``.
TARGET: any mesh file ``load_mesh`` reads. Markers: ``--source-markers`` (default: built in for
``makehuman``, else ``<source>.markers.json``) and one ``--target-markers`` per target (default
``<target stem>.markers.json`` beside it); see ``pipeline.rig.markers`` for the format and how
to place them. Per target, ``DIR/<target stem>/`` gets ``rig.glb`` (skinned, <= 4 influences),
``correspondence.npz``, ``rig_report.html`` and ``status.json``.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.rig")


def load_source(spec: str):
    """A source rig and its default markers (or None)."""
    from .makehuman import load_makehuman
    from .markers import vertex_markers

    if spec == "makehuman":
        rig, extra = load_makehuman()
        return rig, (extra["marker_names"], *vertex_markers(extra["markers"], rig.faces))
    p = Path(spec)
    if not p.exists():
        raise FileNotFoundError(f"{p}: file not found")
    if p.suffix.lower() in (".glb", ".gltf"):
        from .gltf import read_skinned_gltf

        return read_skinned_gltf(p), None
    if p.suffix.lower() == ".mhskel":
        return load_mhskel_rig(p), None
    raise ValueError(f"{p}: unsupported rig source (expected 'makehuman', .mhskel, .glb or .gltf)")


def load_mhskel_rig(path: Path):
    """A rig from upstream MakeHuman files: ``.mhskel`` + its ``weights_file`` + ``base.obj``."""
    import scipy.sparse as sp

    from .makehuman import DM_TO_MM, N_BODY, bone_order, joint_matrix, parse_mhskel, parse_mhw, parse_obj
    from .rig import Rig, bone_frames, normalize_weights

    skel = parse_mhskel(path)
    obj = path.parent / "base.obj"
    V, F = parse_obj(obj, "body")
    V = V * DM_TO_MM
    names = bone_order(skel["bones"])
    jnames = sorted(skel["joints"])
    jp = joint_matrix(skel["joints"], jnames, len(V)) @ V
    row = {n: i for i, n in enumerate(jnames)}
    b = skel["bones"]
    heads = jp[[row[b[n]["head"]] for n in names]]
    tails = jp[[row[b[n]["tail"]] for n in names]]
    planes = skel.get("planes", {})
    normals = np.full((len(names), 3), np.nan)
    for k, n in enumerate(names):
        pl = planes.get(b[n].get("rotation_plane"))
        if pl:
            a, c, d = (jp[row[x]] for x in pl)
            normals[k] = np.cross(c - a, d - c)
    wfile = path.parent / skel.get("weights_file", "default_weights.mhw")
    w = parse_mhw(wfile)
    idx = {n: i for i, n in enumerate(names)}
    r, c, v = [], [], []
    for bone, lst in w.items():
        for i, x in lst:
            if i < N_BODY and bone in idx:
                r.append(i), c.append(idx[bone]), v.append(x)
    W = normalize_weights(sp.csr_matrix((v, (r, c)), shape=(N_BODY, len(names))))
    return Rig(vertices=V[:N_BODY], faces=F, joint_names=names,
               parents=np.array([idx.get(b[n]["parent"], -1) for n in names]), joints=heads, tails=tails,
               orientations=bone_frames(heads, tails, normals), weights=W, metadata={"source": str(path)})


def _run_one(args, source, src_markers, target_path: Path, markers_path: Path, out: Path, st):
    from ..core.io import load_mesh, save_npz, write_json
    from ..geometry.topology import vertex_normals
    from .evaluate import load_ground_truth, rig_errors
    from .gltf import write_skinned_glb
    from .lbs import random_pose
    from .markers import read_markers
    from .report import rig_report
    from .transfer import RigTransfer
    from .correspondence import SurfaceCorrespondence

    mesh = load_mesh(target_path)
    Vt, Ft = np.asarray(mesh.vertices, float) * args.target_scale, np.asarray(mesh.faces, np.int64)
    if not markers_path.exists():
        raise FileNotFoundError(f"{markers_path}: target markers not found (give --target-markers)")
    t_names, t_tri, t_bary = read_markers(markers_path, Vt, Ft)
    s_names, s_tri, s_bary = src_markers
    common = [n for n in s_names if n in set(t_names)]
    if len(common) < 3:
        raise ValueError(f"{markers_path}: only {len(common)} marker names shared with the source (need >= 3)")
    si = [list(s_names).index(n) for n in common]
    ti = [t_names.index(n) for n in common]
    tr = RigTransfer(SurfaceCorrespondence(iterations=args.iterations),
                     filtering="barycentric" if args.no_filtering else args.weights,
                     max_influences=args.max_influences)
    tr.fit(source, Vt, Ft, (s_tri[si], s_bary[si]), (t_tri[ti], t_bary[ti]),
           target_normals=vertex_normals(Vt, Ft, weighting="angle"), name=target_path.stem)
    rig, corr, info = tr.rig_, tr.correspondence_, tr.info_
    write_skinned_glb(rig, out / "rig.glb")
    save_npz(out / "correspondence.npz", deformed=corr.deformed, src_tri=corr.src_tri, src_bary=corr.src_bary,
             tgt_tri=corr.tgt_tri, tgt_bary=corr.tgt_bary, similarity=corr.similarity)
    write_json(out / "joints.json", {"unit": "mm", "joints": [
        {"name": n, "parent": int(p), "position": j.tolist()} for n, p, j in zip(rig.joint_names, rig.parents, rig.joints)]})
    st.outputs.update(rig="rig.glb", correspondence="correspondence.npz", joints="joints.json")
    metrics = {k: v for k, v in info.items() if isinstance(v, (int, float, str))}
    metrics.update(target_vertices=len(Vt), joints=rig.n_joints, max_influences=int(np.diff(rig.weights.indptr).max()),
                   target_to_mm=args.target_scale, glb_unit="m", markers_used=len(common))
    if args.ground_truth:
        gt = load_ground_truth(args.ground_truth, Vt, Ft, source)
        metrics.update({f"gt_{k}": v for k, v in rig_errors(rig, gt).items()})
    stability = None
    if args.back_and_forth:
        back_markers = (t_tri[ti], t_bary[ti])
        back_tr = RigTransfer(SurfaceCorrespondence(iterations=args.iterations), filtering=tr.filtering).fit(
            rig, source.vertices, source.faces, back_markers, (s_tri[si], s_bary[si]), name="source")
        back, binfo = back_tr.rig_, back_tr.info_
        from .rig import limit_influences

        err = rig_errors(back, source.copy(weights=limit_influences(source.weights)))
        stability = [{"case": "back and forth", **err, "seconds": binfo["seconds"]}]
        metrics.update({f"back_and_forth_{k}": v for k, v in err.items()})
    if args.validate:
        from .validate import validate_gltf

        issues = validate_gltf(out / "rig.glb")[0]["issues"]
        metrics.update(gltf_validator_errors=issues["numErrors"], gltf_validator_warnings=issues["numWarnings"])
        if issues["numErrors"]:
            raise RuntimeError(f"{out / 'rig.glb'}: glTF validator reports {issues['numErrors']} errors: "
                               f"{issues['messages'][0]['message']}")
    rig_report(source, rig, random_pose(source, args.pose_angle), f"Rig transfer onto {target_path.stem}", metrics,
               stability).write(out / "rig_report.html")
    st.outputs["report"] = "rig_report.html"
    st.metrics.update(metrics)


def cmd_rig_transfer(args) -> int:
    from ..core.status import run_stage
    from .markers import read_markers

    source, default_markers = load_source(args.source)
    if args.source_markers:
        src_markers = read_markers(args.source_markers, source.vertices, source.faces)
    elif default_markers is not None:
        src_markers = default_markers
    else:
        guess = Path(args.source).with_suffix(".markers.json")
        if not guess.exists():
            raise FileNotFoundError(f"{guess}: source markers not found (give --source-markers)")
        src_markers = read_markers(guess, source.vertices, source.faces)
    if args.target_markers and len(args.target_markers) != len(args.targets):
        raise ValueError(f"got {len(args.targets)} targets but {len(args.target_markers)} --target-markers")
    for k, t in enumerate(args.targets):
        t = Path(t)
        mpath = Path(args.target_markers[k]) if args.target_markers else t.with_name(t.stem + ".markers.json")
        out = Path(args.out) / t.stem if len(args.targets) > 1 else Path(args.out)
        # a failure raises (exit 1) unless --record-failure, which records it and goes on
        run_stage("rig", t.stem, out, lambda st: _run_one(args, source, src_markers, t, mpath, out, st),
                  record_failure=args.record_failure)
    return 0


def cmd_demo_target(args) -> int:
    from ..core.io import save_mesh, write_json
    import trimesh

    from .demo import demo_character
    from .evaluate import save_ground_truth
    from .markers import write_markers
    from .makehuman import load_makehuman

    rig, (tri, bary), _ = demo_character(args.morph, args.vertices or None)
    _, extra = load_makehuman()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_mesh(trimesh.Trimesh(rig.vertices, rig.faces, process=False), out / f"{args.name}.ply")
    write_markers(out / f"{args.name}.markers.json", extra["marker_names"], tri, bary, rig.vertices, rig.faces)
    save_ground_truth(out / f"{args.name}.truth.npz", rig)
    log.info("demo target %s: morph %s, %d vertices", args.name, args.morph, len(rig.vertices))
    return 0


def cmd_markers(args) -> int:
    """Write the source's marker set (JSON) and a labelled picture (HTML) for placing them."""
    import cv2

    from ..core.report import Report
    from .markers import marker_points, read_markers, write_markers
    from .report import _render_view

    source, default = load_source(args.source)
    if args.source_markers:
        default = read_markers(args.source_markers, source.vertices, source.faces)
    if default is None:
        raise ValueError(f"{args.source}: no default markers; give --source-markers")
    names, tri, bary = default
    out = Path(args.out)
    write_markers(out / "source.markers.json", names, tri, bary, source.vertices, source.faces)
    P = marker_points(source.vertices, source.faces, tri, bary)
    rep = Report("Source markers", subtitle=f"{len(names)} markers on {args.source}: place the same points on your character")
    items = []
    for label, direction in (("front", (0, 0, 1)), ("back", (0, 0, -1)), ("left", (1, 0, 0)), ("right", (-1, 0, 0))):
        img, uv, depth_ok = _render_view(source.vertices, source.faces, P, direction, size=600)
        for n, q, ok in zip(names, uv, depth_ok):
            if ok:
                cv2.circle(img, (int(q[0]), int(q[1])), 3, (220, 30, 30), -1, cv2.LINE_AA)
                cv2.putText(img, str(n), (int(q[0]) + 4, int(q[1]) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 160), 1,
                            cv2.LINE_AA)
        items.append((img, label))
    rep.section("Marker positions").gallery(items, 600)
    rep.section("Table").table([{"name": n, "x_mm": p[0], "y_mm": p[1], "z_mm": p[2]} for n, p in zip(names, P)],
                               float_format="{:.1f}")
    rep.write(out / "source_markers.html")
    log.info("wrote %s and %s", out / "source.markers.json", out / "source_markers.html")
    return 0


def register(sub) -> None:
    from ..cli import add_common

    p = sub.add_parser("rig-transfer", help="transfer a skeleton and skinning weights onto target meshes",
                       description=__doc__.splitlines()[0])
    p.add_argument("source", help="'makehuman', a .mhskel or a skinned .glb/.gltf")
    p.add_argument("targets", nargs="+", help="target mesh files")
    add_common(p)
    p.add_argument("--source-markers", help="markers JSON on the source")
    p.add_argument("--target-markers", nargs="+", help="markers JSON per target (default <target>.markers.json)")
    p.add_argument("--target-scale", type=float, default=1.0, help="factor to millimetres of the target files")
    p.add_argument("--iterations", type=int, default=10, help="correspondence iterations")
    p.add_argument("--max-influences", type=int, default=4)
    p.add_argument("--weights", choices=["projection", "voronoi", "barycentric"], default="projection",
                   help="weights on target vertices coarser than the source: L2 projection of the source field "
                        "(default), Voronoi-area filtering (thesis Algorithm 2.1) or barycentric point samples")
    p.add_argument("--no-filtering", action="store_true", help="same as --weights barycentric")
    p.add_argument("--ground-truth", help="ground-truth .truth.npz of the target (demo): adds error metrics")
    p.add_argument("--back-and-forth", action="store_true", help="also transfer back to the source (stability)")
    p.add_argument("--validate", action="store_true", help="run the Khronos glTF validator on rig.glb")
    p.add_argument("--pose-angle", type=float, default=15.0, help="joint rotation of the report's test pose (deg)")
    p.set_defaults(func=cmd_rig_transfer)

    mk = sub.add_parser("rig-markers", help="write a source rig's marker set and a labelled picture of it")
    mk.add_argument("source", help="'makehuman', a .mhskel or a skinned .glb/.gltf")
    mk.add_argument("--source-markers", help="markers JSON on the source (default: built in for makehuman)")
    add_common(mk)
    mk.set_defaults(func=cmd_markers)

    d = sub.add_parser("rig-demo-target", help="a morphed, remeshed MakeHuman body with markers and ground truth")
    add_common(d)
    d.add_argument("--morph", default=None, help="vendored morph (male_heavy_tall, female_slim_short, male_old_heavy)")
    d.add_argument("--vertices", type=int, default=0, help="remesh to about this many vertices (0: keep)")
    d.add_argument("--name", default="target")
    d.set_defaults(func=cmd_demo_target)
