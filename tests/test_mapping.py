"""Tests of the ILSCM map editor (pipeline/mapping) on real base-head data and 2D cases."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.geometry.topology import boundary_loops, boundary_vertices
from pipeline.mapping.abf import ABFPlusPlus, abf_energy, corner_angles
from pipeline.mapping.embeddings import lscm_free
from pipeline.mapping.flatten import flatten
from pipeline.mapping.holes import fill_holes_with_strips, simple_loops
from pipeline.mapping.edit import MapEditor
from pipeline.mapping.ilscm import ILSCM, PointConstraints
from pipeline.mapping.lscm_step import max_orientation_step
from pipeline.mapping.maps import (CrossMap, LandmarkRegion, SurfaceMap, load_landmarks, load_map, save_landmarks,
                                   save_map, vertex_map)
from pipeline.mapping.metrics import conformal_distortion, flipped, lscm_residual, point_distance, sander_stretch, signed_areas
from pipeline.mapping.synthetic import disk_mesh, make_case

from report_checks import assert_pictures, headings, table_headers




def point_constraints(idx, targets):
    idx = np.asarray(idx)
    return PointConstraints(np.c_[idx, idx, idx], np.tile([1.0, 0.0, 0.0], (len(idx), 1)), np.asarray(targets, float))


@pytest.fixture(scope="module")
def mouth_case():
    return make_case("mouth", seed=0, remesh_b="isotropic")


# -- maps and metrics ------------------------------------------------------------------------
def test_map_roundtrip_npz_json(tmp_path):
    rng = np.random.default_rng(1)
    b = rng.random((50, 3))
    b /= b.sum(1, keepdims=True)
    cm = CrossMap(SurfaceMap(rng.integers(0, 80, 50), b), SurfaceMap(rng.integers(0, 90, 40), b[:40]))
    for name in ("m.npz", "m.json"):
        save_map(tmp_path / name, cm)
        back = load_map(tmp_path / name)
        assert np.array_equal(back.ab.tri, cm.ab.tri) and np.allclose(back.ba.bary, cm.ba.bary, atol=0)
    np.savez(tmp_path / "bad.npz", tri_ab=cm.ab.tri)
    with pytest.raises(ValueError, match="bad.npz: map lacks"):
        load_map(tmp_path / "bad.npz")


def test_landmarks_json_roundtrip_and_errors(tmp_path):
    F = np.array([[0, 1, 2], [1, 3, 2]])
    reg = LandmarkRegion("nose", vertex_map(np.array([0, 3]), F), SurfaceMap([1, 0], [[0.2, 0.3, 0.5], [1, 0, 0]]))
    save_landmarks(tmp_path / "lm.json", [reg])
    back = load_landmarks(tmp_path / "lm.json", 2, 2)
    assert back[0].name == "nose" and np.allclose(back[0].on_b.bary, reg.on_b.bary)
    d = json.loads((tmp_path / "lm.json").read_text())
    d["regions"][0]["pairs"][0]["b"]["bary"] = [0.9, 0.9, 0.0]
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="bad.json: region 'nose' side b: barycentric"):
        load_landmarks(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="outside the mesh's 1 faces"):
        load_landmarks(tmp_path / "lm.json", 1, 2)


def test_metrics_known_values():
    P, F = disk_mesh(0.2)
    V = np.c_[P, np.zeros(len(P))]
    st = sander_stretch(V, F, P)
    assert st["L2"] == pytest.approx(1.0, abs=1e-9) and lscm_residual(V, F, P) == pytest.approx(0.0, abs=1e-12)
    A = P * [2.0, 1.0]                      # anisotropic: sigma ratio 2
    st = sander_stretch(V, F, A)
    assert st["L2"] == pytest.approx(np.sqrt(1.25), rel=1e-9) and st["Linf"] == pytest.approx(np.sqrt(2), rel=1e-9)
    assert conformal_distortion(V, F, A)["mean"] == pytest.approx(2.0, rel=1e-9)
    assert lscm_residual(V, F, A) == pytest.approx(0.2, rel=1e-9)
    M = P * [-1.0, 1.0]                     # mirror: every triangle flipped w.r.t. counter-clockwise
    assert len(flipped(M, F, 1.0)) == len(F)


def test_abf_plus_plus_beats_lscm_on_angles(mouth_case):
    c = mouth_case
    near = np.linalg.norm(c.VA - c.VA[c.FA[c.regions[0].on_a.tri[0], 0]], axis=1) < 25
    sel = near[c.FA].all(axis=1)
    vid, Fl = np.unique(c.FA[sel], return_inverse=True)
    V, F = c.VA[vid], Fl.reshape(-1, 3)
    from pipeline.mapping.segmentation import edge_face_adjacency, largest_component
    F = F[largest_component(edge_face_adjacency(F), np.ones(len(F), bool))]
    abf = ABFPlusPlus().fit(V, F)
    assert abf.converged_ and abf.n_iter_ < 30
    # quadratic convergence: the last residuals drop by orders of magnitude per iteration
    assert abf.grad_norms_[-1] < 1e-9 and abf.grad_norms_[-2] < 1e-3
    assert len(flipped(abf.uv_, F, 1.0)) == 0
    # the layout realises the optimised angles, and they beat LSCM's in the ABF energy
    assert np.abs(corner_angles(abf.uv_, F) - abf.alpha_).max() < 1e-6
    assert abf_energy(V, F, abf.uv_) < abf_energy(V, F, lscm_free(V, F))


def test_abf_closes_a_pinched_hole():
    """Two holes touching at one vertex (like a nostril rim pinched shut): the rim is traced
    over half-edges as one loop through that vertex twice, split into two simple loops and
    closed; ABF++ then converges and lays the patch out without a flip."""
    P, F = disk_mesh(0.1)
    r2 = np.sum(P**2, axis=1)
    V = np.c_[P, 0.3 * np.exp(-r2 / 0.2)]                      # a bump: not developable
    fan = np.flatnonzero((F == 0).any(axis=1))                 # faces around the centre vertex
    a = fan[0]
    b = next(f for f in fan[1:] if len(set(F[a]) & set(F[f])) == 1)   # shares only vertex 0
    F2 = np.delete(F, [a, b], axis=0)
    loops = boundary_loops(F2, V)
    assert len(loops) == 2 and len(loops[1]) == 6 and np.sum(loops[1] == 0) == 2
    assert sorted(len(lp) for lp in simple_loops(loops[1])) == [3, 3]
    Ff = np.concatenate([F2, fill_holes_with_strips(V, F2)])
    n_edges = len({tuple(sorted(e)) for e in np.concatenate([Ff[:, [0, 1]], Ff[:, [1, 2]], Ff[:, [2, 0]]]).tolist()})
    assert len(V) - n_edges + len(Ff) == 1                      # a disk again
    fl = flatten(V, F2)
    assert fl.method == "abf++" and fl.abf_converged and len(flipped(fl.uv, F2, 1.0)) == 0


# -- ILSCM -------------------------------------------------------------------------------------
def test_ilscm_no_flip_where_lscm_flips():
    import igl

    P, F = disk_mesh()
    bnd = np.flatnonzero(boundary_vertices(F, len(P)))
    lm = [int(np.argmin(np.linalg.norm(P - q, axis=1))) for q in ([0.2, 0], [-0.2, 0.3], [0, -0.3])]
    tgt = P[lm] + np.array([[0.15, 0], [0.15, 0], [-0.075, 0.15]])
    uv, _ = igl.lscm(np.c_[P, np.zeros(len(P))], F, np.r_[bnd, lm].astype(np.int64), np.r_[P[bnd], tgt])
    assert len(flipped(uv, F, 1.0)) > 0                       # hard-constrained LSCM folds
    s = ILSCM().fit(P, F, point_constraints(lm, tgt), point_constraints(bnd, P[bnd]), PointConstraints.empty())
    assert len(flipped(s.uv_, F, 1.0)) == 0
    assert s.converged_ and s.lambda_ < 1000                  # lambda was halved on flips
    assert any(not h["accepted"] for h in s.history_)
    assert s.n_solves_ == len(s.history_) - 1 and s.n_factorizations_ < s.n_solves_ / 3   # factor reused
    d0 = np.linalg.norm(P[lm] - tgt, axis=1).max()
    assert np.linalg.norm(s.uv_[lm] - tgt, axis=1).max() < d0 / 250
    assert np.abs(s.uv_[bnd] - P[bnd]).max() < 1e-3


def test_step_system_and_reused_factor_match_direct_solve():
    """The fixed-pattern assembly equals D^T D + diag + lam L + B built with sparse products,
    and CG preconditioned by an older factor solves a later iteration's system as a direct
    solve would."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from pipeline.mapping.lscm_step import lscm_step_matrix, lscm_step_rows
    from pipeline.mapping.step_solver import ReusedFactorSolver, StepSystem

    P, F = disk_mesh(0.1)
    n = len(P)
    rng = np.random.default_rng(3)
    C = PointConstraints(np.array([[0, 1, 2]]), np.array([[0.2, 0.3, 0.5]]), np.zeros((1, 2))).matrix(n)
    L = sp.block_diag([C.T @ C, C.T @ C]).tocsr()
    bnd = np.flatnonzero(boundary_vertices(F, n))
    B = sp.diags(np.r_[np.isin(np.arange(n), bnd), np.isin(np.arange(n), bnd)] * 1000.0)
    system, solver = StepSystem(F, n, L, B), ReusedFactorSolver()
    diag = 1e-3 * np.ones(2 * n)
    for U in (P, P + 0.002 * rng.standard_normal(P.shape)):   # an iteration-sized change
        D = lscm_step_matrix(U, F)
        ref = (D.T @ D + sp.diags(diag) + 7.0 * L + B).tocsc()
        M = system.matrix(*lscm_step_rows(U, F), diag, 7.0)
        assert abs(M - ref).max() < 1e-9 * abs(ref).max()
        b = rng.standard_normal(2 * n)
        x = solver.solve(M, b, np.zeros(2 * n))
        assert np.abs(x - spla.spsolve(ref, b)).max() < 1e-6 * np.abs(x).max()
    assert solver.n_factor == 1 and solver.n_cg > 0           # the second system reused the first factor
    # the complex (Hermitian) form is the same quadratic form: Re(z^H H z) = x^T M x, z = u + i v
    from pipeline.mapping.step_solver import ComplexStepSystem

    c1, c2 = lscm_step_rows(U, F)
    Bs = sp.diags(np.isin(np.arange(n), bnd) * 1000.0)
    H = ComplexStepSystem(F, n, Bs).matrix(c1[:, :3] + 1j * c2[:, :3], diag[:n])
    assert abs(H - H.conj().T).max() < 1e-12 * abs(H).max()
    xr = rng.standard_normal(2 * n)
    z = xr[:n] + 1j * xr[n:]
    Mr = system.matrix(c1, c2, diag, 0.0)
    assert abs(np.vdot(z, H @ z).real - xr @ (Mr @ xr)) < 1e-9 * abs(xr @ (Mr @ xr))


def test_ilscm_ignores_collapsed_input_triangles():
    """A map can send a triangle onto a line (subdivided meshes do: an edge's midpoint lands
    on the edge's image). Such a triangle has no orientation to keep: it must not count as a
    flip, or lambda is halved to nothing and the landmarks never move."""
    P, F = disk_mesh(0.1)
    e = next((a, b, f) for f, (a, b, c) in enumerate(F)
             if np.linalg.norm(P[[a, b]], axis=1).max() < 0.5)            # an interior edge a -> b
    a, b, f = e
    c = next(x for x in F[f] if x not in (a, b))
    P2 = np.vstack([P, (P[a] + P[b]) / 2])                               # its midpoint m
    m = len(P)
    F2 = np.vstack([np.delete(F, f, axis=0), [[a, m, c], [m, b, c], [m, a, b]]])  # (m, a, b): no area
    bnd = np.flatnonzero(boundary_vertices(F2, len(P2)))
    lm = [int(np.argmin(np.linalg.norm(P2 - q, axis=1))) for q in ([0.3, -0.3], [-0.4, 0.1])]
    tgt = P2[lm] + 0.03
    s = ILSCM().fit(P2, F2, point_constraints(lm, tgt), point_constraints(bnd, P2[bnd]), PointConstraints.empty())
    assert s.converged_ and s.n_iter_ <= 3 and s.lambda_ > 1.0
    assert len(set(flipped(s.uv_, F2[:-1], 1.0).tolist())) == 0               # the real triangles stay oriented


def test_ilscm_lambda_to_zero_returns_input():
    P, F = disk_mesh(0.1)
    rng = np.random.default_rng(0)
    U0 = P + 0.01 * rng.standard_normal(P.shape) * (np.linalg.norm(P, axis=1) < 0.9)[:, None]
    bnd = np.flatnonzero(boundary_vertices(F, len(P)))
    s = ILSCM(lambda0=1e-12, min_lambda=0.0, max_iter=3).fit(
        U0, F, point_constraints([0], [[0.3, 0.2]]), point_constraints(bnd, U0[bnd]), PointConstraints.empty())
    assert s.n_iter_ == 3 and np.abs(s.uv_ - U0).max() < 1e-8


def test_editor_lambda_to_zero_returns_input_map(mouth_case):
    c = mouth_case
    ed = MapEditor(ILSCM(lambda0=1e-12, min_lambda=0.0, max_iter=2)).fit(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions)
    info = ed.regions_[0]
    assert info.solver.n_iter_ == 2 and info.solver.lambda0 == 1e-12   # a fitted copy of the given ILSCM
    assert ed.ilscm.uv_ is None and ed.ilscm.n_iter_ == 0                    # the template stays unfitted
    p = info.problem
    assert np.abs(info.solver.uv_ - p.U0).max() < 1e-8 * np.ptp(p.U0)
    # the deformed side's map comes back unchanged; the other direction is re-read from the
    # overlay, so it can only move by the input maps' own A->B / B->A disagreement
    if p.source == "A":
        assert point_distance(c.VB, c.FB, ed.map_.ab, c.initial.ab).max() < 1e-6
    else:
        assert point_distance(c.VA, c.FA, ed.map_.ba, c.initial.ba).max() < 1e-6


def test_agreeing_landmarks_leave_map_unchanged(mouth_case):
    c = mouth_case
    ed = MapEditor().fit(c.VA, c.FA, c.VB, c.FB, c.truth, c.regions)   # the true map: landmarks agree
    assert ed.regions_[0].skipped
    assert np.array_equal(ed.map_.ab.tri, c.truth.ab.tri) and np.array_equal(ed.map_.ab.bary, c.truth.ab.bary)
    assert np.array_equal(ed.map_.ba.tri, c.truth.ba.tri) and np.array_equal(ed.map_.ba.bary, c.truth.ba.bary)


def test_edit_fixes_region_and_keeps_outside(mouth_case):
    c = mouth_case
    ed = MapEditor().fit(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions)
    info = ed.regions_[0]
    p = info.problem
    seg_a = p.patch_a.vid
    seg_b = p.patch_b.vid
    out_a = np.setdiff1d(np.arange(len(c.VA)), seg_a)
    out_b = np.setdiff1d(np.arange(len(c.VB)), seg_b)
    # bit for bit outside the segments, both directions
    assert np.array_equal(ed.map_.ab.tri[out_a], c.initial.ab.tri[out_a])
    assert np.array_equal(ed.map_.ab.bary[out_a], c.initial.ab.bary[out_a])
    assert np.array_equal(ed.map_.ba.bary[out_b], c.initial.ba.bary[out_b])
    e0 = point_distance(c.VB, c.FB, c.initial.ab, c.truth.ab)[seg_a]
    e1 = point_distance(c.VB, c.FB, ed.map_.ab, c.truth.ab)[seg_a]
    assert e1.mean() < 0.8 * e0.mean()
    assert info.landmark_error_after.max() < info.landmark_error_before.max() / 50
    assert info.flips_final <= info.flips_initial
    # both segments (the mouth slit inside) flattened by ABF++, not the fallback
    assert p.src.method == "abf++" and p.tgt.method == "abf++"


def test_landmark_near_mesh_border_converges_once_that_border_is_free():
    """Ear case: the landmark at the drift's centre lies a few mm from the face region's outer
    border, whose image drifted with it. Held there (session 2's rule, ``"touching"``: only
    borders a landmark's triangle touches are free) it pins the landmark: ILSCM halves lambda
    and stalls short of it. Freed within the step-3 radius of any landmark (default) the edit
    converges without new flips, the error inside drops and the map outside stays put."""
    c = make_case("ear", seed=1, remesh_b="isotropic")
    old = MapEditor(ILSCM(max_iter=60), free_hole_borders="touching").fit(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions).regions_[0]
    assert not old.solver.converged_ and old.landmark_error_after.max() > 0.3
    ed = MapEditor().fit(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions)
    info = ed.regions_[0]
    p, s = info.problem, info.solver
    assert s.converged_ and s.n_iter_ <= 5 and s.lambda_ == 1000.0
    assert info.landmark_error_after.max() < info.landmark_error_before.max() / 50
    A0 = signed_areas(p.U0, p.src.F)
    new_flips = (signed_areas(s.uv_, p.src.F) <= 0) & (A0 > 1e-10 * np.abs(A0).mean())
    assert not new_flips.any()
    seg_a = p.patch_a.vid
    seg_b = p.patch_b.vid
    e0 = point_distance(c.VB, c.FB, c.initial.ab, c.truth.ab)[seg_a]
    e1 = point_distance(c.VB, c.FB, ed.map_.ab, c.truth.ab)[seg_a]
    assert e1.mean() < 0.95 * e0.mean()
    out_a = np.setdiff1d(np.arange(len(c.VA)), seg_a)
    out_b = np.setdiff1d(np.arange(len(c.VB)), seg_b)
    assert np.array_equal(ed.map_.ab.tri[out_a], c.initial.ab.tri[out_a])
    assert np.array_equal(ed.map_.ab.bary[out_a], c.initial.ab.bary[out_a])
    assert np.array_equal(ed.map_.ba.bary[out_b], c.initial.ba.bary[out_b])


def test_target_segment_grows_to_hold_images_across_the_mouth_slit():
    """Mouth: the drifted map sends lip vertices of the source segment across the slit onto
    faces whose one-ring does not touch the target segment, so cleaning (largest component)
    dropped them and session 2 raised 'the map sends 1 segment vertices outside the target
    segment' (seed 2 on the render-masked meshes); the target segment now grows until it holds
    every image, and the edit converges with the error inside dropping. Seed 5 on the
    ray-cast meshes (seed 2 there stalled on a fold of the input layout until session 3:
    test_input_fold_opens_and_the_unseen_mouth_case_converges)."""
    import pipeline.mapping.edit as edit_mod

    c = make_case("mouth", seed=5, remesh_b="isotropic")
    # without the growth the segment as segmentation left it does not hold every image
    with pytest.raises(RuntimeError, match="outside the target segment"):
        edit_mod.prepare_region(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions[0], max_img_rings=0)
    ed = MapEditor().fit(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions)
    info = ed.regions_[0]
    p = info.problem
    m_st, F_t = (c.initial.ab, c.FB) if p.source == "A" else (c.initial.ba, c.FA)
    assert (p.tgt.local_faces(len(F_t))[m_st.tri[p.src.vid]] >= 0).all()
    assert info.solver.converged_
    seg_a = p.patch_a.vid
    e0 = point_distance(c.VB, c.FB, c.initial.ab, c.truth.ab)[seg_a]
    e1 = point_distance(c.VB, c.FB, ed.map_.ab, c.truth.ab)[seg_a]
    assert e1.mean() < 0.8 * e0.mean()


def test_cli_example_and_edit(tmp_path, capsys):
    from pipeline.cli import main

    ex = tmp_path / "ex"
    assert main(["map-edit-example", "--region", "nose", "--remesh", "decimate", "--out", str(ex), "-q"]) == 0
    out = tmp_path / "out"
    assert main(["map-edit", str(ex / "mesh_a.ply"), str(ex / "mesh_b.ply"), "--map", str(ex / "map_initial.npz"),
                 "--landmarks", str(ex / "landmarks.json"), "--truth", str(ex / "map_truth.npz"), "--out", str(out),
                 "-q"]) == 0
    st = json.loads((out / "status.json").read_text())
    assert st["ok"] and st["metrics"]["max_outside_change"] == 0.0
    assert st["metrics"]["geodesic_inside_after"] < st["metrics"]["geodesic_inside_before"]
    sv = st["metrics"]["solver"]
    assert sv["converged"] is True and sv["not_converged"] == [] and 1 <= sv["iterations"] <= 200
    assert sv["residual"] < 0.05      # landmark residual after the edit: 0.004 mm measured
    html = (out / "report.html").read_text()
    # before / after / B textured, displacement heat map, the two segments, the ILSCM plot
    imgs = assert_pictures(html, 7)
    assert any("before" in a for a, _ in imgs) and any("after" in a for a, _ in imgs)
    assert headings(html)[:2] == ["Summary", "Region nose"]
    assert {"converged", "iterations", "landmark_err_after_mm", "flips_final"} <= table_headers(html)
    assert "ILSCM converged in every edited region" in html
    # a map that does not fit the meshes is a one-line error naming the file and the problem
    bad = tmp_path / "bad.npz"
    m = load_map(ex / "map_initial.npz")
    save_map(bad, CrossMap(SurfaceMap(m.ab.tri[:10], m.ab.bary[:10]), m.ba))
    capsys.readouterr()
    assert main(["map-edit", str(ex / "mesh_a.ply"), str(ex / "mesh_b.ply"), "--map", str(bad), "--landmarks",
                 str(ex / "landmarks.json"), "--out", str(tmp_path / "o2"), "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("scan3dmm map-edit: error:") and str(bad) in err and "does not fit the meshes" in err
    # an edit stopped before ILSCM converges is recorded as such (still ok: the map is the last iterate)
    o3 = tmp_path / "o3"
    assert main(["map-edit", str(ex / "mesh_a.ply"), str(ex / "mesh_b.ply"), "--map", str(ex / "map_initial.npz"),
                 "--landmarks", str(ex / "landmarks.json"), "--out", str(o3), "--max-iter", "0", "--no-report",
                 "-q"]) == 0
    sv = json.loads((o3 / "status.json").read_text())["metrics"]["solver"]
    assert sv["converged"] is False and sv["not_converged"] == ["nose"] and sv["iterations"] == 0
    assert sv["residual"] > 1.0       # the drifted landmarks, 2.9 mm measured


def test_documented_example_matches_generator_and_schema(mouth_case):
    """config/examples/map_edit: its landmark file is the generator's (so the rule's edit from
    explicit files is the example's) and its config passes the stage schema."""
    from pathlib import Path

    import jsonschema
    import yaml

    root = Path(__file__).resolve().parents[1]
    regions = load_landmarks(root / "config/examples/map_edit/landmarks.json", len(mouth_case.FA), len(mouth_case.FB))
    r, g = regions[0], mouth_case.regions[0]
    assert r.name == g.name and np.array_equal(r.on_a.tri, g.on_a.tri) and np.array_equal(r.on_b.tri, g.on_b.tri)
    assert np.allclose(r.on_b.bary, g.on_b.bary, atol=1e-12)
    schema = json.loads((root / "config/schema/mapping.schema.json").read_text())
    cfg = yaml.safe_load((root / "config/examples/map_edit/config.yaml").read_text())
    jsonschema.validate(cfg, schema)
    with pytest.raises(jsonschema.ValidationError, match="'elbow' is not one of"):
        jsonschema.validate({"mapping": {"examples": [{"name": "x", "region": "elbow"}]}}, schema)


def test_low_rank_landmark_term_and_backends_match_direct_solve():
    """The landmark term applied low rank (Woodbury on the base factor) solves
    (M + lam G^T G) x = b as a direct solve does, for any lambda with one factor; CHOLMOD (when
    scikit-sparse is installed) and the libigl LDLT fallback give the same ILSCM layout."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from pipeline.geometry.solve import cholmod
    from pipeline.mapping.lscm_step import lscm_step_matrix
    from pipeline.mapping.step_solver import ReusedFactorSolver

    P, F = disk_mesh(0.1)
    n = len(P)
    rng = np.random.default_rng(5)
    C = PointConstraints(np.array([[0, 1, 2], [3, 4, 5]]), np.array([[0.2, 0.3, 0.5], [1.0, 0, 0]]),
                         np.zeros((2, 2))).matrix(n)
    G = sp.block_diag([C, C]).tocsr()
    D = lscm_step_matrix(P, F)
    M = (D.T @ D + sp.diags(1e-3 * np.ones(2 * n))).tocsc()
    b = rng.standard_normal(2 * n)
    solver = ReusedFactorSolver(backend="igl")
    for lam in (1000.0, 0.5):
        x = solver.solve(M, b, np.zeros(2 * n), None, (G, lam))
        ref = spla.spsolve((M + lam * G.T @ G).tocsc(), b)
        assert np.abs(x - ref).max() < 1e-6 * np.abs(ref).max()
    assert solver.n_factor == 1
    bnd = np.flatnonzero(boundary_vertices(F, n))
    lm = np.array([int(np.argmin(np.linalg.norm(P - q, axis=1))) for q in ([0.2, 0], [-0.2, 0.3])])
    one = lambda idx, t: PointConstraints(np.c_[idx, idx, idx], np.tile([1.0, 0, 0], (len(idx), 1)), t)  # noqa: E731
    args = (P, F, one(lm, P[lm] + [0.1, 0.05]), one(bnd, P[bnd]), PointConstraints.empty())
    a = ILSCM(backend="igl").fit(*args)
    assert a.backend_ == "igl-ldlt" and a.converged_
    if cholmod() is not None:
        c = ILSCM(backend="cholmod").fit(*args)
        assert c.backend_ == "cholmod" and c.n_iter_ == a.n_iter_
        assert np.abs(c.uv_ - a.uv_).max() < 1e-3 * np.linalg.norm(args[2].target - P[lm], axis=1).max()



def test_visible_face_region_is_deterministic_and_keeps_the_landmarks():
    """The benchmark's meshes hang on the visibility mask: recomputed in this process and in a
    fresh one it is the same bit for bit, and the region keeps every nose, mouth and ear
    landmark (ray casting, not GL depth tests)."""
    import hashlib
    import subprocess
    import sys

    from pipeline.face.base_model import load_base
    from pipeline.mapping import synthetic

    first = synthetic.visible_face_mask().copy()
    synthetic.visible_face_mask.cache_clear()
    again = synthetic.visible_face_mask()
    assert np.array_equal(first, again)
    code = ("import hashlib; from pipeline.mapping.synthetic import visible_face_mask as m; "
            "print(hashlib.sha1(m().tobytes()).hexdigest())")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()[-1]
    assert other == hashlib.sha1(first.tobytes()).hexdigest()
    V, F, keep = synthetic.face_region()
    base = load_base()
    assert 0.9 * base.face_mask.sum() < len(V) <= base.face_mask.sum()
    for name in ("nose", "mouth", "ear"):
        assert np.isin(synthetic.region_landmarks(name), keep).all(), name


def test_ed_reference_3d_equals_input_on_a_plane_and_lowers_the_residual_on_a_curved_patch():
    """E_D's readings: on a planar mesh laid out as itself, the 3D-referenced first iteration
    is the default (the rows agree up to a rotation per triangle); on a curved patch whose
    input layout is not conformal, it ends with a lower LSCM residual against 3D than the
    default, which keeps the input layout's distortion."""
    P, F = disk_mesh(0.1)
    V3 = np.c_[P, np.zeros(len(P))]
    bnd = np.flatnonzero(boundary_vertices(F, len(P)))
    lm = point_constraints([0], [[0.05, 0.02]])
    a = ILSCM().fit(P, F, lm, point_constraints(bnd, P[bnd]), PointConstraints.empty())
    b = ILSCM(ed_reference="source").fit(P, F, lm, point_constraints(bnd, P[bnd]), PointConstraints.empty(), V3=V3)
    assert np.abs(a.uv_ - b.uv_).max() < 1e-9
    # a cap: the input layout is its orthographic projection (not conformal)
    Vc = np.c_[P, 0.6 * (1 - np.sum(P**2, axis=1))]
    d = ILSCM().fit(P, F, lm, point_constraints(bnd, P[bnd]), PointConstraints.empty())
    e = ILSCM(ed_reference="source").fit(P, F, lm, point_constraints(bnd, P[bnd]), PointConstraints.empty(), V3=Vc)
    assert lscm_residual(Vc, F, e.uv_) < 0.8 * lscm_residual(Vc, F, d.uv_)
    assert len(flipped(e.uv_, F, 1.0)) == 0 and e.converged_
    with pytest.raises(ValueError, match="V3"):
        ILSCM(final_3d=True).fit(P, F, lm, point_constraints(bnd, P[bnd]), PointConstraints.empty())


def test_input_fold_opens_and_the_unseen_mouth_case_converges():
    """Unseen case mouth seed 2: the drifted map folds the source segment (36 triangles the
    input layout inverts) beside B's freed mouth-slit border. With E_D's rows on the folded
    triangles (session 2, ``inverted_ed="layout"``) the fold cannot open, the landmark pull
    squeezes its neighbours flat and every step flips them: lambda is halved to nothing short
    of the landmarks. Without rows on inverted triangles (default) the whole edit converges at
    lambda 1000 with no new flip, the map outside stays bit for bit and the error inside drops."""
    c = make_case("mouth", seed=2, remesh_b="isotropic")
    ed = MapEditor().fit(c.VA, c.FA, c.VB, c.FB, c.initial, c.regions)
    info = ed.regions_[0]
    p, s = info.problem, info.solver
    A0 = signed_areas(p.U0, p.src.F)
    assert (A0 < 0).sum() > 10   # the case does hold an input fold
    old = ILSCM(inverted_ed="layout", max_iter=60).fit(p.U0, p.src.F, p.landmarks, p.boundary, p.boundary_star)
    assert not old.converged_ and p.landmarks.residual(old.uv_).max() > 0.3
    assert s.converged_ and s.lambda_ == 1000.0
    assert p.landmarks.residual(s.uv_).max() < p.landmarks.residual(p.U0).max() / 250
    oriented = A0 > 1e-10 * np.abs(A0).mean()
    assert not ((signed_areas(s.uv_, p.src.F) <= 0) & oriented).any()
    seg_a = p.patch_a.vid
    seg_b = p.patch_b.vid
    out_a = np.setdiff1d(np.arange(len(c.VA)), seg_a)
    out_b = np.setdiff1d(np.arange(len(c.VB)), seg_b)
    for new, old_m, out in ((ed.map_.ab, c.initial.ab, out_a), (ed.map_.ba, c.initial.ba, out_b)):
        assert np.array_equal(new.tri[out], old_m.tri[out]) and np.array_equal(new.bary[out], old_m.bary[out])
    e0 = point_distance(c.VB, c.FB, c.initial.ab, c.truth.ab)[seg_a]
    e1 = point_distance(c.VB, c.FB, ed.map_.ab, c.truth.ab)[seg_a]
    assert e1.mean() < 0.9 * e0.mean()


def test_max_orientation_step_is_the_first_zero_area_on_the_segment():
    """The flip-free step (``ILSCM.backtrack``): the first root of the quadratic signed areas,
    checked against a dense sampling of the segment z0 -> z1."""
    rng = np.random.default_rng(3)
    z0 = np.array([[0, 1, 1j]] * 200) + 0.1 * (rng.standard_normal((200, 3)) + 1j * rng.standard_normal((200, 3)))
    z0 = np.where((np.conj(z0[:, 1] - z0[:, 0]) * (z0[:, 2] - z0[:, 0])).imag[:, None] > 0, z0, z0[:, [0, 2, 1]])
    z1 = z0 + 0.8 * (rng.standard_normal((200, 3)) + 1j * rng.standard_normal((200, 3)))
    ts = np.linspace(0, 1, 20001)
    for k in range(200):
        zt = z0[k] + ts[:, None] * (z1[k] - z0[k])
        area = (np.conj(zt[:, 1] - zt[:, 0]) * (zt[:, 2] - zt[:, 0])).imag
        first = ts[np.argmax(area <= 0)] if (area <= 0).any() else 1.0
        assert abs(max_orientation_step(z0[k:k + 1], z1[k:k + 1]) - first) <= 1e-4
    assert max_orientation_step(z0, z0 * 1.5) == 1.0    # a scaling never flips
