"""The streaming scheme every repeatability statistic shares: (R, N, V) responses walked a block of voxels at
a time, each block converted to float64 on its own, unusable voxels (not finite, or constant) set aside.

A study with 100,000+ voxels (possibly a memory map) never needs a float64 copy of the whole array.
"""
from __future__ import annotations

from typing import Callable, Iterator

import numpy as np
from tqdm.auto import tqdm

from encoding.base.errors import InputError

#: float64 bytes of one block of voxels converted from the (R, N, V) array.
DEFAULT_BLOCK_BYTES = 1 << 24


def check_responses(responses) -> tuple[int, int, int]:
    shape = getattr(responses, "shape", None)
    if shape is None or len(shape) != 3:
        raise InputError(f"responses must be a (repeats, images, voxels) array, got shape {shape}")
    n_repeats, n_images, n_voxels = (int(s) for s in shape)
    if n_repeats < 2:
        raise InputError(f"reliability needs at least 2 repeats per image, got {n_repeats}")
    if n_images < 2:
        raise InputError(f"reliability needs at least 2 images, got {n_images}")
    return n_repeats, n_images, n_voxels


def voxel_blocks(n_repeats: int, n_images: int, n_voxels: int, chunk_size: int | None) -> list[slice]:
    if chunk_size is None:
        chunk_size = max(1, DEFAULT_BLOCK_BYTES // (8 * n_repeats * n_images))
    if chunk_size < 1:
        raise InputError(f"chunk_size must be >= 1, got {chunk_size}")
    return [slice(a, min(a + chunk_size, n_voxels)) for a in range(0, n_voxels, chunk_size)]


def usable_columns(x: np.ndarray) -> np.ndarray:
    """Usable columns of a float64 block (R, N, v)."""
    finite = np.isfinite(x).all(axis=(0, 1))
    flat = x.reshape(-1, x.shape[2])
    # Compare with the first value rather than test ptp or variance: rounding
    # makes the variance of a constant column tiny but not always zero.
    varies = (flat != flat[:1]).any(axis=0)
    return finite & varies


def blocks(responses, chunk_size: int | None, progress: bool, desc: str) -> Iterator[tuple[slice, np.ndarray, np.ndarray]]:
    """Yield (voxel slice, float64 block of the usable voxels, usable mask)."""
    n_repeats, n_images, n_voxels = check_responses(responses)
    for sl in tqdm(voxel_blocks(n_repeats, n_images, n_voxels, chunk_size), desc=desc, unit="block",
                   disable=not progress):
        x = np.asarray(responses[:, :, sl], dtype=np.float64)
        ok = usable_columns(x)
        yield sl, (x if ok.all() else x[:, :, ok]), ok


def map_voxels(responses, kernel: Callable[[np.ndarray], dict[str, np.ndarray]], names: tuple[str, ...],
                chunk_size: int | None, progress: bool, desc: str) -> dict[str, np.ndarray]:
    """Apply a block kernel ((R, N, v) -> {name: (v,)}) to the usable voxels, NaN elsewhere."""
    n_voxels = check_responses(responses)[2]
    out = {name: np.full(n_voxels, np.nan) for name in names}
    for sl, x, ok in blocks(responses, chunk_size, progress, desc):
        if x.shape[2] == 0:
            continue
        for name, values in kernel(x).items():
            out[name][sl][ok] = values
    return out


def map_one(responses, kernel: Callable[[np.ndarray], np.ndarray], chunk_size: int | None, progress: bool,
             desc: str) -> np.ndarray:
    return map_voxels(responses, lambda x: {"v": kernel(x)}, ("v",), chunk_size, progress, desc)["v"]
