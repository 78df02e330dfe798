"""Variance partitioning: what each feature space explains of a voxel, uniquely and shared.

Two estimates, both per voxel on held-out data, both in units of R^2:

* **Product measure** (:func:`split_r2`), from one joint model's per-space
  predictions ``yhat_i`` (``BandedRidgeCV.predict(X, split=True)``)::

      R2_i = sum_t (2 y yhat_i - yhat_i sum_j yhat_j) / sum_t y^2

  as ``himalaya.scoring.r2_score_split``. The parts sum to the joint R^2
  exactly (``sum_i R2_i = (2 y.yhat - yhat.yhat) / y.y = 1 - |y - yhat|^2 /
  y.y``). Each part is ``(2 y.yhat_i - |yhat_i|^2) / y.y`` (what ``yhat_i``
  alone explains) minus ``yhat_i.yhat_j / y.y`` for every other space: the
  variance two parts explain together is split evenly between them. One fit.
* **Set-theoretic partition** (:func:`set_partition`), from the R^2 of
  sub-models fitted on subsets of the spaces: space i's unique variance is
  ``R2(all) - R2(all but i)``; the shared variance is what is left of
  ``R2(all)`` after the unique parts (for two spaces ``R2(A) + R2(B) -
  R2(AB)``, the intersection of the Venn diagram). S + 1 fits.

How they relate: with two spaces whose parts are uncorrelated on the test set
and sub-models that reproduce the joint model's parts, ``R2_i`` equals the
unique variance and the shared variance is 0. When the spaces explain the same
variance, the set-theoretic partition puts it in ``shared`` and the product
measure halves it between the two ``R2_i``: ``R2_i ~ unique_i + shared / 2``.
Refitted sub-models make the set partition's shared variance negative even for
independent spaces: a sub-model without space i carries i's signal as noise
and estimates worse, by ``tau^2 p / (n - p - 2)`` of held-out error for least
squares (derived and tested in ``tests/test_partition_truth.py``; less for
ridge, least when its penalties are chosen by R^2).
The parts of either can be negative (a space that hurts held-out prediction,
a sub-model that does better than the joint model, sampling noise): they are
returned as they are, never clipped, and :attr:`VariancePartition.n_negative`
counts them.

Centring. ``y`` and every prediction are centred over the held-out samples
first: the intercept belongs to no space, and a constant offset of the
prediction would otherwise count against every part. The joint R^2 here is
therefore the R^2 of the mean-corrected prediction (at least the plain R^2,
by ``n * offset^2 / y.y``); :func:`r2` computes it the same way for the
sub-models, so the two partitions are in the same units.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np


def _centred(a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a - a.mean(-2, keepdims=True)


def r2(y_true, y_pred) -> np.ndarray:
    """Per-voxel R^2 (V,) of ``y_pred`` (n, V) against ``y_true`` (n, V), both centred over the n samples.

    A voxel with constant ``y_true`` gets NaN (no variance to explain).
    """
    y, p = _centred(y_true), _centred(y_pred)
    sst = (y * y).sum(0)
    sse = ((y - p) ** 2).sum(0)
    return np.divide(sst - sse, sst, out=np.full(sst.shape, np.nan), where=sst > 0)


def split_r2(y_true, split_pred) -> np.ndarray:
    """Product-measure R^2 of each space (S, V) from per-space predictions (S, n, V); sums to the joint R^2."""
    y, parts = _centred(y_true), _centred(split_pred)
    if parts.ndim != 3 or parts.shape[1:] != y.shape:
        raise ValueError(f"split_pred must be (n_spaces, {y.shape[0]}, {y.shape[1]}), got {parts.shape}")
    sst = (y * y).sum(0)
    joint = parts.sum(0)
    num = (2 * y[None] * parts - parts * joint[None]).sum(1)
    return np.divide(num, sst[None], out=np.full(num.shape, np.nan), where=sst[None] > 0)


@dataclass
class VariancePartition:
    """Per-voxel partition of held-out explained variance over ``spaces``.

    Attributes
    ----------
    spaces : list of str
    joint : ndarray of shape (V,)
        R^2 of the joint model.
    unique : ndarray of shape (S, V)
        Unique variance of each space.
    shared : ndarray of shape (V,)
        ``joint - unique.sum(0)``.
    method : {"product", "set"}
    """

    spaces: list[str]
    joint: np.ndarray
    unique: np.ndarray
    shared: np.ndarray
    method: str

    @property
    def n_negative(self) -> dict[str, int]:
        """Voxels with a negative estimate, per part (reported, not clipped).

        The product measure's ``shared`` is zero up to rounding, so its sign is
        not counted (``shared`` is left out of the dict).
        """
        out = {f"unique:{s}": int((u < 0).sum()) for s, u in zip(self.spaces, self.unique)}
        if self.method != "product":
            out["shared"] = int((self.shared < 0).sum())
        return out


def product_partition(spaces: Sequence[str], y_true, split_pred) -> VariancePartition:
    """The product-measure partition: ``unique`` is :func:`split_r2` (shared variance split evenly), ``shared`` ~ 0.

    ``shared`` is ``joint - sum(unique)``: zero up to rounding, kept so that
    both partitions have the same fields.
    """
    parts = split_r2(y_true, split_pred)
    joint = r2(y_true, np.asarray(split_pred, dtype=np.float64).sum(0))
    return VariancePartition(list(spaces), joint, parts, joint - parts.sum(0), "product")


def set_partition(spaces: Sequence[str], r2_by_subset: Mapping[frozenset, np.ndarray]) -> VariancePartition:
    """The set-theoretic partition from sub-model R^2s.

    ``r2_by_subset`` maps ``frozenset`` of space names to the (V,) held-out R^2
    of a model fitted on those spaces (e.g. :func:`r2` of its predictions); it
    needs the full set and every set with one space left out (for one space,
    the full set alone: all of its variance is unique).
    """
    spaces = list(spaces)
    full = frozenset(spaces)
    needed = [full] + ([full - {s} for s in spaces] if len(spaces) > 1 else [])
    missing = [sorted(k) for k in needed if k not in r2_by_subset]
    if missing:
        raise ValueError(f"set_partition needs the R^2 of the sub-models on {missing}")
    joint = np.asarray(r2_by_subset[full], dtype=np.float64)
    if len(spaces) == 1:
        return VariancePartition(spaces, joint, joint[None].copy(), np.zeros_like(joint), "set")
    unique = np.stack([joint - np.asarray(r2_by_subset[full - {s}], dtype=np.float64) for s in spaces])
    return VariancePartition(spaces, joint, unique, joint - unique.sum(0), "set")
