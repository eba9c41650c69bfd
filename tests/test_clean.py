"""Cleaning: every injected defect class removed, the face kept, units detected, bad input."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from pipeline.clean import count_defects, detect_unit
from pipeline.clean.cli import clean_one
from pipeline.clean.repair import CleanParams
from pipeline.face.base_model import load_base
from pipeline.core.io import MeshError, load_mesh
from pipeline.core.status import read_status

DEFECT_CLASSES = ["duplicate_vertices", "degenerate_faces", "duplicate_faces", "non_manifold_edges",
                  "non_manifold_vertices", "unreferenced_vertices", "floating_components", "small_holes",
                  "inconsistent_normals"]


@pytest.fixture(scope="module")
def cleaned(demo_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    res = {}
    for sid in ("s000", "s001", "s002"):
        st = clean_one(str(demo_dir / "scans" / sid / "status.json"), str(out / sid), CleanParams())
        res[sid] = (st, out / sid)
    return res


def test_injected_defects_found_and_removed(cleaned, demo_dir):
    for sid, (st, folder) in cleaned.items():
        assert st.ok, st.reason
        injected = read_status(demo_dir / "scans" / sid / "status.json").metrics["injected"]
        before, after = st.metrics["qa_before"], st.metrics["qa_after"]
        # Each injected class is detected (at least as many as injected, Poisson adds its own)...
        assert before["floating_components"] >= injected["floating_components"]
        assert before["non_manifold_edges"] >= 0.8 * injected["non_manifold_edges"]
        assert before["degenerate_faces"] >= injected["degenerate_faces"]
        assert before["duplicate_vertices"] > 0 and before["small_holes"] > 0
        # ... and none is left.
        for k in DEFECT_CLASSES:
            assert after[k] == 0, (sid, k, after[k])
        # Holes may cut off a real piece (an ear behind an occlusion): no junk-sized ones remain.
        assert after["components"] <= 3
        # The written file agrees with the record.
        m = load_mesh(folder / st.outputs["mesh"])
        q = count_defects(m.vertices, m.faces, max_hole_mm=60.0)
        assert q["non_manifold_edges"] == 0 and q["degenerate_faces"] == 0 and q["floating_components"] == 0


def test_cleaning_keeps_the_face_and_colour(cleaned, demo_dir):
    base = load_base()
    face = np.where(base.vertex_group == 0)[0]
    for sid, (st, folder) in cleaned.items():
        gt = dict(np.load(demo_dir / "ground_truth" / sid / "ground_truth.npz"))
        m = load_mesh(folder / st.outputs["mesh"])
        assert m.visual.kind == "vertex"  # colours survived
        # Cleaned scan is in mm: GT (scan units) * to_mm must lie on it.
        gt_mm = gt["vertices"][face] * st.metrics["to_mm"]
        _, d, _ = trimesh.proximity.closest_point(m, gt_mm[::4])
        assert np.median(d) < 0.6 and np.percentile(d, 80) < 1.0
        assert st.metrics["to_mm"] == pytest.approx(float(gt["to_mm"]))
        # The neck opening stays open: a boundary loop longer than 400 mm remains.
        assert st.metrics["qa_after"]["largest_boundary_mm"] > 400


@pytest.mark.parametrize("unit,scale", [("mm", 1.0), ("cm", 0.1), ("dm", 0.01), ("m", 0.001)])
def test_unit_detection(unit, scale):
    rng = np.random.default_rng(1)
    base = load_base()
    for k in range(3):  # different identities and rotations
        from pipeline.data.synth import random_rotation

        V = base.shape(rng.normal(size=20)) @ random_rotation(rng).T * scale + rng.normal(size=3)
        u, to_mm, _ = detect_unit(V, base.faces)
        assert u == unit and to_mm == pytest.approx(1 / scale)


def test_unit_detection_ignores_far_junk():
    base = load_base()
    V = np.r_[base.vertices * 0.1, [[5000.0, 0, 0], [5000.1, 0, 0], [5000.0, 0.1, 0]]]
    F = np.r_[base.faces, [[len(base.vertices), len(base.vertices) + 1, len(base.vertices) + 2]]]
    assert detect_unit(V, F)[0] == "cm"


def _bad_inputs(tmp_path):
    empty = tmp_path / "empty.obj"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)))
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(500, 3))).export(cloud)
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    return {"empty": (empty, "empty file"), "garbage": (garbage, "cannot be read"),
            "cloud": (cloud, "no faces"), "nan": (nan, "NaN")}


def test_bad_inputs_give_clear_errors(tmp_path):
    for name, (path, words) in _bad_inputs(tmp_path).items():
        with pytest.raises(MeshError) as exc:
            load_mesh(path)
        assert str(path) in str(exc.value) and words in str(exc.value), (name, str(exc.value))


def test_cli_bad_input_one_line_error_and_others_still_build(tmp_path, demo_dir):
    bad = _bad_inputs(tmp_path)
    r = subprocess.run([sys.executable, "-m", "pipeline", "clean", str(bad["garbage"][0]), "--out",
                        str(tmp_path / "o1"), "-q"], capture_output=True, text=True)
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("scan3dmm clean: error:") and "garbage.ply" in last
    # Several inputs, one bad: the bad one is recorded, the good one is cleaned.
    good = demo_dir / "scans" / "s001" / "status.json"
    r = subprocess.run([sys.executable, "-m", "pipeline", "clean", str(bad["nan"][0]), str(good), "--out",
                        str(tmp_path / "multi"), "--record-failure", "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    st_bad = json.loads((tmp_path / "multi" / "nan" / "status.json").read_text())
    st_good = json.loads((tmp_path / "multi" / "s001" / "status.json").read_text())
    assert not st_bad["ok"] and "nan.obj" in st_bad["reason"] and "NaN" in st_bad["reason"]
    assert st_good["ok"] and (tmp_path / "multi" / "s001" / st_good["outputs"]["mesh"]).is_file()


def test_textured_scan_keeps_texture(tmp_path):
    from PIL import Image

    from pipeline.core.io import save_mesh

    b = load_base()
    pairs = np.stack([b.faces.ravel(), b.faces_uv.ravel()], 1)
    u, inv = np.unique(pairs, axis=0, return_inverse=True)
    img = Image.fromarray((np.random.default_rng(0).random((32, 32, 3)) * 255).astype(np.uint8))
    m = trimesh.Trimesh(b.vertices[u[:, 0]] * 0.001, inv.reshape(-1, 3),
                        visual=trimesh.visual.TextureVisuals(uv=b.uv[u[:, 1]], image=img), process=False)
    save_mesh(m, tmp_path / "in" / "head.obj")
    st = clean_one(str(tmp_path / "in" / "head.obj"), str(tmp_path / "out"), CleanParams())
    assert st.ok and st.metrics["unit"] == "m" and st.metrics["has_texture"]
    out = load_mesh(tmp_path / "out" / st.outputs["mesh"])
    assert out.visual.kind == "texture" and out.visual.uv is not None
    assert np.ptp(out.vertices, axis=0).max() > 200  # now in mm
    # the texture is carried: the MTL beside clean.obj names an image that is there, and the
    # colours are the input's (same UV layout, same image)
    mtl = (tmp_path / "out" / "clean.mtl").read_text()
    tex = mtl.split("map_Kd", 1)[1].strip()
    assert (tmp_path / "out" / tex).is_file() and st.metrics["colour"] == "texture"
    from pipeline.core.colour import texture_image

    np.testing.assert_array_equal(texture_image(out), np.asarray(img))


def test_dense_scan_cleans_like_its_normal_size(cleaned, demo_dir, tmp_path):
    """A demo scan densified to 0.3M vertices (10x the demo's; edges ~0.3 mm) above a working-copy
    threshold of 150k (500k by default: the same code, half the cost of a 0.6M probe) (conforming
    midpoint subdivision + sensor noise, ``scripts/bench_scale.py``: its junk, holes, fins and
    duplicate vertices keep their size in mm) is decimated first and repaired at the working
    resolution (``clean.large``): the repaired working copy has the normal-size scan's quality
    (every defect class 0, no more components or open holes than the normal-size clean keeps),
    ``qa_before`` counts the raw scan at full resolution, and the full-resolution ``clean.ply``
    the texture bake reads is kept: merged, no bad faces, no floating components."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("bench_scale", Path(__file__).parents[1] / "scripts" / "bench_scale.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    st0, _ = cleaned["s000"]
    raw = load_mesh(demo_dir / "scans" / "s000" / "scan.obj")
    V = np.asarray(raw.vertices) * st0.metrics["to_mm"]
    V, F, C = bench.densify(V, raw.faces, np.asarray(raw.visual.vertex_colors), 300_000, 0.05,
                            np.random.default_rng(3))
    big = tmp_path / "big.ply"
    trimesh.Trimesh(V, F, vertex_colors=C, process=False).export(big)
    st = clean_one(str(big), str(tmp_path / "out"), CleanParams(), working_max_vertices=150_000)
    assert st.ok, st.reason
    normal, after, before = st0.metrics["qa_after"], st.metrics["qa_after"], st.metrics["qa_before"]
    assert st.metrics["n_vertices_raw"] >= 300_000 and st.metrics["unit"] == "mm"
    # the densified scan had the defects to remove, counted at full resolution...
    assert before["floating_components"] >= st0.metrics["qa_before"]["floating_components"] - 1
    assert before["small_holes"] > 0 and before["duplicate_vertices"] > 0 and before["non_manifold_edges"] > 0
    assert before["unreferenced_vertices"] == st0.metrics["qa_before"]["unreferenced_vertices"]
    # ... and the repaired working copy has none left: the same quality as at normal size
    assert st.metrics["qa_after_mesh"] == st.outputs["working"] == "working.ply"
    for k in DEFECT_CLASSES:
        assert after[k] == 0, (k, after[k])
    assert after["components"] <= normal["components"]
    assert after["holes"] <= normal["holes"]
    # the neck opening's length along the edges: the copy's sampling is the normal scan's
    assert after["largest_boundary_mm"] == pytest.approx(normal["largest_boundary_mm"], rel=0.1)
    wc = st.metrics["working_copy"]
    assert 120_000 <= wc["n_vertices"] <= 151_000
    work = load_mesh(tmp_path / "out" / "working.ply")
    assert len(work.vertices) == wc["n_vertices"] and work.visual.kind == "vertex"
    q = count_defects(work.vertices, work.faces, max_hole_mm=60.0)
    for k in DEFECT_CLASSES:
        assert q[k] == 0, (k, q[k])
    assert q["components"] == after["components"] and q["holes"] == after["holes"]
    # the full resolution is kept for the texture bake: merged, no bad faces, no junk
    full = st.metrics["full_resolution"]
    assert st.metrics["n_vertices"] == full["n_vertices"] == wc["n_vertices_full"] > 0.95 * st.metrics["n_vertices_raw"]
    mesh = load_mesh(tmp_path / "out" / st.outputs["mesh"])
    assert len(mesh.vertices) == full["n_vertices"] and mesh.visual.kind == "vertex"
    qf = count_defects(mesh.vertices, mesh.faces, max_hole_mm=60.0)
    for k in ("duplicate_vertices", "degenerate_faces", "duplicate_faces", "unreferenced_vertices",
              "floating_components"):
        assert qf[k] == 0, (k, qf[k])
    assert qf["components"] == after["components"]


def test_large_scan_gets_a_working_copy_and_the_texture_bakes_full_resolution(cleaned, demo_dir, tmp_path):
    """Above the working-copy threshold (30k here, 500k by default) ``clean`` writes a decimated,
    manifold ``working.ply`` with the clean mesh's components and holes; the landmark stage
    reads it; the texture stage, given a wrap of the landmark stage's aligned working copy,
    bakes from the full-resolution clean mesh moved by the same similarity (the same image as a
    bake from that mesh directly, not the one from the working copy). Below the threshold there
    is no working copy and the landmark stage reads the clean mesh."""
    import argparse

    from PIL import Image

    from pipeline.core.io import save_mesh, write_json
    from pipeline.core.status import run_stage
    from pipeline.data.synth import random_rotation
    from pipeline.landmarks.cli import load_clean_input
    from pipeline.wrap.cli_texture_stabilize import cmd_texture
    from pipeline.wrap.texture import bake_texture

    scan = str(demo_dir / "scans" / "s000" / "status.json")
    small, folder = cleaned["s000"]
    assert small.ok and "working" not in small.outputs and "working_copy" not in small.metrics
    mesh, _, _ = load_clean_input(folder / "status.json", tmp_path / "x")
    assert len(mesh.vertices) == small.metrics["n_vertices"]

    st = clean_one(scan, str(tmp_path / "clean"), CleanParams(), working_max_vertices=30_000)
    assert st.ok and st.outputs["working"] == "working.ply"
    wc = st.metrics["working_copy"]
    # the full resolution: merged and without bad faces and junk, not repaired further (the
    # copy is): the normal clean's vertices plus the few its non-manifold cuts dropped
    assert wc["n_vertices_full"] == st.metrics["n_vertices"]
    assert small.metrics["n_vertices"] <= st.metrics["n_vertices"] <= 1.01 * small.metrics["n_vertices"]
    assert st.metrics["qa_before"] == small.metrics["qa_before"]     # the raw scan counted the same way
    assert 25_000 <= wc["n_vertices"] <= 31_000
    work = load_mesh(tmp_path / "clean" / "working.ply")
    assert len(work.vertices) == wc["n_vertices"] and work.visual.kind == "vertex"
    q = count_defects(work.vertices, work.faces, max_hole_mm=60.0)
    for k in ("non_manifold_edges", "non_manifold_vertices", "duplicate_faces", "degenerate_faces",
              "floating_components", "inconsistent_normals"):
        assert q[k] == 0, (k, q[k])
    assert q["components"] == small.metrics["qa_after"]["components"]
    # no hole the normal clean closed is open; at 4x coarser than the scan a hole near the 60 mm
    # limit can measure below it and be closed (measured: 4 holes against 5)
    assert 0 < q["holes"] <= small.metrics["qa_after"]["holes"]
    assert q["holes"] == st.metrics["qa_after"]["holes"]
    # the neck opening: its length along the edges shrinks with the sampling (the noise zigzag
    # is coarser; 757 vs 835 mm measured at 4x fewer vertices)
    assert q["largest_boundary_mm"] == pytest.approx(small.metrics["qa_after"]["largest_boundary_mm"], rel=0.2)
    # the landmark stage reads the working copy
    mesh, M_rc, src = load_clean_input(tmp_path / "clean" / "status.json", tmp_path / "x")
    assert len(mesh.vertices) == wc["n_vertices"]

    # a landmark stage folder and a wrap record as those stages write them, with a known
    # similarity (clean -> base frame) and the ground-truth base head as the wrap
    rng = np.random.default_rng(0)
    M = np.eye(4)
    M[:3, :3] = 0.9 * random_rotation(rng)
    M[:3, 3] = [5.0, -3.0, 12.0]
    lm_dir, wrap_dir = tmp_path / "landmarks", tmp_path / "wrap"
    aligned = work.copy()
    aligned.apply_transform(M)
    save_mesh(aligned, lm_dir / "aligned.ply")
    write_json(lm_dir / "landmarks.json", {"source": src, "raw_to_clean": M_rc, "raw_to_base": M @ M_rc})
    gt = dict(np.load(demo_dir / "ground_truth" / "s000" / "ground_truth.npz"))
    wrapped = (gt["vertices"] * st.metrics["to_mm"]) @ M[:3, :3].T + M[:3, 3]
    base = load_base()

    def fake_wrap(w):
        save_mesh(trimesh.Trimesh(wrapped, base.faces, process=False), wrap_dir / "wrapped.obj")
        w.outputs["mesh"] = "wrapped.obj"
        w.metrics["scan_mesh"] = str(lm_dir / "aligned.ply")

    assert run_stage("wrap", "s000", wrap_dir, fake_wrap).ok
    args = argparse.Namespace(wrap=str(wrap_dir), out=str(tmp_path / "texture"), id="s000", scan=None, size=256,
                              max_distance_mm=3.0, record_failure=False)
    assert cmd_texture(args) == 0
    tex = read_status(tmp_path / "texture")
    assert tex.ok and tex.metrics["scan_coverage"] > 0.8
    baked = np.asarray(Image.open(tmp_path / "texture" / tex.outputs["texture"]).convert("RGB"))
    full = load_mesh(tmp_path / "clean" / "clean.ply")
    full.apply_transform(M)
    want, _ = bake_texture(wrapped, base.faces, base.uv, base.faces_uv, full, size=256)
    from_copy, _ = bake_texture(wrapped, base.faces, base.uv, base.faces_uv, aligned, size=256)
    assert np.abs(baked.astype(int) - want).max() <= 1          # the full-resolution bake
    assert np.abs(baked.astype(int) - from_copy).mean() > 0.5   # not the working copy's


def test_array_repair_steps_on_a_sphere():
    """The numpy repair steps (``clean.steps``) on a known case: a 100 mm icosphere with a patch of
    1032 faces flipped, a small hole (~50 mm around) and a large opening, an exact and a 5e-5 mm
    duplicate of a vertex's position, a duplicate face, a fin (three faces on one edge) and a
    floating triangle: each step removes exactly its defect, orientation and hole filling leave
    nothing to count."""
    from pipeline.clean import steps as S
    from pipeline.clean.repair import _mostly_inward, edge_topology

    m = trimesh.creation.icosphere(4, radius=100.0)
    V, F = m.vertices.copy(), m.faces.copy()
    c = V[F].mean(1)
    flip = c[:, 0] > 60
    F[flip] = F[flip][:, [0, 2, 1]]
    F = F[~((c[:, 2] > 99.75) | (c[:, 2] < -80))]
    n = len(V)
    # two copies of vertex F[0, 0] (exact, and 5e-5 mm off) used by copies of faces 0 and 1
    V = np.vstack([V, V[F[0, 0]], V[F[1, 0]] + [5e-5, 0, 0], [[0, 0, 300.0], [1, 0, 300], [0, 1, 300]],
                   V[F[2, :2]].mean(0) + [0, 0, 5.0]])
    fin = [F[2, 0], F[2, 1], n + 5]
    F = np.vstack([F, [n, F[0, 1], F[0, 2]], [n + 1, F[1, 1], F[1, 2]], F[3], [n + 2, n + 3, n + 4], fin])
    a = S.ScanArrays(V, F)
    assert S.merge_vertices(a, 1e-4) == 2
    assert a.found["duplicate_vertices"] == 1      # the exact copy; the 5e-5 mm one only by tolerance
    assert S.remove_bad_faces(a) == {"repeated_vertex": 0, "zero_area": 0, "duplicate": 3}
    assert S.remove_non_manifold(a)[0] == 3       # the fin and the two faces it shares the edge with
    _assert_topology_is_fresh(a)                  # kept up to date (faces removed), not re-sorted
    a.drop_unreferenced()
    _assert_topology_is_fresh(a)                  # vertices renumbered
    assert S.remove_small_components(a, 0.1) == 1
    assert a.drop_unreferenced() == 3             # the floating triangle's
    _assert_topology_is_fresh(a)
    topo = edge_topology(a.F, len(a.V))
    assert topo["inconsistent_normals"] > 0
    assert S.orient_coherently(a) == 1032   # the smaller class flipped back
    _assert_topology_is_fresh(a)                  # faces flipped
    assert a.topology()["inconsistent_normals"] == 0
    assert S.close_small_holes(a, 60.0) == 2   # the small hole and the fin's, not the opening
    _assert_topology_is_fresh(a)                  # faces added (new edges inserted)
    q = count_defects(a.V, a.F, max_hole_mm=60.0)
    for k in DEFECT_CLASSES:
        if k != "small_holes":
            assert q[k] == 0, (k, q[k])
    assert q["holes"] == 1 and q["components"] == 1 and not _mostly_inward(a.V, a.F)


def _assert_topology_is_fresh(a):
    """The topology ``ScanArrays`` keeps up to date equals a fresh ``edge_topology`` of its faces:
    the same counts and masks, and per half-edge the same edge (vertex pair) and face count."""
    from pipeline.clean.repair import edge_topology

    kept, fresh = a.topology(), edge_topology(a.F, len(a.V))
    for k in ("non_manifold_edges", "non_manifold_vertices", "inconsistent_normals"):
        assert kept[k] == fresh[k], k
    for k in ("conflict_faces", "deg_v", "nm_vertex"):
        np.testing.assert_array_equal(kept[k], fresh[k], err_msg=k)
    np.testing.assert_array_equal(kept["ue"][kept["inv"]], fresh["ue"][fresh["inv"]])
    np.testing.assert_array_equal(kept["count"][kept["inv"]], fresh["count"][fresh["inv"]])


@pytest.mark.parametrize("policy", ["fail", "largest"])
def test_two_heads_above_the_working_threshold(tmp_path, policy):
    """The several-heads policy holds on the decimate-first path (``clean.large``): a file with two
    ICT heads 300 mm apart (the second at 0.8x) above a 20k working-copy threshold fails naming the
    file by default; with ``largest`` both the full-resolution mesh and the working copy keep the
    full-size head and the record warns."""
    base = load_base()
    V = base.vertices.astype(float)
    c = V.mean(0)
    V2 = (V - c) * 0.8 + c + [300.0, 0, 0]
    path = tmp_path / "two heads.ply"
    trimesh.Trimesh(np.r_[V, V2], np.r_[base.faces, base.faces + len(V)], process=False).export(path)
    st = clean_one(str(path), str(tmp_path / "out"), CleanParams(multiple_heads=policy), record_failure=True,
                   working_max_vertices=20_000)
    if policy == "fail":
        assert not st.ok and "two heads.ply" in st.reason and "2 head-sized surfaces" in st.reason
        return
    assert st.ok, st.reason
    assert "working_copy" in st.metrics and any("kept the largest, dropped 1" in w for w in st.metrics["warnings"])
    assert st.metrics["full_resolution"]["n_vertices"] == st.metrics["n_vertices"] <= len(V)
    for name in (st.outputs["mesh"], st.outputs["working"]):
        mesh = load_mesh(tmp_path / "out" / name)
        assert np.ptp(mesh.vertices[:, 0]) == pytest.approx(np.ptp(V[:, 0]), rel=0.02), name
        assert abs(mesh.vertices[:, 0].mean() - V[:, 0].mean()) < 20, name


def test_decimation_in_slabs_joins_the_cuts(cleaned, monkeypatch):
    """The working copy's decimation in slabs (``working._decimate_slabs``, used above 2.5 M faces;
    forced here at 60k faces on a normal-size clean scan of ~120k vertices, 4 slabs, to 20k): the slabs are joined again at
    their cuts (no boundary the single-pass decimation does not have), the vertex count is the
    target's, and the copy stays on the scan's surface."""
    from pipeline.clean import working
    from pipeline.geometry.closest import closest_points

    st, folder = cleaned["s000"]
    mesh = load_mesh(folder / st.outputs["mesh"])
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    one = working.decimate(V, F, 20_000)
    monkeypatch.setattr(working, "SLAB_FACES", 60_000)
    monkeypatch.setattr(working, "SLAB_PASS_FACTOR", 2)     # slabs to 40k, then one pass to 20k
    calls = []
    slabs = working._decimate_slabs
    monkeypatch.setattr(working, "_decimate_slabs", lambda *a: calls.append(len(a[1])) or slabs(*a))
    Vs, Fs, _ = working.decimate(V, F, 20_000)
    assert calls == [len(F)] and 18_000 <= len(Vs) <= 21_000
    q1 = count_defects(one[0], one[1], max_hole_mm=60.0)
    qs = count_defects(Vs, Fs, max_hole_mm=60.0)
    # a cut left open would add boundary loops (at 6x fewer vertices a tiny hole can close: <=)
    assert 0 < qs["holes"] <= q1["holes"] and qs["components"] == q1["components"]
    assert qs["duplicate_vertices"] == 0 and qs["duplicate_faces"] == 0
    d = closest_points(Vs, V, F)[0]
    assert d.max() < 1.0 and d.mean() < 0.05, (d.max(), d.mean())


def test_triangle_soup_above_the_threshold_only_as_read_is_cleaned_at_full_resolution(cleaned, demo_dir, tmp_path):
    """An STL stores 3 vertices a face: a normal-size head can be above the working-copy threshold
    as read and far below it once its vertices are merged. It is cleaned like a normal-size scan
    (the whole repair on ``clean.ply``, no working copy), with the clean of the same head read as
    an indexed mesh: the same vertex and face counts and the same defects left."""
    small, _ = cleaned["s000"]
    src = load_mesh(next((demo_dir / "scans" / "s000").glob("scan.*")))
    V, F = np.asarray(src.vertices), np.asarray(src.faces)
    stl = tmp_path / "s000.stl"
    trimesh.Trimesh(V[F].reshape(-1, 3), np.arange(3 * len(F)).reshape(-1, 3), process=False).export(stl)
    n_soup = 3 * len(F)
    limit = (n_soup + len(V)) // 2            # below the soup's vertex count, above the head's
    assert len(V) < limit < n_soup
    st = clean_one(str(stl), str(tmp_path / "out"), CleanParams(), working_max_vertices=limit)
    assert st.ok, st.reason
    assert "working" not in st.outputs and "working_copy" not in st.metrics and "full_resolution" not in st.metrics
    assert st.metrics["n_vertices_raw"] == n_soup
    ref = st.metrics["qa_after"]
    assert all(v == 0 for k, v in ref.items() if k not in ("components", "holes", "largest_boundary_mm")), ref
    assert ref == small.metrics["qa_after"]
    assert st.metrics["n_vertices"] == small.metrics["n_vertices"] and st.metrics["n_faces"] == small.metrics["n_faces"]
