"""The synthetic experiment's design (:class:`Design`) and the presets ``paper``, ``small``, ``tiny`` and ``nsd``.

The fMRI-like cortex of ``paper`` and ``small`` (:data:`FMRI_LIKE`) is described in
:mod:`synthetic_fmri.generator`'s docstring; it was calibrated at seed 0 (``bench/demo_seeds.py`` reports others).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from synthetic_fmri.layout import ROIS


@dataclass
class Design:
    """The experiment: images, presentations, voxels and their mix of kinds."""

    n_train: int = 1260
    n_test: int = 126
    repeats_train: int = 2
    repeats_test: int = 12
    voxels_per_roi: int = 1000
    image_size: int = 128
    share_noise: float = 0.1
    share_nonstationary: float = 0.1
    snr_range: tuple[float, float] = (0.5, 2.0)  # log-uniform, signal sd / noise sd
    rois: tuple[str, ...] = ROIS
    # Per-ROI SNR ranges (log-uniform), overriding snr_range for the ROIs named.
    snr_by_roi: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    # Per-ROI share of a network-driven voxel's signal variance that comes from the ROI's baseline space.
    baseline_mix: Mapping[str, float] = field(default_factory=dict)
    # Per-ROI share of a voxel's image-locked variance its source explains (the rest no space can predict).
    feature_share: Mapping[str, float] = field(default_factory=dict)
    # 0: every voxel of the ROI has that share; k > 0: each draws Gamma(k) with that mean (clipped at 1),
    # a skewed spread (many poorly, a few well explained voxels) like real ROIs'.
    feature_share_shape: float = 0.0
    # Share of voxels driven by a baseline space instead of a network layer.
    gabor_share: Mapping[str, float] = field(default_factory=lambda: {"V1": 0.25, "V2": 0.2, "V3": 0.1})
    category_share: Mapping[str, float] = field(
        default_factory=lambda: {"OFA": 0.15, "FFA": 0.3, "EBA": 0.3, "PPA": 0.3}
    )
    # Share of non-noise voxels driven by a known mixture of two spaces (module docstring).
    mixture_share: float = 0.0
    mixture_spaces: tuple[str, str] | None = None
    mixture_range: tuple[float, float] = (0.1, 0.9)


#: The fMRI-like cortex of the presets (see the module docstring), chosen by fitting `small` (seed 0, random
#: AlexNet weights) until its ROI table had Table 9.1's magnitudes (each cell within a factor ~1.5) and shape.
FMRI_LIKE: dict = {
    "snr_by_roi": {"V1": (0.2, 0.9), "V2": (0.2, 0.8), "V3": (0.15, 0.7), "V4": (0.15, 0.7), "LO": (0.2, 0.9),
                   "OFA": (0.25, 1.1), "FFA": (0.25, 1.2), "EBA": (0.25, 1.1), "PPA": (0.2, 1.0)},
    # equal models where the seed finds them equal; V4, LO, OFA mostly network-driven
    "baseline_mix": {"V1": 0.6, "V2": 0.75, "V3": 0.7, "V4": 0.25, "LO": 0.25, "OFA": 0.25, "FFA": 0.3, "EBA": 0.25,
                     "PPA": 0.35},
    "category_share": {"OFA": 0.1, "FFA": 0.1, "EBA": 0.1, "PPA": 0.1},
    "feature_share": {"V1": 0.25, "V2": 0.21, "V3": 0.22, "V4": 0.14, "LO": 0.32, "OFA": 0.48, "FFA": 0.65,
                      "EBA": 0.5, "PPA": 0.52},
    "feature_share_shape": 1.0,
}

PRESETS: dict[str, Design] = {
    # The seed's design: 1260 training images shown twice, 126 test images 12 times.
    "paper": Design(voxels_per_roi=1000, **FMRI_LIKE),
    "small": Design(voxels_per_roi=150, **FMRI_LIKE),
    # The Natural Scenes Dataset's shape for one subject (Allen et al. 2022, Nat. Neurosci.): ~9,000 images of its
    # own and 1,000 shared, each shown up to 3 times; ~15,700 voxels (1745 per ROI: 15,705). `small`'s fMRI-like
    # cortex, images at `paper`'s size. Its AlexNet activations (20 GB) are streamed, never held (p2v.simulate).
    "nsd": Design(n_train=9000, n_test=1000, repeats_train=3, repeats_test=3, voxels_per_roi=1745, **FMRI_LIKE),
    # The tests' study: Table 9.1's shape, but SNR high and every voxel's signal explainable, so that 24 voxels per
    # ROI and 40 test images still recover layers plainly. Equal models in V1-V3 come from Gabor-driven voxels
    # (a network-driven voxel there keeps its layer pure: Gabor energy mixed into it is better fitted by conv3-4
    # than by its own layer), in FFA/EBA/PPA from category mixtures; V4, LO and OFA are network-driven. Chosen on
    # seeds 0-2: ConvNet minus Baseline explained variance 6.5-11 bootstrap sds in V4/LO/OFA, within 2.4 elsewhere
    # (within 1.5 at seed 0, the tests' study; then under --p-snr-from all). test_roi_table_shape_at_tiny checks
    # it at seeds 0, 3 and 4 with a bound from the sampling error.
    "tiny": Design(
        n_train=240, n_test=40, repeats_train=2, repeats_test=6, voxels_per_roi=24, image_size=64, snr_range=(1.0, 3.0),
        gabor_share={"V1": 0.85, "V2": 0.8, "V3": 0.8}, category_share={"FFA": 0.1, "EBA": 0.1, "PPA": 0.1},
        baseline_mix={"FFA": 0.3, "EBA": 0.35, "PPA": 0.25},
    ),
}
