"""Sparse symmetric positive definite solves.

``spd_factor(A)`` factorises once and returns a solve function: CHOLMOD (scikit-sparse, the
optional extra ``fast``; supernodal Cholesky, AMD ordering) when it is installed, else the
documented fallback SuperLU in symmetric mode (minimum-degree ordering of A + A^T, diagonal
pivots: on the rig fitting energy's normal equations about 2.5x faster than SciPy's default
COLAMD / partial pivoting, with less fill; SciPy has no sparse Cholesky). A matrix CHOLMOD
rejects as not positive definite falls back to SuperLU too.
"""
from __future__ import annotations

import logging
from functools import lru_cache
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

log = logging.getLogger("scan3dmm.geometry")


@lru_cache(maxsize=1)
def cholmod():
    """scikit-sparse's CHOLMOD module, or None when it is not installed (looked up once)."""
    try:
        from sksparse import cholmod as mod
    except ImportError:
        return None
    return mod


def spd_factor(A: sp.spmatrix, backend: str = "auto", mode: str = "auto") -> Callable[[np.ndarray], np.ndarray]:
    """A solve function x = A^-1 b for a symmetric positive definite sparse ``A`` (b one or
    several columns). ``backend``: "auto" (CHOLMOD if installed), "superlu". ``mode``: CHOLMOD's
    factorisation, "auto" (its own flop-count rule), "simplicial" or "supernodal". Which is faster
    depends on the matrix, measured at one BLAS thread (every stage runs one): deformation
    transfer's normal equations (31k unknowns, 7 nonzeros a row) factor in 26 ms simplicial
    against 65 ms supernodal (CHOLMOD's choice), solves 4x faster; the wrap's NICP system (45k
    unknowns) the other way round, 1.27 s against 0.94 s."""
    A = sp.csc_matrix(A)
    mod = cholmod() if backend == "auto" else None
    if mod is not None:
        try:
            f = mod.cholesky(A, ordering_method="amd", mode=mode)
            return lambda b: f(np.asarray(b, float))
        except mod.CholmodError as exc:   # not positive definite (round-off): the fallback
            log.debug("CHOLMOD failed (%s); SuperLU", exc)
    lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    return lambda b: lu.solve(np.ascontiguousarray(b, dtype=float))


def spd_solve(A: sp.spmatrix, b: np.ndarray, backend: str = "auto") -> np.ndarray:
    """Solve A x = b for a symmetric positive definite sparse A (all columns of b at once)."""
    return spd_factor(A, backend)(b)
