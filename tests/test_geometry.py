"""pipeline/geometry/: the one implementation of each shared piece, on meshes with known answers
(a flat grid, a noisy icosphere, a tridiagonal SPD system). Tolerances are a few times the
values measured on this machine (in the comments)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from pipeline.geometry.closest import ClosestPointIndex
from pipeline.geometry.geodesic import heat_geodesic
from pipeline.geometry.rigid import apply, fit_similarity, random_rigid, to_matrix
from pipeline.geometry.solve import spd_factor, spd_solve
from pipeline.geometry.topology import (boundary_edges, boundary_loops, boundary_vertices, components,
                                        vertex_adjacency, vertex_normals)


def grid(n=21):
    """(n x n) vertices on [-1, 1]^2 at z = 0, two triangles per cell (counter-clockwise from +z)."""
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    F = np.concatenate([np.c_[a, a + 1, a + n + 1], np.c_[a, a + n + 1, a + n]])
    return V, F


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(3)
    rng = np.random.default_rng(0)
    return m.vertices * (1 + rng.normal(0, 0.02, (len(m.vertices), 1))), np.asarray(m.faces)


def test_boundary_and_components_of_a_grid():
    V, F = grid()
    assert len(boundary_edges(F)) == 80 and boundary_vertices(F, len(V)).sum() == 80
    loops = boundary_loops(F, V)
    assert [len(lp) for lp in loops] == [80]
    # the loop walks the square's border: consecutive vertices are one grid step apart
    step = np.linalg.norm(V[loops[0]] - V[np.roll(loops[0], -1)], axis=1)
    assert np.allclose(step, 0.1)
    F2 = np.concatenate([F, F + len(V)])                      # two disjoint copies
    lab = components(vertex_adjacency(F2, 2 * len(V)))
    assert len(np.unique(lab)) == 2 and (lab[:len(V)] != lab[len(V):][0]).all()


def test_vertex_normals_area_and_angle_weighting(sphere):
    V, F = grid()
    for w in ("area", "angle"):
        assert np.abs(vertex_normals(V, F, weighting=w) - [0, 0, 1]).max() == 0.0   # flat: exactly +z
    Vs, Fs = sphere
    na, ng = vertex_normals(Vs, Fs), vertex_normals(Vs, Fs, weighting="angle")
    # area weighting: the normalised sum of the incident faces' cross products (by hand, vertex 7)
    fn = np.cross(Vs[Fs[:, 1]] - Vs[Fs[:, 0]], Vs[Fs[:, 2]] - Vs[Fs[:, 0]])
    s = fn[(Fs == 7).any(axis=1)].sum(axis=0)
    assert np.abs(s / np.linalg.norm(s) - na[7]).max() < 1e-12                     # measured 0
    assert np.abs(np.linalg.norm(na, axis=1) - 1).max() < 1e-12
    # the two weightings differ on a noisy mesh (measured 0.057 max), both point outwards
    assert 0.01 < np.abs(na - ng).max() < 0.2
    radial = Vs / np.linalg.norm(Vs, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", na, radial) > 0.9).all() and (np.einsum("ij,ij->i", ng, radial) > 0.9).all()
    with pytest.raises(ValueError, match="weighting must be 'area' or 'angle', got 'mean'"):
        vertex_normals(Vs, Fs, weighting="mean")


def test_spd_solve_backends_match_a_dense_solve():
    n = 100
    A = sp.diags([-np.ones(n - 1), 2.0 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]).tocsc()   # 1D Laplacian + Dirichlet
    b = np.random.default_rng(1).normal(size=(n, 3))
    x = np.linalg.solve(A.toarray(), b)
    scale = np.abs(x).max()
    assert np.abs(spd_solve(A, b) - x).max() < 1e-11 * scale                      # measured 1.4e-12 (CHOLMOD)
    assert np.abs(spd_solve(A, b, backend="superlu") - x).max() < 1e-11 * scale   # measured 3.7e-12
    solve = spd_factor(A)                                                          # one factor, many right-hand sides
    assert np.abs(solve(b[:, 0]) - x[:, 0]).max() < 1e-11 * scale


def test_heat_geodesic_on_a_plane_is_euclidean():
    V, F = grid()
    c = len(V) // 2
    d, e = heat_geodesic(V, F, [c]), np.linalg.norm(V - V[c], axis=1)
    assert d[c] == pytest.approx(0.0, abs=1e-9)
    assert np.mean(np.abs(d - e)) < 0.04 * e.max()          # measured 1.2 % of the largest distance
    assert np.abs(d - e).max() < 0.25                       # measured 0.097 (the grid's corners)


def test_closest_points_on_a_plane_are_projections():
    V, F = grid()
    rng = np.random.default_rng(2)
    P = np.c_[rng.uniform(-0.9, 0.9, (200, 2)), rng.uniform(-1, 1, 200)]
    dist, tri, bary, C = ClosestPointIndex(V, F).query(P)
    assert np.abs(dist - np.abs(P[:, 2])).max() < 1e-6                  # float32 BVH, double recomputation
    assert np.abs(C - np.c_[P[:, :2], np.zeros(200)]).max() < 1e-6
    assert np.allclose(np.einsum("nk,nkd->nd", bary, V[F[tri]]), C)


def test_fit_similarity_recovers_a_similarity(sphere):
    Vs, _ = sphere
    rng = np.random.default_rng(3)
    T = random_rigid(rng, 30.0, 20.0)
    Q = 1.7 * apply(T, Vs)
    R, t, s = fit_similarity(Vs, Q)
    assert abs(s - 1.7) < 1e-12                                          # measured 2.7e-15
    assert np.abs(apply(to_matrix(R, t, s), Vs) - Q).max() < 1e-12       # measured 2.1e-14
    R2, t2, s2 = fit_similarity(np.stack([Vs, Vs]), np.stack([Q, apply(T, Vs)]))   # batched over a leading axis
    assert np.allclose(s2, [1.7, 1.0]) and np.allclose(R2, T[:3, :3])
