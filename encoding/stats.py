"""Statistics of encoding-model accuracy: correlations, their p-values, bootstrap, FDR.

Arrays of per-voxel columns are (N, V) with N test images; everything is
vectorised over voxels and accumulates in float64 whatever the input dtype.
The seed's protocol: accuracy is the Pearson r between prediction and the
repeat-averaged test response, significant when its one-sided p < 0.001, and
an ROI's figures are means over 1000 bootstrap resamples of its voxels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special

from encoding.base.errors import InputError

_ALTERNATIVES = ("greater", "less", "two-sided")
#: float64 bytes of one block of (N, v) columns.
_BLOCK_BYTES = 1 << 24


@dataclass
class BootstrapResult:
    """A bootstrap of the mean over voxels.

    For one statistic each field is a float and ``draws`` is (n_bootstrap,);
    from :func:`bootstrap_means` each field is (K,) and ``draws`` is
    (n_bootstrap, K).

    Attributes
    ----------
    estimate : mean of the original values.
    mean : mean of the bootstrap draws (the seed's "mean over resamples").
    sd : standard deviation of the draws, ``ddof=1``.
    low, high : 2.5th and 97.5th percentiles of the draws
        (``np.percentile``, linear interpolation).
    draws : the mean of each resample.
    """

    estimate: float | np.ndarray
    mean: float | np.ndarray
    sd: float | np.ndarray
    low: float | np.ndarray
    high: float | np.ndarray
    draws: np.ndarray


def _check_alternative(alternative: str) -> None:
    if alternative not in _ALTERNATIVES:
        raise InputError(f"alternative must be one of {_ALTERNATIVES}, got {alternative!r}")


def _columns(a, b) -> tuple[np.ndarray, np.ndarray, bool]:
    """Both inputs as (N, V) arrays (1-D becomes one column), shapes checked."""
    a = np.asanyarray(a)
    b = np.asanyarray(b)
    if a.shape != b.shape:
        raise InputError(f"prediction and target shapes differ: {a.shape} vs {b.shape}")
    if a.ndim not in (1, 2):
        raise InputError(f"expected (N,) or (N, V) arrays, got shape {a.shape}")
    vector = a.ndim == 1
    if vector:
        a, b = a[:, None], b[:, None]
    if a.shape[0] < 3:
        raise InputError(f"a correlation needs at least 3 rows, got {a.shape[0]}")
    return a, b, vector


def _standardise(x: np.ndarray) -> np.ndarray:
    """Columns centred and scaled to unit norm (float64); constant columns NaN."""
    x = np.array(x, dtype=np.float64)
    # Test constancy exactly: the mean of identical values can be off by an
    # ulp, which would leave tiny nonzero residuals and a meaningless r.
    constant = (x == x[:1]).all(axis=0) | ~np.isfinite(x).all(axis=0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # r is scale-free; scaling by the largest magnitude first keeps the
        # squares from under- or overflowing.
        x /= np.abs(x).max(axis=0)
        x -= x.mean(axis=0)
        norm = np.sqrt(np.einsum("nv,nv->v", x, x))
        norm[constant | (norm == 0)] = np.nan
        x /= norm
    return x


def _blocks(n_rows: int, n_cols: int) -> list[slice]:
    width = max(1, _BLOCK_BYTES // (8 * max(n_rows, 1)))
    return [slice(a, min(a + width, n_cols)) for a in range(0, n_cols, width)]


def pearson_r(a, b) -> np.ndarray:
    """Column-wise Pearson correlation.

    Parameters
    ----------
    a, b : array (N, V) or (N,)
        Paired columns, e.g. prediction and repeat-averaged test response.
        Converted to float64 a block of columns at a time.

    Returns
    -------
    r : float64 array (V,), or a float for 1-D input
        NaN where either column is constant or not finite.
    """
    a, b, vector = _columns(a, b)
    r = np.empty(a.shape[1])
    for sl in _blocks(*a.shape):
        za, zb = _standardise(a[:, sl]), _standardise(b[:, sl])
        r[sl] = np.clip(np.einsum("nv,nv->v", za, zb), -1.0, 1.0)
    return float(r[0]) if vector else r


def correlation_p_value(r, n: int, alternative: str = "greater") -> np.ndarray:
    """Analytic p-value of a Pearson r from n pairs under independent normal data.

    ``t = r sqrt((n - 2) / (1 - r^2))`` has a t distribution with n - 2
    degrees of freedom; this equals ``scipy.stats.pearsonr(x, y,
    alternative=...).pvalue`` (which uses the equivalent beta form).

    Parameters
    ----------
    r : array_like
        Correlations.
    n : int
        Pairs each r was computed from (test images); at least 3.
    alternative : {"greater", "less", "two-sided"}
        ``"greater"`` (the seed's test: is the prediction positively related).

    Returns
    -------
    p : float64 array shaped like r; NaN where r is NaN.
    """
    _check_alternative(alternative)
    if n < 3:
        raise InputError(f"a correlation p-value needs n >= 3, got {n}")
    r = np.asarray(r, dtype=np.float64)
    df = n - 2
    with np.errstate(divide="ignore", invalid="ignore"):
        # (1 - r)(1 + r) keeps precision near |r| = 1, where 1 - r^2 cancels.
        t = r * np.sqrt(df / ((1.0 - r) * (1.0 + r)))
    if alternative == "greater":
        return special.stdtr(df, -t)
    if alternative == "less":
        return special.stdtr(df, t)
    return np.minimum(2.0 * special.stdtr(df, -np.abs(t)), 1.0)


def r_threshold(n: int, p: float = 1e-3, alternative: str = "greater") -> float:
    """The Pearson r at which :func:`correlation_p_value` equals p, for n pairs.

    Parameters
    ----------
    n : int
        Test-set size.
    p : float
        Significance level (the seed's 0.001).
    alternative : {"greater", "less", "two-sided"}
        ``"greater"``: significant when r >= threshold; ``"less"``: when
        r <= threshold (negative); ``"two-sided"``: when |r| >= threshold.

    Returns
    -------
    r : float
    """
    _check_alternative(alternative)
    if n < 3:
        raise InputError(f"an r threshold needs n >= 3, got {n}")
    if not 0 < p < 1:
        raise InputError(f"p must lie in (0, 1), got {p}")
    df = n - 2
    tail = p / 2 if alternative == "two-sided" else p
    t = -special.stdtrit(df, tail)  # upper-tail quantile, accurate for small tails
    r = float(t / np.sqrt(df + t * t))
    return -r if alternative == "less" else r


def permutation_p_value(prediction, target, n_permutations: int = 1000, seed: int = 0,
                        alternative: str = "greater") -> np.ndarray:
    """Permutation p-value of the column-wise Pearson r, shuffling test images.

    The rows (images) of ``prediction`` are shuffled relative to ``target``;
    the same shuffles serve every voxel, drawn as
    ``rng.permutation(N)`` ``n_permutations`` times with
    ``rng = np.random.default_rng(seed)``.
    ``p = (1 + #{r_perm >= r}) / (1 + n_permutations)`` (``<=`` for
    ``"less"``, absolute values for ``"two-sided"``).

    Parameters
    ----------
    prediction, target : array (N, V) or (N,)
    n_permutations : int
        The smallest possible p is ``1 / (1 + n_permutations)``.
    seed : int
    alternative : {"greater", "less", "two-sided"}

    Returns
    -------
    p : float64 array (V,), or a float for 1-D input; NaN for constant columns.
    """
    _check_alternative(alternative)
    if n_permutations < 1:
        raise InputError(f"n_permutations must be >= 1, got {n_permutations}")
    a, b, vector = _columns(prediction, target)
    n_rows, n_cols = a.shape
    rng = np.random.default_rng(seed)
    permutations = np.stack([rng.permutation(n_rows) for _ in range(n_permutations)])
    p = np.full(n_cols, np.nan)
    tolerance = 100 * np.finfo(np.float64).eps  # shuffles that tie r exactly still count
    for sl in _blocks(n_rows, n_cols):
        za, zb = _standardise(a[:, sl]), _standardise(b[:, sl])
        ok = np.isfinite(za).all(axis=0) & np.isfinite(zb).all(axis=0)
        za, zb = za[:, ok], zb[:, ok]
        observed = np.einsum("nv,nv->v", za, zb)
        count = np.zeros(za.shape[1], dtype=np.int64)
        # Small sub-blocks keep the gathered (batch, N, v) shuffles in cache.
        width = max(1, (1 << 18) // (8 * n_rows))
        batch = max(1, (1 << 22) // (8 * n_rows * width))
        for c in range(0, za.shape[1], width):
            pa, pb, obs = za[:, c:c + width], zb[:, c:c + width], observed[c:c + width]
            for k in range(0, n_permutations, batch):
                null = np.einsum("bnv,nv->bv", pa[permutations[k:k + batch]], pb)
                if alternative == "greater":
                    hit = null >= obs - tolerance
                elif alternative == "less":
                    hit = null <= obs + tolerance
                else:
                    hit = np.abs(null) >= np.abs(obs) - tolerance
                count[c:c + width] += hit.sum(axis=0)
        p[np.arange(n_cols)[sl][ok]] = (1.0 + count) / (1.0 + n_permutations)
    return float(p[0]) if vector else p


def explained_variance(r) -> np.ndarray:
    """Explained variance of a prediction from its test correlation: max(r, 0)**2.

    The seed's ROI table reports "% explained variance" as ``100 * r^2`` of
    the test correlation; a negative r explains nothing and counts as 0.

    Parameters
    ----------
    r : array_like

    Returns
    -------
    ev : float64 array shaped like r; NaN where r is NaN.
    """
    return np.square(np.maximum(np.asarray(r, dtype=np.float64), 0.0))


def _check_values(values: np.ndarray) -> None:
    if not np.isfinite(values).all():
        raise InputError("bootstrap values must be finite; select the voxels to include first")


def _summary(values: np.ndarray, draws: np.ndarray) -> dict:
    """Summary (K,) arrays of (n, K) values and (n_bootstrap, K) draws."""
    n_stats = draws.shape[1]
    fields = {name: np.full(n_stats, np.nan) for name in ("estimate", "mean", "sd", "low", "high")}
    if values.shape[0] == 0:
        return fields
    for k in range(n_stats):
        # Contiguous 1-D columns reduce in the same order as the 1-D case.
        column, d = np.ascontiguousarray(values[:, k]), np.ascontiguousarray(draws[:, k])
        fields["estimate"][k] = column.mean()
        fields["mean"][k] = d.mean()
        if d.size > 1:
            fields["sd"][k] = d.std(ddof=1)
        fields["low"][k], fields["high"][k] = np.percentile(d, [2.5, 97.5])
    return fields


def bootstrap_indices(n: int, n_bootstrap: int = 1000, seed: int = 0) -> np.ndarray:
    """The voxels of each bootstrap resample, (n_bootstrap, n): the one documented generator call (see
    :func:`bootstrap_mean`), so that every statistic bootstrapped on the same n voxels and seed uses the same
    resamples."""
    return np.random.default_rng(seed).integers(0, n, size=(n_bootstrap, n))


def bootstrap_means(values, n_bootstrap: int = 1000, seed: int = 0) -> BootstrapResult:
    """Bootstrap the mean over voxels of several statistics with shared resamples.

    Each resample draws the same voxels for every column (so e.g. the share
    of significant voxels and the mean explained variance come from the same
    resampled ROI). Column k equals ``bootstrap_mean(values[:, k])`` exactly.

    Parameters
    ----------
    values : array (n, K)
        One row per voxel, one column per statistic (booleans count as 0/1:
        their mean is a share).
    n_bootstrap : int
    seed : int

    Returns
    -------
    BootstrapResult
        Fields (K,), ``draws`` (n_bootstrap, K). With n = 0 voxels every
        field and draw is NaN.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise InputError(f"bootstrap_means expects an (n, K) array, got shape {values.shape}")
    if n_bootstrap < 1:
        raise InputError(f"n_bootstrap must be >= 1, got {n_bootstrap}")
    _check_values(values)
    n, n_stats = values.shape
    if n == 0:
        draws = np.full((n_bootstrap, n_stats), np.nan)
        return BootstrapResult(draws=draws, **_summary(values, draws))
    index = bootstrap_indices(n, n_bootstrap, seed)
    draws = np.empty((n_bootstrap, n_stats))
    for k in range(n_stats):
        # One contiguous column at a time: its mean over axis 1 sums in the
        # same order as plain numpy on a 1-D array, so results match exactly.
        draws[:, k] = np.ascontiguousarray(values[:, k])[index].mean(axis=1)
    return BootstrapResult(draws=draws, **_summary(values, draws))


def bootstrap_mean(values, n_bootstrap: int = 1000, seed: int = 0) -> BootstrapResult:
    """Bootstrap the mean of values over voxels (the seed's ROI figures).

    Resamples voxels with replacement with exactly::

        rng = np.random.default_rng(seed)
        index = rng.integers(0, n, size=(n_bootstrap, n))
        draws = values[index].mean(axis=1)

    then ``mean = draws.mean()``, ``sd = draws.std(ddof=1)``,
    ``low, high = np.percentile(draws, [2.5, 97.5])``, ``estimate =
    values.mean()``. Code re-implementing this on a fixed seed gets the same
    numbers.

    Parameters
    ----------
    values : array_like (n,)
        One finite value per voxel (e.g. ``100 * explained_variance(r)``, or
        booleans for a share of significant voxels).
    n_bootstrap : int
    seed : int

    Returns
    -------
    BootstrapResult
        Float fields and ``draws`` (n_bootstrap,). With n = 0 voxels every
        field and draw is NaN.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1:
        raise InputError(f"bootstrap_mean expects a 1-D array, got shape {values.shape}")
    res = bootstrap_means(values[:, None], n_bootstrap=n_bootstrap, seed=seed)
    return BootstrapResult(estimate=float(res.estimate[0]), mean=float(res.mean[0]), sd=float(res.sd[0]),
                           low=float(res.low[0]), high=float(res.high[0]), draws=res.draws[:, 0])


def fdr_bh(p_values, q: float = 0.05) -> np.ndarray:
    """Benjamini-Hochberg selection at false discovery rate q.

    Rejects the k smallest p-values for the largest k with
    ``p_(k) <= k q / m``; the same set as
    ``scipy.stats.false_discovery_control(p) <= q``. NaN p-values (voxels
    not tested) are not rejected and do not count in m.

    Parameters
    ----------
    p_values : array_like, any shape
    q : float in (0, 1]

    Returns
    -------
    significant : bool array shaped like p_values
    """
    if not 0 < q <= 1:
        raise InputError(f"q must lie in (0, 1], got {q}")
    p = np.asarray(p_values, dtype=np.float64)
    flat = p.ravel()
    tested = np.flatnonzero(~np.isnan(flat))
    pt = flat[tested]
    if ((pt < 0) | (pt > 1)).any():
        raise InputError("p-values must lie in [0, 1]")
    significant = np.zeros(flat.shape, dtype=bool)
    m = len(pt)
    if m:
        order = np.argsort(pt, kind="stable")
        below = np.flatnonzero(pt[order] <= q * np.arange(1, m + 1) / m)
        if len(below):
            significant[tested[order[:below[-1] + 1]]] = True
    return significant.reshape(p.shape)
