"""The study directory: stimuli, every presentation's responses, voxel table.

Layout (contract, docs/formats.md "Study directory")::

    study.json               {"name", "format_version": 1, "subject", "rois": [...], ...}
    stimuli_train.npy        uint8 (N_train, H, W, 3) RGB
    stimuli_test.npy         uint8 (N_test, H, W, 3) RGB
    responses_train.npy      float32 (repeats, N_train, V)
    responses_test.npy       float32 (repeats, N_test, V)
    voxels.tsv               voxel, roi, x, y [, i, j, k] [, hemi, vertex]
    categories.tsv           optional: split, index, one 0/1 column per category
    truth.tsv                synthetic only: voxel, kind, space, snr, stationary
    mask.nii.gz              optional 3-D mask; voxel v sits at (i, j, k)
    mesh/                    a native-mesh surface study's own mesh, GIFTI (see :mod:`encoding.io.native_mesh`)

A surface study (``study.json``'s ``"mesh"``, see :mod:`encoding.surface`) has
vertices for voxels: ``hemi``, ``vertex`` in ``voxels.tsv``, no mask.

Arrays are memory-mapped on load, so a study larger than memory opens at once.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.base.tsv import read_tsv, write_tsv

from .surface import check_surface_voxels, study_mesh

FORMAT_VERSION = 1
ARRAY_FILES = ("stimuli_train", "stimuli_test", "responses_train", "responses_test")


@dataclass
class Categories:
    """Per-image category labels (0/1), one column per category."""

    names: list[str]
    train: np.ndarray  # (N_train, C) uint8
    test: np.ndarray  # (N_test, C) uint8


@dataclass
class Study:
    """One subject's experiment: images shown, responses measured, where voxels sit."""

    name: str
    subject: str
    rois: list[str]
    stimuli_train: np.ndarray
    stimuli_test: np.ndarray
    responses_train: np.ndarray
    responses_test: np.ndarray
    voxels: dict[str, np.ndarray]
    categories: Categories | None = None
    truth: dict[str, np.ndarray] | None = None
    mask: Any | None = None  # nibabel image
    metadata: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_voxels(self) -> int:
        return int(self.responses_train.shape[2])

    @property
    def n_train(self) -> int:
        return int(self.stimuli_train.shape[0])

    @property
    def n_test(self) -> int:
        return int(self.stimuli_test.shape[0])

    @property
    def mesh(self) -> str | None:
        """The surface mesh the study lives on (``study.json``'s ``"mesh"``); None for a volume study."""
        return study_mesh(self.metadata)

    @property
    def roi(self) -> np.ndarray:
        """ROI name of each voxel, (V,) object array."""
        return self.voxels["roi"]

    def validate(self) -> None:
        """Check shapes, dtypes and agreement between files; raise InputError naming the file."""
        where = self.path or Path("<study>")
        for split in ("train", "test"):
            stim = getattr(self, f"stimuli_{split}")
            resp = getattr(self, f"responses_{split}")
            stim_file = where / f"stimuli_{split}.npy"
            resp_file = where / f"responses_{split}.npy"
            if stim.dtype != np.uint8:
                raise InputError(f"dtype is {stim.dtype}, expected uint8", stim_file)
            if stim.ndim != 4 or stim.shape[3] != 3:
                raise InputError(f"shape is {stim.shape}, expected (N, H, W, 3) RGB", stim_file)
            if resp.dtype != np.float32:
                raise InputError(f"dtype is {resp.dtype}, expected float32", resp_file)
            if resp.ndim != 3:
                raise InputError(f"shape is {resp.shape}, expected (repeats, N, V)", resp_file)
            if resp.shape[1] != stim.shape[0]:
                raise InputError(
                    f"has {resp.shape[1]} images but stimuli_{split}.npy has {stim.shape[0]}",
                    resp_file,
                )
            if resp.shape[0] < 1:
                raise InputError("has no repeats", resp_file)
        if self.stimuli_train.shape[1:] != self.stimuli_test.shape[1:]:
            raise InputError(
                f"image size {self.stimuli_test.shape[1:3]} differs from the training "
                f"images' {self.stimuli_train.shape[1:3]}",
                where / "stimuli_test.npy",
            )
        if self.responses_train.shape[2] != self.responses_test.shape[2]:
            raise InputError(
                f"has {self.responses_test.shape[2]} voxels but responses_train.npy has "
                f"{self.responses_train.shape[2]}",
                where / "responses_test.npy",
            )
        n_vox = self.n_voxels
        vox_file = where / "voxels.tsv"
        for column in ("voxel", "roi", "x", "y"):
            if column not in self.voxels:
                raise InputError(f"missing column {column}", vox_file)
        if len(self.voxels["voxel"]) != n_vox:
            raise InputError(f"has {len(self.voxels['voxel'])} rows, responses have {n_vox} voxels", vox_file)
        if not np.array_equal(np.asarray(self.voxels["voxel"]).astype(int), np.arange(n_vox)):
            raise InputError("column voxel must be 0..V-1 in order", vox_file)
        unknown = sorted(set(map(str, self.voxels["roi"])) - set(self.rois) - {"", "nan", "none"})
        if unknown:
            raise InputError(f"ROI(s) {', '.join(unknown)} not listed in study.json 'rois'", vox_file)
        if self.categories is not None:
            cat_file = where / "categories.tsv"
            if self.categories.train.shape[0] != self.n_train or self.categories.test.shape[0] != self.n_test:
                raise InputError(
                    f"labels {self.categories.train.shape[0]} train / {self.categories.test.shape[0]} test "
                    f"images, study has {self.n_train} / {self.n_test}",
                    cat_file,
                )
        if self.truth is not None and len(self.truth["voxel"]) != n_vox:
            raise InputError(f"has {len(self.truth['voxel'])} rows, study has {n_vox} voxels", where / "truth.tsv")
        if self.mesh is not None:
            if self.mask is not None:
                raise InputError("a surface study (study.json names a mesh) has no mask.nii.gz", where / "mask.nii.gz")
            check_surface_voxels(self.voxels, self.metadata, vox_file, where / "study.json")
        if self.mask is not None:
            if not {"i", "j", "k"} <= set(self.voxels):
                raise InputError("study has mask.nii.gz but voxels.tsv lacks columns i, j, k", vox_file)
            shape = self.mask.shape[:3]
            ijk = np.stack([np.asarray(self.voxels[c]).astype(int) for c in "ijk"], axis=1)
            if (ijk < 0).any() or (ijk >= np.array(shape)).any():
                raise InputError(f"voxel coordinates i, j, k fall outside the mask shape {shape}", vox_file)


def _load_array(path: Path, mmap: bool) -> np.ndarray:
    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as exc:  # truncated header, wrong magic, pickled object...
        raise InputError(f"cannot be read as a .npy array ({type(exc).__name__}: {exc})", path) from None


def as_rgb(images: np.ndarray, source: object = "images") -> np.ndarray:
    """Grayscale (N, H, W) or (N, H, W, 1) and RGBA (N, H, W, 4) images -> RGB, with a note.

    RGB input is returned as is (still memory-mapped); anything else is left for
    :meth:`Study.validate` to refuse.
    """
    if images.dtype != np.uint8:
        return images
    if images.ndim == 3:
        print(f"note: {source}: grayscale images converted to RGB")
        return np.repeat(np.asarray(images)[..., None], 3, axis=3)
    if images.ndim == 4 and images.shape[3] == 1:
        print(f"note: {source}: grayscale images converted to RGB")
        return np.repeat(np.asarray(images), 3, axis=3)
    if images.ndim == 4 and images.shape[3] == 4:
        print(f"note: {source}: RGBA images converted to RGB (alpha channel dropped)")
        return np.ascontiguousarray(np.asarray(images)[..., :3])
    return images


def read_categories(path: Path, n_train: int, n_test: int) -> Categories:
    """``categories.tsv``: ``split`` (train/test), ``index`` (0-based), one 0/1 column per category."""
    table = read_tsv(path, required=("split", "index"))
    names = [c for c in table if c not in ("split", "index")]
    if not names:
        raise InputError("has no category columns", path)
    labels = np.stack([np.asarray(table[c]) for c in names], axis=1) if len(table["split"]) else np.zeros((0, len(names)))
    try:
        labels = labels.astype(float)
    except ValueError:
        raise InputError("category columns must be 0/1", path) from None
    if not np.isin(labels, (0, 1)).all():
        raise InputError("category columns must be 0/1", path)
    out = {}
    for split, n in (("train", n_train), ("test", n_test)):
        rows = np.asarray(table["split"]).astype(str) == split
        index = np.asarray(table["index"])[rows].astype(int)
        if sorted(index.tolist()) != list(range(n)):
            raise InputError(f"split {split} must list each index 0..{n - 1} once", path)
        block = np.zeros((n, len(names)), dtype=np.uint8)
        block[index] = labels[rows]
        out[split] = block
    return Categories(names=names, train=out["train"], test=out["test"])


def read_directory_json(meta_file: Path, what: str) -> dict:
    """The JSON file that marks a directory (``study.json``, ``fit.json``); InputError naming what is wrong."""
    if not meta_file.parent.is_dir():
        raise InputError(f"{what} does not exist", meta_file.parent)
    if not meta_file.is_file():
        raise InputError("file is missing", meta_file)
    try:
        return json.loads(meta_file.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"is not valid JSON ({exc})", meta_file) from None


def load_study(path: str | Path, mmap: bool = True) -> Study:
    """Load and validate a study directory.

    Raises :class:`InputError` naming the file for anything missing or malformed.
    """
    path = Path(path)
    meta_file = path / "study.json"
    meta = read_directory_json(meta_file, "study directory")
    for key in ("name", "format_version", "rois"):
        if key not in meta:
            raise InputError(f"missing key {key!r}", meta_file)
    if meta["format_version"] != FORMAT_VERSION:
        raise InputError(f"format_version {meta['format_version']} is not supported (expected {FORMAT_VERSION})", meta_file)
    arrays = {name: _load_array(path / f"{name}.npy", mmap) for name in ARRAY_FILES}
    for split in ("train", "test"):
        arrays[f"stimuli_{split}"] = as_rgb(arrays[f"stimuli_{split}"], path / f"stimuli_{split}.npy")
    for name, rank, layout in (("stimuli_train", 4, "(N, H, W, 3) RGB"), ("stimuli_test", 4, "(N, H, W, 3) RGB"),
                               ("responses_train", 3, "(repeats, N, V)"), ("responses_test", 3, "(repeats, N, V)")):
        if arrays[name].ndim != rank:  # checked before any shape is read below
            raise InputError(f"shape is {arrays[name].shape}, expected {layout}", path / f"{name}.npy")
    voxels = read_tsv(path / "voxels.tsv", required=("voxel", "roi", "x", "y"))
    voxels["roi"] = np.asarray(voxels["roi"]).astype(str).astype(object)
    categories = None
    if (path / "categories.tsv").is_file():
        categories = read_categories(
            path / "categories.tsv", arrays["stimuli_train"].shape[0], arrays["stimuli_test"].shape[0]
        )
    truth = None
    if (path / "truth.tsv").is_file():
        truth = read_tsv(path / "truth.tsv", required=("voxel", "kind", "space", "snr", "stationary"))
    mask = None
    if (path / "mask.nii.gz").is_file():
        import nibabel as nib

        try:
            mask = nib.load(path / "mask.nii.gz")
            mask.get_fdata()  # force read: a truncated file fails here, not later
        except Exception as exc:
            raise InputError(f"cannot be read as NIfTI ({exc})", path / "mask.nii.gz") from None
    extra = {k: v for k, v in meta.items() if k not in ("name", "format_version", "subject", "rois")}
    study = Study(
        name=str(meta["name"]),
        subject=str(meta.get("subject", "")),
        rois=[str(r) for r in meta["rois"]],
        voxels=voxels,
        categories=categories,
        truth=truth,
        mask=mask,
        metadata=extra,
        path=path,
        **arrays,
    )
    study.validate()
    return study


def save_study(study: Study, out: str | Path, force: bool = False,
               write_more: Callable[[Path], object] | None = None) -> Path:
    """Write ``study`` as a study directory, atomically (see :func:`atomic_directory`).

    ``write_more(directory)`` writes further files into the directory before it is published (a native mesh).
    """
    out = Path(out)
    study.validate()
    with atomic_directory(out, force=force) as tmp:
        meta = {
            "name": study.name,
            "format_version": FORMAT_VERSION,
            "subject": study.subject,
            "rois": list(study.rois),
            **study.metadata,
        }
        (tmp / "study.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
        for name in ARRAY_FILES:
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(getattr(study, name)))
        write_tsv(tmp / "voxels.tsv", study.voxels)
        if study.categories is not None:
            c = study.categories
            table = {
                "split": np.array(["train"] * len(c.train) + ["test"] * len(c.test), dtype=object),
                "index": np.concatenate([np.arange(len(c.train)), np.arange(len(c.test))]),
            }
            both = np.concatenate([c.train, c.test]).astype(int)
            for k, name in enumerate(c.names):
                table[name] = both[:, k]
            write_tsv(tmp / "categories.tsv", table)
        if study.truth is not None:
            write_tsv(tmp / "truth.tsv", study.truth)
        if study.mask is not None:
            import nibabel as nib

            nib.save(study.mask, tmp / "mask.nii.gz")
        if write_more is not None:
            write_more(tmp)
    study.path = out
    return out


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj)}")
