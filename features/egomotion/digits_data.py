"""MNIST digits: the standard IDX files, torchvision's download, or scikit-learn's bundled digits.

Where the digits come from is part of every result, so :class:`DigitData`
carries ``source`` and a human-readable ``note`` that the command line prints
and writes next to what it computes. The fallback (no IDX files, no
network) is scikit-learn's 1797 8x8 digits, upsampled into MNIST's layout
(a 20x20 box in a 28x28 frame); they allow label budgets up to their
training split only.
"""
from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoding.base.errors import InputError

_IDX_DTYPES = {0x08: ">u1", 0x09: ">i1", 0x0B: ">i2", 0x0C: ">i4", 0x0D: ">f4", 0x0E: ">f8"}
_STEMS = {
    "train_images": ("train-images-idx3-ubyte", "train-images.idx3-ubyte"),
    "train_labels": ("train-labels-idx1-ubyte", "train-labels.idx1-ubyte"),
    "test_images": ("t10k-images-idx3-ubyte", "t10k-images.idx3-ubyte"),
    "test_labels": ("t10k-labels-idx1-ubyte", "t10k-labels.idx1-ubyte"),
}
SKLEARN_TEST_SIZE = 500


@dataclass
class DigitData:
    """Digits as uint8 (N, 28, 28) images and int64 labels 0..9."""

    train_images: np.ndarray
    train_labels: np.ndarray
    test_images: np.ndarray
    test_labels: np.ndarray
    source: str  # "mnist-idx" | "torchvision-mnist" | "sklearn-digits"
    note: str
    path: str | None = None

    @property
    def is_mnist(self) -> bool:
        return self.source in ("mnist-idx", "torchvision-mnist")


def read_idx(path: str | Path) -> np.ndarray:
    """Read one IDX file (gzipped or not: decided by its first bytes, not its name)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("IDX file is missing", path)
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise InputError(f"corrupt gzip data ({exc})", path) from None
    if len(raw) < 4 or raw[0] != 0 or raw[1] != 0 or raw[2] not in _IDX_DTYPES:
        raise InputError("not an IDX file (bad magic number)", path)
    ndim = raw[3]
    header = 4 + 4 * ndim
    if len(raw) < header:
        raise InputError("IDX header is truncated", path)
    shape = tuple(int(d) for d in np.frombuffer(raw, dtype=">i4", count=ndim, offset=4))
    dtype = np.dtype(_IDX_DTYPES[raw[2]])
    expected = int(np.prod(shape)) * dtype.itemsize
    if len(raw) - header != expected:
        raise InputError(f"IDX data holds {len(raw) - header} bytes, header promises {expected}", path)
    return np.frombuffer(raw, dtype=dtype, offset=header).reshape(shape).astype(dtype.newbyteorder("="))


def _find(directory: Path, stems: tuple[str, ...]) -> Path | None:
    for folder in (directory, directory / "MNIST" / "raw", directory / "raw"):
        for stem in stems:
            for name in (stem, stem + ".gz"):
                if (folder / name).is_file():
                    return folder / name
    return None


def _find_idx_files(directory: str | Path) -> dict[str, Path] | None:
    """The four MNIST IDX files in ``directory`` (or torchvision's ``MNIST/raw``), else None."""
    directory = Path(directory)
    found = {key: _find(directory, stems) for key, stems in _STEMS.items()}
    return found if all(found.values()) else None


def _check(images: np.ndarray, labels: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray]:
    if images.ndim != 3 or images.shape[1:] != (28, 28):
        raise InputError(f"expected digit images of shape (N, 28, 28), got {images.shape}", path)
    if labels.ndim != 1 or labels.shape[0] != images.shape[0]:
        raise InputError(f"{labels.shape[0] if labels.ndim else 0} labels for {images.shape[0]} images", path)
    if labels.size and (labels.min() < 0 or labels.max() > 9):
        raise InputError("labels must be digits 0..9", path)
    return images.astype(np.uint8), labels.astype(np.int64)


def load_mnist_idx(directory: str | Path) -> DigitData:
    """Read MNIST from its four IDX files; :class:`InputError` names what is missing."""
    directory = Path(directory)
    files = _find_idx_files(directory)
    if files is None:
        missing = [stems[0] for key, stems in _STEMS.items() if _find(directory, stems) is None]
        raise InputError(f"no MNIST IDX files {', '.join(missing)} (gzipped or not)", directory)
    tr_x, tr_y = _check(read_idx(files["train_images"]), read_idx(files["train_labels"]), files["train_images"])
    te_x, te_y = _check(read_idx(files["test_images"]), read_idx(files["test_labels"]), files["test_images"])
    return DigitData(
        tr_x, tr_y, te_x, te_y, source="mnist-idx",
        note=f"MNIST from IDX files in {directory} ({len(tr_y)} train, {len(te_y)} test)", path=str(directory),
    )


def _download_mnist(root: str | Path) -> DigitData:
    """torchvision's MNIST download into ``root`` (needs a network)."""
    from torchvision.datasets import MNIST

    root = Path(root)
    try:
        MNIST(root=str(root), train=True, download=True)
        MNIST(root=str(root), train=False, download=True)
    except Exception as exc:  # network errors come in many types
        raise InputError(f"torchvision could not download MNIST ({type(exc).__name__}: {exc})", root) from None
    data = load_mnist_idx(root)
    data.source = "torchvision-mnist"
    data.note = f"MNIST downloaded by torchvision into {root} ({len(data.train_labels)} train, {len(data.test_labels)} test)"
    return data


def sklearn_digits(test_size: int = SKLEARN_TEST_SIZE, split_seed: int = 0) -> DigitData:
    """scikit-learn's bundled 8x8 digits, upsampled to a 20x20 box centred in 28x28, as MNIST is.

    The train/test split is stratified and fixed by ``split_seed``.
    """
    import torch
    import torch.nn.functional as F
    from sklearn.datasets import load_digits
    from sklearn.model_selection import train_test_split

    bunch = load_digits()
    small = torch.from_numpy(bunch.images / 16.0).unsqueeze(1)
    big = F.interpolate(small, size=(20, 20), mode="bilinear", align_corners=False)[:, 0].numpy()
    images = np.zeros((len(big), 28, 28), dtype=np.uint8)
    images[:, 4:24, 4:24] = np.clip(np.round(big * 255), 0, 255).astype(np.uint8)
    labels = bunch.target.astype(np.int64)
    idx_train, idx_test = train_test_split(
        np.arange(len(labels)), test_size=test_size, stratify=labels, random_state=split_seed
    )
    return DigitData(
        images[idx_train], labels[idx_train], images[idx_test], labels[idx_test], source="sklearn-digits",
        note=(
            f"FALLBACK: no MNIST given; scikit-learn's bundled 8x8 digits upsampled to 28x28 "
            f"({len(idx_train)} train, {len(idx_test)} test), not MNIST"
        ),
    )


def load_digit_data(mnist: str | Path | None = None, download: bool = False) -> DigitData:
    """MNIST from ``mnist`` (IDX files; with ``download``, fetched there by torchvision), else the fallback.

    A given ``mnist`` folder without IDX files is an error unless ``download``
    is set; a failed download falls back to scikit-learn's digits and says so.
    """
    if mnist is None:
        return sklearn_digits()
    mnist = Path(mnist)
    if _find_idx_files(mnist) is not None:
        return load_mnist_idx(mnist)
    if not download:
        return load_mnist_idx(mnist)  # raises, naming the missing files
    try:
        return _download_mnist(mnist)
    except InputError as exc:
        data = sklearn_digits()
        data.note = f"{data.note}; MNIST download failed: {exc}"
        return data


def allowed_budgets(data: DigitData, budgets: list[int]) -> tuple[list[int], list[int]]:
    """Label budgets this data allows (at most its training set) and those it does not."""
    n = len(data.train_labels)
    return [b for b in budgets if b <= n], [b for b in budgets if b > n]
