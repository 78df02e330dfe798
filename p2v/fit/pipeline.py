"""``p2v fit``: a study and feature stores in, the fit directory out.

The seed's protocol, step by step:

1. *Usable voxels* — voxels with NaN/Inf or constant responses are excluded
   (counted in a warning, marked in ``voxels.tsv``), so they never touch the fit.
2. *Stationarity filter* — SNR and p_SNR from the same presentations: by
   default the training ones, as the seed (``p_snr_from``: ``train``, or
   ``all``, ``test``, ``pooled``, which select on test presentations too and
   print and record a notice of the measured selection bias; see
   :func:`encoding.reliability.p_snr_sources.p_snr_from`); only voxels with p_SNR < 0.001
   are fitted.
3. *Per-space ridge* — for each candidate space, ridge on the repeat-averaged
   training responses, alpha by 5-fold CV (one per space, or per voxel).
4. *Optimal space* — each voxel's best space by CV accuracy.
5. *Accuracy* — Pearson r with the repeat-averaged test responses, its
   p-value, significance at p < 0.001 and explained variance r^2.
6. *Joint model* (``--joint``, :func:`p2v.fit.joint.fit_joint`) — one banded ridge
   over all candidate spaces on the same voxels, folds and alpha grid, penalties
   chosen by ``--joint-scoring`` (default R^2), and the variance partition of its
   test predictions: what each space explains uniquely, and what they share;
   beside it the slope of the test responses on the joint prediction and each
   space's R^2 alone. It only adds columns: steps 1-5 are computed as without it.
7. *Noise ceiling* — every usable voxel's explainable variance of a single
   test presentation, bias-corrected for the number of test repeats R
   (``ev - (1 - ev) / (R - 1)``, :func:`encoding.reliability.measures.explainable_variance`),
   as ``noise_ceiling``; the report steps it up to the R-repeat mean the
   accuracy is measured against.

Fit directory (contract): ``voxels.tsv``, ``fit.json`` and, when the study has a
mask, one ``<measure>.nii.gz`` per per-voxel measure of ``voxels.tsv``
(:data:`VOLUME_COLUMNS`: ``test_r``, ``cv_r``, ``p_value``, ``significant``, ...)
and ``best_space.nii.gz`` with ``best_space.json`` naming its codes.

Over 400 lines: one command's steps, each a function ``fit_study`` names in order.
"""
from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.base.hardware import peak_rss_mib
from encoding.base.sys_info import versions
from encoding.base.tsv import write_tsv
from encoding.model.best_space import ModelFit, fit_candidate_spaces
from encoding.reliability.measures import explainable_variance as compute_explainable_variance
from encoding.reliability.measures import usable_voxels
from encoding.reliability.p_snr_sources import DEFAULT_P_SNR_FROM, P_SNR_SOURCES, circular_notice, snr_from
from encoding.reliability.p_snr_sources import p_snr_from as compute_p_snr_from
from encoding.study import Study, load_study
from p2v.fit.joint import PARTITIONS, JointFit, alpha_summary, fit_joint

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


@dataclass
class FitInputs:
    """A checked request: the study, its feature stores and the candidate spaces, in order."""

    study: Study
    stores: list
    owner: dict  # space -> the store holding it
    candidates: list[str]


@dataclass
class Stationarity:
    """Steps 1 and 2 of the protocol, per voxel of the study."""

    usable: np.ndarray  # (V,) bool: finite and not constant
    snr: np.ndarray  # (V,) NaN where not usable
    p_snr: np.ndarray
    stationary: np.ndarray  # (V,) bool: usable and p_SNR < threshold
    fitted: np.ndarray  # indices of the stationary voxels
    note: np.ndarray  # (V,) object: why a voxel was excluded
    n_excluded: int
    seconds: float = 0.0
    peak_rss_mib: float = 0.0  # the process's, once the filter is done


@dataclass
class SpaceFits:
    """Steps 3-5: the model of every fitted voxel, and how it was computed."""

    model: ModelFit
    engine: str  # "single-process" | "dask"
    voxel_batch: int | None
    seconds: float


def check_fit_inputs(study, feature_stores, out: Path, spaces, cv: int, alphas, voxel_batch, force: bool,
                     joint: bool = False, joint_iter: int = 20, partition: str = "product",
                     p_snr_from: str = DEFAULT_P_SNR_FROM, scoring: str = "r", joint_scoring: str = "r2") -> FitInputs:
    """Everything that can be checked before reading a response: InputError on the first problem."""
    from encoding.ridge.scores import SCORINGS  # numpy only: no torch before the fit

    for option, value in (("--scoring", scoring), ("--joint-scoring", joint_scoring)):
        if value not in SCORINGS:
            raise InputError(f"{option} must be one of {', '.join(SCORINGS)}, got {value!r}")
    if joint and partition not in PARTITIONS:
        raise InputError(f"--partition must be one of {', '.join(PARTITIONS)}, got {partition!r}")
    if joint and joint_iter < 1:
        raise InputError(f"--joint-iter must be at least 1, got {joint_iter}")
    if out is not None and out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if p_snr_from not in P_SNR_SOURCES:
        raise InputError(f"--p-snr-from must be one of {', '.join(P_SNR_SOURCES)}, got {p_snr_from!r}")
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
    if joint and len(candidates) < 2:
        raise InputError(f"--joint needs at least two candidate spaces, got {', '.join(candidates)}")
    return FitInputs(study_obj, stores, owner, candidates)


def stationarity_filter(study: Study, p_snr_threshold: float, say, p_snr_from: str = DEFAULT_P_SNR_FROM) -> Stationarity:
    """Steps 1-2: exclude unusable voxels, then keep those whose responses repeat (p_SNR from ``p_snr_from``)."""
    start = time.perf_counter()
    R_train, R_test = study.responses_train, study.responses_test
    usable = usable_voxels(R_train) & usable_voxels(R_test)
    n_bad = int((~usable).sum())
    note = np.array([""] * study.n_voxels, dtype=object)
    if n_bad:
        finite = np.isfinite(R_train).all(axis=(0, 1)) & np.isfinite(R_test).all(axis=(0, 1))
        note[~finite] = "non-finite responses"
        note[finite & ~usable] = "constant responses"
        warnings.warn(f"{n_bad} voxel(s) excluded: {int((~finite).sum())} with NaN/Inf, "
                      f"{int((finite & ~usable).sum())} with constant responses", stacklevel=3)
        say(f"warning: {n_bad} voxel(s) excluded ({int((~finite).sum())} NaN/Inf, {int((finite & ~usable).sum())} constant)")
    idx_usable = np.flatnonzero(usable)
    snr = np.full(study.n_voxels, np.nan)
    p_snr = np.full(study.n_voxels, np.nan)
    usable_train = np.asarray(R_train[:, :, idx_usable])  # read once, for the SNR and p_SNR
    usable_test = np.asarray(R_test[:, :, idx_usable])
    snr[idx_usable] = snr_from(usable_train, usable_test, p_snr_from)
    p_snr[idx_usable] = compute_p_snr_from(usable_train, usable_test, p_snr_from)
    stationary = usable & (p_snr < p_snr_threshold)
    fitted = np.flatnonzero(stationary)
    if len(fitted) == 0:
        raise InputError(f"no voxel passes the stationarity filter (p_SNR < {p_snr_threshold:g})", study.path)
    return Stationarity(usable, snr, p_snr, stationary, fitted, note, n_bad, time.perf_counter() - start,
                        peak_rss_mib())


def fit_candidates(inputs: FitInputs, fitted: np.ndarray, *, alphas, cv: int, alpha_per_voxel: bool, p_threshold: float,
               device: str, voxel_batch, client, workers, scheduler, verbose: bool, say,
               scoring: str = "r") -> SpaceFits:
    """Steps 3-5 for the fitted voxels, in this process or on Dask (the same numbers with the same batches)."""
    study, owner, candidates = inputs.study, inputs.owner, inputs.candidates
    start = time.perf_counter()
    if client is not None or workers is not None or scheduler is not None:
        from p2v.fit.distributed import dask_client, default_voxel_batch, n_workers
        from p2v.fit.distributed import fit_spaces as fit_on_dask

        with dask_client(client, scheduler, workers) as dask:
            say(f"  fitting {', '.join(candidates)} on Dask ({dask.scheduler.address})")
            # fixed here and recorded: the batches decide the last bits (a single-process fit with them matches)
            voxel_batch = voxel_batch or default_voxel_batch(len(fitted), n_workers(dask))
            model = fit_on_dask(dask, study.path, {s: owner[s].path for s in candidates}, fitted, alphas=alphas,
                                cv=cv, alpha_per_voxel=alpha_per_voxel, p_threshold=p_threshold, device=device,
                                voxel_batch=voxel_batch, progress=None if verbose else False, scoring=scoring)
        return SpaceFits(model, "dask", voxel_batch, time.perf_counter() - start)

    Y_train, Y_test = mean_responses(study, fitted)

    def loader(space):
        def load():
            X = owner[space].load(space)
            return X[: study.n_train], X[study.n_train:]
        return load

    model = fit_candidate_spaces(
        {s: loader(s) for s in candidates}, Y_train, Y_test, alphas=alphas, cv=cv,
        alpha_per_voxel=alpha_per_voxel, p_threshold=p_threshold, device=device,
        progress=lambda s: say(f"  fitting {s} ({owner[s].load(s).shape[1]} features)"), voxel_batch=voxel_batch,
        scoring=scoring,
    )
    for space, fit in model.per_space.items():
        say(f"  {space}: {fit.seconds:.1f} s, peak resident memory so far {fit.peak_rss_mib / 1024:.2f} GiB")
    return SpaceFits(model, "single-process", voxel_batch, time.perf_counter() - start)


def mean_responses(study: Study, fitted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The repeat-averaged training and test responses (n, len(fitted)) of the fitted voxels, float32."""
    return (np.asarray(study.responses_train[:, :, fitted], dtype=np.float32).mean(0),
            np.asarray(study.responses_test[:, :, fitted], dtype=np.float32).mean(0))


def fit_metadata(inputs: FitInputs, filt: Stationarity, fits: SpaceFits, *, alphas, cv: int, alpha_per_voxel: bool,
                 p_snr_threshold: float, p_threshold: float, seed: int, device: str,
                 joint: JointFit | None = None, p_snr_from: str = DEFAULT_P_SNR_FROM, scoring: str = "r") -> dict:
    """``fit.json``: what was fitted, how, with which versions and how long it took (and the joint model's settings)."""
    study, model = inputs.study, fits.model
    peaks = {s: f.peak_rss_mib for s, f in model.per_space.items()}  # None on Dask: the workers hold the memory
    meta = {
        "study": str(Path(study.path).resolve()),
        "study_name": study.name,
        "subject": study.subject,
        "rois": study.rois,
        "spaces": model.spaces,
        "stores": [{"path": str(Path(s.path).resolve()), "model": s.manifest.get("model"),
                    "weights": s.manifest.get("weights"), "spaces": list(s.spaces)} for s in inputs.stores],
        "alphas": {s: alpha_summary(f.alpha) for s, f in model.per_space.items()},
        "alpha_per_voxel": alpha_per_voxel,
        "scoring": scoring,
        "voxel_batch": fits.voxel_batch,
        "alpha_grid": None if alphas is None else [float(a) for a in alphas],
        "solver": {s: f.solver for s, f in model.per_space.items()},
        "cv_path": {s: f.cv_path for s, f in model.per_space.items()},
        "cv": cv,
        "thresholds": {"p_snr": p_snr_threshold, "p": p_threshold},
        "p_snr_from": p_snr_from,
        "p_snr_notice": circular_notice(p_snr_from),
        "n_train": study.n_train,
        "n_test": study.n_test,
        "repeats_test": int(study.responses_test.shape[0]),
        "n_voxels": study.n_voxels,
        "n_excluded": filt.n_excluded,
        "n_stationary": int(len(filt.fitted)),
        "n_significant": int(model.significant.sum()),
        "seed": seed,
        "device": device,
        "engine": fits.engine,
        "versions": versions(),
        "timings": {"fit_s": round(fits.seconds, 3), "total_s": None,
                    "per_space_s": {s: round(t, 3) for s, t in model.timings.items()},
                    "filter_s": round(filt.seconds, 3), "filter_peak_rss_mib": round(filt.peak_rss_mib, 1),
                    "per_space_peak_rss_mib": None if None in peaks.values() else
                    {s: round(v, 1) for s, v in peaks.items()}, "peak_rss_mib": None},
    }
    if joint is not None:
        meta["joint"] = joint.settings
        meta["timings"]["joint_s"] = round(joint.seconds, 3)
    return meta


#: Per-voxel measures of ``voxels.tsv`` written as ``<column>.nii.gz`` when the study has a mask
#: (NaN where a voxel has no value: not fitted, or not usable), beside ``best_space.nii.gz``.
VOLUME_COLUMNS = ("test_r", "cv_r", "p_value", "significant", "explained_variance", "snr", "p_snr", "noise_ceiling",
                  "joint_test_r", "joint_r2", "shared_r2", "joint_slope")
VOLUME_PREFIXES = ("unique_r2__",)


def _volume_columns(table: dict) -> list[str]:
    return [c for c in table if c in VOLUME_COLUMNS or c.startswith(VOLUME_PREFIXES)]


def _as_float(column) -> np.ndarray:
    """A voxels.tsv column as float: true/false as 1/0, empty as NaN."""
    values = np.asarray(column, dtype=object)
    out = np.full(len(values), np.nan)
    for i, v in enumerate(values):
        if isinstance(v, str):
            out[i] = {"true": 1.0, "false": 0.0}.get(v, np.nan)
        elif v is not None:
            out[i] = float(v)
    return out


def _write_volumes(tmp: Path, study: Study, table: dict, spaces: list[str]) -> dict:
    """Every per-voxel measure as a NIfTI on the study mask's grid (GIFTI per hemisphere on a surface study's
    mesh); ``best_space`` as codes named in a JSON side-car.

    Returns the codes (space -> integer; 0 is "not fitted").
    """
    from encoding.io.gifti import write_map

    for column in _volume_columns(table):
        write_map(_as_float(table[column]), study, tmp, column, fill=np.nan)  # outside the mask: no data
    codes = {s: k + 1 for k, s in enumerate(spaces)}
    write_map(np.array([codes.get(s, 0) for s in table["best_space"]], dtype=float), study, tmp, "best_space")
    side_car = {"codes": codes, "0": "not fitted (outside the mask, or failed the stationarity filter)"}
    (tmp / "best_space.json").write_text(json.dumps(side_car, indent=2) + "\n")
    return codes


def write_fit_directory(out: Path, study: Study, table: dict, model: ModelFit, meta: dict, t0: float,
                        force: bool) -> None:
    """``voxels.tsv``, ``fit.json`` and, for a study with a mask, its NIfTI maps: all or nothing."""
    with atomic_directory(out, force=force) as tmp:
        write_tsv(tmp / "voxels.tsv", table)
        if study.mask is not None or study.mesh is not None:
            meta["best_space_codes"] = _write_volumes(tmp, study, table, model.spaces)
        meta["timings"]["total_s"] = round(time.perf_counter() - t0, 3)
        meta["timings"]["peak_rss_mib"] = round(peak_rss_mib(), 1)
        (tmp / "fit.json").write_text(json.dumps(meta, indent=2) + "\n")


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
    p_snr_from: str = DEFAULT_P_SNR_FROM,
    device: str = "cpu",
    seed: int = 0,
    force: bool = False,
    verbose: bool = True,
    client=None,
    workers: int | None = None,
    scheduler: str | None = None,
    voxel_batch: int | None = None,
    joint: bool = False,
    partition: str = "product",
    joint_iter: int = 20,
    scoring: str = "r",
    joint_scoring: str = "r2",
    calibrate: bool = True,
) -> Path:
    """Run the protocol and write the fit directory ``out``; return its path.

    The per-space ridge runs in this process, or on Dask when one of ``client``
    (a ``distributed.Client``), ``scheduler`` (its address) or ``workers`` (a
    LocalCluster of that many processes) is given (:mod:`p2v.fit.distributed`);
    the fit directory is the same, to the last bit with the same ``voxel_batch``
    (voxels per task on Dask, per matrix product here; see :class:`RidgeCV`).
    Nothing in steps 1-5 is random: ``seed`` is recorded, and seeds the joint model's
    candidate weights. ``joint`` adds step 6 (:func:`fit_joint`: ``partition`` "product"
    or "set", ``joint_iter`` candidate weightings), in this process also after a Dask fit.
    ``scoring`` is the CV score choosing the per-space alphas (``r``, the seed's, or ``r2``), ``joint_scoring``
    the joint model's (default ``r2``); both are recorded in fit.json (``scoring``, ``joint.scoring``).
    ``calibrate=False`` leaves the joint model's predictions uncalibrated (fit.json's ``joint.calibration`` says so).
    """
    t0 = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    out = Path(out)
    inputs = check_fit_inputs(study, feature_stores, out, spaces, cv, alphas, voxel_batch, force, joint, joint_iter,
                              partition, p_snr_from, scoring, joint_scoring)
    filt = stationarity_filter(inputs.study, p_snr_threshold, say, p_snr_from)
    if circular_notice(p_snr_from):
        say(circular_notice(p_snr_from))
    say(f"{inputs.study.name}: {inputs.study.n_voxels} voxels, {len(filt.fitted)} pass the stationarity filter "
        f"(p_SNR < {p_snr_threshold:g} from {p_snr_from} presentations); candidate spaces: {', '.join(inputs.candidates)}")
    fits = fit_candidates(inputs, filt.fitted, alphas=alphas, cv=cv, alpha_per_voxel=alpha_per_voxel,
                          p_threshold=p_threshold, device=device, voxel_batch=voxel_batch, client=client,
                          workers=workers, scheduler=scheduler, verbose=verbose, say=say, scoring=scoring)
    joint_fit = None
    if joint:
        joint_fit = fit_joint(inputs, *mean_responses(inputs.study, filt.fitted), n_iter=joint_iter,
                              partition=partition, alphas=alphas, cv=cv, seed=seed, device=device,
                              voxel_batch=voxel_batch, verbose=verbose, say=say, scoring=joint_scoring,
                              calibrate=calibrate)
    table = voxel_table(inputs.study, fits.model, filt.fitted, filt.snr, filt.p_snr, filt.stationary, filt.note,
                        joint_fit, noise_ceiling=noise_ceiling(inputs.study, filt.usable))
    meta = fit_metadata(inputs, filt, fits, alphas=alphas, cv=cv, alpha_per_voxel=alpha_per_voxel,
                        p_snr_threshold=p_snr_threshold, p_threshold=p_threshold, seed=seed, device=device,
                        joint=joint_fit, p_snr_from=p_snr_from, scoring=scoring)
    write_fit_directory(out, inputs.study, table, fits.model, meta, t0, force)
    n_significant = int(fits.model.significant.sum())
    say(f"wrote {out}: {n_significant} of {len(filt.fitted)} fitted voxels significant "
        f"(p < {p_threshold:g}) in {time.perf_counter() - t0:.1f} s, peak resident memory {peak_rss_mib() / 1024:.2f} GiB")
    return out


def noise_ceiling(study: Study, usable: np.ndarray) -> np.ndarray:
    """Step 7: each usable voxel's explainable variance of one test presentation (bias-corrected); NaN elsewhere."""
    ceiling = np.full(study.n_voxels, np.nan)
    idx = np.flatnonzero(usable)
    ceiling[idx] = compute_explainable_variance(np.asarray(study.responses_test[:, :, idx]))
    return ceiling


def voxel_table(study: Study, model: ModelFit, fitted: np.ndarray, snr, p_snr, stationary, note,
                joint: JointFit | None = None, noise_ceiling=None) -> dict:
    """The rows of voxels.tsv: every voxel, fit columns empty where not fitted; the joint columns with ``joint``.

    ``noise_ceiling`` (V,), when given, becomes the column of that name after ``note`` (0.2.0's columns keep
    their positions), before the joint columns.
    """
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
    if noise_ceiling is not None:
        table["noise_ceiling"] = np.asarray(noise_ceiling, dtype=float)
    if joint is not None:  # after every column of a fit without it: readers by position are not moved
        table["joint_test_r"] = spread(joint.test_r)
        table["joint_r2"] = spread(joint.partition.joint)
        for s, unique in zip(joint.spaces, joint.partition.unique):
            table[f"unique_r2__{s}"] = spread(unique)
        table["shared_r2"] = spread(joint.partition.shared)
        table["joint_slope"] = spread(joint.slope)
        for s, single in zip(joint.spaces, joint.single_r2):
            table[f"single_r2__{s}"] = spread(single)
    return table
