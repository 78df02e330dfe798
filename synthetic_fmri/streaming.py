"""The generator's arithmetic on feature spaces too large to hold: computed a block of images at a time.

A network's activations of many images do not fit in memory (AlexNet's seven layers are 493,184 values per image:
20 GB float32 for 10,000 images). A :class:`FeatureStream` computes every space of a block of images at once
(``compute(start, stop)``); its spaces (:meth:`FeatureStream.space`, array-like :class:`StreamedFeatures`) drive
voxels like in-memory features. The generator draws every streamed voxel's weights in its usual order, then
makes two passes over the images (:func:`fill_streamed`): the first sums each feature's moments, the second
projects each block's z-scored features onto the voxels' weights; only one block's features are held.

The moments are the in-memory path's, chunk for chunk (chunks of 128 images, aligned to the blocks). The
projections are by default :func:`project_fast` (a conv map's as matrix products: about 10 times faster on
AlexNet's conv2-conv5, where numpy's einsum optimiser falls back to its own loop), equal to the in-memory
:func:`project` to float rounding (~1e-14 relative); ``FeatureStream(..., exact=True)`` uses :func:`project`
itself, chunk for chunk (64 images), and a streamed study then equals the unstreamed one bit for bit when the
blocks' features equal the full array's rows. The presentations: :func:`presentations` (in memory, float64 then
float32) and :func:`presentations_streamed` (the same numbers, written a block at a time into one float32 array).
"""
from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

MOMENT_CHUNK = 128  # images per chunk of the moments' sums
PROJECTION_CHUNK = 64  # images per chunk of the projections


class FeatureStream:
    """Feature spaces of ``n_images`` images, computed ``block`` images at a time and never all held.

    ``compute(start, stop)`` returns ``{space: (stop - start, p) array}`` for images ``start .. stop - 1``;
    ``shapes`` gives each space's per-image activation shape ((C, H, W) for a conv map). ``block`` must be a
    multiple of 128, so that blocks hold whole chunks of the generator's arithmetic. ``exact``: project with the
    in-memory path's arithmetic (bit for bit), not :func:`project_fast`'s. The last block computed is kept, so
    reading one space's rows in order computes each block once.
    """

    def __init__(self, compute: Callable[[int, int], Mapping[str, np.ndarray]], shapes: Mapping[str, tuple[int, ...]],
                 n_images: int, block: int = 128, exact: bool = False):
        if block < 1 or block % MOMENT_CHUNK:
            raise ValueError(f"block must be a positive multiple of {MOMENT_CHUNK}, got {block}")
        self.compute = compute
        self.shapes = {k: tuple(int(s) for s in v) for k, v in shapes.items()}
        self.n_images = int(n_images)
        self.block = int(block)
        self.exact = bool(exact)
        self._cached: tuple[int, Mapping[str, np.ndarray]] | None = None

    def space(self, name: str) -> StreamedFeatures:
        """One space, as an array-like (N, p) of rows computed on demand."""
        if name not in self.shapes:
            raise KeyError(f"no space {name!r} in the stream; it has {list(self.shapes)}")
        return StreamedFeatures(self, name)

    def block_at(self, start: int) -> Mapping[str, np.ndarray]:
        """Every space of the block that begins at image ``start`` (a multiple of ``block``)."""
        if self._cached is None or self._cached[0] != start:
            self._cached = None  # free the old block before computing the next
            self._cached = (start, self.compute(start, min(start + self.block, self.n_images)))
        return self._cached[1]

    def blocks(self) -> Iterator[tuple[int, Mapping[str, np.ndarray]]]:
        """``(start, {space: rows})`` for every block, in order."""
        for start in range(0, self.n_images, self.block):
            yield start, self.block_at(start)

    def forget(self) -> None:
        """Drop the kept block."""
        self._cached = None


class StreamedFeatures:
    """One space of a :class:`FeatureStream` as an (N, p) float array: ``features[a:b]`` computes its rows."""

    def __init__(self, stream: FeatureStream, name: str):
        self.stream = stream
        self.name = name

    @property
    def shape(self) -> tuple[int, int]:
        return self.stream.n_images, int(np.prod(self.stream.shapes[self.name]))

    def __len__(self) -> int:
        return self.stream.n_images

    def __getitem__(self, rows) -> np.ndarray:
        if not isinstance(rows, slice) or rows.step not in (None, 1):
            raise TypeError("streamed features take a slice of consecutive rows")
        start, stop, _ = rows.indices(self.stream.n_images)
        size = self.stream.block
        parts = []
        for first in range(start - start % size, stop, size):
            block = self.stream.block_at(first)[self.name]
            parts.append(block[max(start - first, 0) : stop - first])
        if not parts:
            return np.empty((0, self.shape[1]), np.float32)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


class Moments:
    """Running sums of every feature and its square over images (float64), as rows come."""

    def __init__(self, p: int):
        self.n = 0
        self.total = np.zeros(p)
        self.total_sq = np.zeros(p)

    def add(self, rows: np.ndarray) -> None:
        block = np.asarray(rows, dtype=np.float64)
        self.total += block.sum(0)
        self.total_sq += (block**2).sum(0)
        self.n += len(block)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Each feature's mean and sd over the images; a constant feature's sd is inf (it contributes nothing)."""
        mean = self.total / self.n
        sd = np.sqrt(np.maximum(self.total_sq / self.n - mean**2, 0.0))
        sd[sd < 1e-8 * max(sd.max(), 1e-30)] = np.inf
        return mean, sd


def feature_moments(features, chunk: int = MOMENT_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sd of every feature over images, streaming over rows of ``features`` (an array or memory map)."""
    n, p = features.shape
    moments = Moments(p)
    for start in range(0, n, chunk):
        moments.add(features[start : start + chunk])
    return moments.result()


@dataclass
class VoxelWeights:
    """Voxels' weights on one space: a conv map's channel weights and receptive fields, or dense weights."""

    channel: np.ndarray | None = None  # (C, V)
    rf: np.ndarray | None = None  # (H * W, V), each column summing to 1
    dense: np.ndarray | None = None  # (p, V)

    @property
    def n_voxels(self) -> int:
        return (self.channel if self.dense is None else self.dense).shape[1]


def draw_weights(shape: tuple[int, ...], p: int, n_voxels: int, is_map: bool, rng: np.random.Generator) -> VoxelWeights:
    """Random weights of ``n_voxels`` voxels on a space of per-image ``shape`` (``p`` features).

    Conv maps: weight ``a[c] * g[h, w]`` with random channel weights ``a`` and a Gaussian receptive field ``g`` at
    a random centre, its width growing with the map's coarseness. Dense spaces: Gaussian weights on a random fifth
    of features.
    """
    if is_map:
        c, h, w = shape
        channel_w = rng.normal(size=(c, n_voxels))
        cy, cx = rng.uniform(0, h, n_voxels), rng.uniform(0, w, n_voxels)
        width = rng.uniform(0.08, 0.2, n_voxels) * max(h, w)
        yy, xx = np.mgrid[0:h, 0:w]
        rf = np.exp(-((yy[..., None] - cy) ** 2 + (xx[..., None] - cx) ** 2) / (2 * width**2)).reshape(h * w, n_voxels)
        rf /= rf.sum(0, keepdims=True)
        return VoxelWeights(channel=channel_w, rf=rf)
    return VoxelWeights(dense=rng.normal(size=(p, n_voxels)) * (rng.random((p, n_voxels)) < 0.2))


def project(rows: np.ndarray, mean: np.ndarray, sd: np.ndarray, weights: VoxelWeights) -> np.ndarray:
    """(B, V) float64: the rows' z-scored features, weighted."""
    z = (np.asarray(rows, dtype=np.float64) - mean) / sd
    if weights.dense is not None:
        return z @ weights.dense
    z = z.reshape(len(z), weights.channel.shape[0], weights.rf.shape[0])
    return np.einsum("bcs,sv,cv->bv", z, weights.rf, weights.channel, optimize=True)


def project_fast(rows: np.ndarray, mean: np.ndarray, sd: np.ndarray, weights: VoxelWeights,
                 max_bytes: int = 1 << 26) -> np.ndarray:
    """:func:`project` to float rounding, a conv map's as matrix products: (images x channels, H * W) times the
    receptive fields, then each voxel's channel weights, a few images at a time (intermediates under ``max_bytes``)."""
    if weights.dense is not None:
        return project(rows, mean, sd, weights)
    z = (np.asarray(rows, dtype=np.float64) - mean) / sd
    (c, v), s = weights.channel.shape, weights.rf.shape[0]
    step = max(1, max_bytes // (8 * c * v))
    out = np.empty((len(z), v))
    for i in range(0, len(z), step):
        part = z[i : i + step].reshape(-1, s) @ weights.rf  # (images x c, v)
        out[i : i + step] = np.einsum("bcv,cv->bv", part.reshape(-1, c, v), weights.channel)
    return out


def fill_streamed(signal: np.ndarray, requests: Sequence[tuple[StreamedFeatures, np.ndarray, VoxelWeights]]) -> None:
    """In place: ``signal[:, members]`` = the raw (unstandardised) projections of each request's space onto its
    weights, in two passes over the images of the requests' streams (moments, then projections: :func:`project`
    if the stream is ``exact``, else :func:`project_fast`)."""
    for stream in {id(f.stream): f.stream for f, _, _ in requests}.values():
        mine = [(f.name, members, w) for f, members, w in requests if f.stream is stream]
        names = sorted({name for name, _, _ in mine})
        moments = {name: Moments(int(np.prod(stream.shapes[name]))) for name in names}
        for _, block in stream.blocks():
            for name in names:
                for s in range(0, len(block[name]), MOMENT_CHUNK):
                    moments[name].add(block[name][s : s + MOMENT_CHUNK])
            del block  # one block held at a time: not this one while the next is computed
        stats = {name: m.result() for name, m in moments.items()}
        projection = project if stream.exact else project_fast
        for start, block in stream.blocks():
            for name, members, weights in mine:
                rows = block[name]
                for s in range(0, len(rows), PROJECTION_CHUNK):
                    chunk = rows[s : s + PROJECTION_CHUNK]
                    signal[start + s : start + s + len(chunk), members] = projection(chunk, *stats[name], weights)
            del block, rows, chunk
        stream.forget()


def presentations(signal: np.ndarray, kind: np.ndarray, snr: np.ndarray, repeats: int,
                  rng: np.random.Generator) -> np.ndarray:
    """float32 (repeats, N, V): ``snr * signal + e`` per presentation, non-stationary voxels' tuning reshuffled
    over images at every presentation."""
    out = rng.standard_normal((repeats, signal.shape[0], signal.shape[1]))
    nonstat = kind == "nonstationary"
    for r in range(repeats):
        tuned = signal.copy()
        tuned[:, nonstat] = signal[rng.permutation(signal.shape[0])][:, nonstat]
        out[r] += tuned * snr
    return out.astype(np.float32)


def presentations_streamed(signal: np.ndarray, kind: np.ndarray, snr: np.ndarray, repeats: int,
                           rng: np.random.Generator, max_block_bytes: int = 1 << 25) -> np.ndarray:
    """The generator's ``presentations`` (float32 (repeats, N, V), the same numbers from the same ``rng``), written
    a block of images at a time into the one float32 array returned, never a float64 copy of it all.

    ``presentations`` draws every presentation's noise, then one image order per presentation; here a copy of
    ``rng`` redraws the noise block by block after ``rng`` has been advanced past it and drawn the orders.
    """
    n, v = signal.shape
    rows = max(1, max_block_bytes // (8 * max(v, 1)))
    noise = copy.deepcopy(rng)
    for _ in range(repeats):  # advance rng past the noise, a block at a time, to draw the orders after it
        for start in range(0, n, rows):
            rng.standard_normal((min(rows, n - start), v))
    orders = [rng.permutation(n) for _ in range(repeats)]
    nonstat = np.flatnonzero(kind == "nonstationary")
    out = np.empty((repeats, n, v), dtype=np.float32)
    for r in range(repeats):
        for start in range(0, n, rows):
            stop = min(start + rows, n)
            block = noise.standard_normal((stop - start, v))
            tuned = signal[start:stop].copy()
            tuned[:, nonstat] = signal[np.ix_(orders[r][start:stop], nonstat)]
            block += tuned * snr
            out[r, start:stop] = block
    return out
