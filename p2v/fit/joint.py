"""Step 6 of ``p2v fit`` (``--joint``): one banded ridge over every candidate space, and its variance partition.

The joint model's penalties are chosen by ``scoring`` (``--joint-scoring``,
default ``r2``: the squared loss, which sees the predictions' scale; ``r``,
the seed's per-space rule, cannot, and at fMRI-like SNR it leaves the joint
predictions too spread and their R^2 negative). Beside the partition, per
fitted voxel:

* ``slope``: the least-squares slope of the repeat-averaged test responses on
  the joint prediction, ``cov(y, yhat) / var(yhat)``; 1 for predictions on the
  right scale, below 1 for predictions spread too wide. The joint model is
  calibrated (``BandedRidgeCV(calibrate=True)``): each voxel's predictions are
  multiplied by its CV slope, chosen on the training folds only, so that the
  test slope is near 1 without the test set having been looked at.

The candidate weightings are ``n_iter`` Dirichlet draws plus every space
alone (the simplex's vertices): a voxel best predicted by one space (the 19
categories in PPA) can choose it, so the joint model's CV score is never below
that of its best single space. Measured on ``small`` seed 1 without them: PPA's
joint R^2 12.8% against 14.9 ± 1.5% for the categories alone.

* ``single_r2``: the test R^2 of each space alone, a ridge with a per-voxel
  alpha chosen by the same score (the joint model restricted to that space), so
  that "the joint model is never worse than its best part" can be read off.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from encoding.model.partition import VariancePartition, product_partition, r2, set_partition

PARTITIONS = ("product", "set")


@dataclass
class JointFit:
    """Step 6: the joint model over ``spaces`` and its variance partition, per fitted voxel."""

    spaces: list[str]
    test_r: np.ndarray  # (n_fitted,) Pearson r of the joint prediction with the repeat-averaged test responses
    partition: VariancePartition  # joint R^2, unique (S, n_fitted) and shared, on the test set
    slope: np.ndarray  # (n_fitted,) slope of the test responses on the joint prediction
    single_r2: np.ndarray  # (S, n_fitted) test R^2 of each space alone, alpha chosen by the same score
    settings: dict  # fit.json's "joint"
    seconds: float
    prediction: np.ndarray  # (n_test, n_fitted) the joint model's (calibrated) prediction of the test responses


def slope(y_true, y_pred) -> np.ndarray:
    """Per voxel (V,), the least-squares slope of ``y_true`` (n, V) on ``y_pred`` (n, V): ``cov / var(y_pred)``.

    NaN where the prediction is constant.
    """
    y = np.asarray(y_true, dtype=np.float64)
    p = np.asarray(y_pred, dtype=np.float64)
    y, p = y - y.mean(0), p - p.mean(0)
    pp = (p * p).sum(0)
    return np.divide((y * p).sum(0), pp, out=np.full(pp.shape, np.nan), where=pp > 0)


def fit_joint(inputs, Y_train: np.ndarray, Y_test: np.ndarray, *, n_iter: int, partition: str, alphas, cv: int,
              seed: int, device: str, voxel_batch, verbose: bool, say, scoring: str = "r2",
              calibrate: bool = True) -> JointFit:
    """One :class:`~encoding.ridge.BandedRidgeCV` over every candidate space, and its variance partition.

    ``Y_train``, ``Y_test``: the fitted voxels' repeat-averaged responses. The same fitted voxels, contiguous ``cv`` folds and alpha grid as the per-space fits; the candidate
    space weights are ``n_iter`` draws seeded by ``seed``, penalties chosen by ``scoring``. The spaces are
    the stores' memory maps, read chunk by chunk into one kernel each (no concatenated matrix). Always in
    this process, also after a Dask fit. ``partition``: ``"product"`` (one fit;
    :func:`~encoding.model.partition.product_partition` of the split test predictions, parts summing to the
    joint R^2) or ``"set"`` (the joint fit and one per space left out, S + 1 in all, every sub-model
    chosen by the same score; :func:`~encoding.model.partition.set_partition`). Negatives are kept and counted.
    ``calibrate=False``: the predictions as fitted, without the held-out slope (``p2v fit --no-calibrate``).
    """
    from encoding.ridge import BandedRidgeCV, RidgeCV, dirichlet_candidates  # torch: on first use, as the ridge
    from encoding.stats import pearson_r

    study, spaces = inputs.study, list(inputs.candidates)
    start = time.perf_counter()
    arrays = {s: inputs.owner[s].load(s) for s in spaces}  # memory maps; slicing rows keeps them on disk
    train = {s: a[: study.n_train] for s, a in arrays.items()}
    test = {s: a[study.n_train:] for s, a in arrays.items()}
    progress = None if verbose else False

    def banded(subset):
        candidates = np.vstack([dirichlet_candidates(n_iter, len(subset), random_state=seed), np.eye(len(subset))])
        model = BandedRidgeCV(n_iter=candidates, cv=cv, alphas=alphas, random_state=seed, device=device,
                              voxel_batch=voxel_batch, progress=progress, scoring=scoring, calibrate=calibrate)
        return model.fit({s: train[s] for s in subset}, Y_train)

    say(f"  joint model over {', '.join(spaces)} (banded ridge, {n_iter} candidate weightings and each space "
        f"alone, scored by "
        f"{scoring}, {partition} partition)")
    joint = banded(spaces)
    split = joint.predict(test, split=True)
    prediction = np.asarray(split, dtype=np.float64).sum(0)  # the joint prediction, summed as product_partition does
    if partition == "product":
        parts = product_partition(spaces, Y_test, split)
        sub_models = []
    else:
        r2s = {frozenset(spaces): r2(Y_test, prediction)}
        sub_models = []
        for left_out in spaces:
            subset = [s for s in spaces if s != left_out]
            say(f"  sub-model without {left_out}: {', '.join(subset)}")
            r2s[frozenset(subset)] = r2(Y_test, banded(subset).predict({s: test[s] for s in subset}))
            sub_models.append(subset)
        parts = set_partition(spaces, r2s)
    single = []
    for s in spaces:
        say(f"  {s} alone (per-voxel alpha by {scoring}), for comparison")
        alone = RidgeCV(alphas=alphas, cv=cv, alpha_per_voxel=True, device=device, voxel_batch=voxel_batch,
                        progress=progress, scoring=scoring).fit(train[s], Y_train)
        single.append(r2(Y_test, alone.predict(test[s])))
    slopes = slope(Y_test, prediction)
    largest = joint.weights_.argmax(0)
    settings = {
        "spaces": spaces, "partition": partition, "n_iter": n_iter, "n_candidates": n_iter + len(spaces),
        "random_state": seed, "cv": cv,
        "scoring": scoring, "engine": "single-process", "sub_models": sub_models,
        "weights": {s: {"mean": float(joint.weights_[i].mean()), "median": float(np.median(joint.weights_[i])),
                        "n_largest": int((largest == i).sum())} for i, s in enumerate(spaces)},
        "best_alphas": alpha_summary(joint.best_alphas_),
        "calibration": "each voxel's predictions times its CV slope (held-out responses on held-out predictions, "
                       "pooled over the folds), clipped to [0, 1]" if calibrate else "none (--no-calibrate)",
        "median_cv_slope": float(np.median(joint.cv_slopes_)),
        f"cv_{scoring}_mean": float(np.mean(joint.cv_scores_)),
        "median_slope": float(np.nanmedian(slopes)),
        "n_negative": parts.n_negative,
    }
    return JointFit(spaces, pearson_r(prediction, Y_test), parts, slopes, np.stack(single), settings,
                    time.perf_counter() - start, prediction)


def alpha_summary(alpha):
    """An alpha for fit.json: the number, or the count of voxels at each distinct value when chosen per voxel."""
    if np.ndim(alpha) == 0:
        return float(alpha)
    values, counts = np.unique(np.asarray(alpha), return_counts=True)
    return {"per_voxel": True, "distinct": {repr(float(v)): int(c) for v, c in zip(values, counts)}}
