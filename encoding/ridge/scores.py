"""Cross-validation scores of every alpha, the alpha choice, and the refit on all training rows."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from .bases import SpectralBasis, centre
from .kernels import progress_bar, column_view, to_torch


def default_alphas() -> np.ndarray:
    """The default alpha grid for z-scored features, ``np.logspace(0, 9, 20)``."""
    return np.logspace(0, 9, 20)


#: CV scores that choose the penalties: Pearson r (the seed's rule; blind to the predictions' scale) or R^2
#: (squared loss, himalaya's default; charges a prediction's excess spread).
SCORINGS = ("r", "r2")


def check_scoring(scoring) -> str:
    if scoring not in SCORINGS:
        raise ValueError(f"scoring must be one of {SCORINGS}, got {scoring!r}")
    return scoring


def tie_tolerance(dtype) -> float:
    """Scores closer than this are ties: the epsilon of the compute dtype (differences of rounding, not of data)."""
    return float(torch.finfo(dtype).eps)


def most_regularised(scores: np.ndarray, dof: np.ndarray, tol: float) -> np.ndarray:
    """Per column of ``scores`` (M, V), the row with the fewest degrees of freedom ``dof`` (M,) or (M, V) among
    the rows within ``tol`` of the column's best score (the tie rule of :func:`select_alphas` and the banded
    search). Ties of ``dof`` go to the first row."""
    dof = np.broadcast_to(np.asarray(dof, dtype=np.float64).reshape(len(scores), -1), scores.shape)
    tied = scores >= scores.max(0, keepdims=True) - tol
    return np.where(tied, dof, np.inf).argmin(0)



def voxel_batches(V: int, batch: int) -> list[slice]:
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
        Combination of the components giving each alpha's predictions divided by ``scale``.
    scale : ndarray of shape (A,), float64
        The norms the rows were normalised by: alpha ``a``'s predictions are
        ``scale[a]`` times those of ``coef[a]`` (R^2 needs them; r does not).
    right_t, left_t : Tensor or None, Tensor of shape (., K m)
        The components' predictions, voxels first, are ``(Y^T @ right_t) @
        left_t`` when ``right_t`` is given, else ``Y^T @ left_t``.
    """

    coef: torch.Tensor
    right_t: torch.Tensor | None
    left_t: torch.Tensor
    scale: np.ndarray | None = None


def keeps_factored(Km: int, r: int, n_train: int, n_targets: int) -> bool:
    """Whether a fold's ``Km`` component rows of rank ``r`` are cheaper kept factored (``Y^T project^T``, then
    ``left``: ``r (Km + n_train)`` per voxel) than multiplied out once (``Km n_train`` per voxel, plus ``Km r
    n_train`` once) for ``n_targets`` voxels."""
    return r * (Km + n_train) * n_targets < Km * n_train * (n_targets + r)


@dataclass
class _Profiles:
    """The small half of :class:`AlphaComponents` (the SVD of the alpha profiles): built for every fold first."""

    coef: torch.Tensor  # (A, K)
    profiles: torch.Tensor  # (K, r)
    scale: np.ndarray  # (A,)


def _alpha_profiles(basis: SpectralBasis, alphas, rtol: float | None = None) -> _Profiles:
    dtype = basis.expand.dtype
    rtol = math.sqrt(basis.project.shape[1]) * torch.finfo(dtype).eps if rtol is None else rtol
    s = basis.eigenvalues.double()
    alphas = torch.as_tensor(np.asarray(alphas, dtype=np.float64), device=s.device)
    weight = basis.expand.double().norm(dim=0)  # (r,)
    D = weight[None, :] / (s[None, :] + alphas[:, None])
    norms = D.norm(dim=1, keepdim=True).clamp_min(torch.finfo(torch.float64).tiny)
    D = D / norms
    scale = norms[:, 0].cpu().numpy()
    # SVD of the tall transpose: LAPACK took 50x longer on the wide (A x r) matrix
    W, sigma, Zt = torch.linalg.svd(D.T, full_matrices=False)
    U, Vt = Zt.T, W.T
    K = max(1, int((sigma > rtol * sigma[0]).sum()))
    reached = weight > 0
    # Unweighting: directions that do not reach the held-out rows get profile 0
    profiles = torch.where(reached, Vt[:K] / torch.where(reached, weight, 1.0), 0.0).to(dtype)
    return _Profiles((U[:, :K] * sigma[:K]).to(dtype), profiles, scale)


def _components(basis: SpectralBasis, prof: _Profiles, n_targets: int) -> AlphaComponents:
    left = (basis.expand[None, :, :] * prof.profiles[:, None, :]).reshape(-1, basis.expand.shape[1])
    (Km, r), n_train = left.shape, basis.project.shape[1]
    if keeps_factored(Km, r, n_train, n_targets):
        return AlphaComponents(prof.coef, basis.project.T.contiguous(), left.T.contiguous(), prof.scale)
    # Predictions ignore a constant added to the targets in exact arithmetic;
    # centring the rows keeps it so after rounding
    return AlphaComponents(prof.coef, None, centre(left @ basis.project, 1).T.contiguous(), prof.scale)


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
    return _components(basis, _alpha_profiles(basis, alphas, rtol), n_targets)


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


def score_from_sums(cross: np.ndarray, pp: np.ndarray, yy: np.ndarray, scoring: str) -> np.ndarray:
    """Pearson r or R^2 (V, A) from the held-out sums ``p.y``, ``p.p`` (V, A) and ``y.y`` (V,) of centred
    predictions ``p`` and responses ``y`` (:func:`cv_scores`); 0 where a denominator is 0."""
    if scoring == "r2":
        yy = np.broadcast_to(yy[:, None], pp.shape)
        return np.divide(2 * cross - pp, yy, out=np.zeros_like(pp), where=yy > 0)
    denom = np.sqrt(pp * yy[:, None])
    return np.divide(cross, denom, out=np.zeros_like(denom), where=denom > 0)


@dataclass
class CVScores:
    """Held-out score (Pearson r or R^2) of every fold, alpha and voxel.

    Attributes
    ----------
    scores : ndarray of shape (n_folds, A, V), float64
    components : list of int
        Per fold, the number K of :class:`AlphaComponents` computed (the identity path,
        :func:`encoding.ridge.cv_identity.identity_cv_scores`: one operator per alpha, A).
    cross, pp : ndarray of shape (n_folds, A, V), float64, or None
        With ``sums=True``: each fold's held-out sums ``p.y`` and ``p.p``
        (fold-centred, predictions at their own scale); ``cross / pp`` is the
        slope of the held-out responses on the held-out predictions.
    """

    scores: np.ndarray
    components: list[int]
    cross: np.ndarray | None = None
    pp: np.ndarray | None = None


def cv_scores(bases: Sequence[SpectralBasis], Y, alphas, *, y_mean=None, voxel_batch=None, n_targets=None,
              device="cpu", dtype=torch.float32, progress=None, scoring: str = "r", sums: bool = False) -> CVScores:
    """Pearson r or R^2 on each fold's held-out rows, for every alpha and voxel (and, with ``sums``, the sums
    ``p.y`` and ``p.p`` they come from).

    Both from the same three sums over the fold's held-out rows, responses
    ``y`` and predictions ``p`` centred over those rows: ``r = p.y /
    sqrt(p.p y.y)`` and ``R^2 = 1 - |y - p|^2 / y.y = (2 p.y - p.p) / y.y``,
    the R^2 of the mean-corrected prediction, as :func:`encoding.partition.r2`
    scores the test set (the intercept belongs to no alpha). Either is 0 for
    a voxel whose held-out responses are constant.

    Parameters
    ----------
    bases : sequence of SpectralBasis
        One per fold (from :func:`dual_bases` or :func:`primal_bases`).
    Y : ndarray or memmap of shape (n, V)
        Training targets; read ``voxel_batch`` columns at a time.
    alphas : array of shape (A,)
    scoring : {"r", "r2"}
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
    check_scoring(scoring)
    np_dtype = np.float64 if dtype == torch.float64 else np.float32
    y_mean = np.zeros(V, dtype=np_dtype) if y_mean is None else np.asarray(y_mean).astype(np_dtype)
    scores = np.zeros((len(bases), A, V))
    cross_sums, pp_sums = (np.zeros((len(bases), A, V)), np.zeros((len(bases), A, V))) if sums else (None, None)
    # The components (K m x n per fold, the largest arrays of the CV) are built one fold at a time; their
    # count, which sets the voxel batch, comes first from every fold's small SVD
    profiles = [_alpha_profiles(basis, alphas) for basis in bases]
    # one batch of component predictions (batch x K m) near 32 MiB
    batch_size = voxel_batch or max(64, 2**23 // max(p.coef.shape[1] * b.expand.shape[0]
                                                      for p, b in zip(profiles, bases)))
    bar = tqdm(total=V * len(bases), disable=None if progress is None else not progress, leave=False,
               desc="ridge CV", unit="voxel")
    for f, (basis, prof) in enumerate(zip(bases, profiles)):
        comp = _components(basis, prof, n_targets or V)
        # pp[a] = sum_kl c_ak c_al gram_kl: one product with the (K K, A) outer products
        pairs = (comp.coef[:, :, None] * comp.coef[:, None, :]).reshape(A, -1).T.contiguous()
        train, test = _runs(basis.train), _runs(basis.test)
        K = comp.coef.shape[1]
        first = comp.left_t if comp.right_t is None else comp.right_t
        for batch in voxel_batches(V, batch_size):
            # voxels first (batch, n): the fold reads its rows as contiguous columns
            Y_t = (column_view(Y, batch, device, dtype) - to_torch(y_mean[batch], device, dtype)).T.contiguous()
            G = _rows_times(Y_t, train, first)
            if comp.right_t is not None:
                G = G @ comp.left_t
            G = G.view(G.shape[0], K, -1)  # (batch, K, m): the components' held-out predictions
            Y_te_t = centre(_gather_columns(Y_t, test), 1)
            # per voxel, over the held-out rows: pred_a . pred_a = c_a^T (G G^T) c_a, pred_a . y = c_a^T (G y)
            pp = torch.bmm(G, G.transpose(1, 2)).reshape(G.shape[0], -1) @ pairs
            cross = torch.bmm(G, Y_te_t[:, :, None])[:, :, 0] @ comp.coef.T
            yy = torch.linalg.vecdot(Y_te_t, Y_te_t, dim=-1)
            pp, cross, yy = (t.cpu().numpy().astype(np.float64) for t in (pp, cross, yy))
            # the predictions' scale back: pred_a = scale_a (coef_a . components)
            pp, cross = pp.clip(0) * comp.scale**2, cross * comp.scale
            scores[f, :, batch] = score_from_sums(cross, pp, yy, scoring).T
            if sums:
                cross_sums[f, :, batch], pp_sums[f, :, batch] = cross.T, pp.T
            bar.update(Y_t.shape[0])
        del comp, first, pairs
    components = [p.coef.shape[1] for p in profiles]
    bar.close()
    return CVScores(scores, components, cross_sums, pp_sums)


@dataclass
class AlphaChoice:
    """The chosen alpha(s) and their CV scores.

    Attributes
    ----------
    index : ndarray of int, shape (V,)
        Index into the alpha grid, per voxel (all equal when shared).
    alphas : ndarray of shape (V,)
    cv_scores : ndarray of shape (V,)
        Mean CV score at each voxel's alpha.
    """

    index: np.ndarray
    alphas: np.ndarray
    cv_scores: np.ndarray


def select_alphas(mean_scores: np.ndarray, alphas, per_voxel: bool, tol: float = 0.0) -> AlphaChoice:
    """Choose from the (A, V) fold-mean CV scores: per voxel, or shared (best voxel mean).

    Tie rule: of the alphas whose score is within ``tol`` of the best, the
    largest (the most regularised: fewest effective degrees of freedom).
    """
    A, V = mean_scores.shape
    alphas = np.asarray(alphas, dtype=np.float64)
    if per_voxel:
        index = most_regularised(mean_scores, -alphas, tol)
    else:
        index = np.full(V, most_regularised(mean_scores.mean(1)[:, None], -alphas, tol)[0])
    return AlphaChoice(index, alphas[index], mean_scores[index, np.arange(V)])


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
    for batch in progress_bar(voxel_batches(V, voxel_batch), progress, desc="ridge refit"):
        Yb = column_view(Y, batch, device, dtype)
        if y_mean is not None:
            Yb = Yb - torch.as_tensor(y_mean[batch], device=device, dtype=dtype)
        w = single @ Yb if single is not None else basis.expand @ (d[:, index[batch]] * (basis.project @ Yb))
        out[:, batch] = w.cpu().numpy()
    return out

