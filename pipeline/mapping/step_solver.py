"""The linear systems of ILSCM's iterations (thesis section 3.1.3) and their fast solve.

Every iteration's normal matrix M = D^T D + xi X + lam L + B has the same sparsity, so it is
assembled into a fixed pattern (``StepSystem``; with CHOLMOD installed its complex Hermitian
form ``ComplexStepSystem``, n unknowns z = u + i v instead of 2n) and solved by conjugate
gradients preconditioned with the Cholesky factor of an earlier iteration's matrix
(``ReusedFactorSolver``). The landmark term, the only one lambda scales, is kept out of the
factor and applied low rank (Woodbury), so a halved lambda needs no refactorisation.
Written here: the reuse across iterations is specific to ILSCM; the factorisations are
CHOLMOD (scikit-sparse, ``geometry.solve.cholmod``), libigl's LDLT or SuperLU.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..geometry.solve import cholmod as cholmod_module

log = logging.getLogger("scan3dmm.mapping")


class StepSystem:
    """The ILSCM normal matrix M = D^T D + xi X + lam L + B on a sparsity pattern fixed by the
    mesh: the pattern, the scatter of each triangle's symmetric 6x6 block (its 21 distinct
    products, the off-diagonal ones sent to both halves) and the constant terms' values in the
    pattern are built once; an iteration computes 21 products per triangle and one bincount,
    so assembly costs no sparse products and no copies of the constant terms."""

    def __init__(self, F: np.ndarray, n: int, L_mat: sp.spmatrix, B_mat: sp.spmatrix):
        self.F, self.n = F, n
        N = 2 * n
        self.dofs = np.c_[F, F + n]                               # (m, 6)
        self.iu, self.ju = np.triu_indices(6)                     # a block's 21 distinct entries
        r, c = self.dofs[:, self.iu].ravel(), self.dofs[:, self.ju].ravel()
        L, B = sp.coo_matrix(L_mat), sp.coo_matrix(B_mat)
        d = np.arange(N)
        rows = np.concatenate([r, c, d, L.row, B.row])           # block upper, its mirror, diag, L, B
        cols = np.concatenate([c, r, d, L.col, B.col])
        key = cols.astype(np.int64) * N + rows
        uniq, inv = np.unique(key, return_inverse=True)
        self.indices = (uniq % N).astype(np.int32)
        self.indptr = np.searchsorted(uniq // N, np.arange(N + 1)).astype(np.int32)
        nk = len(r)
        off = np.tile(self.iu != self.ju, len(F))                # the mirror of a diagonal entry is itself
        self.scatter = np.concatenate([inv[:nk], inv[nk:2 * nk][off]])
        self.off = off
        self.diag_pos = inv[2 * nk:2 * nk + N]
        nnz = len(self.indices)
        self.L_data = np.bincount(inv[2 * nk + N:2 * nk + N + len(L.data)], L.data, minlength=nnz)
        self.B_data = np.bincount(inv[2 * nk + N + len(L.data):], B.data, minlength=nnz)
        self.N = N

    def matrix(self, c1: np.ndarray, c2: np.ndarray, diag: np.ndarray, lam: float) -> sp.csc_matrix:
        K = (c1[:, self.iu] * c1[:, self.ju] + c2[:, self.iu] * c2[:, self.ju]).ravel()
        data = np.bincount(self.scatter, np.concatenate([K, K[self.off]]), minlength=len(self.indices))
        data += lam * self.L_data
        data += self.B_data
        data[self.diag_pos] += diag
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.N, self.N))


class ComplexStepSystem:
    """The same normal matrix in complex form, z = u + i v: the two LSCM rows of a triangle
    are the real and imaginary parts of one complex row, r1 + i r2 = sum_k sqrt(A_t)
    (g_kx + i g_ky) z_k (the Cauchy-Riemann operator of LSCM, Levy et al. 2002), and every
    other term acts on u and v alike, so M is the real form of the n x n Hermitian
    H = D_c^H D_c + xi X + lam L + B: a 3x3 block (6 distinct products) per triangle instead
    of 6x6 (21), and a factor with a quarter of the real one's entries."""

    def __init__(self, F: np.ndarray, n: int, B_mat: sp.spmatrix):
        self.F, self.n = F, n
        self.iu, self.ju = np.triu_indices(3)
        r, c = F[:, self.iu].ravel(), F[:, self.ju].ravel()
        B = sp.coo_matrix(B_mat)
        d = np.arange(n)
        rows = np.concatenate([r, c, d, B.row])
        cols = np.concatenate([c, r, d, B.col])
        key = cols.astype(np.int64) * n + rows
        uniq, inv = np.unique(key, return_inverse=True)
        self.indices = (uniq % n).astype(np.int32)
        self.indptr = np.searchsorted(uniq // n, np.arange(n + 1)).astype(np.int32)
        nk, nnz = len(r), len(self.indices)
        off = np.tile(self.iu != self.ju, len(F))
        # the scatter (a product per block entry -> its place in the pattern, one bincount as in
        # StepSystem; no sparse operators to build, which cost a one-iteration edit ~10 ms):
        # the mirror entry is the conjugate, so the imaginary part enters it negated
        self.scatter = np.concatenate([inv[:nk], inv[nk:2 * nk][off]])
        self.off, self.nnz = off, nnz
        self.diag_pos = inv[2 * nk:2 * nk + n]
        self.B_data = np.bincount(inv[2 * nk + n:], B.data, minlength=nnz)

    def matrix(self, g: np.ndarray, diag: np.ndarray) -> sp.csc_matrix:
        """H without the landmark term; ``g`` (m, 3) complex rows, ``diag`` (n,) real."""
        K = (np.conj(g[:, self.iu]) * g[:, self.ju]).ravel()      # H[row, col] = sum conj(g_row) g_col
        Ko = K[self.off]
        data = (np.bincount(self.scatter, np.concatenate([K.real, Ko.real]), minlength=self.nnz)
                + 1j * np.bincount(self.scatter, np.concatenate([K.imag, -Ko.imag]), minlength=self.nnz))
        data.real += self.B_data
        data.real[self.diag_pos] += diag
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

class ReusedFactorSolver:
    """Solve the slowly changing SPD systems of successive ILSCM iterations: conjugate
    gradients preconditioned by the sparse Cholesky factor of an earlier iteration's matrix
    (CHOLMOD via scikit-sparse, simplicial, its AMD symbolic analysis done once; libigl/Eigen
    LDLT when scikit-sparse is missing; SuperLU if both fail). Between iterations the layout
    moves a little and lambda only changes a low-rank term, so a few CG steps suffice; the
    factor is redone only when CG needs more than ``refactor_after`` steps (or fails).

    Stopping: with ``xtol`` given, CG stops when the preconditioned residual z = P r (the
    factor's estimate of the remaining error x* - x) is below ``xtol`` in every coordinate;
    ILSCM ties it to its landmark stopping distance (dist0 / 250, times ``ILSCM.cg_tol``), so
    no solve is more accurate than the edit can use; else when ||r|| <= rtol ||b||. The PCG
    loop is the textbook one (Saad, Iterative Methods, Alg. 9.1), written here rather than
    scipy's ``cg`` because that criterion needs z and scipy's per-call overhead (operator
    wrapping, ~2 ms) is as large as a step on these systems."""

    def __init__(self, rtol: float = 1e-10, refactor_after: int = 12, maxiter: int = 40, direct: bool = False,
                 backend: str = "auto"):
        self.rtol, self.refactor_after, self.maxiter = rtol, refactor_after, maxiter
        self.direct = direct      # factorise every system (the plain method, a benchmark baseline)
        self.backend = backend    # "auto" (CHOLMOD if installed), "cholmod", "igl"
        self.lu = None
        self._symbolic = None
        self.n_factor = 0
        self.n_cg = 0
        self.backend_used = None
        self._Z = None

    def _factor(self, M):
        self.n_factor += 1
        self._dtype = M.dtype
        self._Z = None
        cholmod = cholmod_module() if self.backend in ("auto", "cholmod") else None
        if cholmod is not None:
            try:
                if self._symbolic is None:   # the pattern never changes: one AMD analysis
                    # complex: supernodal (this CHOLMOD's simplicial complex LL^H rejects SPD systems)
                    mode = "supernodal" if np.iscomplexobj(M.data) else "simplicial"
                    self._symbolic = cholmod.analyze(M, mode=mode, ordering_method="amd")
                self._symbolic.cholesky_inplace(M)
                self.lu, self.backend_used = self._symbolic.solve_A, "cholmod"
                return
            except cholmod.CholmodError as exc:   # not positive definite: LDLT handles it
                log.debug("CHOLMOD failed (%s); libigl LDLT", exc)
                self._symbolic = None
        if np.iscomplexobj(M.data):   # libigl's LDLT is real only
            self.lu = spla.splu(M, permc_spec="MMD_AT_PLUS_A").solve
            self.backend_used = "superlu"
            return
        import igl

        try:  # libigl's sparse LDLT (Eigen, AMD ordering): ~1.7x faster to factor than SuperLU here
            data = igl.min_quad_with_fixed_data()
            igl.min_quad_with_fixed_precompute(M, np.zeros(0, np.int64), sp.csc_matrix((0, M.shape[0])), True, data)
            empty = np.zeros((0, 1))

            def solve(b):
                if b.ndim == 2:   # the binding solves one right-hand side per call
                    return np.stack([solve(c) for c in b.T], axis=1)
                return np.asarray(igl.min_quad_with_fixed_solve(data, -b[:, None], empty, empty)).ravel()

            if np.isfinite(solve(np.ones(M.shape[0]))).all():
                self.lu, self.backend_used = solve, "igl-ldlt"
                return
        except (RuntimeError, ValueError, TypeError) as exc:
            log.debug("libigl LDLT failed (%s); SuperLU", exc)
        self.lu = spla.splu(M, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}).solve
        self.backend_used = "superlu"

    def _woodbury(self, lr):
        """The exact inverse of (base + lam G^T G) from the base factor (Sherman-Morrison-Woodbury):
        the landmark term is low rank (2 rows per landmark) and the only term lambda scales, so
        halving lambda costs a (2c x 2c) solve, not a refactorisation."""
        if lr is None:
            return self.lu
        G, lam = lr
        if self._Z is None:
            self._Z = np.asarray(self.lu(np.asarray(G.T.todense(), self._dtype)))   # base^-1 G^T, (N, rank)
        S = np.linalg.inv(np.eye(G.shape[0]) / lam + G @ self._Z)
        Z, base = self._Z, self.lu
        return lambda r: (lambda y: y - Z @ (S @ (G @ y)))(base(r))

    def _pcg(self, M, b, x0, xtol, lr):
        x = np.array(x0, M.dtype)
        if lr is None:
            mv = M.__matmul__
        else:
            G, lam = lr
            GT = G.T.tocsr()
            mv = lambda v: M @ v + lam * (GT @ (G @ v))  # noqa: E731
        prec = self._woodbury(lr)
        r = b - mv(x)
        z = prec(r)
        stop = (lambda r, z: np.abs(z).max() <= xtol) if xtol is not None else (  # noqa: E731
            lambda r, z, bn=self.rtol * np.linalg.norm(b): np.linalg.norm(r) <= bn)
        p, rz = z.copy(), float(np.vdot(r, z).real)   # Hermitian: <r, z> is real
        for k in range(self.maxiter + 1):
            if stop(r, z):
                return x, k
            if k == self.maxiter or not rz > 0:
                break
            q = mv(p)
            alpha = rz / float(np.vdot(p, q).real)
            x += alpha * p
            r -= alpha * q
            z = prec(r)
            rz, rz_old = float(np.vdot(r, z).real), rz
            p *= rz / rz_old
            p += z
        return None, k

    def solve(self, M: sp.csc_matrix, b: np.ndarray, x0: np.ndarray, xtol: float | None = None,
              low_rank: tuple | None = None) -> np.ndarray:
        """Solve (M + lam G^T G) x = b, ``low_rank`` = (G, lam) (or M x = b without it)."""
        if self.lu is None or self.direct:
            self._factor(M)
            return self._woodbury(low_rank)(b)
        x, k = self._pcg(M, b, x0, xtol, low_rank)
        self.n_cg += k
        if x is None or not np.isfinite(x).all():
            self._factor(M)
            return self._woodbury(low_rank)(b)
        if k > self.refactor_after:
            self._factor(M)       # the next system is closer to this one than to the old factor
        return x
