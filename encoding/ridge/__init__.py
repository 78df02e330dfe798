"""Multi-target ridge regression with a K-fold cross-validated alpha, primal or dual.

Pure solver functions (z-scoring and kernels, spectral bases, CV scores, refit)
and :class:`RidgeCV`, a thin scikit-learn style estimator over them.

Protocol
--------
* **Features** are z-scored with the training statistics: mean and standard
  deviation (``ddof=0``, as scikit-learn's ``StandardScaler``) over the ``n``
  training rows. A zero-variance feature gets ``scale_ = 1``, so it is 0 after
  centring and takes no part in the fit. Column statistics need only that
  column, so they are computed chunk by chunk (``chunk_size`` columns, a
  shifted two-pass variance), and in the dual form the z-scored matrix ``Xz``
  is never formed whole.
* **New data** (``predict``, test images) is z-scored with the training
  statistics and then clipped to ``+-sqrt(n)``. No training value can lie
  further out (Samuelson's inequality: ``|z| <= sqrt(n - 1)``), so the
  training fit is untouched; but a sparse ReLU unit that fired on one training
  image with a tiny value gets a tiny ``scale_``, and the same unit firing
  normally on a test image would otherwise reach ``|z|`` of 1e5 and swamp the
  prediction (seen on conv4 of random-weight AlexNet: test r 0.1 instead of 0.9).
* **Targets** are centred by their training mean. ``intercept_`` is
  ``mean(Y) - mean(Xz) @ w``: ``mean(Y)`` up to the rounding of ``Xz``'s
  centring, which it absorbs, so ``predict`` is exact.
* **Alphas.** The default grid is ``np.logspace(0, 9, 20)``. For z-scored
  features ``trace(Xz^T Xz) = n p``, so the eigenvalues of the kernel lie below
  ``n p`` and weakly correlated features give eigenvalues near ``n``. ``alpha =
  1`` is then ordinary least squares for every space (below ``n`` ~ 1e3 even for
  19 category features), and ``alpha = 1e9`` exceeds ``n p`` (3.8e8 for
  ``n = 1260``, ``p = 300,000``), shrinking every space to zero. Twenty values
  give a step of x3 (0.47 decade), finer than the width of a CV-score optimum.
* **Cross-validation.** ``cv`` contiguous folds, in the order of scikit-learn's
  ``KFold(n_splits=cv, shuffle=False)`` (or explicit ``(train, test)`` index
  pairs). Inside a fold the ridge has an intercept: features and targets are
  centred by the fold's training means (in the dual form, the kernel is centred
  the same way). The score (``scoring``) is, per voxel, the Pearson r between
  prediction and held-out responses (``"r"``, the default of ``RidgeCV``) or
  the R^2 of the mean-corrected prediction (``"r2"``); 0 where either is
  constant. ``cv_scores_all_`` is its mean over folds, for every alpha. Shared
  alpha: the alpha whose CV score, averaged over voxels, is highest; per voxel:
  the best for each voxel. Tie rule: scores within the compute dtype's epsilon
  of the best are ties, and ties go to the larger alpha (the more regularised
  fit; under ``"r"`` the scores of alphas far above the kernel's eigenvalues
  differ only by rounding). The model is then refit on all training rows.
* **Primal or dual.** ``solver="auto"`` takes the primal form (eigenvectors of
  ``Xz^T Xz``, p x p) when ``p < n`` and the dual form (eigenvectors of the
  kernel ``Xz Xz^T``, n x n) otherwise; both give the same solution. Each fold
  needs one eigendecomposition (in float64), and every alpha reuses it: with
  ``K = U diag(s) U^T``, the predictions are ``T diag(1 / (s + alpha)) U^T Y``.
  These are combinations of K <= A components, to working precision (see
  :class:`AlphaComponents`), so one matrix product per voxel batch gives the
  scores of every alpha, without forming the A predictions. In the dual form,
  ``cv_path="identity"`` skips the folds' eigendecompositions: each fold's
  fit follows exactly from the refit's (An, Liu & Venkatesh 2007;
  :mod:`.cv_identity`).
* **Precision.** float64 when ``X`` is float64, float32 otherwise, for kernels,
  CV predictions, refit and predictions alike; eigendecompositions are float64.

The package, one concept per module: :mod:`.kernels` (z-scoring, Gram and
cross kernels), :mod:`.bases` (spectral bases of the folds, primal or dual),
:mod:`.scores` (CV scores of every alpha, the alpha choice, the refit), :mod:`.cv_identity`
(the same CV scores from the refit's eigendecomposition alone) and
:mod:`.estimator` (:class:`RidgeCV`, which composes them), :mod:`.banded`
(:class:`BandedRidgeCV`, one model over several spaces with a penalty per space).
"""
from __future__ import annotations

from .banded import BandedRidgeCV, dirichlet_candidates
from .bases import CV_PATHS, SOLVERS, kfold_splits
from .estimator import NotFittedError, RidgeCV
from .scores import SCORINGS, default_alphas

__all__ = ["CV_PATHS", "SCORINGS", "SOLVERS", "BandedRidgeCV", "NotFittedError", "RidgeCV", "default_alphas",
           "dirichlet_candidates", "kfold_splits"]
