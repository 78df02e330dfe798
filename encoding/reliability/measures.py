"""How well a voxel's responses repeat: SNR, p_SNR and the noise ceiling.

All functions take ``responses`` of shape (R, N, V): R presentations
(repeats) of N images for V voxels, as the study directory stores them
(``responses_train.npy``/``responses_test.npy``, float32, possibly a memory
map). Voxels are independent, so every function walks over blocks of voxels
and converts only one block at a time to float64: a study with 100,000+
voxels never needs a float64 copy of the whole array.

Definitions (the synthetic generator uses the same ones, so estimates can be
checked against its truth): a voxel's response to presentation r of image n is
``x[r, n] = s[n] + e[r, n]``, with the image-locked signal ``s`` and noise
``e`` independent across presentations. The generator draws
``x = snr * signal + noise`` with unit-variance ``signal`` and ``noise``, so
its true SNR is the ratio of their standard deviations, and that is what
:func:`snr` estimates.

Voxels that are not finite everywhere, or constant over all presentations
(see :func:`usable_voxels`), get NaN in every result.

The voxel blocks are :mod:`encoding.reliability.voxel_blocks`'s; which presentations p_SNR comes from (train, test,
both) is :mod:`encoding.reliability.p_snr_sources`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import sparse, special

from encoding.base.errors import InputError

from .voxel_blocks import blocks, check_responses, map_one, map_voxels

#: Bytes of one permutation sub-block of observations (R*N, v): small enough
#: to stay in the CPU cache while every shuffle reads it.
_PERMUTATION_BLOCK_BYTES = 1 << 19


@dataclass
class Reliability:
    """Per-voxel reliability of a set of repeated responses, each (V,) float64.

    Attributes
    ----------
    snr : signal sd / noise sd, see :func:`snr`.
    p_snr : p-value that the responses repeat, see :func:`p_snr`.
    explainable_variance : single-presentation noise ceiling, see
        :func:`explainable_variance`.
    """

    snr: np.ndarray
    p_snr: np.ndarray
    explainable_variance: np.ndarray


# --------------------------------------------------------------------------
# kernels on one float64 block (R, N, v)


@dataclass
class _Moments:
    """Per-block sums that SNR and the ANOVA share, (v,) each."""

    noise_var: np.ndarray  # mean over images of the across-repeat variance (ddof=1) = MS_within
    mean_var: np.ndarray  # variance over images (ddof=1) of the repeat mean
    n_repeats: int
    n_images: int


def _moments(x: np.ndarray) -> _Moments:
    n_repeats, n_images = x.shape[:2]
    m = x.mean(axis=0)
    d = x - m
    # einsum sums squares without another block-sized temporary.
    noise_var = np.einsum("rnv,rnv->v", d, d) / (n_images * (n_repeats - 1))
    m -= m.mean(axis=0)
    mean_var = np.einsum("nv,nv->v", m, m) / (n_images - 1)
    return _Moments(noise_var, mean_var, n_repeats, n_images)


def _signal_var(mo: _Moments) -> np.ndarray:
    # The repeat mean carries noise_var / R of noise variance on top of the signal's.
    return np.maximum(mo.mean_var - mo.noise_var / mo.n_repeats, 0.0)


def _snr(mo: _Moments) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(_signal_var(mo) / mo.noise_var)


def _anova_p(mo: _Moments) -> np.ndarray:
    """One-way ANOVA with images as groups and repeats as observations."""
    # MS_between = R * var(image means), MS_within = noise_var.
    with np.errstate(divide="ignore", invalid="ignore"):
        f = mo.n_repeats * mo.mean_var / mo.noise_var
    return special.fdtrc(mo.n_images - 1, mo.n_images * (mo.n_repeats - 1), f)


def _group_sum_operators(permutations: np.ndarray, n_images: int, batch_rows: int) -> list[sparse.csr_matrix]:
    """Sparse (B*N, R*N) 0/1 matrices: row b*N + n sums the observations shuffle b gives image n."""
    n_perm, n_obs = permutations.shape
    n_repeats = n_obs // n_images
    batch = max(1, batch_rows // n_images)
    operators = []
    for a in range(0, n_perm, batch):
        cols = permutations[a:a + batch].reshape(-1)
        rows = np.repeat(np.arange(len(cols) // n_repeats), n_repeats)
        operators.append(sparse.csr_matrix((np.ones(len(cols)), (rows, cols)),
                                           shape=(len(cols) // n_repeats, n_obs)))
    return operators


def _permutation_p(x: np.ndarray, permutations: np.ndarray) -> np.ndarray:
    """Permutation p-value of the ANOVA F with shared label shuffles.

    Shuffling image labels leaves the total sum of squares unchanged, so F is
    an increasing function of the between-image sum of squares, i.e. of the
    sum over images of the squared image sums; that is what is compared. The
    image sums of all shuffles of a batch come from one sparse product.
    """
    n_repeats, n_images, n_vox = x.shape
    n_obs = n_repeats * n_images
    obs = x.reshape(n_obs, n_vox)  # row r*N + n is repeat r of image n
    obs = obs - obs.mean(axis=0)
    observed = np.square(obs.reshape(n_repeats, n_images, n_vox).sum(axis=0)).sum(axis=0)
    # Same tolerance as scipy.stats.permutation_test: a shuffle that only
    # reorders observations within images must count as "as extreme".
    threshold = observed * (1 - 100 * np.finfo(np.float64).eps)
    width = int(np.clip(_PERMUTATION_BLOCK_BYTES // (8 * n_obs), 16, 256))
    operators = _group_sum_operators(permutations, n_images, max(1, (1 << 22) // (8 * width)))
    count = np.zeros(n_vox, dtype=np.int64)
    for a in range(0, n_vox, width):
        block = np.ascontiguousarray(obs[:, a:a + width])
        for op in operators:
            sums = (op @ block).reshape(-1, n_images, block.shape[1])
            null = np.einsum("bnv,bnv->bv", sums, sums)
            count[a:a + width] += (null >= threshold[a:a + width]).sum(axis=0)
    return (1.0 + count) / (1.0 + len(permutations))


def _label_permutations(n_obs: int, n_permutations: int, seed: int) -> np.ndarray:
    if n_permutations < 1:
        raise InputError(f"n_permutations must be >= 1, got {n_permutations}")
    rng = np.random.default_rng(seed)
    return np.stack([rng.permutation(n_obs) for _ in range(n_permutations)]).astype(np.intp)


def _explainable_variance(x: np.ndarray, bias_correction: bool, zscore: bool) -> np.ndarray:
    n_repeats, n_images = x.shape[:2]
    if zscore:
        # Each repeat is z-scored over images (ddof=0), as voxelwise_tutorials
        # does: the bias correction assumes repeats of equal variance. The
        # z-scored repeats are never formed: their mean is a weighted sum of
        # the raw ones, and each has ddof=1 variance N / (N - 1) exactly.
        mu = x.mean(axis=1)
        d = x - mu[:, None]
        sd = np.sqrt(np.einsum("rnv,rnv->rv", d, d) / n_images)
        with np.errstate(divide="ignore", invalid="ignore"):
            z_mean = np.einsum("rnv,rv->nv", d, 1.0 / (n_repeats * sd))
        mean_var = np.full(x.shape[2], n_images / (n_images - 1))
        mean_var[(sd == 0).any(axis=0)] = np.nan  # a constant repeat cannot be z-scored
    else:
        z_mean = x.mean(axis=0)
        mean_var = x.var(axis=1, ddof=1).mean(axis=0)
    z_mean -= z_mean.mean(axis=0)
    var_mean = np.einsum("nv,nv->v", z_mean, z_mean) / (n_images - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ev = var_mean / mean_var
    if bias_correction:
        ev = ev - (1 - ev) / (n_repeats - 1)
    return ev


# --------------------------------------------------------------------------
# public API


def usable_voxels(responses, chunk_size: int | None = None) -> np.ndarray:
    """Voxels whose responses are finite everywhere and not constant.

    Parameters
    ----------
    responses : array (R, N, V)
        Every presentation's response (a memory map is fine).
    chunk_size : int, optional
        Voxels converted to float64 at a time (default: 16 MiB worth).

    Returns
    -------
    usable : bool array (V,)
        True where every value is finite and the values are not all equal
        across all R*N presentations.
    """
    n_voxels = check_responses(responses)[2]
    usable = np.zeros(n_voxels, dtype=bool)
    for sl, _, ok in blocks(responses, chunk_size, False, "usable voxels"):
        usable[sl] = ok
    return usable


def noise_variance(responses, chunk_size: int | None = None) -> np.ndarray:
    """Noise variance: the mean over images of the across-repeat variance (ddof=1).

    ``responses`` (R, N, V) and ``chunk_size`` as in :func:`usable_voxels`.

    Returns
    -------
    noise_var : float64 array (V,)
        Unbiased for the variance of ``e`` in ``x[r, n] = s[n] + e[r, n]``.
    """
    return map_one(responses, lambda x: _moments(x).noise_var, chunk_size, False, "noise variance")


def signal_variance(responses, chunk_size: int | None = None) -> np.ndarray:
    """Signal variance: variance over images (ddof=1) of the repeat mean minus noise_var / R.

    ``responses`` (R, N, V) and ``chunk_size`` as in :func:`usable_voxels`.

    Returns
    -------
    signal_var : float64 array (V,)
        Unbiased (before clipping at 0) for the variance over images of ``s``.
    """
    return map_one(responses, lambda x: _signal_var(_moments(x)), chunk_size, False, "signal variance")


def snr(responses, chunk_size: int | None = None) -> np.ndarray:
    """Signal-to-noise ratio: signal sd / noise sd.

    ``sqrt(signal_variance / noise_variance)``, with the two variances of
    :func:`signal_variance` and :func:`noise_variance`. The synthetic
    generator's ``snr`` (``response = snr * signal + noise`` with unit-variance
    signal and noise) is the same quantity, so this estimate tracks it.

    ``responses`` (R, N, V) and ``chunk_size`` as in :func:`usable_voxels`.

    Returns
    -------
    snr : float64 array (V,)
        0 where the signal variance estimate is not positive; ``inf`` where
        responses repeat exactly (no noise); NaN for unusable voxels.
    """
    return map_one(responses, lambda x: _snr(_moments(x)), chunk_size, False, "snr")


def p_snr(responses, method: str = "anova", n_permutations: int = 1000, seed: int = 0,
          chunk_size: int | None = None, progress: bool = False) -> np.ndarray:
    """p-value that a voxel's responses repeat (are image-locked).

    The test is the one-way ANOVA across images: the N images are the groups
    and the R presentations of each image its observations; F is the ratio of
    the between-image to the within-image mean square, with N - 1 and
    N * (R - 1) degrees of freedom.

    Parameters
    ----------
    responses : array (R, N, V)
    method : {"anova", "permutation"}
        ``"anova"``: the F distribution's survival function, equal to
        ``scipy.stats.f_oneway`` applied per voxel. ``"permutation"``: shuffle
        the image labels of the R*N observations (groups keep R members);
        ``p = (1 + #{F_perm >= F}) / (1 + n_permutations)``. The shuffles are
        shared by all voxels, so results do not depend on ``chunk_size`` and
        each voxel's p-value is an exact permutation p-value. It costs about
        R * N * n_permutations operations per voxel (some 2-5 s per 1000
        voxels at 126 images x 12 repeats and 1000 shuffles on one core).
    n_permutations : int
        Shuffles for ``"permutation"``; the smallest p-value is
        ``1 / (1 + n_permutations)``, so p < 0.001 needs at least 1000.
    seed : int
        Seed of ``np.random.default_rng`` drawing the shuffles.
    chunk_size : int, optional
        Voxels converted to float64 at a time.
    progress : bool
        Show a progress bar over voxel blocks.

    Returns
    -------
    p : float64 array (V,)
        NaN for unusable voxels (see :func:`usable_voxels`); 0 for voxels
        without within-image variance but with between-image variance.
    """
    n_repeats, n_images, _ = check_responses(responses)
    kernel = _p_snr_kernel(method, n_repeats * n_images, n_permutations, seed)
    return map_one(responses, kernel, chunk_size, progress, f"p_snr ({method})")


def _p_snr_kernel(method: str, n_obs: int, n_permutations: int, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    if method == "anova":
        return lambda x: _anova_p(_moments(x))
    if method == "permutation":
        permutations = _label_permutations(n_obs, n_permutations, seed)
        return lambda x: _permutation_p(x, permutations)
    raise InputError(f"p_snr method must be 'anova' or 'permutation', got {method!r}")


def explainable_variance(responses, bias_correction: bool = True, zscore: bool = True,
                         chunk_size: int | None = None) -> np.ndarray:
    """Explainable variance of a single presentation (the noise ceiling on r^2).

    The Gallant-lab formula (``voxelwise_tutorials.utils.explainable_variance``):
    each repeat is z-scored over images, then ``ev = var_n(mean_r x) /
    mean_r(var_n x)`` (variances over images, ddof=1), and with the bias
    correction ``ev - (1 - ev) / (R - 1)``. For ``x = s + e`` this estimates
    ``var(s) / (var(s) + var(e))``, i.e. ``snr**2 / (1 + snr**2)``: the share
    of one presentation's variance a perfect model can explain. Without the
    correction it is biased upward by ``(1 - ev) / R``. It can be negative for
    voxels with no signal.

    Parameters
    ----------
    responses : array (R, N, V)
    bias_correction : bool
        Subtract the finite-repeat bias.
    zscore : bool
        z-score each repeat over images first; only turn off when they are.
    chunk_size : int, optional
        Voxels converted to float64 at a time.

    Returns
    -------
    ev : float64 array (V,)
        NaN for unusable voxels, and where some repeat is constant over images
        (it cannot be z-scored).
    """
    kernel = lambda x: _explainable_variance(x, bias_correction, zscore)  # noqa: E731
    return map_one(responses, kernel, chunk_size, False, "explainable variance")


def noise_ceiling_r(ev: np.ndarray, n_repeats_averaged: int = 1) -> np.ndarray:
    """Highest Pearson r a perfect model could reach, from explainable variance.

    ``sqrt(ev)`` where ``ev > 0`` and 0 where ``ev <= 0``: the ceiling for
    correlating a prediction with a *single presentation*. The seed's test
    accuracy correlates with the mean of the test repeats, which is less
    noisy; pass ``n_repeats_averaged=R`` to get that ceiling instead, from the
    Spearman-Brown step-up ``ev_k = k ev / (1 + (k - 1) ev)``.

    Parameters
    ----------
    ev : array (V,)
        Single-presentation explainable variance (:func:`explainable_variance`).
    n_repeats_averaged : int
        Presentations averaged in the response the prediction is compared with.

    Returns
    -------
    r : float64 array (V,)
        NaN where ``ev`` is NaN.
    """
    if n_repeats_averaged < 1:
        raise InputError(f"n_repeats_averaged must be >= 1, got {n_repeats_averaged}")
    ev = np.clip(np.asarray(ev, dtype=np.float64), 0.0, 1.0)
    k = n_repeats_averaged
    with np.errstate(divide="ignore", invalid="ignore"):
        ev_k = np.where(ev > 0, k * ev / (1 + (k - 1) * ev), ev)
    return np.sqrt(ev_k)


def reliability(responses, method: str = "anova", n_permutations: int = 1000, seed: int = 0,
                bias_correction: bool = True, chunk_size: int | None = None,
                progress: bool = False) -> Reliability:
    """SNR, p_SNR and explainable variance in one pass over the responses.

    Equal to calling :func:`snr`, :func:`p_snr` and
    :func:`explainable_variance` separately, but reads each block of voxels
    once (the responses may be a memory map on disk). Unusable voxels (see
    :func:`usable_voxels`) are skipped and get NaN.

    Parameters
    ----------
    responses : array (R, N, V)
    method, n_permutations, seed
        As in :func:`p_snr`.
    bias_correction : bool
        As in :func:`explainable_variance`.
    chunk_size, progress
        As in :func:`p_snr`.

    Returns
    -------
    Reliability
    """
    n_repeats, n_images, _ = check_responses(responses)
    if method == "anova":
        # SNR and the F test share their sums of squares.
        def p_kernel(x, mo):
            return _anova_p(mo)
    else:
        permutation = _p_snr_kernel(method, n_repeats * n_images, n_permutations, seed)

        def p_kernel(x, mo):
            return permutation(x)

    def kernel(x):
        mo = _moments(x)
        return {"snr": _snr(mo), "p_snr": p_kernel(x, mo),
                "ev": _explainable_variance(x, bias_correction, True)}

    out = map_voxels(responses, kernel, ("snr", "p_snr", "ev"), chunk_size, progress, "reliability")
    return Reliability(snr=out["snr"], p_snr=out["p_snr"], explainable_variance=out["ev"])
