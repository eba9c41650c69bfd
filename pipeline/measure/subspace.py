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

    def blend_basis(self, local: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(mean head, G (K, N, 3)): the linearised blend (``linear_blend_basis``; ``local``: each
        small part's columns solved with everything outside its transition zone pinned), computed
        once per model object (kept in its ``__dict__``, so every editor of the model shares it)."""
        cache = self.model.__dict__
        key = "_measure_blend_basis_local" if local else "_measure_blend_basis"
        if cache.get(key) is None:
            cache[key] = linear_blend_basis(self.model, pin_outside=local)
        return cache[key]


class _LinearSpace:
    """Shared part of the linear baseline spaces: heads = mean_ + (w * std_) @ components_ with
    standardised w; subclasses fit ``mean_`` (N*3), ``components_`` (K, N*3) and ``std_`` (K,)."""

    names = ["global"]

    def _align(self, heads) -> np.ndarray:
        """Heads rigidly aligned (Procrustes) onto the base, flattened (H, N*3)."""
        from ..geometry.rigid import align_to

        return np.stack([align_to(np.asarray(h, float), self.base_vertices) for h in heads]).reshape(len(heads), -1)

    @property
    def n_coefficients(self) -> int:
        return len(self.std_)

    @property
    def std(self) -> np.ndarray:
        return np.asarray(self.std_, float)

    def columns(self, parts=None) -> np.ndarray:
        return np.arange(self.n_coefficients)

    def landmark_map(self, vids):
        vids = np.asarray(vids, int)
        C = self.components_.reshape(len(self.std_), -1, 3)[:, vids] * self.std_[:, None, None]
        return self.mean_.reshape(-1, 3)[vids], C

    def generate(self, w: np.ndarray) -> np.ndarray:
        return (self.mean_ + (np.asarray(w, float) * self.std_) @ self.components_).reshape(-1, 3)

    def blend_basis(self, local: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(mean head, basis (K, N, 3)): the model is linear, nothing to linearise (``local``
        has no meaning without parts)."""
        return self.generate(np.zeros(self.n_coefficients)), self.landmark_map(np.arange(len(self.mean_) // 3))[1]


class GlobalPCASubspace(_LinearSpace):
    """Baseline: one PCA of whole heads rigidly aligned (Procrustes) onto the base head
    (scikit-learn PCA), as in Blanz & Vetter 1999; ``n_components`` defaults to the part model's
    total so both spaces have the same number of coefficients. Estimator style: ``fit(heads)``."""

    kind = "global PCA"

    def __init__(self, base_vertices: np.ndarray, faces: np.ndarray, n_components: int | None = None):
        self.base_vertices = np.asarray(base_vertices, float)
        self.faces = faces
        self.n_components = n_components

    def fit(self, heads: np.ndarray) -> "GlobalPCASubspace":
        from sklearn.decomposition import PCA

        X = self._align(heads)
        k = min(self.n_components or len(X) - 1, len(X) - 1)
        pca = PCA(n_components=k, svd_solver="full").fit(X)
        self.mean_ = pca.mean_
        self.components_ = pca.components_
        self.std_ = np.sqrt(pca.explained_variance_)
        return self

    def coefficients(self, heads: np.ndarray) -> np.ndarray:
        X = self._align(heads) - self.mean_
        return (X @ self.components_.T) / np.maximum(self.std_, 1e-12)


def linear_blend_basis(model, pin_outside: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The blended head as a linear function of the coefficients: (mean head (N, 3), G (K, N, 3)),
    V(w) ~= V(w0) + (w - w0) . G.

    The Laplacian blending (eq. 4.5) linearised at the mean: the part Laplacians L_d (cotangent,
    libigl) and the fitted part rotations R_d are frozen at the mean part shapes, so

        sum_d w_d L_d x = sum_d w_d R_d L_d X_d (free vertices U),   x_K = X_mask (fixed)

    is linear in the part shapes X_d = mean_d + sum_k w_k std_k phi_k. One sparse LU of the
    blended system (scipy ``splu``) is factorised once here and solved for all K coefficient
    columns at once; editing then never re-blends (an edit is a few small dense solves). The
    system is the one ``pipeline.model.blend.LaplacianBlender`` solves (its ``operator``: the
    part Laplacians and L_b; the blender refactorises per call, so the factorisation is here).

    ``pin_outside`` (the local edit's blend, section 4.4): the columns of a small part d are
    solved on its own transition zone only (the free vertices with blend weight w_d > 0: core
    and rings 1-3), every other vertex pinned (Dirichlet, no change), so a local edit of d moves
    nothing outside d's core and rings. Without it the free vertices of eyes, nose and mouth
    form one connected region (their rings overlap, no fixed vertex between them) and the
    solve carries d's change into the neighbours' cores (mostly as a translation: 93-99 % of
    the neighbour core's movement on a DEV_SEED group). The facial mask's columns are the same
    either way: the small parts ride on the mask (its fixed vertices are the blend's boundary)."""
    from scipy.sparse.linalg import splu

    from ..model.parts import MASK

    parts = model.parts
    W = np.asarray(parts.weight, float)
    U, Kf = np.flatnonzero(~parts.fixed), np.flatnonzero(parts.fixed)
    fill = np.asarray(model.base_vertices, float)
    res = model.generate(None)
    R = res.rotations if res.rotations is not None else np.tile(np.eye(3), (parts.n_parts, 1, 1))
    _, Ls, Lb = model.blender.operator(model.part_shapes(None))
    lu = splu(Lb[U][:, U].tocsc())
    LbUK = Lb[U][:, Kf]
    ks = [len(e) for e in model.eigenvectors]
    N = len(fill)
    G = np.zeros((sum(ks), N, 3))
    o = 0
    for d in range(parts.n_parts):
        k = ks[d]
        if k == 0:
            continue
        reg = model.regions[d]
        E = (model.eigenvectors[d].astype(float) * model.std[d].astype(float)[:, None]).reshape(k, -1, 3)
        dX = np.zeros((N, k, 3))
        dX[reg] = E.transpose(1, 0, 2)
        delta = (Ls[d] @ dX.reshape(N, -1)).reshape(N, k, 3) @ R[d].T      # R_d L_d dX_d
        rhs = W[d][U, None, None] * delta[U]
        if d == MASK:                                                        # the fixed vertices follow the mask
            rhs = rhs - (LbUK @ dX[Kf].reshape(len(Kf), -1)).reshape(len(U), k, 3)
            G[o:o + k, Kf] = dX[Kf].transpose(1, 0, 2)
        if pin_outside and d != MASK:
            zone = W[d][U] > 0
            Ud = U[zone]
            sol = splu(Lb[Ud][:, Ud].tocsc()).solve(np.asfortranarray(rhs[zone].reshape(len(Ud), -1)))
            G[o:o + k, Ud] = sol.reshape(len(Ud), k, 3).transpose(1, 0, 2)
        else:
            G[o:o + k, U] = lu.solve(np.asfortranarray(rhs.reshape(len(U), -1))).reshape(len(U), k, 3).transpose(1, 0, 2)
        o += k
    return np.asarray(res.vertices, float), G


class LinearBasisSubspace(_LinearSpace):
    """A baseline linear model (``pipeline.model.baselines``: ``ClusteredPCA``, ``SPLOCS``, or any
    object with ``mean_`` (N*3) and a component matrix) as a coefficient space: heads =
    mean + (w * std) @ C, w standardised by the spread of the training heads' least-squares
    coefficients (so |w| <= 3 means the same plausibility bound as for the PCA spaces).
    Heads are rigidly aligned (Procrustes) onto the base first, as the baselines were fitted."""

    def __init__(self, kind: str, mean: np.ndarray, components: np.ndarray, base_vertices: np.ndarray, faces):
        self.kind = kind
        self.mean_ = np.asarray(mean, float).ravel()
        self.components_ = np.asarray(components, float).reshape(len(components), -1)
        self.base_vertices = np.asarray(base_vertices, float)
        self.faces = faces

    def _raw(self, heads):
        return np.linalg.lstsq(self.components_.T, (self._align(heads) - self.mean_).T, rcond=None)[0].T

    def fit(self, heads: np.ndarray) -> "LinearBasisSubspace":
        self.std_ = np.maximum(self._raw(heads).std(axis=0), 1e-6)
        return self

    def coefficients(self, heads: np.ndarray) -> np.ndarray:
        return self._raw(heads) / self.std_
