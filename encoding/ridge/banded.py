"""Banded ridge: one model over several feature spaces, a penalty per space and voxel chosen by CV.

Over 450 lines: one estimator, its candidate weightings, per-fold scores and calibration, which share one fold loop.

The joint model of spaces ``X_1 .. X_S`` predicts ``sum_i Z_i w_i`` with a
ridge penalty ``lambda_i ||w_i||^2`` per space. In the dual form this is kernel
ridge on the weighted kernel ``sum_i gamma_i K_i`` (``K_i = Z_i Z_i^T`` of
z-scored features) with one penalty ``alpha``: ``lambda_i = alpha / gamma_i``.
As himalaya's ``MultipleKernelRidgeCV(solver="random_search")``:

* **Random search over the simplex.** ``n_iter`` candidate weights ``gamma``
  (rows summing to 1; the first is equal weights, the others Dirichlet samples
  cycling through ``concentration``), or the candidates themselves. For each
  candidate the weighted kernel goes through :func:`encoding.ridge.dual_bases`
  and :func:`encoding.ridge.cv_scores` on the folds of
  :func:`encoding.ridge.kfold_splits`: every alpha of the grid from one
  eigendecomposition per fold (and the alpha components of
  :class:`encoding.ridge.AlphaComponents`, so one product per fold serves all
  alphas).
* **Choice per voxel.** A candidate's score is the best fold-mean CV score
  over the alpha grid: ``scoring="r2"`` (the default; squared loss, himalaya's
  default for this solver) or ``"r"`` (Pearson r, blind to the predictions'
  scale). Tie rule, for alphas and candidates alike: scores within the compute
  dtype's epsilon of the best are ties, and ties go to the more regularised
  choice, the one with the fewest effective degrees of freedom ``sum_k s_k /
  (s_k + alpha)`` (``s_k`` the eigenvalues of the candidate's weighted kernel,
  averaged over the folds); among one candidate's alphas, the largest alpha.
  (himalaya keeps the first of near-equal candidates.)
* **Log weights.** ``deltas_[i, v] = log(gamma_iv / alpha_v)``: the model is
  kernel ridge with penalty 1 on ``sum_i exp(deltas_i) K_i``, himalaya's
  ``deltas_``. A space with weight 0 has ``deltas_ = -inf``.
* **Kernels, never a concatenation.** Each space is z-scored with its training
  statistics and reduced to its n x n kernel chunk by chunk
  (:func:`encoding.ridge.zscore_kernel`), so spaces may be memory maps of a
  feature store; only the S kernels are held. New data is z-scored with the
  training statistics and clipped as in ``RidgeCV``.
* **Intercept.** Kernels are centred by the training rows (inside each fold
  by the fold's rows), so each space's contribution has training mean 0 and
  ``intercept_`` is the training mean of ``Y``, which belongs to no space.
  ``predict(X, split=True)`` gives the S contributions, (S, n, V), whose sum
  plus ``intercept_`` is ``predict(X)``.
* **Calibration** (``calibrate=True``, the default). At fMRI-like SNR the
  chosen fit's predictions are spread too wide: of many near-equal
  candidates the search keeps the one that fitted the folds' noise best
  (measured on the ``small`` preset: median test slope 0.70 in V3, where
  the chosen fits' own CV slope is 0.95). Each voxel's predictions are
  therefore multiplied by its held-out slope (``cv_slopes_``), clipped to
  [0, 1] (``calibration_``): for each fold in turn, the choice is made on
  the other folds' scores and its predictions on that fold are compared with
  the responses there; the least-squares slope pools the folds. So the slope
  is measured on responses the choice did not see, and the test set sees
  none of it. (Tried and dropped: shrinking each voxel's slope toward its
  ROI's pooled slope, empirical-Bayes or fully: no ROI's test slope moved
  toward 1 by more than its sampling error, and R^2 fell in V3 and LO.) It scales
  every space's contribution alike, so the weights ``deltas_`` and the
  shares of a partition are unchanged; ``calibrate=False`` gives himalaya's
  model.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as _sparse
import torch
from sklearn.base import BaseEstimator, MultiOutputMixin, RegressorMixin
from sklearn.utils.validation import validate_data

from encoding.stats import pearson_r

from .bases import dual_bases, kfold_splits
from .estimator import NotFittedError, check_2d, check_alphas, check_finite, column_means
from .kernels import to_torch, cross_kernel, zscore_kernel
from .scores import voxel_batches, check_scoring, cv_scores, most_regularised, refit, tie_tolerance


def dirichlet_candidates(n_iter: int, n_spaces: int, concentration=(0.1, 1.0), random_state=0) -> np.ndarray:
    """``n_iter`` space weights on the simplex, (n_iter, n_spaces), as himalaya's random search draws them.

    The first row is equal weights; the others are Dirichlet samples whose
    concentration cycles through ``concentration`` (0.1 favours a few spaces,
    1 is uniform on the simplex, ``inf`` gives equal weights).
    """
    if int(n_iter) < 1 or int(n_spaces) < 1:
        raise ValueError(f"n_iter and n_spaces must be >= 1, got {n_iter} and {n_spaces}")
    rng = np.random.default_rng(random_state)
    conc = np.atleast_1d(np.asarray(concentration, dtype=np.float64))
    rows = []
    for i in range(int(n_iter)):
        c = conc[i % len(conc)]
        rows.append(np.full(n_spaces, 1.0 / n_spaces) if np.isinf(c) else rng.dirichlet(np.full(n_spaces, c)))
    gammas = np.array(rows)
    gammas[0] = 1.0 / n_spaces
    return gammas


def _check_candidates(n_iter, n_spaces: int, concentration, random_state) -> np.ndarray:
    """The candidate weights: drawn (``n_iter`` an int) or given ((n_iter, n_spaces), >= 0, no zero row)."""
    if isinstance(n_iter, (int, np.integer)) and not isinstance(n_iter, bool):
        return dirichlet_candidates(int(n_iter), n_spaces, concentration, random_state)
    gammas = np.asarray(n_iter, dtype=np.float64)
    if gammas.ndim != 2 or gammas.shape[1] != n_spaces or gammas.shape[0] == 0:
        raise ValueError(f"n_iter must be an int or an array of shape (n_candidates, {n_spaces}), got {gammas.shape}")
    if not np.isfinite(gammas).all() or (gammas < 0).any() or (gammas.sum(1) <= 0).any():
        raise ValueError("candidate weights must be finite, >= 0, with at least one > 0 per row")
    return gammas


@dataclass
class SpaceKernels:
    """Each space's z-scoring statistics and its training kernel.

    Attributes
    ----------
    means, scales : list of ndarray of shape (p_i,)
    kernels : list of Tensor of shape (n, n)
    """

    means: list[np.ndarray]
    scales: list[np.ndarray]
    kernels: list[torch.Tensor]

    def combine(self, weights) -> torch.Tensor:
        """``sum_i weights[i] K_i``."""
        K = torch.zeros_like(self.kernels[0])
        for w, Ki in zip(np.asarray(weights, dtype=np.float64), self.kernels):
            if w != 0:
                K.add_(Ki, alpha=float(w))
        return K


def _space_kernels(spaces, chunk_size=None, *, device="cpu", dtype=torch.float32, progress=None) -> SpaceKernels:
    """Z-score every space (n, p_i) with its own statistics and form its kernel, ``chunk_size`` columns at a time."""
    parts = [zscore_kernel(X, chunk_size, device=device, dtype=dtype, progress=progress) for X in spaces]
    return SpaceKernels([z.mean for z in parts], [z.scale for z in parts], [z.kernel for z in parts])


@dataclass
class RandomSearch:
    """The outcome of the random search.

    Attributes
    ----------
    scores : ndarray of shape (n_candidates, V)
        Per candidate, the fold-mean CV score at its best alpha (himalaya's ``cv_scores_``).
    alpha_index : ndarray of int, shape (n_candidates, V)
        That best alpha, per candidate.
    best : ndarray of int, shape (V,)
        The chosen candidate per voxel.
    fold_sums : ndarray of shape (2, n_folds, V)
        Per fold ``k``, the sums ``p.y`` and ``p.p`` of the held-out responses
        and predictions of the choice made without fold ``k``
        (:func:`random_search_cv`, :func:`held_out_slopes`).
    """

    scores: np.ndarray
    alpha_index: np.ndarray
    best: np.ndarray
    fold_sums: np.ndarray

    @property
    def cv_scores(self) -> np.ndarray:
        return self.scores[self.best, np.arange(self.best.size)]

    @property
    def best_alpha_index(self) -> np.ndarray:
        return self.alpha_index[self.best, np.arange(self.best.size)]


def _degrees_of_freedom(bases, alphas) -> np.ndarray:
    """Effective degrees of freedom ``sum_k s_k / (s_k + alpha)`` (A,) of kernel ridge, averaged over the folds' bases."""
    alphas = np.asarray(alphas, dtype=np.float64)
    dof = [(s[:, None] / (s[:, None] + alphas[None, :])).sum(0)
           for s in (b.eigenvalues.double().cpu().numpy() for b in bases)]
    return np.mean(dof, axis=0)


def random_search_cv(kernels: SpaceKernels, Y, candidates, alphas, splits, *, y_mean=None, voxel_batch=None,
                     device="cpu", dtype=torch.float32, progress=None, scoring="r2") -> RandomSearch:
    """CV scores of every candidate weighting and alpha, each voxel's choice, and its held-out slope.

    The choice: module docstring. The slope: for each fold ``k`` in turn, the
    choice made by the same rule on the other folds' scores alone, and the sums
    ``p.y``, ``p.p`` of that choice on fold ``k``; pooled over ``k``,
    ``sum p.y / sum p.p`` is the slope of held-out responses on predictions
    of a choice that never saw them (the selection's optimism included, which
    the slope at the all-fold choice would hide). Identical candidate rows are
    scored once.
    """
    V = Y.shape[1]
    tol = tie_tolerance(dtype)
    unique, inverse = np.unique(np.asarray(candidates), axis=0, return_inverse=True)
    F, U = len(splits), len(unique)
    scores = np.empty((U, V))
    alpha_index = np.empty((U, V), dtype=np.int64)
    dof = np.empty((U, V))
    # per candidate and left-out fold k: the score on the other folds at their best alpha, its dof, fold k's sums
    rest_score, rest_dof, rest_cross, rest_pp = (np.empty((U, F, V)) for _ in range(4))
    order = -np.asarray(alphas, dtype=np.float64)
    columns = np.arange(V)
    for u, gamma in enumerate(unique):
        bases = dual_bases(kernels.combine(gamma), splits)
        cv = cv_scores(bases, Y, alphas, y_mean=y_mean, voxel_batch=voxel_batch, device=device, dtype=dtype,
                       progress=progress, scoring=scoring, sums=True)
        dof_alpha = _degrees_of_freedom(bases, alphas)
        total = cv.scores.sum(0)  # (A, V)
        mean = total / F
        alpha_index[u] = most_regularised(mean, order, tol)
        scores[u] = mean[alpha_index[u], columns]
        dof[u] = dof_alpha[alpha_index[u]]
        for k in range(F):
            rest = (total - cv.scores[k]) / max(F - 1, 1)
            a = most_regularised(rest, order, tol)
            rest_score[u, k], rest_dof[u, k] = rest[a, columns], dof_alpha[a]
            rest_cross[u, k], rest_pp[u, k] = cv.cross[k, a, columns], cv.pp[k, a, columns]
    inverse = inverse.ravel()
    scores, alpha_index, dof = scores[inverse], alpha_index[inverse], dof[inverse]
    fold_sums = np.empty((2, F, V))
    for k in range(F):
        chosen = most_regularised(rest_score[inverse, k], rest_dof[inverse, k], tol)
        fold_sums[0, k] = rest_cross[inverse, k][chosen, columns]
        fold_sums[1, k] = rest_pp[inverse, k][chosen, columns]
    return RandomSearch(scores, alpha_index, most_regularised(scores, dof, tol), fold_sums)


def held_out_slopes(fold_sums: np.ndarray) -> np.ndarray:
    """Each voxel's held-out slope (V,), ``sum_k p.y / sum_k p.p`` of the folds' sums (2, F, V); 0 where the
    predictions are 0."""
    cross, pp = np.asarray(fold_sums[0], dtype=np.float64).sum(0), np.asarray(fold_sums[1], dtype=np.float64).sum(0)
    return np.divide(cross, pp, out=np.zeros_like(pp), where=pp > 0)


def calibration_factor(slopes: np.ndarray) -> np.ndarray:
    """The factor each voxel's predictions are multiplied by: its held-out slope clipped to [0, 1] (module
    docstring)."""
    return np.clip(slopes, 0.0, 1.0)


def _refit_banded(kernels: SpaceKernels, Y, candidates, search: RandomSearch, alphas, *, y_mean, voxel_batch=4096,
                 device="cpu", dtype=torch.float32, progress=None) -> np.ndarray:
    """Dual coefficients (n, V) on all training rows, each voxel at its chosen weights and alpha.

    Voxels are grouped by chosen candidate: one eigendecomposition of the
    centred weighted kernel per group, then :func:`encoding.ridge.refit`.
    The coefficients are those of penalty ``alpha`` on ``sum_i gamma_i K_i``.
    """
    n, V = Y.shape
    out = np.empty((n, V), dtype=np.float64 if dtype == torch.float64 else np.float32)
    alpha_index = search.best_alpha_index
    for c in np.unique(search.best):
        voxels = np.flatnonzero(search.best == c)
        full = dual_bases(kernels.combine(candidates[c]), [(None, None)])[0]
        Yg = Y[:, voxels] if len(voxels) < V else Y
        out[:, voxels] = refit(full, Yg, alphas, alpha_index[voxels], shared=False, y_mean=y_mean[voxels],
                               voxel_batch=voxel_batch, device=device, dtype=dtype, progress=progress)
    return out


def _is_space_collection(X) -> bool:
    """A mapping of spaces, or a list or tuple of 2-D arrays (not one array given as nested lists)."""
    if _sparse.issparse(X):  # a DOK matrix is a dict
        return False
    return isinstance(X, Mapping) or (isinstance(X, (list, tuple)) and len(X) > 0
                                      and all(np.ndim(x) == 2 for x in X))


def _as_spaces(X, groups, names=None):
    """``(names, arrays)``: the spaces of ``X`` (a mapping or sequence of 2-D arrays, or one array cut by ``groups``)."""
    if isinstance(X, Mapping) and _is_space_collection(X):
        keys = list(X) if names is None else list(names)
        missing = [k for k in keys if k not in X]
        if missing or (names is not None and len(X) != len(keys)):
            raise ValueError(f"X must hold the spaces {keys}, got {list(X)}")
        return keys, [check_2d(X[k], f"X[{k!r}]") for k in keys]
    if _is_space_collection(X):
        arrays = [check_2d(x, f"X[{i}]") for i, x in enumerate(X)]
        return [f"space{i}" for i in range(len(arrays))] if names is None else list(names), arrays
    X = check_2d(X, "X")
    if groups is None:
        return ["space0"] if names is None else list(names), [X]
    labels = np.asarray(groups)
    if labels.shape != (X.shape[1],):
        raise ValueError(f"groups must give one label per feature ({X.shape[1]}), got shape {labels.shape}")
    order = list(dict.fromkeys(labels.tolist()))  # first appearance
    arrays = []
    for label in order:
        cols = np.flatnonzero(labels == label)
        contiguous = cols[-1] - cols[0] + 1 == len(cols)
        arrays.append(X[:, cols[0] : cols[-1] + 1] if contiguous else X[:, cols])  # a view when contiguous
    return [str(label) for label in order] if names is None else list(names), arrays


class BandedRidgeCV(MultiOutputMixin, RegressorMixin, BaseEstimator):
    """Ridge over several feature spaces with a penalty per space and voxel, chosen by random-search CV.

    See the module docstring for the protocol. A scikit-learn estimator,
    multi-target only as :class:`encoding.ridge.RidgeCV`; :meth:`score` is the
    per-voxel Pearson r (V,).

    Parameters
    ----------
    n_iter : int or array of shape (n_candidates, n_spaces), default 20
        Number of candidate space weightings (drawn by
        :func:`dirichlet_candidates`), or the candidates (rows of weights >= 0).
    cv : int or iterable of (train, test) index arrays, default 5
        As ``RidgeCV``: contiguous ``KFold`` folds, or the folds.
    alphas : array-like of shape (A,), optional
        Penalty grid for the weighted kernel; default
        :func:`encoding.ridge.default_alphas`.
    groups : array-like of shape (p,), optional
        When ``X`` is one array: each feature's space label (spaces in order of
        first appearance). Unused when ``X`` is a mapping or list of spaces.
    concentration : float or tuple of float, default (0.1, 1.0)
        Dirichlet concentrations the drawn candidates cycle through.
    random_state : int or None, default 0
        Seed of the drawn candidates.
    scoring : {"r2", "r"}, default "r2"
        The CV score that chooses each voxel's weights and alpha (module
        docstring, with the tie rule): R^2 of the held-out predictions, or
        their Pearson r. :meth:`score` is the Pearson r either way.
    calibrate : bool, default True
        Multiply each voxel's predictions by its held-out slope clipped to
        [0, 1] (module docstring); False leaves them as the ridge gives them.
    device : str, default "cpu"
    chunk_size : int or None, default 8192
        Feature columns read and z-scored at a time.
    voxel_batch : int or None
        As ``RidgeCV``.
    progress : bool or None
        tqdm progress bars (None: only on a terminal).

    Attributes
    ----------
    spaces_ : list of str
        Space names (a mapping's keys; ``space0``.. for a list; group labels).
    candidates_ : ndarray of shape (n_candidates, n_spaces)
    deltas_ : ndarray of shape (n_spaces, V)
        ``log(gamma / alpha)`` at each voxel's choice (himalaya's ``deltas_``).
    weights_ : ndarray of shape (n_spaces, V)
        The chosen ``gamma`` (rows of ``candidates_``).
    best_alphas_ : ndarray of shape (V,)
    cv_scores_ : ndarray of shape (V,)
        Mean CV score (``scoring``) at each voxel's choice.
    cv_scores_all_ : ndarray of shape (n_candidates, V)
        Per candidate, the mean CV score at its best alpha (himalaya's ``cv_scores_``).
    cv_fold_sums_ : ndarray of shape (2, n_folds, V)
        Per fold, ``p.y`` and ``p.p`` of its responses and the predictions of the choice made on the other folds.
    cv_slopes_ : ndarray of shape (V,)
        The held-out slopes from those sums, pooled over the folds (:func:`held_out_slopes`).
    calibration_ : ndarray of shape (V,)
        The factor the predictions are multiplied by: ``cv_slopes_`` clipped to [0, 1], or 1 without ``calibrate``.
    dual_coef_ : ndarray of shape (n, V)
        Coefficients of penalty 1 on ``sum_i exp(deltas_i) K_i``, times ``calibration_``.
    intercept_ : ndarray of shape (V,)
        Training mean of ``Y``.
    n_features_in_ : int
        Features of all spaces together.
    """

    def __init__(self, n_iter=20, cv=5, alphas=None, groups=None, concentration=(0.1, 1.0), random_state=0,
                 device="cpu", *, chunk_size=8192, voxel_batch=None, progress=None, scoring="r2", calibrate=True):
        self.scoring = scoring
        self.calibrate = calibrate
        self.n_iter = n_iter
        self.cv = cv
        self.alphas = alphas
        self.groups = groups
        self.concentration = concentration
        self.random_state = random_state
        self.device = device
        self.chunk_size = chunk_size
        self.voxel_batch = voxel_batch
        self.progress = progress

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        tags.target_tags.single_output = False
        tags.target_tags.multi_output = True
        return tags

    def fit(self, X, Y) -> "BandedRidgeCV":
        """Fit on the training spaces ``X`` and responses ``Y`` (n, V).

        ``X``: a mapping ``{space: (n, p_i) array or memmap}`` (e.g. a feature
        store's spaces, read chunk by chunk), a list of such arrays, or one
        (n, p) array cut into spaces by ``groups``.
        """
        names, spaces = _as_spaces(X, self.groups)
        Y = check_2d(Y, "Y")
        n = spaces[0].shape[0]
        if any(s.shape[0] != n for s in spaces) or Y.shape[0] != n:
            raise ValueError(f"every space and Y must have the same number of rows, got "
                             f"{[s.shape[0] for s in spaces]} and {Y.shape[0]}")
        if n < 2:
            raise ValueError(f"n_samples={n}: cross-validation needs at least 2 samples")
        if _is_space_collection(X):
            self.n_features_in_ = int(sum(s.shape[1] for s in spaces))
        else:
            validate_data(self, X, reset=True, skip_check_array=True)  # n_features_in_, feature_names_in_
        alphas = check_alphas(self.alphas)
        scoring = check_scoring(self.scoring)
        candidates = _check_candidates(self.n_iter, len(spaces), self.concentration, self.random_state)
        splits = kfold_splits(n, self.cv)
        dtype = torch.float64 if all(s.dtype == np.float64 for s in spaces) else torch.float32
        device = torch.device(self.device)
        common = dict(device=device, dtype=dtype, progress=self.progress)

        y_mean = column_means(Y)
        kernels = _space_kernels(spaces, self.chunk_size, **common)
        search = random_search_cv(kernels, Y, candidates, alphas, splits, y_mean=y_mean,
                                  voxel_batch=self.voxel_batch, scoring=scoring, **common)
        coef = _refit_banded(kernels, Y, candidates, search, alphas, y_mean=y_mean,
                            voxel_batch=self.voxel_batch or 4096, **common)

        best_alphas = alphas[search.best_alpha_index]
        weights = candidates[search.best].T  # (S, V)
        with np.errstate(divide="ignore"):
            self.deltas_ = np.log(weights) - np.log(best_alphas)[None, :]
        self.spaces_, self.candidates_, self.weights_ = names, candidates, weights
        self.alphas_, self.best_alphas_, self.cv_splits_ = alphas, best_alphas, splits
        self.cv_scores_all_, self.cv_scores_ = search.scores, search.cv_scores
        self.best_candidate_ = search.best
        self.cv_fold_sums_ = search.fold_sums
        self.cv_slopes_ = held_out_slopes(search.fold_sums)
        self.calibration_ = calibration_factor(self.cv_slopes_) if self.calibrate else np.ones(Y.shape[1])
        # penalty 1 on the exp(deltas)-weighted kernels, then the calibration
        self.dual_coef_ = (coef * (best_alphas * self.calibration_)[None, :]).astype(coef.dtype)
        self.intercept_ = y_mean
        self.means_, self.scales_ = kernels.means, kernels.scales
        # row means of each training kernel: new kernels are centred like the training ones
        self.kernel_offsets_ = [K.mean(0).cpu().numpy() for K in kernels.kernels]
        self.X_fit_ = spaces
        self.z_bound_ = float(np.sqrt(n))
        self.dtype_ = dtype
        return self

    def _check_fitted(self):
        if not hasattr(self, "dual_coef_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call fit(X, Y) first")

    def _new_spaces(self, X):
        self._check_fitted()
        names, spaces = _as_spaces(X, self.groups, names=self.spaces_)
        if len(spaces) != len(self.spaces_):
            raise ValueError(f"X has {len(spaces)} spaces, the model was fitted with {len(self.spaces_)}")
        if not _is_space_collection(X):
            validate_data(self, X, reset=False, skip_check_array=True)
        for name, new, fit in zip(names, spaces, self.X_fit_):
            if new.shape[1] != fit.shape[1]:
                raise ValueError(f"X has {new.shape[1]} features, but {type(self).__name__} is expecting "
                                 f"{fit.shape[1]} features as input (space {name!r})")
            check_finite(new, self.chunk_size)
        if any(s.shape[0] != spaces[0].shape[0] for s in spaces):
            raise ValueError("every space of X must have the same number of rows")
        return spaces

    def predict(self, X, split: bool = False) -> np.ndarray:
        """Predicted responses (n_new, V); with ``split``, each space's contribution (n_spaces, n_new, V).

        ``X`` takes the form it took in ``fit``. The contributions sum to
        ``predict(X) - intercept_``.
        """
        spaces = self._new_spaces(X)
        device, dtype = torch.device(self.device), self.dtype_
        n_new, V = spaces[0].shape[0], self.dual_coef_.shape[1]
        out = np.zeros((len(spaces), n_new, V) if split else (n_new, V), dtype=self.dual_coef_.dtype)
        for i, (new, fit) in enumerate(zip(spaces, self.X_fit_)):
            Kx = cross_kernel(new, fit, self.means_[i], self.scales_[i], self.chunk_size, device=device, dtype=dtype,
                              progress=self.progress, bound=self.z_bound_)
            Kx -= torch.as_tensor(self.kernel_offsets_[i], device=device, dtype=dtype)[None, :]
            scale = np.exp(self.deltas_[i])
            for batch in voxel_batches(V, self.voxel_batch or 8192):
                part = (Kx @ to_torch(self.dual_coef_[:, batch], device, dtype)).cpu().numpy() * scale[batch]
                if split:
                    out[i][:, batch] = part
                else:
                    out[:, batch] += part
        if not split:
            out += self.intercept_.astype(out.dtype)
        return out

    def score(self, X, y) -> np.ndarray:
        """Pearson r (V,) between ``predict(X)`` and ``y`` (n_new, V); 0 where a column is constant, as RidgeCV's."""
        pred = self.predict(X, split=True).sum(0)  # r ignores the intercept (see RidgeCV.score)
        Y = check_2d(y, "Y")
        if Y.shape[0] != pred.shape[0]:
            raise ValueError(f"X and Y must have the same number of rows, got {pred.shape[0]} and {Y.shape[0]}")
        return np.nan_to_num(pearson_r(Y, pred), nan=0.0)
