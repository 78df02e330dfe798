"""Z-scored features and their kernels, read a chunk of columns at a time (the ridge's input side)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm


def compute_dtype(X_dtype) -> torch.dtype:
    """float64 for float64 input, float32 for anything else."""
    return torch.float64 if np.dtype(X_dtype) == np.float64 else torch.float32


def progress_bar(iterable, progress, **kw):
    # progress=None lets tqdm decide (shown on a terminal only)
    return tqdm(iterable, disable=None if progress is None else not progress, leave=False, **kw)


def column_chunks(p: int, chunk_size: int | None) -> list[slice]:
    step = p if not chunk_size else int(chunk_size)
    return [slice(start, min(start + step, p)) for start in range(0, p, step)]


def _view(a: np.ndarray) -> torch.Tensor:
    """``torch.from_numpy(a)``, also of a read-only array: nothing here writes into tensors made from one."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "The given NumPy array is not writable", UserWarning)
        return torch.from_numpy(a)


def to_torch(a: np.ndarray, device, dtype) -> torch.Tensor:
    return _view(np.ascontiguousarray(a)).to(device=device, dtype=dtype)


def column_view(A, cols: slice, device, dtype) -> torch.Tensor:
    """``A[:, cols]`` for an (n, p) array or memory map, as a tensor that may share memory with ``A``.

    The column slice of a row-major array is strided; numpy would copy it on
    one thread, torch's next operation reads it in place on all of them (at
    the seed's largest size numpy's copies left a core idle for seconds).
    Memory maps are read through their own slicing, a block at a time.
    """
    try:
        whole = _view(A) if isinstance(A, np.ndarray) and not isinstance(A, np.memmap) else None
    except (TypeError, ValueError):  # byte order or dtype torch cannot view
        whole = None
    if whole is None or whole.dim() != 2:
        return to_torch(np.asarray(A[:, cols]), device, dtype)
    return whole[:, cols].to(device=device, dtype=dtype)


def zscored_columns(X, cols: slice, mean=None, scale=None, *, device="cpu", dtype=torch.float32, bound=None):
    """Columns ``cols`` of ``X`` z-scored in ``dtype``, with these rows' statistics unless given.

    Returns ``(Z, mean, scale)``; the statistics (float64 arrays) only when computed here.
    With given statistics, ``bound`` clips the z-scores to ``[-bound, bound]``.
    """
    block = column_view(X, cols, device, dtype)  # may share memory with X: no in-place ops on it
    if mean is not None:
        m = torch.as_tensor(mean[cols], device=device, dtype=dtype)
        Z = (block - m).div_(torch.as_tensor(scale[cols], device=device, dtype=dtype))
        return (Z.clamp_(-bound, bound) if bound is not None else Z), None, None
    # Shifting by the first row before centring makes a constant column exactly
    # 0 (its rounded mean would leave +-1 ulp, which the division by a tiny std
    # blows up to +-1) and keeps the two-pass variance accurate
    first = block[:1]
    Z = block - first
    shift = Z.mean(0)
    if not torch.isfinite(shift).all():
        raise ValueError(f"X has non-finite values (NaN or inf) in columns {cols.start}..{cols.stop - 1}")
    Z.sub_(shift)
    s = (torch.linalg.vecdot(Z, Z, dim=0) / block.shape[0]).sqrt()
    s = torch.where(s > 0, s, torch.ones_like(s))
    m = first[0].double() + shift.double()
    return Z.div_(s), m.cpu().numpy(), s.cpu().double().numpy()


@dataclass
class ZScoredKernel:
    """The linear kernel of z-scored training features.

    Attributes
    ----------
    mean, scale : ndarray of shape (p,)
        Training mean and standard deviation of each feature (float64).
    kernel : Tensor of shape (n, n)
        ``Xz @ Xz.T``.
    """

    mean: np.ndarray
    scale: np.ndarray
    kernel: torch.Tensor


@dataclass
class ZScoredFeatures:
    """Z-scored training features, whole (the primal form, ``p < n``)."""

    mean: np.ndarray
    scale: np.ndarray
    features: torch.Tensor  # (n, p)


#: Rows per block of the symmetric kernel update (see :func:`_add_gram`).
GRAM_BLOCK_ROWS = 420


def gram_blocks(n: int) -> list[tuple[int, int]]:
    edges = np.linspace(0, n, max(1, round(n / GRAM_BLOCK_ROWS)) + 1).astype(int)
    return list(zip(edges[:-1], edges[1:]))


def _add_gram(K: torch.Tensor, Z: torch.Tensor, blocks: list[tuple[int, int]]) -> None:
    """``K += Z Z^T`` on the block upper triangle only (rows ``a:b``, columns ``a:``).

    The kernel is symmetric, so half of a full product is repeated work (a
    BLAS ``syrk``, which torch does not expose). Three row blocks at the seed's
    1,260 rows do 2/3 of the FLOPs in large GEMMs: 27% less time than one
    ``addmm`` (bench/RESULTS.md). :func:`_mirror_upper` fills the rest.
    """
    for a, b in blocks:
        K[a:b, a:].addmm_(Z[a:b], Z[a:].T)


def _mirror_upper(K: torch.Tensor) -> torch.Tensor:
    """``K`` made symmetric from its upper triangle (diagonal included), in place: one n x n temporary."""
    K.triu_()
    return K.add_(K.triu(1).T)


def zscore_kernel(X, chunk_size=None, *, device="cpu", dtype=torch.float32, progress=None) -> ZScoredKernel:
    """Z-score ``X`` (n, p) with its own statistics and accumulate ``K = Xz Xz^T``.

    ``chunk_size`` columns are read, z-scored and added to ``K`` at a time, so
    ``X`` may be a memory map much larger than memory; one pass over ``X``.
    Only the upper triangle is accumulated; the result is exactly symmetric.
    """
    n, p = X.shape
    K = torch.zeros(n, n, device=device, dtype=dtype)
    blocks = gram_blocks(n)
    means, scales = [], []
    for cols in progress_bar(column_chunks(p, chunk_size), progress, desc="kernel"):
        Z, mean, scale = zscored_columns(X, cols, device=device, dtype=dtype)
        _add_gram(K, Z, blocks)
        means.append(mean)
        scales.append(scale)
    return ZScoredKernel(np.concatenate(means), np.concatenate(scales), _mirror_upper(K))


def zscore_features(X, chunk_size=None, mean=None, scale=None, *, device="cpu", dtype=torch.float32,
                    bound=None) -> ZScoredFeatures:
    """Z-score ``X`` (n, p), returning ``Xz`` whole; with its own statistics unless given (then clipped to ``bound``)."""
    parts = [zscored_columns(X, cols, mean, scale, device=device, dtype=dtype, bound=bound)
             for cols in column_chunks(X.shape[1], chunk_size)]
    if mean is None:
        mean, scale = np.concatenate([m for _, m, _ in parts]), np.concatenate([s for _, _, s in parts])
    return ZScoredFeatures(mean, scale, torch.cat([z for z, _, _ in parts], dim=1))


def cross_kernel(X_new, X_fit, mean, scale, chunk_size=None, *, device="cpu", dtype=torch.float32, progress=None,
                 bound=None):
    """``Z(X_new) @ Z(X_fit).T`` (n_new, n_fit), both z-scored with the training ``mean``, ``scale``.

    ``Z(X_new)`` is clipped to ``[-bound, bound]`` (see the module docstring).
    """
    K = torch.zeros(X_new.shape[0], X_fit.shape[0], device=device, dtype=dtype)
    for cols in progress_bar(column_chunks(X_fit.shape[1], chunk_size), progress, desc="kernel"):
        Z_new = zscored_columns(X_new, cols, mean, scale, device=device, dtype=dtype, bound=bound)[0]
        Z_fit = zscored_columns(X_fit, cols, mean, scale, device=device, dtype=dtype)[0]
        K.addmm_(Z_new, Z_fit.T)
    return K


