"""Candidate feature spaces -> the best space per voxel (the seed's model selection).

For every candidate space (the seven layers of a network; or Gabor wavelets and
the 19 categories for the baseline) a ridge regression is fitted for all voxels
at once, with one alpha per space chosen by 5-fold cross-validation on the
training images (or one per voxel). Each voxel is then given the space with the
highest cross-validated accuracy — the *optimal layer* of the seed — and its
accuracy on the held-out test images is reported for that space alone, so the
choice never sees the test set.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from encoding.base.hardware import peak_rss_mib
from encoding.ridge import RidgeCV
from encoding.stats import correlation_p_value, explained_variance, pearson_r


@dataclass
class SpaceFit:
    """One feature space fitted to every voxel."""

    name: str
    alpha: float | np.ndarray  # shared alpha, or (V,) when chosen per voxel
    cv_r: np.ndarray  # (V,) mean cross-validated score at the chosen alpha (Pearson r, or R^2 with scoring="r2")
    test_r: np.ndarray  # (V,) Pearson r on the repeat-averaged test responses
    n_features: int
    solver: str
    seconds: float
    cv_path: str = "folds"  # how CV found each fold's fit (RidgeCV.cv_path_: "folds" or "identity")
    peak_rss_mib: float | None = None  # the fitting process's peak resident memory once this space is fitted


@dataclass
class ModelFit:
    """Per-voxel result of selecting the best of several candidate spaces."""

    spaces: list[str]
    per_space: dict[str, SpaceFit]
    best_space: np.ndarray  # (V,) object: name of the space with the highest CV r
    cv_r: np.ndarray  # (V,) CV r of the best space
    test_r: np.ndarray  # (V,) test r of the best space
    p_value: np.ndarray  # (V,) one-sided p of test_r (analytic, n_test - 2 df)
    significant: np.ndarray  # (V,) bool, p_value < p_threshold
    explained_variance: np.ndarray  # (V,) max(test_r, 0)^2
    n_test: int
    p_threshold: float
    timings: dict[str, float] = field(default_factory=dict)


def _fit_space(
    name: str,
    X_train: np.ndarray,
    X_test: np.ndarray,
    Y_train: np.ndarray,
    Y_test: np.ndarray,
    alphas=None,
    cv: int = 5,
    alpha_per_voxel: bool = False,
    device: str = "cpu",
    voxel_batch: int | None = None,
    scoring: str = "r",
) -> SpaceFit:
    """Ridge from one feature space to every voxel; CV on training, accuracy on test.

    ``Y_train`` and ``Y_test`` are repeat-averaged responses, (N, V);
    ``voxel_batch`` and ``scoring`` (the CV score choosing alpha) as in :class:`RidgeCV`.
    """
    start = time.perf_counter()
    ridge = RidgeCV(alphas=alphas, cv=cv, alpha_per_voxel=alpha_per_voxel, device=device, voxel_batch=voxel_batch,
                    scoring=scoring)
    ridge.fit(X_train, Y_train)
    test_r = pearson_r(ridge.predict(X_test), Y_test)
    return SpaceFit(
        name=name,
        alpha=ridge.alpha_,
        cv_r=np.asarray(ridge.cv_scores_, dtype=np.float64),
        test_r=np.asarray(test_r, dtype=np.float64),
        n_features=int(X_train.shape[1]),
        solver=str(getattr(ridge, "solver_", "")),
        seconds=time.perf_counter() - start,
        cv_path=str(getattr(ridge, "cv_path_", "folds")),
        peak_rss_mib=peak_rss_mib(),
    )


def select_best_space(per_space: Mapping[str, SpaceFit], n_test: int, p_threshold: float = 1e-3) -> ModelFit:
    """Give each voxel the space with the highest CV accuracy; score it on test.

    Ties go to the space listed first (the lower layer).
    """
    names = list(per_space)
    cv = np.stack([np.nan_to_num(per_space[s].cv_r, nan=-np.inf) for s in names])
    test = np.stack([per_space[s].test_r for s in names])
    best = np.argmax(cv, axis=0)
    columns = np.arange(cv.shape[1])
    test_r = test[best, columns]
    p_value = correlation_p_value(test_r, n_test)
    return ModelFit(
        spaces=names,
        per_space=dict(per_space),
        best_space=np.array(names, dtype=object)[best],
        cv_r=np.stack([per_space[s].cv_r for s in names])[best, columns],
        test_r=test_r,
        p_value=p_value,
        significant=np.asarray(p_value < p_threshold),
        explained_variance=explained_variance(test_r),
        n_test=n_test,
        p_threshold=p_threshold,
        timings={s: per_space[s].seconds for s in names},
    )


def fit_candidate_spaces(
    spaces: Mapping[str, Callable[[], tuple[np.ndarray, np.ndarray]]],
    Y_train: np.ndarray,
    Y_test: np.ndarray,
    alphas=None,
    cv: int = 5,
    alpha_per_voxel: bool = False,
    p_threshold: float = 1e-3,
    device: str = "cpu",
    progress: Callable[[str], None] | None = None,
    voxel_batch: int | None = None,
    scoring: str = "r",
) -> ModelFit:
    """Fit every candidate space and select the best per voxel.

    ``spaces`` maps a name to a function returning ``(X_train, X_test)``, so
    only one space's features (memory maps) are open at a time.
    """
    per_space = {}
    for name, load in spaces.items():
        if progress is not None:
            progress(name)
        X_train, X_test = load()
        per_space[name] = _fit_space(name, X_train, X_test, Y_train, Y_test, alphas, cv, alpha_per_voxel, device,
                                    voxel_batch, scoring)
    return select_best_space(per_space, n_test=Y_test.shape[0], p_threshold=p_threshold)
