"""Images -> feature store: the sources (ConvNet layers, Gabor, categories) and ``p2v extract``.

One small base class, :class:`FeatureSource`, with one subclass per source
(THINGSvision's shape); :func:`extract_images` streams any source into a
:class:`features.store.StoreWriter` in chunks, so neither the images nor a
layer need fit in memory. :func:`extract_study` is what ``p2v extract`` runs;
:func:`extract_arrays` and :func:`compute_features` serve callers without a
study directory (tuning, the synthetic-study generator).

Over 400 lines: one extraction loop and its three sources (ConvNet, Gabor, categories), THINGSvision's shape.
"""
from __future__ import annotations

import datetime
import hashlib
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from encoding.base.errors import InputError
from encoding.base.hardware import gabor_fast_path, peak_rss_mib
from encoding.base.sys_info import versions
from features.convnet import FAST_PATH_MIN_R, LayeredConvNet, fast_path_agreement, load_convnet
from features.store import DTYPES, MANIFEST, FeatureStore, StoreWriter, check_existing, fingerprint
from features.weights import sidecar_note


class FeatureSource:
    """Feature spaces computed from batches of uint8 (B, H, W, 3) images.

    Subclasses set ``model``, ``spaces`` (name -> per-image shape) and ``notes``
    (what the user must know, e.g. random weights) and implement
    :meth:`fingerprint` and :meth:`compute`.
    """

    model: str
    spaces: dict[str, tuple[int, ...]]
    notes: list[str]

    def fingerprint(self) -> dict:
        """Manifest fields that identify the features: model, layers, nodes, weights, preprocessing, fast."""
        raise NotImplementedError

    def prepare(self, images: Sequence[np.ndarray]) -> dict:
        """Work before extraction; returns manifest fields to record (default: none)."""
        return {}

    def compute(self, batch: np.ndarray, out: dict[str, torch.Tensor]) -> None:
        """Write the features of ``batch`` into ``out[space]``, (B, p) tensors of any float dtype."""
        raise NotImplementedError


class ConvNetSource(FeatureSource):
    """The layers of a :class:`LayeredConvNet`, optionally on the fast path.

    With ``fast=True``, :meth:`prepare` measures the fast path against fp32 on
    ``agreement_images`` images spread over the set and falls back to fp32 (saying
    so) if any layer's Pearson r is below :data:`FAST_PATH_MIN_R`.
    """

    def __init__(self, extractor: LayeredConvNet, fast: bool = False, agreement_images: int = 8):
        self.extractor = extractor
        self.model = extractor.model
        self.spaces = dict(extractor.layer_shapes)
        self.fast = bool(fast)
        self.use_fast = bool(fast)
        self.agreement_images = int(agreement_images)
        self.notes = []
        if extractor.weights_info["kind"] == "random":
            self.notes.append(
                f"weights are random (seed {extractor.weights_info['seed']}): an untrained network, not ImageNet features"
            )
        if "partial" in extractor.weights_info:
            self.notes.append(f"weights: {extractor.weights_info['partial']}")
        if "sidecar" in extractor.weights_info:  # e.g. egomotion's caffenet.json: which layers were trained
            self.notes.append(sidecar_note(extractor.weights_info["sidecar"], list(extractor.layers)))

    def fingerprint(self) -> dict:
        return {
            "model": self.model,
            "layers": list(self.extractor.layers),
            "nodes": dict(self.extractor.nodes),
            "weights": self.extractor.weights_info,
            "preprocessing": self.extractor.preprocessing.to_dict(),
            "fast": self.fast,
        }

    def prepare(self, images: Sequence[np.ndarray]) -> dict:
        if not self.fast:
            return {"fast_path": None}
        n = sum(len(a) for a in images)
        picks = np.unique(np.linspace(0, n - 1, min(self.agreement_images, n)).round().astype(int))
        sample = np.stack([_row(images, i) for i in picks])
        r = fast_path_agreement(self.extractor, sample)
        worst = min(r.values())
        self.use_fast = bool(worst >= FAST_PATH_MIN_R)  # NaN (overflow) fails too
        plan = self.extractor.fast_plan
        info = {**plan.to_dict(), "r": r, "min_r": worst, "threshold": FAST_PATH_MIN_R, "images": int(len(picks)),
                "used": self.use_fast}
        lines = ", ".join(f"{k} {v:.6f}" for k, v in r.items())
        print(f"fast path {plan.describe()} vs plain fp32, Pearson r on {len(picks)} images: {lines}")
        if not plan.reduced:
            self.notes.append(f"fast path ran in float32: {plan.reason}")
        if not self.use_fast:
            msg = f"fast path r {worst:.6f} < {FAST_PATH_MIN_R}: extracting in fp32 instead"
            print(f"WARNING: {msg}")
            self.notes.append(msg)
        return {"fast_path": info}

    def compute(self, batch: np.ndarray, out: dict[str, torch.Tensor]) -> None:
        self.extractor.extract_into(batch, out, fast=self.use_fast)


class GaborSource(FeatureSource):
    """One space, ``gabor``: the Kay et al. (2008) pyramid of :mod:`features.gabor`.

    With ``fast=True`` the projection runs in bfloat16 where the device has it
    natively (:func:`encoding.base.hardware.fast_path`; per-channel r >= 0.995 with
    float32, bench/bench_gabor.py), in float32 otherwise, and says which.
    """

    def __init__(self, image_size: int, device: str = "cpu", fast: bool = False, compute_dtype: str | None = None):
        from features.gabor import GaborPyramid

        self.precision = gabor_fast_path(device, fast, compute_dtype)
        self.notes = []
        if fast or compute_dtype:
            self.notes.append(f"Gabor fast path: {self.precision.describe()}")
        dtype = self.precision.torch_dtype
        self.pyramid = GaborPyramid.from_preset("kay2008", image_size=image_size, device=device, dtype=dtype)
        self.model = "gabor"
        self.spaces = {"gabor": (int(self.pyramid.n_channels),)}
        self.fast = bool(fast or compute_dtype)

    def fingerprint(self) -> dict:
        return {
            "model": "gabor",
            "layers": ["gabor"],
            "nodes": None,
            "weights": {"kind": "none"},
            "preprocessing": self.pyramid.config(),
            "fast": self.fast,
        }

    def compute(self, batch: np.ndarray, out: dict[str, torch.Tensor]) -> None:
        # our own bar counts the batches; the pyramid's would nest inside it
        values = torch.as_tensor(self.pyramid(batch, progress=False)).float()
        out["gabor"].copy_(values.reshape(len(batch), -1))


def make_source(
    model: str,
    weights: str | Path = "random",
    seed: int = 0,
    layers: list[str] | None = None,
    device: str = "cpu",
    fast: bool = False,
    image_size: int | None = None,
    compute_dtype: str | None = None,
    aspect: str = "stretch",
) -> FeatureSource:
    """The source for ``model``: gabor, or a ConvNet (alexnet, caffenet, any torchvision model)."""
    if model == "categories":
        raise InputError("categories are read from a study's categories.tsv, not computed from images")
    if model == "gabor":
        if image_size is None:
            raise InputError("gabor needs the image size")
        return GaborSource(image_size, device=device, fast=fast, compute_dtype=compute_dtype)
    net = load_convnet(model, weights=weights, seed=seed, layers=layers, device=device, compute_dtype=compute_dtype,
                       aspect=aspect)
    return ConvNetSource(net, fast=fast or compute_dtype is not None)


def _row(parts: Sequence[np.ndarray], i: int) -> np.ndarray:
    for part in parts:
        if i < len(part):
            return np.asarray(part[i])
        i -= len(part)
    raise IndexError(i)


def _rows(parts: Sequence[np.ndarray], start: int, stop: int) -> np.ndarray:
    """Rows start:stop of the concatenation of ``parts`` (train then test), copying only what is read."""
    pieces, offset = [], 0
    for part in parts:
        lo, hi = max(start - offset, 0), min(stop - offset, len(part))
        if lo < hi:
            pieces.append(np.asarray(part[lo:hi]))
        offset += len(part)
    return pieces[0] if len(pieces) == 1 else np.concatenate(pieces)


def images_sha256(parts: Sequence[np.ndarray], rows: int = 64) -> str:
    """sha256 of the stimulus arrays' bytes, train then test (read in chunks: memmaps stay on disk)."""
    digest = hashlib.sha256()
    for part in parts:
        for start in range(0, len(part), rows):
            digest.update(np.ascontiguousarray(part[start : start + rows]).data)
    return digest.hexdigest()


def _check_images(parts: Sequence[np.ndarray]) -> None:
    for part in parts:
        if part.dtype != np.uint8 or part.ndim != 4 or part.shape[3] != 3:
            raise InputError(f"images must be uint8 (N, H, W, 3) RGB, got {part.dtype} {part.shape}")
    if len({p.shape[1:] for p in parts}) > 1:
        raise InputError(f"all images must have one size, got {[p.shape[1:3] for p in parts]}")


def _peak_memory(device: str) -> str:
    peak = f"peak memory {peak_rss_mib() / 1024:.2f} GB (max RSS)"
    if str(device).startswith("cuda") and torch.cuda.is_available():
        peak += f", GPU {torch.cuda.max_memory_allocated() / 2**30:.2f} GB"
    return peak


def extract_images(
    images: np.ndarray | Sequence[np.ndarray],
    source: FeatureSource,
    out: str | Path,
    *,
    batch_size: int = 32,
    dtype: str = "float32",
    force: bool = False,
    checkpoint_seconds: float = 2.0,
    on_checkpoint: Callable[[int], None] | None = None,
    extra: dict | None = None,
    device: str = "cpu",
) -> FeatureStore:
    """Stream ``source``'s features of ``images`` into the feature store ``out``.

    Parameters
    ----------
    images : array (N, H, W, 3) uint8, or a (train, test) pair of them
        Memory maps are read a batch at a time. A single array counts as training images.
    source : FeatureSource
    out : path
        The store. If it holds these features already, nothing is done ("up to date");
        if it holds others, :class:`InputError` names the field that differs unless
        ``force``. An interrupted run's ``.<name>.partial`` is resumed.
    batch_size, dtype : int, {"float32", "float16"}
    checkpoint_seconds : float
        How often progress is made durable, in the background (0: after every batch, waiting).
    on_checkpoint : callable, optional
        Called with the number of images done after each checkpoint.
    extra : dict, optional
        More manifest fields (e.g. the study).
    device : str
        Only for the memory report.
    """
    parts = [images] if isinstance(images, np.ndarray) else list(images)
    if len(parts) not in (1, 2):
        raise InputError("images must be one array or a (train, test) pair")
    _check_images(parts)
    if dtype not in DTYPES:
        raise InputError(f"dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    n_train, n_test = len(parts[0]), (len(parts[1]) if len(parts) == 2 else 0)
    if n_train + n_test == 0:
        raise InputError("no images to extract")
    wanted = {
        **source.fingerprint(),
        "images_sha256": images_sha256(parts),
        "n_train": n_train,
        "n_test": n_test,
        "dtype": dtype,
        "spaces": {name: {"shape": list(shape)} for name, shape in source.spaces.items()},
    }
    done = check_existing(out, fingerprint(wanted), force=force)
    if done is not None:
        print(f"{out}: up to date ({source.model}, {len(done.spaces)} spaces of {done.n_images} images); nothing to do")
        return done
    for note in source.notes:
        print(f"note: {note}")
    prepared = source.prepare(parts)
    writer = StoreWriter(out, wanted, batch_size, checkpoint_seconds=checkpoint_seconds, on_checkpoint=on_checkpoint)
    _fill(writer, lambda start, stop, dest: source.compute(_rows(parts, start, stop), dest), source.model)
    store = writer.finish(
        **prepared,
        notes=list(dict.fromkeys(source.notes)),  # a source reused for several stores adds its notes once
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        versions=versions(),
        device=str(device),
        **(extra or {}),
    )
    print(f"wrote {', '.join(store.spaces)} ({store.n_images} images, {dtype}) to {store.path}; {_peak_memory(device)}")
    return store


def _fill(writer: StoreWriter, fill: Callable, desc: str) -> None:
    from tqdm.auto import tqdm

    with tqdm(total=writer.n_images, initial=writer.rows_done, unit="img", desc=f"{desc} features") as bar:
        for start, stop in writer.chunks():
            windows = writer.window(start, stop)
            fill(start, stop, {k: torch.from_numpy(w) for k, w in windows.items()})
            if writer.manifest["dtype"] == "float16":
                for name, w in windows.items():
                    if not np.isfinite(w).all():
                        raise InputError(f"{name} activations overflow float16 (|x| > 65504); use --dtype float32")
            del windows  # unmap before the next chunk: written pages leave this process
            writer.commit(stop)
            bar.update(stop - start)


def extract_arrays(
    images: np.ndarray, extractor: Callable, batch_size: int = 32, fast: bool = False
) -> Iterator[dict[str, np.ndarray]]:
    """Yield ``{layer: float32 (B, p)}`` for consecutive batches of ``images`` (array or memmap).

    ``extractor`` is a :class:`LayeredConvNet` (or any callable ``batch -> {name: tensor}``).
    Unlike :func:`extract_images`, the fast path's agreement is not checked here: see
    :func:`features.convnet.fast_path_agreement`.
    """
    for start in range(0, len(images), batch_size):
        batch = np.asarray(images[start : start + batch_size])
        result = extractor(batch, fast=True) if fast else extractor(batch)
        yield {k: v.detach().to("cpu", torch.float32).numpy() for k, v in result.items()}


def compute_features(
    images: np.ndarray,
    model: str = "alexnet",
    weights: str | Path = "random",
    seed: int = 0,
    layers: list[str] | None = None,
    device: str = "cpu",
    fast: bool = False,
    batch_size: int = 32,
) -> dict[str, np.ndarray]:
    """Features of a few images in memory: ``{space: float32 (N, p)}`` (ConvNets and gabor)."""
    images = np.asarray(images)
    _check_images([images])
    source = make_source(model, weights, seed, layers, device, fast, image_size=images.shape[1])
    result = {k: np.empty((len(images), int(np.prod(s))), np.float32) for k, s in source.spaces.items()}
    for start in range(0, len(images), batch_size):
        stop = min(start + batch_size, len(images))
        source.compute(images[start:stop], {k: torch.from_numpy(v[start:stop]) for k, v in result.items()})
    return result


def _check_extraction_request(out: Path, dtype: str, batch_size: int, force: bool) -> None:
    """What can be refused before a network is built or an image read."""
    if dtype not in DTYPES:
        raise InputError(f"dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    if batch_size < 1:
        raise InputError(f"--batch-size must be at least 1, got {batch_size}")
    if out.exists() and not force and not (out.is_dir() and (out / MANIFEST).is_file()):
        raise InputError("exists and is not a feature store; pass --force to replace it", out)


def extract_study(
    study,
    model: str,
    out: str | Path,
    weights: str | Path = "random",
    layers: list[str] | None = None,
    batch_size: int = 32,
    device: str = "cpu",
    fast: bool = False,
    dtype: str = "float32",
    seed: int = 0,
    force: bool = False,
    checkpoint_seconds: float = 2.0,
    on_checkpoint: Callable[[int], None] | None = None,
    compute_dtype: str | None = None,
    aspect: str = "stretch",
) -> FeatureStore:
    """``p2v extract``: the images of a study -> a feature store at ``out``.

    ``model`` is ``alexnet``, ``caffenet`` or another torchvision model (ConvNet
    layers), ``gabor`` (one space ``gabor``) or ``categories`` (one space
    ``categories``, from the study's categories.tsv). Other parameters as in
    :func:`features.convnet.load_convnet` and :func:`extract_images`.
    """
    from encoding.study import Study, load_study

    out = Path(out)
    _check_extraction_request(out, dtype, batch_size, force)
    if not isinstance(study, Study):
        study = load_study(study)
    extra = {"study": {"name": study.name, "path": str(Path(study.path).resolve()) if study.path else None}}
    if model == "categories":
        return _extract_categories(study, out, dtype=dtype, force=force, extra=extra)
    source = make_source(model, weights, seed, layers, device, fast, image_size=int(study.stimuli_train.shape[1]),
                         compute_dtype=compute_dtype, aspect=aspect)
    return extract_images(
        (study.stimuli_train, study.stimuli_test),
        source,
        out,
        batch_size=batch_size,
        dtype=dtype,
        force=force,
        checkpoint_seconds=checkpoint_seconds,
        on_checkpoint=on_checkpoint,
        extra=extra,
        device=device,
    )


def _extract_categories(study, out: Path, dtype: str, force: bool, extra: dict) -> FeatureStore:
    """One space, ``categories``: the per-image indicators of :func:`features.categories.category_features`."""
    if study.categories is None:
        raise InputError("has no categories.tsv: the categories space needs per-image category labels", study.path)
    from features.categories import category_features

    categories = category_features(study)
    names, values = categories.names, categories.features
    values = np.asarray(values, dtype=np.float32)
    if values.shape != (study.n_train + study.n_test, len(names)):
        raise InputError(f"category features are {values.shape}, expected ({study.n_train + study.n_test}, {len(names)})")
    parts = (study.stimuli_train, study.stimuli_test)
    wanted = {
        "model": "categories",
        "layers": ["categories"],
        "nodes": None,
        "weights": {"kind": "none"},
        "preprocessing": {
            "source": "categories.tsv",
            "names": list(names),
            "values_sha256": hashlib.sha256(np.ascontiguousarray(values).data).hexdigest(),
        },
        "images_sha256": images_sha256(parts),
        "n_train": study.n_train,
        "n_test": study.n_test,
        "dtype": dtype,
        "fast": False,
        "spaces": {"categories": {"shape": [len(names)]}},
    }
    done = check_existing(out, fingerprint(wanted), force=force)
    if done is not None:
        print(f"{out}: up to date (categories of {done.n_images} images); nothing to do")
        return done
    writer = StoreWriter(out, wanted, batch_size=max(len(values), 1), checkpoint_seconds=0)

    def fill(start, stop, dest):
        dest["categories"].copy_(torch.from_numpy(values[start:stop]))

    _fill(writer, fill, "categories")
    store = writer.finish(
        fast_path=None,
        notes=[],
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        versions=versions(),
        device="cpu",
        **extra,
    )
    print(f"wrote categories ({len(names)} categories, {store.n_images} images) to {store.path}")
    return store


__all__ = [
    "FeatureSource",
    "ConvNetSource",
    "GaborSource",
    "make_source",
    "extract_images",
    "extract_arrays",
    "compute_features",
    "extract_study",
    "images_sha256",
]
