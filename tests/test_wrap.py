"""Wrap stage: registration, hole robustness, mouth stabilization, texture baking, CLI.

Scans here are ICT identities (random N(0,1) weights, seeded) re-triangulated by midpoint
subdivision, so their topology is not the base's; holes are cut by removing faces.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pipeline.face.surface import ScanSurface, boundary_faces
from pipeline.wrap.frames import ScanLandmarks, apply, read_landmarks
from pipeline.wrap.stabilize import MouthStabilizer, mouth_opening
from pipeline.wrap.texture import bake_texture, rasterize_uv
from pipeline.wrap.wrap import Wrapper


def _landmarks(base, V, ears=True) -> ScanLandmarks:
    e = V[base.ear_landmarks.reshape(-1)] if ears else None
    return ScanLandmarks(V[base.landmarks68], np.ones(68), e, np.ones(12) if ears else None,
                         base.ear_landmark_labels(), np.eye(4), path=None)


def _scan(base, V, subdivide=True):
    m = trimesh.Trimesh(V, base.faces, process=False)
    if subdivide:
        v, f = trimesh.remesh.subdivide(m.vertices, m.faces)
        m = trimesh.Trimesh(v, f, process=True)
    return m


def _identity(base, seed, scale=1.0):
    return base.shape(np.random.default_rng(seed).normal(size=base.identity.shape[0]) * scale)


def test_base_wrapped_onto_itself_does_not_move(base):
    V = base.vertices.astype(float)
    res = Wrapper().fit().wrap(V, base.faces, _landmarks(base, V))
    moved = np.linalg.norm(res.vertices - V, axis=1)
    assert moved.max() < 0.05, f"max move {moved.max():.4f} mm"
    assert res.metrics["matched_fraction"] > 0.9


def test_nicp_alone_recovers_identity(base):
    """Without the shape prior the NICP itself must bring an identity onto the scan surface."""
    GV = _identity(base, 3, 0.5)
    scan = _scan(base, GV)
    res = Wrapper(prior_modes=0).fit().wrap(scan.vertices, scan.faces, _landmarks(base, GV))
    fm = base.face_mask
    err0 = np.linalg.norm(base.vertices - GV, axis=1)[fm].mean()
    err = np.linalg.norm(res.vertices - GV, axis=1)[fm].mean()
    assert res.metrics["distance_median_mm"] < 0.2
    assert err < 0.5 * err0, (err, err0)


def test_nicp_alone_follows_a_head_outside_the_prior_span(base):
    """An identity plus smooth bumps the ICT modes cannot represent: the registration alone
    must put the template on the bumped surface (to the scan) and near the true vertices."""
    GV0 = _identity(base, 21, 0.5)
    rng = np.random.default_rng(4)
    fm = base.face_mask
    from pipeline.geometry.topology import vertex_normals

    k = np.flatnonzero(fm)[rng.choice(fm.sum(), 8, replace=False)]  # bump centres on the face
    c, nk = GV0[k], vertex_normals(GV0, base.faces.astype(np.int64))[k]
    a = rng.uniform(-4.0, 4.0, len(k))
    GV = GV0 + (np.exp(-((GV0[:, None] - c[None]) ** 2).sum(-1) / (2 * 25.0 ** 2)) * a) @ nk
    scan = _scan(base, GV)
    res = Wrapper(prior_modes=0).fit().wrap(scan.vertices, scan.faces, _landmarks(base, GV))
    assert res.metrics["iterations"] > 20  # the NICP-alone schedule (7 levels) is the default without a prior
    err0 = np.linalg.norm(base.vertices - GV, axis=1)[fm].mean()
    err = np.linalg.norm(res.vertices - GV, axis=1)[fm].mean()
    assert res.metrics["distance_median_mm"] < 0.2
    assert err < 0.4 * err0, (err, err0)


def test_landmark_error_and_misalignment_do_not_bias_the_surface(base):
    """Landmarks as a detector delivers them (inner points off by ~2.5 mm, jaw contour by ~6 mm,
    low jaw confidence) on a scan whose alignment to the base is off by 3 degrees and 4% scale:
    the wrap must land within 0.1 mm of the wrap with exact landmarks, and under 0.5 mm of the
    truth, because only the coarse steps listen to the landmarks."""
    from scipy.spatial.transform import Rotation

    GV0 = _identity(base, 23, 0.8)
    T = np.eye(4)
    T[:3, :3] = 1.04 * Rotation.from_rotvec(np.deg2rad([2.0, -1.5, 1.5])).as_matrix()
    c = GV0.mean(axis=0)
    T[:3, 3] = c - T[:3, :3] @ c + [1.5, -1.0, 2.0]
    GV = apply(T, GV0)  # the scan in a slightly wrong "base" frame
    scan = _scan(base, GV)
    fm = base.face_mask
    exact = _landmarks(base, GV)
    rng = np.random.default_rng(8)
    sd = np.where(np.arange(68) < 17, 6.0, 2.5) / np.sqrt(3)
    noisy = ScanLandmarks(exact.base68 + rng.normal(size=(68, 3)) * sd[:, None],
                          np.where(np.arange(68) < 17, 0.05, 0.6), exact.ears_base + rng.normal(size=(12, 3)) * 2.0,
                          np.full(12, 0.8), exact.ear_names, np.eye(4), path=None)
    w = Wrapper().fit()
    e_exact = np.linalg.norm(w.wrap(scan.vertices, scan.faces, exact).vertices - GV, axis=1)[fm]
    res = w.wrap(scan.vertices, scan.faces, noisy)
    e = np.linalg.norm(res.vertices - GV, axis=1)[fm]
    assert res.metrics["landmark_error_mean_mm"] > 1.5  # the landmarks really were off
    assert e.mean() < 0.5 and np.percentile(e, 95) < 1.5, (e.mean(), np.percentile(e, 95))
    assert e.mean() < e_exact.mean() + 0.1, (e.mean(), e_exact.mean())
    assert abs(res.prior["scale"] - 1.04) < 0.03  # the pose fit took up the misalignment


def test_large_hole_does_not_pull_the_surface_in(base):
    from pipeline.geometry.topology import vertex_normals

    for seed in (None, 5):
        GV = base.vertices.astype(float) if seed is None else _identity(base, seed, 0.5)
        scan = _scan(base, GV)
        # A 30 mm hole on the right cheek (subject's right is -x).
        centre = 0.5 * (GV[base.landmarks68[2]] + GV[base.landmarks68[31]])
        hole = np.linalg.norm(scan.triangles_center - centre, axis=1) < 30.0
        holed = trimesh.Trimesh(scan.vertices, scan.faces[~hole], process=True)
        assert boundary_faces(np.asarray(holed.faces), len(holed.vertices)).any()
        inside = np.linalg.norm(GV - centre, axis=1) < 25.0
        assert inside.sum() > 50
        res = Wrapper(prior_modes=0).fit().wrap(holed.vertices, holed.faces, _landmarks(base, GV))
        d = res.vertices - GV
        signed = np.einsum("ij,ij->i", d, vertex_normals(GV, base.faces.astype(np.int64)))[inside]
        # No match inside the hole is used, and the surface does not sink into it.
        assert res.valid[inside].mean() < 0.2
        assert signed.mean() > -0.5, f"template sank {-signed.mean():.2f} mm into the hole"
        if seed is None:  # the template already lies on the scan: the hole changes nothing
            assert np.linalg.norm(d, axis=1).max() < 0.05
        else:
            assert np.linalg.norm(d, axis=1)[inside].mean() < 2.0


def test_prior_old_call_gives_the_landed_result(base):
    """The landmark model fit and the ear fit call ``fit_shape_prior`` with its defaults (identity +
    jawOpen, unbounded): the expression options must not change that result. Reference values
    from the landed implementation (commit 004d6b6) on the same inputs, re-measured after the move
    to ``pipeline.face`` (issue 16), whose closest points are exact in double precision
    (``geometry.closest``; open3d's single-precision points before): within 6e-5 mm of 004d6b6's
    at these landmarks, 4e-6 mm per coordinate on average, jawOpen 2.3e-6."""
    from pipeline.face.prior import fit_shape_prior

    V = base.shape(np.random.default_rng(21).normal(size=base.identity.shape[0]) * 0.8, {"jawOpen": 0.15})
    v, f = trimesh.remesh.subdivide(V, base.faces)
    L = V[base.landmarks68] + np.random.default_rng(22).normal(scale=1.0, size=(68, 3))
    fitted, coef = fit_shape_prior(base, ScanSurface(v, f), L, iterations=4)
    np.testing.assert_allclose(fitted[base.landmarks68[[8, 30, 48]]], [
        [0.326564597, -76.2751862558, 105.3417608488], [-0.2160825401, 6.4801787147, 130.1387743657],
        [-25.1609691003, -36.7234244812, 105.9466594574]], atol=1e-6)
    assert abs(fitted.sum() - 687226.3227078979) < 1e-4 * len(fitted)  # 1e-6 mm per coordinate on average
    assert abs(coef["jawOpen"] - 0.1493811051115054) < 1e-6 and abs(coef["scale"] - 1.0005951254947765) < 1e-9
    assert set(base.expression_names) & set(coef) == {"jawOpen"}


SMILE = {"mouthSmile_L": 0.9, "mouthSmile_R": 0.7, "cheekSquint_L": 0.4, "jawOpen": 0.15}


def test_smiling_head_wraps_and_its_expression_is_recovered_and_removed(base):
    """A smile is outside the identity span: the wrap fits ICT's 53 expressions with the identity
    (weights in [0, 1]), recovers the weights, and the stabilizer removes them to give the
    neutral head of the same identity."""
    w = np.random.default_rng(5).normal(size=base.identity.shape[0]) * 0.8
    GV = base.shape(w, SMILE)
    scan = _scan(base, GV)
    res = Wrapper().fit().wrap(scan.vertices, scan.faces, _landmarks(base, GV))
    fm = base.face_mask
    e = np.linalg.norm(res.vertices - GV, axis=1)[fm]
    assert e.mean() < 0.1 and np.percentile(e, 95) < 0.25, (e.mean(), np.percentile(e, 95))  # measured 0.023 / 0.060
    for name, truth in SMILE.items():  # measured within 0.026
        assert abs(res.prior[name] - truth) < 0.06, (name, res.prior[name], truth)
    others = [abs(v) for k, v in res.prior.items() if k in base.expression_names and k not in SMILE]
    assert max(others) < 0.05 and sum(others) < 0.1, sorted(others)[-3:]  # measured sum 0.002
    assert res.metrics["expressions"]["mouthSmile_L"] > 0.8
    # The landed prior (identity + jawOpen only) bends the identity to imitate the smile.
    old = Wrapper(prior_expressions=["jawOpen"], prior_expression_bounds=None).fit().wrap(
        scan.vertices, scan.faces, _landmarks(base, GV))
    assert np.linalg.norm(old.vertices - GV, axis=1)[fm].mean() > 0.5  # measured 1.31 mm
    # Stabilized with the wrap's weights: the neutral head, mouth closed.
    st = MouthStabilizer().fit()
    c = res.prior
    sres = st.transform(res.vertices, {k: c[k] for k in base.expression_names}, c["scale"], [c["rx"], c["ry"], c["rz"]])
    neutral = base.shape(w)
    en = np.linalg.norm(sres.vertices - neutral, axis=1)
    assert en[st.free_].mean() < 0.1 and en[fm].mean() < 0.1, (en[st.free_].mean(), en[fm].mean())  # 0.027 / 0.021
    assert en[st.free_].mean() < 0.2 * np.linalg.norm(res.vertices - neutral, axis=1)[st.free_].mean()
    assert sres.expression_source == "wrap" and sres.opening_after_mm < 1.0


def test_stabilizer_neutralises_a_smile_it_fits_itself(base):
    """Without the wrap's weights the stabilizer fits them (bounded least squares on the wrapped
    vertices): an ICT head with a smile and an open jaw comes back as its neutral head."""
    w = np.random.default_rng(9).normal(size=base.identity.shape[0])
    st = MouthStabilizer().fit()
    res = st.transform(base.shape(w, SMILE))
    assert res.expression_source == "fit" and res.was_open
    for name, truth in SMILE.items():
        assert abs(res.expressions.get(name, 0.0) - truth) < 0.02, (name, res.expressions)
    assert np.linalg.norm(res.vertices - base.shape(w), axis=1).max() < 0.1


def test_second_neutralization_round_removes_what_the_wrap_weights_missed(base):
    """The wrap's weights come from the prior fit before NICP; when they explain only part of the
    expression (here: half of each weight), a second round (``neutralize_rounds=2``) fits the
    rest on the neutralised head and removes it."""
    w = np.random.default_rng(13).normal(size=base.identity.shape[0])
    V = base.shape(w, SMILE)
    half = {k: 0.5 * v for k, v in SMILE.items()}
    neutral = base.shape(w)
    one = MouthStabilizer().fit().transform(V, half)
    two = MouthStabilizer(neutralize_rounds=2).fit().transform(V, half)
    e1 = np.linalg.norm(one.vertices - neutral, axis=1)[base.face_mask].mean()
    e2 = np.linalg.norm(two.vertices - neutral, axis=1)[base.face_mask].mean()
    assert e2 < 0.1 and e2 < 0.25 * e1, (e1, e2)
    for name, truth in SMILE.items():  # the weights removed add up to the expression's
        assert abs(two.expressions[name] - truth) < 0.03, (name, two.expressions)


def test_open_mouth_closes(base):
    """The jaw-closing method alone (``neutralize=False``, the stabilizer before issue 12)."""
    w = np.random.default_rng(7).normal(size=base.identity.shape[0])
    V_open = base.shape(w, {"jawOpen": 0.25})
    V_closed = base.shape(w)
    st = MouthStabilizer(neutralize=False).fit()
    res = st.transform(V_open)
    assert res.was_open and res.opening_before_mm > 5.0
    assert res.opening_after_mm < 1.0
    err = np.linalg.norm(res.vertices - V_closed, axis=1)[st.free_].mean()
    err_open = np.linalg.norm(V_open - V_closed, axis=1)[st.free_].mean()
    assert err < 1.0 and err < 0.5 * err_open, (err, err_open)
    # The held region does not move at all.
    assert np.abs(res.vertices[~st.free_] - V_open[~st.free_]).max() == 0.0


def test_closed_mouth_is_unchanged(base):
    V = _identity(base, 11)
    st = MouthStabilizer().fit()
    assert mouth_opening(V, st.contours_) < st.open_threshold_mm
    res = st.transform(V)
    assert not res.was_open
    np.testing.assert_array_equal(res.vertices, V)


def test_parted_lips_without_jaw_motion_are_left_alone(base):
    """Lips parted by a lower lip shape alone (contour gap above the threshold, no jaw opening):
    the model fit finds no jawOpen, so the jaw-closing method passes the head through unchanged.
    (The default also neutralises expressions: it may take such a lip pose for one.)"""
    V = _identity(base, 11)
    st = MouthStabilizer(neutralize=False).fit()
    d = np.min(np.linalg.norm(V[:, None] - V[st.contours_.lower][None], axis=2), axis=1)
    W = V.copy()
    W[:, 1] -= 3.5 * np.exp(-d ** 2 / (2 * 4.0 ** 2))
    res = st.transform(W)
    assert res.opening_before_mm > 2 * st.open_threshold_mm
    assert not res.was_open and res.model_opening_mm < st.open_threshold_mm
    np.testing.assert_array_equal(res.vertices, W)


def test_texture_bake_reproduces_vertex_colours(base):
    V = _identity(base, 13)
    # A smooth colour field over the head: colour = affine function of position.
    lo, hi = V.min(axis=0), V.max(axis=0)
    col = np.c_[(V - lo) / (hi - lo) * 255, np.full(len(V), 255)].astype(np.uint8)
    scan = trimesh.Trimesh(V, base.faces, process=False, vertex_colors=col)
    img, stats = bake_texture(V, base.faces, base.uv, base.faces_uv, scan, size=256)
    assert stats["scan_coverage"] > 0.9
    # Sample the texture at each face's UV centroid and compare to the face's mean colour.
    tri_id, ys, xs, _ = rasterize_uv(base.uv, base.faces_uv, 256)
    f = tri_id[ys, xs]
    expected = col[base.faces[f], :3].astype(float).mean(axis=1)
    got = img[ys, xs].astype(float)
    assert np.median(np.abs(got - expected)) < 6.0


def test_cli_wrap_texture_stabilize(base, tmp_path):
    from pipeline.cli import main

    w = np.random.default_rng(17).normal(size=base.identity.shape[0])
    GV = base.shape(w, {"jawOpen": 0.2})
    # The raw scan: centimetres, rotated and shifted; the aligned scan is in the base frame.
    ang = np.deg2rad(25)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    base_to_raw = np.eye(4)
    base_to_raw[:3, :3] = 0.1 * R
    base_to_raw[:3, 3] = [3.0, -2.0, 40.0]
    raw_to_base = np.linalg.inv(base_to_raw)
    scan = _scan(base, GV)
    lo, hi = GV.min(axis=0), GV.max(axis=0)
    scan.visual = trimesh.visual.ColorVisuals(scan, vertex_colors=np.c_[
        (scan.vertices - lo) / (hi - lo) * 255, np.full(len(scan.vertices), 255)].astype(np.uint8))
    lmdir = tmp_path / "landmarks"
    lmdir.mkdir()
    scan.export(lmdir / "aligned.ply")
    L = GV[base.landmarks68]
    E = GV[base.ear_landmarks.reshape(-1)]
    (lmdir / "landmarks.json").write_text(json.dumps({
        "ibug68": {"scan": apply(base_to_raw, L).tolist(), "base": L.tolist(), "confidence": [1.0] * 68},
        "ears": {"names": base.ear_landmark_labels(), "scan": apply(base_to_raw, E).tolist(), "base": E.tolist(),
                 "confidence": [1.0] * 12},
        "raw_to_base": raw_to_base.tolist(), "raw_to_clean": np.diag([10.0, 10, 10, 1]).tolist()}))
    assert read_landmarks(lmdir / "landmarks.json").base68.shape == (68, 3)
    wdir = tmp_path / "wrap"
    assert main(["wrap", str(lmdir / "aligned.ply"), "--landmarks", str(lmdir / "landmarks.json"),
                 "--out", str(wdir), "-q"]) == 0
    st = json.loads((wdir / "status.json").read_text())
    assert st["ok"], st["reason"]
    from pipeline.core.io import load_mesh

    wrapped = np.asarray(load_mesh(wdir / "wrapped.obj").vertices)
    raw = np.asarray(load_mesh(wdir / "wrapped_scan.obj").vertices)
    assert wrapped.shape == base.vertices.shape
    np.testing.assert_allclose(apply(base_to_raw, wrapped), raw, atol=1e-4)
    assert np.linalg.norm(wrapped - GV, axis=1)[base.face_mask].mean() < 0.5
    assert main(["texture", str(wdir), "--out", str(tmp_path / "tex"), "--size", "256", "-q"]) == 0
    assert (tmp_path / "tex" / "texture.png").exists() and (tmp_path / "tex" / "textured.mtl").exists()
    # A geometry-only scan (no colour at all): the UV mesh is written, the record says why there
    # is no texture map, and the stage does not fail the scan.
    grey = tmp_path / "grey.ply"
    trimesh.Trimesh(scan.vertices, scan.faces, process=False).export(grey)
    assert main(["texture", str(wdir), "--scan", str(grey), "--out", str(tmp_path / "tex_grey"), "-q"]) == 0
    gst = json.loads((tmp_path / "tex_grey" / "status.json").read_text())
    assert gst["ok"] and gst["metrics"]["has_colour"] is False and "texture" not in gst["outputs"]
    assert "map_Kd" not in (tmp_path / "tex_grey" / "textured.mtl").read_text()
    assert len(load_mesh(tmp_path / "tex_grey" / "textured.obj").vertices) >= len(base.vertices)
    assert main(["stabilize", str(wdir), "--out", str(tmp_path / "stab"), "-q"]) == 0
    sst = json.loads((tmp_path / "stab" / "status.json").read_text())
    # Closed to within the lip gap this identity has with its jaw closed (measured against the base's).
    closed_gap = mouth_opening(base.shape(w), MouthStabilizer().fit().contours_)
    assert sst["ok"] and sst["metrics"]["was_open"] and sst["metrics"]["jaw_open_fit"] > 0.1
    # The expression the wrap found (wrap.npz) is what the stabilizer removed.
    assert sst["metrics"]["expression_source"] == "wrap", sst["metrics"]
    assert abs(sst["metrics"]["expressions_removed"]["jawOpen"] - 0.2) < 0.05
    assert abs(st["metrics"]["expressions"]["jawOpen"] - 0.2) < 0.05
    stabilized = np.asarray(load_mesh(tmp_path / "stab" / "stabilized.obj").vertices)
    assert np.linalg.norm(stabilized - base.shape(w), axis=1)[base.face_mask].mean() < 0.5
    assert sst["metrics"]["opening_after_mm"] < closed_gap + 0.5, (sst["metrics"], closed_gap)
    assert main(["wrap-report", str(wdir), str(tmp_path / "tex"), str(tmp_path / "stab"),
                 "--out", str(tmp_path / "wrap.html"), "-q"]) == 0
    assert (tmp_path / "wrap.html").stat().st_size > 10_000


def test_bad_landmarks_file_names_the_file(tmp_path):
    p = tmp_path / "landmarks.json"
    p.write_text(json.dumps({"ibug68": {"base": [[0, 0, 0]] * 5}, "raw_to_base": np.eye(4).tolist()}))
    with pytest.raises(ValueError, match="landmarks.json"):
        read_landmarks(p)


def test_estimators_follow_the_scikit_learn_convention_and_the_cache_is_bounded(base, tmp_path):
    """Wrapper and MouthStabilizer: hyper-parameters in __init__ (get_params round-trips), fit()
    returns self and sets the trailing-underscore state, use before fit() says so; the NICP
    factorization cache keeps at most NICP_CACHE_SIZE settings, the most recently used."""
    from pipeline.cli import main
    from pipeline.wrap import wrap as wrap_mod

    w = Wrapper(stiffness=[5.0, 1.0], landmark_weight=[3.0, 0.0], max_distance_mm=[10.0, 3.0])
    assert Wrapper(**w.get_params()).get_params() == w.get_params()
    assert not hasattr(w, "params_") and w.fit() is w and w.params_["max_iter"] == wrap_mod.PRIOR_SCHEDULE["max_iter"]
    assert Wrapper(prior_modes=0).fit().params_["stiffness"] == wrap_mod.NICP_ALONE["stiffness"]
    with pytest.raises(RuntimeError, match="not fitted"):
        Wrapper().wrap(base.vertices, base.faces, _landmarks(base, base.vertices))
    with pytest.raises(RuntimeError, match="not fitted"):
        MouthStabilizer().transform(base.vertices)
    st = MouthStabilizer(neutralize=False)
    assert st.fit() is st and st.free_.any() and len(st.contours_.upper) == len(st.contours_.lower)
    first = w.nicp(True)
    assert w.nicp(True) is first  # same setting: the same fitted registration
    for a in (7.0, 6.0, 4.0, 3.5, 2.5):
        Wrapper(stiffness=[a, 1.0], landmark_weight=[3.0, 0.0], max_distance_mm=[10.0, 3.0]).fit().nicp(True)
    assert len(wrap_mod._NICP_CACHE) <= wrap_mod.NICP_CACHE_SIZE
    assert w.nicp(True) is not first  # evicted, least recently used
    # An unknown --params key is an error that names it (no silent default).
    lm = tmp_path / "landmarks.json"
    lm.write_text("{}")
    assert main(["wrap", str(lm), "--landmarks", str(lm), "--params", '{"stifness": [1]}', "--out",
                 str(tmp_path / "w"), "-q", "--record-failure"]) in (0, 1)
    reason = json.loads((tmp_path / "w" / "status.json").read_text())["reason"]
    assert "stifness" in reason and "unknown wrap parameters" in reason, reason


def test_robust_landmark_weight_and_tangential_relaxation(base):
    """NICP's Geman-McClure landmark weight, from a placed template (as after the shape prior): a
    landmark 20 mm off loses its pull (the vertex stays where the surface puts it) where the plain
    weight drags it; the tangential relaxation keeps a wrap on the scan and restores the
    reference's vertex spacing (slid vertices come back)."""
    from pipeline.wrap.nicp import OptimalStepNICP
    from pipeline.wrap.relax import tangential_relax, uniform_laplacian

    GV = _identity(base, 31, 0.8)
    scan = _scan(base, GV)
    L = GV[base.landmarks68].copy()
    L[30] += [0.0, 0.0, 20.0]  # the nose tip 20 mm in front of the face
    kw = dict(stiffness=[10.0], landmark_weight=[3.0], max_distance_mm=[5.0], max_iter=3)
    plain, robust = (OptimalStepNICP(landmark_robust_mm=r, **kw).fit(base.vertices, base.faces, base.landmarks68)
                     .register(scan.vertices, scan.faces, L, init_vertices=GV) for r in (None, 1.0))
    tip = base.landmarks68[30]
    e_plain, e_rob = (np.linalg.norm(r.vertices[tip] - GV[tip]) for r in (plain, robust))
    assert e_rob < 0.3 and e_plain > 1.0, (e_plain, e_rob)
    # Relaxation: slide the true head along its surface (tangential noise), relax towards the truth's
    # own Laplacian coordinates on the scan.
    surf = ScanSurface(scan.vertices, scan.faces)
    n = trimesh.Trimesh(GV, base.faces, process=False).vertex_normals
    t = np.random.default_rng(3).normal(scale=0.3, size=GV.shape)
    t -= np.einsum("ij,ij->i", t, n)[:, None] * n
    slid = surf.closest(GV + t)[0]
    face = base.face_mask
    V = tangential_relax(slid, base.faces, GV, surf, np.ones(len(GV), bool), iterations=10)
    L = uniform_laplacian(base.faces, len(GV))
    lap = lambda X: np.linalg.norm(L @ X - L @ GV, axis=1)[face].mean()  # noqa: E731
    assert lap(V) < 0.5 * lap(slid), (lap(V), lap(slid))
    assert np.linalg.norm(V - GV, axis=1)[face].mean() < 0.8 * np.linalg.norm(slid - GV, axis=1)[face].mean()
    assert np.abs(surf.match(V, n)[2][face]).max() < 1e-3  # still on the scan


def test_bidirectional_correspondences_and_final_projection_reach_a_sharp_bump(base):
    """A narrow bump on the cheek (radius 6 mm, 5 mm high) under a stiff level: template->scan
    matches alone leave its top uncovered; scan->template matches pull the template up into it
    (scan-to-wrap distance over the bump falls, a little: the stiffness, not the correspondences, holds
    it back), and the final Laplacian-regularised projection
    puts the wrap onto the scan (wrap-to-scan distance falls) without moving it off the truth."""
    from pipeline.geometry.topology import vertex_normals
    from pipeline.wrap.nicp import OptimalStepNICP

    GV0 = _identity(base, 41, 0.5)
    mid = GV0[base.landmarks68[3]] * 0.6 + GV0[base.landmarks68[30]] * 0.4  # inside the head, under the cheek
    k = int(np.argmin(np.linalg.norm(GV0 - mid, axis=1) + 1e3 * ~base.face_mask))  # the cheek vertex over it
    c, nk = GV0[k], vertex_normals(GV0, base.faces.astype(np.int64))[k]
    bump = lambda X: 5.0 * np.exp(-((X - c) ** 2).sum(-1) / (2 * 6.0 ** 2))[:, None] * nk  # noqa: E731
    GV = GV0 + bump(GV0)
    scan = _scan(base, GV)
    kw = dict(stiffness=[3.0], landmark_weight=[0.0], max_distance_mm=[10.0], max_iter=3)
    fwd, bid, proj = (OptimalStepNICP(**kw, **extra).fit(base.vertices, base.faces)
                      .register(scan.vertices, scan.faces, init_vertices=GV0)
                      for extra in ({}, {"backward_weight": [4.0], "backward_point_to_plane": True}, {"projection_smoothness": 1.0}))
    near = np.linalg.norm(scan.vertices - c, axis=1) < 8.0   # the scan's bump
    sw = {n: np.linalg.norm(ScanSurface(r.vertices, base.faces).closest(scan.vertices[near])[0]
                            - scan.vertices[near], axis=1).mean() for n, r in (("fwd", fwd), ("bid", bid))}
    tip = np.linalg.norm(GV0 - c, axis=1) < 8.0
    ws = {n: r.distance[tip].mean() for n, r in (("fwd", fwd), ("proj", proj))}
    assert ws["proj"] < 0.5 * ws["fwd"], ws
    err = {n: np.linalg.norm(r.vertices - GV, axis=1)[base.face_mask].mean() for n, r in (("fwd", fwd), ("proj", proj))}
    # Measured 2.605 vs 2.628 mm (point-to-point rows, mu 2: 2.565): the stiffness holds the bump back,
    # and each row's data weight is capped at 1 (the template factorization is kept).
    assert sw["bid"] < 0.995 * sw["fwd"], sw
    assert err["proj"] < 1.05 * err["fwd"], err


def test_coherent_warp_moves_a_bumped_face_as_one_field(base):
    """Smooth bumps pushed along fixed directions slide the surface under them, which closest points
    (and point-to-plane rows) do not show; the motion-coherence warp recovers the sliding too.
    Kernel width 40 mm, not the bumps' 25 mm (measured: mean 1.162 -> 0.158 mm, tangential 0.763 -> 0.148;
    closest points 0.812, tangential 0.768)."""
    from pipeline.geometry.topology import vertex_normals
    from pipeline.wrap.nicp import coherent_warp

    V, F, fm = base.vertices.astype(float), base.faces.astype(np.int64), base.face_mask
    rng = np.random.default_rng(5)
    k = rng.choice(np.flatnonzero(fm), 12, replace=False)
    c, nk, a = V[k], vertex_normals(V, F)[k], rng.uniform(-4.0, 4.0, 12)
    T = V + (np.exp(-((V[:, None] - c[None]) ** 2).sum(-1) / (2 * 25.0 ** 2)) * a) @ nk
    surf = ScanSurface(T, F)
    nt = vertex_normals(T, F)

    def err(X):
        d = X - T
        dn = np.einsum("ij,ij->i", d, nt)
        return np.linalg.norm(d, axis=1)[fm].mean(), np.linalg.norm(d - dn[:, None] * nt, axis=1)[fm].mean()

    W, info = coherent_warp(V, F, surf, beta_mm=40.0, smoothness=1.0, region=fm)
    P = surf.closest(V)[0]  # closest points: on the surface, but slid
    (e0, t0), (e, t), (ep, tp) = err(V), err(W), err(P)
    assert info["control_points"] > 50 and info["iterations"] >= 2
    assert e < 0.25 * e0 and t < 0.3 * t0, (e0, t0, e, t)
    assert t < 0.5 * tp, (tp, t)


def test_nicp_block_ordered_factor_solves_the_same_system():
    """NICP's level systems factorized in the vertex graph's nested-dissection order (shared
    symbolic analysis) solve what geometry.solve.spd_factor solves, to round-off, at every level."""
    import scipy.sparse as sp

    from pipeline.geometry.solve import spd_factor
    from pipeline.wrap.nicp import OptimalStepNICP

    m = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    nicp = OptimalStepNICP(stiffness=(10.0, 1.0), landmark_weight=(3.0, 0.0), max_distance_mm=(10.0, 3.0))
    nicp.fit(m.vertices, m.faces, landmark_index=[0, 5, 9], landmark_scale=[0.5, 1.0, 1.0])
    B = np.random.default_rng(0).normal(size=(4 * len(m.vertices), 3))
    for level in range(2):
        a, b = nicp.stiffness[level], nicp.landmark_weight[level]
        A = sp.csc_matrix(a * a * nicp.K_ + nicp.DtD_ + b * b * nicp.DLtDL_)
        want = spd_factor(A)(B)
        got = nicp._factor(level)(B)
        assert np.abs(got - want).max() <= 1e-9 * np.abs(want).max()
        assert np.abs(A @ got - B).max() <= 1e-8 * np.abs(B).max()
