"""Voxel tuning (the seed's Fig. 9.4): rank a large image collection by predicted response.

For each chosen voxel the ridge model of its best space is refitted on the
study's training images (features from the fit's store, the fit's alpha) to get
primal weights; the collection is then streamed through the feature extractor
that made that store (rebuilt from its manifest: model, weights, layers,
preprocessing) and through the voxel models, keeping only a running top-k and
bottom-k per voxel. The collection's features are never stored: memory holds
one batch of features, the models and the (voxels, k) extremes, whatever the
collection's size.

Collections: ``"embedded"`` (the synthetic-stimulus generator, seed
``seed + TUNING_SEED_OFFSET``, so it never repeats a study's images; its
category labels come along), an ``.npy`` uint8 (N, H, W, 3) array (read a batch
at a time) or a folder of images (sorted by name). Images are resized to the
study's stimulus size, as the store's images were.

A killed run resumes: after every chunk the extremes and the next image index
are written to ``.<out>.tuning/`` beside ``out``; a rerun with the same
arguments continues from there. The result directory is written atomically.

Over 400 lines: one job, read top to bottom as its steps (refit, rebuild, stream, write).
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from encoding.base.atomic import atomic_directory, atomic_file
from encoding.base.errors import InputError
from encoding.base.hardware import peak_rss_mib
from encoding.fit import FitDirectory, load_fit, study_rois
from encoding.model.extremes import Extremes, update_extremes
from features.collections import open_collection
from features.rebuild import StreamSource, check_reproduces, rebuild_source

# ---------------------------------------------------------------- voxel models


@dataclass
class VoxelModels:
    """Primal models of the chosen voxels on one space, exactly as :meth:`RidgeCV.predict` applies them:

    ``response = clip((features - mean) / scale, -bound, bound) @ coef + intercept``
    (the ridge's training z-scoring, clipped as it clips new data).
    """

    space: str
    columns: np.ndarray  # positions of these voxels among the chosen voxels
    mean: np.ndarray  # (p,) float32
    scale: np.ndarray  # (p,) float32
    bound: float
    coef: np.ndarray  # (p, v) float32, weights of the z-scored features
    intercept: np.ndarray  # (v,) float64
    alpha: np.ndarray  # (v,)
    refit_test_r: np.ndarray  # (v,) test r of the refitted model (should equal the fit's)


def _refit_voxels(X_train, Y_train, X_test, Y_test, alpha: float, device: str = "cpu") -> dict:
    """Ridge at one fixed ``alpha``; the fields of :class:`VoxelModels` and the refit's test r (v,)."""
    from encoding.ridge import RidgeCV
    from encoding.stats import pearson_r

    model = RidgeCV(alphas=[alpha], cv=2, device=device, progress=False).fit(X_train, Y_train)
    test_r = np.atleast_1d(pearson_r(model.predict(X_test), Y_test))
    return dict(mean=model.mean_.astype(np.float32), scale=model.scale_.astype(np.float32), bound=model.z_bound_,
                coef=model.coef_for(np.arange(Y_train.shape[1])).astype(np.float32),
                intercept=np.asarray(model.intercept_, dtype=np.float64), refit_test_r=test_r)



# ---------------------------------------------------------------- the run


@dataclass
class TuningResult:
    """What :func:`run_tuning` found; arrays are (n_voxels, k)."""

    out: Path
    voxels: np.ndarray
    roi: list[str]
    best_space: list[str]
    test_r: np.ndarray
    refit_test_r: np.ndarray
    top_index: np.ndarray
    top_predicted: np.ndarray
    bottom_index: np.ndarray
    bottom_predicted: np.ndarray
    n_images: int
    notes: list[str] = field(default_factory=list)


def _choose_voxels(fit: FitDirectory, voxels: Sequence[int] | None, rois: list[str] | None) -> np.ndarray:
    """``voxels`` checked, or the best significant voxel (by test r) of each ROI in study order."""
    fitted = fit.stationary & (fit.best_space != "")
    if voxels is not None:
        voxels = np.asarray(list(voxels), dtype=np.int64)
        bad = [int(v) for v in voxels if not 0 <= v < fit.n_voxels or not fitted[v]]
        if bad:
            raise InputError(f"voxel(s) {', '.join(map(str, bad))} were not fitted (or do not exist)", fit.path / "voxels.tsv")
        if len(voxels) == 0:
            raise InputError("no voxels given")
        return voxels
    roi, test_r, significant = fit.roi, fit.test_r, fit.significant
    order = list(rois or []) + [r for r in dict.fromkeys(roi) if r not in (rois or [])]
    chosen = []
    for name in order:
        candidates = np.flatnonzero((roi == name) & significant & fitted)
        if candidates.size:
            chosen.append(int(candidates[np.argmax(test_r[candidates])]))
    if not chosen:
        raise InputError("no voxel is significantly predicted; pass --voxels to choose some", fit.path / "voxels.tsv")
    return np.array(chosen, dtype=np.int64)


def _checkpoint_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.tuning"


def _save_checkpoint(directory: Path, config: dict, state: Extremes, next_image: int) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    with atomic_file(directory / "state.npz") as tmp:
        np.savez(tmp, top_values=state.top_values, top_index=state.top_index, bottom_values=state.bottom_values,
                 bottom_index=state.bottom_index, next_image=np.int64(next_image))
    (directory / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")


def _load_checkpoint(directory: Path, config: dict) -> tuple[Extremes, int] | None:
    try:
        saved = json.loads((directory / "config.json").read_text())
        with np.load(directory / "state.npz") as z:
            state = Extremes(z["top_values"], z["top_index"], z["bottom_values"], z["bottom_index"])
            next_image = int(z["next_image"])
    except (OSError, ValueError, KeyError):
        return None
    return (state, next_image) if saved == config else None


def fit_voxel_models(fit_dir: FitDirectory, study, chosen: np.ndarray, store_of: dict[str, Path],
                     device: str = "cpu") -> list[VoxelModels]:
    """Refit the chosen voxels on their best spaces: one model per (space, alpha).

    The alpha is the voxel's ``alpha`` column of voxels.tsv (exact for per-voxel
    alphas), else the space's alpha in fit.json; targets are the repeat-averaged
    responses, as in ``p2v fit``.
    """
    from features.store import open_store

    best = fit_dir.best_space[chosen]
    voxel_alpha = fit_dir.voxels.get("alpha")
    n_train = study.n_train
    groups: list[VoxelModels] = []
    for space in dict.fromkeys(best):
        if space not in store_of:
            raise InputError(f"fit.json lists no store holding space {space!r}", fit_dir.path / "fit.json")
        cols = np.flatnonzero(best == space)
        if voxel_alpha is not None:
            alphas = np.asarray(voxel_alpha, dtype=float)[chosen[cols]]
        elif isinstance(fit_dir.meta.get("alphas", {}).get(space), (int, float)):
            alphas = np.full(len(cols), float(fit_dir.meta["alphas"][space]))
        else:
            raise InputError(f"no alpha for space {space!r}: voxels.tsv lacks column alpha and fit.json's is not "
                             "one number", fit_dir.path / "fit.json")
        X = open_store(store_of[space]).load(space)
        print(f"refitting {len(cols)} voxel(s) on {space} ({X.shape[1]} features)")
        for alpha in np.unique(alphas):
            sub = cols[alphas == alpha]
            v = chosen[sub]
            Y_train = np.asarray(study.responses_train[:, :, v], dtype=np.float32).mean(0)
            Y_test = np.asarray(study.responses_test[:, :, v], dtype=np.float32).mean(0)
            fitted = _refit_voxels(X[:n_train], Y_train, X[n_train:], Y_test, float(alpha), device)
            groups.append(VoxelModels(space=space, columns=sub, alpha=np.full(len(sub), alpha), **fitted))
    return groups


def _stream_extremes(coll, streams: list[StreamSource], groups: list[VoxelModels], state: Extremes, start: int,
                    batch_size: int, chunk_size: int, checkpoint, device: str = "cpu") -> Extremes:
    """Predict every voxel's response to images ``start..`` of ``coll``, batch by batch, keeping the extremes.

    ``checkpoint(state, next_image)`` is called every ``chunk_size`` images.
    Memory holds one batch of features: nothing of the collection is kept but indices.
    """
    from tqdm.auto import tqdm

    n_voxels = state.top_values.shape[0]
    def on(a, dtype=torch.float32):
        return torch.as_tensor(a, device=device, dtype=dtype)

    on_device = [(g, on(g.mean), on(g.scale), on(g.coef), on(g.intercept, torch.float64)) for g in groups]
    since_checkpoint = 0
    with tqdm(total=coll.n, initial=start, unit="img", desc="tuning") as bar:
        for first in range(start, coll.n, batch_size):
            stop = min(first + batch_size, coll.n)
            images, labels = coll.batch(first, stop)
            features = {}
            for stream in streams:
                features.update(stream.features(images, labels, device))
            predicted = np.empty((stop - first, n_voxels))
            for g, mean, scale, coef, intercept in on_device:
                z = ((features[g.space].float() - mean) / scale).clamp_(-g.bound, g.bound)
                predicted[:, g.columns] = (z @ coef).double().add_(intercept).cpu().numpy()
            del features
            state = update_extremes(state, predicted, np.arange(first, stop))
            since_checkpoint += stop - first
            bar.update(stop - first)
            if since_checkpoint >= chunk_size and stop < coll.n:
                checkpoint(state, stop)
                since_checkpoint = 0
    return state


def run_tuning(
    fit: str | Path,
    out: str | Path,
    collection: str | Path = "embedded",
    n_images: int = 20000,
    voxels: Sequence[int] | None = None,
    k: int = 6,
    batch_size: int = 64,
    device: str = "cpu",
    seed: int = 0,
    force: bool = False,
    chunk_size: int = 1024,
) -> TuningResult:
    """Rank a collection by each chosen voxel's predicted response; write a montage and a table.

    Parameters
    ----------
    fit : path
        Fit directory (its stores and study must still exist).
    out : path
        Output directory, written atomically: ``montage.png``/``.svg``,
        ``tuning.tsv`` (voxel, roi, best_space, which, rank, image, predicted
        [, categories]) and ``tuning.json``.
    collection : str or path
        ``"embedded"``, an ``.npy`` uint8 image array, or a folder of images.
    n_images : int
        Size of the embedded collection (others are used whole).
    voxels : sequence of int, optional
        Voxel indices; default the best significant voxel of each ROI.
    k : int
        Images kept at each end.
    batch_size : int
        Images per forward pass.
    device : str
    seed : int
        Embedded collection: generator seed ``seed + TUNING_SEED_OFFSET``.
    force : bool
        Overwrite an existing ``out``.
    chunk_size : int
        Images between checkpoints.
    """
    t0 = time.perf_counter()
    out = Path(out)
    fit_dir, study = _check_tuning_inputs(fit, out, k, batch_size, chunk_size, force)
    chosen = _choose_voxels(fit_dir, voxels, study_rois(fit_dir) or study.rois)
    size = tuple(int(s) for s in study.stimuli_train.shape[1:3])
    coll = open_collection(collection, n_images, size, seed)
    notes: list[str] = []
    store_of = {space: Path(entry["path"]) for entry in fit_dir.meta.get("stores", []) for space in entry.get("spaces", [])}

    groups = fit_voxel_models(fit_dir, study, chosen, store_of, device)
    refit_r = _refit_agreement(groups, fit_dir.test_r[chosen], notes)
    streams = _rebuild_streams(groups, store_of, study, coll, device, notes)
    config = {"fit": str(fit_dir.path.resolve()), "collection": coll.describe(), "voxels": chosen.tolist(), "k": int(k),
              "batch_size": int(batch_size), "models_sha256": _models_sha256(groups)}
    ckpt = _checkpoint_dir(out)
    state, next_image = _resume_or_start(ckpt, config, len(chosen), k, coll.n)

    t_stream = time.perf_counter()
    state = _stream_extremes(coll, streams, groups, state, next_image, batch_size, chunk_size,
                            lambda st, stop: _save_checkpoint(ckpt, config, st, stop), device)
    seconds_stream = time.perf_counter() - t_stream
    _save_checkpoint(ckpt, config, state, coll.n)

    result = TuningResult(
        out=out, voxels=chosen, roi=[str(r) for r in fit_dir.roi[chosen]],
        best_space=[str(s) for s in fit_dir.best_space[chosen]], test_r=fit_dir.test_r[chosen], refit_test_r=refit_r,
        top_index=state.top_index, top_predicted=state.top_values, bottom_index=state.bottom_index,
        bottom_predicted=state.bottom_values, n_images=coll.n, notes=notes,
    )
    _write_outputs(result, coll, config, streams, seconds_stream, coll.n - next_image, t0, force)
    shutil.rmtree(ckpt, ignore_errors=True)
    return result


def _check_tuning_inputs(fit, out: Path, k: int, batch_size: int, chunk_size: int, force: bool):
    """The fit directory and its study, checked before any model is refitted."""
    from encoding.study import load_study

    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if k < 1 or batch_size < 1 or chunk_size < 1:
        raise InputError("--k, --batch-size and the chunk size must be at least 1")
    fit_dir = load_fit(fit)
    if not fit_dir.meta.get("study"):
        raise InputError("does not record its study (key 'study')", fit_dir.path / "fit.json")
    study = load_study(fit_dir.meta["study"])
    if study.n_voxels != fit_dir.n_voxels:
        raise InputError(f"has {fit_dir.n_voxels} voxels, its study has {study.n_voxels}", fit_dir.path / "voxels.tsv")
    return fit_dir, study


def _refit_agreement(groups: list[VoxelModels], fit_test_r: np.ndarray, notes: list[str]) -> np.ndarray:
    """The refitted models' test r (chosen voxels' order); a note where it strays from the fit's."""
    refit_r = np.empty(len(fit_test_r))
    for g in groups:
        refit_r[g.columns] = g.refit_test_r
    mismatch = np.abs(refit_r - fit_test_r)
    if (mismatch > 1e-3).any():
        notes.append(f"refitted models differ from the fit's test r by up to {mismatch.max():.3g}")
        print(f"WARNING: {notes[-1]}")
    return refit_r


def _rebuild_streams(groups: list[VoxelModels], store_of: dict[str, Path], study, coll, device: str,
                    notes: list[str]) -> list[StreamSource]:
    """The extractor of every store the models read, rebuilt and checked against the store's first rows."""
    from features.store import open_store

    size = int(study.stimuli_train.shape[1])
    streams = []
    for path in dict.fromkeys(store_of[g.space] for g in groups):
        store = open_store(path)
        spaces = [s for s in store.spaces if s in {g.space for g in groups}]
        stream = rebuild_source(store, spaces, device, size, coll.label_names)
        check_reproduces(stream, store, np.asarray(study.stimuli_train[:4]), device)
        streams.append(stream)
        if "random" in stream.description:
            notes.append(f"{', '.join(spaces)}: {stream.description} - an untrained network, not ImageNet features")
            print(f"note: {notes[-1]}")
    return streams


def _models_sha256(groups: list[VoxelModels]) -> str:
    digest = hashlib.sha256()
    for g in groups:
        digest.update(g.coef.tobytes())
        digest.update(g.intercept.tobytes())
    return digest.hexdigest()


def _resume_or_start(ckpt: Path, config: dict, n_voxels: int, k: int, n_images: int) -> tuple[Extremes, int]:
    """The checkpoint's extremes and next image when it was made with ``config``; else empty extremes at image 0."""
    resumed = _load_checkpoint(ckpt, config) if ckpt.is_dir() else None
    if resumed is not None:
        print(f"resuming the interrupted tuning run at image {resumed[1]} of {n_images} ({ckpt})")
        return resumed
    if ckpt.is_dir():
        print(f"discarding the checkpoint in {ckpt}: it was made with other arguments")
        shutil.rmtree(ckpt)
    return Extremes.empty(n_voxels, k), 0


def _write_outputs(result: TuningResult, coll, config: dict, streams, seconds_stream: float, streamed: int, t0: float,
                   force: bool) -> None:
    from encoding.base.tsv import write_tsv
    from encoding.viz.montage import plot_montage

    k = result.top_index.shape[1]
    index = np.concatenate([result.top_index, result.bottom_index], axis=1)  # (V, 2k)
    flat = np.unique(index[index >= 0])
    images, labels = coll.images(flat)
    position = {int(i): p for p, i in enumerate(flat)}
    rows = {name: [] for name in ("voxel", "roi", "best_space", "test_r", "which", "rank", "image", "predicted")}
    if labels is not None:
        rows["categories"] = []
    for v in range(len(result.voxels)):
        for which, idx, pred in (("top", result.top_index[v], result.top_predicted[v]),
                                 ("bottom", result.bottom_index[v], result.bottom_predicted[v])):
            for rank, (i, p) in enumerate(zip(idx, pred), start=1):
                if i < 0:
                    continue
                rows["voxel"].append(int(result.voxels[v]))
                rows["roi"].append(result.roi[v])
                rows["best_space"].append(result.best_space[v])
                rows["test_r"].append(float(result.test_r[v]))
                rows["which"].append(which)
                rows["rank"].append(rank)
                rows["image"].append(int(i))
                rows["predicted"].append(float(p))
                if labels is not None:
                    present = labels[position[int(i)]]
                    rows["categories"].append(",".join(n for n, on in zip(coll.label_names, present) if on) or "-")
    table = {name: np.array(values, dtype=object if name in ("roi", "best_space", "which", "categories") else None)
             for name, values in rows.items()}
    cells = [[images[position[int(i)]] if i >= 0 else None for i in row] for row in index]
    titles = [f"voxel {v} · {roi}\n{space} · r = {r:.2f}"
              for v, roi, space, r in zip(result.voxels, result.roi, result.best_space, result.test_r)]
    peak_mb = peak_rss_mib()
    summary = {
        **config,
        "voxels": [{"voxel": int(v), "roi": roi, "best_space": s, "test_r": float(r), "refit_test_r": float(rr)}
                   for v, roi, s, r, rr in zip(result.voxels, result.roi, result.best_space, result.test_r, result.refit_test_r)],
        "feature_sources": [{"store": str(s.store_path), "spaces": s.spaces, "extractor": s.description} for s in streams],
        "n_images": result.n_images,
        "images_streamed_this_run": int(streamed),
        "stream_seconds": round(seconds_stream, 3),
        "images_per_second": round(streamed / seconds_stream, 1) if seconds_stream > 0 else None,
        "total_seconds": round(time.perf_counter() - t0, 3),
        "peak_rss_mb": round(peak_mb, 1),
        "notes": result.notes,
    }
    with atomic_directory(result.out, force=force) as tmp:
        write_tsv(tmp / "tuning.tsv", table)
        fig = plot_montage(cells, titles, k)
        fig.savefig(tmp / "montage.png", dpi=120)
        fig.savefig(tmp / "montage.svg", dpi=120)
        (tmp / "tuning.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {result.out}: {len(result.voxels)} voxels x top/bottom {k} of {result.n_images} images "
          f"({summary['images_per_second']} images/s, peak RSS {peak_mb:.0f} MB)")
