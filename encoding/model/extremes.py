"""Streaming extremes: the k highest and k lowest predicted responses per voxel, merged batch by batch.

Pure and independent of where the predictions come from: the tuning job
(:mod:`p2v.tuning`) feeds it one batch of a collection at a time, so
memory holds (voxels, k), whatever the collection's size.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Extremes:
    """The k highest and k lowest predicted responses seen so far, per voxel.

    ``top_*`` are sorted high to low, ``bottom_*`` low to high; ties go to the
    lower image index; unfilled slots hold index -1 and value -inf / +inf.
    """

    top_values: np.ndarray  # (V, k) float64
    top_index: np.ndarray  # (V, k) int64
    bottom_values: np.ndarray
    bottom_index: np.ndarray

    @classmethod
    def empty(cls, n_voxels: int, k: int) -> "Extremes":
        return cls(
            np.full((n_voxels, k), -np.inf), np.full((n_voxels, k), -1, np.int64),
            np.full((n_voxels, k), np.inf), np.full((n_voxels, k), -1, np.int64),
        )


def _keep(values: np.ndarray, index: np.ndarray, k: int, descending: bool) -> tuple[np.ndarray, np.ndarray]:
    key = -values if descending else values
    # Unfilled slots (index -1) sort last among equal values: a real image always wins its place.
    order = np.lexsort((np.where(index < 0, np.iinfo(np.int64).max, index), key), axis=-1)[:, :k]
    return np.take_along_axis(values, order, -1), np.take_along_axis(index, order, -1)


def update_extremes(state: Extremes, predicted: np.ndarray, image_index: np.ndarray) -> Extremes:
    """Merge a batch of predictions (B, V) for images ``image_index`` (B,) into ``state``."""
    k = state.top_values.shape[1]
    values = np.asarray(predicted, dtype=np.float64).T  # (V, B)
    index = np.broadcast_to(np.asarray(image_index, dtype=np.int64), values.shape)
    top = _keep(np.concatenate([state.top_values, values], 1), np.concatenate([state.top_index, index], 1), k, True)
    bottom = _keep(np.concatenate([state.bottom_values, values], 1), np.concatenate([state.bottom_index, index], 1), k, False)
    return Extremes(top[0], top[1], bottom[0], bottom[1])
