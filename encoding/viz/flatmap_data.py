"""What a flatmap shows, one entry per voxel: :class:`FlatmapData` joins a fit's voxel columns with
the study's flatmap positions; the flatmaps (:mod:`encoding.viz.flatmaps`), the brain and cortex
views and the page draw it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from encoding.fit import FitDirectory


@dataclass
class FlatmapData:
    """What the flatmaps draw, one entry per voxel."""

    x: np.ndarray
    y: np.ndarray
    roi: np.ndarray  # object
    rois: list[str]  # drawing/label order
    test_r: np.ndarray  # NaN where not fitted
    stationary: np.ndarray  # bool
    significant: np.ndarray  # bool
    best_space: np.ndarray  # object, "" where not fitted
    spaces: list[str]  # layer order (fit.json)
    r_cutoff: float  # significance cutoff in r


def flatmap_data(fit: FitDirectory, x: np.ndarray, y: np.ndarray, rois: list[str] | None = None) -> FlatmapData:
    """Join a fit's voxel columns with the study's flatmap positions."""
    from encoding.report.roi_table import ordered_rois
    from encoding.stats import r_threshold

    stationary = fit.stationary
    test_r = np.where(stationary, fit.test_r, np.nan)
    return FlatmapData(
        x=np.asarray(x, dtype=float),
        y=np.asarray(y, dtype=float),
        roi=fit.roi,
        rois=ordered_rois([fit.voxels], rois),
        test_r=test_r,
        stationary=stationary & np.isfinite(test_r),
        significant=fit.significant,
        best_space=np.where(stationary, fit.best_space, ""),
        spaces=fit.spaces or sorted(set(fit.best_space[stationary])),
        r_cutoff=float(r_threshold(fit.n_test, p=fit.p_threshold)),
    )


