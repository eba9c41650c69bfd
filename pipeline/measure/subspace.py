"""Linear shape spaces that measurements are bound to: the part-based model (ours) and a
global PCA (the baseline), behind one small interface.

Both expose standardised coefficients w (N(0,1) per eigenvector, concatenated over parts),
``coefficients(heads)`` (projection of heads onto the space), ``landmark_map(vids)`` (the linear
map w -> positions of the given vertices *before blending*: part d's vertex v is
mean_d[v] + sum_k w_k std_k phi_k[v], eq. 4.1-4.2), ``generate(w)`` (the final head: Laplacian
blending of the parts, eq. 4.5, for ours; the linear sum for global PCA) and ``columns(parts)``.
"""
from __future__ import annotations

import numpy as np


class PartSubspace:
    """The part-based model (``pipeline.model.model.PartBasedModel``) as a coefficient space."""

    kind = "part-based"

    def __init__(self, model):
        self.model = model
        self.names = list(model.parts.names)
        self.ks = [int(k) for k in model.n_eigenvectors]
        self.offsets = np.concatenate([[0], np.cumsum(self.ks)]).astype(int)
        self.label = np.asarray(model.parts.label)
        self.faces = model.faces
        # position of every vertex inside its core part's region (for landmark_map)
        self._local = []
        for d, reg in enumerate(model.regions):
            loc = np.full(len(self.label), -1, np.int64)
            loc[reg] = np.arange(len(reg))
            self._local.append(loc)

    @property
    def n_coefficients(self) -> int:
        return int(self.offsets[-1])

    @property
    def std(self) -> np.ndarray:
        """(K,) standard deviations (mm) of the eigenvectors, concatenated over parts."""
        return np.concatenate([np.asarray(s, float) for s in self.model.std])

    def columns(self, parts=None) -> np.ndarray:
        """Coefficient columns of the named parts (all when None)."""
        if parts is None:
            return np.arange(self.n_coefficients)
        ds = [self.names.index(p) for p in parts]
        return np.concatenate([np.arange(self.offsets[d], self.offsets[d + 1]) for d in ds]).astype(int)

    def split(self, w: np.ndarray) -> list[np.ndarray]:
        w = np.asarray(w, float)
        return [w[self.offsets[d]:self.offsets[d + 1]] for d in range(len(self.ks))]

    def coefficients(self, heads: np.ndarray) -> np.ndarray:
        """(H, K) standardised coefficients of heads (H, N, 3): per-part rigid alignment onto
        the base (as the model was built), then w_d = Phi_d (y_d - mean_d) / std_d."""
        from ..model.pca import align_parts

        m = self.model
        aligned, _ = align_parts(np.asarray(heads, np.float32), m.parts, m.base_vertices)
        out = []
        for d, Y in enumerate(aligned):
            X = Y.reshape(len(Y), -1).astype(float) - m.means[d]
            out.append((X @ m.eigenvectors[d].T.astype(float)) / np.maximum(m.std[d].astype(float), 1e-12))
        return np.concatenate(out, axis=1)

    def landmark_map(self, vids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean (L, 3), basis (K, L, 3)): unblended positions = mean + w @ basis; each vertex
        is taken from its core part (``Parts.label``)."""
        m = self.model
        vids = np.asarray(vids, int)
        mean = np.zeros((len(vids), 3))
        basis = np.zeros((self.n_coefficients, len(vids), 3))
        for i, v in enumerate(vids):
            d = int(self.label[v])
            li = self._local[d][v]
            mean[i] = m.means[d].reshape(-1, 3)[li]
            if self.ks[d] == 0:  # a part that kept no eigenvector (small group): fixed at its mean
                continue
            E = m.eigenvectors[d].reshape(self.ks[d], -1, 3)[:, li] * m.std[d][:, None]
            basis[self.offsets[d]:self.offsets[d + 1], i] = E
        return mean, basis

    def generate(self, w: np.ndarray) -> np.ndarray:
        return self.model.generate(self.split(w)).vertices


class GlobalPCASubspace:
    """Baseline: one PCA of whole heads rigidly aligned (Procrustes) onto the base head
    (scikit-learn PCA), as in Blanz & Vetter 1999; ``n_components`` defaults to the part model's
    total so both spaces have the same number of coefficients. Estimator style: ``fit(heads)``."""

    kind = "global PCA"

    def __init__(self, base_vertices: np.ndarray, faces: np.ndarray, n_components: int | None = None):
        self.base_vertices = np.asarray(base_vertices, float)
        self.faces = faces
        self.n_components = n_components
        self.names = ["global"]

    def _align(self, heads):
        from ..model.align import align_to

        return np.stack([align_to(np.asarray(h, float), self.base_vertices) for h in heads])

    def fit(self, heads: np.ndarray) -> "GlobalPCASubspace":
        from sklearn.decomposition import PCA

        X = self._align(heads).reshape(len(heads), -1)
        k = min(self.n_components or len(X) - 1, len(X) - 1)
        pca = PCA(n_components=k, svd_solver="full").fit(X)
        self.mean_ = pca.mean_
        self.components_ = pca.components_
        self.std_ = np.sqrt(pca.explained_variance_)
        return self

    @property
    def n_coefficients(self) -> int:
        return len(self.std_)

    @property
    def std(self) -> np.ndarray:
        return np.asarray(self.std_, float)

    def columns(self, parts=None) -> np.ndarray:
        return np.arange(self.n_coefficients)

    def coefficients(self, heads: np.ndarray) -> np.ndarray:
        X = self._align(heads).reshape(len(heads), -1) - self.mean_
        return (X @ self.components_.T) / np.maximum(self.std_, 1e-12)

    def landmark_map(self, vids):
        vids = np.asarray(vids, int)
        mean = self.mean_.reshape(-1, 3)[vids]
        basis = self.components_.reshape(len(self.std_), -1, 3)[:, vids] * self.std_[:, None, None]
        return mean, basis

    def generate(self, w: np.ndarray) -> np.ndarray:
        return (self.mean_ + (np.asarray(w, float) * self.std_) @ self.components_).reshape(-1, 3)
