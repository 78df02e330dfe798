"""Cross-validation scores of kernel ridge from the refit's eigendecomposition alone (no eigendecomposition per fold).

Every fold's model is ridge with an unpenalised intercept on the fold's
training rows of one kernel ``K`` (the features are z-scored once on all rows;
the fold's centring is the intercept). For any quadratic-penalty least squares,
the fit on the training rows ``T`` equals the fit on all ``n`` rows with the
responses of the other rows ``O`` replaced by the fit's own predictions there
(An, Liu & Venkatesh 2007, "Fast cross-validation algorithms for least squares
support vector machine and kernel ridge regression", Pattern Recognition
40(8)). With ``H`` the hat matrix of the fit on all rows, the residuals on
``O`` are then ``r_O = (I - H)_OO^{-1} ((I - H) y)_O``: exact, not an
approximation.

With the intercept: ``J = I - 11^T / n`` and ``J K J = U diag(s) U^T`` (the
refit's eigendecomposition). With ``Uc = J U`` (columns centred over the rows,
which removes the intercept direction exactly, also when several eigenvalues
are null), ``D = diag(alpha / (s + alpha))`` and ``G = diag(s / (s + alpha)) =
I - D``::

    I - H = Uc D Uc^T,    M = (I - H)_OO = Q D Q^T    (Q = Uc_O, the rows O of Uc).

The fold's fit ignores a constant added to its targets, so take ``y' = y -
mean(y_T)``; with ``z_T = Uc_T^T y'_T = Uc^T y - Q^T y'_O``, the held-out
predictions are (both exact; ``Q z_T = 0``)::

    p_O = -M^{-1} Q D z_T  =  M^{-1} Q G z_T.

The first form multiplies by ``D``, small where ``alpha`` is small; the second
by ``G``, small where ``alpha`` is large. Each alpha takes the form whose factor
is smaller (weighted by how much each eigendirection reaches ``O``), so the
predictions keep their relative precision at both ends of the grid (``p = y -
r`` would lose it where ``alpha`` shrinks them towards 0, and r is blind to
their scale). ``M`` (SPD: ``Q`` has full row rank as long as some row
trains) is formed and Cholesky factored in float64, per alpha and fold, once
for all voxel batches. Then either the operators ``M^{-1} Q W`` (``n_O x n``)
are formed in float64 and kept in the compute dtype, and a voxel batch costs
one product per fold, ``(A n_O x n) @ z_T``; or ``M^{-1}`` is kept (float64)
and a batch costs ``Q (W z_T)`` in the compute dtype and ``M^{-1} h`` in
float64 per alpha (forming the operators costs as much as ``n`` voxels'
solves: the default forms them when the fit has more voxels than rows).
When what is kept exceeds :data:`CACHE_BYTES`, it is built in groups of
alphas and folds and ``Uc^T y`` is recomputed per group (more products,
bounded memory).

Cost, against the per-fold path (:func:`encoding.ridge.dual_bases` per fold
and :func:`encoding.ridge.cv_scores`): no fold eigendecomposition (each
``~5 x`` a float64 GEMM of its size on the machine measured); per alpha and
fold, ``n_O^2 n`` to form ``M`` and as much for the operator (``2 A n^3 / F``
in float64 for ``F`` folds, half without operators); per voxel ``(A + 2)
n^2`` (the per-fold path's alpha components need ``~0.8 K n^2``, ``K`` ~ 10):
faster for many rows and not too many voxels (bench/bench_cv_identity.py; the ``"auto"`` rule is
:func:`encoding.ridge.bases.resolve_cv_path`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from .bases import SpectralBasis, centre, identity_split_problem, map_side_by_side
from .kernels import column_view, to_torch
from .scores import CVScores, check_scoring, score_from_sums, voxel_batches

#: Bytes kept per group of alphas and folds: the operators (compute dtype) or the inverses ``M^{-1}`` (float64).
CACHE_BYTES = 2**31


@dataclass
class HeldOutRows:
    """A split as the identity path needs it.

    Attributes
    ----------
    out : ndarray of int
        The rows outside the training rows (sorted): the held-out rows and any row the split leaves out.
    test_at : ndarray of int or None
        Positions of the split's test rows in ``out`` (None: the test rows are ``out``, in order).
    test : ndarray of int
    n_train : int
    """

    out: np.ndarray
    test_at: np.ndarray | None
    test: np.ndarray
    n_train: int


def held_out_rows(splits, n: int) -> list[HeldOutRows]:
    """The :class:`HeldOutRows` of each ``(train, test)`` split; raises where the identity does not apply."""
    problem = identity_split_problem(splits, n)
    if problem:
        raise ValueError(problem)
    found = []
    for train, test in splits:
        out = np.setdiff1d(np.arange(n), train)
        test = np.asarray(test, dtype=np.int64)
        same = len(test) == len(out) and np.array_equal(test, out)
        found.append(HeldOutRows(out, None if same else np.searchsorted(out, test), test, len(train)))
    return found


def held_out_solves(Uc: torch.Tensor, s: torch.Tensor, out: np.ndarray, alphas: np.ndarray):
    """``M^{-1}`` (A, n_O, n_O) and ``W`` (A, r) of each alpha for the rows ``out`` (module docstring), float64.

    ``Uc`` (n, r) and ``s`` (r,) are float64. ``W`` is ``G`` or ``-D``,
    whichever has the smaller square sum weighted by ``|Q e_j|^2``. ``M^{-1}``
    comes from its Cholesky factor (``cholesky_inverse``: one product then
    applies it, half the time of two triangular solves; float64 scores within
    ~1e-13 of the per-fold path's, measured). On CPU the alphas run side by side
    (:func:`encoding.ridge.bases.map_side_by_side`: LAPACK's threaded
    Cholesky of a 252 x 252 ``M`` took 18 ms on a busy 2-core machine, 0.5 ms
    on one thread).
    """
    Q = Uc[torch.as_tensor(out, device=Uc.device)]
    reach = torch.linalg.vecdot(Q, Q, dim=0)
    alphas = np.asarray(alphas, dtype=np.float64)
    inverses = torch.empty(len(alphas), len(out), len(out), device=Uc.device, dtype=torch.float64)
    weights = torch.empty(len(alphas), Uc.shape[1], device=Uc.device, dtype=torch.float64)

    def solve(a: int) -> None:
        D = alphas[a] / (s + alphas[a])
        G = s / (s + alphas[a])
        M = (Q * D) @ Q.T
        weights[a] = G if (reach * G * G).sum() < (reach * D * D).sum() else -D
        L, info = torch.linalg.cholesky_ex(M)
        # M is SPD in exact arithmetic; where rounding breaks its Cholesky factor, a pivoted LU inverse
        inverses[a] = torch.cholesky_inverse(L) if int(info) == 0 else torch.linalg.inv(M)

    map_side_by_side(solve, list(range(len(alphas))), Uc.device)
    return inverses, weights


def held_out_operators(Uc: torch.Tensor, s: torch.Tensor, out: np.ndarray, alphas: np.ndarray,
                       dtype) -> torch.Tensor:
    """``M^{-1} Q W`` (A, n_O, r) of each alpha (:func:`held_out_solves`), computed in float64, in ``dtype``."""
    inverses, weights = held_out_solves(Uc, s, out, alphas)
    Q = Uc[torch.as_tensor(out, device=Uc.device)]
    ops = torch.empty(len(weights), len(out), Uc.shape[1], device=Uc.device, dtype=dtype)

    def operator(a: int) -> None:
        ops[a] = inverses[a] @ (Q * weights[a])

    map_side_by_side(operator, list(range(len(weights))), Uc.device)
    return ops


def operator_groups(sizes: list[int], n_alphas: int, budget: int) -> list[list[tuple[int, np.ndarray]]]:
    """``(fold, alpha indices)`` pairs packed into groups of at most ``budget`` bytes, ``sizes[k]`` bytes per
    alpha of fold ``k`` (at least one alpha per group)."""
    groups, current, size = [], [], 0
    for k, per_alpha in enumerate(sizes):
        start = 0
        while start < n_alphas:
            room = (budget - size) // per_alpha
            if room < 1 and current:
                groups.append(current)
                current, size = [], 0
                continue
            take = int(min(n_alphas - start, max(1, room)))
            current.append((k, np.arange(start, start + take)))
            size += take * per_alpha
            start += take
    if current:
        groups.append(current)
    return groups


def identity_cv_scores(full_basis: SpectralBasis, splits, Y, alphas, *, y_mean=None, voxel_batch=None, device="cpu",
                       dtype=torch.float32, progress=None, scoring: str = "r", sums: bool = False,
                       operators: bool | None = None, cache_bytes: int | None = None) -> CVScores:
    """The :func:`encoding.ridge.cv_scores` of the per-fold dual bases, from the refit's basis alone (exact).

    Held-out Pearson r or R^2 of each split, alpha and voxel, from the sums
    ``p.y``, ``p.p`` and ``y.y`` over the split's test rows, both centred over
    them, as :func:`encoding.ridge.cv_scores` forms them (module docstring for
    the method; An, Liu & Venkatesh 2007).

    Two ways to apply ``M^{-1}`` (the same scores to rounding): with
    ``operators``, each alpha's ``M^{-1} Q W`` (n_O x n) is formed once in
    float64 and kept in ``dtype``, and a voxel batch costs one product per
    fold; without, ``M^{-1}`` (float64) is kept and a voxel batch pays
    ``Q (W z_T)`` in ``dtype`` and ``M^{-1} h`` in float64 per alpha. Forming
    the operators costs as much as ``n`` voxels' solves: the default takes
    them when the fit has more voxels than rows.

    Parameters
    ----------
    full_basis : SpectralBasis
        The refit's dual basis (split ``(None, None)`` of :func:`encoding.ridge.dual_bases`), best in float64:
        ``M`` and the operators are computed in float64 from it.
    splits : list of (train, test) index arrays
        Any splits whose training rows are distinct and whose test rows lie outside them
        (:func:`encoding.ridge.bases.identity_split_problem`); rows in neither are allowed.
    Y : ndarray or memmap of shape (n, V)
    alphas : array of shape (A,)
    y_mean, voxel_batch, device, dtype, progress, scoring, sums
        As :func:`encoding.ridge.cv_scores` (``voxel_batch`` default: about 32 MiB per product).
    operators : bool, optional
        Form the operators (default: when ``V > n``).
    cache_bytes : int, optional
        Memory for what is kept per alpha and fold (default :data:`CACHE_BYTES`); when all of it
        exceeds this, it is built in groups and ``Uc^T Y`` is recomputed per group.

    Returns
    -------
    CVScores
        ``components`` is, per split, the number of held-out solves per voxel: one per alpha (A).
    """
    n, V = Y.shape
    A = len(alphas)
    check_scoring(scoring)
    folds = held_out_rows(splits, n)
    operators = V > n if operators is None else operators
    np_dtype = np.float64 if dtype == torch.float64 else np.float32
    y_mean = np.zeros(V, dtype=np_dtype) if y_mean is None else np.asarray(y_mean).astype(np_dtype)
    s = full_basis.eigenvalues.to(device=device, dtype=torch.float64)
    Uc64 = centre(full_basis.expand.to(device=device, dtype=torch.float64), 0)
    Uct = Uc64.T.to(dtype).contiguous()  # z = Uc^T y
    r = Uct.shape[0]
    scores = np.zeros((len(folds), A, V))
    cross_sums, pp_sums = (np.zeros((len(folds), A, V)), np.zeros((len(folds), A, V))) if sums else (None, None)
    itemsize = torch.empty((), dtype=dtype).element_size()
    sizes = [len(f.out) * (r * itemsize if operators else len(f.out) * 8 + r * itemsize) for f in folds]
    groups = operator_groups(sizes, A, cache_bytes or CACHE_BYTES)
    # about 32 MiB of float32 per product: the held-out predictions (operators), W z_T (solves)
    batch_size = voxel_batch or max(64, 2**23 // (A * (max(len(f.out) for f in folds) if operators else r)))
    alphas = np.asarray(alphas, dtype=np.float64)
    index = [(torch.as_tensor(f.out, device=device), torch.as_tensor(f.test, device=device),
              None if f.test_at is None else torch.as_tensor(f.test_at, device=device)) for f in folds]
    Q = [Uct.T[out] for out, _, _ in index]  # (n_O, r) each: z_T = z - Q^T y'_O
    bar = tqdm(total=V * len(groups), disable=None if progress is None else not progress, leave=False,
               desc="ridge CV (identity)", unit="voxel")
    for group in groups:
        if operators:
            kept = {(k, int(a[0])): held_out_operators(Uc64, s, folds[k].out, alphas[a], dtype).reshape(-1, r)
                    for k, a in group}
        else:
            kept = {}
            for k, a in group:
                inverses, weights = held_out_solves(Uc64, s, folds[k].out, alphas[a])
                kept[k, int(a[0])] = inverses, weights.T.to(dtype).contiguous()  # (r, alphas)
        for batch in voxel_batches(V, batch_size):
            Yb = column_view(Y, batch, device, dtype) - to_torch(y_mean[batch], device, dtype)
            z, total = Uct @ Yb, Yb.sum(0)
            for k, a in group:
                out, test, test_at = index[k]
                y_out = Yb[out]
                y_out = y_out - (total - y_out.sum(0)) / folds[k].n_train  # y' = y - mean(y_T)
                z_T = z - Q[k].T @ y_out
                if operators:
                    P = (kept[k, int(a[0])] @ z_T).view(len(a), len(out), -1)  # (alphas, n_O, batch)
                    y_te = centre(Yb[test], 0)
                else:
                    inverses, weights = kept[k, int(a[0])]
                    # every alpha's Q (W z_T) in one product: (n_O, r) @ (r, alphas x batch)
                    h = (Q[k] @ (weights[:, :, None] * z_T[:, None, :]).reshape(r, -1)).view(len(out), len(a), -1)
                    P = torch.bmm(inverses, h.transpose(0, 1).double())
                    y_te = centre(Yb[test].double(), 0)
                P = centre(P if test_at is None else P[:, test_at], 1)
                cross = torch.linalg.vecdot(P, y_te[None], dim=1).T  # (batch, alphas), as cv_scores lays them
                pp = torch.linalg.vecdot(P, P, dim=1).T
                yy = torch.linalg.vecdot(y_te, y_te, dim=0)
                pp, cross, yy = (t.cpu().numpy().astype(np.float64) for t in (pp, cross, yy))
                scores[k, a[0] : a[-1] + 1, batch] = score_from_sums(cross, pp, yy, scoring).T
                if sums:
                    cross_sums[k, a[0] : a[-1] + 1, batch], pp_sums[k, a[0] : a[-1] + 1, batch] = cross.T, pp.T
            bar.update(Yb.shape[1])
        del kept
    bar.close()
    return CVScores(scores, [A] * len(folds), cross_sums, pp_sums)
