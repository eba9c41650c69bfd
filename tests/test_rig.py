"""Rig transfer (issue 7): I/O, correspondence, joints, weights, LBS, baselines, CLI."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from pipeline.rig.correspondence import Correspondence
from pipeline.rig.evaluate import rig_errors
from pipeline.rig.gltf import read_skinned_gltf, write_skinned_glb
from pipeline.rig.lbs import pose_joints, pose_vertices, random_pose
from pipeline.rig.makehuman import load_makehuman
from pipeline.rig.markers import read_markers, vertex_markers
from pipeline.rig.rig import limit_influences, top_influences
from pipeline.rig.transfer import RigTransfer
from pipeline.rig.validate import node_available, validate_gltf

from report_checks import assert_pictures, headings

SAMPLES = Path(__file__).resolve().parents[1] / "models" / "vendor" / "gltf-samples"


@pytest.fixture(scope="module")
def base():
    rig, extra = load_makehuman()
    return rig, vertex_markers(extra["markers"], rig.faces)


def _row_sums(W):
    return np.asarray(sp.csr_matrix(W).sum(1)).ravel()


def test_makehuman_rig_is_consistent(base):
    rig, _ = base
    assert rig.n_joints == 163 and len(rig.vertices) == 13380
    assert np.allclose(_row_sums(rig.weights), 1.0, atol=1e-6)
    # millimetres: the base body is about 1.65 m tall
    assert 1500 < np.ptp(rig.vertices[:, 1]) < 1800
    # joints lie inside the body's bounding box, orientations are rotations
    assert (rig.joints >= rig.vertices.min(0) - 1).all() and (rig.joints <= rig.vertices.max(0) + 1).all()
    assert np.allclose(np.linalg.det(rig.orientations), 1.0)


def test_limit_influences_keeps_largest_and_renormalizes():
    W = sp.csr_matrix(np.array([[0.1, 0.2, 0.3, 0.15, 0.25, 0.0], [0.5, 0.5, 0, 0, 0, 0.0]]))
    L = limit_influences(W, 4).toarray()
    assert (np.count_nonzero(L, axis=1) <= 4).all()
    assert np.allclose(L.sum(1), 1.0)
    assert L[0, 0] == 0 and np.isclose(L[0, 2], 0.3 / 0.9)
    idx, val = top_influences(W, 4)
    assert idx[0].tolist() == [2, 4, 1, 3] and np.isclose(val[1].sum(), 1.0)


def test_self_transfer_identity_gives_the_same_rig(base):
    src, _ = base
    ident = Correspondence.identity(src.vertices, src.faces)
    rig = src
    for _ in range(3):
        rig = RigTransfer().fit(rig, src.vertices, src.faces, correspondence=ident).rig_
    assert np.abs(rig.joints - src.joints).max() < 1e-6
    assert np.abs(rig.orientations - src.orientations).max() < 1e-8
    assert abs(rig.weights - limit_influences(src.weights)).max() < 1e-12
    assert np.diff(rig.weights.indptr).max() <= 4
    assert np.allclose(_row_sums(rig.weights), 1.0)


def test_self_transfer_computed_correspondence(base):
    src, markers = base
    tr = RigTransfer().fit(src, src.vertices, src.faces, markers, markers)
    rig, corr, info = tr.rig_, tr.correspondence_, tr.info_
    err = rig_errors(rig, src.copy(weights=limit_influences(src.weights)))
    # Self-transfer is exact up to round-off; measured (SuperLU / CHOLMOD solves): joints 8.0e-9 /
    # 2.2e-8 %, weights 7.2e-7 / 5.0e-7 (max), 1.2e-4 / 8.2e-5 (L1 per vertex), orientations 7.1e-7 /
    # 1.0e-6 deg, surface 6.2e-7 mm.
    assert err["joint_error_pct"] <= 5e-8 and err["weight_error"] <= 5e-6
    assert err["weight_l1_per_vertex"] <= 1e-3 and err["orientation_error_deg"] <= 5e-6
    assert info["source_to_target_mean_mm"] < 5e-6
    assert np.diff(rig.weights.indptr).max() <= 4 and np.allclose(_row_sums(rig.weights), 1.0)


@pytest.fixture(scope="module")
def coarse_body():
    """A morphed body (exact rig) and its 2k decimation with interpolated ground truth."""
    from pipeline.rig.demo import demo_character

    target, tmark, smark = demo_character("male_old_heavy", 2000)
    fine, _, _ = demo_character("male_old_heavy")
    return target, tmark, smark, fine


def test_transfer_to_coarse_morphed_body_filters_and_stays_close(coarse_body):
    target, tmark, smark, _ = coarse_body
    src, _ = load_makehuman()
    tr = RigTransfer().fit(src, target.vertices, target.faces, smark, tmark)
    rig, corr, info = tr.rig_, tr.correspondence_, tr.info_
    assert info["filtered_vertices"] > 0.5 * len(target.vertices)   # 2k target is coarser than 13k source
    assert info["weight_method"] == "projection"
    err = rig_errors(rig, target)
    assert err["joint_error_pct"] < 1.5, err
    assert np.diff(rig.weights.indptr).max() <= 4 and np.allclose(_row_sums(rig.weights), 1.0)
    # joints embedded through the surface stay inside the target's bounding box
    assert (rig.joints > target.vertices.min(0)).all() and (rig.joints < target.vertices.max(0)).all()


def test_dense_surface_error_measures_the_field(coarse_body):
    from pipeline.rig.baselines import nearest_point_weights
    from pipeline.rig.evaluate import DenseSurfaceError

    target, _, _, fine = coarse_body
    pose = random_pose(fine, 15.0)
    # the original rig against itself: every point maps to itself, zero error
    own = DenseSurfaceError(fine, fine, pose)(fine.weights)
    assert own["field_weight_error"] < 1e-9 and own["surface_posed_error_mm"] < 1e-6
    ev = DenseSurfaceError(target, fine, pose)
    assert ev.kept_fraction > 0.95 and set(ev.regions) == {"hands", "feet"}
    gt = ev(target.weights)
    # ground truth point samples reproduce the field closely, but not exactly between vertices
    assert 1e-5 < gt["field_weight_error"] < 2e-3 and gt["surface_posed_error_mm"] < 3.0
    # weights copied from the nearest vertex of a shifted body are clearly worse
    shifted = nearest_point_weights(fine.weights, fine.vertices + [0.0, 30.0, 0.0], target.vertices)
    bad = ev(shifted)
    assert bad["field_weight_error"] > 2 * gt["field_weight_error"]
    assert bad["surface_posed_error_mm"] > gt["surface_posed_error_mm"] + 1.0
    # thin parts are harder: the hands' field error exceeds the whole body's
    assert gt["field_weight_error_hands"] > gt["field_weight_error"]


def test_projection_reproduces_the_field_better_than_point_samples(coarse_body):
    """Exact correspondence (source = the original body): on the coarse target the L2 projection
    reproduces the weight field over the surface better than barycentric point samples."""
    from pipeline.rig.evaluate import DenseSurfaceError
    from pipeline.geometry.closest import closest_points
    from pipeline.rig.weights import transfer_weights

    target, _, _, fine = coarse_body
    _, tri, bary, _ = closest_points(target.vertices, fine.vertices, fine.faces)
    ev = DenseSurfaceError(target, fine)
    err = {}
    for method in ("projection", "voronoi", "barycentric"):
        W, info = transfer_weights(fine.weights, fine.vertices, fine.faces, target.vertices, target.faces, tri, bary,
                                   filtering=method, return_info=True)
        W = limit_influences(W)
        assert np.allclose(_row_sums(W), 1.0) and np.diff(W.indptr).max() <= 4
        err[method] = ev(W)["field_weight_error"]
    assert err["projection"] < 0.97 * err["barycentric"], err
    assert 0 < err["voronoi"] < 2 * err["barycentric"]


def test_projection_keeps_partition_of_unity(coarse_body):
    from pipeline.geometry.closest import closest_points
    from pipeline.rig.weights import project_weights

    target, _, _, fine = coarse_body
    _, tri, bary, _ = closest_points(target.vertices, fine.vertices, fine.faces)
    ones = sp.csr_matrix(np.ones((len(fine.vertices), 1)))
    fixed = sp.csr_matrix(np.ones((len(target.vertices), 1)))
    solve = np.arange(0, len(target.vertices), 2)
    W = project_weights(ones, fine.vertices, fine.faces, target.vertices, target.faces, fixed, solve)
    assert np.abs(W.toarray() - 1.0).max() < 1e-8


@pytest.mark.parametrize("method", ["voronoi", "barycentric"])
def test_self_transfer_identity_other_weight_schemes(base, method):
    src, _ = base
    ident = Correspondence.identity(src.vertices, src.faces)
    tr = RigTransfer(filtering=method).fit(src, src.vertices, src.faces, correspondence=ident)
    rig, info = tr.rig_, tr.info_
    assert info["filtered_vertices"] == 0
    assert abs(rig.weights - limit_influences(src.weights)).max() < 1e-12


def test_lbs_rest_pose_and_rigid_root(base):
    rig, _ = base
    I = np.tile(np.eye(3), (rig.n_joints, 1, 1))
    assert np.abs(pose_vertices(rig, I) - rig.vertices).max() < 1e-9
    R = I.copy()
    R[0] = random_pose(rig, 40.0)[0]      # only the root rotates: the whole body turns rigidly
    P = pose_vertices(rig, R)
    d = np.linalg.norm(P[:, None] - P[None, :50], axis=2)
    d0 = np.linalg.norm(rig.vertices[:, None] - rig.vertices[None, :50], axis=2)
    assert np.abs(d - d0).max() < 1e-6 and np.abs(P - rig.vertices).max() > 10
    assert np.allclose(pose_joints(rig, I), rig.joints)


@pytest.mark.parametrize("name", ["RiggedSimple.glb", "CesiumMan.glb"])
def test_glb_round_trip_real_characters(name, tmp_path):
    rig = read_skinned_gltf(SAMPLES / name)
    assert np.allclose(_row_sums(rig.weights), 1.0)
    out = write_skinned_glb(rig, tmp_path / "rt.glb")
    back = read_skinned_gltf(out)
    assert back.joint_names == rig.joint_names and (back.parents == rig.parents).all()
    assert np.abs(back.vertices - rig.vertices).max() < 1e-3       # float32 metres
    assert np.abs(back.joints - rig.joints).max() < 1e-3
    assert abs(back.weights - limit_influences(rig.weights)).max() < 1e-6


def test_makehuman_glb_has_four_influences_and_loads(base, tmp_path):
    from pipeline.core.io import load_mesh

    rig, _ = base
    path = write_skinned_glb(rig, tmp_path / "mh.glb")
    back = read_skinned_gltf(path)
    assert np.diff(back.weights.indptr).max() <= 4
    assert np.allclose(_row_sums(back.weights), 1.0, atol=1e-6)
    assert abs(back.weights - limit_influences(rig.weights)).max() < 1e-6
    mesh = load_mesh(path)
    assert len(mesh.vertices) == len(rig.vertices)


@pytest.mark.skipif(not node_available(), reason="node is not installed")
def test_khronos_validator_accepts_export(base, tmp_path):
    rig, _ = base
    path = write_skinned_glb(rig, tmp_path / "mh.glb")
    rep = validate_gltf(path)[0]["issues"]
    assert rep["numErrors"] == 0, rep["messages"][:3]


def test_markers_file_errors_name_the_file(base, tmp_path):
    rig, _ = base
    p = tmp_path / "bad.markers.json"
    p.write_text(json.dumps({"markers": [{"name": "a", "triangle": 10 ** 9, "barycentric": [1, 0, 0]}]}))
    with pytest.raises(ValueError, match="bad.markers.json"):
        read_markers(p, rig.vertices, rig.faces)
    p.write_text(json.dumps({"unit": "mm", "markers": [{"name": "top", "position": rig.vertices[5].tolist()}]}))
    names, tri, bary = read_markers(p, rig.vertices, rig.faces)
    assert names == ["top"] and np.allclose(bary @ rig.vertices[rig.faces[tri[0]]], rig.vertices[5])


def test_robust_skin_weights_transfer_on_identity(base):
    from pipeline.rig.baselines import nearest_point_weights, robust_weights_transfer

    rig, _ = base
    W = limit_influences(rig.weights)
    Wr, info = robust_weights_transfer(W, rig.vertices, rig.faces, rig.vertices, rig.faces)
    assert info["matched_fraction"] > 0.99 and abs(Wr - W).max() < 1e-6
    assert abs(nearest_point_weights(W, rig.vertices, rig.vertices) - W).max() < 1e-12


@pytest.mark.slow
def test_cli_demo_target_and_transfer(tmp_path, capsys):
    from pipeline.cli import main

    assert main(["rig-demo-target", "--out", str(tmp_path / "t"), "--morph", "female_slim_short",
                 "--vertices", "2000", "--name", "body"]) == 0
    args = ["rig-transfer", "makehuman", str(tmp_path / "t" / "body.ply"), "--out", str(tmp_path / "o"),
            "--ground-truth", str(tmp_path / "t" / "body.truth.npz"), "--iterations", "6"]
    if node_available():
        args.append("--validate")
    assert main(args) == 0
    st = json.loads((tmp_path / "o" / "status.json").read_text())
    assert st["ok"] and st["metrics"]["max_influences"] <= 4
    assert st["metrics"]["gt_joint_error_pct"] < 2.0
    html = (tmp_path / "o" / "rig_report.html").read_text()
    assert headings(html)[:4] == ["Summary", "Skeletons (front)", "Weight maps of major joints (source | target)",
                                  "Posed with the same joint rotations (linear blend skinning)"]
    imgs = dict(assert_pictures(html, 6))
    assert {"source", "target", "source posed", "target posed"} <= set(imgs)
    assert f"<td>{st['metrics']['target_vertices']}</td>" in html     # the summary table holds the record's figures
    back = read_skinned_gltf(tmp_path / "o" / "rig.glb")
    assert len(back.vertices) == st["metrics"]["target_vertices"]
    # a bad target fails with a one-line reason naming the file and the problem
    bad = tmp_path / "bad.ply"
    bad.write_text("")
    capsys.readouterr()
    assert main(["rig-transfer", "makehuman", str(bad), "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("scan3dmm rig-transfer: error:") and str(bad) in err and "empty file" in err


UPSTREAM = Path(__file__).resolve().parents[2] / "shared" / "data" / "makehuman" / "default.mhskel"


@pytest.mark.skipif(not UPSTREAM.exists(), reason="upstream MakeHuman files not present")
def test_vendored_makehuman_matches_upstream_files(base):
    from pipeline.rig.cli import load_mhskel_rig

    rig, _ = base
    up = load_mhskel_rig(UPSTREAM)
    assert up.joint_names == rig.joint_names
    assert np.abs(up.vertices - rig.vertices).max() < 1e-3           # float32 mm
    assert np.abs(up.joints - rig.joints).max() < 1e-3
    assert abs(up.weights - rig.weights).max() < 1e-6


def test_rig_markers_command_writes_json_and_picture(tmp_path):
    from pipeline.cli import main

    assert main(["rig-markers", "makehuman", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "source.markers.json").read_text())
    rig, extra = load_makehuman()
    assert len(data["markers"]) == len(extra["markers"])
    assert np.allclose(data["markers"][0]["position"], rig.vertices[extra["markers"][0]], atol=1e-2)
    html = (tmp_path / "source_markers.html").read_text()
    assert headings(html) == ["Marker positions", "Table"]
    imgs = dict(assert_pictures(html, 4))
    assert set(imgs) == {"front", "back", "left", "right"}
    # the markers are drawn (red dots, (220, 30, 30)) on the front view
    front = imgs["front"].astype(int)
    red = (front[..., 0] > 180) & (front[..., 1] < 80) & (front[..., 2] < 80)
    assert red.sum() > 3 * len(data["markers"]), red.sum()
    name = data["markers"][0]["name"]
    assert f"<td>{name}</td>" in html
