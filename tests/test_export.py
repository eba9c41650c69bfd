"""Export stage: deformation transfer on the base head, the GLB writer, and the Khronos validator
on every GLB a real demo build writes (heads, models, rigs)."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.face.base_model import load_base
from pipeline.export.transfer import DeformationTransfer, deformation_gradients, inverted_triangles

SHAPES = ["jawOpen", "mouthClose", "eyeBlink_L", "browInnerUp_R", "mouthSmile_L"]


@pytest.fixture(scope="module")
def base_shapes():
    b = load_base()
    names = list(b.expression_names)
    idx = [names.index(n) for n in SHAPES]
    V = b.vertices.astype(float)
    return b, V, V[None] + b.expression[idx]


def test_transfer_onto_the_base_head_reproduces_ict_exactly(base_shapes):
    b, V, S = base_shapes
    dt = DeformationTransfer().fit(V, V, b.faces, S)
    D = dt.transfer_shapes(S, SHAPES)
    # mouthClose is carried as DT(jawOpen + mouthClose) - DT(jawOpen): on the base it is ICT's delta
    err = np.abs(D - (S - V)).max()
    assert err < 1e-5, err
    assert len(dt.fixed_) > 500 and dt.A_.shape == (3 * len(b.faces), len(V) + len(b.faces))


def test_transfer_onto_a_scaled_head_scales_the_expressions(base_shapes):
    """S&P's gradients are scale-invariant: onto 1.1 x the base (shifted) the transferred shape is
    1.1 x ICT's shape; the naive transfer (ICT's deltas added) is 10 % short."""
    b, V, S = base_shapes
    T = 1.1 * V + np.array([3.0, -2.0, 1.0])
    dt = DeformationTransfer(contact_weights=()).fit(V, T, b.faces, S)
    i = SHAPES.index("eyeBlink_L")
    X = dt.transfer(S[i])
    expected = 1.1 * S[i] + np.array([3.0, -2.0, 1.0])
    assert np.abs(X - expected).max() < 1e-4
    naive = T + (S[i] - V)
    assert np.abs(naive - expected).max() > 0.5
    Q = deformation_gradients(V, S[i], b.faces, dt.source_inv_)
    assert inverted_triangles(T, X, b.faces, Q) == 0


def test_hole_gaps_read_open_and_closed_eyes(base_shapes):
    b, V, S = base_shapes
    dt = DeformationTransfer().fit(V, V, b.faces, S)
    mouth, left, right = dt.gaps(V)
    assert 8.0 < left < 12.0 and 8.0 < right < 12.0 and mouth < 2.0     # ICT's neutral: eyes open
    blink = dt.gaps(S[SHAPES.index("eyeBlink_L")])
    assert blink[1] < 1.2 and blink[2] == pytest.approx(right, abs=0.05)  # only the left eye closes


@pytest.fixture(scope="module")
def prior_head(base_shapes):
    b, V, S = base_shapes
    from pipeline.data.sources import DEV_SEED

    return b.shape(np.random.default_rng(DEV_SEED).standard_normal(b.identity.shape[0]))


def test_flip_repair_leaves_no_inverted_triangle_and_the_shape_stays_local(base_shapes, prior_head):
    """jawOpen onto a prior head: the plain solve turns sliver triangles inside the lips over
    (6 measured), ``untangle`` leaves none; vertices ICT's jawOpen does not move stay put."""
    b, V, S = base_shapes
    i = SHAPES.index("jawOpen")
    dt = DeformationTransfer().fit(V, prior_head, b.faces, S)
    X = dt.transfer(S[i])
    Q = deformation_gradients(V, S[i], b.faces, dt.source_inv_)
    assert dt.last_["inverted_before"] >= 2 and dt.last_["untangle_passes"] >= 1   # the plain solve's count
    assert inverted_triangles(prior_head, X, b.faces, Q) == 0
    held = ~dt.support(S[i])    # beyond two rings of what ICT's jawOpen moves
    assert held.sum() > 100 and np.abs(X - prior_head)[held].max() == 0.0


def test_injectivity_step_alone_turns_every_triangle_back_and_stays_near_the_flips(base_shapes, prior_head):
    """Without the flip repair's passes, jawOpen onto a prior head leaves inverted triangles;
    ``inject`` (the constrained projection on their one-ring patches) leaves none and moves
    nothing farther than its largest patch (inject_max_rings) from them."""
    b, V, S = base_shapes
    i = SHAPES.index("jawOpen")
    dt = DeformationTransfer(untangle_iterations=0, inject_rings=0).fit(V, prior_head, b.faces, S)
    X = dt.transfer(S[i])
    Q = deformation_gradients(V, S[i], b.faces, dt.source_inv_)
    bad = dt.flipped(X, Q)
    assert len(bad) >= 2
    dt.inject_rings = 1
    Y, fixed, rings = dt.inject(X, Q)
    assert inverted_triangles(prior_head, Y, b.faces, Q) == 0 and fixed == len(bad) and 1 <= rings <= 4
    near = np.zeros(len(V), bool)
    near[b.faces[bad].ravel()] = True
    for _ in range(rings):
        near |= (dt.adjacency_ @ near.astype(float)) > 0
    moved = np.linalg.norm(Y - X, axis=1)
    assert moved[~near].max() == 0.0 and 0.0 < moved.max() < 2.0


def test_lip_contact_closes_the_mouth_where_icts_own_does_not(base_shapes):
    """ICT's jawOpen + mouthClose leaves 1.9 mm between the lips (its neutral lips are open); with
    the lip contact the transferred closed mouth leaves <= 0.5 mm and no triangle turns over."""
    b, V, S = base_shapes
    jaw, close = S[SHAPES.index("jawOpen")], S[SHAPES.index("mouthClose")]
    combo = jaw + close - V
    dt = DeformationTransfer(lip_contact_mm=0.5).fit(V, V, b.faces, S)
    assert dt.gaps(combo)[0] > 1.5
    X = dt.transfer(combo, reference=jaw)
    assert dt.gaps(X)[0] <= 0.5 and 0 in dt.last_["holes"] and dt.last_["weight"] > 0
    Q = deformation_gradients(V, combo, b.faces, dt.source_inv_)
    assert inverted_triangles(V, X, b.faces, Q) == 0


def test_lid_contact_closes_the_blink_where_icts_own_does_not(base_shapes):
    """ICT's eyeBlink_L leaves 0.85 mm of visible opening; with the lid contact correction the
    transferred blink leaves <= 0.5 mm (the lid travel is lengthened)."""
    b, V, S = base_shapes
    i = SHAPES.index("eyeBlink_L")
    dt = DeformationTransfer(lid_contact_mm=0.5, contact_weights=()).fit(V, V, b.faces, S)
    assert dt.gaps(S[i])[1] > 0.6
    X = dt.transfer(S[i])
    assert dt.gaps(X)[1] <= 0.5 and dt.last_["travel"] > 1.0


def test_glb_round_trip_with_sparse_targets(tmp_path):
    from pipeline.export.gltf import Material, MeshNode, Primitive, read_glb, write_glb

    V = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], float)
    F = np.array([[0, 1, 2], [1, 3, 2]])
    T = np.zeros((2, 4, 3))
    T[0, 3, 2] = 2.0     # one vertex moves: sparse accessor
    T[1] = 1.0           # all move: dense
    path = write_glb(tmp_path / "q.glb", [MeshNode("quad", [Primitive(V, F, 0, targets=T)], ["a", "b"],
                                                   [{"name": "a"}, {"name": "b"}])], [Material("m")])
    g = read_glb(path)["quad"]
    assert g["target_names"] == ["a", "b"]
    p = g["primitives"][0]
    np.testing.assert_allclose(p["positions"] * 1000, V, atol=1e-4)
    np.testing.assert_allclose(p["targets"] * 1000, T, atol=1e-4)
    assert p["target_normals"].shape == (2, 4, 3)


def test_validator_error_names_the_file(tmp_path):
    from pipeline.rig.validate import node_available, require_valid

    if not node_available():
        pytest.skip("node is not installed")
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"glTF" + b"\x02\x00\x00\x00" + b"\x00" * 8)
    with pytest.raises(ValueError, match=r"broken\.glb: glTF validator: [1-9]\d* errors"):
        require_valid(bad)


@pytest.mark.slow
def test_every_glb_of_the_demo_build_validates(demo_build):
    """Khronos validator: 0 errors and 0 warnings on every GLB the build writes (each kind present),
    the records carry the summary, and the GLBs follow pipeline/export/README.md."""
    from pipeline.core.io import read_json
    from pipeline.export.gltf import read_glb
    from pipeline.rig.validate import node_available, validate_gltf

    if not node_available():
        pytest.skip("node is not installed")
    glbs = sorted(demo_build.rglob("*.glb"))
    kinds = {"head": [p for p in glbs if p.name == "head.glb"], "model": [p for p in glbs if p.name == "model.glb"]}
    kinds["rig"] = [p for p in glbs if p not in kinds["head"] + kinds["model"]]
    assert len(kinds["head"]) == 6 and len(kinds["model"]) == 2 and kinds["rig"], {k: len(v) for k, v in kinds.items()}
    for rep in validate_gltf(*glbs):
        assert rep["issues"]["numErrors"] == 0 and rep["issues"]["numWarnings"] == 0, (rep["file"],
                                                                                       rep["issues"]["messages"][:3])
    # head GLB: every part carries the same 53 ARKit-named expression targets
    head = read_glb(kinds["head"][0])
    assert set(head) == {"head", "eyeballs", "teeth", "gums_tongue", "mouth_socket", "eye_sockets"}
    names = head["head"]["target_names"]
    assert len(names) == 53 and {"eyeBlink_L", "jawOpen", "mouthClose"} <= set(names)
    assert all(m["target_names"] == names for m in head.values())
    assert head["head"]["extras"]["targets"][0]["kind"] == "expression"
    st = read_json(kinds["head"][0].parent / "status.json")
    assert st["ok"] and st["metrics"]["validator"]["numErrors"] == 0 and st["metrics"]["morph_targets"] == 53
    jaw = head["teeth"]["primitives"][0]["targets"][names.index("jawOpen")]
    assert np.abs(jaw).max() > 0.005          # the lower teeth open with the jaw (metres)
    # model GLB: eigenvector targets, then measurement sliders with their unit and error
    for mg in kinds["model"]:
        m = read_glb(mg)["head"]
        kinds_ = [t["kind"] for t in m["extras"]["targets"]]
        rec = read_json(demo_build / "model" / mg.parent.name / "export" / "status.json")
        bind = read_json(demo_build / "measure" / mg.parent.name / "status.json")
        if not bind["ok"]:   # a group too small to bind: the GLB has its eigenvectors and says why
            assert kinds_[0] == "eigenvector" and bind["reason"] in rec["metrics"]["sliders_missing"]
            continue
        assert kinds_[0] == "eigenvector" and "measurement" in kinds_
        sl = [t for t in m["extras"]["targets"] if t["kind"] == "measurement"]
        assert all(t["unit"] in ("mm", "deg", "%") and "@" in t["name"] and t["std"] > 0 for t in sl)
        assert m["extras"]["measurement_modes"][0] == "local"
        defs = read_json(mg.with_name("model.measurements.json"))
        assert any(d["selected"] for d in defs["measurements"])
        assert rec["metrics"]["validator"]["numWarnings"] == 0 and rec["metrics"]["slider_error"]
        err = next(iter(rec["metrics"]["slider_error"].values()))
        assert {"pm1", "pm2", "steps"} <= set(err) and err["pm1"]["measure_error"] <= err["pm2"]["measure_error"] + 1e-3
        local = [e for k, e in rec["metrics"]["slider_error"].items() if k.endswith("@local")]
        assert local and all(e["exact"] == "blend" for e in local)
        # the linear slider departs from the blended head more at 2 std than at 1 (a linearisation
        # error grows with the step), and some slider moves the head at all
        assert all(np.isfinite(e["pm2"]["exact_max_mm"]) and e["pm1"]["exact_max_mm"] <= e["pm2"]["exact_max_mm"] + 1e-3
                   for e in local), [(e["pm1"]["exact_max_mm"], e["pm2"]["exact_max_mm"]) for e in local]
        assert max(e["pm2"]["exact_max_mm"] for e in local) > 0.05
        # no dead slider: every exported one moves some vertex by DEAD_SLIDER_MM at 1 std, and the
        # ones the export skipped (named in the record with the reason) are not in the GLB
        from pipeline.export.model_glb import DEAD_SLIDER_MM

        skipped = rec["metrics"].get("sliders_skipped", {})
        assert not set(skipped) & {t["name"] for t in sl}
        assert all("not exported" in why for why in skipped.values()), skipped
        targets = m["primitives"][0]["targets"]
        for k, t in enumerate(m["extras"]["targets"]):
            if t["kind"] == "measurement":
                moved_mm = np.linalg.norm(np.asarray(targets[k], float), axis=1).max() * 1000.0 * t["std"]
                assert moved_mm >= DEAD_SLIDER_MM, (t["name"], moved_mm)
