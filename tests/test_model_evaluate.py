"""Same-metric evaluation of every model (pipeline.model.evaluate) on ICT-sampled heads."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.face.base_model import load_base
from pipeline.model import evaluate as ev
from pipeline.geometry.rigid import align_to, apply, random_rigid
from pipeline.model.baselines import GlobalPCA, align_global
from pipeline.model.parts import PARTS_FILE, load_parts
from pipeline.model.pca import PartPCA, align_parts
from pipeline.model.selection import EigenvectorSelector
from pipeline.model.synth import sample_heads


@pytest.fixture(scope="module")
def setup():
    base = load_base()
    parts = load_parts(PARTS_FILE, base.n_vertices)
    heads = sample_heads(14, seed=21)
    return base, parts, heads[:10], heads[10:]


def test_batched_rigid_fit_matches_trimesh_procrustes():
    """geometry.rigid's one fit, batched over heads and weighted, against trimesh's one-pair
    Procrustes (measured: 1e-14); the similarity's scale is Umeyama's least-squares optimum."""
    from trimesh.registration import procrustes

    from pipeline.geometry.rigid import fit_similarity, rigid_transform, to_matrix

    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 60, 3))
    B = np.stack([apply(random_rigid(rng, 120, 20), a) + 0.05 * rng.normal(size=a.shape) for a in A])
    ref = np.stack([procrustes(a, b, reflection=False, translation=True, scale=False)[1] for a, b in zip(A, B)])
    np.testing.assert_allclose(align_to(A, B), ref, atol=1e-9)
    w = rng.random(60)
    for a, b in zip(A, B):
        m = procrustes(a, b, weights=w, reflection=False, translation=True, scale=False, return_cost=False)
        np.testing.assert_allclose(rigid_transform(a, b, w), m, atol=1e-9)
    # a scaled copy: the similarity recovers the scale, the rotation is proper; the symmetric
    # (RMS-spread) scale is trimesh's
    R, t, s = fit_similarity(A[0], 1.7 * B[0] + 3.0)
    assert abs(float(s) - 1.7) < 0.01 and abs(np.linalg.det(R) - 1) < 1e-12
    R, t, s = fit_similarity(A[0], 1.7 * B[0] + 3.0, scale="symmetric")
    m = procrustes(A[0], 1.7 * B[0] + 3.0, reflection=False, translation=True, scale=True, return_cost=False)
    np.testing.assert_allclose(to_matrix(R, t, s), m, atol=1e-9)


def test_measures_ignore_pose_and_see_shape(setup):
    base, parts, train, _ = setup
    rng = np.random.default_rng(1)
    posed = np.stack([apply(random_rigid(rng, 15, 15), h) for h in train[:3]])
    assert ev.part_errors(train[:3], posed, parts).max() < 1e-3
    assert ev.global_error(train[:3], posed).max() < 1e-3
    # a different head is far under both; per-part alignment removes more than one global fit
    other = train[3:6]
    pe = ev.d_ge(ev.part_errors(train[:3], other, parts), ev.core_fractions(parts))
    ge = float(np.median(ev.global_error(train[:3], other)))
    assert pe["D_GE_all"] > 1.0 and ge > pe["D_GE_all"]


def test_curves_of_ours_and_global_pca(setup):
    base, parts, train, val = setup
    Ytr, _ = align_parts(train, parts, base.vertices)
    Yva, _ = align_parts(val, parts, base.vertices)
    pca = PartPCA(parts, base.vertices).fit(None, Ytr)
    sel = EigenvectorSelector(0.0, seed=0).fit(pca, Ytr, Yva).selection_
    tab_tr = ev.part_error_tables(pca, Ytr)
    assert all(t.shape == (len(c) + 1, len(train)) for t, c in zip(tab_tr, pca.components_))
    assert max(t[-1].max() for t in tab_tr) < 1e-3               # all eigenvectors: training heads exact
    c_tr = ev.selection_curves(tab_tr, sel.order, parts)
    c_va = ev.selection_curves(ev.part_error_tables(pca, Yva), sel.order, parts)
    assert c_tr["D_GE"][0] > 2.0 and c_tr["D_GE"][-1] < 1e-3
    assert c_va["D_GE"][-1] > 0.5                                 # held-out heads are not reproduced
    # re-aligning can only help: the measure is at most the selection's own (un-realigned) error
    assert c_tr["D_GE_all"][-1] <= sel.history[-1]["D_GE_all_train"] + 1e-6
    assert np.isclose(c_tr["D_GE_all"][0], sel.history[0]["D_GE_all_train"], rtol=0.05)
    A = align_global(np.concatenate([train, val]), base.vertices.astype(float))
    g = GlobalPCA().fit(A[:10])
    ks = ev.eval_grid(len(g.basis_))
    assert ks[0] == 0 and ks[-1] == len(g.basis_) == 9
    cg = ev.basis_curves(A[:10], g.mean_, g.basis_, ks, parts)
    assert cg["whole_head"][-1] < 1e-3 and cg["D_GE"][-1] < 1e-3
    cgv = ev.basis_curves(A[10:], g.mean_, g.basis_, ks, parts)
    assert all(p <= w + 1e-6 for p, w in zip(cgv["D_GE_all"], cgv["whole_head"]))
    # with 9 training heads, the five parts' 45 eigenvectors go lower on held-out heads than 9 global ones
    assert min(c_va["D_GE"]) < min(cgv["D_GE"])
    assert ev.needed(ks, cgv["D_GE"], 0.0) is None and ev.needed(ks, cg["D_GE"], 1e-3) == 9


def test_eval_grid():
    g = ev.eval_grid(250)
    assert list(g[:101]) == list(range(101)) and g[101] == 102 and g[-1] == 250 and np.all(np.diff(g) > 0)
