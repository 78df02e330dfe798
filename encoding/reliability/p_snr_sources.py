"""Which presentations p_SNR is computed from: one split's ANOVA (the seed's filter is the training split's),
Fisher's combination of both splits' ANOVAs, or one ANOVA pooled over both (:func:`p_snr_from`).
"""
from __future__ import annotations

import numpy as np
from scipy import special

from encoding.base.errors import InputError

from .measures import noise_variance, p_snr, snr
from .voxel_blocks import DEFAULT_BLOCK_BYTES, check_responses, usable_columns, voxel_blocks


def p_snr_pooled(splits, centre_splits: bool = True, chunk_size: int | None = None) -> np.ndarray:
    """p_SNR from every presentation of several sets of images (train and test).

    One one-way ANOVA whose groups are all the images of all ``splits``, each
    image a group of its repeats; the splits may have different numbers of
    repeats (the seed's 2 for training images, 12 for test images), so groups
    are of unequal size. This uses all the evidence for repeatability: at the
    seed's design the test set's 12 presentations carry most of it, and the
    ANOVA on the 2 training presentations alone misses many weak voxels.

    With ``centre_splits`` (the default) each split's grand mean is removed
    first and the between-image degrees of freedom are ``N_total - K`` for K
    splits: F then compares images *within* their split, so a voxel whose
    baseline differs between the sessions that showed the splits (scanner
    drift, a different run's offset) is not mistaken for an image-locked one.
    Without it, F is exactly ``scipy.stats.f_oneway`` over all image groups.

    What it cannot see, by design: a voxel whose tuning is stable within each
    session but different between them repeats within both, and passes (as it
    does the ANOVA on either split); its test r then tells. Tuning that changes
    between presentations (the generator's non-stationary voxels) does not
    repeat anywhere and is rejected.

    Parameters
    ----------
    splits : sequence of arrays (R_k, N_k, V)
        The same V voxels in every split (a memory map is fine).
    centre_splits : bool
        Remove each split's mean and its degree of freedom (see above).
    chunk_size : int, optional
        Voxels converted to float64 at a time.

    Returns
    -------
    p : float64 array (V,)
        NaN for voxels unusable in any split (see :func:`usable_voxels`); 0
        without within-image variance but with between-image variance.
    """
    splits = list(splits)
    if not splits:
        raise InputError("p_snr_pooled needs at least one split of responses")
    shapes = [check_responses(x) for x in splits]
    n_voxels = shapes[0][2]
    if any(v != n_voxels for _, _, v in shapes):
        raise InputError(f"splits hold different numbers of voxels: {[v for _, _, v in shapes]}")
    n_images = sum(n for _, n, _ in shapes)
    df_between = n_images - (len(splits) if centre_splits else 1)
    df_within = sum(n * (r - 1) for r, n, _ in shapes)
    if df_between < 1:
        raise InputError("p_snr_pooled needs at least 2 images in some split")
    width = max(1, DEFAULT_BLOCK_BYTES // (8 * max(r * n for r, n, _ in shapes)))
    blocks = voxel_blocks(1, 1, n_voxels, chunk_size or width)
    p = np.full(n_voxels, np.nan)
    for sl in blocks:
        v = sl.stop - sl.start
        ok = np.ones(v, dtype=bool)
        ss_within, ss_between = np.zeros(v), np.zeros(v)
        weight, weighted_mean, split_terms = 0, np.zeros(v), []
        for x_split, (r, n, _) in zip(splits, shapes):
            x = np.asarray(x_split[:, :, sl], dtype=np.float64)
            ok &= usable_columns(x)
            m = x.mean(axis=0)
            d = x - m
            ss_within += np.einsum("rnv,rnv->v", d, d)
            mu = m.mean(axis=0)
            m -= mu
            ss_between += r * np.einsum("nv,nv->v", m, m)
            split_terms.append((r * n, mu))
            weight += r * n
            weighted_mean += r * n * mu
        if not centre_splits:
            # the split means' spread about the grand mean is between-image variance too
            grand = weighted_mean / weight
            for w, mu in split_terms:
                ss_between += w * np.square(mu - grand)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = (ss_between / df_between) / (ss_within / df_within)
        p[sl][ok] = special.fdtrc(df_between, df_within, f[ok])
    return p


def p_snr_combined(splits, chunk_size: int | None = None) -> np.ndarray:
    """p_SNR from every presentation: Fisher's combination of each split's one-way ANOVA.

    Each split (the training and the test images, shown in different
    sessions) gets its own ANOVA (:func:`p_snr`); the p-values are combined as
    ``P(chi2(2K) > -2 sum_k log p_k)``, exact when the splits' noise is
    independent, which it is between sessions. Why not one ANOVA over all
    images (:func:`p_snr_pooled`)? Its between-image mean square averages the
    images' evidence with equal weight per degree of freedom, so at the seed's
    design the 1260 training images with 2 presentations each (weak evidence
    per image) dilute the 126 test images with 12 each: measured on a
    generated 480 x 2 / 60 x 10 study (``bench/filter_power.py``), the pooled
    ANOVA keeps 89% of signal voxels, fewer than the test split alone (93%),
    and Fisher's combination 95%. Each split's ANOVA compares images within
    that split, so a baseline that differs between sessions does not count.

    Parameters
    ----------
    splits : sequence of arrays (R_k, N_k, V)
        The same V voxels in every split.
    chunk_size : int, optional
        Voxels converted to float64 at a time.

    Returns
    -------
    p : float64 array (V,)
        NaN where any split's p-value is NaN (unusable voxels).
    """
    splits = list(splits)
    if not splits:
        raise InputError("p_snr_combined needs at least one split of responses")
    n_voxels = {check_responses(x)[2] for x in splits}
    if len(n_voxels) != 1:
        raise InputError(f"splits hold different numbers of voxels: {sorted(n_voxels)}")
    with np.errstate(divide="ignore"):
        statistic = -2.0 * sum(np.log(p_snr(x, chunk_size=chunk_size)) for x in splits)
    return special.chdtrc(2 * len(splits), statistic)


P_SNR_SOURCES = ("all", "train", "test", "pooled")
#: ``p2v fit``'s default: the seed's, the one choice that selects on presentations the test r is not scored on.
DEFAULT_P_SNR_FROM = "train"
#: The choices that select voxels partly on the test presentations their test r is then scored on, and what that
#: did to the selected voxels' test r² at the seed's design (``bench/selection_bias.py``: selecting test set vs an
#: independent replicate; feature share 0.35, 4 x 2000 voxels per SNR level, AMD EPYC). Printed by ``p2v fit`` and
#: recorded in ``fit.json``'s ``p_snr_notice``.
CIRCULAR = {
    "all": "+0.0020 ± 0.0006 in r² (+4.6%) at single-trial SNR 0.2, 3.4 standard errors",
    "test": "+0.0023 ± 0.0006 in r² (+5.1%) at single-trial SNR 0.2, 3.5 standard errors",
    "pooled": "+0.0041 ± 0.0019 in r² (+18.8%) at single-trial SNR 0.15, 2.1 standard errors",
}


def circular_notice(source: str) -> str | None:
    """One line saying that the test data also selected the voxels, with the measured bias; None for ``train``."""
    if source not in CIRCULAR:
        return None
    return (f"notice: --p-snr-from {source} selects voxels on test presentations too, and their test r is scored on "
            f"the same presentations, so marginal voxels' accuracy is inflated (bench/selection_bias.py, seed's "
            f"design: {CIRCULAR[source]}); --p-snr-from train (the default, the seed's) does not")


def snr_from(responses_train, responses_test, source: str = DEFAULT_P_SNR_FROM) -> np.ndarray:
    """Signal sd / noise sd from the presentations ``source`` names, the same ones p_SNR is computed from.

    ``"train"`` / ``"test"``: :func:`encoding.reliability.measures.snr` of that split. ``"all"`` / ``"pooled"``: both
    splits, each split's signal variance (variance of the repeat means over its images minus noise variance / R)
    pooled over the splits' between-image degrees of freedom and the noise variance over their within-image ones.
    Usable voxels only (as :func:`p_snr_from` is given them).
    """
    if source == "train":
        return snr(responses_train)
    if source == "test":
        return snr(responses_test)
    if source not in P_SNR_SOURCES:
        raise InputError(f"p_snr source must be one of {', '.join(P_SNR_SOURCES)}, got {source!r}")
    signal, noise, df_between, df_within = 0.0, 0.0, 0, 0
    for x in (responses_train, responses_test):
        r, n, _ = check_responses(x)
        nv = noise_variance(x)
        mv = np.asarray(x, dtype=np.float64).mean(axis=0).var(axis=0, ddof=1)
        signal = signal + (n - 1) * (mv - nv / r)
        noise = noise + n * (r - 1) * nv
        df_between += n - 1
        df_within += n * (r - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(np.maximum(signal / df_between, 0.0) / (noise / df_within))


def p_snr_from(responses_train, responses_test, source: str = DEFAULT_P_SNR_FROM,
               chunk_size: int | None = None) -> np.ndarray:
    """p_SNR of each voxel from the presentations ``source`` names.

    ``"train"`` (the default, the seed's filter) / ``"test"``: :func:`p_snr`,
    the ANOVA on one split's repeats; ``"all"``: every presentation, Fisher's
    combination of the training and the test ANOVA (:func:`p_snr_combined`;
    more voxels pass, but the test set then helps select what it scores: see
    :data:`CIRCULAR`); ``"pooled"``: one ANOVA over all images of both splits,
    split means removed (:func:`p_snr_pooled`; less powerful, see
    :func:`p_snr_combined`).
    """
    if source == "all":
        return p_snr_combined([responses_train, responses_test], chunk_size=chunk_size)
    if source == "pooled":
        return p_snr_pooled([responses_train, responses_test], chunk_size=chunk_size)
    if source == "train":
        return p_snr(responses_train, chunk_size=chunk_size)
    if source == "test":
        return p_snr(responses_test, chunk_size=chunk_size)
    raise InputError(f"p_snr source must be one of {', '.join(P_SNR_SOURCES)}, got {source!r}")
