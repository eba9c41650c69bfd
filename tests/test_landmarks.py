"""Landmarks stage: back-projection, snapping, Umeyama, no-face failure, end to end on a
painted base head posed and scaled like a raw scan."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pipeline.face.base_model import INNER51, JAW, load_base
from pipeline.core.render import MeshRenderer, look_at
from pipeline.core.status import StageError
from pipeline.geometry.rigid import Similarity, umeyama
from pipeline.landmarks.align import robust_umeyama
from pipeline.landmarks.backproject import SurfaceSnapper, lift, surface_points


@pytest.fixture(autouse=True, scope="module")
def _calibration_cache(tmp_path_factory):
    """Stored base calibrations go to a temporary folder, not the user's cache."""
    import os

    old = os.environ.get("SCAN3DMM_CACHE")
    os.environ["SCAN3DMM_CACHE"] = str(tmp_path_factory.mktemp("lmcache"))
    yield
    if old is None:
        os.environ.pop("SCAN3DMM_CACHE", None)
    else:
        os.environ["SCAN3DMM_CACHE"] = old


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("msaa", [4, 0])
def test_backprojection_recovers_visible_vertices(msaa):
    base = load_base()
    mesh = base.trimesh()
    V = base.vertices.astype(float)
    center = V[base.landmarks68].mean(0)
    with MeshRenderer(mesh, 512, 512, msaa=msaa) as R:
        res = R.render(look_at(center + np.array([120.0, 40.0, 420.0]), center))
    uv = res.project(V)
    inside = (uv[:, 0] > 1) & (uv[:, 0] < 511) & (uv[:, 1] > 1) & (uv[:, 1] < 511)
    cam = (np.c_[V, np.ones(len(V))] @ np.linalg.inv(res.pose).T)[:, :3]
    idx = np.where(inside)[0]
    d_buf = res.depth[np.floor(uv[idx, 1]).astype(int), np.floor(uv[idx, 0]).astype(int)]
    visible = idx[np.abs(d_buf - (-cam[idx, 2])) < 0.3]
    assert len(visible) > 1000
    pick = np.random.default_rng(0).choice(visible, 300, replace=False)
    P, status = lift(res, uv[pick])
    err = np.linalg.norm(P - V[pick], axis=1)
    assert (status == 0).all()
    assert err.mean() < 0.5 and np.median(err) < 0.4
    snap = SurfaceSnapper(V, base.faces)(P)
    assert snap.valid.all()
    assert np.linalg.norm(snap.points - V[pick], axis=1).mean() < 0.4
    # (triangle, barycentric) reproduces the snapped point and survives a transform of the mesh.
    np.testing.assert_allclose(surface_points(V, base.faces, snap.triangles, snap.barycentric), snap.points,
                               atol=1e-6)
    moved = V * 2.0 + 5.0
    np.testing.assert_allclose(surface_points(moved, base.faces, snap.triangles, snap.barycentric),
                               snap.points * 2.0 + 5.0, atol=1e-5)


def test_background_pixel_is_recovered_or_missed():
    base = load_base()
    V = base.vertices.astype(float)
    center = V.mean(0)
    with MeshRenderer(base.trimesh(), 256, 256) as R:
        res = R.render(look_at(center + np.array([0, 0, 900.0]), center))
    fg = np.argwhere(res.depth > 0)
    v, u = fg[np.argmax(fg[:, 1])]  # right-most foreground pixel
    P, st = lift(res, np.array([[u + 3.5, v + 0.5], [2.5, 2.5]]))
    assert st.tolist() == [1, 2]
    assert np.isfinite(P[0]).all() and np.isnan(P[1]).all()


def test_grey_calibration_is_cached_and_equals_a_fresh_one(tmp_path, monkeypatch):
    """The grey base calibration does not depend on the scan: computed once, stored, read back
    equal to a fresh computation; an unreadable cache file is recomputed."""
    from pipeline.landmarks import calibration as cal
    from pipeline.landmarks import landmarker as lmk

    monkeypatch.setenv("SCAN3DMM_CACHE", str(tmp_path))
    monkeypatch.setattr(cal, "_GREY_CALIBRATION", {})
    base = load_base()
    est = lmk.ScanLandmarker()
    with MeshRenderer(base.trimesh(), 512, 512, msaa=0) as R:
        poses = est.refine_poses(base, R.yfov)
        c1 = cal.grey_calibration(est, R, base, poses)
        files = list(tmp_path.glob("grey_calibration_*.npz"))
        assert len(files) == 1
        fresh = cal.base_head_offsets(est, R, base, poses)
        np.testing.assert_allclose(c1, fresh, atol=1e-9)
        # dlib's brows sit low on grey renders: the offsets are real, a few mm, not zero.
        norms = np.linalg.norm(c1, axis=1)
        assert np.isfinite(c1[INNER51]).all() and 0.3 < np.median(norms[INNER51]) < 10.0
        monkeypatch.setattr(cal, "_GREY_CALIBRATION", {})
        np.testing.assert_allclose(cal.grey_calibration(est, R, base, poses), c1)
        files[0].write_bytes(b"not an npz")
        monkeypatch.setattr(cal, "_GREY_CALIBRATION", {})
        np.testing.assert_allclose(cal.grey_calibration(est, R, base, poses), c1, atol=1e-9)
        # Another detector setting is another cache entry.
        other = lmk.ScanLandmarker(detect_scale=0.5)
        cal.grey_calibration(other, R, base, poses)
        assert len(list(tmp_path.glob("grey_calibration_*.npz"))) == 2


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(3)
    X = load_base().vertices[load_base().landmarks68].astype(float)
    R = _random_rotation(rng)
    s, t = 0.1, np.array([12.0, -40.0, 3.0])   # e.g. mm -> cm, then moved
    Y = s * X @ R.T + t + rng.normal(scale=0.01, size=X.shape)
    sim = umeyama(X, Y)
    assert abs(sim.scale - s) / s < 2e-3
    assert np.degrees(np.arccos(np.clip((np.trace(sim.rotation.T @ R) - 1) / 2, -1, 1))) < 0.2
    np.testing.assert_allclose(sim.translation, t, atol=0.05)
    # Outliers (8 wildly wrong points) are rejected by the robust variant, not by the plain one.
    Y2 = Y.copy()
    Y2[:8] += rng.normal(scale=5.0, size=(8, 3))
    plain = umeyama(X, Y2)
    robust, inl = robust_umeyama(X, Y2)
    assert not inl[:8].any() and inl[8:].mean() > 0.9
    assert abs(robust.scale - s) < abs(plain.scale - s) or abs(robust.scale - s) / s < 2e-3
    np.testing.assert_allclose(robust.matrix, Similarity(s, R, t).matrix, atol=0.05)
    inv = sim.inverse()
    np.testing.assert_allclose(inv.apply(sim.apply(X)), X, atol=1e-8)


def test_no_face_fails_with_reason(tmp_path):
    from pipeline.landmarks.cli import landmarks_one
    from pipeline.landmarks.landmarker import ScanLandmarker

    ball = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
    with pytest.raises(StageError, match=r"^no face in 42 views, best score"):
        ScanLandmarker(ears=False).fit(ball)
    # Workflow mode: recorded, exit quietly, the reason names the views.
    raw = tmp_path / "ball.ply"
    ball.export(raw)
    st = landmarks_one(str(raw), str(tmp_path / "out"), record_failure=True, scan_id="ball", n_views=6)
    assert not st.ok and st.reason.startswith("no face in 6 views, best score")
    rec = json.loads((tmp_path / "out" / "status.json").read_text())
    assert rec["ok"] is False and rec["reason"] == st.reason


@pytest.mark.slow
def test_end_to_end_raw_posed_head_in_cm(tmp_path):
    """A painted ICT identity, turned arbitrarily and written in centimetres, is cleaned in
    process, landmarked and aligned; errors are checked against its own landmark vertices."""
    from pipeline.data.synth import paint_head
    from pipeline.landmarks.cli import landmarks_one

    base = load_base()
    rng = np.random.default_rng(7)
    V = base.shape(rng.normal(size=40))
    col = paint_head(base, V, rng)
    R = _random_rotation(rng)
    T = np.eye(4)
    T[:3, :3] = 0.1 * R
    T[:3, 3] = [3.0, -20.0, 8.0]
    raw_V = V @ T[:3, :3].T + T[:3, 3]
    head = trimesh.Trimesh(raw_V, base.faces, vertex_colors=np.c_[col, np.full(len(col), 255)], process=False)
    raw = tmp_path / "head.ply"
    head.export(raw)
    st = landmarks_one(str(raw), str(tmp_path / "lm"), scan_id="head")
    assert st.ok, st.reason
    doc = json.loads((tmp_path / "lm" / "landmarks.json").read_text())
    assert len(doc["ibug68"]["scan"]) == 68 and len(doc["ibug68"]["confidence"]) == 68
    assert np.asarray(doc["model68"]["base"]).shape == (68, 3)   # ICT's landmark vertices of the fit
    assert len(doc["ears"]["names"]) == 12 and doc["ears"]["names"][0] == "right_tragion"
    got = np.asarray(doc["ibug68"]["scan"])
    truth = raw_V[base.landmarks68]
    err_mm = np.linalg.norm(got - truth, axis=1) * 10.0
    assert err_mm[INNER51].mean() < 3.0, err_mm[INNER51].mean()
    assert err_mm[JAW].mean() < 10.0, err_mm[JAW].mean()
    ears = np.asarray(doc["ears"]["scan"])
    ear_err = np.linalg.norm(ears - raw_V[base.ear_landmarks.reshape(-1)], axis=1) * 10.0
    assert ear_err.mean() < 6.0, ear_err
    # raw -> base maps the raw landmarks onto the base's within a few mm (identity differs).
    M = np.asarray(doc["raw_to_base"])
    in_base = got @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(np.asarray(doc["ibug68"]["base"]), in_base, atol=1e-6)
    # The similarity undoes the pose: its rotation is R^T and the total scale 10 (cm -> mm).
    tot = np.cbrt(np.linalg.det(M[:3, :3]))
    assert abs(tot - 10.0) < 0.3
    ang = np.degrees(np.arccos(np.clip((np.trace(M[:3, :3] / tot @ R) - 1) / 2, -1, 1)))
    assert ang < 3.0
    for name in ("views.png", "frontal.png", "ear_right.png", "ear_left.png", "aligned.ply"):
        assert (tmp_path / "lm" / name).stat().st_size > 1000


def test_mirror_permutation_and_predictor_ensemble():
    """The iBUG left-right map is an involution that swaps sides; on a frontal render the
    prediction on the mirrored image, mapped back, agrees with the direct one (a wrong map would
    put e.g. the right eye corner on the left eye, tens of pixels away)."""
    from pipeline.landmarks.detect import MIRROR, detect_face, predict_landmarks, predict_landmarks_ensemble
    from pipeline.landmarks.landmarker import ScanLandmarker

    assert (MIRROR[MIRROR] == np.arange(68)).all()
    assert MIRROR[36] == 45 and MIRROR[48] == 54 and MIRROR[30] == 30 and MIRROR[0] == 16
    base = load_base()
    est = ScanLandmarker()
    with MeshRenderer(base.trimesh(), 512, 512) as R:
        res = R.render(est.refine_poses(base, R.yfov)[0])
    _, rect = detect_face(res.color)
    assert rect is not None
    direct = predict_landmarks(res.color, rect)
    flipped = predict_landmarks_ensemble(res.color, rect, n_jitter=0, flip=True)
    only_mirror = np.stack([direct, 2 * flipped - direct])  # median of two = their mean
    d = np.linalg.norm(only_mirror[1] - direct, axis=1)
    assert np.median(d) < 4.0, np.median(d)
    # Swapping sides without the permutation is far off: the map matters.
    w = res.color.shape[1]
    naive = predict_landmarks(np.ascontiguousarray(res.color[:, ::-1]), (w - 1 - rect[2], rect[1], w - 1 - rect[0], rect[3]))
    naive[:, 0] = w - naive[:, 0]
    assert np.median(np.linalg.norm(naive - direct, axis=1)) > 3 * np.median(d)
    ens = predict_landmarks_ensemble(res.color, rect, n_jitter=6, flip=True)
    assert np.median(np.linalg.norm(ens - direct, axis=1)) < 4.0


def test_stored_convention_table_matches_default_settings():
    """The shipped detector-convention offsets were built for the default settings (else the
    stage silently falls back to the base-head calibration), from held-out synthetic scans."""
    from pipeline.landmarks.convention import CALIBRATION_SEED, TABLE, load_offsets, settings_key
    from pipeline.landmarks.landmarker import ScanLandmarker

    est = ScanLandmarker()
    key = settings_key(est, est.detect_size, est.detect_size, np.deg2rad(30.0), 0)
    table = load_offsets(key)
    assert table is not None, f"{TABLE} is missing or stale: rebuild with python -m pipeline.landmarks.convention"
    with np.load(TABLE) as z:
        assert int(z["seed"]) == CALIBRATION_SEED != 0 and int(z["n_scans"]) >= 10
    for m in ("colour", "grey"):
        assert table[m].shape == (68, 3) and np.isfinite(table[m]).all()
        assert table[f"sigma_{m}"].shape == (68,) and (table[f"sigma_{m}"] > 0).all()
    # Grey renders put the brows low: the grey brow offsets point up (+y) by millimetres.
    assert np.median(table["grey"][17:27, 1]) > 2.0


def test_convention_offsets_fitted_on_a_head_correct_its_own_detections(tmp_path):
    """``convention.fit_offsets`` measures offsets in the frame they are applied in: fitted on a
    painted ICT identity and stored as a table for the current settings, they bring that head's
    fused landmarks onto its landmark vertices (a frame, scale or sign error would not)."""
    from pipeline.core.io import save_npz
    from pipeline.data.synth import paint_head
    from pipeline.landmarks.convention import fit_offsets, settings_key
    from pipeline.landmarks.landmarker import ScanLandmarker

    base = load_base()
    rng = np.random.default_rng(11)
    V = base.shape(rng.normal(size=40))
    col = paint_head(base, V, rng)
    head = trimesh.Trimesh(V, base.faces, vertex_colors=np.c_[col, np.full(len(col), 255)], process=False)
    truth = V[base.landmarks68]
    offs, info = fit_offsets([("h", head, truth)])
    before = info["scans"][0]["uncalibrated_inner51_mm"]
    est = ScanLandmarker(ears=False, keep_images=False, convention_table=str(tmp_path / "table.npz"))
    key = settings_key(est, est.detect_size, est.detect_size, np.deg2rad(30.0), 0)
    save_npz(tmp_path / "table.npz", key=np.array(key), seed=99, n_scans=1, **offs)
    after = np.linalg.norm(est.fit(head).landmarks68_ - truth, axis=1)[INNER51].mean()
    # Same head, same deterministic renders: the componentwise median commutes with the shift,
    # so each modality's corrected median is the landmark vertex itself (then snapped onto it).
    assert before > 2.0 and after < 0.1, (before, after)


def _other_head(seed: int = 7):
    """A head of another identity (60 modes: more than the fit uses), densified so that its
    vertices are not the base's, moved by a small rigid motion (what an imperfect face
    alignment leaves near the ears)."""
    base = load_base()
    w = np.random.default_rng(seed).standard_normal(60)
    V = base.shape(w)
    v2, f2 = trimesh.remesh.subdivide(V, base.faces)
    a = np.deg2rad(4.0)
    Rm = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([1.5, -2.5, 2.0])
    return base, v2 @ Rm.T + t, f2, V[base.ear_landmarks] @ Rm.T + t


def test_ear_icp_recovers_ears_of_another_head():
    from pipeline.geometry.topology import vertex_normals
    from pipeline.landmarks.ear_icp import EarICP

    base, Q, F, truth = _other_head()
    NQ, NB = vertex_normals(Q, F), vertex_normals(base.vertices, base.faces)
    for side in (0, 1):
        fit = EarICP().fit(Q, NQ, base, side, NB).fit_
        assert fit is not None and fit.kind == "nonrigid"
        before = np.linalg.norm(base.vertices[base.ear_landmarks[side]] - truth[side], axis=1).mean()
        after = np.linalg.norm(fit.points - truth[side], axis=1).mean()
        assert before > 3.0
        assert after < 2.0 and after < 0.5 * before
        assert 0.0 < fit.confidence <= 1.0


def test_ear_icp_declines_a_scan_without_ears():
    from pipeline.geometry.topology import vertex_normals
    from pipeline.landmarks.ear_icp import EarICP

    base, Q, F, truth = _other_head()
    # Cut the right ear away (a hole where the scanner saw hair): the 3D fit must decline so
    # the caller falls back to the 2D registration / the aligned base ear.
    keep = np.linalg.norm(Q - truth[0].mean(axis=0), axis=1) > 45.0
    fit = EarICP().fit(Q[keep], vertex_normals(Q, F)[keep], base, 0, vertex_normals(base.vertices, base.faces)).fit_
    assert fit is None


def test_shape_prior_predicts_brows_of_a_model_head_under_a_similarity():
    from pipeline.landmarks.shape_prior import BROWS, model_landmarks, steady_brows

    base = load_base()
    w = 1.5 * np.random.default_rng(3).standard_normal(10)
    L = base.shape(w)[base.landmarks68]
    a = np.deg2rad(20.0)
    S = Similarity(0.1, np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]),
                   np.array([5.0, -3.0, 40.0]))  # a scan in cm, rolled and moved
    P = S.apply(L)
    use = np.setdiff1d(np.asarray(INNER51), BROWS)
    X = model_landmarks(P, base, use, n_modes=10, reg=1e-3)
    err = np.linalg.norm(S.inverse().apply(X[BROWS]) - L[BROWS], axis=1).mean()
    mean_err = np.linalg.norm(base.vertices[base.landmarks68][BROWS] - L[BROWS], axis=1).mean()
    assert err < 0.1 * mean_err and err < 0.3
    # Wrong detected brows (shifted 8 mm up) are pulled half way back by the default weight.
    Q = P.copy()
    Q[BROWS] += S.apply(np.array([[0.0, 8.0, 0.0]])) - S.apply(np.zeros((1, 3)))
    out = S.inverse().apply(steady_brows(Q, base, 0.5, n_modes=10, reg=1e-3)[BROWS])
    assert abs(np.linalg.norm(out - L[BROWS], axis=1).mean() - 4.0) < 0.5
    assert np.array_equal(steady_brows(Q, base, 0.0), Q)


def test_fusion_drops_a_failed_modality_and_weights_agreeing_ones():
    from pipeline.landmarks.fusion import fuse_modalities

    rng = np.random.default_rng(0)
    truth = rng.normal(size=(68, 3)) * 30.0
    prior = truth + rng.normal(size=(68, 3)) * 2.0      # the mean face: a few mm from this face
    sigma = np.stack([np.full(68, 1.0), np.full(68, 2.0)])
    for failed in (1, 0):   # the less certain modality fails, then the more certain one
        views = np.stack([truth[None] + rng.normal(scale=0.3, size=(5, 68, 3)),
                          truth[None] + rng.normal(scale=0.3, size=(5, 68, 3))])
        views[failed, :, 48:68] += [0.0, 28.0, 0.0]   # a mouth 28 mm off in every view
        M = np.median(views, axis=1)
        fused, keep = fuse_modalities(M, sigma, views, prior=prior)
        err = np.linalg.norm(fused - truth, axis=1)
        assert err[48:68].max() < 1.0, failed          # the failed mouth is dropped
        assert not keep[failed, 48:68].any() and keep[1 - failed, 48:68].all()
    # where both agree the fusion is the inverse-variance mean (weights 1/(sigma^2 + spread^2))
    spread = np.median(np.linalg.norm(views - M[:, None], axis=3), axis=1)
    w = 1.0 / (sigma ** 2 + spread ** 2)
    expect = (M * w[:, :, None]).sum(0) / w.sum(0)[:, None]
    assert np.allclose(fused[:48], expect[:48])
    # a point missing in one modality, or never seen in calibration (NaN sigma), comes from the other
    M2, s2 = M.copy(), sigma.copy()
    M2[0, 30] = np.nan
    s2[1, 31] = np.nan
    f2, _ = fuse_modalities(M2, s2)
    assert np.allclose(f2[30], M[1, 30]) and np.allclose(f2[31], M[0, 31])


def test_model_fit_keeps_landmarks_on_a_model_head_and_fills_a_missed_one():
    """``model_refine``: on a head of the model itself (another identity, posed by a known
    similarity), detections off by 3 mm come halfway back towards the fitted model, which
    recovers the true landmark vertices; a point no view lifted (NaN) is filled by the model."""
    from pipeline.landmarks.landmarker import LandmarkResult, ScanLandmarker

    base = load_base()
    rng = np.random.default_rng(5)
    Vb = base.shape(rng.normal(size=30))
    a = np.deg2rad(25.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    sim = Similarity(1.0 / 1.3, Rz.T, np.array([5.0, -3.0, 8.0]), rms=1.0)   # scan -> base
    V = sim.inverse().apply(Vb)                                               # the posed scan
    truth = V[base.landmarks68].astype(float)
    detected = truth + rng.normal(size=(68, 3)) * 3.0 * 1.3 / np.sqrt(3)
    detected[7] = np.nan
    head = trimesh.Trimesh(V, base.faces, process=False)
    out = LandmarkResult(detected, np.ones(68), np.zeros(68, int), np.zeros((68, 3)), sim)
    res = ScanLandmarker(model_fit=0.5).model_refine(head, SurfaceSnapper(V, base.faces), out, base)
    e_before = np.linalg.norm(detected - truth, axis=1)
    e_after = np.linalg.norm(res.landmarks68 - truth, axis=1)
    assert np.isfinite(res.landmarks68).all()
    assert e_after[7] < 2.0 * 1.3                                # filled by the model
    assert e_after[INNER51].mean() < 0.7 * e_before[INNER51].mean()


def test_jaw_keeps_its_detected_outline_unless_jaw_fit():
    """iBUG's jaw is the outline of a frontal picture, ICT's 17 jaw vertices lie on the
    mandible: with ``jaw_fit=False`` (default) the model fit leaves the detected jaw points where
    they were (snapped back onto the scan: within 0.5 mm of the offset detections, which lie on
    a 2 mm offset of the surface), with ``jaw_fit=True`` it pulls them halfway to the fitted
    model's jaw vertices; the inner 51 are fitted the same either way."""
    from pipeline.landmarks.landmarker import LandmarkResult, ScanLandmarker

    base = load_base()
    rng = np.random.default_rng(11)
    V = base.shape(rng.normal(size=20)).astype(float)
    head = trimesh.Trimesh(V, base.faces, process=False)
    truth = V[base.landmarks68]
    snap = SurfaceSnapper(V, base.faces)
    shift = np.zeros((68, 3))
    shift[JAW] = rng.normal(size=(17, 3)) * 2.0           # outline points off the jaw vertices
    detected = snap(truth + shift).points
    sim = Similarity(1.0, np.eye(3), np.zeros(3), rms=1.0)
    got = {}
    for jaw_fit in (False, True):
        out = LandmarkResult(detected.copy(), np.ones(68), np.zeros(68, int), np.zeros((68, 3)), sim)
        got[jaw_fit] = ScanLandmarker(model_fit=0.5, jaw_fit=jaw_fit, fit_expressions=None).model_refine(
            head, snap, out, base).landmarks68
    moved = np.linalg.norm(got[False][JAW] - detected[JAW], axis=1)
    assert moved.max() < 0.5, moved
    e_fit = np.linalg.norm(got[True][JAW] - truth[JAW], axis=1).mean()
    e_det = np.linalg.norm(detected[JAW] - truth[JAW], axis=1).mean()
    assert e_fit < 0.75 * e_det, (e_fit, e_det)
    np.testing.assert_allclose(got[False][INNER51], got[True][INNER51], atol=1e-6)


def test_ear_point_over_a_hole_keeps_its_fitted_position():
    """A scan missing the surface around one ear's postaurale (a scanner hole behind the ear):
    that point stays where the fitted ear puts it, with less confidence, instead of being
    snapped onto the hole's rim or the head behind it."""
    from pipeline.core.render import MeshRenderer
    from pipeline.landmarks.ears import EarLandmarker

    base = load_base()
    V = base.shape(np.random.default_rng(3).normal(size=40)).astype(float)
    k = list(base.ear_landmark_names).index("postaurale")
    p = V[base.ear_landmarks[0][k]]
    keep = np.linalg.norm(V[base.faces] - p, axis=2).min(axis=1) > 6.0     # a 6 mm hole
    scan = trimesh.Trimesh(V, base.faces[keep], process=False)
    scan.remove_unreferenced_vertices()
    Vs, Fs = np.asarray(scan.vertices), np.asarray(scan.faces)
    sim = Similarity(1.0, np.eye(3), np.zeros(3))
    truth = V[base.ear_landmarks.reshape(-1)]
    with MeshRenderer(scan, 384, 384) as R:
        key = R.add_mesh(trimesh.Trimesh(base.vertices, base.faces, process=False), use_color=False)
        lm = EarLandmarker().fit(R, base, sim, SurfaceSnapper(Vs, Fs), key)
        ears, conf = lm.ears_, lm.confidence_
        snapped = EarLandmarker(max_snap_mm=np.inf).fit(R, base, sim, SurfaceSnapper(Vs, Fs), key).ears_
    err = np.linalg.norm(ears - truth, axis=1)
    err_snapped = np.linalg.norm(snapped - truth, axis=1)
    assert err[k] < 3.0 and err[k] < err_snapped[k] - 1.0, (err[k], err_snapped[k])
    assert conf[k] < conf[k + 1]


def _dimpled_sheet(pit=(0.0, 0.0), depth=2.0, width=2.5, noise=0.03, seed=0):
    """A 40 x 40 mm sheet (0.5 mm grid, normal +z, the base frame's face direction) with one
    Gaussian pit of ``depth`` mm and scanner-like noise."""
    x = np.arange(-20.0, 20.01, 0.5)
    X, Y = np.meshgrid(x, x)
    Z = -depth * np.exp(-((X - pit[0]) ** 2 + (Y - pit[1]) ** 2) / (2 * width ** 2))
    Z += np.random.default_rng(seed).normal(scale=noise, size=Z.shape)
    n = len(x)
    V = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = np.r_[np.c_[a, a + 1, a + n], np.c_[a + 1, a + n + 1, a + n]]
    return V, F


def test_ball_height_is_the_integral_mean_curvature_estimate():
    """h_r = -H r^2 / 4 on a sphere of radius R (H = 1/R, outward normals): the estimator of
    ``geometric`` recovers the curvature of a noisy sphere within 10 %."""
    from pipeline.landmarks.geometric import LocalSurface

    sphere = trimesh.creation.icosphere(subdivisions=6, radius=40.0)
    V = np.asarray(sphere.vertices) * (1 + np.random.default_rng(1).normal(scale=2e-4, size=(len(sphere.vertices), 1)))
    surf = LocalSurface(V, sphere.faces)
    h = surf.ball_height(np.arange(0, len(V), 97), 4.0)
    # a cap bulges along its normal: h > 0, and |h| = r^2 / (4 R) to second order
    assert np.all(h > 0)
    np.testing.assert_allclose(np.median(h), 4.0 ** 2 / (4 * 40.0), rtol=0.1)


def test_geometric_refinement_moves_offset_points_onto_the_pit_and_keeps_featureless_ones():
    """A mouth corner detected 2.5 mm off a surface pit comes back onto it (within 0.6 mm); a
    point on a featureless stretch of the sheet, where the lowest ball height lies on the
    search rim, keeps its detection."""
    from pipeline.landmarks.geometric import GeometricRefiner, LocalSurface

    V, F = _dimpled_sheet(pit=(3.0, -2.0))
    surf = LocalSurface(V, F)
    P = np.full((68, 3), np.nan)
    P[48] = [3.0 + 2.0, -2.0 + 1.5, -0.6]   # 2.5 mm from the pit
    P[54] = [-14.0, 12.0, 0.0]              # nothing there
    out = GeometricRefiner(points=(48, 54), scale_mm=3.0, search_mm=4.0, carry=False).refine(surf, P)
    assert np.linalg.norm(out[48, :2] - [3.0, -2.0]) < 0.6, out[48]
    np.testing.assert_allclose(out[54], P[54])
    assert np.isnan(out[0]).all()


def test_pronasale_is_the_most_anterior_point_within_reach_and_default_refines_it():
    """The landed rule set refines the pronasale (iBUG 30): on a sheet with a nose-like cap
    (a Gaussian bump 8 mm high, its tip at (2, -1)), a detection 3 mm below and 2 mm beside the
    tip comes onto the tip (within 0.5 mm, the grid); a detection on the flat sheet far from
    the cap, whose most anterior point lies on the 6 mm search rim, keeps its position."""
    from pipeline.landmarks.geometric import PRONASALE, GeometricRefiner, LocalSurface
    from pipeline.landmarks.landmarker import GEOMETRIC

    assert PRONASALE in GEOMETRIC["points"] and GEOMETRIC["nose_search_mm"] == 6.0
    V, F = _dimpled_sheet(pit=(2.0, -1.0), depth=-8.0, width=4.0, noise=0.0)
    V[:, 2] -= 0.02 * V[:, 1]            # the sheet tilts forward towards the bottom: a rim maximum
    surf = LocalSurface(V, F)
    P = np.full((68, 3), np.nan)
    P[30] = [4.0, -4.0, 5.0]
    out = GeometricRefiner(**GEOMETRIC).refine(surf, P)
    tip = V[np.argmax(V[:, 2])]
    assert np.linalg.norm(out[30] - tip) < 0.5, (out[30], tip)
    P[30] = [-16.0, 14.0, -0.3]
    np.testing.assert_allclose(GeometricRefiner(**GEOMETRIC).refine(surf, P)[30], P[30])


def test_geometric_refinement_on_a_real_face_returns_to_the_mouth_corner_from_offsets():
    """On a Surrey Face Model head (shapes from real scans, scanned with noise and Poisson
    reconstructed; read from ../shared, skipped when absent) the cheilion pit lies within 2 mm
    of the true mouth corner, and detections offset by 2 mm in four directions come back to it
    (within 1 mm): a basin of attraction, not a lucky start."""
    from pipeline.data.sources import DEV_SEED, make_eval_scan, set_available
    from pipeline.landmarks.geometric import GeometricRefiner, LocalSurface

    if not set_available("surrey"):
        pytest.skip("Surrey Face Model not in ../shared")
    s = make_eval_scan("surrey", 0, DEV_SEED)
    gt = s.ground_truth
    T = np.linalg.inv(np.asarray(gt["scan_from_base"], float))     # raw -> base frame (mm)
    to_base = lambda X: np.asarray(X, float) @ T[:3, :3].T + T[:3, 3]  # noqa: E731
    surf = LocalSurface(to_base(s.mesh.vertices), np.asarray(s.mesh.faces))
    truth = to_base(gt["landmarks68"])
    g = GeometricRefiner(points=(48, 54), scale_mm=3.0, search_mm=4.0, carry=False)
    home = g.refine(surf, truth)
    assert np.linalg.norm(home[[48, 54]] - truth[[48, 54]], axis=1).max() < 2.0
    for d in ([2.0, 0, 0], [-2.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]):
        start = truth.copy()
        start[[48, 54]] += d
        out = g.refine(surf, start)
        assert np.linalg.norm(out[[48, 54]] - home[[48, 54]], axis=1).max() < 1.0, d


def test_cavity_shading_darkens_the_crease():
    """``cavity_colors``: vertices in a concave pit are darker than on the flat sheet."""
    from pipeline.landmarks.geometric import cavity_colors

    V, F = _dimpled_sheet(pit=(0.0, 0.0), noise=0.0)
    col = cavity_colors(V, F, scale_mm=2.5).astype(float)
    r = np.linalg.norm(V[:, :2], axis=1)
    assert col[r < 1.0, 0].mean() < 0.5 * col[(r > 10) & (r < 15), 0].mean()
    assert col.shape == (len(V), 4) and (col[:, 3] == 255).all()


def test_model_fit_gate_keeps_detections_where_the_fit_disagrees():
    """A smiling head (ICT's mouthSmile) with exact detections, the fit restricted to identity +
    jawOpen (``fit_expressions=None``) so that the smile is outside its span: without the gate
    the model fit pulls the mouth towards a neutral mouth; with it the mouth keeps its
    detections (error below half the ungated one)."""
    from pipeline.landmarks.landmarker import LandmarkResult, ScanLandmarker

    base = load_base()
    rng = np.random.default_rng(2)
    V = base.shape(rng.normal(size=20), {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0}).astype(float)
    truth = V[base.landmarks68]
    sim = Similarity(1.0, np.eye(3), np.zeros(3), rms=1.0)
    head = trimesh.Trimesh(V, base.faces, process=False)
    err = {}
    for gate in (0.0, 1.5):
        out = LandmarkResult(truth.copy(), np.ones(68), np.zeros(68, int), np.zeros((68, 3)), sim)
        est = ScanLandmarker(model_fit=0.5, fit_gate_mm=gate, fit_expressions=None)
        res = est.model_refine(head, SurfaceSnapper(V, base.faces), out, base)
        err[gate] = np.linalg.norm(res.landmarks68 - truth, axis=1)
    mouth = slice(48, 68)
    assert err[0.0][mouth].mean() > 0.5, err[0.0][mouth].mean()        # the fit disagrees there
    assert err[1.5][mouth].mean() < 0.5 * err[0.0][mouth].mean(), (err[1.5][mouth].mean(), err[0.0][mouth].mean())


def test_midsagittal_plane_and_symmetrisation_of_mirror_pairs():
    """The ICT base landmarks, turned and shifted: the fitted mid-sagittal plane is the turned
    x = 0 plane; a mirror pair with one point displaced by 4 mm is pulled halfway (weight 1)
    towards the reflection of its partner, and the rest stays within the base's asymmetry."""
    from pipeline.landmarks.detect import MIRROR
    from pipeline.landmarks.geometric import midsagittal_plane, symmetrise

    base = load_base()
    L = base.vertices[base.landmarks68].astype(float)
    L = 0.5 * (L + L[MIRROR] * [-1, 1, 1])      # made exactly symmetric about x = 0
    R = _random_rotation(np.random.default_rng(4))
    P = L @ R.T + [10.0, -5.0, 3.0]
    n, d = midsagittal_plane(P)
    assert abs(abs(n @ R[:, 0]) - 1.0) < 1e-6
    np.testing.assert_allclose(P[[27, 30, 33, 51]] @ n, d, atol=1e-6)
    Q = P.copy()
    Q[36] += 4.0 * R[:, 1]                      # right outer eye corner 4 mm up
    S = symmetrise(Q, 1.0)
    assert abs(np.linalg.norm(S[36] - P[36]) - 2.0) < 0.3
    np.testing.assert_allclose(symmetrise(P, 1.0), P, atol=1e-6)


def test_model_fit_places_landmarks_over_a_hole_from_the_model():
    """A head of the model with a scanner hole (18 mm) across the right eye: the detections
    there could only be lifted onto the hole's rim. With ``hole_mm`` the model fit places the
    points over the hole from the fitted model (not snapped back onto the rim): the right eye's
    error falls below half of what the plain blend leaves."""
    from pipeline.landmarks.landmarker import LandmarkResult, ScanLandmarker

    base = load_base()
    V = base.shape(np.random.default_rng(6).normal(size=20)).astype(float)
    truth = V[base.landmarks68]
    centre = truth[36:42].mean(axis=0)
    keep = np.linalg.norm(V[base.faces] - centre, axis=2).min(axis=1) > 18.0
    scan = trimesh.Trimesh(V, base.faces[keep], process=False)
    scan.remove_unreferenced_vertices()
    Vs, Fs = np.asarray(scan.vertices), np.asarray(scan.faces)
    snap = SurfaceSnapper(Vs, Fs)
    detected = snap(truth).points                 # eye points land on the rim
    sim = Similarity(1.0, np.eye(3), np.zeros(3), rms=1.0)
    err = {}
    for hole_mm in (0.0, 3.0):
        out = LandmarkResult(detected.copy(), np.ones(68), np.zeros(68, int), np.zeros((68, 3)), sim)
        est = ScanLandmarker(model_fit=0.5, hole_mm=hole_mm, fit_expressions=None)
        res = est.model_refine(scan, snap, out, base)
        err[hole_mm] = np.linalg.norm(res.landmarks68 - truth, axis=1)[36:42].mean()
    assert err[0.0] > 3.0, err
    assert err[3.0] < 0.5 * err[0.0], err


def test_cavity_and_hole_settings_reach_the_landmarker(tmp_path, monkeypatch):
    """config landmarks.cavity_mm / hole_mm -> the rule's flags -> ScanLandmarker's parameters."""
    import subprocess
    import sys

    from pathlib import Path

    import pipeline.landmarks.cli as lcli
    from pipeline.cli import main

    root = Path(__file__).resolve().parents[1]
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"out: {tmp_path / 'out'}\ninput:\n  demo:\n    n_scans: 1\nlandmarks:\n  cavity_mm: 0\n  hole_mm: 4.5\n")
    r = subprocess.run([sys.executable, "-m", "snakemake", "-n", "-p", str(tmp_path / "out" / "landmarks" / "s000" / "status.json"),
                        "--snakefile", str(root / "Snakefile"), "--directory", str(root), "--cores", "1",
                        "--configfile", str(cfg)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "--cavity-mm 0 --hole-mm 4.5" in r.stdout
    seen = {}
    monkeypatch.setattr(lcli, "landmarks_one", lambda scan, out, **kw: seen.update(kw))
    assert main(["landmarks", "scan.ply", "--out", str(tmp_path / "lm"), "--cavity-mm", "0", "--hole-mm", "4.5"]) == 0
    assert seen["cavity"] == 0.0 and seen["hole_mm"] == 4.5
    from pipeline.landmarks.landmarker import ScanLandmarker

    lm = ScanLandmarker(cavity=seen["cavity"], hole_mm=seen["hole_mm"])
    assert lm.cavity == 0.0 and lm.hole_mm == 4.5
