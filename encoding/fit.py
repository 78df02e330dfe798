"""The fit directory (contract): what ``p2v fit`` writes, read back as one :class:`FitDirectory`.

``fit.json`` (spaces, chosen alphas, folds, thresholds, versions, seed, timings) and
``voxels.tsv`` (one row per voxel; see docs/formats.md). Empty cells are voxels that
failed the stationarity filter: :func:`as_bool` reads them as False, :func:`as_float`
as NaN.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoding.base.errors import InputError
from encoding.base.tsv import read_tsv

from .study import read_directory_json

# ---------------------------------------------------------------- reading a fit directory


def as_bool(column: np.ndarray) -> np.ndarray:
    """A voxels.tsv flag column as bool; empty cells (unfitted voxels) are False."""
    column = np.asarray(column)
    if column.dtype == bool:
        return column
    if column.dtype.kind in "iuf":
        return np.nan_to_num(column.astype(float)) != 0
    return np.array([str(v).strip().lower() in ("true", "1") for v in column], dtype=bool)


def as_float(column: np.ndarray) -> np.ndarray:
    """A voxels.tsv numeric column as float; empty cells are NaN."""
    column = np.asarray(column)
    if column.dtype.kind in "iufb":
        return column.astype(float)
    return np.array([float(v) if str(v).strip() not in ("", "nan") else np.nan for v in column])


@dataclass
class FitDirectory:
    """A fit directory as read back: ``fit.json`` and the columns of ``voxels.tsv``."""

    path: Path
    meta: dict
    voxels: dict[str, np.ndarray]

    @property
    def spaces(self) -> list[str]:
        return list(self.meta.get("spaces", []))

    @property
    def n_voxels(self) -> int:
        return len(self.voxels["voxel"])

    @property
    def roi(self) -> np.ndarray:
        return np.asarray(self.voxels["roi"]).astype(str).astype(object)

    @property
    def stationary(self) -> np.ndarray:
        return as_bool(self.voxels["stationary"])

    @property
    def significant(self) -> np.ndarray:
        return as_bool(self.voxels["significant"]) & self.stationary

    @property
    def test_r(self) -> np.ndarray:
        return as_float(self.voxels["test_r"])

    @property
    def explained_variance(self) -> np.ndarray:
        return as_float(self.voxels["explained_variance"])

    @property
    def best_space(self) -> np.ndarray:
        values = np.asarray(self.voxels["best_space"])
        return np.array(["" if str(v) == "nan" else str(v) for v in values], dtype=object)

    @property
    def n_test(self) -> int:
        return int(self.meta["n_test"])

    @property
    def p_threshold(self) -> float:
        return float(self.meta.get("thresholds", {}).get("p", 1e-3))


FIT_REQUIRED = ("voxel", "roi", "stationary", "best_space", "test_r", "significant", "explained_variance")


def load_fit(path: str | Path) -> FitDirectory:
    """Read ``fit.json`` and ``voxels.tsv`` of a fit directory (InputError naming the file)."""
    path = Path(path)
    meta_file = path / "fit.json"
    meta = read_directory_json(meta_file, "fit directory")
    if "n_test" not in meta:
        raise InputError("missing key 'n_test' (needed for the significance cutoff)", meta_file)
    voxels = read_tsv(path / "voxels.tsv", required=FIT_REQUIRED)
    fit = FitDirectory(path=path, meta=meta, voxels=voxels)
    unknown = sorted(set(fit.best_space[fit.stationary]) - set(fit.spaces))
    if fit.spaces and unknown:
        raise InputError(f"best_space {', '.join(unknown)} not among fit.json spaces", path / "voxels.tsv")
    return fit


def study_rois(fit: FitDirectory) -> list[str] | None:
    """The study's ROI order: fit.json's ``rois``, else the recorded study's study.json."""
    if fit.meta.get("rois"):
        return [str(r) for r in fit.meta["rois"]]
    study = fit.meta.get("study")
    if study and (Path(study) / "study.json").is_file():
        try:
            return [str(r) for r in json.loads((Path(study) / "study.json").read_text())["rois"]]
        except (json.JSONDecodeError, KeyError):
            return None
    return None

