"""Multi-target ridge regression with a K-fold cross-validated alpha, primal or dual.

Pure solver functions (z-scoring and kernels, spectral bases, CV scores, refit)
and :class:`RidgeCV`, a thin scikit-learn style estimator over them.

Protocol
--------
* **Features** are z-scored with the training statistics: mean and standard
  deviation (``ddof=0``, as scikit-learn's ``StandardScaler``) over the ``n``
  training rows. A zero-variance feature gets ``scale_ = 1``, so it is 0 after
  centring and takes no part in the fit. Column statistics need only that
  column, so they are computed chunk by chunk (``chunk_size`` columns, a
  shifted two-pass variance), and in the dual form the z-scored matrix ``Xz``
  is never formed whole.
* **New data** (``predict``, test images) is z-scored with the training
  statistics and then clipped to ``+-sqrt(n)``. No training value can lie
  further out (Samuelson's inequality: ``|z| <= sqrt(n - 1)``), so the
  training fit is untouched; but a sparse ReLU unit that fired on one training
  image with a tiny value gets a tiny ``scale_``, and the same unit firing
  normally on a test image would otherwise reach ``|z|`` of 1e5 and swamp the
  prediction (seen on conv4 of random-weight AlexNet: test r 0.1 instead of 0.9).
* **Targets** are centred by their training mean. ``intercept_`` is
  ``mean(Y) - mean(Xz) @ w``: ``mean(Y)`` up to the rounding of ``Xz``'s
  centring, which it absorbs, so ``predict`` is exact.
* **Alphas.** The default grid is ``np.logspace(0, 9, 20)``. For z-scored
  features ``trace(Xz^T Xz) = n p``, so the eigenvalues of the kernel lie below
  ``n p`` and weakly correlated features give eigenvalues near ``n``. ``alpha =
  1`` is then ordinary least squares for every space (below ``n`` ~ 1e3 even for
  19 category features), and ``alpha = 1e9`` exceeds ``n p`` (3.8e8 for
  ``n = 1260``, ``p = 300,000``), shrinking every space to zero. Twenty values
  give a step of x3 (0.47 decade), finer than the width of a CV-score optimum.
* **Cross-validation.** ``cv`` contiguous folds, in the order of scikit-learn's
  ``KFold(n_splits=cv, shuffle=False)`` (or explicit ``(train, test)`` index
  pairs). Inside a fold the ridge has an intercept: features and targets are
  centred by the fold's training means (in the dual form, the kernel is centred
  the same way). The score is the Pearson r, per voxel, between prediction and
  held-out responses (0 where either is constant); ``cv_scores_all_`` is its
  mean over folds, for every alpha. Shared alpha: the alpha whose CV score,
  averaged over voxels, is highest; per voxel: the argmax for each voxel (ties go
  to the smaller alpha). The model is then refit on all training rows.
* **Primal or dual.** ``solver="auto"`` takes the primal form (eigenvectors of
  ``Xz^T Xz``, p x p) when ``p < n`` and the dual form (eigenvectors of the
  kernel ``Xz Xz^T``, n x n) otherwise; both give the same solution. Each fold
  needs one eigendecomposition (in float64), and every alpha reuses it: with
  ``K = U diag(s) U^T``, the predictions are ``T diag(1 / (s + alpha)) U^T Y``.
  These are combinations of K <= A components, to working precision (see
  :class:`AlphaComponents`), so one matrix product per voxel batch gives the
  scores of every alpha, without forming the A predictions.
* **Precision.** float64 when ``X`` is float64, float32 otherwise, for kernels,
  CV predictions, refit and predictions alike; eigendecompositions are float64.
"""
from __future__ import annotations

import math
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

SOLVERS = ("auto", "primal", "dual")


def default_alphas() -> np.ndarray:
    """The default alpha grid for z-scored features, ``np.logspace(0, 9, 20)``."""
    return np.logspace(0, 9, 20)


def compute_dtype(X_dtype) -> torch.dtype:
    """float64 for float64 input, float32 for anything else."""
    return torch.float64 if np.dtype(X_dtype) == np.float64 else torch.float32


def _bar(iterable, progress, **kw):
    # progress=None lets tqdm decide (shown on a terminal only)
    return tqdm(iterable, disable=None if progress is None else not progress, leave=False, **kw)


def _column_chunks(p: int, chunk_size: int | None) -> list[slice]:
    step = p if not chunk_size else int(chunk_size)
    return [slice(start, min(start + step, p)) for start in range(0, p, step)]


def _to_torch(a: np.ndarray, device, dtype) -> torch.Tensor:
    a = np.ascontiguousarray(a)
    with warnings.catch_warnings():
        # read-only memory maps: nothing here writes into tensors made from them
        warnings.filterwarnings("ignore", "The given NumPy array is not writable", UserWarning)
        return torch.from_numpy(a).to(device=device, dtype=dtype)


def _columns(A, cols: slice, device, dtype) -> torch.Tensor:
    """``A[:, cols]`` for an (n, p) array or memory map, as a tensor that may share memory with ``A``.

    The column slice of a row-major array is strided; numpy would copy it on
    one thread, torch's next operation reads it in place on all of them (at
    the seed's largest size numpy's copies left a core idle for seconds).
    Memory maps are read through their own slicing, a block at a time.
    """
    try:
        whole = torch.from_numpy(A) if isinstance(A, np.ndarray) and not isinstance(A, np.memmap) else None
    except (TypeError, ValueError):  # byte order or dtype torch cannot view
        whole = None
    if whole is None or whole.dim() != 2:
        return _to_torch(np.asarray(A[:, cols]), device, dtype)
    return whole[:, cols].to(device=device, dtype=dtype)


def _zscored_columns(X, cols: slice, mean=None, scale=None, *, device="cpu", dtype=torch.float32, bound=None):
    """Columns ``cols`` of ``X`` z-scored in ``dtype``, with these rows' statistics unless given.

    Returns ``(Z, mean, scale)``; the statistics (float64 arrays) only when computed here.
    With given statistics, ``bound`` clips the z-scores to ``[-bound, bound]``.
    """
    block = _columns(X, cols, device, dtype)  # may share memory with X: no in-place ops on it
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
        raise ValueError(f"X has non-finite values in columns {cols.start}..{cols.stop - 1}")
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


def _gram_blocks(n: int) -> list[tuple[int, int]]:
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
    blocks = _gram_blocks(n)
    means, scales = [], []
    for cols in _bar(_column_chunks(p, chunk_size), progress, desc="kernel"):
        Z, mean, scale = _zscored_columns(X, cols, device=device, dtype=dtype)
        _add_gram(K, Z, blocks)
        means.append(mean)
        scales.append(scale)
    return ZScoredKernel(np.concatenate(means), np.concatenate(scales), _mirror_upper(K))


def zscore_features(X, chunk_size=None, mean=None, scale=None, *, device="cpu", dtype=torch.float32,
                    bound=None) -> ZScoredFeatures:
    """Z-score ``X`` (n, p), returning ``Xz`` whole; with its own statistics unless given (then clipped to ``bound``)."""
    parts = [_zscored_columns(X, cols, mean, scale, device=device, dtype=dtype, bound=bound)
             for cols in _column_chunks(X.shape[1], chunk_size)]
    if mean is None:
        mean, scale = np.concatenate([m for _, m, _ in parts]), np.concatenate([s for _, _, s in parts])
    return ZScoredFeatures(mean, scale, torch.cat([z for z, _, _ in parts], dim=1))


def cross_kernel(X_new, X_fit, mean, scale, chunk_size=None, *, device="cpu", dtype=torch.float32, progress=None,
                 bound=None):
    """``Z(X_new) @ Z(X_fit).T`` (n_new, n_fit), both z-scored with the training ``mean``, ``scale``.

    ``Z(X_new)`` is clipped to ``[-bound, bound]`` (see the module docstring).
    """
    K = torch.zeros(X_new.shape[0], X_fit.shape[0], device=device, dtype=dtype)
    for cols in _bar(_column_chunks(X_fit.shape[1], chunk_size), progress, desc="kernel"):
        Z_new = _zscored_columns(X_new, cols, mean, scale, device=device, dtype=dtype, bound=bound)[0]
        Z_fit = _zscored_columns(X_fit, cols, mean, scale, device=device, dtype=dtype)[0]
        K.addmm_(Z_new, Z_fit.T)
    return K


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


def _centre(M: torch.Tensor, dim: int) -> torch.Tensor:
    return M - M.mean(dim, keepdim=True)


def _map_single_threaded(fn, items: list, device) -> list:
    """``[fn(item) for item in items]``; on CPU side by side, one torch thread each.

    LAPACK's threaded eigh synchronises its threads thousands of times: on a
    busy 2-core machine that made it 10x slower (six 1008 x 1008: 30 s on 2
    threads, 3 s on one), so eigendecompositions run one per thread.
    """
    if torch.device(device).type != "cpu":
        return [fn(item) for item in items]
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(max(1, min(n_threads, len(items)))) as pool:
            return list(pool.map(fn, items))
    finally:
        torch.set_num_threads(n_threads)


def _eigh(M: torch.Tensor):
    s, U = torch.linalg.eigh(M)  # reads the lower triangle only: no need to symmetrise
    # Rounding leaves null eigenvalues slightly negative; they are zero
    return s.clamp_min(0), U


def _centred_block(M: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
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
        s, U = _eigh(_centred_block(K64, rows, rows))
        expand = U if test is None else _centred_block(K64, _rows(test, 0, K.device), rows) @ U
        return SpectralBasis(s.to(dtype), U.T.to(dtype), expand.to(dtype), train, test)

    return _map_single_threaded(basis, list(splits), K.device)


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
        X_tr = _centre(X64[_rows(train, Xz.shape[0], Xz.device)], 0)
        s, W = _eigh(X_tr.T @ X_tr)
        expand = W if test is None else _centre(X64[_rows(test, 0, Xz.device)], 0) @ W
        return SpectralBasis(s.to(dtype), (X_tr @ W).T.to(dtype), expand.to(dtype), train, test)

    return _map_single_threaded(basis, list(splits), Xz.device)


def resolve_solver(solver: str, n: int, p: int) -> str:
    """``"auto"`` is the primal form when features are fewer than samples, else the dual (kernel) form."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    return solver if solver != "auto" else ("primal" if p < n else "dual")


@dataclass
class FittedBases:
    """Everything the fit needs from the training features: the bases of every fold and of the refit.

    Attributes
    ----------
    solver : {"primal", "dual"}
    mean, scale : ndarray of shape (p,)
        Training statistics of the z-scoring (float64).
    folds : list of SpectralBasis
        One per CV split.
    full : SpectralBasis
        The refit on all training rows.
    offset : Tensor of shape (n,) or (p,)
        Training mean of the kernel's rows (dual) or of ``Xz`` (primal): the
        refit centres exactly; what ``Xz``'s rounded centring leaves over goes
        into the intercept.
    """

    solver: str
    mean: np.ndarray
    scale: np.ndarray
    folds: list[SpectralBasis]
    full: SpectralBasis
    offset: torch.Tensor


def fitted_bases(X, splits, solver: str = "auto", chunk_size=None, *, device="cpu", dtype=torch.float32,
                 progress=None) -> FittedBases:
    """Z-score ``X`` (n, p), then the spectral bases of every split and of the refit (see :func:`resolve_solver`)."""
    solver = resolve_solver(solver, *X.shape)
    common = dict(device=device, dtype=dtype)
    if solver == "dual":
        zk = zscore_kernel(X, chunk_size, progress=progress, **common)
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


def _voxel_batches(V: int, batch: int) -> list[slice]:
    return [slice(start, min(start + batch, V)) for start in range(0, V, batch)]


@dataclass
class AlphaComponents:
    """A fold's predictions for every alpha, as combinations of K <= A components.

    With ``d_a = 1 / (eigenvalues + alpha_a)``, the held-out predictions are
    ``expand diag(d_a) project Y``. The rows ``d_a``, weighted by the norms of
    ``expand``'s columns (how much each eigendirection reaches the held-out
    rows) and normalised (r ignores scale), have a rapidly decaying spectrum:
    alphas far below or above the eigenvalues give nearly the same profile. An
    SVD truncated at the float precision gives ``d_a ~ coef[a] @ profiles``,
    so one product with K m rows (not A m) yields every alpha's predictions,
    to working precision.

    Attributes
    ----------
    coef : Tensor of shape (A, K)
        Combination of the components giving each alpha's (scaled) predictions.
    right_t, left_t : Tensor or None, Tensor of shape (., K m)
        The components' predictions, voxels first, are ``(Y^T @ right_t) @
        left_t`` when ``right_t`` is given, else ``Y^T @ left_t``.
    """

    coef: torch.Tensor
    right_t: torch.Tensor | None
    left_t: torch.Tensor


def alpha_components(basis: SpectralBasis, alphas, n_targets: int, rtol: float | None = None) -> AlphaComponents:
    """The :class:`AlphaComponents` of a fold's basis for ``n_targets`` voxels.

    ``rtol`` truncates the SVD; its default, ``sqrt(n_train) * eps`` of the
    basis' dtype, is the relative rounding error of the products that use the
    components (sums over ``n_train`` rows), so the truncation stays below the
    precision the predictions have anyway (measured: CV r within 1.1e-6 of
    the untruncated components in float32, with 7-9 components instead of
    10-11). ``expand diag(profile_k)`` (K m, r) is multiplied into ``project``
    once when that is cheaper for ``n_targets`` voxels (the dual form), and
    kept factored when the rank r is small (the primal form, few features).
    """
    dtype = basis.expand.dtype
    rtol = math.sqrt(basis.project.shape[1]) * torch.finfo(dtype).eps if rtol is None else rtol
    s = basis.eigenvalues.double()
    alphas = torch.as_tensor(np.asarray(alphas, dtype=np.float64), device=s.device)
    weight = basis.expand.double().norm(dim=0)  # (r,)
    D = weight[None, :] / (s[None, :] + alphas[:, None])
    D = D / D.norm(dim=1, keepdim=True).clamp_min(torch.finfo(torch.float64).tiny)
    # SVD of the tall transpose: LAPACK took 50x longer on the wide (A x r) matrix
    W, sigma, Zt = torch.linalg.svd(D.T, full_matrices=False)
    U, Vt = Zt.T, W.T
    K = max(1, int((sigma > rtol * sigma[0]).sum()))
    reached = weight > 0
    # Unweighting: directions that do not reach the held-out rows get profile 0
    profiles = torch.where(reached, Vt[:K] / torch.where(reached, weight, 1.0), 0.0).to(dtype)
    coef = (U[:, :K] * sigma[:K]).to(dtype)
    left = (basis.expand[None, :, :] * profiles[:, None, :]).reshape(-1, basis.expand.shape[1])
    (Km, r), n_train = left.shape, basis.project.shape[1]
    if r * (Km + n_train) * n_targets < Km * n_train * (n_targets + r):
        return AlphaComponents(coef, basis.project.T.contiguous(), left.T.contiguous())
    # Predictions ignore a constant added to the targets in exact arithmetic;
    # centring the rows keeps it so after rounding
    return AlphaComponents(coef, None, _centre(left @ basis.project, 1).T.contiguous())


def _runs(index: np.ndarray) -> list[tuple[int, int, int]]:
    """``index`` as runs of consecutive values: ``(start, stop, position in index)``."""
    index = np.asarray(index)
    breaks = np.flatnonzero(np.diff(index) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(index)]])
    return [(int(index[a]), int(index[b - 1]) + 1, int(a)) for a, b in zip(starts, stops)]


def _gather_columns(M: torch.Tensor, runs) -> torch.Tensor:
    """The columns of ``M`` listed by ``runs`` (see :func:`_runs`)."""
    if len(runs) == 1:
        start, stop, _ = runs[0]
        return M[:, start:stop]
    index = np.concatenate([np.arange(start, stop) for start, stop, _ in runs])
    return M.index_select(1, torch.as_tensor(index, device=M.device))


def _rows_times(M: torch.Tensor, runs, B: torch.Tensor) -> torch.Tensor:
    """``M[:, index] @ B`` without gathering columns: one product per run.

    Contiguous folds have at most two runs; column gathers of the voxels-first
    targets cost as much as a fifth of the product they feed (measured).
    """
    if len(runs) > 8:
        return _gather_columns(M, runs) @ B
    (start, stop, at), *rest = runs
    out = M[:, start:stop] @ B[at : at + stop - start]
    for start, stop, at in rest:
        out.addmm_(M[:, start:stop], B[at : at + stop - start])
    return out


@dataclass
class CVScores:
    """Held-out Pearson r of every fold, alpha and voxel.

    Attributes
    ----------
    scores : ndarray of shape (n_folds, A, V), float64
    components : list of int
        Per fold, the number K of :class:`AlphaComponents` computed.
    """

    scores: np.ndarray
    components: list[int]


def cv_scores(bases: Sequence[SpectralBasis], Y, alphas, *, y_mean=None, voxel_batch=None, n_targets=None,
              device="cpu", dtype=torch.float32, progress=None) -> CVScores:
    """Pearson r on each fold's held-out rows, for every alpha and voxel.

    Parameters
    ----------
    bases : sequence of SpectralBasis
        One per fold (from :func:`dual_bases` or :func:`primal_bases`).
    Y : ndarray or memmap of shape (n, V)
        Training targets; read ``voxel_batch`` columns at a time.
    alphas : array of shape (A,)
    y_mean : ndarray of shape (V,), optional
        Training mean of ``Y``, subtracted first so that no fold sees large
        offsets (mathematically the fold centring already removes them).
    n_targets : int, optional
        Voxels of the whole fit when ``Y`` is one batch of it (default ``V``):
        the form of the alpha components is chosen for the fit, so that every
        voxel's sums are the same whichever batch it is scored in.

    Returns
    -------
    CVScores
    """
    n, V = Y.shape
    A = len(alphas)
    np_dtype = np.float64 if dtype == torch.float64 else np.float32
    y_mean = np.zeros(V, dtype=np_dtype) if y_mean is None else np.asarray(y_mean).astype(np_dtype)
    scores = np.zeros((len(bases), A, V))
    comps = [alpha_components(basis, alphas, n_targets or V) for basis in bases]
    # pp[a] = sum_kl c_ak c_al gram_kl: one product with the (K K, A) outer products
    coef_pairs = [(c.coef[:, :, None] * c.coef[:, None, :]).reshape(A, -1).T.contiguous() for c in comps]
    rows = [(_runs(b.train), _runs(b.test)) for b in bases]
    # one batch of component predictions (batch x K m) near 32 MiB
    batch_size = voxel_batch or max(64, 2**23 // max(c.left_t.shape[1] for c in comps))
    bar = tqdm(total=V, disable=None if progress is None else not progress, leave=False, desc="ridge CV", unit="voxel")
    for batch in _voxel_batches(V, batch_size):
        # voxels first (batch, n): every fold reads its rows as contiguous columns
        Y_t = (_columns(Y, batch, device, dtype) - _to_torch(y_mean[batch], device, dtype)).T.contiguous()
        for f, (comp, pairs, (train, test)) in enumerate(zip(comps, coef_pairs, rows)):
            K = comp.coef.shape[1]
            first = comp.left_t if comp.right_t is None else comp.right_t
            G = _rows_times(Y_t, train, first)
            if comp.right_t is not None:
                G = G @ comp.left_t
            G = G.view(G.shape[0], K, -1)  # (batch, K, m): the components' held-out predictions
            Y_te_t = _centre(_gather_columns(Y_t, test), 1)
            # per voxel, over the held-out rows: pred_a . pred_a = c_a^T (G G^T) c_a, pred_a . y = c_a^T (G y)
            pp = torch.bmm(G, G.transpose(1, 2)).reshape(G.shape[0], -1) @ pairs
            cross = torch.bmm(G, Y_te_t[:, :, None])[:, :, 0] @ comp.coef.T
            yy = torch.linalg.vecdot(Y_te_t, Y_te_t, dim=-1)
            pp, cross, yy = (t.cpu().numpy().astype(np.float64) for t in (pp, cross, yy))
            denom = np.sqrt(pp.clip(0) * yy[:, None])
            scores[f, :, batch] = np.divide(cross, denom, out=np.zeros_like(denom), where=denom > 0).T
        bar.update(Y_t.shape[0])
    components = [c.coef.shape[1] for c in comps]
    bar.close()
    return CVScores(scores, components)


@dataclass
class AlphaChoice:
    """The chosen alpha(s) and their CV scores.

    Attributes
    ----------
    index : ndarray of int, shape (V,)
        Index into the alpha grid, per voxel (all equal when shared).
    alphas : ndarray of shape (V,)
    cv_scores : ndarray of shape (V,)
        Mean CV r at each voxel's alpha.
    """

    index: np.ndarray
    alphas: np.ndarray
    cv_scores: np.ndarray


def select_alphas(mean_scores: np.ndarray, alphas, per_voxel: bool) -> AlphaChoice:
    """Choose from the (A, V) fold-mean CV scores: per voxel, or shared (best voxel mean)."""
    A, V = mean_scores.shape
    index = mean_scores.argmax(0) if per_voxel else np.full(V, mean_scores.mean(1).argmax())
    return AlphaChoice(index, np.asarray(alphas, dtype=np.float64)[index], mean_scores[index, np.arange(V)])


def refit(basis: SpectralBasis, Y, alphas, alpha_index, *, shared: bool, y_mean=None, voxel_batch=4096,
          n_targets=None, device="cpu", dtype=torch.float32, progress=None) -> np.ndarray:
    """Weights on all training rows, voxel ``v`` at ``alphas[alpha_index[v]]``.

    ``shared`` says that one alpha serves every voxel of the fit, and
    ``n_targets`` how many voxels the fit has when ``Y`` is one batch of it
    (default ``V``): with both, the order of the sums depends on the fit, not on
    the batch, so a fit split over workers computes what one process does.

    Returns the dual coefficients (n, V) for a :func:`dual_bases` refit basis, the weights of
    the z-scored features (p, V) for a :func:`primal_bases` one.
    """
    n, V = Y.shape
    alphas_t = torch.as_tensor(np.asarray(alphas, dtype=np.float64), device=device, dtype=dtype)
    d = 1.0 / (basis.eigenvalues[:, None] + alphas_t[None, :])  # (r, A)
    out = np.empty((basis.expand.shape[0], V), dtype=np.float64 if dtype == torch.float64 else np.float32)
    alpha_index = np.asarray(alpha_index)
    index = torch.as_tensor(alpha_index, device=device)
    (m, r), n_train = basis.expand.shape, basis.project.shape[1]
    # One alpha for all voxels: forming the (m, n_train) solution operator once
    # halves the work when there are more voxels than rows
    single = None
    n_targets = n_targets or V
    if shared and m * r * n_train + m * n_train * n_targets < r * (n_train + m) * n_targets:
        single = (basis.expand * d[:, alpha_index[0]]) @ basis.project
    for batch in _bar(_voxel_batches(V, voxel_batch), progress, desc="ridge refit"):
        Yb = _columns(Y, batch, device, dtype)
        if y_mean is not None:
            Yb = Yb - torch.as_tensor(y_mean[batch], device=device, dtype=dtype)
        w = single @ Yb if single is not None else basis.expand @ (d[:, index[batch]] * (basis.project @ Yb))
        out[:, batch] = w.cpu().numpy()
    return out


def pearson_r(y_true, y_pred) -> np.ndarray:
    """Column-wise Pearson r (V,) in float64; 0 where either column is constant."""
    a = np.asarray(y_true, dtype=np.float64)
    b = np.asarray(y_pred, dtype=np.float64)
    a = a - a.mean(0)
    b = b - b.mean(0)
    denom = np.sqrt((a * a).sum(0) * (b * b).sum(0))
    return np.divide((a * b).sum(0), denom, out=np.zeros(a.shape[1]), where=denom > 0)


def _check_2d(A, name: str):
    # Memory maps pass through untouched (no copy); anything else becomes an array
    if not isinstance(A, np.ndarray):
        A = np.asarray(A)
    if A.ndim != 2:
        raise ValueError(f"{name} must be 2-D, got shape {A.shape}")
    if not (np.issubdtype(A.dtype, np.number) or A.dtype == bool):
        raise ValueError(f"{name} must be numeric, got dtype {A.dtype}")
    return A


def _check_alphas(alphas) -> np.ndarray:
    a = default_alphas() if alphas is None else np.atleast_1d(np.asarray(alphas, dtype=np.float64))
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"alphas must be a non-empty 1-D sequence of finite values > 0, got {alphas!r}")
    return a


def _column_means(Y, batch: int = 8192) -> np.ndarray:
    """float64 column means of ``Y``, read in batches; raises on non-finite values."""
    out = np.empty(Y.shape[1])
    for cols in _voxel_batches(Y.shape[1], batch):
        block = np.asarray(Y[:, cols], dtype=np.float64)
        if not np.isfinite(block).all():
            raise ValueError("Y has non-finite values (remove those voxels before fitting)")
        out[cols] = block.mean(0)
    return out


class RidgeCV:
    """Multi-voxel ridge regression with alpha chosen by K-fold cross-validation.

    See the module docstring for the protocol (z-scoring, folds, scoring, alpha
    selection, primal/dual forms).

    Parameters
    ----------
    alphas : array-like of shape (A,), optional
        Grid of regularisation strengths (> 0); default :func:`default_alphas`.
    cv : int or iterable of (train, test) index arrays, default 5
        Number of contiguous folds (scikit-learn ``KFold`` order), or the folds.
    alpha_per_voxel : bool, default False
        Choose one alpha per voxel instead of one shared by all voxels.
    device : str, default "cpu"
        Torch device for all computations.
    solver : {"auto", "primal", "dual"}, default "auto"
        "auto" takes "primal" when ``p < n``, else "dual".
    chunk_size : int or None, default 8192
        Feature columns read and z-scored at a time (None: all at once).
    voxel_batch : int or None
        Voxels per batch of CV predictions, refit and prediction (None: about
        32 MiB of CV predictions, 4,096 voxels per refit, 8,192 per prediction).
        The matrix products of a batch depend on its width, so two fits agree to
        the last bit only with the same batches (a Dask fit gives its batch size).
    progress : bool or None
        Show tqdm progress bars (None: only on a terminal).

    Attributes
    ----------
    alpha_ : float, or ndarray of shape (V,) when ``alpha_per_voxel``
    cv_scores_ : ndarray of shape (V,)
        Mean over folds of the held-out Pearson r, at the chosen alpha.
    cv_scores_all_ : ndarray of shape (A, V)
        The same for every alpha of the grid.
    cv_components_ : list of int
        Per fold, how many components served all alphas (see :class:`AlphaComponents`).
    alphas_ : ndarray of shape (A,)
    mean_, scale_ : ndarray of shape (p,)
        Training feature statistics (z-scoring).
    intercept_ : ndarray of shape (V,)
    solver_ : {"primal", "dual"}
    coef_ : ndarray of shape (p, V)
        Primal form only: weights of the z-scored features.
    dual_coef_ : ndarray of shape (n, V)
        Dual form only; ``X_fit_`` keeps a reference to the training features.
    """

    def __init__(self, alphas=None, cv=5, alpha_per_voxel=False, device="cpu", *, solver="auto",
                 chunk_size=8192, voxel_batch=None, progress=None):
        self.alphas = alphas
        self.cv = cv
        self.alpha_per_voxel = alpha_per_voxel
        self.device = device
        self.solver = solver
        self.chunk_size = chunk_size
        self.voxel_batch = voxel_batch
        self.progress = progress

    def fit(self, X, Y) -> "RidgeCV":
        """Fit on training features ``X`` (n, p) and responses ``Y`` (n, V); arrays or memmaps."""
        X, Y = _check_2d(X, "X"), _check_2d(Y, "Y")
        n, p = X.shape
        if Y.shape[0] != n:
            raise ValueError(f"X and Y must have the same number of rows, got {n} and {Y.shape[0]}")
        solver = resolve_solver(self.solver, n, p)
        alphas = _check_alphas(self.alphas)
        splits = kfold_splits(n, self.cv)
        device, dtype = torch.device(self.device), compute_dtype(X.dtype)
        common = dict(device=device, dtype=dtype, progress=self.progress)

        y_mean = _column_means(Y)
        fb = fitted_bases(X, splits, solver, self.chunk_size, **common)
        cv = cv_scores(fb.folds, Y, alphas, y_mean=y_mean, voxel_batch=self.voxel_batch, **common)
        fb.folds.clear()  # the fold bases end with the CV: not held through the refit
        mean_scores = cv.scores.mean(0)
        choice = select_alphas(mean_scores, alphas, self.alpha_per_voxel)
        weights = refit(fb.full, Y, alphas, choice.index, shared=not self.alpha_per_voxel, y_mean=y_mean,
                        voxel_batch=self.voxel_batch or 4096, **common)

        self.alphas_ = alphas
        self.cv_splits_ = splits
        self.cv_scores_all_ = mean_scores
        self.cv_components_ = cv.components
        self.cv_scores_ = choice.cv_scores
        self.alpha_index_ = choice.index
        self.alpha_ = choice.alphas if self.alpha_per_voxel else float(choice.alphas[0])
        self.mean_, self.scale_ = fb.mean, fb.scale
        self.z_bound_ = float(np.sqrt(n))  # new data's z-scores are clipped here (module docstring)
        self.intercept_ = y_mean - fb.offset.cpu().double().numpy() @ weights
        self.solver_, self.n_features_in_, self.dtype_ = solver, p, dtype
        if solver == "dual":
            self.dual_coef_, self.X_fit_ = weights, X
        else:
            self.coef_ = weights
        return self

    def _check_fitted_input(self, X):
        if not hasattr(self, "solver_"):
            raise RuntimeError("this RidgeCV is not fitted yet; call fit(X, Y) first")
        X = _check_2d(X, "X")
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} features, the model was fitted with {self.n_features_in_}")
        return X

    def predict(self, X) -> np.ndarray:
        """Predicted responses (n_new, V) for features ``X`` (n_new, p), in the fit's precision."""
        pred = self._predict_without_intercept(X)
        return pred + self.intercept_.astype(pred.dtype)

    def _predict_without_intercept(self, X) -> np.ndarray:
        X = self._check_fitted_input(X)
        device, dtype = torch.device(self.device), self.dtype_
        if self.solver_ == "dual":
            left = cross_kernel(X, self.X_fit_, self.mean_, self.scale_, self.chunk_size, device=device,
                                dtype=dtype, progress=self.progress, bound=self.z_bound_)
            weights = self.dual_coef_
        else:
            left = zscore_features(X, self.chunk_size, self.mean_, self.scale_, device=device, dtype=dtype,
                                   bound=self.z_bound_).features
            weights = self.coef_
        if not torch.isfinite(left).all():
            raise ValueError("X has non-finite values")
        out = np.empty((X.shape[0], weights.shape[1]), dtype=weights.dtype)
        for batch in _voxel_batches(weights.shape[1], self.voxel_batch or 8192):
            out[:, batch] = (left @ _to_torch(weights[:, batch], device, dtype)).cpu().numpy()
        return out

    def score(self, X, Y) -> np.ndarray:
        """Pearson r (V,) between ``predict(X)`` and ``Y``."""
        Y = _check_2d(Y, "Y")
        if Y.shape[0] != np.shape(X)[0]:
            raise ValueError(f"X and Y must have the same number of rows, got {np.shape(X)[0]} and {Y.shape[0]}")
        # r ignores the intercept; in float32, adding it first would round away
        # the variation of strongly regularised predictions
        return pearson_r(Y, self._predict_without_intercept(X))

    def coef_for(self, voxels) -> np.ndarray:
        """Primal weights (p, len(voxels)) of the z-scored features for a few voxels.

        In the dual form this is ``Xz_train^T @ dual_coef_[:, voxels]``, computed
        ``chunk_size`` features at a time without forming ``Xz_train``.
        """
        if not hasattr(self, "solver_"):
            raise RuntimeError("this RidgeCV is not fitted yet; call fit(X, Y) first")
        voxels = np.atleast_1d(np.asarray(voxels))
        if self.solver_ == "primal":
            return self.coef_[:, voxels]
        device, dtype = torch.device(self.device), self.dtype_
        dual = _to_torch(self.dual_coef_[:, voxels], device, dtype)
        out = np.empty((self.n_features_in_, dual.shape[1]), dtype=self.dual_coef_.dtype)
        for cols in _column_chunks(self.n_features_in_, self.chunk_size):
            Z = _zscored_columns(self.X_fit_, cols, self.mean_, self.scale_, device=device, dtype=dtype)[0]
            out[cols] = (Z.T @ dual).cpu().numpy()
        return out
