"""Similarity alignment from landmark pairs (Umeyama 1991; thesis section 4.5.4).

``x_base ~= s R x_scan + t`` minimising the weighted squared landmark distances, Umeyama's
closed form ("Least-squares estimation of transformation parameters between two point
patterns", PAMI 1991, eqs. 34-42) from the house's one implementation,
``pipeline.geometry.rigid.fit_similarity`` (least-squares scale, not trimesh's ratio of
spreads). The ``Similarity`` record and the NaN-tolerant ``umeyama`` live in ``geometry.rigid``
(export fits them too); here: the iterative outlier rejection of ``robust_umeyama``.
"""
from __future__ import annotations

import numpy as np

from ..geometry.rigid import Similarity, umeyama


def robust_umeyama(source, target, n_iter: int = 3, cutoff: float = 2.5) -> tuple[Similarity, np.ndarray]:
    """Umeyama with iterative outlier rejection: pairs whose residual exceeds ``cutoff`` times
    the median residual get zero weight. Returns the similarity and the inlier mask."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    w = np.ones(len(source))
    sim = umeyama(source, target, w)
    for _ in range(n_iter):
        r = np.linalg.norm(sim.apply(source) - target, axis=1)
        med = np.nanmedian(r[w > 0])
        new = (np.isfinite(r) & (r <= cutoff * max(med, 1e-9))).astype(float)
        if new.sum() < 6 or np.array_equal(new, w):
            break
        w = new
        sim = umeyama(source, target, w)
    return sim, w > 0
