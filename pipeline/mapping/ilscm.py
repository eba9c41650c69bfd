"""Iterative least squares conformal maps (ILSCM), thesis section 3.1.3 and Appendix I.

The source segment, laid in the target segment's parameterization through the current map
(positions ``U0``), is deformed so its landmarks reach the target landmarks while both segment
boundaries keep their current correspondence. Each iteration minimises

    E(u) = lambda E_L + mu (E_B + E_B*) + E_D + xi E_xi

    E_L  = sum_j | sum_k b_jk u_k - t_j |^2            landmarks reach their targets (eq. 3.1)
    E_B  = sum_{i in boundary(source)} | u_i - U0_i |^2   source boundary keeps its image (eq. 3.2a)
    E_B* = sum_{k in boundary(target)} | sum_l c_kl u_l - p_k |^2
                                                        target boundary keeps its preimage (eq. 3.2b;
                                                        p_k: see ``edit.prepare_region``)
    E_D  = sum_t A_t [ (J11 - J22)^2 + (J12 + J21)^2 ]   LSCM energy of the step, with J the
                                                        Jacobian from the previous iteration's
                                                        2D triangles (their cotangent weights) (A I-1)
    E_xi = sum_i a_i | u_i - u_i^prev |^2                vertex-area weighted anchor removing the
                                                        similarity null space of E_D

in coordinates scaled by the target patch's size, so lambda is unit free.

E_D's reference in the first iteration: "cotangent weights from the previous iteration" are
the weights of a 2D layout (with the 3D segment's they would never change), and before the
first iteration the layout is the input one (the current map); so E_D of the first step is
the distortion of the step itself, zero for no step, and lambda -> 0 returns the input (as the
issue asks). ``ed_reference="source"`` (E_D of the first iteration against the 3D segment's
triangles) and ``final_3d`` (one last iteration against the 3D segment) are the other
readings, measured in reports/bench/ilscm.md: they lower the conformal residual against 3D
(ear seed 1: 0.053 -> 0.018) but raise the ground-truth error inside (0.91 -> 1.82 mm; the
correct map between two identities is not conformal to either) and on the mouth the
3D-referenced first step flips at every lambda. lambda starts at
1000 and is halved (the iteration redone) whenever the step flips a triangle; iterations stop
when the largest landmark distance falls below dist0 / 250. The boundary terms keep the
starting weight mu = 1000: only the landmark pull is relaxed, so the segment's border (and
hence the map outside) cannot drift while lambda is small, and lambda -> 0 returns the input.
Written here: no library has it.

Triangles the input layout inverts (a drifted map folds the segment over itself, e.g. across
the mouth slit) have no orientation to keep, as the collapsed ones, and no shape to keep
either: E_D's rows on an inverted reference make the step keep the fold conformally, so an
input fold cannot open and the landmark pull squeezes the oriented triangles around it flat
(unseen case mouth seed 2: three triangles beside a 36-triangle fold, shrunk by the input map
to 1e-3..1.6e-2 of their 3D area share, flipped at every lambda down to 1e-6; reports/bench/ilscm.md).
Default ``inverted_ed="none"``: an inverted triangle has no E_D rows (it follows its
neighbours; the xi anchor keeps the system definite), as a collapsed one; "layout" is the
session-2 behaviour. The thesis does not treat inverted input (its input maps are
bijective). Measured alternatives, kept as options: ``backtrack`` (beyond the thesis: before
halving lambda, shorten the step to ``backtrack_factor`` of the largest flip-free one, Smith and
Schaefer 2015, taken when at least ``min_step``) does not unstick mouth seed 2: the squeezed
triangles shrink geometrically, the flip-free step with them; E_D of inverted triangles against
their 3D shape (an unfolding pull; a prototype, not kept) flipped 7 triangles at every lambda there.

Accounting: ``n_iter_`` counts accepted iterations (a redone one counts once, when it is
accepted); ``n_solves_`` counts every linear solve, redone tries included. With lambda
halved k times the landmark gap closes by about lambda / (lambda + s) per iteration (s the
stiffness E_D gives a point displacement, O(1) in these unit-free coordinates), so a case that
needs a small lambda to stay flip-free needs many iterations: that is the thesis' schedule
(lambda is never raised again), kept here.
Speed (``step_solver``): every iteration's normal matrix has the same sparsity, so it is
assembled into a fixed pattern and solved by conjugate gradients preconditioned with the
Cholesky factor of an earlier iteration's matrix, the landmark term applied low rank; CG stops
once its error estimate is a thousandth of the landmark stopping distance. A handful of CG
steps replace most factorisations. Modules: ``lscm_step`` (E_D's rows, step orientation),
``step_solver`` (assembly and solve), this one (the iteration: lambda schedule, flips, stop).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, fields
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..core.progress import Progress
from ..geometry.solve import cholmod
from .lscm_step import (complex_rows_to_real, corner_signed_areas, lscm_step_rows, lscm_step_rows_3d,
                        lscm_step_rows_complex, max_orientation_step, vertex_areas)
from .metrics import flipped, signed_areas
from .step_solver import ComplexStepSystem, ReusedFactorSolver, StepSystem

log = logging.getLogger("scan3dmm.mapping")


@lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's controller, built once: building it scans the loaded libraries (~15 ms)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@dataclass
class PointConstraints:
    """Rows sum_k w_k u_{idx_k} = target (n_c, 3) vertex ids and weights, (n_c, 2) targets."""

    idx: np.ndarray
    w: np.ndarray
    target: np.ndarray

    @staticmethod
    def empty():
        return PointConstraints(np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros((0, 2)))

    def matrix(self, n: int) -> sp.csr_matrix:
        c = len(self.idx)
        return sp.csr_matrix((self.w.ravel(), (np.repeat(np.arange(c), 3), self.idx.ravel())), shape=(c, n))

    def residual(self, U: np.ndarray) -> np.ndarray:
        if len(self.idx) == 0:
            return np.zeros(0)
        return np.linalg.norm(np.einsum("ij,ijk->ik", self.w, U[self.idx]) - self.target, axis=1)

@dataclass
class FixedTerms:
    """The terms of the normal equations that no iteration changes, in normalised coordinates:
    ``G`` the landmark rows (lam G^T G is applied low rank by the solver), ``L_mat`` its normal
    matrix (real form only), ``L_rhs`` G^T t, ``B_mat`` / ``B_rhs`` mu times the boundary
    terms' normal matrix and right-hand side (E_B + E_B*)."""

    G: sp.csr_matrix
    L_mat: sp.csr_matrix | None
    L_rhs: np.ndarray
    B_mat: sp.csr_matrix
    B_rhs: np.ndarray

    @classmethod
    def build(cls, cons: list[PointConstraints], n: int, mu: float, complex_form: bool) -> "FixedTerms":
        """``cons``: landmarks, boundary, boundary_star; ``complex_form``: z = u + i v unknowns."""
        Cl = cons[0].matrix(n)
        if complex_form:
            Cb = sp.vstack([c.matrix(n) for c in cons[1:]]).tocsr()
            zt = lambda c: c.target[:, 0] + 1j * c.target[:, 1]  # noqa: E731
            return cls(Cl, None, Cl.T @ zt(cons[0]), mu * (Cb.T @ Cb).tocsr(),
                       mu * (Cb.T @ np.concatenate([zt(c) for c in cons[1:]])))
        L_mat, L_rhs = _normal_equations(cons[:1], n)
        B_mat, B_rhs = _normal_equations(cons[1:], n)
        return cls(sp.block_diag([Cl, Cl]).tocsr(), L_mat, L_rhs, mu * B_mat, mu * B_rhs)


def _normal_equations(cs: list[PointConstraints], n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """C^T C (block diagonal over u and v) and C^T t of stacked point constraints."""
    C = sp.vstack([c.matrix(n) for c in cs]).tocsr()
    rhs = np.concatenate([c.target for c in cs])
    CtC = (C.T @ C).tocsr()
    return sp.block_diag([CtC, CtC]).tocsr(), np.concatenate([C.T @ rhs[:, 0], C.T @ rhs[:, 1]])


@dataclass
class StepContext:
    """What every iteration of one ILSCM fit shares: the mesh, the orientation ``sign``, the
    triangles allowed to stay inverted (``flip_ok``: inverted or collapsed in the input), the
    fixed terms, the pattern-fixed normal matrix (``system``), the solver and its tolerance."""

    F: np.ndarray
    n: int
    complex_form: bool
    sign: float
    flip_ok: np.ndarray
    terms: FixedTerms
    system: StepSystem | ComplexStepSystem
    solver: ReusedFactorSolver
    xtol: float | None
    xi: float
    inverted_ed: str
    V3: np.ndarray | None

    def assemble(self, U, A, zf, ref3d: bool):
        """The step's normal matrix without the landmark term, from the accepted layout ``U``
        (signed areas ``A``, complex corners ``zf``): E_D's rows (against the 3D segment when
        ``ref3d``) and the xi anchor. Returns (M, diag, u_prev, rows)."""
        F = self.F
        a = vertex_areas(U, F, A)
        if self.complex_form:
            # r1 + i r2 = g . z (ComplexStepSystem)
            g = lscm_step_rows_3d(self.V3, F, self.sign) if ref3d else lscm_step_rows_complex(U, F, A, zf)
            if not ref3d:
                g = self.inverted_rows(g, A)
            diag = self.xi * a
            return self.system.matrix(g, diag), diag, U[:, 0] + 1j * U[:, 1], g
        if ref3d:
            c1, c2 = complex_rows_to_real(lscm_step_rows_3d(self.V3, F, self.sign))
        elif self.inverted_ed == "layout":
            c1, c2 = lscm_step_rows(U, F, A)
        else:
            c1, c2 = complex_rows_to_real(self.inverted_rows(lscm_step_rows_complex(U, F, A), A))
        diag = self.xi * np.concatenate([a, a])
        # lam G^T G: applied low rank by the solver
        return self.system.matrix(c1, c2, diag, 0.0), diag, np.concatenate([U[:, 0], U[:, 1]]), (c1, c2)

    def inverted_rows(self, g, A):
        """``inverted_ed="none"``: no E_D rows for the triangles the current layout inverts
        (only ones the input already inverts: an accepted step flips nothing)."""
        if self.inverted_ed == "layout":
            return g
        inv = A * self.sign < 0
        if inv.any():
            g = g.copy()
            g[inv] = 0.0
        return g

    def solve(self, M, diag, u_prev, lam: float, guess):
        """The step: (M + lam G^T G) x = xi a u_prev + lam G^T t + B_rhs."""
        t = self.terms
        return self.solver.solve(M, diag * u_prev + lam * t.L_rhs + t.B_rhs, guess, self.xtol,
                                 (t.G, lam) if t.G.shape[0] else None)

    def layout(self, x) -> np.ndarray:
        return np.stack([x.real, x.imag], axis=1) if self.complex_form else np.stack([x[:self.n], x[self.n:]], axis=1)

    def evaluate(self, x, rows):
        """Layout, its complex corners (complex form), E_D and signed areas of a solved step."""
        if self.complex_form:
            zf_new = x[self.F]              # one gather for E_D, the areas and the next rows
            return (self.layout(x), zf_new, float(np.sum(np.abs(np.einsum("ij,ij->i", rows, zf_new)) ** 2)),
                    corner_signed_areas(zf_new))
        c1, c2 = rows
        Un = self.layout(x)
        xt = x[self.system.dofs]
        return (Un, None, float(np.sum(np.einsum("ij,ij->i", c1, xt) ** 2 + np.einsum("ij,ij->i", c2, xt) ** 2)),
                signed_areas(Un, self.F))

    def new_flips(self, A) -> np.ndarray:
        """Triangles a step inverts that the input oriented."""
        return (A * self.sign <= 0) & ~self.flip_ok


@dataclass
class ILSCM:
    """The ILSCM deformation (module docstring). ``fit(U0, F, landmarks, boundary,
    boundary_star)`` sets ``uv_``, ``history_`` (one dict per tried iteration), ``n_iter_``,
    ``lambda_``, ``converged_``."""

    lambda0: float = 1000.0
    xi: float = 0.001
    mu: float = 1000.0
    stop_ratio: float = 250.0
    max_iter: int = 200
    min_lambda: float = 1e-6
    solver: str = "reuse"         # "reuse" (CG on an earlier factor) or "direct" (factorise every solve)
    backend: str = "auto"         # factorisation: "auto" (CHOLMOD if scikit-sparse is installed), "igl"
    cg_tol: float = 1e-3          # CG error bound, as a fraction of the landmark stopping distance
    refactor_after: int | None = None   # CG steps after which the factor is redone (None: 5 complex, 12 real)
    # E_D's reference in the FIRST iteration (later ones: the previous iteration's layout):
    # "input" the input layout (lambda -> 0 returns the input; default), "source" the 3D segment
    # (needs ``V3`` in fit); ``final_3d``: after the last iteration one more whose E_D is the
    # LSCM energy against the 3D segment, landmarks and cut held, kept if it flips nothing
    ed_reference: str = "input"
    final_3d: bool = False
    inverted_ed: str = "none"     # E_D of triangles the input inverts: "none" (no rows) or "layout" (session 2)
    backtrack: bool = False       # shorten a flipping step before halving lambda (beyond the thesis)
    backtrack_factor: float = 0.8  # of the largest flip-free step (Smith and Schaefer 2015; libigl SLIM)
    min_step: float = 0.5         # a shorter flip-free step is not taken: lambda is halved instead
    # progress lines while fitting (core.progress; scikit-learn's ``verbose``). Off in the speed
    # benchmark: starting and joining the heartbeat thread costs ~18 ms on the loaded machine, a
    # third of a one-iteration face edit, and the algorithm as written it is timed against has none
    verbose: bool = True
    uv_: np.ndarray | None = field(default=None, init=False)
    history_: list = field(default_factory=list, init=False)
    n_iter_: int = field(default=0, init=False)
    lambda_: float = field(default=0.0, init=False)
    converged_: bool = field(default=False, init=False)
    seconds_: float = field(default=0.0, init=False)
    n_solves_: int = field(default=0, init=False)            # linear solves, redone iterations included
    n_factorizations_: int = field(default=0, init=False)    # sparse factorisations among them (the rest: CG)
    n_cg_steps_: int = field(default=0, init=False)
    backend_: str | None = field(default=None, init=False)   # "cholmod", "igl-ldlt" or "superlu"
    unoriented_: np.ndarray | None = field(default=None, init=False)  # input triangles inverted or collapsed

    def clone(self) -> "ILSCM":
        """A fresh, unfitted copy with the same parameters (scikit-learn's ``clone``)."""
        return ILSCM(**{f.name: getattr(self, f.name) for f in fields(self) if f.init})

    def fit(self, U0: np.ndarray, F: np.ndarray, landmarks: PointConstraints, boundary: PointConstraints,
            boundary_star: PointConstraints, V3: np.ndarray | None = None) -> "ILSCM":
        """``V3``: the source segment's 3D vertices (only for ``ed_reference="source"`` or
        ``final_3d``)."""
        if self.ed_reference not in ("input", "source"):
            raise ValueError(f"ed_reference: expected 'input' or 'source', got {self.ed_reference!r}")
        if self.inverted_ed not in ("none", "layout"):
            raise ValueError(f"inverted_ed: expected 'none' or 'layout', got {self.inverted_ed!r}")
        if (self.ed_reference == "source" or self.final_3d) and V3 is None:
            raise ValueError("ILSCM: ed_reference='source' and final_3d need the 3D segment (V3)")
        # the CG vectors are just above OpenBLAS' threading threshold: on a loaded machine its
        # threads wait for each other's time slices (10 ms per dot product observed)
        with _blas_controller().limit(limits=1, user_api="blas"):
            return self._fit(U0, F, landmarks, boundary, boundary_star, V3)

    def _start(self, U, F, cons, V3) -> tuple[StepContext, float, int]:
        """The fit's shared state (``StepContext``), the starting landmark distance dist0 and
        the number of input triangles with no orientation to keep; sets ``unoriented_``."""
        n = len(U)
        # complex (Hermitian, n unknowns) when CHOLMOD is there; libigl's LDLT is real only
        complex_form = self.backend in ("auto", "cholmod") and cholmod() is not None
        terms = FixedTerms.build(cons, n, self.mu, complex_form)
        A0 = signed_areas(U, F)
        sign = 1.0 if A0.sum() >= 0 else -1.0
        dist0 = float(cons[0].residual(U).max()) if len(cons[0].idx) else 0.0
        # no solve more accurate than the edit uses: errors well below the stopping distance
        # (they do not accumulate: the boundary terms are absolute, each step restarts from
        # the accepted layout)
        xtol = self.cg_tol * dist0 / self.stop_ratio if dist0 > 0 else None
        # triangles the input already inverts, or collapses (no area, hence no orientation to
        # keep and no E_D rows: a map can send a subdivided edge's triangles onto one line),
        # cannot "flip"; counting a collapsed one would halve lambda to nothing
        collapsed = np.abs(A0) <= 1e-10 * np.abs(A0).mean()
        flips0 = set(flipped(U, F, sign).tolist()) | set(np.flatnonzero(collapsed).tolist())
        self.unoriented_ = np.array(sorted(flips0), np.int64)
        flip_ok = np.zeros(len(F), bool)
        flip_ok[list(flips0)] = True
        system = (ComplexStepSystem(F, n, terms.B_mat) if complex_form
                  else StepSystem(F, n, terms.L_mat, terms.B_mat))
        # the complex factor is cheap (14 ms on the 10K-face disk vs 28-60 ms real): refactor
        # sooner rather than run more CG steps on a staler one (fewest total solves measured)
        solver = ReusedFactorSolver(direct=self.solver == "direct", backend=self.backend,
                                    refactor_after=self.refactor_after or (5 if complex_form else 12))
        ctx = StepContext(F, n, complex_form, sign, flip_ok, terms, system, solver, xtol, self.xi, self.inverted_ed, V3)
        return ctx, dist0, len(flips0)

    def _fit(self, U0, F, landmarks, boundary, boundary_star, V3=None) -> "ILSCM":
        t0 = time.perf_counter()
        U0 = np.asarray(U0, float)
        F = np.asarray(F, np.int64)
        center = U0.mean(axis=0)
        scale = float(np.sqrt(np.abs(signed_areas(U0, F)).sum())) or 1.0
        norm = lambda X: (X - center) / scale  # noqa: E731
        U = norm(U0)
        cons = [PointConstraints(c.idx, c.w, norm(c.target)) for c in (landmarks, boundary, boundary_star)]
        ctx, dist0, n_unoriented = self._start(U, F, cons, V3)
        A = signed_areas(U, F)
        lam = float(self.lambda0)
        self.history_ = [self._record(0, lam, True, U, cons, 0.0, n_unoriented, scale)]
        self.converged_ = dist0 * scale < 1e-9
        it, n_solves, steps = 0, 0, []
        zf = (U[:, 0] + 1j * U[:, 1])[F] if ctx.complex_form else None   # the accepted layout's corners
        pr = Progress(self.max_iter, "ILSCM iterations", unit="iteration") if self.verbose else None
        while not self.converged_ and it < self.max_iter and lam >= self.min_lambda and lam > 0:
            if n_solves == 0 or self.history_[-1]["accepted"]:
                # E_D's rows and the xi anchor come from the previous accepted layout; a redone
                # iteration (halved lambda) reuses them
                M, diag, u_prev, rows = ctx.assemble(U, A, zf, ref3d=it == 0 and self.ed_reference == "source")
                # CG start: the last step repeated, scaled by how much the one before shrank
                # (at a fixed lambda the landmark gap closes geometrically)
                guess = u_prev
                if len(steps) >= 2:
                    ratio = min(1.0, np.linalg.norm(steps[-1]) / max(np.linalg.norm(steps[-2]), 1e-300))
                    guess = u_prev + ratio * steps[-1]
            x = ctx.solve(M, diag, u_prev, lam, guess)
            n_solves += 1
            Un, zf_new, e_d, An = ctx.evaluate(x, rows)
            n_new = int(np.count_nonzero(ctx.new_flips(An)))
            step = 1.0
            if n_new and self.backtrack and np.isfinite(Un).all():
                # beyond the thesis: before halving lambda, shorten the solved step to a fraction
                # of the largest flip-free one (``backtrack`` in the class docstring)
                zc0 = zf if ctx.complex_form else (U[:, 0] + 1j * U[:, 1])[F]
                zc1 = zf_new if ctx.complex_form else (Un[:, 0] + 1j * Un[:, 1])[F]
                t = self.backtrack_factor * max_orientation_step(zc0, zc1, ctx.sign, ctx.flip_ok)
                if t >= self.min_step:
                    step = t
                    x = u_prev + t * (x - u_prev)
                    Un, zf_new, e_d, An = ctx.evaluate(x, rows)
                    n_new = int(np.count_nonzero(ctx.new_flips(An)))
            if n_new or not np.isfinite(Un).all():
                self.history_.append(self._record(it + 1, lam, False, Un, cons, e_d, n_new, scale))
                self.history_[-1]["flipped"] = np.flatnonzero(ctx.new_flips(An))[:10].tolist()
                log.info("ILSCM iteration %d: lambda %.4g flips %d triangles -> halve", it + 1, lam, n_new)
                lam /= 2.0
                continue
            it += 1
            if pr is not None:
                pr.update(1, note=f"lambda {lam:.3g}")
            steps = (steps + [x - u_prev])[-2:]
            U, A, zf = Un, An, zf_new
            rec = self._record(it, lam, True, U, cons, e_d, 0, scale)
            rec["step"] = step
            self.history_.append(rec)
            log.info("ILSCM iteration %d: lambda %.4g max landmark distance %.4f (dist0 %.4f)", it, lam,
                     rec["landmark_max"], dist0 * scale)
            if rec["landmark_max"] < dist0 * scale / self.stop_ratio:
                self.converged_ = True
        if pr is not None:
            pr.close()
        if self.final_3d and it > 0:
            U, A = self._final_3d_iteration(ctx, U, A, lam, it, cons, scale)
            n_solves += 1
        self.uv_ = U * scale + center
        self.n_iter_ = it
        self.lambda_ = lam
        self.seconds_ = time.perf_counter() - t0
        self.n_solves_, self.n_factorizations_, self.n_cg_steps_ = n_solves, ctx.solver.n_factor, ctx.solver.n_cg
        self.backend_ = ctx.solver.backend_used
        return self

    def _final_3d_iteration(self, ctx: StepContext, U, A, lam, it, cons, scale):
        """``final_3d``: one more iteration, E_D against the 3D segment at the final lambda
        (landmarks and the boundary held as before); kept only if it flips nothing the input
        orients. Returns the layout and its signed areas."""
        M, diag, u_prev, _ = ctx.assemble(U, A, None, ref3d=True)
        Un = ctx.layout(ctx.solve(M, diag, u_prev, lam, u_prev))
        An = signed_areas(Un, ctx.F)
        n_new = int(np.count_nonzero(ctx.new_flips(An)))
        ok = n_new == 0 and np.isfinite(Un).all()
        rec = self._record(it + 1, lam, bool(ok), Un, cons, 0.0, n_new, scale)
        rec["final_3d"] = True
        self.history_.append(rec)
        log.info("ILSCM final iteration against 3D: %s (%d flips)", "kept" if ok else "rejected", n_new)
        return (Un, An) if ok else (U, A)

    @staticmethod
    def _record(it, lam, accepted, U, cons, e_d, flips, scale) -> dict:
        r = [c.residual(U) * scale for c in cons]
        return {"iteration": it, "lambda": lam, "accepted": accepted, "flips": flips,
                "landmark_max": float(r[0].max()) if len(r[0]) else 0.0,
                "E_L": float(np.sum(r[0] ** 2)), "E_B": float(np.sum(r[1] ** 2)), "E_B_star": float(np.sum(r[2] ** 2)),
                "E_D": e_d}
