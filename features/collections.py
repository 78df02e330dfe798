"""Image collections for voxel tuning: the embedded stimuli, an ``.npy`` array, or a folder of images.

Each gives ``n``, ``batch(start, stop) -> (images, labels or None)`` and
``images(index)``, uint8 (N, H, W, 3) at ``size``. ``"embedded"`` is the
synthetic-stimulus generator at seed ``seed + TUNING_SEED_OFFSET`` (so it never
repeats a study's images; its category labels come along); an ``.npy`` array is
read a batch at a time; a folder is sorted by name.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.base.errors import InputError
from encoding.io.images import image_files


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
        from features.stimuli import CATEGORY_NAMES, TUNING_SEED_OFFSET

        if n < 1:
            raise InputError(f"--n-images must be at least 1, got {n}")
        self.n, self.size = int(n), size
        self.seed = int(seed) + TUNING_SEED_OFFSET
        self.label_names = tuple(CATEGORY_NAMES)

    def describe(self) -> dict:
        return {"kind": self.kind, "n": self.n, "generator_seed": self.seed, "size": list(self.size)}

    def batch(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        from features.stimuli import generate_stimuli

        s = generate_stimuli(stop - start, size=self.size[0], seed=self.seed, start=start)
        return _resize(s.images, self.size), s.labels

    def images(self, index: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        from features.stimuli import generate_stimuli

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
        self.files = image_files(path)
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
