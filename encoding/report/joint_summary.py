"""Per ROI, the joint model beside its parts: joint R^2, each space alone, the slope of the responses on the prediction.

A fit made with ``p2v fit --joint`` records, per fitted voxel, the joint
model's test R^2 (``joint_r2``), the test R^2 of each space alone with its
alpha chosen by the same score (``single_r2__<space>``) and the slope of the
repeat-averaged test responses on the joint prediction (``joint_slope``). Per
ROI, :func:`joint_summary` gives

* the mean joint R^2 and every space's mean R^2, mean ± sd over bootstrap
  resamples of the ROI's fitted voxels (the same resamples for all), and the
  *best single space*: the space of the highest mean R^2 in that ROI;
* the median slope (1: predictions on the right scale; below 1: spread too
  wide, R^2 charged for it; above 1: shrunk too much) over the voxels with a
  finite slope (a voxel whose calibrated prediction is constant has none, but
  its R^2 counts), ± the sd of the median over the same bootstrap resamples,
  and the ROIs where it is outside :data:`SLOPE_RANGE` (:attr:`JointSummary.slope_misses`);
* the check of the joint model against its best part: ``joint >= best single
  - 1 sd`` (the best single space's bootstrap sd), and ``joint > 0`` where the
  best single space's R^2 is. ROIs that fail are named in :attr:`JointSummary.failures`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

SINGLE_PREFIX = "single_r2__"
#: Where a median slope says "on the right scale" (issue 28).
SLOPE_RANGE = (0.85, 1.15)


def single_spaces(table: Mapping[str, np.ndarray]) -> list[str]:
    """The spaces of a voxels.tsv's ``single_r2__<space>`` columns; [] without the joint summary's columns."""
    spaces = [c[len(SINGLE_PREFIX):] for c in table if c.startswith(SINGLE_PREFIX)]
    return spaces if {"joint_r2", "joint_slope"} <= set(table) else []


def _pm(mean: float, sd: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {sd:.{digits}f}" if np.isfinite(mean) else "–"


@dataclass
class JointSummary:
    """One fit's joint model per ROI (arrays over ``rois``; R^2 in %)."""

    label: str
    rois: list[str]
    n_voxels: np.ndarray  # (R,) fitted voxels counted
    joint_mean: np.ndarray
    joint_sd: np.ndarray
    spaces: list[str]
    single_mean: np.ndarray  # (S, R)
    single_sd: np.ndarray  # (S, R)
    median_slope: np.ndarray  # (R,)
    median_slope_sd: np.ndarray  # (R,) sd of the median over the bootstrap resamples
    n_bootstrap: int
    seed: int

    @property
    def slope_misses(self) -> dict[str, str]:
        """ROI -> its median slope and sd where the median is outside :data:`SLOPE_RANGE` (empty: none)."""
        low, high = SLOPE_RANGE
        return {roi: f"median slope {m:.2f} ± {sd:.2f}, {abs(m - (low if m < low else high)) / sd:.1f} sd "
                     f"{'below' if m < low else 'above'} [{low}, {high}]"
                for roi, m, sd in zip(self.rois, self.median_slope, self.median_slope_sd)
                if np.isfinite(m) and not low <= m <= high}

    @property
    def best_single(self) -> list[str]:
        """Per ROI, the space of the highest mean R^2 alone ('' for an ROI without voxels)."""
        out = []
        for r in range(len(self.rois)):
            column = self.single_mean[:, r]
            out.append(self.spaces[int(np.nanargmax(column))] if np.isfinite(column).any() else "")
        return out

    def _best(self, values: np.ndarray) -> np.ndarray:
        return np.array([values[self.spaces.index(s), r] if s else np.nan for r, s in enumerate(self.best_single)])

    @property
    def best_mean(self) -> np.ndarray:
        return self._best(self.single_mean)

    @property
    def best_sd(self) -> np.ndarray:
        return self._best(self.single_sd)

    @property
    def failures(self) -> dict[str, str]:
        """ROI -> why the joint model is worse than its best part there (empty: never)."""
        out = {}
        for r, roi in enumerate(self.rois):
            joint, best, sd = self.joint_mean[r], self.best_mean[r], self.best_sd[r]
            if not np.isfinite(joint):
                continue
            if joint < best - sd:
                out[roi] = f"joint R² {joint:.2f}% < best single ({self.best_single[r]}) {best:.2f}% − 1 sd {sd:.2f}"
            elif best > 0 >= joint:
                out[roi] = f"joint R² {joint:.2f}% not positive where {self.best_single[r]} alone has {best:.2f}%"
        return out

    def to_markdown(self, digits: int = 1) -> str:
        head = f"| {self.label} | " + " | ".join(self.rois) + " |"
        lines = [head, "|---|" + "---:|" * len(self.rois)]
        lines.append("| joint R² (%) | " + " | ".join(
            _pm(m, s, digits) for m, s in zip(self.joint_mean, self.joint_sd)) + " |")
        lines.append("| best single R² (%) | " + " | ".join(
            f"{_pm(m, s, digits)} ({b})" if b else "–" for m, s, b in zip(self.best_mean, self.best_sd,
                                                                             self.best_single)) + " |")
        lines.append("| median slope | " + " | ".join(
            _pm(m, sd, 2) for m, sd in zip(self.median_slope, self.median_slope_sd)) + " |")
        fails, misses = self.failures, self.slope_misses
        verdict = ("joint R² ≥ best single − 1 sd, and positive where the best single space's is, in every ROI"
                   if not fails else "worse than its best part in " + "; ".join(f"{k}: {v}" for k, v in fails.items()))
        low, high = SLOPE_RANGE
        verdict += (f". Median slope in [{low}, {high}] in every ROI" if not misses else
                    f". Median slope outside [{low}, {high}] in " + "; ".join(f"{k}: {v}" for k, v in misses.items()))
        return ("\n".join(lines) + f"\n\nThe joint model beside its best part ({self.label}): mean test R² per ROI, "
                f"± sd over {self.n_bootstrap} bootstrap resamples (seed {self.seed}) of the ROI's fitted voxels, "
                "each space alone fitted with the joint model's score and a per-voxel alpha; the median over the "
                "ROI's voxels of the slope of the test responses on the joint prediction (1: the right scale; ± sd "
                "of the median over the same resamples; the predictions are calibrated on the training folds). "
                f"{verdict}.\n")

    def to_json(self) -> dict:
        def clean(a):
            return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, dtype=float).ravel()]

        return {"label": self.label, "rois": self.rois, "n_voxels": [int(v) for v in self.n_voxels],
                "joint_mean": clean(self.joint_mean), "joint_sd": clean(self.joint_sd),
                "spaces": self.spaces, "single_mean": [clean(r) for r in self.single_mean],
                "single_sd": [clean(r) for r in self.single_sd], "best_single": self.best_single,
                "best_mean": clean(self.best_mean), "best_sd": clean(self.best_sd),
                "median_slope": clean(self.median_slope), "median_slope_sd": clean(self.median_slope_sd),
                "slope_range": list(SLOPE_RANGE), "slope_misses": self.slope_misses, "failures": self.failures,
                "n_bootstrap": self.n_bootstrap, "seed": self.seed}


def joint_summary(roi: np.ndarray, joint_r2: np.ndarray, single_r2: Mapping[str, np.ndarray], slope: np.ndarray,
                  counted: np.ndarray, rois: Sequence[str], label: str, n_bootstrap: int = 1000,
                  seed: int = 0) -> JointSummary:
    """Per ROI of ``rois``, the joint model beside each space alone (module docstring).

    Per voxel: ``roi`` labels, ``joint_r2``, ``single_r2`` (space -> R^2 alone) and ``slope`` as floats (a
    voxels.tsv's columns, R^2 as fractions); ``counted``: the voxels to count (the stationary ones). A
    voxel without a finite value in every column is left out.
    """
    from encoding.stats import bootstrap_indices, bootstrap_means

    spaces = list(single_r2)
    values = 100.0 * np.column_stack([joint_r2] + [single_r2[s] for s in spaces]).astype(np.float64)
    slope = np.asarray(slope, dtype=np.float64)
    counted = np.asarray(counted, dtype=bool) & np.isfinite(values).all(1)
    roi = np.asarray(roi).astype(str)
    R, S = len(rois), len(spaces)
    mean, sd = np.full((S + 1, R), np.nan), np.full((S + 1, R), np.nan)
    median, median_sd, n = np.full(R, np.nan), np.full(R, np.nan), np.zeros(R, dtype=int)
    for r, name in enumerate(rois):
        inside = counted & (roi == name)
        n[r] = int(inside.sum())
        if n[r]:
            result = bootstrap_means(values[inside], n_bootstrap=n_bootstrap, seed=seed)
            mean[:, r], sd[:, r] = result.mean, result.sd
        slopes = slope[inside & np.isfinite(slope)]
        if len(slopes):
            median[r] = float(np.median(slopes))
            index = bootstrap_indices(len(slopes), n_bootstrap, seed)
            median_sd[r] = float(np.median(slopes[index], axis=1).std(ddof=1)) if n_bootstrap > 1 else np.nan
    return JointSummary(label, list(rois), n, mean[0], sd[0], spaces, mean[1:], sd[1:], median, median_sd,
                        int(n_bootstrap), int(seed))
