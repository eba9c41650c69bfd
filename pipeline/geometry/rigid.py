"""Rigid and similarity fits of corresponding point sets (Kabsch 1976; Umeyama 1991), batched.

Column-vector convention: a fit returns (R, t, s) with ``dst ~ s R src + t``. The rotation is
the orthogonal Procrustes solution from the SVD of the (weighted) 3x3 cross-covariance
H = sum_i w_i (p_i - p_bar)(q_i - q_bar)^T = U S V^T:  R = V D U^T,  D = diag(1, 1, det(V U^T))
(no reflection), s = trace(S D) / sum_i w_i |p_i - p_bar|^2 (Umeyama eq. 42), or with
``scale="symmetric"`` the ratio of the two sets' RMS spreads, s = sqrt(sum w |q - q_bar|^2 /
sum w |p - p_bar|^2) (Horn 1987's symmetric estimate, unbiased by noise on either side; trimesh's
``procrustes`` scale). Every array may
carry leading batch axes (..., n, 3): numpy's batched SVD fits thousands of pairs at once.
Written here (30 lines): trimesh's ``registration.procrustes`` fits one pair per call and
scipy's ``Rotation.align_vectors`` neither centres nor scales; ``random_rigid`` uses scipy's
``Rotation``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def rotation_from_covariance(H: np.ndarray, reflection: bool = False) -> np.ndarray:
    """The rotation R maximising trace(R H) for cross-covariances ``H`` (..., 3, 3)
    (R = V D U^T from H = U S V^T); with ``reflection`` the orthogonal optimum (D = I)."""
    U, _, Vt = np.linalg.svd(np.asarray(H, float))
    if not reflection:
        d = np.sign(np.linalg.det(U @ Vt))
        d = np.where(d == 0, 1.0, d)
        Vt = Vt.copy()
        Vt[..., 2, :] *= d[..., None]
    return np.swapaxes(U @ Vt, -1, -2)


def nearest_rotation(A: np.ndarray) -> np.ndarray:
    """The rotation nearest ``A`` (..., 3, 3) in the Frobenius norm (polar decomposition)."""
    return rotation_from_covariance(np.swapaxes(np.asarray(A, float), -1, -2))


def fit_rotation(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None, damping: float = 0.0) -> np.ndarray:
    """R minimising sum_i w_i |R p_i - q_i|^2 about the origin (no centring; Kabsch).
    ``damping`` adds damping * trace(|H|) I to H: a degenerate (collinear) set then stays at the
    identity instead of an arbitrary rotation, a well-conditioned one is not biased."""
    P, Q = np.asarray(P, float), np.asarray(Q, float)
    w = np.ones(P.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, float), P.shape[:-1])
    H = np.einsum("...ni,...nj->...ij", P * w[..., None], Q)
    if damping:
        H = H + damping * np.abs(H).trace(axis1=-2, axis2=-1)[..., None, None] * np.eye(3)
    return rotation_from_covariance(H)


def fit_similarity(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, scale: bool | str = True,
                   reflection: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R (..., 3, 3), t (..., 3), s (...)) minimising sum_i w_i |s R p_i + t - q_i|^2 for
    ``src``, ``dst`` (..., n, 3) (Umeyama 1991; ``scale=False``: Kabsch, s = 1;
    ``scale="symmetric"``: s the RMS-spread ratio, see the module docstring)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(src.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, float), src.shape[:-1])
    wsum = w.sum(-1)[..., None]
    cs = np.einsum("...n,...ni->...i", w, src) / wsum
    cd = np.einsum("...n,...ni->...i", w, dst) / wsum
    A, B = src - cs[..., None, :], dst - cd[..., None, :]
    H = np.einsum("...ni,...nj->...ij", A * w[..., None], B)
    R = rotation_from_covariance(H, reflection)
    if scale == "symmetric":
        s = np.sqrt(np.einsum("...n,...ni,...ni->...", w, B, B) / np.einsum("...n,...ni,...ni->...", w, A, A))
    elif scale:
        s = np.einsum("...ij,...ji->...", R, H) / np.einsum("...n,...ni,...ni->...", w, A, A)
    else:
        s = np.ones(src.shape[:-2])
    t = cd - s[..., None] * np.einsum("...ij,...j->...i", R, cs)
    return R, t, s


def to_matrix(R: np.ndarray, t: np.ndarray, s: np.ndarray | float = 1.0) -> np.ndarray:
    """4x4 (..., 4, 4) homogeneous matrix of x -> s R x + t."""
    R = np.asarray(R, float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = np.asarray(s, float)[..., None, None] * R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def rigid_transform(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 rigid transform (rotation + translation, no scale or reflection) taking ``src``
    (n, 3) onto ``dst`` in the weighted least-squares sense (Kabsch)."""
    R, t, _ = fit_similarity(src, dst, weights, scale=False)
    return to_matrix(R, t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (..., n, 3) mapped by the 4x4 ``T`` (..., 4, 4)."""
    T = np.asarray(T, float)
    return np.asarray(points) @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def align_to(points: np.ndarray, target: np.ndarray, weights=None, scale: bool = False) -> np.ndarray:
    """``points`` (..., n, 3) rigidly (``scale``: by a similarity) moved onto ``target`` (same
    vertex order), one fit per batch entry."""
    R, t, s = fit_similarity(points, target, weights, scale=scale)
    return s[..., None, None] * np.asarray(points, float) @ np.swapaxes(R, -1, -2) + t[..., None, :]


def random_rigid(rng: np.random.Generator, max_angle_deg: float = 10.0, max_shift_mm: float = 10.0) -> np.ndarray:
    """A random 4x4 rigid pose (axis uniform on the sphere, angle and shift uniform up to the maxima)."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis * np.deg2rad(rng.uniform(0, max_angle_deg))).as_matrix()
    T[:3, 3] = rng.uniform(-max_shift_mm, max_shift_mm, 3)
    return T


@dataclass
class Similarity:
    """x -> s R x + t, the record the landmark stage writes and export fits (``to_json``)."""

    scale: float
    rotation: np.ndarray     # (3, 3)
    translation: np.ndarray  # (3,)
    rms: float = float("nan")  # landmark residual after alignment (target units)

    @property
    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    def apply(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, float) @ (self.scale * self.rotation).T + self.translation

    def inverse(self) -> "Similarity":
        Ri = self.rotation.T
        return Similarity(1.0 / self.scale, Ri, -(Ri @ self.translation) / self.scale, self.rms)

    @classmethod
    def from_matrix(cls, M: np.ndarray) -> "Similarity":
        A = np.asarray(M, float)[:3, :3]
        s = float(np.cbrt(np.linalg.det(A)))
        return cls(s, A / s, np.asarray(M, float)[:3, 3].copy())

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist(), "matrix": self.matrix.tolist(), "rms": float(self.rms)}


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> Similarity:
    """The ``Similarity`` mapping ``source`` (N, 3) onto ``target`` (N, 3) (``fit_similarity`` with
    weights normalised; NaN rows and rows of weight 0 are ignored), with its weighted RMS residual."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    ok = np.isfinite(source).all(axis=1) & np.isfinite(target).all(axis=1)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    ok &= w > 0
    if ok.sum() < 3:
        raise ValueError(f"similarity needs at least 3 landmark pairs, got {int(ok.sum())}")
    R, t, s = fit_similarity(source[ok], target[ok], w[ok] / w[ok].sum())
    sim = Similarity(float(s), R, t)
    res = np.linalg.norm(sim.apply(source[ok]) - target[ok], axis=1)
    sim.rms = float(np.sqrt(np.average(res ** 2, weights=w[ok])))
    return sim
