"""Face editing by measurement (thesis sections 4.4-4.5; Ghafourzadeh et al. 2020).

The user asks for new values t_S of some measurements S. The coefficients that may move depend
on the mode (section 4.4):

* ``local``: only the coefficients of the parts the measurements belong to (the core labels of
  their landmark vertices), so the rest of the face stays put (up to the blend, eq. 4.5);
* ``global``: also every part whose selected measurement set (eq. 4.10) holds the measurement;
  those parts follow the measurement through their part binding: their coefficients are pulled
  towards the MAP change given the edit (w_p* = (B_p^T B_p + I)^-1 B_p^T dm_{S_p} / sigma, the
  selected measurements of part p that were not asked for held at dm = 0).

Correlation propagation (``correlate``, eq. 4.11): an edit df_k of f_k also asks every other
measurement f_j of the same unit with |Cor_jk| >= ``min_correlation`` (Pearson, training heads)
to change by Cor_jk df_k (soft, weight ``propagate_weight``), and moves their parts too.
The request comes first (``priority="lexicographic"``, default): the first Gauss-Newton step
solves the whole problem below (eq. E) at the start head; a later step solves eq. E again
only if that at least halves the request's error (and not in the last ``max_steps`` step),
otherwise it is a restoration step (eq. R) that goes back onto the request's manifold
m_S(w) = t_S with the least change of the propagated and held measurements and of the
coefficients, within the bounds (up to 2 restoration steps beyond ``max_steps`` while the
request's error is above 0.1 ``tol``):

    (R)  min_dw  sum_{j in S} (rho (J_j dw - (t_j - m_j(w))) / s_j)^2 + sum_{j in P} (pi J_j dw / s_j)^2
                 + sum_{j in H} (lambda J_j dw / s_j)^2 + ||dw||^2,   |w + dw| <= max_sigma

so the request is met exactly and the propagated targets as far as the request, the held
measurements and the bounds leave room (to first order after a restoration step). The eq. 4.11 targets of 5-17
measurements conflict with each other and with the held ones, so eq. E's residual stays large;
repeating eq. E at every step (``priority="weighted"``, the previous solver) overshoots on
curved measurements: on the DEV_SEED "global modes" group 14 of 300 correlated edits missed
their request by > 0.1 (chin_height 0.22 mm after step 1, 1.23 after step 2; p95 0.044, max
1.8), this way none does (p95 0.0006, max 0.001; eq. R after every first step: max 0.028, but
the propagated measurements' p95 distance to their targets 0.45 std, here 0.34, weighted 0.27).
Hand-written (a prioritised Gauss-Newton); each step is scipy's bounded least squares. Without
propagation (P empty) every step is eq. E, as before.

The selected measurements that were neither asked for nor propagated (H) are held at their
values; the change of coefficients is the smallest one that does all this, within the
plausible range |w| <= ``max_sigma``:

(E) min_w  sum_{j in S} (rho (m_j(w) - t_j) / s_j)^2 + sum_{j in P} (pi (m_j(w) - t_j) / s_j)^2
           + sum_{j in H} (lambda (m_j(w) - m_j(w0)) / s_j)^2 + ||w - w_ref||^2,  |w| <= max_sigma

(s_j the measurement's spread over the training heads; rho = ``request_weight`` = 1000 makes S
near hard constraints (a larger rho alone does not help: 1e6 leaves the same 14 misses);
pi = ``propagate_weight``, lambda = ``hold_weight``; w_ref = w0, plus the global followers' MAP
change). A bounded linear least-squares problem per step (scipy ``lsq_linear``).
``method="linear"`` (default) solves it by Gauss-Newton (at most ``max_steps``, default 3) on
the exact measurement of the *linearised blended* head V(w) = V0 + (w - w0) G
(``subspace.linear_blend_basis``: one sparse LU of the blend system, factorised when the editor
is built), with the analytic Jacobian dm/dw = dm/dP . dP/dw (``MeasurementSet.jacobian_points``,
the chain rule through the blend's landmark rows, which are linear in w): the head it returns is
exactly the one its measurements are solved on, and an edit costs a few small dense solves.
``start="binding"`` (and ``method="binding"``, the paper's linear mapping alone) takes the
learned binding (m ~= c + B w, section 4.3) as the first step instead: it maps each part's
coefficients of per-part-aligned heads to measurements and misses the blend's effect on the
landmarks (0.59 mm left after it on a DEV_SEED group, global PCA 0.12), which the Jacobian steps
then remove. By default
(``pin_blend``) the linearised blend keeps each small part's change inside its own core and
transition rings (everything else pinned, Dirichlet): the model's full blend would carry a nose
change into the eyes' and mouth's cores through their overlapping rings (the free vertices of
eyes, nose and mouth form one connected region), 5-10 % of the nose's movement on a DEV_SEED
group; pinned, a local edit of a small part moves nothing outside its rings. The facial mask's
change still carries the small parts along (they ride on the mask, the blend's boundary).
``method="refine"`` continues on the true (re-blended, eq. 4.5) head by Broyden's method: the
Jacobian starts as the linearised-blend one and gets a secant (rank-1) correction after every
blend, until every requested measurement is within ``tol`` or ``max_blends``.
Written by hand (the thesis's editing); the solver is scipy's.
"""
from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import lsq_linear

log = logging.getLogger("scan3dmm.measure")


@dataclass
class EditResult:
    weights: np.ndarray          # (K,) standardised coefficients after the edit
    vertices: np.ndarray         # (N, 3) the edited, blended head
    before: np.ndarray           # (J,) measurements of the start head
    after: np.ndarray            # (J,) measurements of the edited head
    targets: dict                # name -> requested value
    iterations: int = 0
    blends: int = 0
    seconds: float = 0.0
    converged: bool = False
    history: list = field(default_factory=list)   # max |requested error| after each blend
    start: np.ndarray | None = None                # (N, 3) the start head
    parts: tuple = ()                              # parts whose coefficients moved
    propagated: dict = field(default_factory=dict)   # eq. 4.11 targets (name -> value)
    binding_error: float = float("nan")            # max |requested error| after the linear binding step alone
    step_errors: list = field(default_factory=list)  # max |requested error| before / after each Gauss-Newton step


def parse_edit(spec: str, current: float, unit: str) -> tuple[str, float]:
    """``name=VALUE`` -> (name, target). VALUE: absolute (``52``, ``52mm``), relative
    (``+3mm``, ``-2``, ``+5deg``) or a percentage of the current value (``+10%``, ``-5%``)."""
    name, eq, val = spec.partition("=")
    name, val = name.strip(), val.strip().replace(" ", "")
    m = re.fullmatch(r"([+-]?)(\d+(?:\.\d*)?|\.\d+)(mm|deg|%)?", val)
    if not eq or not name or m is None:
        raise ValueError(f"edit {spec!r}: expected NAME=VALUE, e.g. nose_width=+3mm, mouth_width=52, "
                         "nasolabial_angle=-4deg, nose_width=+10%")
    sign, num, u = m.groups()
    x = float(num)
    if u == "%" and unit != "%" or (u == "%" and unit == "%" and sign):
        return name, current * (1.0 + (-x if sign == "-" else x) / 100.0)
    if u and u != "%" and u != unit:
        raise ValueError(f"edit {spec!r}: {name} is measured in {unit}, not {u}")
    if sign:
        return name, current + (-x if sign == "-" else x)
    return name, x


class FaceEditor:
    """Edit heads of a shape space (``PartSubspace``, ``GlobalPCASubspace``, ``LinearBasisSubspace``)
    by measurements.

    Parameters: ``space``, ``measurements`` (``MeasurementSet``), ``binding``
    (``MeasurementBinding`` fitted on the same space; its ``correlation_``, ``part_selected_`` and
    part bindings are used when present), ``hold`` (measurement names held when not asked for;
    typically the selected ones), ``mode`` ("local" or "global"; "all": every part's coefficients
    free, not a thesis mode: the benchmark's control for whole-face baselines), ``correlate`` (eq. 4.11),
    ``min_correlation``, ``propagate_weight``, ``hold_weight``, ``max_sigma``, ``tol``,
    ``max_blends``, ``method`` ("linear", "refine" or "binding"), ``priority`` ("lexicographic":
    the request first, eq. R after the first step; "weighted": eq. E at every step),
    ``request_weight`` (rho), ``pin_blend`` (default True: the
    linearised blend with each small part's change kept inside its own core and transition rings,
    ``linear_blend_basis(pin_outside=True)``; False: the model's whole blend, through which a
    nose edit also shifts the eyes and mouth).

    Built once per model and binding ("bind time"): the linearised blend basis and the landmark
    rows of it are precomputed here, so ``edit`` never factorises anything."""

    def __init__(self, space, measurements, binding, hold=(), mode: str = "local", correlate: bool = False,
                 min_correlation: float = 0.5, propagate_weight: float = 30.0, hold_weight: float = 3.0,
                 max_sigma: float = 3.0, tol: float = 0.01, max_blends: int = 8, method: str = "linear",
                 pin_blend: bool = True, start: str = "jacobian", max_steps: int = 3,
                 priority: str = "lexicographic", request_weight: float = 1000.0):
        if method not in ("linear", "refine", "binding"):
            raise ValueError(f"method {method!r}: 'linear', 'refine' or 'binding'")
        if start not in ("jacobian", "binding"):
            raise ValueError(f"start {start!r}: 'jacobian' or 'binding'")
        if mode not in ("local", "global", "all"):
            raise ValueError(f"mode {mode!r}: 'local', 'global' or 'all'")
        if priority not in ("lexicographic", "weighted"):
            raise ValueError(f"priority {priority!r}: 'lexicographic' or 'weighted'")
        self.space, self.ms, self.binding = space, measurements, binding
        self.hold = [measurements.index(h) for h in hold]
        self.mode, self.correlate = mode, bool(correlate)
        self.min_correlation, self.propagate_weight = min_correlation, propagate_weight
        self.hold_weight, self.max_sigma, self.tol = hold_weight, max_sigma, tol
        self.max_blends, self.method = max_blends, method
        self.start, self.max_steps = start, int(max_steps)
        self.priority, self.request_weight = priority, float(request_weight)
        self.scale = binding.scale_
        self.correlation = getattr(binding, "correlation_", None)
        if self.correlate and self.correlation is None:
            raise ValueError("correlate: the binding has no correlation matrix (re-run bind-measurements)")
        self.pin_blend = bool(pin_blend)
        self.V_ref, self.G = space.blend_basis(local=self.pin_blend)
        A = measurements.A
        self._dP = np.einsum("pv,kvd->kpd", A, self.G[:, measurements.vertex_ids])   # blended landmark map

    # -- linearised blended measurement model --------------------------------------------
    def _points(self, P0, w, w0):
        return P0 + np.tensordot(w - w0, self._dP, axes=1)

    def jacobian_at(self, P: np.ndarray) -> np.ndarray:
        """d m / d w (J, K) of the linearised blended head at landmark points P."""
        Jp = self.ms.jacobian_points(P)                               # (J, n_points, 3)
        return np.einsum("jpd,kpd->jk", Jp, self._dP)

    def measure(self, vertices: np.ndarray) -> np.ndarray:
        return self.ms.evaluate(vertices)

    def _linked(self, j: int, S) -> bool:
        """True when j is an index of a requested measurement or a requested index uses j
        (holding it would contradict the request)."""
        M = self.ms.measurements
        return any(k in M[j].of or j in M[k].of for k in S)

    # -- what moves ------------------------------------------------------------------------
    def propagation(self, deltas: dict) -> dict:
        """Eq. 4.11: {j: sum_k Cor_jk df_k} for measurements j (not requested, not an index of a
        requested one, same unit) with |Cor_jk| >= ``min_correlation``."""
        if not self.correlate:
            return {}
        C, M = self.correlation, self.ms.measurements
        S = list(deltas)
        out = {}
        for j in range(len(M)):
            if j in deltas or self._linked(j, S):
                continue
            ks = [k for k in S if M[k].unit == M[j].unit and abs(C[j, k]) >= self.min_correlation]
            if ks:
                out[j] = float(sum(C[j, k] * deltas[k] for k in ks))
        return out

    def plan(self, deltas: dict) -> dict:
        """The edit's sets: requested S, propagated P (eq. 4.11), parts and columns that move
        (local / global), the global followers' coefficient change ``follow`` (K,)."""
        ms, K = self.ms, self.space.n_coefficients
        prop = self.propagation(deltas)
        moving = list(deltas) + list(prop)
        follow = np.zeros(K)
        if self.space.kind != "part-based":
            return {"S": list(deltas), "P": prop, "parts": [], "cols": self.space.columns(), "follow": follow}
        own = sorted({p for j in moving for p in ms.measurements[j].parts})
        parts = list(own)
        if self.mode == "all":      # every part's coefficients free: the benchmark's control (not a thesis mode)
            parts += [p for p in self.space.names if p not in parts]
        if self.mode == "global":
            sel = getattr(self.binding, "part_selected_", {}) or {}
            pc = getattr(self.binding, "part_coef_", None)
            for d, p in enumerate(self.space.names):
                S_p = [ms.index(n) for n in sel.get(p, [])]
                hit = [j for j in S_p if j in deltas or j in prop]
                if not hit:
                    continue
                if p not in parts:
                    parts.append(p)
                if p in own or pc is None:
                    continue
                c = self.space.columns([p])
                sig = self.binding.part_sigma_[d, S_p]
                B = pc[d][S_p][:, c] / sig[:, None]
                dm = np.array([deltas.get(j, prop.get(j, 0.0)) for j in S_p]) / sig
                follow[c] = np.linalg.solve(B.T @ B + np.eye(len(c)), B.T @ dm)
        return {"S": list(deltas), "P": prop, "parts": parts, "cols": self.space.columns(parts), "follow": follow}

    def _held(self, S, P, cols, Jm) -> list:
        if len(cols) == 0:      # the edited parts have no eigenvectors (tiny groups): nothing to hold
            return []
        skip = set(S) | set(P)
        return [j for j in self.hold if j not in skip and not self._linked(j, list(skip))
                and np.abs(Jm[j, cols]).max() > 1e-9]

    # -- solver -------------------------------------------------------------------------
    def _system(self, w, w_ref, cols, S, r_S, P, r_P, H, r_H, Jm):
        rho = self.request_weight
        rows = [rho * Jm[S][:, cols] / self.scale[S, None]]
        rhs = [rho * r_S / self.scale[S]]
        if len(P):
            rows.append(self.propagate_weight * Jm[P][:, cols] / self.scale[P, None])
            rhs.append(self.propagate_weight * r_P / self.scale[P])
        if len(H):
            rows.append(self.hold_weight * Jm[H][:, cols] / self.scale[H, None])
            rhs.append(self.hold_weight * r_H / self.scale[H])
        rows.append(np.eye(len(cols)))
        rhs.append(-(w[cols] - w_ref[cols]))
        return np.vstack(rows), np.concatenate(rhs)

    def _solve(self, w, w_ref, cols, S, r_S, P, r_P, H, r_H, Jm) -> np.ndarray:
        if len(cols) == 0:      # no coefficient can move: the edit stays where it is (converged False)
            return np.zeros_like(w)
        A, b = self._system(w, w_ref, cols, S, r_S, P, r_P, H, r_H, Jm)
        lo = np.minimum(-self.max_sigma - w[cols], 0.0)
        hi = np.maximum(self.max_sigma - w[cols], 0.0)
        lo, hi = np.minimum(lo, hi - 1e-9), hi
        res = lsq_linear(A, b, bounds=(lo, hi), method="bvls")
        dw = np.zeros_like(w)
        dw[cols] = res.x
        return dw

    def edit(self, w0: np.ndarray, targets: dict, start_vertices: np.ndarray | None = None,
             diagnose: bool = False) -> EditResult:
        """Edit the head with coefficients ``w0`` (its head ``start_vertices``, default
        ``space.generate(w0)``) so the named measurements reach ``targets`` (name -> value in
        the measurement's unit). ``diagnose``: also compute, after the timed edit, the error the
        linear binding step alone would leave (``binding_error``)."""
        t0 = time.perf_counter()
        w0 = np.asarray(w0, float)
        V0 = np.asarray(start_vertices if start_vertices is not None else self.space.generate(w0), float)
        before = self.measure(V0)
        S = [self.ms.index(n) for n in targets]
        t_S = np.array([float(targets[n]) for n in targets])
        pl = self.plan({j: float(t - before[j]) for j, t in zip(S, t_S)})
        P = list(pl["P"])
        t_P = np.array([before[j] + pl["P"][j] for j in P])
        cols = pl["cols"]
        w_ref = w0 + pl["follow"]
        P0 = self.ms.points(V0)
        Jm = self.jacobian_at(P0)
        H = self._held(S, P, cols, Jm)
        err = (lambda m: float(np.abs(m[S] - t_S).max()) if len(S) else 0.0)   # noqa: E731
        solve = (lambda w, m, Jm: self._solve(w, w_ref, cols, S, t_S - m[S], P,   # noqa: E731
                                              t_P - m[P] if P else [], H, before[H] - m[H], Jm))
        # the start: the global followers' MAP change (w_ref), within the plausible range
        w = np.clip(w_ref, -self.max_sigma, self.max_sigma)
        w_start = w
        Pw = self._points(P0, w, w0)
        m = self.ms.evaluate_points(Pw)
        steps, binding_error = [err(m)], float("nan")
        if self.start == "binding" or self.method == "binding":
            # the learned linear binding (the paper's mapping) as the first step
            w = w + solve(w, m, self.binding.coef_)
            Pw = self._points(P0, w, w0)
            m = self.ms.evaluate_points(Pw)
            binding_error = err(m)
            steps.append(binding_error)
        if self.method != "binding":
            # Gauss-Newton on the linearised blended head: dm/dw = dm/dP (analytic,
            # MeasurementSet.jacobian_points) . dP/dw (the blend's landmark rows, linear)
            lexicographic = bool(P) and self.priority == "lexicographic"
            for gn in range(self.max_steps + (2 if lexicographic else 0)):   # up to 2 more restorations
                if steps[-1] < 0.1 * self.tol:
                    break
                if not np.array_equal(w, w0):
                    Jm = self.jacobian_at(Pw)
                dw = None
                if lexicographic and gn > 0:
                    if gn < self.max_steps - 1:      # eq. E again while it contracts the request's error
                        dw = solve(w, m, Jm)
                        if err(self.ms.evaluate_points(self._points(P0, w + dw, w0))) > 0.5 * steps[-1]:
                            dw = None
                    if dw is None:
                        # restoration (eq. R): back onto m_S(w) = t_S with the least change of the
                        # propagated and held measurements (their rows, right-hand side 0) and of w
                        dw = self._solve(w, w, cols, S, t_S - m[S], P, np.zeros(len(P)), H, np.zeros(len(H)), Jm)
                else:
                    dw = solve(w, m, Jm)
                w = w + dw
                Pw = self._points(P0, w, w0)
                m = self.ms.evaluate_points(Pw)
                steps.append(err(m))
                if np.abs(dw).max() < 1e-6:
                    break
        moved = np.flatnonzero(w != w0)     # a local edit moves few columns: sum only those of G
        V = V0 + np.tensordot((w - w0)[moved], self.G[moved], axes=1)
        after = self.measure(V)
        blends, iters = 0, len(steps) - 1
        hist = [float(np.abs(after[S] - t_S).max())]
        if self.method == "refine":
            # Broyden on the true blended head: start from the linearised-blend Jacobian,
            # correct it after every blend by the secant condition along the step
            Jb = self.jacobian_at(self.ms.points(V))
            # detail of the start head the model does not represent rides along unchanged
            detail = 0.0 if start_vertices is None else V0 - self.space.generate(w0)
            blends = 0 if start_vertices is None else 1
            new = self.measure(V := self.space.generate(w) + detail)
            blends += 1
            dw = w - w0
            Jb += np.outer(new - before - Jb @ dw, dw) / max(float(dw @ dw), 1e-12)
            after = new
            hist.append(float(np.abs(after[S] - t_S).max()))
            while hist[-1] > self.tol and blends < self.max_blends:
                dw = self._solve(w, w_ref, cols, S, t_S - after[S], P, t_P - after[P] if P else [], H,
                                 before[H] - after[H], Jb)
                w = w + dw
                iters += 1
                V = self.space.generate(w) + detail
                new = self.measure(V)
                Jb += np.outer(new - after - Jb @ dw, dw) / max(float(dw @ dw), 1e-12)
                after = new
                blends += 1
                hist.append(float(np.abs(after[S] - t_S).max()))
                log.debug("edit: blend %d, max requested error %.4f", blends, hist[-1])
        seconds = time.perf_counter() - t0
        if diagnose and np.isnan(binding_error):
            # what the paper's linear binding step alone would reach from the same start (not timed)
            wb = w_start + solve(w_start, self.ms.evaluate_points(self._points(P0, w_start, w0)), self.binding.coef_)
            binding_error = err(self.ms.evaluate_points(self._points(P0, wb, w0)))
        res = EditResult(weights=w, vertices=V, before=before, after=after, targets=dict(targets), iterations=iters,
                         blends=blends, seconds=seconds, converged=hist[-1] <= self.tol, history=hist,
                         start=V0, parts=tuple(pl["parts"]),
                         propagated={self.ms.names[j]: float(t) for j, t in zip(P, t_P)}, binding_error=binding_error,
                         step_errors=steps)
        return res

    def direction(self, name: str, w0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(dw (K,), dV (N, 3)): the linear edit per unit of measurement ``name`` from ``w0``
        (default the mean): the unbounded solution of the edit problem above, linearised at w0,
        for a change of +1 (mm, deg or %) of the measurement, with this editor's mode,
        correlation propagation and held set. The head moves by t * dV for a change t."""
        K = self.space.n_coefficients
        w0 = np.zeros(K) if w0 is None else np.asarray(w0, float)
        j = self.ms.index(name)
        pl = self.plan({j: 1.0})
        P = list(pl["P"])
        cols = pl["cols"]
        P0 = self.ms.points(self.V_ref + np.tensordot(w0, self.G, axes=1))
        Jm = self.jacobian_at(P0)
        H = self._held([j], P, cols, Jm)
        A, b = self._system(np.zeros(K), pl["follow"], cols, [j], np.ones(1), P,
                            np.array([pl["P"][i] for i in P]), H, np.zeros(len(H)), Jm)
        dw = np.zeros(K)
        if len(cols):
            dw[cols] = np.linalg.lstsq(A, b, rcond=None)[0]
        return dw, np.tensordot(dw, self.G, axes=1)


def edit_metrics(res: EditResult, ms, hold=(), label: np.ndarray | None = None, part_names=None,
                 region: np.ndarray | None = None) -> dict:
    """Accuracy of an edit: requested vs achieved change, drift of the other (held) measurements,
    plausibility (max |w|), mean displacement inside / outside the edited measurements' parts
    (cores from ``label``) over the vertices in ``region`` (e.g. the face), mm."""
    S = [ms.index(n) for n in res.targets]
    t = np.array([res.targets[n] for n in res.targets])
    M = ms.measurements
    prop = {ms.index(n) for n in getattr(res, "propagated", {})}
    others = [j for j in (ms.index(h) for h in hold) if j not in S and j not in prop
              and not any(k in M[j].of or j in M[k].of for k in S)]
    out = {"requested": {ms.names[j]: float(t[i] - res.before[j]) for i, j in enumerate(S)},
           "achieved": {ms.names[j]: float(res.after[j] - res.before[j]) for j in S},
           "max_error": float(np.abs(res.after[S] - t).max()),
           "max_drift_held": float(np.abs(res.after[others] - res.before[others]).max()) if others else 0.0,
           "max_abs_weight": float(np.abs(res.weights).max()), "seconds": res.seconds, "blends": res.blends,
           "converged": bool(res.converged)}
    if label is not None and res.start is not None:
        parts = {p for j in S for p in ms.measurements[j].parts}
        inside = np.isin(label, [list(part_names).index(p) for p in parts])
        region = np.ones(len(label), bool) if region is None else np.asarray(region, bool)
        disp = np.linalg.norm(res.vertices - res.start, axis=1)
        out["displacement_inside_mm"] = float(disp[inside & region].mean()) if (inside & region).any() else 0.0
        out["displacement_outside_mm"] = float(disp[~inside & region].mean()) if (~inside & region).any() else 0.0
    return out
