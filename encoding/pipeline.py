"""``p2v fit``: a study and feature stores in, the fit directory out.

The seed's protocol, step by step:

1. *Usable voxels* — voxels with NaN/Inf or constant responses are excluded
   (counted in a warning, marked in ``voxels.tsv``), so they never touch the fit.
2. *Stationarity filter* — SNR and p_SNR from the repeated training
   presentations; only voxels with p_SNR < 0.001 are fitted.
3. *Per-space ridge* — for each candidate space, ridge on the repeat-averaged
   training responses, alpha by 5-fold CV (one per space, or per voxel).
4. *Optimal space* — each voxel's best space by CV accuracy.
5. *Accuracy* — Pearson r with the repeat-averaged test responses, its
   p-value, significance at p < 0.001 and explained variance r^2.

Fit directory (contract): ``voxels.tsv``, ``fit.json`` and, when the study has a
mask, ``test_r.nii.gz`` and ``best_space.nii.gz``.
"""
from __future__ import annotations

import json
import platform
import sys
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from .atomic import atomic_directory
from .errors import InputError
from .model import ModelFit, fit_candidate_spaces
from .reliability import p_snr as compute_p_snr
from .reliability import snr as compute_snr
from .reliability import usable_voxels
from .study import Study, load_study
from .tsv import write_tsv

FIT_COLUMNS = (
    "voxel", "roi", "snr", "p_snr", "stationary", "best_space", "cv_r", "test_r",
    "p_value", "significant", "explained_variance",
)


def _open_stores(paths: Sequence[Path], study: Study):
    from features.extract import images_sha256
    from features.store import open_store

    stores, owner = [], {}
    fingerprint = images_sha256([study.stimuli_train, study.stimuli_test])
    for path in paths:
        store = open_store(path)
        if (store.n_train, store.n_test) != (study.n_train, study.n_test):
            raise InputError(
                f"holds {store.n_train} train / {store.n_test} test images, the study has "
                f"{study.n_train} / {study.n_test}",
                store.path,
            )
        if store.manifest.get("images_sha256") != fingerprint:
            raise InputError("was extracted from other images than this study's (images_sha256 differs); re-run p2v extract", store.path)
        for space in store.spaces:
            if space in owner:
                raise InputError(f"space {space!r} is also in {owner[space].path}; give each store distinct spaces", store.path)
            owner[space] = store
        stores.append(store)
    return stores, owner


def fit_study(
    study: str | Path,
    feature_stores: Sequence[str | Path],
    out: str | Path,
    spaces: Sequence[str] | None = None,
    alphas: Sequence[float] | None = None,
    cv: int = 5,
    alpha_per_voxel: bool = False,
    p_snr_threshold: float = 1e-3,
    p_threshold: float = 1e-3,
    device: str = "cpu",
    seed: int = 0,
    force: bool = False,
    verbose: bool = True,
    client=None,
    workers: int | None = None,
    scheduler: str | None = None,
    voxel_batch: int | None = None,
) -> Path:
    """Run the protocol and write the fit directory ``out``; return its path.

    The per-space ridge runs in this process, or on Dask when one of ``client``
    (a ``distributed.Client``), ``scheduler`` (its address) or ``workers`` (a
    LocalCluster of that many processes) is given (:mod:`encoding.distributed`);
    the fit directory is the same, to the last bit with the same ``voxel_batch``
    (voxels per task on Dask, per matrix product here; see :class:`RidgeCV`).
    """
    t0 = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if voxel_batch is not None and voxel_batch < 1:
        raise InputError(f"--voxel-batch must be at least 1, got {voxel_batch}")
    study_obj = load_study(study)
    stores, owner = _open_stores([Path(p) for p in feature_stores], study_obj)
    candidates = [s for store in stores for s in store.spaces]
    if spaces:
        unknown = [s for s in spaces if s not in owner]
        if unknown:
            raise InputError(f"unknown space(s) {', '.join(unknown)}; the stores hold {', '.join(candidates)}")
        candidates = [s for s in candidates if s in set(spaces)]
    if cv < 2 or cv > study_obj.n_train:
        raise InputError(f"--cv must be between 2 and the number of training images ({study_obj.n_train}), got {cv}")
    if alphas is not None and (len(alphas) == 0 or min(alphas) <= 0):
        raise InputError("--alphas must be positive numbers")
    np.random.seed(seed)  # nothing here should be random; pinned so any hidden use is repeatable

    R_train, R_test = study_obj.responses_train, study_obj.responses_test
    usable = usable_voxels(R_train) & usable_voxels(R_test)
    n_bad = int((~usable).sum())
    note = np.array([""] * study_obj.n_voxels, dtype=object)
    if n_bad:
        finite = np.isfinite(R_train).all(axis=(0, 1)) & np.isfinite(R_test).all(axis=(0, 1))
        note[~finite] = "non-finite responses"
        note[finite & ~usable] = "constant responses"
        warnings.warn(f"{n_bad} voxel(s) excluded: {int((~finite).sum())} with NaN/Inf, "
                      f"{int((finite & ~usable).sum())} with constant responses", stacklevel=2)
        say(f"warning: {n_bad} voxel(s) excluded ({int((~finite).sum())} NaN/Inf, {int((finite & ~usable).sum())} constant)")

    idx_usable = np.flatnonzero(usable)
    snr = np.full(study_obj.n_voxels, np.nan)
    p_snr = np.full(study_obj.n_voxels, np.nan)
    snr[idx_usable] = compute_snr(np.asarray(R_train[:, :, idx_usable]))
    p_snr[idx_usable] = compute_p_snr(np.asarray(R_train[:, :, idx_usable]))
    stationary = usable & (p_snr < p_snr_threshold)
    fitted = np.flatnonzero(stationary)
    say(f"{study_obj.name}: {study_obj.n_voxels} voxels, {len(fitted)} pass the stationarity filter "
        f"(p_SNR < {p_snr_threshold:g}); candidate spaces: {', '.join(candidates)}")
    if len(fitted) == 0:
        raise InputError(f"no voxel passes the stationarity filter (p_SNR < {p_snr_threshold:g})", study_obj.path)

    Y_train = np.asarray(R_train[:, :, fitted], dtype=np.float32).mean(0)
    Y_test = np.asarray(R_test[:, :, fitted], dtype=np.float32).mean(0)
    n_train = study_obj.n_train

    def loader(space):
        def load():
            X = owner[space].load(space)
            return X[:n_train], X[n_train:]
        return load

    t_fit = time.perf_counter()
    on_dask = not (client is None and workers is None and scheduler is None)
    if on_dask:
        from .distributed import dask_client, default_voxel_batch, fit_spaces, n_workers

        with dask_client(client, scheduler, workers) as dask:
            say(f"  fitting {', '.join(candidates)} on Dask ({dask.scheduler.address})")
            # fixed here and recorded: the batches decide the last bits (a single-process fit with them matches)
            voxel_batch = voxel_batch or default_voxel_batch(len(fitted), n_workers(dask))
            model = fit_spaces(dask, study_obj.path, {s: owner[s].path for s in candidates}, fitted, alphas=alphas,
                               cv=cv, alpha_per_voxel=alpha_per_voxel, p_threshold=p_threshold, device=device,
                               voxel_batch=voxel_batch, progress=None if verbose else False)
    else:
        model = fit_candidate_spaces(
            {s: loader(s) for s in candidates}, Y_train, Y_test, alphas=alphas, cv=cv,
            alpha_per_voxel=alpha_per_voxel, p_threshold=p_threshold, device=device,
            progress=lambda s: say(f"  fitting {s} ({owner[s].load(s).shape[1]} features)"), voxel_batch=voxel_batch,
        )
    seconds_fit = time.perf_counter() - t_fit

    table = voxel_table(study_obj, model, fitted, snr, p_snr, stationary, note)
    meta = {
        "study": str(Path(study_obj.path).resolve()),
        "study_name": study_obj.name,
        "subject": study_obj.subject,
        "rois": study_obj.rois,
        "spaces": model.spaces,
        "stores": [{"path": str(Path(s.path).resolve()), "model": s.manifest.get("model"),
                    "weights": s.manifest.get("weights"), "spaces": list(s.spaces)} for s in stores],
        "alphas": {s: _jsonable(f.alpha) for s, f in model.per_space.items()},
        "alpha_per_voxel": alpha_per_voxel,
        "voxel_batch": voxel_batch,
        "alpha_grid": None if alphas is None else [float(a) for a in alphas],
        "solver": {s: f.solver for s, f in model.per_space.items()},
        "cv": cv,
        "thresholds": {"p_snr": p_snr_threshold, "p": p_threshold},
        "n_train": study_obj.n_train,
        "n_test": study_obj.n_test,
        "n_voxels": study_obj.n_voxels,
        "n_excluded": n_bad,
        "n_stationary": int(len(fitted)),
        "n_significant": int(model.significant.sum()),
        "seed": seed,
        "device": device,
        "engine": "dask" if on_dask else "single-process",
        "versions": _versions(),
        "timings": {"fit_s": round(seconds_fit, 3), "total_s": None,
                    "per_space_s": {s: round(t, 3) for s, t in model.timings.items()}},
    }
    with atomic_directory(out, force=force) as tmp:
        write_tsv(tmp / "voxels.tsv", table)
        if study_obj.mask is not None:
            from .nifti import write_volume

            order = {s: k + 1 for k, s in enumerate(model.spaces)}
            write_volume(np.where(stationary, table["test_r"].astype(float), np.nan), study_obj, tmp / "test_r.nii.gz",
                         fill=np.nan)  # outside the mask is "no data", not r = 0
            layer = np.array([order.get(s, 0) for s in table["best_space"]], dtype=float)
            write_volume(layer, study_obj, tmp / "best_space.nii.gz")
            meta["best_space_codes"] = order
        meta["timings"]["total_s"] = round(time.perf_counter() - t0, 3)
        (tmp / "fit.json").write_text(json.dumps(meta, indent=2) + "\n")
    say(f"wrote {out}: {int(model.significant.sum())} of {len(fitted)} fitted voxels significant "
        f"(p < {p_threshold:g}) in {time.perf_counter() - t0:.1f} s")
    return out


def voxel_table(study: Study, model: ModelFit, fitted: np.ndarray, snr, p_snr, stationary, note) -> dict:
    """The rows of voxels.tsv: every voxel, fit columns empty where not fitted."""
    n = study.n_voxels

    def spread(values, fill=np.nan, dtype=float):
        full = np.full(n, fill, dtype=dtype if dtype is not object else object)
        full[fitted] = values
        return full

    table = {
        "voxel": np.arange(n),
        "roi": np.asarray(study.roi, dtype=object),
        "snr": snr,
        "p_snr": p_snr,
        "stationary": np.where(np.isnan(p_snr), "", np.where(stationary, "true", "false")).astype(object),
        "best_space": spread(model.best_space, "", object),
        "cv_r": spread(model.cv_r),
        "test_r": spread(model.test_r),
        "p_value": spread(model.p_value),
        "significant": spread(np.where(model.significant, "true", "false"), "", object),
        "explained_variance": spread(model.explained_variance),
    }
    for s in model.spaces:
        table[f"cv_r__{s}"] = spread(model.per_space[s].cv_r)
    for s in model.spaces:
        table[f"test_r__{s}"] = spread(model.per_space[s].test_r)
    alpha = np.empty(len(fitted))
    for s in model.spaces:
        chosen = model.best_space == s
        alpha[chosen] = np.broadcast_to(np.asarray(model.per_space[s].alpha, dtype=float), chosen.shape)[chosen]
    table["alpha"] = spread(alpha)  # ridge penalty of the best space, for refits (tuning)
    table["note"] = note
    return table


def _jsonable(alpha):
    if np.ndim(alpha) == 0:
        return float(alpha)
    values, counts = np.unique(np.asarray(alpha), return_counts=True)
    return {"per_voxel": True, "distinct": {repr(float(v)): int(c) for v, c in zip(values, counts)}}


def _versions() -> dict:
    import scipy
    import torch

    from importlib.metadata import PackageNotFoundError, version

    try:
        own = version("pixels2voxels")
    except PackageNotFoundError:
        own = "unknown"
    return {"pixels2voxels": own, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "torch": torch.__version__, "platform": platform.platform()}
