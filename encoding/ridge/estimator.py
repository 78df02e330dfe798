"""``RidgeCV``: the scikit-learn style estimator that composes the solver functions."""
from __future__ import annotations

import numpy as np
import scipy.sparse as _sparse
import torch
from sklearn.base import BaseEstimator, MultiOutputMixin, RegressorMixin
from sklearn.exceptions import NotFittedError as _SklearnNotFittedError
from sklearn.utils import check_array
from sklearn.utils.validation import validate_data

from encoding.stats import pearson_r
from .bases import fitted_bases, identity_split_problem, kfold_splits, resolve_cv_path, resolve_solver
from .cv_identity import identity_cv_scores
from .kernels import column_chunks, to_torch, zscored_columns, compute_dtype, cross_kernel, zscore_features
from .scores import voxel_batches, check_scoring, cv_scores, default_alphas, refit, select_alphas, tie_tolerance


class NotFittedError(_SklearnNotFittedError, RuntimeError):
    """Raised by a method that needs a fitted estimator.

    scikit-learn's ``NotFittedError`` (a ``ValueError`` and ``AttributeError``),
    and a ``RuntimeError`` as this package raised before it became a
    scikit-learn estimator.
    """


def check_2d(A, name: str):
    """``A`` as a 2-D numeric array, validated as scikit-learn does, memory maps untouched.

    Memory maps pass through as they are (no copy, no scan: they may be larger
    than memory; non-finite values are found chunk by chunk later). Anything
    else goes through :func:`sklearn.utils.check_array` (lists, data frames,
    object arrays of numbers; complex and sparse input refused) without its
    finiteness scan, which the fit does per chunk with its own message.
    """
    if A is None:
        raise ValueError(f"{name} is None: this estimator requires y to be passed, but the target y is None")
    if _sparse.issparse(A):
        raise TypeError(f"{name} is a sparse matrix; sparse input is not supported, pass a dense array")
    if not isinstance(A, np.memmap):
        A = check_array(A, accept_sparse=False, dtype="numeric", ensure_2d=False, allow_nd=True,
                        ensure_all_finite=False, ensure_min_samples=0, input_name=name)
    if A.ndim != 2:
        raise ValueError(f"{name} must be 2-D, got shape {A.shape}: Reshape your data (one column per feature or voxel)")
    if not (np.issubdtype(A.dtype, np.number) or A.dtype == bool) or np.issubdtype(A.dtype, np.complexfloating):
        raise ValueError(f"{name} must be real and numeric, got dtype {A.dtype}")
    # scikit-learn's wording (its estimator checks match it)
    if A.shape[0] == 0:
        raise ValueError(f"Found array with 0 sample(s) (shape={A.shape}) while a minimum of 1 is required.")
    if A.shape[1] == 0:
        raise ValueError(f"Found array with 0 feature(s) (shape={A.shape}) while a minimum of 1 is required.")
    return A


def check_alphas(alphas) -> np.ndarray:
    a = default_alphas() if alphas is None else np.atleast_1d(np.asarray(alphas, dtype=np.float64))
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"alphas must be a non-empty 1-D sequence of finite values > 0, got {alphas!r}")
    return a


def check_finite(X, chunk_size, name: str = "X") -> None:
    """Raise if ``X`` has NaN or inf, reading ``chunk_size`` columns at a time.

    New data is clipped after z-scoring, which would turn an inf into a finite
    +-bound: the check comes first.
    """
    for cols in column_chunks(X.shape[1], chunk_size):
        if not np.isfinite(np.asarray(X[:, cols])).all():
            raise ValueError(f"{name} has non-finite values (NaN or inf) in columns {cols.start}..{cols.stop - 1}")


def column_means(Y, batch: int = 8192) -> np.ndarray:
    """float64 column means of ``Y`` (the targets' training means), read in batches; raises on non-finite values.

    Each column's mean needs only that column, so any batching gives the same values.
    """
    out = np.empty(Y.shape[1])
    for cols in voxel_batches(Y.shape[1], batch):
        block = np.asarray(Y[:, cols], dtype=np.float64)
        if not np.isfinite(block).all():
            raise ValueError("Y has non-finite values (NaN or inf; remove those voxels before fitting)")
        out[cols] = block.mean(0)
    return out


def intercept(y_mean: np.ndarray, offset: torch.Tensor, weights: np.ndarray) -> np.ndarray:
    """``mean(Y) - mean(Xz) @ w`` (V,): the targets' means, plus what the rounded centring of ``Xz`` left over."""
    return y_mean - offset.cpu().double().numpy() @ weights


def new_data_factor(X_new, solver: str, X_fit, mean, scale, bound: float, chunk_size, *, device, dtype,
                    progress=None) -> torch.Tensor:
    """The left factor of predictions for new rows: ``Z(X_new) Z(X_fit)^T`` (dual) or ``Z(X_new)`` (primal).

    New rows are z-scored with the training statistics and clipped to ``+-bound``
    (the module docstring); predictions are ``factor @ weights + intercept``.
    """
    if solver == "dual":
        left = cross_kernel(X_new, X_fit, mean, scale, chunk_size, device=device, dtype=dtype, progress=progress,
                            bound=bound)
    else:
        left = zscore_features(X_new, chunk_size, mean, scale, device=device, dtype=dtype, bound=bound).features
    if not torch.isfinite(left).all():
        raise ValueError("X has non-finite values (NaN or inf)")
    return left


def predict_batched(left: torch.Tensor, weights: np.ndarray, voxel_batch: int, *, device, dtype) -> np.ndarray:
    """``left @ weights`` (n_new, V), ``voxel_batch`` columns of the weights at a time."""
    out = np.empty((left.shape[0], weights.shape[1]), dtype=weights.dtype)
    for batch in voxel_batches(weights.shape[1], voxel_batch):
        out[:, batch] = (left @ to_torch(weights[:, batch], device, dtype)).cpu().numpy()
    return out


class RidgeCV(MultiOutputMixin, RegressorMixin, BaseEstimator):
    """Multi-voxel ridge regression with alpha chosen by K-fold cross-validation.

    See the module docstring for the protocol (z-scoring, folds, scoring, alpha
    selection, primal/dual forms).

    A scikit-learn estimator (``clone``, ``get_params``/``set_params``,
    ``Pipeline``, ``cross_val_predict``), multi-target only: ``Y`` is 2-D,
    ``(n, V)``, also for one voxel (its tags say ``single_output=False``).
    :meth:`score` keeps this package's contract, the per-voxel Pearson r
    ``(V,)``, not scikit-learn's single R^2: give ``GridSearchCV`` or
    ``cross_val_score`` a ``scoring`` (e.g. ``"r2"``).

    Parameters
    ----------
    alphas : array-like of shape (A,), optional
        Grid of regularisation strengths (> 0); default :func:`default_alphas`.
    cv : int or iterable of (train, test) index arrays, default 5
        Number of contiguous folds (scikit-learn ``KFold`` order), or the folds.
    alpha_per_voxel : bool, default False
        Choose one alpha per voxel instead of one shared by all voxels.
    scoring : {"r", "r2"}, default "r"
        The CV score that chooses alpha (scikit-learn's name for it): the
        Pearson r of the held-out predictions (the seed's rule; it cannot see
        their scale) or their R^2 (squared loss; see
        :func:`encoding.ridge.cv_scores`). Scores within the compute dtype's
        epsilon of the best are ties, and ties go to the larger alpha (the more
        regularised fit). :meth:`score` is the Pearson r either way.
    device : str, default "cpu"
        Torch device for all computations.
    solver : {"auto", "primal", "dual"}, default "auto"
        "auto" takes "primal" when ``p < n``, else "dual".
    cv_path : {"auto", "folds", "identity"}, default "auto"
        How the folds' fits are found: one eigendecomposition per fold
        ("folds"), or, dual solver only, the refit's eigendecomposition alone
        and the exact identity of An, Liu & Venkatesh (2007) between each
        fold's fit and the fit on all rows ("identity", see
        :mod:`encoding.ridge.cv_identity`; same scores to rounding). "auto"
        takes "identity" for many rows and not too many voxels per row
        (:func:`encoding.ridge.bases.resolve_cv_path`), else "folds".
    chunk_size : int or None, default 8192
        Feature columns read and z-scored at a time (None: all at once).
    voxel_batch : int or None
        Voxels per batch of CV predictions, refit and prediction (None: about
        32 MiB of CV predictions, 4,096 voxels per refit, 8,192 per prediction).
        The matrix products of a batch depend on its width, so two fits agree to
        the last bit only with the same batches (a Dask fit gives its batch size).
    progress : bool or None
        Show tqdm progress bars (None: only on a terminal).

    Attributes
    ----------
    alpha_ : float, or ndarray of shape (V,) when ``alpha_per_voxel``
    cv_scores_ : ndarray of shape (V,)
        Mean over folds of the held-out score (``scoring``), at the chosen alpha.
    cv_scores_all_ : ndarray of shape (A, V)
        The same for every alpha of the grid.
    cv_components_ : list of int
        Per fold, how many components served all alphas (see :class:`AlphaComponents`); on the
        identity path, one operator per alpha (A).
    alphas_ : ndarray of shape (A,)
    n_features_in_ : int
    feature_names_in_ : ndarray of str
        Only when ``X`` was a data frame with string column names.
    mean_, scale_ : ndarray of shape (p,)
        Training feature statistics (z-scoring).
    intercept_ : ndarray of shape (V,)
    solver_ : {"primal", "dual"}
    cv_path_ : {"folds", "identity"}
        The cross-validation path the fit took (``cv_path`` resolved).
    coef_ : ndarray of shape (p, V)
        Primal form only: weights of the z-scored features.
    dual_coef_ : ndarray of shape (n, V)
        Dual form only; ``X_fit_`` keeps a reference to the training features.
    """

    def __init__(self, alphas=None, cv=5, alpha_per_voxel=False, device="cpu", *, solver="auto",
                 chunk_size=8192, voxel_batch=None, progress=None, scoring="r", cv_path="auto"):
        self.cv_path = cv_path
        self.scoring = scoring
        self.alphas = alphas
        self.cv = cv
        self.alpha_per_voxel = alpha_per_voxel
        self.device = device
        self.solver = solver
        self.chunk_size = chunk_size
        self.voxel_batch = voxel_batch
        self.progress = progress

    def fit(self, X, Y) -> "RidgeCV":
        """Fit on training features ``X`` (n, p) and responses ``Y`` (n, V); arrays or memmaps."""
        X_in = X
        X, Y = check_2d(X, "X"), check_2d(Y, "Y")
        n, p = X.shape
        if Y.shape[0] != n:
            raise ValueError(f"X and Y must have the same number of rows, got {n} and {Y.shape[0]}")
        if n < 2:
            raise ValueError(f"n_samples={n}: cross-validation needs at least 2 samples")
        validate_data(self, X_in, reset=True, skip_check_array=True)  # n_features_in_, feature_names_in_
        solver = resolve_solver(self.solver, n, p)
        alphas = check_alphas(self.alphas)
        scoring = check_scoring(self.scoring)
        splits = kfold_splits(n, self.cv)
        device, dtype = torch.device(self.device), compute_dtype(X.dtype)
        common = dict(device=device, dtype=dtype, progress=self.progress)

        cv_path = resolve_cv_path(self.cv_path, solver, n, Y.shape[1],
                                  identity_split_problem(splits, n) if self.cv_path != "folds" else None)

        y_mean = column_means(Y)
        fb = fitted_bases(X, splits, solver, self.chunk_size, cv_path=cv_path, **common)
        if cv_path == "identity":
            cv = identity_cv_scores(fb.full64, splits, Y, alphas, y_mean=y_mean, voxel_batch=self.voxel_batch,
                                    scoring=scoring, **common)
            fb.full64 = None  # the float64 eigenvectors end with the CV
        else:
            cv = cv_scores(fb.folds, Y, alphas, y_mean=y_mean, voxel_batch=self.voxel_batch, scoring=scoring,
                           **common)
        fb.folds.clear()  # the fold bases end with the CV: not held through the refit
        mean_scores = cv.scores.mean(0)
        choice = select_alphas(mean_scores, alphas, self.alpha_per_voxel, tie_tolerance(dtype))
        weights = refit(fb.full, Y, alphas, choice.index, shared=not self.alpha_per_voxel, y_mean=y_mean,
                        voxel_batch=self.voxel_batch or 4096, **common)

        self.alphas_ = alphas
        self.cv_splits_ = splits
        self.cv_scores_all_ = mean_scores
        self.cv_components_ = cv.components
        self.cv_scores_ = choice.cv_scores
        self.alpha_index_ = choice.index
        self.alpha_ = choice.alphas if self.alpha_per_voxel else float(choice.alphas[0])
        self.mean_, self.scale_ = fb.mean, fb.scale
        self.z_bound_ = float(np.sqrt(n))  # new data's z-scores are clipped here (module docstring)
        self.intercept_ = intercept(y_mean, fb.offset, weights)
        self.solver_, self.dtype_, self.cv_path_ = solver, dtype, cv_path
        if solver == "dual":
            self.dual_coef_, self.X_fit_ = weights, X
        else:
            self.coef_ = weights
        return self

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        tags.target_tags.single_output = False  # Y is (n, V), V >= 1
        tags.target_tags.multi_output = True
        return tags

    def _check_fitted_input(self, X):
        if not hasattr(self, "solver_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call fit(X, Y) first")
        X_in = X
        X = check_2d(X, "X")
        validate_data(self, X_in, reset=False, skip_check_array=True)  # feature count (and names) as in fit
        return X

    def predict(self, X) -> np.ndarray:
        """Predicted responses (n_new, V) for features ``X`` (n_new, p), in the fit's precision."""
        pred = self._predict_without_intercept(X)
        return pred + self.intercept_.astype(pred.dtype)

    def _predict_without_intercept(self, X) -> np.ndarray:
        X = self._check_fitted_input(X)
        check_finite(X, self.chunk_size)
        device, dtype = torch.device(self.device), self.dtype_
        left = new_data_factor(X, self.solver_, getattr(self, "X_fit_", None), self.mean_, self.scale_, self.z_bound_,
                               self.chunk_size, device=device, dtype=dtype, progress=self.progress)
        weights = self.dual_coef_ if self.solver_ == "dual" else self.coef_
        return predict_batched(left, weights, self.voxel_batch or 8192, device=device, dtype=dtype)

    def score(self, X, y) -> np.ndarray:
        """Pearson r (V,) between ``predict(X)`` and ``y`` (n_new, V); 0 where a column is constant, as the CV
        scores count it.

        Not scikit-learn's single R^2 (see the class docstring). The targets are
        called ``y`` as scikit-learn's scorers pass them (``score(X, y=...)``).
        """
        X = self._check_fitted_input(X)
        Y = check_2d(y, "Y")
        if Y.shape[0] != X.shape[0]:
            raise ValueError(f"X and Y must have the same number of rows, got {X.shape[0]} and {Y.shape[0]}")
        # r ignores the intercept; in float32, adding it first would round away
        # the variation of strongly regularised predictions
        return np.nan_to_num(pearson_r(Y, self._predict_without_intercept(X)), nan=0.0)

    def coef_for(self, voxels) -> np.ndarray:
        """Primal weights (p, len(voxels)) of the z-scored features for a few voxels.

        In the dual form this is ``Xz_train^T @ dual_coef_[:, voxels]``, computed
        ``chunk_size`` features at a time without forming ``Xz_train``.
        """
        if not hasattr(self, "solver_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call fit(X, Y) first")
        voxels = np.atleast_1d(np.asarray(voxels))
        if self.solver_ == "primal":
            return self.coef_[:, voxels]
        device, dtype = torch.device(self.device), self.dtype_
        dual = to_torch(self.dual_coef_[:, voxels], device, dtype)
        out = np.empty((self.n_features_in_, dual.shape[1]), dtype=self.dual_coef_.dtype)
        for cols in column_chunks(self.n_features_in_, self.chunk_size):
            Z = zscored_columns(self.X_fit_, cols, self.mean_, self.scale_, device=device, dtype=dtype)[0]
            out[cols] = (Z.T @ dual).cpu().numpy()
        return out
