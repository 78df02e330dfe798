"""Model selection: each candidate space fitted, the best space per voxel by cross-validated accuracy,
the variance partition of a joint model, and the extremes of predicted responses (voxel tuning).
"""
from __future__ import annotations

from .best_space import fit_candidate_spaces, ModelFit, select_best_space, SpaceFit
from .extremes import Extremes, update_extremes
from .partition import product_partition, set_partition, VariancePartition

__all__ = [
    "Extremes",
    "fit_candidate_spaces",
    "ModelFit",
    "product_partition",
    "select_best_space",
    "set_partition",
    "SpaceFit",
    "update_extremes",
    "VariancePartition",
]
