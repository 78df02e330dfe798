"""What a ridge fit will cost before it runs: this machine's rates, measured, times the fit's operation counts.

:func:`measure_machine` times the three kinds of work a :class:`~encoding.ridge.RidgeCV` fit is made of, on this
machine, with the package's own code paths: the float32 matrix product (kernels, CV scores, refit), the z-scoring of
float16 feature columns, and the float64 eigendecompositions, two side by side as
:func:`~encoding.ridge.bases.map_side_by_side` runs them, at two sizes (their time grows faster than ``N^3`` once
a matrix leaves the cache, so the exponent is measured, not assumed). :func:`space_cost` multiplies those rates by
the operation counts of one space's fit, phase by phase, and adds the memory each phase holds.

The counts follow the code (:mod:`.kernels`, :mod:`.bases`, :mod:`.scores`); what they leave out is small at the
sizes where an estimate matters (per-alpha selection, the scores' reductions) and what the measurement in
``bench/bench_estimate.py`` checks: predicted against measured time and peak memory of real fits.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .bases import centred_block, eigh_psd, map_side_by_side, resolve_cv_path, resolve_solver
from .kernels import gram_blocks, zscored_columns
from .scores import keeps_factored

#: Alpha components per fold in :func:`encoding.ridge.scores.cv_scores` (measured 7-11 in float32 on the
#: suite's and bench_scale's kernels; the upper end is taken).
TYPICAL_COMPONENTS = 11
#: Bytes of one float32 / float64 value.
F32, F64 = 4, 8


@dataclass(frozen=True)
class Machine:
    """This machine's measured rates.

    Attributes
    ----------
    gemm_flops, gemm64_flops : float
        float32 and float64 matrix products, FLOP/s (``2 m n k`` per product).
    zscore_values : float
        float16 feature values z-scored into float32 per second.
    gather_values : float
        float64 kernel values gathered into a fold's centred block per second.
    eigh_seconds, eigh_exponent : float
        Float64 eigendecompositions of ``N x N`` matrices, two at a time side by side, take
        ``eigh_seconds * (N / 1000) ** eigh_exponent`` of wall time each (half of a pair's).
    threads : int
    seconds : float
        How long the measurement took.
    """

    gemm_flops: float
    gemm64_flops: float
    zscore_values: float
    gather_values: float
    eigh_seconds: float
    eigh_exponent: float
    threads: int
    seconds: float

    def eigh(self, N: int) -> float:
        return self.eigh_seconds * (N / 1000) ** self.eigh_exponent

    def to_dict(self) -> dict:
        return asdict(self)


def _best_of(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def measure_machine(device="cpu", sizes=(1000, 2000), repeats: int = 2, seed: int = 0) -> Machine:
    """Time this machine's matrix product, z-scoring and eigendecompositions (a few seconds on 2 cores)."""
    start = time.perf_counter()
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(2048, 4096, generator=g).to(device)
    B = torch.randn(4096, 2048, generator=g).to(device)
    gemm = 2 * 2048 * 4096 * 2048 / _best_of(lambda: A @ B, repeats + 1)
    A, B = A.double(), B.double()
    gemm64 = 2 * 2048 * 4096 * 2048 / _best_of(lambda: A @ B, repeats + 1)
    X = np.random.default_rng(seed).standard_normal((1024, 8192)).astype(np.float16)
    zscore = X.size / _best_of(lambda: zscored_columns(X, slice(0, X.shape[1]), device=device), repeats + 1)
    K = torch.randn(sizes[1], sizes[1], generator=g, dtype=torch.float64).to(device)
    rows = torch.arange(sizes[1] * 4 // 5, device=device)
    gather = len(rows) ** 2 / _best_of(lambda: centred_block(K, rows, rows), repeats + 1)
    times = []
    for N in sizes:
        M = torch.randn(N, N + 16, generator=g, dtype=torch.float64)
        M = (M @ M.T).to(device)
        # two side by side, as the folds' eigendecompositions run: the wall time of the pair, per matrix
        times.append(_best_of(lambda: map_side_by_side(eigh_psd, [M, M], M.device), repeats) / 2)
    exponent = math.log(times[1] / times[0]) / math.log(sizes[1] / sizes[0])
    exponent = min(max(exponent, 2.5), 3.6)  # a timing disturbed by another job must not extrapolate wildly
    eigh_1000 = times[1] * (1000 / sizes[1]) ** exponent
    return Machine(gemm, gemm64, zscore, gather, eigh_1000, exponent, torch.get_num_threads(), time.perf_counter() - start)


def _components_flops(Km: int, r: int, n_train: int, V: int) -> float:
    """One fold's CV products in :func:`encoding.ridge.scores.cv_scores`: ``Km`` component rows of rank ``r``
    against ``V`` voxels, kept factored or multiplied out, whichever its rule picks."""
    if keeps_factored(Km, r, n_train, V):
        return 2.0 * V * r * (n_train + Km)
    return 2.0 * Km * r * n_train + 2.0 * V * n_train * Km


@dataclass(frozen=True)
class SpaceCost:
    """One space's predicted fit: seconds per phase and the memory it holds at its peak (bytes, beyond the
    process's own and the responses)."""

    solver: str
    cv_path: str
    seconds: dict[str, float]
    peak_bytes: int
    store_bytes: int  # the space's feature file, read through a memory map (file pages count as resident)

    @property
    def total_seconds(self) -> float:
        return float(sum(self.seconds.values()))


def space_cost(n: int, n_test: int, p: int, n_voxels: int, machine: Machine, *, folds: int = 5,
               itemsize: int = 2, chunk_size: int = 8192, solver: str = "auto", cv_path: str = "auto",
               n_alphas: int = 20, components: int = TYPICAL_COMPONENTS) -> SpaceCost:
    """Predicted time and memory of :class:`~encoding.ridge.RidgeCV` on one space: ``n`` training rows,
    ``n_test`` test rows, ``p`` features (stored with ``itemsize`` bytes), ``n_voxels`` targets, ``folds``-fold CV
    (``solver`` and ``cv_path`` resolved as the fit resolves them)."""
    solver = resolve_solver(solver, n, p)
    cv_path = resolve_cv_path(cv_path, solver, n, n_voxels)
    V, K, m = n_voxels, components, n_test
    n_fold = n - n // folds  # training rows of a fold
    m_fold = n // folds  # its held-out rows
    gemm, gemm64, zs = machine.gemm_flops, machine.gemm64_flops, machine.zscore_values
    chunk = min(p, chunk_size)
    chunk_bytes = 3 * n * chunk * F32  # the column block, its z-scores and their float32 view
    if solver == "dual":
        r = n_fold
        seconds = {
            # z-scores of the training rows, then of both sides again for the test cross kernel; Gram's upper
            # block triangle (n^2 p (1 + 1/blocks)) and the cross kernel (2 m n p)
            "kernel": (2 * n + m) * p / zs + (n * n * p * (1 + 1 / len(gram_blocks(n))) + 2 * m * n * p) / gemm,
            # the folds' and the refit's, side by side; each fold's centred blocks gathered, its held-out kernel
            # times U (float64)
            "eigendecompositions": folds * machine.eigh(n_fold) + machine.eigh(n)
            + (folds * (n_fold + m_fold) * n_fold + n * n) / machine.gather_values
            + folds * 2 * m_fold * n_fold * n_fold / gemm64,
            # components x held-out rows against the fold's eigenvectors, then every voxel batch against them
            "cv_scores": folds * _components_flops(K * m_fold, r, n_fold, V) / gemm,
            # dual coefficients U diag U^T Y, the test predictions
            "refit_and_test": (4 * n * n * V + 2 * m * n * V) / gemm,
        }
        eigh_work = 2 * 4 * n_fold * n_fold * F64  # two at once: the block, U and LAPACK's 2 N^2 workspace
        bases = (folds * (n_fold * n_fold + m_fold * n_fold) + 2 * n * n) * F32
        if cv_path == "identity":  # the refit's eigendecomposition only (encoding.ridge.cv_identity's costs)
            A = n_alphas
            seconds["eigendecompositions"] = machine.eigh(n)
            seconds["cv_scores"] = (A * folds * 4 * m_fold * m_fold * n / gemm64
                                    + 2 * (A + 2) * n * n * V / gemm)
            eigh_work = 4 * n * n * F64
            bases = 2 * n * n * (F32 + F64) + A * folds * m_fold * m_fold * F64
        # the kernel (float32) and the bases stay; on top, by phase: the column chunks, the float64 kernel and
        # two eigendecompositions, one fold's alpha components (left, its product, their copies)
        component_bytes = 0 if cv_path == "identity" else 3 * K * m_fold * n_fold * F32
        peak = n * n * F32 + bases + max(chunk_bytes, n * n * F64 + eigh_work, component_bytes) + 2 ** 25
    else:
        r = p
        seconds = {
            "kernel": (n + m) * p / zs,  # z-scored features, whole (training and test rows)
            "eigendecompositions": (folds + 1) * machine.eigh(p)
            + (folds + 1) * (2 * n_fold * p * p + 2 * n_fold * p * p) / gemm64,  # X^T X and X W per fold
            "cv_scores": folds * _components_flops(K * m_fold, r, n_fold, V) / gemm,
            "refit_and_test": (2 * n * p * V + 2 * p * p * V + 2 * m * p * V) / gemm,
        }
        eigh_work = 2 * 4 * p * p * F64
        bases = (folds + 1) * (p * n_fold + p * m_fold + p) * F32 + p * p * F32
        component_bytes = 3 * K * m_fold * p * F32
        peak = (n + m) * p * F32 + bases + max(n * p * F64 + eigh_work, component_bytes) + 2 ** 25
    return SpaceCost(solver, cv_path, seconds, int(peak), int((n + m) * p * itemsize))
