"""``p2v simulate``: a synthetic study on the embedded natural images.

Voxels are driven by the seven AlexNet layers (seeded random weights unless
others are given), Gabor wavelet energy in early ROIs and category indicators
in FFA/OFA/EBA/PPA. ``space`` places the voxels: ``"sheet"`` (the flat synthetic sheet of
:mod:`synthetic_fmri.layout`, with a mask volume) or ``"fsaverage5"`` (vertices of both hemispheres of the
real cortex, :mod:`synthetic_fmri.surface_layout`: a surface study). The network's activations are streamed to temporary memory
maps (a conv1 layer of 1386 images is about 1 GB) and deleted afterwards.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from encoding.base.errors import InputError
from encoding.study import Categories, save_study
from features.stimuli import study_stimuli
from synthetic_fmri.generator import PRESETS, Design, Replicated, SourceSpace, simulate_replicated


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


SPACES = ("sheet", "fsaverage5")


def simulate_preset(preset: str = "small", seed: int = 0, out: str | Path = "study", weights: str = "random",
                    device: str = "cpu", force: bool = False, space: str = "sheet") -> Path:
    """Simulate the preset's study on the embedded stimuli and write it to ``out``."""
    suffix = "" if space == "sheet" else f"-{space}"
    return simulate_design(PRESETS[preset], seed=seed, out=out, weights=weights, device=device, force=force,
                           name=f"synthetic-{preset}-seed{seed}{suffix}", preset=preset, space=space)


def simulate_design(design: Design, seed: int = 0, out: str | Path = "study", weights: str = "random",
                    device: str = "cpu", force: bool = False, name: str | None = None,
                    preset: str | None = None, space: str = "sheet") -> Path:
    """Simulate a study of any :class:`Design` on the embedded stimuli and write it to ``out``."""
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
        study = design_study(design, seed, Path(work), weights=weights, device=device, name=name, layout=layout,
                             preset=preset).study
        if study.metadata["voxel_sources"]["weights"].get("kind") == "random":
            print(f"note: voxels are driven by AlexNet with seeded random weights (seed {seed}), not ImageNet weights")
        save_study(study, out, force=force)
    kinds, counts = np.unique(study.truth["kind"], return_counts=True)
    print(f"wrote {out}: {study.n_train} train x {design.repeats_train} and {study.n_test} test x "
          f"{design.repeats_test} presentations, {study.n_voxels} voxels "
          f"({', '.join(f'{c} {k}' for k, c in zip(kinds, counts))})")
    return out


def design_study(design: Design, seed: int, workdir: Path, weights: str = "random", device: str = "cpu",
                 name: str | None = None, layout=None, preset: str | None = None,
                 test_replicate: bool = False) -> Replicated:
    """The study :func:`simulate_design` writes, in memory, with the generator's ground truth beside it
    (:class:`~synthetic_fmri.generator.Replicated`: each test image's expected response, and with
    ``test_replicate`` a second test session). The network's activations are memory maps under ``workdir``."""
    from features.gabor import GaborPyramid

    train, test = study_stimuli(design.n_train, design.n_test, size=design.image_size, seed=seed)
    images = np.concatenate([train.images, test.images])
    sources, weights_info = network_sources(images, workdir, weights=weights, seed=seed, device=device)
    gabor = GaborPyramid.from_preset("small", image_size=design.image_size, device=device)
    gabor_features = np.concatenate([gabor(images[i : i + 64]).cpu().numpy() for i in range(0, len(images), 64)])
    sources["gabor"] = SourceSpace(gabor_features, (gabor_features.shape[1],))
    categories = Categories(names=list(train.names), train=train.labels, test=test.labels)
    replicated = simulate_replicated(
        sources, train.images, test.images, design, seed=seed, categories=categories,
        layers=[k for k in sources if k != "gabor"], name=name or f"synthetic-seed{seed}", layout=layout,
        test_replicate=test_replicate,
    )
    replicated.study.metadata.update({
        "preset": preset,
        "voxel_sources": {"network": "alexnet", "weights": weights_info, "gabor": gabor.config()},
    })
    return replicated
