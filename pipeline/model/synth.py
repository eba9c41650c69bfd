"""Synthetic wrapped heads from the ICT identity modes (base topology, mm) for development,
tests and the scale benchmarks: ``V = base + sum_k w_k * mode_k`` with ``w ~ N(0, 1)`` plus a
small random rigid pose per head, so the per-part rigid alignment has work to do."""
from __future__ import annotations

import numpy as np

from ..geometry.geodesic import HeatGeodesics
from ..geometry.rigid import apply, random_rigid


def sample_heads(n: int, seed: int = 0, n_modes: int = 100, max_angle_deg: float = 8.0, max_shift_mm: float = 8.0,
                 base=None) -> np.ndarray:
    """(n, N, 3) float32 heads."""
    from ..face.base_model import load_base

    base = base or load_base()
    rng = np.random.default_rng(seed)
    modes = base.identity[:n_modes].reshape(n_modes, -1)
    w = rng.standard_normal((n, n_modes)).astype(np.float32)
    heads = (base.vertices.reshape(1, -1) + w @ modes).reshape(n, -1, 3)
    for i in range(n):
        heads[i] = apply(random_rigid(rng, max_angle_deg, max_shift_mm), heads[i])
    return heads.astype(np.float32)


def write_heads(folder, n: int, seed: int = 0, groups=("female", "male"), val_fraction: float = 0.2) -> list:
    """Write synthetic heads as stabilize-stage records ``folder/<scan>/status.json`` (mesh
    ``head.ply``), alternating groups; returns ``[(status_path, group, split)]``."""
    from pathlib import Path

    from ..face.base_model import load_base
    from ..core.io import save_mesh
    from ..core.status import StageStatus

    base = load_base()
    heads = sample_heads(n, seed)
    out = []
    for i, V in enumerate(heads):
        scan = f"syn{i:03d}"
        d = Path(folder) / scan
        save_mesh(base.trimesh(V), d / "head.ply")
        st = StageStatus(stage="stabilize", scan=scan, outputs={"mesh": "head.ply"})
        st.write(d)
        split = "val" if (i // len(groups)) % round(1 / val_fraction) == round(1 / val_fraction) - 1 else "train"
        out.append((d / "status.json", groups[i % len(groups)], split))
    return out


def feature_weights(base=None, sigma_mm: float = 20.0) -> np.ndarray:
    """(5, N) smooth soft assignment of vertices to eyes, nose, mouth, ears, rest: Gaussian of
    the heat-geodesic distance from each feature's landmarks (independent of ``parts``)."""

    from ..face.base_model import load_base

    base = base or load_base()
    V, F, lm = base.vertices.astype(float), base.faces.astype(np.int64), base.landmarks68
    heat = HeatGeodesics(V, F)
    seeds = [lm[36:48], lm[27:36], lm[48:68], base.ear_landmarks.ravel()]
    s = np.stack([np.exp(-0.5 * (heat.distance(x, clamp=True) / sigma_mm) ** 2) for x in seeds])
    w = np.vstack([s, np.clip(1.0 - s.max(axis=0), 0.0, None)])
    return w / w.sum(axis=0, keepdims=True)


def sample_part_mixed_heads(n: int, seed: int = 0, n_modes: int = 100, sigma_mm: float = 20.0,
                            max_angle_deg: float = 8.0, max_shift_mm: float = 8.0, base=None) -> np.ndarray:
    """(n, N, 3) heads whose facial features vary independently: each feature region (eyes,
    nose, mouth, ears, rest) takes the displacement of its own N(0,1) identity, blended by
    ``feature_weights``; then a random rigid pose. Models the premise of a part-based face model
    (features vary independently), which heads from global modes alone do not have."""
    from ..face.base_model import load_base

    base = base or load_base()
    rng = np.random.default_rng(seed)
    W = feature_weights(base, sigma_mm).astype(np.float32)                   # (5, N)
    modes = base.identity[:n_modes].reshape(n_modes, -1)
    heads = np.empty((n, base.n_vertices, 3), np.float32)
    for i in range(n):
        D = (rng.standard_normal((len(W), n_modes)).astype(np.float32) @ modes).reshape(len(W), -1, 3)
        V = base.vertices + np.einsum("gn,gnd->nd", W, D)
        heads[i] = apply(random_rigid(rng, max_angle_deg, max_shift_mm), V)
    return heads
