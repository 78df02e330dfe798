"""``p2v simulate``: a synthetic study on the embedded natural images.

Voxels are driven by the seven AlexNet layers (seeded random weights unless
others are given), Gabor wavelet energy in early ROIs and category indicators
in FFA/OFA/EBA/PPA. ``space`` places the voxels: ``"sheet"`` (the flat synthetic sheet of
:mod:`synthetic_fmri.layout`, with a mask volume) or ``"fsaverage5"`` (vertices of both hemispheres of the
real cortex, :mod:`synthetic_fmri.surface_layout`: a surface study). The network's activations are streamed to temporary memory
maps (a conv1 layer of 1386 images is about 1 GB) and deleted afterwards; above :data:`STREAM_ABOVE_BYTES` of them
(``nsd``: 10,000 images, 20 GB) they are never stored: a block of images is run through the network when the
generator reads it (twice: moments, then projections; :mod:`synthetic_fmri.streaming`). The step prints its wall
time and peak resident memory and records them in ``study.json`` (``seconds``, ``peak_rss_mib``, ``streamed``).
"""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from encoding.base.errors import InputError
from encoding.base.hardware import peak_rss_mib
from encoding.study import Categories, save_study
from features.stimuli import study_stimuli
from synthetic_fmri.generator import (
    PRESETS,
    Design,
    Replicated,
    SourceSpace,
    simulate_replicated,
)
from synthetic_fmri.streaming import FeatureStream

#: Above this many bytes of float32 network activations (all images, all layers) the voxels' sources are streamed,
#: not held in memory maps: ``paper``'s 1386 images are 2.7 GB (held), ``nsd``'s 10,000 are 20 GB (streamed).
STREAM_ABOVE_BYTES = 4 << 30
STREAM_BLOCK = 128  # images per streamed block: a multiple of the generator's chunks and of the network's batch
ALEXNET_VALUES = 493_184  # float32 values per image of AlexNet's seven layers (224 x 224 input, whatever the weights)


def streams(design: Design) -> bool:
    """Whether :func:`design_study` streams the design's network activations by default (they would exceed
    :data:`STREAM_ABOVE_BYTES`)."""
    return (design.n_train + design.n_test) * ALEXNET_VALUES * 4 > STREAM_ABOVE_BYTES


def network_sources(images: np.ndarray, workdir: Path, weights: str = "random", seed: int = 0,
                    device: str = "cpu", batch_size: int = 32) -> tuple[dict[str, SourceSpace], dict]:
    """AlexNet's seven layers for ``images``, as memory-mapped SourceSpaces under ``workdir``."""
    from features.convnet import load_convnet
    from features.extract import extract_arrays

    net = load_convnet("alexnet", weights=weights, seed=seed, device=device)
    maps = {}
    for layer in net.layers:
        shape = tuple(net.layer_shapes[layer])
        maps[layer] = np.lib.format.open_memmap(
            workdir / f"{layer}.npy", mode="w+", dtype=np.float32, shape=(len(images), int(np.prod(shape)))
        )
    row = 0
    for batch in tqdm(extract_arrays(images, net, batch_size=batch_size), desc="alexnet (voxel sources)",
                      total=-(-len(images) // batch_size), unit="batch"):
        n = len(next(iter(batch.values())))
        for layer, values in batch.items():
            maps[layer][row : row + n] = values
        row += n
    sources = {layer: SourceSpace(maps[layer], tuple(net.layer_shapes[layer])) for layer in net.layers}
    return sources, dict(net.weights_info)


def streamed_network_sources(images: np.ndarray, weights: str = "random", seed: int = 0, device: str = "cpu",
                             batch_size: int = 32, block: int = STREAM_BLOCK,
                             exact: bool = False) -> tuple[dict[str, SourceSpace], dict]:
    """AlexNet's seven layers for ``images`` as streamed SourceSpaces: nothing stored, each block of ``block``
    images run through the network (in batches of ``batch_size``, as :func:`network_sources` runs them) whenever
    the generator reads it. The features equal :func:`network_sources`' row for row (``block`` is a multiple of
    ``batch_size``); the voxels' signals equal the held path's to float rounding, or bit for bit with ``exact``
    (:class:`~synthetic_fmri.streaming.FeatureStream`; ~4x slower on AlexNet)."""
    from features.convnet import load_convnet
    from features.extract import extract_arrays

    if block % batch_size:
        raise ValueError(f"block ({block}) must be a multiple of batch_size ({batch_size})")
    net = load_convnet("alexnet", weights=weights, seed=seed, device=device)
    shapes = {layer: tuple(net.layer_shapes[layer]) for layer in net.layers}
    bar = tqdm(desc="alexnet (voxel sources, streamed: moments, then projections)", total=2 * len(images),
               unit="img")

    def compute(start: int, stop: int) -> dict[str, np.ndarray]:
        out = {layer: np.empty((stop - start, int(np.prod(shape))), np.float32) for layer, shape in shapes.items()}
        row = 0
        for batch in extract_arrays(images[start:stop], net, batch_size=batch_size):
            n = len(next(iter(batch.values())))
            for layer, values in batch.items():
                out[layer][row : row + n] = values
            row += n
        bar.update(stop - start)
        if bar.n >= bar.total:
            bar.close()
        return out

    stream = FeatureStream(compute, shapes, len(images), block=block, exact=exact)
    return {layer: SourceSpace(stream.space(layer), shape) for layer, shape in shapes.items()}, dict(net.weights_info)


SPACES = ("sheet", "fsaverage5")


def simulate_preset(preset: str = "small", seed: int = 0, out: str | Path = "study", weights: str = "random",
                    device: str = "cpu", force: bool = False, space: str = "sheet") -> Path:
    """Simulate the preset's study on the embedded stimuli and write it to ``out``."""
    suffix = "" if space == "sheet" else f"-{space}"
    return simulate_design(PRESETS[preset], seed=seed, out=out, weights=weights, device=device, force=force,
                           name=f"synthetic-{preset}-seed{seed}{suffix}", preset=preset, space=space)


def simulate_design(design: Design, seed: int = 0, out: str | Path = "study", weights: str = "random",
                    device: str = "cpu", force: bool = False, name: str | None = None,
                    preset: str | None = None, space: str = "sheet", stream: bool | None = None) -> Path:
    """Simulate a study of any :class:`Design` on the embedded stimuli and write it to ``out``; ``stream`` as in
    :func:`design_study`. ``study.json`` gains the step's ``seconds``, ``peak_rss_mib`` (this process's peak
    resident memory, the writing included) and ``streamed``."""
    start = time.perf_counter()
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if space not in SPACES:
        raise InputError(f"--space must be one of {', '.join(SPACES)}, got {space!r}")
    layout = None
    if space != "sheet":  # before the network runs: a missing nilearn is one line, not minutes later
        from synthetic_fmri.surface_layout import fsaverage_layout

        layout = fsaverage_layout(design.voxels_per_roi, tuple(design.rois), mesh=space)
    with tempfile.TemporaryDirectory(prefix="p2v-sim-", dir=out.parent if out.parent.exists() else None) as work:
        streamed = streams(design) if stream is None else bool(stream)
        study = design_study(design, seed, Path(work), weights=weights, device=device, name=name, layout=layout,
                             preset=preset, stream=streamed).study
        if study.metadata["voxel_sources"]["weights"].get("kind") == "random":
            print(f"note: voxels are driven by AlexNet with seeded random weights (seed {seed}), not ImageNet weights")
        resources = {}

        def record_resources(directory: Path) -> None:
            """After the arrays are written: the step's time and peak memory, appended to study.json."""
            resources.update(seconds=round(time.perf_counter() - start, 1), peak_rss_mib=round(peak_rss_mib(), 1),
                             streamed=streamed)
            meta = json.loads((directory / "study.json").read_text())
            (directory / "study.json").write_text(json.dumps({**meta, **resources}, indent=2) + "\n")

        save_study(study, out, force=force, write_more=record_resources)
    kinds, counts = np.unique(study.truth["kind"], return_counts=True)
    print(f"wrote {out}: {study.n_train} train x {design.repeats_train} and {study.n_test} test x "
          f"{design.repeats_test} presentations, {study.n_voxels} voxels "
          f"({', '.join(f'{c} {k}' for k, c in zip(kinds, counts))})")
    print(f"simulate: {resources['seconds']:.1f} s, peak resident memory {resources['peak_rss_mib']:.0f} MiB"
          f"{' (network activations streamed)' if streamed else ''}")
    return out


def design_study(design: Design, seed: int, workdir: Path, weights: str = "random", device: str = "cpu",
                 name: str | None = None, layout=None, preset: str | None = None,
                 test_replicate: bool = False, stream: bool | None = None) -> Replicated:
    """The study :func:`simulate_design` writes, in memory, with the generator's ground truth beside it
    (:class:`~synthetic_fmri.generator.Replicated`: each test image's expected response, and with
    ``test_replicate`` a second test session). The network's activations are memory maps under ``workdir``, or
    with ``stream`` (default: when they would exceed :data:`STREAM_ABOVE_BYTES`) computed a block of images at a
    time and never stored (:func:`streamed_network_sources`: the same study to float rounding, in two network
    passes)."""
    from features.gabor import GaborPyramid

    train, test = study_stimuli(design.n_train, design.n_test, size=design.image_size, seed=seed)
    images = np.concatenate([train.images, test.images])
    categories = Categories(names=list(train.names), train=train.labels, test=test.labels)
    n_train = len(train.images)
    del train, test  # their images live on in ``images`` (the study's stimuli are views of it)
    if streams(design) if stream is None else stream:
        sources, weights_info = streamed_network_sources(images, weights=weights, seed=seed, device=device)
    else:
        sources, weights_info = network_sources(images, workdir, weights=weights, seed=seed, device=device)
    gabor = GaborPyramid.from_preset("small", image_size=design.image_size, device=device)
    gabor_features = np.concatenate([gabor(images[i : i + 64]).cpu().numpy() for i in range(0, len(images), 64)])
    sources["gabor"] = SourceSpace(gabor_features, (gabor_features.shape[1],))
    replicated = simulate_replicated(
        sources, images[:n_train], images[n_train:], design, seed=seed, categories=categories,
        layers=[k for k in sources if k != "gabor"], name=name or f"synthetic-seed{seed}", layout=layout,
        test_replicate=test_replicate,
    )
    replicated.study.metadata.update({
        "preset": preset,
        "voxel_sources": {"network": "alexnet", "weights": weights_info, "gabor": gabor.config()},
    })
    return replicated
