"""Error measures against ground truth (benchmark, tests, CLI with ``--ground-truth``).

* joint error: mean Euclidean distance of joint positions, in % of the target's bounding-box
  diagonal;
* orientation error: mean rotation angle (degrees) between joint frames;
* weight error: mean absolute difference over all (vertex, joint) entries of the weight
  matrices (both limited to 4 influences), and its per-vertex sum (L1) for reference.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..core.io import save_npz
from .rig import Rig


def joint_error_pct(joints: np.ndarray, truth: np.ndarray, diagonal: float) -> float:
    return float(np.linalg.norm(np.asarray(joints) - np.asarray(truth), axis=1).mean() / diagonal * 100.0)


def weight_error(W: sp.spmatrix, truth: sp.spmatrix) -> tuple[float, float]:
    D = abs(sp.csr_matrix(W) - sp.csr_matrix(truth))
    return float(D.sum() / np.prod(D.shape)), float(D.sum() / D.shape[0])


def rig_errors(rig: Rig, truth: Rig) -> dict:
    we, wl1 = weight_error(rig.weights, truth.weights)
    R = np.einsum("jba,jbc->jac", rig.orientations, truth.orientations)
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {"joint_error_pct": joint_error_pct(rig.joints, truth.joints, truth.bbox_diagonal()),
            "weight_error": we, "weight_l1_per_vertex": wl1, "orientation_error_deg": float(ang.mean())}


def save_ground_truth(path, rig: Rig):
    W = sp.csr_matrix(rig.weights)
    save_npz(path, joints=rig.joints, w_data=W.data, w_indices=W.indices, w_indptr=W.indptr,
             shape=np.array(W.shape), joint_names=np.array(rig.joint_names))


def load_ground_truth(path, vertices, faces, like: Rig) -> Rig:
    z = np.load(path, allow_pickle=False)
    W = sp.csr_matrix((z["w_data"], z["w_indices"], z["w_indptr"]), shape=tuple(z["shape"]))
    if [str(n) for n in z["joint_names"]] != list(like.joint_names):
        raise ValueError(f"{path}: ground-truth joints do not match the source rig's joints")
    if W.shape[0] != len(vertices):
        raise ValueError(f"{path}: ground truth has {W.shape[0]} vertices, the target {len(vertices)}")
    return like.copy(vertices=vertices, faces=faces, joints=z["joints"], weights=W, tails=None)


def joint_subtree(names: list[str], parents: np.ndarray, roots: list[str]) -> np.ndarray:
    """Indices of the joints in the subtrees of ``roots`` (e.g. the hands: ``wrist.L``, ``wrist.R``)."""
    inside = np.zeros(len(names), bool)
    for j, name in enumerate(names):            # parents come first
        inside[j] = name in roots or (parents[j] >= 0 and inside[parents[j]])
    return np.flatnonzero(inside)


class DenseSurfaceError:
    """Weight-field and posed errors over the whole surface, sampled at the original fine vertices.

    The per-vertex weight error compares a target's weights with ground truth that is itself a
    point sample (the original field interpolated at the target's vertices), so it favours point
    sampling by construction. This measure asks instead how well the target's piecewise-linear
    weight field reproduces the original one everywhere on the surface:

    * every vertex x_i of the original fine rig (exact weights f_i, Voronoi area a_i) is mapped
      onto the target by the ground-truth correspondence, its closest point p_i on the target
      (the target is a remesh of that very surface); pairs whose vertex normals disagree by more
      than 90 degrees are dropped (a point snapped onto a neighbouring finger or toe);
    * weight-field error = sum_i a_i |W_t(p_i) - f_i|_1 / (J sum_i a_i), W_t(p_i) the barycentric
      interpolation of the target's weights at p_i: the area-weighted mean absolute difference per
      (point, joint) entry, the continuous counterpart of the per-vertex measure;
    * posed surface error = sum_i a_i |P_t(p_i) - LBS_f(p_i)| / sum_i a_i: P_t(p_i) interpolates
      the target's vertices posed (LBS) with the evaluated weights on the ground-truth joints, and
      LBS_f(p_i) poses the same point with the original weights f_i. Only the weights differ
      (joints are the ground truth's, the point is the same), in millimetres.

    ``regions``: named joint subtrees (default hands and feet) whose surface is reported alone:
    the points where the original weights of the subtree's joints sum to more than one half.
    """

    def __init__(self, truth: Rig, fine: Rig, pose: np.ndarray | None = None,
                 regions: dict[str, list[str]] | None = None):
        from .lbs import skinning_transforms
        from ..geometry.closest import ClosestPointIndex
        from ..geometry.topology import vertex_normals
        from .surface import barycentric_matrix, voronoi_areas

        _, tri, bary, P = ClosestPointIndex(truth.vertices, truth.faces).query(fine.vertices)
        nt = np.einsum("nk,nkd->nd", bary, vertex_normals(truth.vertices, truth.faces, weighting="angle")[truth.faces[tri]])
        ok = (nt * vertex_normals(fine.vertices, fine.faces, weighting="angle")).sum(1) > 0.0
        self.kept_fraction = float(ok.mean())
        self.B = barycentric_matrix(tri[ok], bary[ok], truth.faces, len(truth.vertices))
        self.area = voronoi_areas(fine.vertices, fine.faces)[ok]
        self.F = sp.csr_matrix(fine.weights)[np.flatnonzero(ok)]
        self.truth, self.pose = truth, pose
        regions = {"hands": ["wrist.L", "wrist.R"], "feet": ["foot.L", "foot.R"]} if regions is None else regions
        self.regions = {}
        for name, roots in regions.items():
            js = joint_subtree(truth.joint_names, truth.parents, roots)
            if len(js):
                self.regions[name] = np.asarray(self.F[:, js].sum(1)).ravel() > 0.5
        if pose is not None:
            S = skinning_transforms(truth, pose, frame="world")
            Ph = np.c_[P[ok], np.ones(ok.sum())]
            self.ref = np.column_stack([np.asarray(self.F.multiply(Ph @ S[:, d, :].T).sum(1)).ravel()
                                        for d in range(3)])

    def _mean(self, x: np.ndarray, mask: np.ndarray | None = None) -> float:
        a = self.area if mask is None else self.area[mask]
        x = x if mask is None else x[mask]
        return float((a * x).sum() / a.sum())

    def __call__(self, weights: sp.spmatrix) -> dict:
        """Errors of target weights (Vt, J): field error overall and per region, posed error."""
        from .lbs import pose_vertices

        D = abs(self.B @ sp.csr_matrix(weights) - self.F)
        per_point = np.asarray(D.sum(1)).ravel() / D.shape[1]
        out = {"field_weight_error": self._mean(per_point)}
        for name, mask in self.regions.items():
            out[f"field_weight_error_{name}"] = self._mean(per_point, mask)
        if self.pose is not None:
            posed = self.B @ pose_vertices(self.truth.copy(weights=weights), self.pose, frame="world")
            dist = np.linalg.norm(posed - self.ref, axis=1)
            out["surface_posed_error_mm"] = self._mean(dist)
            for name, mask in self.regions.items():
                out[f"surface_posed_error_mm_{name}"] = self._mean(dist, mask)
        return out


def region_vertex_weight_error(W: sp.spmatrix, truth: Rig, roots: list[str]) -> float:
    """Per-vertex weight error (mean absolute per entry) on the target vertices whose ground-truth
    weights of the joint subtree ``roots`` sum to more than one half (e.g. the hands)."""
    js = joint_subtree(truth.joint_names, truth.parents, roots)
    T = sp.csr_matrix(truth.weights)
    mask = np.asarray(T[:, js].sum(1)).ravel() > 0.5
    if not mask.any():
        return float("nan")
    D = abs(sp.csr_matrix(W)[np.flatnonzero(mask)] - T[np.flatnonzero(mask)])
    return float(D.sum() / np.prod(D.shape))
