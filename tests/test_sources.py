"""Evaluation sources (pipeline.data.sources, pipeline.data.surrey): real scans made and measured.

ICT tests always run; Surrey tests only where ../shared holds the (non-commercial) model."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.face.base_model import INNER51, load_base
from pipeline.core.io import load_mesh
from pipeline.data.sources import (DEV_SEED, EVAL_SETS, REPORT_SEED, ROOT, _closest_on, load_ground_truth,
                                   make_eval_set, set_available)
from pipeline.data.surrey import load_surrey, surrey_available

needs_surrey = pytest.mark.skipif(not surrey_available(), reason="Surrey Face Model not in ../shared")


def _raw(scan_dir):
    f = next(p for p in sorted(scan_dir.iterdir()) if p.name.startswith("scan.") and p.suffix in (".obj", ".ply"))
    return load_mesh(f)


def _to_base(gt, X):
    Ti = np.linalg.inv(gt["scan_from_base"])
    return np.asarray(X) @ Ti[:3, :3].T + Ti[:3, 3]


def _landmark_to_mesh_mm(scan_dir, gt):
    """Distance (mm) of each ground-truth landmark to the raw scan surface (NaN where undefined)."""
    m = _raw(scan_dir)
    L = gt["landmarks68"]
    ok = np.isfinite(L).all(1)
    d = np.full(68, np.nan)
    d[ok] = _closest_on(np.asarray(m.vertices), np.asarray(m.faces), L[ok])[2] * float(gt["to_mm"])
    return d


@pytest.fixture(scope="module")
def ict_expression(tmp_path_factory):
    return make_eval_set("ict_expression", tmp_path_factory.mktemp("ict_expr"), 1, seed=DEV_SEED)[0]


@pytest.fixture(scope="module")
def ict_eye_hole(tmp_path_factory):
    return make_eval_set("ict_eye_hole", tmp_path_factory.mktemp("ict_eye"), 1, seed=DEV_SEED)[0]


def test_sets_and_seeds():
    assert {"ict_neutral", "ict_expression", "ict_eye_hole", "surrey", "surrey_painted", "surrey_expression",
            "meshmonk"} <= set(EVAL_SETS)
    assert DEV_SEED != REPORT_SEED and {DEV_SEED, REPORT_SEED}.isdisjoint({0, 1, 5, 7})  # demo/calibration seeds
    assert set_available("ict_neutral")


def test_ict_expression_ground_truth(ict_expression):
    base = load_base()
    gt = load_ground_truth(ict_expression)
    expr = dict(zip(gt["expression_names"].tolist(), gt["expression_weights"].tolist()))
    # Scan 0 is a smile mix: both smile shapes, the larger at least 0.5.
    assert max(expr["mouthSmile_L"], expr["mouthSmile_R"]) >= 0.5
    V, N = _to_base(gt, gt["vertices"]), _to_base(gt, gt["vertices_neutral"])
    # The stored heads are the model's: expressed minus neutral = the weighted expression shapes.
    expect = base.shape(gt["identity"], expr) - base.shape(gt["identity"])
    assert np.abs((V - N) - expect).max() < 1e-5
    d = np.linalg.norm(V - N, axis=1)
    corners = base.landmarks68[[48, 54]]
    assert d[corners].max() > 3.0                       # a smile moves the mouth corners mm
    mouth = np.linalg.norm(V - V[base.landmarks68[48:68]].mean(0), axis=1) < 30
    assert d[mouth].mean() > 1.0
    # Back of the head untouched.
    back = V[:, 2] < V[:, 2].min() + 40
    assert d[back].max() < 0.05
    # The wrap scores against the surface, face mask over it.
    assert gt["surface_faces"].max() < len(gt["surface_vertices"]) and gt["surface_face_mask"].sum() > 1000


def test_ict_eye_hole_and_round_trip(ict_eye_hole):
    gt = load_ground_truth(ict_eye_hole)
    d = _landmark_to_mesh_mm(ict_eye_hole, gt)
    hole = slice(36, 42) if gt["eye_hole"] == "right" else slice(42, 48)
    other = slice(42, 48) if gt["eye_hole"] == "right" else slice(36, 42)
    assert 16.0 <= float(gt["eye_hole_radius_mm"]) <= 20.0
    assert float(gt["mouth_open_mm"]) >= 0.0
    assert d[hole].min() > 3.0                          # the eye's landmark surface is gone
    assert np.median(d[other]) < 1.5                    # the other eye is there
    # Units and pose round trip: the inner landmarks away from the hole lie on the raw mesh within the noise.
    keep = np.array([i for i in INNER51 if not 36 <= i < 48 and not 17 <= i < 27])
    assert np.median(d[keep]) < 3 * float(gt["noise_sigma_mm"]) + 0.1
    assert np.percentile(d[keep], 90) < 1.5
    assert str(gt["unit"]) in ("mm", "cm", "m") and float(gt["to_mm"]) in (1.0, 10.0, 1000.0)
    # The raw data is in the stated unit: outer eye corners 80-110 mm apart once converted to mm.
    L = gt["landmarks68"] * float(gt["to_mm"])
    assert 80 < np.linalg.norm(L[36] - L[45]) < 110


@needs_surrey
def test_surrey_model_decoded():
    m = load_surrey()
    K = m.basis.shape[1]
    assert m.basis.shape == (3 * m.n_vertices, K) and np.abs(m.basis.T @ m.basis - np.eye(K)).max() < 1e-4
    assert (np.diff(m.eigenvalues) <= 0).all()
    assert sorted(m.expressions) == ["anger", "disgust", "fear", "happiness", "sadness", "surprise"]
    mx = {k: float(np.linalg.norm(d, axis=1).max()) for k, d in m.expressions.items()}
    assert all(3.0 < v < 40.0 for v in mx.values()), mx
    # Happiness pulls the mouth corners; surprise opens the mouth (lower lip drops most).
    corners = m.ibug_vertex[[48, 54]]
    assert np.linalg.norm(m.expressions["happiness"][corners], axis=1).min() > 4.0
    lower = m.ibug_vertex[57]
    assert m.expressions["surprise"][lower, 1] < -8.0
    L = m.landmarks68(m.mean)
    assert np.isnan(L[:8]).all() and np.isfinite(L[8]).all() and np.isnan(L[[60, 64]]).all()
    # Nose tip: the most prominent point along +z; eye corners mirror each other in x.
    assert m.mean[:, 2].max() - L[30, 2] < 1.0
    for a, b in ((36, 45), (39, 42), (48, 54)):
        assert np.linalg.norm(L[a] * [-1, 1, 1] - L[b]) < 3.0
    assert len(m.jaw_contour_vertices) == 35


@needs_surrey
def test_surrey_scan(tmp_path):
    sdir = make_eval_set("surrey", tmp_path, 1, seed=DEV_SEED)[0]
    gt = load_ground_truth(sdir)
    m = _raw(sdir)
    assert 50_000 < len(m.vertices) < 160_000
    d = _landmark_to_mesh_mm(sdir, gt)
    assert np.isnan(d[:8]).all()
    assert np.nanmedian(d[INNER51]) < 3 * float(gt["noise_sigma_mm"]) + 0.1 and np.nanmax(d[INNER51]) < 1.5
    # The jaw contour lies on the true surface; the face mask covers most of it.
    J = gt["jaw_contour"]
    true = trimesh.Trimesh(gt["surface_vertices"], gt["surface_faces"], process=False)
    dj = _closest_on(true.vertices, true.faces, J)[2] * float(gt["to_mm"])
    assert len(J) == 35 and dj.max() < 1e-3
    from pipeline.data.sources import jaw_contour_error_mm, surface_distance_mm

    assert jaw_contour_error_mm(J[::4], gt).max() < 1e-6
    assert jaw_contour_error_mm(J[::4] + [0, 0, 5.0 / float(gt["to_mm"])], gt).min() > 0.5
    ds, on_face = surface_distance_mm(gt["landmarks68"][17:36], gt)
    assert ds.max() < 1e-3 and on_face.mean() > 0.9
    assert 0.6 < gt["surface_face_mask"].mean() < 0.98
    # Idempotent: a second call reuses the scan.
    mtime = (sdir / "status.json").stat().st_mtime_ns
    assert make_eval_set("surrey", tmp_path, 1, seed=DEV_SEED)[0] == sdir
    assert (sdir / "status.json").stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="holds evaluation set"):
        make_eval_set("surrey", tmp_path, 1, seed=REPORT_SEED)
    with pytest.raises(ValueError, match="inside the repository"):
        make_eval_set("surrey", ROOT / "reports" / "surrey-tmp", 1)
    assert not (ROOT / "reports" / "surrey-tmp").exists()


@needs_surrey
def test_surrey_texture_bake():
    """The texture of ``surrey_painted`` is painted per texel through the Loop-subdivided Surrey
    texcoords: lips red, eye whites bright, brows dark, where the landmarks say."""
    from pipeline.data.sources import _bake_texture, _loop

    m = load_surrey()
    Vd, Fd = _loop(m.mean, m.triangles, 1)
    UVd = _loop(np.c_[m.texcoords, np.zeros(m.n_vertices)], m.triangles, 1)[0][:, :2]
    L = m.landmarks68(Vd[: m.n_vertices])
    size = 256
    img = _bake_texture(UVd, Vd, L, size, np.random.default_rng(0)).astype(float)

    def texel(k):  # colour at the UV of model vertex k (OBJ convention, v up)
        u, v = UVd[k]
        return img[min(int((1 - v) * size), size - 1), min(int(u * size), size - 1)]

    skin = np.mean([texel(k) for k in m.ibug_vertex[[27, 28, 29]]], axis=0)  # nose bridge
    lip = np.mean([texel(k) for k in m.ibug_vertex[[51, 57]]], axis=0)
    brow = np.mean([texel(k) for k in m.ibug_vertex[[19, 24]]], axis=0)
    assert lip[1] < 0.8 * skin[1] and lip[0] / lip[1] > 1.3 * skin[0] / skin[1]   # red lips, any skin tone
    assert brow.sum() < 0.6 * skin.sum()                             # dark brows


def test_meshmonk_set(tmp_path):
    if not set_available("meshmonk"):
        pytest.skip("MeshMonk demo face not in ../shared")
    from pipeline.data.sources import MESHMONK_IBUG, jaw_contour_error_mm, surface_distance_mm

    dirs = make_eval_set("meshmonk", tmp_path, 3)
    assert len(dirs) == 1
    gt = load_ground_truth(dirs[0])
    ok = np.isfinite(gt["landmarks68"]).all(1)
    assert sorted(np.where(ok)[0]) == sorted(MESHMONK_IBUG) and str(gt["unit"]) == "mm"
    d = _landmark_to_mesh_mm(dirs[0], gt)
    assert np.nanmax(d) < 1.0                                        # reference points on the real scan
    ds, on_face = surface_distance_mm(gt["landmarks68"][ok], gt)
    assert np.allclose(ds, d[ok], atol=1e-4) and on_face.all()
    assert np.isnan(jaw_contour_error_mm(gt["landmarks68"][ok], gt)).all()
    # The scan is the upstream file, byte for byte.
    from pipeline.data.sources import MESHMONK_DIR

    assert (dirs[0] / "scan.obj").read_bytes() == (MESHMONK_DIR / "DemoFace_10K.obj").read_bytes()


def test_surrey_absent_is_clear(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        load_surrey(tmp_path)
    assert not surrey_available(tmp_path)
    monkeypatch.setenv("SCAN3DMM_SURREY", str(tmp_path))      # the override is read at call time
    assert not surrey_available() and not set_available("surrey_painted")
    with pytest.raises(FileNotFoundError, match="Surrey Face Model not found"):
        load_surrey()


@needs_surrey
def test_blendshape_archive_errors_name_the_file(tmp_path):
    from pipeline.data.surrey import BLENDSHAPE_FILE, SURREY_DIR, read_blendshapes

    data = (SURREY_DIR / BLENDSHAPE_FILE).read_bytes()
    bad = tmp_path / "cut.bin"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.bin"):
        read_blendshapes(bad, 3448)
    with pytest.raises(ValueError, match="expected 3000x1"):
        read_blendshapes(SURREY_DIR / BLENDSHAPE_FILE, 1000)
