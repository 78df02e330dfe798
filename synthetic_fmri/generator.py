"""Synthetic fMRI with known ground truth, built from any feature spaces.

One generative model whose steps (sources, signals, mixtures, presentations, truth) draw from one random stream
in a fixed order; the arithmetic on features too large to hold is :mod:`synthetic_fmri.streaming`'s.

Each voxel has a true *source*: one feature space (a network layer, Gabor energy,
or category indicators) whose z-scored features, weighted, give its noise-free
response to every image. The layer a voxel draws from rises along the ROI
hierarchy (V1 -> PPA); conv-map voxels have spatially local weights (a Gaussian
receptive field over the map, random channel weights), dense spaces random
weights over a subset of features, category voxels a preference for the
category their ROI is known for (faces in FFA/OFA, bodies in EBA, places in PPA).

Kinds of voxel (recorded in ``truth.tsv``, with ``dominant``: the source giving most of a voxel's image-locked
variance, and ``dominant_share``: that share, after baseline and two-space mixtures and the unexplained part; a
voxel's ``space`` stays the one it was drawn from):

- ``signal``: presentation r of image n gives ``snr * s[n] + e``, with ``s`` the
  unit-variance signal and ``e`` unit-variance Gaussian noise (so ``snr`` is the
  ratio of signal sd to noise sd, as :func:`encoding.reliability.measures.snr` estimates it).
- ``noise``: ``e`` alone (``snr`` 0, ``space`` empty).
- ``nonstationary``: the image tuning does not repeat: each presentation draws the
  signal of a different, random image order, so responses do not repeat across
  presentations even though every single one is driven by the source space.

Mixtures (ground truth for variance partitioning): with ``Design.mixture_share
> 0``, that share of the non-noise voxels is driven by two spaces
``Design.mixture_spaces = (a, b)``: ``s = (sqrt(w) s_a + sqrt(1 - w) s_b) / sd``
with independent voxel weights in each space and ``w`` uniform in
``Design.mixture_range``. ``w`` is space a's share of the signal variance (up
to the sample correlation of ``s_a`` and ``s_b``: exactly when the two are
uncorrelated over the images). ``truth.tsv`` then gains a column
``mixture_share`` (``w``; empty for other voxels) and ``space`` reads ``a+b``.
Without mixtures nothing changes, random draws included.

fMRI-like cortex (the presets' model, calibrated at seed 0 so that ``p2v demo``'s ROI table
has the magnitudes and shape of the seed's Table 9.1; ``bench/demo_seeds.py`` reports other seeds):

- *SNR per ROI* (``Design.snr_by_roi``): single-trial SNR is log-uniform in a
  range of its own per ROI, low in V3/V4 and highest in the face and body
  areas, as the seed's % significant voxels suggest.
- *Baseline mixtures* (``Design.baseline_mix``): in ROIs where the seed finds ConvNet
  and Baseline equal (V1-V3, FFA, EBA, PPA), a network-driven voxel's signal
  is ``sqrt(1 - m) * layer + sqrt(m) * baseline`` with ``m`` the ROI's share
  and the baseline the ROI's own (Gabor energy early, the preferred category
  late), so both models explain part of it; in V4, LO and OFA ``m`` is small
  and only the network explains most of the signal. ``truth.tsv``'s
  ``space`` stays the layer (the share is in ``study.json``'s design).
- *Unexplained tuning* (``Design.feature_share``): real voxels repeat far
  better than any model predicts them. Only that share of a signal voxel's
  image-locked variance comes from its source; the rest is image-locked too
  (it repeats, so the voxel passes the stationarity filter and has a high
  noise ceiling) but is a random function of the image that no candidate
  space spans. This, not the noise level, is what keeps the seed's % explained
  variance at 4-20% while 16-69% of repeatable voxels are significant. With
  ``feature_share_shape`` k > 0 each voxel draws its share from a Gamma(k)
  with the ROI's mean (clipped at 1): a few well and many poorly explained
  voxels, as in real ROIs.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from encoding.study import Categories, Study
from synthetic_fmri.design import FMRI_LIKE, PRESETS, Design  # noqa: F401  (the presets, re-exported)
from synthetic_fmri.layout import Layout, cortex_layout
from synthetic_fmri.streaming import (
    StreamedFeatures,
    draw_weights,
    feature_moments,
    fill_streamed,
    presentations,
    presentations_streamed,
    project,
)


@dataclass
class SourceSpace:
    """A feature space that can drive voxels.

    ``features`` is (N_train + N_test, p), training images first (an array, a
    memory map, or a :class:`~synthetic_fmri.streaming.StreamedFeatures`: computed a block of images at a
    time); ``shape`` the per-image activation shape: (C, H, W) for a conv
    map (weights become spatially local), (p,) otherwise.
    """

    features: np.ndarray
    shape: tuple[int, ...]

    @property
    def is_map(self) -> bool:
        return len(self.shape) == 3 and self.shape[1] * self.shape[2] > 1


# Which category each category-driven ROI prefers: the first of these names present.
CATEGORY_PREFERENCE = {
    "OFA": ("face",),
    "FFA": ("face",),
    "EBA": ("body", "person"),
    "PPA": ("building", "outdoor", "indoor", "scene", "place"),
}


def layer_for_roi(roi_index: int, n_rois: int, n_layers: int, rng: np.random.Generator) -> int:
    """Draw the layer (0-based) that drives a voxel of ROI ``roi_index``.

    The mean layer rises linearly from the first layer (V1) to the last (PPA);
    voxels scatter around it by about one layer.
    """
    mean = roi_index * (n_layers - 1) / max(n_rois - 1, 1)
    return int(np.clip(np.rint(mean + rng.normal(0.0, 0.6)), 0, n_layers - 1))


def _assign_sources(
    layout: Layout, layers: list[str], design: Design, has_gabor: bool, category_names: list[str] | None,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kind, source space and SNR of every voxel (the ground truth)."""
    n = layout.n_voxels
    kind = rng.choice(
        ["signal", "noise", "nonstationary"],
        size=n,
        p=[1 - design.share_noise - design.share_nonstationary, design.share_noise, design.share_nonstationary],
    ).astype(object)
    space = np.empty(n, dtype=object)
    rois = list(design.rois)
    for v in range(n):
        roi = layout.roi[v]
        u = rng.random()
        g = design.gabor_share.get(roi, 0.0) if has_gabor else 0.0
        c = design.category_share.get(roi, 0.0) if category_names and _preferred(roi, category_names) else 0.0
        if u < g:
            space[v] = "gabor"
        elif u < g + c:
            space[v] = "categories"
        else:
            space[v] = layers[layer_for_roi(rois.index(roi), len(rois), len(layers), rng)]
    lo, hi = np.log(design.snr_range[0]), np.log(design.snr_range[1])
    snr = np.exp(rng.uniform(lo, hi, size=n))
    for roi, (a, b) in design.snr_by_roi.items():
        in_roi = layout.roi == roi
        snr[in_roi] = np.exp(rng.uniform(np.log(a), np.log(b), size=int(in_roi.sum())))
    space[kind == "noise"] = ""
    snr[kind == "noise"] = 0.0
    return kind, space, snr


def _preferred(roi: str, names: list[str]) -> str | None:
    for candidate in CATEGORY_PREFERENCE.get(roi, ()):
        if candidate in names:
            return candidate
    return None


def _source_signals(source: SourceSpace, n_voxels: int, rng: np.random.Generator, chunk: int = 64) -> np.ndarray:
    """Noise-free responses (N, n_voxels) of voxels driven by ``source``, unit variance, weighted as
    :func:`synthetic_fmri.streaming.draw_weights` draws (spatially local on a conv map, sparse on a dense space)."""
    features = source.features
    n, p = features.shape
    mean, sd = feature_moments(features)
    weights = draw_weights(source.shape, p, n_voxels, source.is_map, rng)
    signals = np.empty((n, n_voxels))
    for start in range(0, n, chunk):
        rows = features[start : start + chunk]
        signals[start : start + len(rows)] = project(rows, mean, sd, weights)
    return _standardise(signals)


def _category_signals(labels: np.ndarray, preferred: int, n_voxels: int, rng: np.random.Generator) -> np.ndarray:
    """Voxels preferring category ``preferred``: weight 1 on it, small weights on the rest."""
    weights = rng.normal(0.0, 0.15, size=(labels.shape[1], n_voxels))
    weights[preferred] = rng.uniform(0.8, 1.2, n_voxels)
    return _standardise(labels.astype(np.float64) @ weights)


def _standardise(signals: np.ndarray) -> np.ndarray:
    sd = signals.std(0, keepdims=True)
    sd[sd == 0] = 1.0
    return (signals - signals.mean(0, keepdims=True)) / sd


def _mix_sources(spaces: Mapping[str, SourceSpace], design: Design, kind, space, signal,
                 rng: np.random.Generator) -> np.ndarray:
    """Make ``design.mixture_share`` of the non-noise voxels two-space mixtures, in place; their shares ``w`` (NaN elsewhere)."""
    pair = design.mixture_spaces
    if pair is None or len(pair) != 2 or pair[0] == pair[1] or any(p not in spaces for p in pair):
        raise ValueError(f"mixture_spaces must name two different spaces of {list(spaces)}, got {pair!r}")
    lo, hi = design.mixture_range
    if not 0 <= lo <= hi <= 1:
        raise ValueError(f"mixture_range must lie within [0, 1], got {design.mixture_range!r}")
    members = np.flatnonzero((kind != "noise") & (rng.random(len(kind)) < design.mixture_share))
    w = rng.uniform(lo, hi, len(members))
    if len(members):
        s_a = _source_signals(spaces[pair[0]], len(members), rng)
        s_b = _source_signals(spaces[pair[1]], len(members), rng)
        signal[:, members] = _standardise(np.sqrt(w) * s_a + np.sqrt(1 - w) * s_b)
        space[members] = f"{pair[0]}+{pair[1]}"
    share = np.full(len(kind), np.nan)
    share[members] = w
    return share

def _mix_baselines(signal, space, layout, layers, design, spaces, categories, names, rng, dominant, share_of) -> None:
    """In place: network-driven voxels of ROIs in ``design.baseline_mix`` take that share of their variance
    from the ROI's baseline (the preferred category where the ROI has one, else Gabor energy); ``dominant`` and
    ``share_of`` (the source giving most of a voxel's signal, and its share) follow."""
    labels = None if categories is None else np.concatenate([categories.train, categories.test])
    for roi, share in design.baseline_mix.items():
        members = np.flatnonzero((layout.roi == roi) & np.isin(space, layers))
        if len(members) == 0 or share <= 0:
            continue
        preferred = _preferred(roi, names) if names else None
        if preferred is not None and labels is not None:
            base, base_name = _category_signals(labels, names.index(preferred), len(members), rng), "categories"
        elif "gabor" in spaces:
            base, base_name = _source_signals(spaces["gabor"], len(members), rng), "gabor"
        else:
            continue
        signal[:, members] = _standardise(np.sqrt(1 - share) * signal[:, members] + np.sqrt(share) * base)
        if share > 0.5:
            dominant[members] = base_name
        share_of[members] = max(share, 1 - share)


_REPLICATE_STREAM = 1  # np.random.default_rng([seed, 1]) draws the independent test replicate


@dataclass
class Replicated:
    """A synthetic study and a second, independent test session: the same test images and voxels (the same
    noise-free responses), new noise. Scoring on it what was selected on ``study.responses_test`` measures
    selection bias (``bench/selection_bias.py``)."""

    study: Study
    responses_test_replicate: np.ndarray | None  # float32 (repeats_test, N_test, V); None without test_replicate
    # (N_test, V) float64: each test image's expected response, E[presentation | image] (``snr * signal``; a
    # non-stationary voxel's tuning moves between presentations, so its expectation is its mean over the images)
    expected_test: np.ndarray | None = None


def simulate_study(
    spaces: Mapping[str, SourceSpace | np.ndarray],
    stimuli_train: np.ndarray,
    stimuli_test: np.ndarray,
    design: Design,
    seed: int = 0,
    categories: Categories | None = None,
    layers: list[str] | None = None,
    name: str = "synthetic",
    subject: str = "sim01",
    layout: Layout | None = None,
) -> Study:
    """Build a synthetic :class:`~encoding.study.Study` driven by ``spaces`` (see :func:`simulate_replicated`)."""
    return simulate_replicated(spaces, stimuli_train, stimuli_test, design, seed, categories, layers, name, subject,
                               test_replicate=False, layout=layout).study


def simulate_replicated(
    spaces: Mapping[str, SourceSpace | np.ndarray],
    stimuli_train: np.ndarray,
    stimuli_test: np.ndarray,
    design: Design,
    seed: int = 0,
    categories: Categories | None = None,
    layers: list[str] | None = None,
    name: str = "synthetic",
    subject: str = "sim01",
    test_replicate: bool = True,
    layout: Layout | None = None,
) -> Replicated:
    """Build a synthetic :class:`~encoding.study.Study` driven by ``spaces``.

    Parameters
    ----------
    spaces : mapping of name -> SourceSpace (or a plain (N, p) array)
        Candidate sources, N = N_train + N_test, training images first. The
        names ``"gabor"`` and ``"categories"`` are the baselines; every other
        name is a network layer, and ``layers`` (default: their order in
        ``spaces``) orders them along the hierarchy.
    stimuli_train, stimuli_test : uint8 (N, H, W, 3)
    design : Design
    categories : Categories, optional
        Per-image labels; category voxels (FFA/EBA/PPA) need them, and they are
        written to the study's ``categories.tsv``.
    seed : int
        Everything random flows from ``np.random.default_rng(seed)``; the test replicate from
        ``np.random.default_rng([seed, 1])``, so the study is the same with or without it.
    test_replicate : bool
        Also draw :attr:`Replicated.responses_test_replicate` (else it is None).
    layout : Layout, optional
        Where the voxels sit (default: the flat synthetic sheet of ``design``'s ROIs); a surface layout
        (:func:`synthetic_fmri.surface_layout.fsaverage_layout`) makes a surface study.
    """
    spaces, layers = _checked_spaces(spaces, layers, len(stimuli_train) + len(stimuli_test))
    n_train = len(stimuli_train)
    rng = np.random.default_rng(seed)
    layout = layout or cortex_layout(design.voxels_per_roi, tuple(design.rois))
    names = list(categories.names) if categories is not None else None
    kind, space, snr = _assign_sources(layout, layers, design, "gabor" in spaces, names, rng)
    signal = _voxel_signals(spaces, categories, layout, space, rng)
    mixture = _mix_sources(spaces, design, kind, space, signal, rng) if design.mixture_share > 0 else None
    dominant, share_of = _dominant_sources(kind, space, mixture, design)
    if design.baseline_mix:
        _mix_baselines(signal, space, layout, layers, design, spaces, categories, names, rng, dominant, share_of)
    _add_unexplained(signal, share_of, layout, kind, design, rng)
    # a streamed study (too large to hold twice) writes its presentations block by block: the same numbers
    draw = presentations_streamed if any(isinstance(s.features, StreamedFeatures) for s in spaces.values()) \
        else presentations
    responses_train = draw(signal[:n_train], kind, snr, design.repeats_train, rng)
    responses_test = draw(signal[n_train:], kind, snr, design.repeats_test, rng)
    replicate = None
    if test_replicate:
        # its own stream, drawn after everything else: the study is the same with or without it
        replicate = draw(signal[n_train:], kind, snr, design.repeats_test,
                         np.random.default_rng([seed, _REPLICATE_STREAM]))
    truth = {"voxel": np.arange(layout.n_voxels), "kind": kind, "space": space, "snr": snr,
             "stationary": kind != "nonstationary", "dominant": dominant, "dominant_share": share_of}
    if mixture is not None:
        truth["mixture_share"] = mixture
    voxels = _voxel_table(layout, truth)
    surface = {"mesh": layout.mesh} if layout.mesh is not None else {}
    study = Study(
        name=name,
        subject=subject,
        rois=list(design.rois),
        stimuli_train=np.asarray(stimuli_train, dtype=np.uint8),
        stimuli_test=np.asarray(stimuli_test, dtype=np.uint8),
        responses_train=responses_train,
        responses_test=responses_test,
        voxels=voxels,
        categories=categories,
        truth=truth,
        mask=None if surface else _mask_image(layout),
        metadata={**surface, "synthetic": True, "seed": seed, "design": _design_metadata(design), "layers": layers},
    )
    return Replicated(study, replicate, _expected_test(signal[n_train:], kind, snr))


def _checked_spaces(spaces, layers: list[str] | None, n_images: int) -> tuple[dict[str, SourceSpace], list[str]]:
    """``spaces`` as :class:`SourceSpace` objects with one row per image, and the network layers in order."""
    spaces = {k: v if isinstance(v, SourceSpace) else SourceSpace(np.asarray(v), (np.asarray(v).shape[1],))
              for k, v in spaces.items()}
    layers = layers or [k for k in spaces if k not in ("gabor", "categories")]
    if not layers:
        raise ValueError("simulate_study needs at least one network layer among the spaces")
    for space_name, src in spaces.items():
        if src.features.shape[0] != n_images:
            raise ValueError(f"space {space_name} has {src.features.shape[0]} rows, expected {n_images}")
    return spaces, layers


def _voxel_signals(spaces: Mapping[str, SourceSpace], categories: Categories | None, layout: Layout,
                  space: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, V) image-locked signals, unit variance: each voxel's from its source space (``space``), a
    category voxel's from its ROI's preferred category; noise voxels 0. Streamed spaces
    (:class:`~synthetic_fmri.streaming.StreamedFeatures`) are projected together, block by block, after every
    weight is drawn: the same numbers, the features of one block of images held at a time."""
    names = list(categories.names) if categories is not None else None
    signal = np.zeros((len(next(iter(spaces.values())).features), layout.n_voxels))
    streamed = []  # (features, members, weights) of the streamed spaces, projected after the loop
    for space_name in list(spaces) + (["categories"] if categories is not None else []):
        members = np.flatnonzero(space == space_name)
        if len(members) == 0:
            continue
        if space_name == "categories" and space_name not in spaces:
            labels = np.concatenate([categories.train, categories.test])
            for roi in np.unique(layout.roi[members]):
                sub = members[layout.roi[members] == roi]
                preferred = names.index(_preferred(roi, names))
                signal[:, sub] = _category_signals(labels, preferred, len(sub), rng)
        elif isinstance(spaces[space_name].features, StreamedFeatures):  # its weights now, in the rng's order
            source = spaces[space_name]
            streamed.append((source.features, members,
                             draw_weights(source.shape, source.features.shape[1], len(members), source.is_map, rng)))
        else:
            signal[:, members] = _source_signals(spaces[space_name], len(members), rng)
    fill_streamed(signal, streamed)  # every streamed space in two passes over the images
    for _, members, _ in streamed:
        signal[:, members] = _standardise(np.take(signal, members, axis=1))  # C order, as _source_signals has it
    return signal


def _dominant_sources(kind: np.ndarray, space: np.ndarray, mixture: np.ndarray | None,
                      design: Design) -> tuple[np.ndarray, np.ndarray]:
    """The source that gives each voxel most of its image-locked variance, and its share (truth.tsv's
    ``dominant``, ``dominant_share``), before the baselines and the unexplained share are mixed in."""
    dominant = space.copy()
    share_of = np.where(kind == "noise", np.nan, 1.0)
    if mixture is not None:
        mixed = np.isfinite(mixture)
        pair = np.array(design.mixture_spaces, dtype=object)
        dominant[mixed] = np.where(mixture[mixed] >= 0.5, pair[0], pair[1])
        share_of[mixed] = np.maximum(mixture[mixed], 1 - mixture[mixed])
    return dominant, share_of


def _add_unexplained(signal: np.ndarray, share_of: np.ndarray, layout: Layout, kind: np.ndarray, design: Design,
                     rng: np.random.Generator) -> None:
    """Per ROI of ``design.feature_share``, mix image-locked variance that no space explains into the signal
    (in place; the share drawn per voxel from a gamma when ``feature_share_shape`` > 0)."""
    n_images = signal.shape[0]
    for roi, share in design.feature_share.items():
        members = np.flatnonzero((layout.roi == roi) & (kind != "noise"))
        unexplained = rng.standard_normal((n_images, len(members)))  # image-locked, outside every space
        k = design.feature_share_shape
        share = np.minimum(rng.gamma(k, share / k, len(members)), 1.0) if k > 0 else share
        signal[:, members] = _standardise(np.sqrt(share) * signal[:, members] + np.sqrt(1 - share) * unexplained)
        share_of[members] *= share


def _expected_test(signal_test: np.ndarray, kind: np.ndarray, snr: np.ndarray) -> np.ndarray:
    """Each test image's expected response, E[presentation | image]; a non-stationary voxel's is its mean."""
    expected = signal_test * snr
    nonstat = kind == "nonstationary"
    expected[:, nonstat] = expected[:, nonstat].mean(0)
    return expected


def _voxel_table(layout: Layout, truth: dict) -> dict[str, np.ndarray]:
    """voxels.tsv's columns; on a surface, ``hemi`` and ``vertex`` (also added to ``truth``) replace i, j, k."""
    voxels = {"voxel": np.arange(layout.n_voxels), "roi": layout.roi, "x": layout.x, "y": layout.y}
    if layout.mesh is not None:
        for table in (voxels, truth):
            table.update(hemi=layout.hemi, vertex=layout.vertex)
    else:
        voxels.update(i=layout.ijk[:, 0], j=layout.ijk[:, 1], k=layout.ijk[:, 2])
    return voxels


def _mask_image(layout: Layout):
    """The volume layout's mask, 2 mm voxels."""
    import nibabel as nib

    mask = np.zeros(layout.volume_shape, dtype=np.uint8)
    mask[tuple(layout.ijk.T)] = 1
    return nib.Nifti1Image(mask, affine=np.diag([2.0, 2.0, 2.0, 1.0]))


def _design_metadata(design: Design) -> dict:
    """study.json's ``design``: the design's fields as JSON (the mixture fields only when it mixes, as before)."""
    return {k: (list(v) if isinstance(v, tuple) else dict(v) if isinstance(v, Mapping) else v)
            for k, v in design.__dict__.items() if design.mixture_share > 0 or not k.startswith("mixture_")}
