"""A scan surface prepared for repeated closest-point queries, with the rejections that keep
holes and back-facing surface from pulling a fitted face (Amberg et al. 2007, section 3.2;
thesis section 4.4): a match is dropped when it lies on a triangle touching the scan boundary
(grown by ``boundary_rings``), when the fitted normal and the scan normal disagree by more than
``max_angle_deg``, or when it is farther than ``max_distance``.

Closest points come from ``pipeline.geometry.closest.ClosestPointIndex`` (open3d BVH) and the
boundary from ``pipeline.geometry.topology``; only the rejection logic is written here. Used by
the shape-prior fit (``face.prior``), the wrap's NICP and the landmark stage's model fit.
"""
from __future__ import annotations

import copy
import logging

import numpy as np

from ..geometry.closest import ClosestPointIndex
from ..geometry.topology import boundary_vertices, vertex_normals

log = logging.getLogger("scan3dmm.face")


def boundary_faces(faces: np.ndarray, n_vertices: int, rings: int = 1) -> np.ndarray:
    """Faces touching the open boundary, grown by ``rings`` vertex rings (Poisson hole borders
    are ragged, so the first ring inside is not trustworthy either)."""
    faces = np.asarray(faces, np.int64)
    vmask = boundary_vertices(faces, n_vertices)
    fmask = vmask[faces].any(axis=1)
    for _ in range(rings):
        vmask = np.zeros(n_vertices, bool)
        vmask[faces[fmask].ravel()] = True
        fmask = vmask[faces].any(axis=1)
    return fmask


class ScanSurface:
    """A scan prepared for repeated closest-point queries (BVH + boundary-face mask)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, boundary_rings: int = 1):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.uint32)
        if len(self.faces) == 0:
            raise ValueError("scan has no faces")
        v = self.vertices.astype(float)
        f = self.faces.astype(np.int64)
        self.index = ClosestPointIndex(v, f)
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        self.face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-20)
        self.on_boundary = boundary_faces(f, len(v), boundary_rings)
        self.flip = 1.0
        self._center, self._scale = np.zeros(3), 1.0

    def normalized(self, center: np.ndarray, scale: float) -> "ScanSurface":
        """The same surface (shared BVH and boundary mask) queried in coordinates
        ``(x - center) / scale``, so a registration working in normalised units need not build
        its own."""
        view = copy.copy(self)
        view._center, view._scale = np.asarray(center, float), float(scale)
        return view

    def closest(self, points: np.ndarray):
        """Closest surface points, triangle ids and (orientation-corrected) face normals."""
        _, tri, _, pts = self.index.query(np.asarray(points, float) * self._scale + self._center)
        return (pts - self._center) / self._scale, tri, self.flip * self.face_normals[tri]

    def samples(self, max_samples: int = 20000):
        """Scan vertices off the boundary faces (at most ``max_samples``, a fixed random subset)
        and their area-weighted vertex normals, in this view's coordinates: the scan side of
        bidirectional correspondences (``wrap.nicp``)."""
        if getattr(self, "_samples", None) is None or self._samples[0] != max_samples:
            v = self.vertices.astype(float)
            f = self.faces.astype(np.int64)
            vn = vertex_normals(v, f)  # area-weighted
            keep = np.zeros(len(v), bool)
            keep[f[~self.on_boundary].ravel()] = True
            keep[f[self.on_boundary].ravel()] = False
            idx = np.flatnonzero(keep)
            if len(idx) > max_samples:
                idx = np.sort(np.random.default_rng(0).choice(idx, max_samples, replace=False))
            self._samples = (max_samples, v[idx], vn[idx])
        _, v, vn = self._samples
        return (v - self._center) / self._scale, self.flip * vn

    def match(self, points: np.ndarray, normals: np.ndarray, max_distance: float = np.inf,
              max_angle_deg: float = 90.0, reject_boundary: bool = True):
        """Closest points with rejection; returns ``(targets, valid, distance)``.

        ``valid`` is False for matches on boundary triangles, with normals more than
        ``max_angle_deg`` apart, or farther than ``max_distance``. The matched scan normals are
        kept in ``last_normals`` (point-to-plane terms use them).
        """
        pts, tri, n = self.closest(points)
        d = np.linalg.norm(pts - points, axis=1)
        cos = np.einsum("ij,ij->i", n, normals)
        valid = (cos >= np.cos(np.deg2rad(max_angle_deg))) & (d <= max_distance)
        if reject_boundary:
            valid &= ~self.on_boundary[tri]
        self.last_normals = n
        return pts, valid, d

    def orient_to(self, points: np.ndarray, normals: np.ndarray) -> bool:
        """Flip the scan's normals if most close matches face away (inside-out scan); returns
        whether it flipped."""
        pts, tri, n = self.closest(points)
        d = np.linalg.norm(pts - points, axis=1)
        near = d <= np.quantile(d, 0.5)
        agree = np.einsum("ij,ij->i", n[near], normals[near]) > 0
        if agree.mean() < 0.5:
            self.flip = -self.flip
            log.warning("scan normals point inward (%.0f%% of close matches disagree): flipped", 100 * (1 - agree.mean()))
            return True
        return False
