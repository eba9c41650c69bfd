"""Brow landmarks steadied by the morphable model's shape prior.

The detector's brows follow painted or hairy brows, which a scan may not have (pale or sparse
brows: dlib then guesses, 5-8 mm off on some demo scans); the brow ridge's position, however,
is largely predicted by the rest of the face. Here the base model (``load_base()``: mean
landmarks ``m`` and identity modes ``Phi`` at the 68 landmark vertices, N(0,1) units) is fitted
to the *other* inner landmarks: a similarity ``S`` (started by Umeyama) and the weights ``w``
of ``min |S(P) - (m + Phi w)|^2 + reg |w|^2`` (a MAP estimate under the model's Gaussian
prior), solved jointly by Gauss-Newton; the model's brows, mapped back, are averaged with the
detected ones (``weight``): two estimates with largely independent errors. This serves the
automatic landmarking of thesis section 4.5.4.

The fit is by hand (a few lines of least squares), since it is the method; Umeyama is
``geometry.rigid.umeyama``. Settings were chosen on demo seed 3 (not the benchmark's seed 0); note the
demo heads are drawn from the same model, which favours this prior (see the benchmark).
"""
from __future__ import annotations

import numpy as np

BROWS = np.arange(17, 27)


def model_landmarks(points: np.ndarray, base, use: np.ndarray, n_modes: int = 10, reg: float = 1.0,
                    n_iter: int = 5) -> np.ndarray:
    """(68, 3) model landmarks fitted to ``points[use]`` (any similarity frame), in that frame."""
    from ..geometry.rigid import Similarity, umeyama

    lm = np.asarray(base.landmarks68)
    M0 = base.vertices[lm].astype(float)
    K = min(n_modes, base.identity.shape[0])
    Phi = base.identity[:K, lm].astype(float)                 # (K, 68, 3)
    # Gauss-Newton on weights and similarity together (alternating them converges slowly: some
    # modes are nearly a scale or a shift): M0 + Phi w = (1 + sigma) Q + omega x Q + t, with Q
    # the points under the current similarity; only w is regularised.
    s = umeyama(points[use], M0[use])                          # points -> model frame
    n = len(use)
    Pk = Phi[:, use].reshape(K, -1).T                          # (3n, K)
    w = np.zeros(K)
    for _ in range(n_iter):
        Q = s.apply(points[use])
        Jq = np.zeros((n, 3, 7))
        Jq[:, :, 0] = Q                                        # sigma
        Jq[:, :, 1:4] = -np.cross(Q[:, None, :], np.eye(3)[None]).transpose(0, 2, 1)  # omega x Q
        Jq[:, :, 4:] = np.eye(3)[None]                         # t
        J = np.hstack([Pk, -Jq.reshape(-1, 7)])
        b = (Q - M0[use]).reshape(-1)
        H = J.T @ J + np.diag(np.r_[np.full(K, reg), np.zeros(7)])
        x = np.linalg.solve(H, J.T @ b)
        w = x[:K]
        sg, om, t = x[K], x[K + 1:K + 4], x[K + 4:]
        th = np.linalg.norm(om)
        Kx = np.array([[0, -om[2], om[1]], [om[2], 0, -om[0]], [-om[1], om[0], 0]]) / max(th, 1e-12)
        dR = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
        s = Similarity((1 + sg) * s.scale, dR @ s.rotation, (1 + sg) * dR @ s.translation + t)
    return s.inverse().apply(M0 + np.tensordot(w, Phi, axes=1))


def steady_brows(points: np.ndarray, base, weight: float = 0.5, **kw) -> np.ndarray:
    """``points`` (68, 3) with the brows averaged with the model's prediction from the other
    inner landmarks (weight of the prediction: ``weight``; 0 returns the points)."""
    from ..face.base_model import INNER51

    if weight <= 0 or not np.isfinite(points[INNER51]).all():
        return points
    use = np.setdiff1d(np.asarray(INNER51), BROWS)
    out = points.copy()
    out[BROWS] = (1.0 - weight) * points[BROWS] + weight * model_landmarks(points, base, use, **kw)[BROWS]
    return out
