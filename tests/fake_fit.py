"""A fit directory written by hand, with chosen best spaces, accuracies and significance (the figure tests')."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from encoding.base.tsv import write_tsv


def write_fake_fit(out: Path, study: Path, roi, stationary, test_r, best, significant, spaces, rng,
                   n_test: int = 126) -> Path:
    """``voxels.tsv`` and ``fit.json`` of a fit of ``study``; snr and p_snr drawn from ``rng`` (in that order)."""
    v = len(roi)
    table = {
        "voxel": np.arange(v), "roi": roi, "snr": rng.random(v), "p_snr": rng.random(v),
        "stationary": np.where(stationary, "true", "false").astype(object),
        "best_space": np.where(stationary, best, "").astype(object),
        "cv_r": np.where(stationary, test_r, np.nan), "test_r": np.where(stationary, test_r, np.nan),
        "p_value": np.where(stationary, 1e-4, np.nan),
        "significant": np.where(stationary, np.where(significant, "true", "false"), "").astype(object),
        "explained_variance": np.where(stationary, test_r**2, np.nan),
    }
    out.mkdir()
    write_tsv(out / "voxels.tsv", table)
    (out / "fit.json").write_text(json.dumps({"study": str(study), "spaces": list(spaces), "n_test": n_test,
                                              "thresholds": {"p_snr": 1e-3, "p": 1e-3}}))
    return out
