"""Binding anthropometric measurements to the model's coefficients, and choosing the ones that
help (thesis section 4.3; Ghafourzadeh et al. 2020).

Binding (after Allen et al. 2003 and Blanz & Vetter 1999's attribute mapping): over the
training heads, every measurement m_j is regressed linearly on the standardised coefficients
of the part(s) it belongs to,

    m_j ~= c_j + b_j . w_{P(j)},

with ridge regularisation chosen by leave-one-out cross validation (scikit-learn ``RidgeCV``) on
the unwhitened scores (see ``MeasurementBinding.fit``), so few heads and many coefficients do
not over-fit. Quality on held-out heads: R^2 and RMSE per
measurement (``score``).

Selection (``MeasurementSelector``): which measurements are worth offering as controls. A
measurement is a candidate when the binding predicts it on the validation heads (R^2 >=
``min_r2``); then greedy forward selection adds, one at a time, the candidate that most lowers
the validation reconstruction error when the selected measurements are used as constraints:
the MAP coefficients given measurements m_S,

    w* = argmin_w sum_{j in S} ((c_j + b_j . w - m_j) / sigma_j)^2 + ||w||^2,

(sigma_j the binding's residual std; closed form), reconstruct the face, compare with the
head's own model reconstruction (median over heads of the mean face-vertex distance, mm).
Selection stops when a step gains less than ``tol`` (relative) or no candidate is left.
Written by hand: the selection criterion is the thesis's idea; regression is scikit-learn's.
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger("scan3dmm.measure")


def r2_rmse(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column R^2 (sklearn ``r2_score``, raw values) and RMSE."""
    from sklearn.metrics import r2_score

    r2 = r2_score(y_true, y_pred, multioutput="raw_values") if len(y_true) > 1 else np.full(y_true.shape[1], np.nan)
    return np.asarray(r2, float), np.sqrt(((y_true - y_pred) ** 2).mean(axis=0))


class MeasurementBinding:
    """Linear map from coefficients to measurements, per measurement on its parts' columns.

    Parameters: ``alphas`` (ridge grid for ``RidgeCV``). After ``fit(W, M, columns)``:
    ``coef_`` (J, K) (zero outside a measurement's parts), ``intercept_`` (J,), ``alpha_`` (J,),
    ``sigma_`` (J,) residual std (leave-one-out), ``mean_``/``scale_`` (J,) of the training
    measurements."""

    def __init__(self, alphas=tuple(np.logspace(-4, 3, 15))):
        self.alphas = alphas

    def fit(self, W: np.ndarray, M: np.ndarray, columns: list[np.ndarray], std: np.ndarray | None = None
            ) -> "MeasurementBinding":
        """``W`` (H, K) standardised coefficients, ``M`` (H, J), ``columns[j]`` the columns of
        measurement j's parts, ``std`` (K,) the eigenvectors' standard deviations (mm).

        The regression runs on the *unwhitened* scores w * std (rescaled by their largest std):
        when a part keeps all H-1 eigenvectors of H training heads the whitened scores form a
        regular simplex (every pair of heads equally far apart) and carry no information to
        regress on; the unwhitened scores keep the heads' true geometry."""
        from sklearn.linear_model import RidgeCV

        W, M = np.asarray(W, float), np.asarray(M, float)
        if len(W) < 3:
            raise ValueError(f"binding needs at least 3 training heads, got {len(W)}")
        J, K = M.shape[1], W.shape[1]
        std = np.ones(K) if std is None else np.asarray(std, float)
        self.coef_, self.intercept_ = np.zeros((J, K)), np.zeros(J)
        self.alpha_, self.sigma_ = np.zeros(J), np.zeros(J)
        self.columns_ = [np.asarray(c, int) for c in columns]
        self.mean_, self.scale_ = M.mean(0), np.maximum(M.std(0), 1e-6)
        for j in range(J):
            c = self.columns_[j]
            if len(c) == 0:
                # the measurement's parts kept no eigenvector (a small group): nothing to regress
                # on, so the binding predicts the training mean with the training spread
                self.sigma_[j] = self.scale_[j]
                continue
            f = std[c] / std[c].max()                   # score scaling, relative
            reg = RidgeCV(alphas=self.alphas, store_cv_results=True).fit(W[:, c] * f, M[:, j])
            self.coef_[j, c], self.intercept_[j], self.alpha_[j] = reg.coef_ * f, reg.intercept_, reg.alpha_
            loo = reg.cv_results_[:, list(self.alphas).index(reg.alpha_)]
            self.sigma_[j] = max(float(np.sqrt(loo.mean())), 1e-3 * self.scale_[j])
        # leave-one-out R^2 on the training heads: the quality figure when there are too few
        # validation heads for a stable one
        self.r2_loo_ = 1.0 - self.sigma_ ** 2 / self.scale_ ** 2
        return self

    def predict(self, W: np.ndarray) -> np.ndarray:
        return np.atleast_2d(W) @ self.coef_.T + self.intercept_

    def score(self, W: np.ndarray, M: np.ndarray) -> dict:
        r2, rmse = r2_rmse(np.asarray(M, float), self.predict(W))
        return {"r2": r2, "rmse": rmse}

    def map_coefficients(self, S: list[int], M_S: np.ndarray) -> np.ndarray:
        """MAP coefficients (H, K) given measurements ``M_S`` (H, |S|) of the measurements S."""
        B = self.coef_[S] / self.sigma_[S, None]
        r = (np.atleast_2d(M_S) - self.intercept_[S]) / self.sigma_[S]
        G = B.T @ B + np.eye(B.shape[1])
        return np.linalg.solve(G, B.T @ r.T).T


class MeasurementSelector:
    """Greedy forward selection of measurements (see module docstring).

    Parameters: ``min_r2`` (candidate threshold on validation R^2), ``tol`` (stop when the relative
    error decrease of a step is below this), ``max_selected``. After ``fit``: ``selected_``
    (indices, in order), ``history_`` (one dict per step: measurement, error_mm, gain), ``r2_``."""

    def __init__(self, min_r2: float = 0.5, tol: float = 0.01, max_selected: int | None = None):
        self.min_r2 = min_r2
        self.tol = tol
        self.max_selected = max_selected

    def fit(self, binding: MeasurementBinding, W_val: np.ndarray, M_val: np.ndarray, basis: np.ndarray,
            names: list[str], candidates=None, r2=None) -> "MeasurementSelector":
        """``basis`` (K, n, 3): coefficient -> vertex displacement (the reconstruction) over the
        vertices the error is measured on; ``candidates`` limits the measurements considered;
        ``r2`` overrides the validation R^2 (e.g. leave-one-out when validation heads are few)."""
        W_val, M_val = np.asarray(W_val, float), np.asarray(M_val, float)
        Bf = basis.reshape(len(basis), -1)
        self.r2_ = binding.score(W_val, M_val)["r2"] if r2 is None else np.asarray(r2, float)

        def error(S):
            W = binding.map_coefficients(S, M_val[:, S]) if S else np.zeros_like(W_val)
            D = ((W - W_val) @ Bf).reshape(len(W), -1, 3)
            return float(np.median(np.linalg.norm(D, axis=-1).mean(1)))

        pool = range(len(names)) if candidates is None else candidates
        cand = [j for j in pool if np.isfinite(self.r2_[j]) and self.r2_[j] >= self.min_r2]
        self.candidates_ = list(cand)
        S, err = [], error([])
        self.history_ = [{"step": 0, "measurement": "(none: mean face)", "error_mm": err, "gain_mm": 0.0}]
        log.info("select: %d candidates (validation R^2 >= %.2f), mean-face error %.3f mm", len(cand), self.min_r2, err)
        while cand and (self.max_selected is None or len(S) < self.max_selected):
            errs = [error(S + [j]) for j in cand]
            i = int(np.argmin(errs))
            gain = err - errs[i]
            if gain < self.tol * err:
                break
            S.append(cand.pop(i))
            err = errs[i]
            self.history_.append({"step": len(S), "measurement": names[S[-1]], "error_mm": err, "gain_mm": gain})
            log.info("select: step %d + %s -> %.3f mm (gain %.3f)", len(S), names[S[-1]], err, gain)
        self.selected_ = S
        return self


def select_per_part(binding: MeasurementBinding, space, ms, W_val: np.ndarray, M_val: np.ndarray, label: np.ndarray,
                    face_mask: np.ndarray, min_r2: float = 0.5, tol: float = 0.01, min_val: int = 8) -> dict:
    """Greedy selection run per part: candidates are the measurements touching the part, the
    error is over the part's core vertices (the mask's on the face only, so the scalp does not
    dominate). R^2 is the validation one with >= ``min_val`` validation heads, else the
    training leave-one-out one. Returns ``{"selected": [names], "r2": (J,), "r2_source",
    "per_part": {part: MeasurementSelector}}``."""
    use_val = len(W_val) >= min_val
    r2 = binding.score(W_val, M_val)["r2"] if use_val else binding.r2_loo_
    per, selected = {}, []
    names = list(getattr(space, "names", ["global"]))
    label = np.asarray(label)
    for d, part in enumerate(names):
        verts = np.flatnonzero((label == d) & (face_mask | (label != len(names) - 1))) if len(names) > 1 \
            else np.flatnonzero(face_mask)
        cand = [j for j, m in enumerate(ms.measurements) if len(names) == 1 or part in m.parts]
        _, basis = space.landmark_map(verts)
        sel = MeasurementSelector(min_r2, tol).fit(binding, W_val, M_val, basis, ms.names, cand, r2)
        per[part] = sel
        selected += [ms.names[j] for j in sel.selected_ if ms.names[j] not in selected]
    return {"selected": selected, "r2": r2, "r2_source": "validation" if use_val else "leave-one-out (train)",
            "per_part": per}
