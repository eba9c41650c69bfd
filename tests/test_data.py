"""Demo data generator: ground truth lies on the scan, scans are raw, generation is deterministic."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import trimesh

from pipeline.face.base_model import load_base
from pipeline.core.io import load_mesh
from pipeline.geometry.closest import closest_points   # open3d BVH: 0.7 s CPU per scan (trimesh's closest_point ~10 s)
from pipeline.geometry.topology import components, vertex_adjacency


def _gt(demo_dir, sid):
    return dict(np.load(demo_dir / "ground_truth" / sid / "ground_truth.npz"))


def test_manifest_and_layout(demo_dir):
    df = pd.read_csv(demo_dir / "manifest.csv")
    assert list(df.columns) == ["scan_id", "file", "group", "sex", "split", "unit"]
    assert len(df) == 3 and set(df.group) <= {"female", "male"}
    for f in df.file:
        assert (demo_dir / f).is_file()


def test_ground_truth_lies_on_scan_surface_within_noise(demo_dir):
    base = load_base()
    face = np.where(base.vertex_group == 0)[0]
    for sid in ("s000", "s001", "s002"):
        gt = _gt(demo_dir, sid)
        scan = load_mesh(next((demo_dir / "scans" / sid).glob("scan.*")))
        to_mm = float(gt["to_mm"])
        # Largest component only (junk fragments are not part of the head); scipy components
        # on the vertex graph (trimesh's split cost 1.7 s CPU per scan).
        F = np.asarray(scan.faces)
        lab = components(vertex_adjacency(F, len(scan.vertices)))
        F_head = F[lab[F[:, 0]] == np.argmax(np.bincount(lab[F[:, 0]]))]
        d = closest_points(gt["vertices"][face], scan.vertices, F_head)[0]
        d_mm = d * to_mm
        sigma = float(gt["noise_sigma_mm"])
        # Holes (nostrils, occlusions) leave some vertices off the surface: judge the bulk.
        assert np.median(d_mm) < 2 * sigma + 0.3, (sid, np.median(d_mm), sigma)
        assert np.percentile(d_mm, 80) < 1.0, (sid, np.percentile(d_mm, 80))
        # The landmarks (inner face, never in a hole) are on the surface.
        dl = closest_points(gt["landmarks68"][17:], scan.vertices, F_head)[0]
        assert np.median(dl * to_mm) < 1.0


def test_scans_are_raw_and_posed(demo_dir):
    base = load_base()
    units = set()
    for sid in ("s000", "s001", "s002"):
        gt = _gt(demo_dir, sid)
        scan = load_mesh(next((demo_dir / "scans" / sid).glob("scan.*")))
        assert 50_000 <= len(scan.vertices) <= 300_000
        assert len(scan.vertices) != base.n_vertices  # not the base topology
        T = gt["scan_from_base"]
        s = np.cbrt(np.linalg.det(T[:3, :3]))
        assert s == pytest.approx(1.0 / float(gt["to_mm"]), rel=1e-9)
        R = T[:3, :3] / s
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        # GT head is the base shape of the recorded identity and jaw opening, posed by
        # scan_from_base: undo the pose and compare vertex by vertex (float64 round trip: 7e-14 mm measured).
        jaw = float(gt["jaw_open"])
        V = base.shape(gt["identity"], {"jawOpen": jaw} if jaw > 0 else {})
        back = (gt["vertices"] - T[:3, 3]) @ np.linalg.inv(T[:3, :3]).T
        assert np.abs(back - V).max() < 1e-12, (sid, np.abs(back - V).max())   # measured 7e-14
        # ... and the pose is a real one (not the identity): the scan frame differs from the base's.
        assert np.abs(gt["vertices"] * float(gt["to_mm"]) - V).max() > 10.0
        units.add(str(gt["unit"]))
    assert len(units) >= 2  # scanner units vary across the set


def test_generator_is_deterministic():
    from pipeline.data.synth import SynthConfig, make_scan

    cfg = SynthConfig(n_points=15_000, poisson_depth=6)
    a = make_scan(5, seed=3, cfg=cfg)
    b = make_scan(5, seed=3, cfg=cfg)
    c = make_scan(5, seed=4, cfg=cfg)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.ground_truth["identity"], b.ground_truth["identity"])
    assert not np.array_equal(a.ground_truth["identity"], c.ground_truth["identity"])


def test_open_mouth_fraction():
    from pipeline.data.synth import SynthConfig, make_scan

    cfg = SynthConfig(n_points=3_000, poisson_depth=5, junk=False)
    jaw = [make_scan(i, seed=0, cfg=cfg).ground_truth["jaw_open"] for i in range(12)]
    n_open = sum(j > 0 for j in jaw)
    assert 1 <= n_open <= 8  # about a third


def test_eyes_have_an_iris_facing_forward():
    """The demo eyeballs show pupil and iris on the gaze axis (+z), sclera elsewhere."""
    from pipeline.face.base_model import load_demo_extras
    from pipeline.data.synth import paint_eyes

    ex = load_demo_extras()
    V = ex["vertices"].astype(float)
    iris = np.array([90.0, 72.0, 54.0])
    col = paint_eyes(V, ex["part"], iris)
    for side in (V[:, 0] > 0, V[:, 0] <= 0):
        m = side & (ex["part"] == 0)
        front = np.flatnonzero(m)[np.argmax(V[m, 2])]          # the eyeball's front pole
        assert col[front].max() < 60                           # pupil
        assert (col[m] == iris).all(axis=1).sum() > 20          # an iris ring around it
        assert (col[m] == [235, 235, 230]).all(axis=1).mean() > 0.5  # mostly sclera


def test_scanner_visibility_hides_what_lies_behind_the_lids():
    from pipeline.data.synth import seen_from_front

    lid = trimesh.creation.box(extents=(10.0, 10.0, 1.0))        # a plate at z = 0
    pts = np.array([[0.0, 0.0, -3.0],      # straight behind it: hidden from all three heads
                    [30.0, 0.0, -3.0],     # beside it: seen
                    [0.0, 0.0, 3.0]])      # in front: seen
    assert seen_from_front(lid, pts).tolist() == [False, True, True]


def test_trim_far_from_data_keeps_what_submesh_keeps():
    """The generator's trim of invented Poisson surface gives the arrays trimesh's submesh gave
    (vertices in order, re-indexed faces, vertex colours): the demo scans stay bit-identical."""
    from scipy.spatial import cKDTree

    from pipeline.data.synth import _trim_far_from_data

    rng = np.random.default_rng(3)
    m = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    colours = rng.integers(0, 256, size=(len(m.vertices), 4), dtype=np.uint8)
    mesh = trimesh.Trimesh(m.vertices, m.faces, vertex_colors=colours, process=False)
    pts = mesh.vertices[mesh.vertices[:, 2] > -10.0] + rng.normal(scale=0.3, size=(1, 3))  # samples: upper part only
    got = _trim_far_from_data(mesh.copy(), pts, max_dist=2.5)
    d, _ = cKDTree(pts).query(mesh.vertices, k=1)
    keep_f = (d < 2.5)[mesh.faces].all(axis=1)
    want = mesh.copy().submesh([np.where(keep_f)[0]], append=True, repair=False)
    assert 0 < len(got.faces) < len(mesh.faces)
    np.testing.assert_array_equal(got.vertices, want.vertices)
    np.testing.assert_array_equal(got.faces, want.faces)
    np.testing.assert_array_equal(np.asarray(got.visual.vertex_colors), np.asarray(want.visual.vertex_colors))
