"""Dense surface correspondence between a source and a target character (thesis section 2.1).

1. Similarity alignment (rotation, translation, uniform scale; Umeyama via
   ``geometry.rigid.fit_similarity``, symmetric scale) of the source markers onto the target markers.
2. Deformation of the aligned source X0 to fit the target by minimising, per iteration,

       E(X) = s_k (C(X - X0))^T M^-1 (C(X - X0))           Laplacian energy, Voronoi-area weighted
            + sum_i A_i |x_i - c_i|^2                       closest points on the target
            + sum_t a_t |B_t X - t|^2                       target vertices to closest source points
            + m_k sum_m |B_m X - p_m|^2                     markers

   with C the cotangent matrix and M the Voronoi mass matrix of X0 (so the first term
   discretises the integral of |Laplacian(X - X0)|^2 and every term is an area integral:
   the balance does not depend on mesh resolution), A_i / a_t Voronoi areas, and a stiffness
   s_k decreasing geometrically (coarse-to-fine fitting). Closest-point pairs whose normals
   disagree by more than ``max_normal_angle`` (90 degrees) are rejected, using the target's input
   vertex normals. Coordinates are divided by the target's bounding-box diagonal, so the
   constants are unitless. Written here because no library offers this energy with markers.
3. Dense maps both ways: every source vertex -> (target triangle, barycentric) and every target
   vertex -> (source triangle, barycentric), by closest points between the fitted source and
   the target.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.progress import progress
from ..geometry.closest import ClosestPointIndex, closest_points
from ..geometry.rigid import fit_similarity, to_matrix
from ..geometry.solve import spd_solve
from ..geometry.topology import vertex_normals
from .markers import marker_points
from .surface import barycentric_matrix, bbox_diagonal, voronoi_areas

log = logging.getLogger("scan3dmm.rig")


@dataclass
class Correspondence:
    """Result of fitting: ``deformed`` source vertices in target space and the dense maps."""

    deformed: np.ndarray          # (Vs, 3) fitted source vertices (target frame, mm)
    src_tri: np.ndarray           # (Vs,) target triangle of each source vertex
    src_bary: np.ndarray          # (Vs, 3)
    tgt_tri: np.ndarray           # (Vt,) source triangle of each target vertex
    tgt_bary: np.ndarray          # (Vt, 3)
    similarity: np.ndarray        # 4x4 source -> target alignment
    metrics: dict

    @classmethod
    def identity(cls, V: np.ndarray, F: np.ndarray) -> "Correspondence":
        """The exact correspondence of a mesh with itself: vertex i <-> vertex i."""
        from .markers import vertex_markers

        tri, bary = vertex_markers(np.arange(len(V)), F)
        return cls(np.array(V, float), tri, bary, tri.copy(), bary.copy(), np.eye(4), {"kind": "identity"})


class SurfaceCorrespondence:
    """Fit a source surface to a target surface (scikit-learn style estimator).

    Parameters: ``iterations`` of closest points + linear solve; ``stiffness`` (first, last)
    of the Laplacian term; ``marker_weight`` (first, last) relative weight of a marker against
    the whole surface; ``max_normal_angle`` in degrees; ``reverse`` adds target->source
    closest-point terms (covers target parts the source's closest points miss); ``solver``:
    ``"symmetric"`` (``geometry.solve.spd_solve``: CHOLMOD, else SPD-aware SuperLU) or ``"general"`` (SuperLU with
    its default COLAMD ordering and partial pivoting; the benchmark's timing reference).
    """

    def __init__(self, iterations: int = 10, stiffness: tuple[float, float] = (1e-3, 1e-7),
                 marker_weight: tuple[float, float] = (1.0, 0.01), max_normal_angle: float = 90.0,
                 reverse: bool = True, solver: str = "symmetric"):
        self.iterations = iterations
        self.stiffness = stiffness
        self.marker_weight = marker_weight
        self.max_normal_angle = max_normal_angle
        self.reverse = reverse
        if solver not in ("symmetric", "general"):
            raise ValueError(f"unknown solver {solver!r}: 'symmetric' or 'general'")
        self.solver = solver

    def fit(self, Vs, Fs, Vt, Ft, src_markers: tuple[np.ndarray, np.ndarray],
            tgt_markers: tuple[np.ndarray, np.ndarray], target_normals: np.ndarray | None = None):
        import trimesh

        Vs, Vt = np.asarray(Vs, float), np.asarray(Vt, float)
        Fs, Ft = np.asarray(Fs, np.int64), np.asarray(Ft, np.int64)
        ps = marker_points(Vs, Fs, *src_markers)
        pt = marker_points(Vt, Ft, *tgt_markers)
        if len(ps) < 3:
            raise ValueError(f"need at least 3 markers to align source and target, got {len(ps)}")
        R, t, s = fit_similarity(ps, pt, scale="symmetric")   # RMS-spread scale (as before: trimesh's)
        S = to_matrix(R, t, s)
        cost = float(np.sum((s * ps @ R.T + t - pt) ** 2))
        X0 = trimesh.transform_points(Vs, S)
        # unitless frame: target centred, divided by its bounding-box diagonal
        centre, diag = Vt.mean(0), bbox_diagonal(Vt)
        x0 = (X0 - centre) / diag
        vt = (Vt - centre) / diag
        pm = (pt - centre) / diag
        Nt = vertex_normals(Vt, Ft, weighting="angle") if target_normals is None else np.asarray(target_normals, float)
        At = voronoi_areas(vt, Ft)
        import igl

        C = igl.cotmatrix(x0, Fs)
        As = voronoi_areas(x0, Fs)
        Q = (C.T @ sp.diags(1.0 / np.maximum(As, 1e-12)) @ C).tocsc()
        QX0 = Q @ x0
        Bm = barycentric_matrix(*src_markers, Fs, len(Vs))
        cos_max = np.cos(np.radians(self.max_normal_angle))
        n = len(Vs)
        total = As.sum()
        x = x0.copy()
        target_index = ClosestPointIndex(vt, Ft)          # the target does not move: one BVH
        k_iter = max(self.iterations, 1)
        for k in progress(range(k_iter), "rig transfer: correspondence", unit="iteration"):
            t = k / max(k_iter - 1, 1)
            s_k = self.stiffness[0] * (self.stiffness[1] / self.stiffness[0]) ** t
            m_k = self.marker_weight[0] * (self.marker_weight[1] / self.marker_weight[0]) ** t
            Ns = vertex_normals(x, Fs, weighting="angle")
            d, tri, bary, cp = target_index.query(x)
            nt = np.einsum("nk,nkd->nd", bary, Nt[Ft[tri]])
            ok = (Ns * nt).sum(1) > cos_max * np.linalg.norm(nt, axis=1)
            wc = As * ok
            A = s_k * Q + sp.diags(wc)
            b = s_k * QX0 + wc[:, None] * cp
            n_rev = 0
            if self.reverse:
                d2, tri2, bary2, cp2 = closest_points(vt, x, Fs)
                fn = np.cross(x[Fs[tri2, 1]] - x[Fs[tri2, 0]], x[Fs[tri2, 2]] - x[Fs[tri2, 0]])
                ok2 = (fn * Nt).sum(1) > cos_max * np.linalg.norm(fn, axis=1) * np.linalg.norm(Nt, axis=1)
                Br = barycentric_matrix(tri2[ok2], bary2[ok2], Fs, n)
                wr = At[ok2]
                A = A + Br.T @ sp.diags(wr) @ Br
                b = b + Br.T @ (wr[:, None] * vt[ok2])
                n_rev = int(ok2.sum())
            wm = m_k * total / len(pm)
            A = (A + wm * (Bm.T @ Bm)).tocsc()
            b = b + wm * (Bm.T @ pm)
            x = spd_solve(A, b) if self.solver == "symmetric" else spla.splu(A.tocsc()).solve(b)
            log.info("correspondence iteration %d/%d: stiffness %.1e, %d/%d closest points kept, %d reverse, "
                     "mean distance %.2f mm", k + 1, k_iter, s_k, int(ok.sum()), n, n_rev, d[ok].mean() * diag)
        X = x * diag + centre
        dist, s_tri, s_bary, _ = target_index.query(x)
        dist = dist * diag
        dist_t, t_tri, t_bary, _ = closest_points(Vt, X, Fs)
        self.result_ = Correspondence(
            deformed=X, src_tri=s_tri, src_bary=s_bary, tgt_tri=t_tri, tgt_bary=t_bary, similarity=S,
            metrics={"kind": "computed",
                     "alignment_rms_mm": float(np.sqrt(((trimesh.transform_points(ps, S) - pt) ** 2).sum(1).mean())),
                     "scale": float(np.cbrt(np.linalg.det(S[:3, :3]))),
                     "source_to_target_mean_mm": float(dist.mean()), "target_to_source_mean_mm": float(dist_t.mean()),
                     "target_to_source_max_mm": float(dist_t.max())})
        return self

    def fit_transform(self, *args, **kwargs) -> Correspondence:
        return self.fit(*args, **kwargs).result_
