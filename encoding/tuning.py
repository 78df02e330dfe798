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
"""
from __future__ import annotations

import hashlib
import json
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .atomic import atomic_directory, atomic_file
from .errors import InputError
from .report import FitDirectory, load_fit, study_rois

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".gif", ".ppm", ".webp"}


# ---------------------------------------------------------------- running extremes (pure)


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


# ---------------------------------------------------------------- collections


def _as_rgb(batch: np.ndarray, where) -> np.ndarray:
    batch = np.asarray(batch)
    if batch.dtype != np.uint8:
        raise InputError(f"dtype is {batch.dtype}, expected uint8 images", where)
    if batch.ndim == 3:
        return np.repeat(batch[..., None], 3, axis=3)
    if batch.ndim == 4 and batch.shape[3] in (1, 3, 4):
        return np.repeat(batch, 3, axis=3) if batch.shape[3] == 1 else np.ascontiguousarray(batch[..., :3])
    raise InputError(f"shape {batch.shape} is not (N, H, W, 3) RGB", where)


def _resize(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if images.shape[1:3] == size:
        return images
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(im).resize((size[1], size[0]), Image.BILINEAR)) for im in images])


class EmbeddedCollection:
    """The synthetic-stimulus generator: image i depends only on (seed, i); category labels known."""

    kind = "embedded"

    def __init__(self, n: int, size: tuple[int, int], seed: int):
        from synthetic_fmri.stimuli import CATEGORY_NAMES, TUNING_SEED_OFFSET

        if n < 1:
            raise InputError(f"--n-images must be at least 1, got {n}")
        self.n, self.size = int(n), size
        self.seed = int(seed) + TUNING_SEED_OFFSET
        self.label_names = tuple(CATEGORY_NAMES)

    def describe(self) -> dict:
        return {"kind": self.kind, "n": self.n, "generator_seed": self.seed, "size": list(self.size)}

    def batch(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        from synthetic_fmri.stimuli import generate_stimuli

        s = generate_stimuli(stop - start, size=self.size[0], seed=self.seed, start=start)
        return _resize(s.images, self.size), s.labels

    def images(self, index: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        from synthetic_fmri.stimuli import generate_stimuli

        sets = [generate_stimuli(1, size=self.size[0], seed=self.seed, start=int(i)) for i in index]
        return np.concatenate([s.images for s in sets]), np.concatenate([s.labels for s in sets])


class NpyCollection:
    """An .npy image array, opened afresh for every batch so no page of it stays mapped."""

    kind = "npy"
    label_names = None

    def __init__(self, path: Path, size: tuple[int, int]):
        self.path, self.size = path, size
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise InputError(f"cannot be read as a .npy array ({type(exc).__name__}: {exc})", path) from None
        if array.dtype != np.uint8 or array.ndim not in (3, 4) or (array.ndim == 4 and array.shape[3] not in (1, 3, 4)):
            raise InputError(f"is {array.dtype} {array.shape}, expected uint8 (N, H, W, 3) images", path)
        self.n = int(array.shape[0])
        del array

    def describe(self) -> dict:
        return {"kind": self.kind, "path": str(self.path.resolve()), "n": self.n, "size": list(self.size)}

    def _rows(self, index) -> np.ndarray:
        array = np.load(self.path, mmap_mode="r", allow_pickle=False)
        try:
            return _resize(_as_rgb(np.array(array[index]), self.path), self.size)
        finally:
            del array

    def batch(self, start: int, stop: int):
        return self._rows(slice(start, stop)), None

    def images(self, index: Sequence[int]):
        return self._rows(np.asarray(index, dtype=np.int64)), None


class FolderCollection:
    """A folder of image files, sorted by name; each converted to RGB and resized."""

    kind = "folder"
    label_names = None

    def __init__(self, path: Path, size: tuple[int, int]):
        self.path, self.size = path, size
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        if not self.files:
            raise InputError("folder holds no images", path)
        self.n = len(self.files)

    def describe(self) -> dict:
        return {"kind": self.kind, "path": str(self.path.resolve()), "n": self.n, "size": list(self.size)}

    def _load(self, files) -> np.ndarray:
        from PIL import Image

        out = []
        for file in files:
            try:
                with Image.open(file) as im:
                    out.append(np.asarray(im.convert("RGB").resize((self.size[1], self.size[0]), Image.BILINEAR)))
            except OSError as exc:
                raise InputError(f"cannot be read as an image ({exc})", file) from None
        return np.stack(out)

    def batch(self, start: int, stop: int):
        return self._load(self.files[start:stop]), None

    def images(self, index: Sequence[int]):
        return self._load([self.files[int(i)] for i in index]), None


def open_collection(collection: str | Path, n_images: int, size: tuple[int, int], seed: int):
    """``"embedded"``, an ``.npy`` file or a folder of images."""
    if str(collection) == "embedded":
        return EmbeddedCollection(n_images, size, seed)
    path = Path(collection)
    if path.is_dir():
        return FolderCollection(path, size)
    if path.is_file() and path.suffix == ".npy":
        return NpyCollection(path, size)
    raise InputError("collection must be 'embedded', an .npy image array or a folder of images", path)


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


def refit_voxels(X_train, Y_train, X_test, Y_test, alpha: float, device: str = "cpu") -> dict:
    """Ridge at one fixed ``alpha``; the fields of :class:`VoxelModels` and the refit's test r (v,)."""
    from .ridge import RidgeCV
    from .stats import pearson_r

    model = RidgeCV(alphas=[alpha], cv=2, device=device, progress=False).fit(X_train, Y_train)
    test_r = np.atleast_1d(pearson_r(model.predict(X_test), Y_test))
    return dict(mean=model.mean_.astype(np.float32), scale=model.scale_.astype(np.float32), bound=model.z_bound_,
                coef=model.coef_for(np.arange(Y_train.shape[1])).astype(np.float32),
                intercept=np.asarray(model.intercept_, dtype=np.float64), refit_test_r=test_r)


# ---------------------------------------------------------------- feature sources rebuilt from stores


@dataclass
class StreamSource:
    """Computes some spaces of one store for batches of collection images."""

    store_path: Path
    model: str
    spaces: list[str]
    n_features: dict[str, int]
    source: object | None  # features.extract.FeatureSource, None for categories
    round_float16: bool
    description: str
    label_columns: np.ndarray | None = None  # categories: collection label column per feature

    def features(self, images: np.ndarray, labels: np.ndarray | None, device: str) -> dict[str, torch.Tensor]:
        if self.source is None:
            if labels is None:
                raise InputError("the categories space needs category labels: only the embedded collection has them")
            return {self.spaces[0]: torch.as_tensor(labels[:, self.label_columns].astype(np.float32), device=device)}
        out = {s: torch.empty((len(images), self.n_features[s]), dtype=torch.float32, device=device) for s in self.spaces}
        self.source.compute(images, out)
        if self.round_float16:  # as the store's float16 rows were rounded
            out = {s: v.half().float() for s, v in out.items()}
        return out


def rebuild_source(store, spaces: list[str], device: str, image_size: int, label_names) -> StreamSource:
    """The extractor that made ``store``, for ``spaces`` only; InputError when it cannot be rebuilt."""
    from features.extract import ConvNetSource, make_source
    from features.store import describe_weights, normalise

    m = store.manifest
    model = m["model"]
    n_features = {s: store.n_features(s) for s in spaces}
    f16 = m.get("dtype") == "float16"
    if model == "categories":
        names = list(m.get("preprocessing", {}).get("names", []))
        if label_names is None:
            raise InputError("space categories needs category labels, which only the embedded collection has", store.path)
        missing = [n for n in names if n not in label_names]
        if missing:
            raise InputError(f"categories {', '.join(missing)} are not labelled in the embedded collection", store.path)
        columns = np.array([label_names.index(n) for n in names])
        return StreamSource(store.path, model, spaces, n_features, None, False, "category labels of the collection", columns)
    if model == "gabor":
        source = make_source("gabor", image_size=image_size, device=device)
        if normalise(source.fingerprint()["preprocessing"]) != normalise(m.get("preprocessing")):
            raise InputError("its Gabor pyramid differs from the kay2008 preset at this image size; cannot rebuild it", store.path)
        return StreamSource(store.path, model, spaces, n_features, source, f16, "Gabor pyramid (kay2008)")
    from features.convnet import load_convnet

    info = m.get("weights") or {}
    kind = info.get("kind")
    if kind == "random":
        weights = "random"
    elif kind == "imagenet":
        weights = "imagenet"
    elif kind == "file":
        weights = info.get("path")
    else:
        raise InputError(f"weights of kind {kind!r} cannot be rebuilt", store.path)
    nodes = m.get("nodes") or {}
    input_size = m.get("preprocessing", {}).get("input_size", [None])[0]
    extractor = load_convnet(model, weights=weights, seed=int(info.get("seed") or 0),
                             layers=[f"{s}={nodes[s]}" if s in nodes else s for s in spaces],
                             device=device, input_size=input_size)
    if info.get("state_dict_sha256") and extractor.weights_info.get("state_dict_sha256") != info["state_dict_sha256"]:
        raise InputError(f"the rebuilt {model} has other weights than the store's ({describe_weights(info)})", store.path)
    source = ConvNetSource(extractor, fast=bool(m.get("fast")))
    source.use_fast = bool((m.get("fast_path") or {}).get("used", False))
    return StreamSource(store.path, model, spaces, n_features, source, f16,
                        f"{model} ({describe_weights(info)})"
                        f"{', fast path ' + extractor.fast_plan.describe() if source.use_fast else ''}")


def check_reproduces(stream: StreamSource, store, images: np.ndarray, device: str) -> float:
    """Recompute the store's first rows; InputError unless they match. Returns the max abs difference."""
    if stream.source is None:
        return 0.0
    fresh = stream.features(images, None, device)
    worst = 0.0
    for space in stream.spaces:
        stored = np.asarray(store.load(space)[: len(images)], dtype=np.float32)
        new = fresh[space].cpu().numpy()
        scale = float(np.abs(stored).max()) or 1.0
        diff = float(np.abs(new - stored).max())
        worst = max(worst, diff / scale)
        loose = stream.round_float16 or (stream.source is not None and getattr(stream.source, "use_fast", False))
        ok = np.corrcoef(new.ravel(), stored.ravel())[0, 1] >= 0.999 if loose else diff <= 1e-4 * scale + 1e-6
        if not ok:
            raise InputError(f"the {stream.description} rebuilt from its manifest does not reproduce {space} "
                             f"(max |difference| {diff:.3g} of max |value| {scale:.3g})", store.path)
    return worst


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


def choose_voxels(fit: FitDirectory, voxels: Sequence[int] | None, rois: list[str] | None) -> np.ndarray:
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
            fitted = refit_voxels(X[:n_train], Y_train, X[n_train:], Y_test, float(alpha), device)
            groups.append(VoxelModels(space=space, columns=sub, alpha=np.full(len(sub), alpha), **fitted))
    return groups


def stream_extremes(coll, streams: list[StreamSource], groups: list[VoxelModels], state: Extremes, start: int,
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
    from features.store import open_store

    from .study import load_study

    t0 = time.perf_counter()
    out = Path(out)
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
    chosen = choose_voxels(fit_dir, voxels, study_rois(fit_dir) or study.rois)
    best = fit_dir.best_space[chosen]
    size = tuple(int(s) for s in study.stimuli_train.shape[1:3])
    coll = open_collection(collection, n_images, size, seed)
    notes: list[str] = []

    store_of = {space: Path(entry["path"]) for entry in fit_dir.meta.get("stores", []) for space in entry.get("spaces", [])}
    groups = fit_voxel_models(fit_dir, study, chosen, store_of, device)
    refit_r = np.empty(len(chosen))
    for g in groups:
        refit_r[g.columns] = g.refit_test_r
    mismatch = np.abs(refit_r - fit_dir.test_r[chosen])
    if (mismatch > 1e-3).any():
        notes.append(f"refitted models differ from the fit's test r by up to {mismatch.max():.3g}")
        print(f"WARNING: {notes[-1]}")

    streams: list[StreamSource] = []
    for path in dict.fromkeys(store_of[g.space] for g in groups):
        store = open_store(path)
        spaces = [s for s in store.spaces if s in {g.space for g in groups}]
        stream = rebuild_source(store, spaces, device, size[0], coll.label_names)
        check_reproduces(stream, store, np.asarray(study.stimuli_train[:4]), device)
        streams.append(stream)
        if "random" in stream.description:
            notes.append(f"{', '.join(spaces)}: {stream.description} - an untrained network, not ImageNet features")
            print(f"note: {notes[-1]}")

    digest = hashlib.sha256()
    for g in groups:
        digest.update(g.coef.tobytes())
        digest.update(g.intercept.tobytes())
    config = {"fit": str(fit_dir.path.resolve()), "collection": coll.describe(), "voxels": chosen.tolist(), "k": int(k),
              "batch_size": int(batch_size), "models_sha256": digest.hexdigest()}
    ckpt = _checkpoint_dir(out)
    resumed = _load_checkpoint(ckpt, config) if ckpt.is_dir() else None
    if resumed is not None:
        state, next_image = resumed
        print(f"resuming the interrupted tuning run at image {next_image} of {coll.n} ({ckpt})")
    else:
        if ckpt.is_dir():
            print(f"discarding the checkpoint in {ckpt}: it was made with other arguments")
            shutil.rmtree(ckpt)
        state, next_image = Extremes.empty(len(chosen), k), 0

    t_stream = time.perf_counter()
    state = stream_extremes(coll, streams, groups, state, next_image, batch_size, chunk_size,
                            lambda st, stop: _save_checkpoint(ckpt, config, st, stop), device)
    seconds_stream = time.perf_counter() - t_stream
    streamed = coll.n - next_image
    _save_checkpoint(ckpt, config, state, coll.n)

    result = TuningResult(
        out=out, voxels=chosen, roi=[str(r) for r in fit_dir.roi[chosen]], best_space=[str(s) for s in best],
        test_r=fit_dir.test_r[chosen], refit_test_r=refit_r, top_index=state.top_index,
        top_predicted=state.top_values, bottom_index=state.bottom_index, bottom_predicted=state.bottom_values,
        n_images=coll.n, notes=notes,
    )
    _write_outputs(result, coll, config, streams, seconds_stream, streamed, t0, force)
    shutil.rmtree(ckpt, ignore_errors=True)
    return result


def _write_outputs(result: TuningResult, coll, config: dict, streams, seconds_stream: float, streamed: int, t0: float,
                   force: bool) -> None:
    from .figures import plot_montage
    from .tsv import write_tsv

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
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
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
