"""A study directory written piece by piece from a released dataset (the NSD and THINGS-fMRI adapters).

What :mod:`encoding.io.nsd` and :mod:`encoding.io.things_fmri` share:

* **The repeat policy.** The study holds ``(repeats, N, V)`` arrays, so an image seen fewer times than the
  others of its split has no place in them. Within each split only the images seen the most times (the maximum
  repeat count among that split's images) are kept, every presentation of theirs in chronological order; the
  others are dropped and counted (:func:`max_repeat_selection`), never averaged, never padded.
* **Arrays written in place.** Each ``.npy`` file is created at its full size inside the atomic output directory
  (:func:`encoding.base.atomic.atomic_directory`) and filled by seeking to a row's offset and writing it
  (:class:`NpyTarget`): one session, or one block of voxels, at a time, so the peak memory of an import does not
  grow with the number of sessions, and written pages stay in the page cache, not in the process.
* **Images resized once** to the study's square image size (:func:`resize_image`: PIL's antialiased bilinear,
  the whole image, never cropped), read one at a time from the dataset.
* **The tables** (``study.json``, ``voxels.tsv``, ``mask.nii.gz``) written last, and the directory loaded and
  validated (:func:`encoding.study.load_study`) before it is published (:func:`write_study_tables`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from encoding.base.tsv import write_tsv
from encoding.study import FORMAT_VERSION, load_study

#: The study's image size when none is given: CaffeNet's 227, not below AlexNet's 224 (features/convnet.py).
DEFAULT_IMAGE_SIZE = 227


@dataclass
class RepeatSelection:
    """Which presentations of one split go where in its ``(repeats, N, V)`` array."""

    images: np.ndarray  # (N,) the kept images' keys, sorted
    n_repeats: int  # R: the most times any image of the split was seen
    slot: np.ndarray  # (T,) per presentation, r * N + n of its place in (R, N), or -1 when its image is dropped
    seen: dict[int, int]  # times seen -> how many of the split's images were seen that often

    @property
    def n_dropped(self) -> int:
        return int(sum(n for times, n in self.seen.items() if times != self.n_repeats))

    def describe(self, split: str, unit: str = "images") -> str:
        """One line: ``train: kept 812 images seen 3x; dropped 1200 seen 2x, 388 seen 1x``."""
        dropped = [f"{self.seen[t]} seen {t}x" for t in sorted(self.seen, reverse=True) if t != self.n_repeats]
        kept = f"{split}: kept {len(self.images)} {unit} seen {self.n_repeats}x"
        return kept + (f"; dropped {', '.join(dropped)}" if dropped else "; dropped none")

    def record(self) -> dict:
        """The choice as ``study.json`` keeps it."""
        return {"repeats": self.n_repeats, "kept": len(self.images), "dropped": self.n_dropped,
                "images_by_times_seen": {str(t): n for t, n in sorted(self.seen.items())}}


def max_repeat_selection(keys: np.ndarray) -> RepeatSelection:
    """The repeat policy (module docstring) for one split.

    Parameters
    ----------
    keys : (T,) array
        The image shown at each presentation of the split, in chronological order.

    Returns
    -------
    RepeatSelection
        Repeat ``r`` of kept image ``n`` is the ``r``-th presentation of that image in time.
    """
    keys = np.asarray(keys)
    images, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    n_repeats = int(counts.max()) if len(keys) else 0
    kept = counts == n_repeats
    position = np.full(len(images), -1)
    position[kept] = np.arange(int(kept.sum()))
    by_image = np.argsort(inverse, kind="stable")  # grouped by image, chronological within each group
    rank = np.empty(len(keys), dtype=int)
    rank[by_image] = np.arange(len(keys)) - np.repeat(np.cumsum(counts) - counts, counts)
    n = position[inverse]
    slot = np.where(n >= 0, rank * int(kept.sum()) + n, -1)
    seen = {int(t): int((counts == t).sum()) for t in np.unique(counts)}
    return RepeatSelection(images=images[kept], n_repeats=n_repeats, slot=slot, seen=seen)


@dataclass
class NpyTarget:
    """A ``.npy`` file created at its full size and filled in place, a contiguous run of elements at a time."""

    path: Path
    shape: tuple[int, ...]
    dtype: np.dtype
    offset: int  # bytes of the .npy header
    handle: BinaryIO = field(repr=False)

    @classmethod
    def create(cls, path: Path, shape: tuple[int, ...], dtype) -> "NpyTarget":
        """Write the header and size the file (sparse: nothing is held or written yet)."""
        array = np.lib.format.open_memmap(path, mode="w+", dtype=np.dtype(dtype), shape=tuple(shape))
        offset = int(array.offset)
        del array  # no page of it was touched
        return cls(Path(path), tuple(int(s) for s in shape), np.dtype(dtype), offset, open(path, "r+b", buffering=0))

    def write(self, start: tuple[int, ...], values: np.ndarray) -> None:
        """Write ``values`` (C order) from index ``start`` (a prefix of an index, the rest zeros) onwards."""
        values = np.ascontiguousarray(values, dtype=self.dtype)
        index = tuple(int(i) for i in start) + (0,) * (len(self.shape) - len(start))
        first = int(np.ravel_multi_index(index, self.shape)) if self.shape else 0
        if first + values.size > int(np.prod(self.shape)):
            raise ValueError(f"{values.size} values from {index} overrun {self.path.name}'s shape {self.shape}")
        self.handle.seek(self.offset + first * self.dtype.itemsize)
        view = memoryview(values).cast("B")
        while view:  # a raw file may take less than all of it at once
            view = view[self.handle.write(view):]

    def close(self) -> None:
        self.handle.close()


def describe_rois(names: list[str], roi: np.ndarray, unit: str = "voxels") -> str:
    """``31 voxels in 3 ROIs (V1 22, hV4 3, FFA-1 6)``."""
    counts = ", ".join(f"{n} {int((roi == n).sum())}" for n in names)
    return f"{len(roi)} {unit} in {len(names)} ROI{'s' if len(names) != 1 else ''} ({counts})"


def resize_image(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 RGB (H, W, 3) -> (size, size, 3): the whole image, antialiased bilinear (PIL), never cropped."""
    from PIL import Image

    picture = Image.fromarray(np.asarray(image, dtype=np.uint8)).convert("RGB")
    if picture.size != (size, size):
        picture = picture.resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(picture, dtype=np.uint8)


def write_study_tables(directory: Path, name: str, subject: str, rois: list[str], voxels: dict,
                       metadata: dict, mask=None) -> None:
    """``study.json``, ``voxels.tsv`` (and ``mask.nii.gz``) beside the filled arrays; then the directory is loaded
    and validated, so a disagreement is found before :func:`~encoding.base.atomic.atomic_directory` publishes it."""
    meta = {"name": name, "format_version": FORMAT_VERSION, "subject": subject, "rois": list(rois), **metadata}
    (directory / "study.json").write_text(json.dumps(meta, indent=2, default=_plain) + "\n")
    write_tsv(directory / "voxels.tsv", voxels)
    if mask is not None:
        import nibabel as nib

        nib.save(mask, directory / "mask.nii.gz")
    load_study(directory)


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value)}")
