"""Spectral bases: one eigendecomposition per fold gives the ridge solution of every alpha; the folds."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from .kernels import zscore_features, zscore_kernel

SOLVERS = ("auto", "primal", "dual")
#: How cross-validation gets each fold's fit: an eigendecomposition per fold, or (dual form) the refit's alone
#: through the identity of :mod:`encoding.ridge.cv_identity`.
CV_PATHS = ("auto", "folds", "identity")


@dataclass
class SpectralBasis:
    """Ridge solutions for every alpha from one eigendecomposition.

    For centred training targets ``Y`` (n_train, V), the solution at ``alpha`` is
    ``expand @ diag(1 / (eigenvalues + alpha)) @ project @ Y``: predictions on
    the held-out rows of a fold (``expand`` = test projections, centred over the
    held-out rows) or the fitted weights (``expand`` = eigenvectors; dual
    coefficients in the dual form, feature weights in the primal form).

    Attributes
    ----------
    eigenvalues : Tensor of shape (r,)
    project : Tensor of shape (r, n_train)
        Maps training targets into the eigenbasis.
    expand : Tensor of shape (m, r)
        Held-out predictions ignore the targets' training mean (the centring
        is built in); the refit solution needs centred targets.
    train, test : ndarray of int or None
        The fold's rows (None for the refit on all rows).
    """

    eigenvalues: torch.Tensor
    project: torch.Tensor
    expand: torch.Tensor
    train: np.ndarray | None = None
    test: np.ndarray | None = None


def centre(M: torch.Tensor, dim: int) -> torch.Tensor:
    return M - M.mean(dim, keepdim=True)


def map_side_by_side(fn, items: list, device) -> list:
    """``[fn(item) for item in items]``; on CPU, side by side in a pool of torch's thread count.

    LAPACK's threaded eigh synchronises its threads thousands of times: on a
    busy 2-core machine one after the other took 10x longer (six 1008 x 1008:
    7-9 s on 2 threads, AMD EPYC Zen 3, a niced job on the other core), side by
    side 0.8-1.7 s. The process's thread count is left alone (setting it, even
    for a while, races with another fit in the same process: Dask threads,
    notebooks).
    """
    if torch.device(device).type != "cpu":
        return [fn(item) for item in items]
    with ThreadPoolExecutor(max(1, min(torch.get_num_threads(), len(items)))) as pool:
        return list(pool.map(fn, items))


def eigh_psd(M: torch.Tensor):
    s, U = torch.linalg.eigh(M)  # reads the lower triangle only: no need to symmetrise
    # Rounding leaves null eigenvalues slightly negative; they are zero
    return s.clamp_min(0), U


def centred_block(M: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """``M[rows][:, cols]`` with its row and column means removed (one copy)."""
    B = M[rows[:, None], cols]
    B -= B.mean(1, keepdim=True)
    B -= B.mean(0, keepdim=True)
    return B


def _rows(index, n, device):
    return torch.arange(n, device=device) if index is None else torch.as_tensor(index, device=device)


def dual_bases(K: torch.Tensor, splits, dtype=None) -> list[SpectralBasis]:
    """Spectral bases of kernel ridge, one per ``(train, test)`` split of the rows of ``K``.

    The fold's kernel is centred by its training rows (features centred by the
    fold's training mean): ``C K_tr C`` with ``C = I - 11^T / n_tr``. ``expand``
    is the held-out kernel, centred over both its training columns and its
    held-out rows, times the eigenvectors. A split ``(None, None)`` is the refit
    on all rows: ``expand`` is the eigenvectors and the solution is the dual
    coefficients (for targets centred by their mean).
    """
    dtype = dtype or K.dtype
    K64 = K.to(torch.float64)

    def basis(split):
        train, test = split
        rows = _rows(train, K.shape[0], K.device)
        s, U = eigh_psd(centred_block(K64, rows, rows))
        expand = U if test is None else centred_block(K64, _rows(test, 0, K.device), rows) @ U
        return SpectralBasis(s.to(dtype), U.T.to(dtype), expand.to(dtype), train, test)

    return map_side_by_side(basis, list(splits), K.device)


def primal_bases(Xz: torch.Tensor, splits, dtype=None) -> list[SpectralBasis]:
    """Spectral bases of primal ridge, one per ``(train, test)`` split of the rows of ``Xz``.

    With ``X_tr`` centred by the fold's training mean, ``X_tr^T X_tr = W
    diag(s) W^T`` and ``project = W^T X_tr^T``. ``expand`` is the held-out rows,
    centred over themselves, times ``W``; for the refit split ``(None, None)``,
    ``expand = W`` and the solution is the feature weights.
    """
    dtype = dtype or Xz.dtype
    X64 = Xz.to(torch.float64)

    def basis(split):
        train, test = split
        X_tr = centre(X64[_rows(train, Xz.shape[0], Xz.device)], 0)
        s, W = eigh_psd(X_tr.T @ X_tr)
        expand = W if test is None else centre(X64[_rows(test, 0, Xz.device)], 0) @ W
        return SpectralBasis(s.to(dtype), (X_tr @ W).T.to(dtype), expand.to(dtype), train, test)

    return map_side_by_side(basis, list(splits), Xz.device)


def resolve_solver(solver: str, n: int, p: int) -> str:
    """``"auto"`` is the primal form when features are fewer than samples, else the dual (kernel) form."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    return solver if solver != "auto" else ("primal" if p < n else "dual")


def identity_split_problem(splits, n: int) -> str | None:
    """Why the identity path (:mod:`.cv_identity`) cannot score these splits, or None when it can.

    It needs distinct training rows (a repeated row weighs twice in the fold's
    fit, not in the fit on all rows) and test rows outside them; rows in neither are allowed.
    """
    for i, (train, test) in enumerate(splits):
        train = np.asarray(train)
        if len(np.unique(train)) != len(train):
            return f"cv_path='identity' needs distinct training rows; split {i} repeats some"
        if np.isin(test, train).any():
            return f"cv_path='identity' needs test rows outside the training rows; split {i} tests on some of them"
    return None


#: ``cv_path="auto"`` takes the identity path from this many training rows, while the voxels are at most
#: ``IDENTITY_VOXELS_PER_ROW`` per row. Measured with bench/bench_cv_identity.py (AMD EPYC, 2 vCPUs shared with
#: other jobs; p = 2 n, 5 folds, 20 alphas, float32), folds/identity time: n = 3000: 1.48 at V = 500, 0.64 at
#: V = 2000 (at a load of 7-10; 1.13 in single-thread CPU time of its parts); n = 1260: 1.17 at V = 300, 0.83 at V = 2000. The saved fold
#: eigendecompositions grow as n^3, the extra work per voxel as n^2 (A + 2 products of n^2 against ~0.8 K),
#: so the cross-over is near V ~ 0.9 n in CPU work; below 3000 rows the gain is small and the fits of the
#: suite (n <= 1,300) stay exactly as they were.
IDENTITY_MIN_ROWS = 3000
IDENTITY_VOXELS_PER_ROW = 0.5


def resolve_cv_path(cv_path: str, solver: str, n: int, n_targets: int, split_problem: str | None = None) -> str:
    """``"folds"`` or ``"identity"`` for a fit of ``n`` rows and ``n_targets`` voxels with a resolved ``solver``.

    ``"identity"`` (one eigendecomposition, :mod:`.cv_identity`) needs the dual
    solver and splits it can score (``split_problem``, from
    :func:`identity_split_problem`): asked for otherwise, it raises.
    ``"auto"`` takes it where the measurement of bench/bench_cv_identity.py
    found it faster, ``n >= IDENTITY_MIN_ROWS`` and ``n_targets <=
    IDENTITY_VOXELS_PER_ROW * n`` (the fold eigendecompositions it saves grow
    as ``n^3``, its extra work per voxel as ``n^2``), else the per-fold path
    (below it the fit is exactly what it was before the identity path existed).
    """
    if cv_path not in CV_PATHS:
        raise ValueError(f"cv_path must be one of {CV_PATHS}, got {cv_path!r}")
    if cv_path == "identity":
        if solver != "dual":
            raise ValueError(f"cv_path='identity' needs the dual solver (the kernel's eigendecomposition), "
                             f"got solver {solver!r}")
        if split_problem:
            raise ValueError(split_problem)
        return cv_path
    if cv_path == "auto":
        fast = n >= IDENTITY_MIN_ROWS and n_targets <= IDENTITY_VOXELS_PER_ROW * n
        return "identity" if solver == "dual" and not split_problem and fast else "folds"
    return cv_path


@dataclass
class FittedBases:
    """Everything the fit needs from the training features: the bases of every fold and of the refit.

    Attributes
    ----------
    solver : {"primal", "dual"}
    mean, scale : ndarray of shape (p,)
        Training statistics of the z-scoring (float64).
    folds : list of SpectralBasis
        One per CV split (empty on the identity path).
    full : SpectralBasis
        The refit on all training rows.
    offset : Tensor of shape (n,) or (p,)
        Training mean of the kernel's rows (dual) or of ``Xz`` (primal): the
        refit centres exactly; what ``Xz``'s rounded centring leaves over goes
        into the intercept.
    cv_path : {"folds", "identity"}
    full64 : SpectralBasis or None
        The identity path only: ``full`` in float64 (``full`` is its cast), for
        :func:`encoding.ridge.cv_identity.identity_cv_scores`.
    """

    solver: str
    mean: np.ndarray
    scale: np.ndarray
    folds: list[SpectralBasis]
    full: SpectralBasis
    offset: torch.Tensor
    cv_path: str = "folds"
    full64: SpectralBasis | None = None


def fitted_bases(X, splits, solver: str = "auto", chunk_size=None, *, device="cpu", dtype=torch.float32,
                 progress=None, cv_path: str = "folds") -> FittedBases:
    """Z-score ``X`` (n, p), then the spectral bases of every split and of the refit (see :func:`resolve_solver`).

    ``cv_path`` is a resolved path (:func:`resolve_cv_path`): ``"identity"`` (dual form only) computes the
    refit's eigendecomposition alone, no fold's (``full64`` keeps it in float64); the splits are checked where
    they are scored (:func:`encoding.ridge.cv_identity.held_out_rows`).
    """
    solver = resolve_solver(solver, *X.shape)
    if cv_path not in ("folds", "identity"):
        raise ValueError(f"fitted_bases takes a resolved cv_path, 'folds' or 'identity', got {cv_path!r}")
    cv_path = resolve_cv_path(cv_path, solver, X.shape[0], 0)  # "identity" with another solver raises
    common = dict(device=device, dtype=dtype)
    if solver == "dual":
        zk = zscore_kernel(X, chunk_size, progress=progress, **common)
        if cv_path == "identity":
            full64 = dual_bases(zk.kernel, [(None, None)], torch.float64)[0]
            full = SpectralBasis(*(t.to(dtype) for t in (full64.eigenvalues, full64.project, full64.expand)))
            return FittedBases(solver, zk.mean, zk.scale, [], full, zk.kernel.mean(0), cv_path, full64)
        *folds, full = dual_bases(zk.kernel, list(splits) + [(None, None)])
        return FittedBases(solver, zk.mean, zk.scale, folds, full, zk.kernel.mean(0))
    zf = zscore_features(X, chunk_size, **common)
    *folds, full = primal_bases(zf.features, list(splits) + [(None, None)])
    return FittedBases(solver, zf.mean, zf.scale, folds, full, zf.features.mean(0))


def kfold_splits(n: int, cv) -> list[tuple[np.ndarray, np.ndarray]]:
    """``cv`` contiguous folds in scikit-learn ``KFold(cv, shuffle=False)`` order,
    or ``cv`` itself as a list of ``(train, test)`` index arrays."""
    if isinstance(cv, (int, np.integer)):
        if not 2 <= cv <= n:
            raise ValueError(f"cv must be between 2 and n_samples={n}, got {cv}")
        # KFold's fold sizes: the first n % cv folds have one row more
        sizes = np.full(cv, n // cv)
        sizes[: n % cv] += 1
        stops = np.cumsum(sizes)
        rows = np.arange(n)
        return [(np.concatenate([rows[: b - s], rows[b:]]), rows[b - s : b]) for s, b in zip(sizes, stops)]
    splits = [(np.asarray(tr, dtype=np.int64).ravel(), np.asarray(te, dtype=np.int64).ravel()) for tr, te in cv]

    def valid(rows):
        return len(rows) >= 2 and rows.min() >= 0 and rows.max() < n

    if not splits or not all(valid(tr) and valid(te) for tr, te in splits):
        raise ValueError(f"cv splits must hold at least 2 train and 2 test indices within 0..{n - 1}")
    return splits


