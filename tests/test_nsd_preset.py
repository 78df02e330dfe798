"""The ``nsd`` preset (the Natural Scenes Dataset's shape) and the streamed generation it runs on.

Nothing here runs the full preset: its streamed path is checked on miniatures of it (the nsd shape, 3 and 3
presentations, a few hundred images, tens of voxels per ROI) against the in-memory path on the same design.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from encoding.base.errors import InputError
from encoding.study import Categories, load_study
from synthetic_fmri.design import FMRI_LIKE, PRESETS
from synthetic_fmri.generator import SourceSpace, simulate_replicated
from synthetic_fmri.layout import cortex_layout
from synthetic_fmri.streaming import (
    FeatureStream,
    StreamedFeatures,
    draw_weights,
    presentations,
    presentations_streamed,
    project,
    project_fast,
)

NSD = PRESETS["nsd"]


def miniature(n_train: int = 200, n_test: int = 40, voxels_per_roi: int = 12, **changes):
    """The nsd preset scaled down: the same presentations and cortex, fewer images and voxels."""
    return dataclasses.replace(NSD, n_train=n_train, n_test=n_test, voxels_per_roi=voxels_per_roi, image_size=16,
                               **changes)


def test_the_preset_has_the_nsd_numbers():
    assert (NSD.n_train, NSD.n_test, NSD.repeats_train, NSD.repeats_test) == (9000, 1000, 3, 3)
    assert cortex_layout(NSD.voxels_per_roi, tuple(NSD.rois)).n_voxels == 15705 == 9 * 1745
    assert NSD.image_size == PRESETS["paper"].image_size == PRESETS["small"].image_size
    for key, value in FMRI_LIKE.items():  # small's fMRI-like cortex
        assert getattr(NSD, key) == value == getattr(PRESETS["small"], key)


def test_the_cli_takes_preset_nsd():
    from p2v.cli import build_parser

    args = build_parser().parse_args(["simulate", "--preset", "nsd", "--out", "S"])
    assert args.preset == "nsd" and args.func.__module__ == "p2v.commands.simulate"


def test_only_nsd_streams_by_default():
    from features.convnet import load_convnet
    from p2v.simulate import ALEXNET_VALUES, streams

    net = load_convnet("alexnet", weights="random", seed=0)
    assert sum(int(np.prod(s)) for s in net.layer_shapes.values()) == ALEXNET_VALUES
    assert {name: streams(d) for name, d in PRESETS.items()} == {"paper": False, "small": False, "tiny": False,
                                                                "nsd": True}


def test_the_demo_refuses_nsd_before_writing(tmp_path):
    from p2v.demo import run_demo

    with pytest.raises(InputError, match="p2v simulate --preset nsd"):
        run_demo(out=tmp_path / "D", preset="nsd")
    assert not (tmp_path / "D").exists()


# ---------------------------------------------------------------- the generator, streamed vs in memory

SHAPES = {"conv1": (4, 6, 6), "conv2": (8, 3, 3), "fc6": (50,)}


def _features(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    return {k: rng.random((n, int(np.prod(s)))).astype(np.float32) for k, s in SHAPES.items()}


def _generate(design, streamed: bool, block: int = 128, exact: bool = True):
    n = design.n_train + design.n_test
    features = _features(n)
    computed = []

    def compute(start, stop):
        computed.append((start, stop))
        return {k: v[start:stop].copy() for k, v in features.items()}

    stream = FeatureStream(compute, SHAPES, n, block=block, exact=exact)
    spaces = {k: SourceSpace(stream.space(k) if streamed else features[k], s) for k, s in SHAPES.items()}
    spaces["gabor"] = SourceSpace(np.random.default_rng(8).random((n, 30)).astype(np.float32), (30,))
    rng = np.random.default_rng(9)
    labels = (rng.random((n, 4)) < 0.3).astype(np.uint8)
    cats = Categories(names=["face", "body", "building", "animal"], train=labels[: design.n_train],
                      test=labels[design.n_train :])
    images = rng.integers(0, 255, size=(n, 8, 8, 3), dtype=np.uint8)
    result = simulate_replicated(spaces, images[: design.n_train], images[design.n_train :], design, seed=5,
                                 categories=cats, layers=list(SHAPES), test_replicate=True)
    return result, computed


def _assert_same(a, b, exact: bool = True):
    """Bit for bit, or (not ``exact``) to float rounding: the float32 responses within a few of their ulps."""
    same = np.array_equal if exact else (lambda x, y: np.allclose(x, y, rtol=1e-6, atol=1e-6))
    for name in ("responses_train", "responses_test"):
        x, y = getattr(a.study, name), getattr(b.study, name)
        assert x.dtype == y.dtype == np.float32 and x.shape == y.shape
        assert same(x, y), name
    assert same(a.responses_test_replicate, b.responses_test_replicate)
    assert np.array_equal(a.expected_test, b.expected_test) if exact else \
        np.allclose(a.expected_test, b.expected_test, rtol=1e-10, atol=1e-12)
    assert a.study.truth.keys() == b.study.truth.keys()
    for key, value in a.study.truth.items():  # the ground truth comes from the random stream alone: equal
        assert np.array_equal(value, b.study.truth[key], equal_nan=value.dtype.kind == "f"), key


def test_streamed_generation_equals_the_in_memory_one():
    design = miniature(n_train=300, n_test=60)  # 360 images: blocks of 128, 128 and a short one of 104
    streamed, computed = _generate(design, streamed=True)
    held, _ = _generate(design, streamed=False)
    _assert_same(streamed, held)
    # three layers, each block computed once per pass: the moments, then the projections
    assert computed == [(0, 128), (128, 256), (256, 360)] * 2
    assert (streamed.study.truth["kind"] == "nonstationary").any()  # the reshuffled presentations are checked
    assert streamed.study.responses_train.shape == (3, 300, 108)


def test_fast_streamed_projections_agree_to_rounding():
    """The default projections (matrix products) against the in-memory einsum: to rounding, not bit for bit."""
    design = miniature(n_train=300, n_test=60)
    fast, _ = _generate(design, streamed=True, exact=False)
    held, _ = _generate(design, streamed=False)
    _assert_same(fast, held, exact=False)
    assert not np.array_equal(fast.expected_test, held.expected_test)  # the fast path is in use


@pytest.mark.parametrize("shape", [(4, 6, 6), (192, 27, 27), (30,)])
def test_project_fast_is_project_to_rounding(shape):
    rng = np.random.default_rng(3)
    p = int(np.prod(shape))
    weights = draw_weights(shape, p, 40, len(shape) == 3, rng)
    rows = rng.random((10, p), dtype=np.float32)
    mean, sd = rows.mean(0), rows.std(0) + 0.1
    exact = project(rows, mean, sd, weights)
    assert np.allclose(project_fast(rows, mean, sd, weights, max_bytes=1000), exact, rtol=1e-12, atol=1e-12)


def test_a_streamed_mixture_reads_rows_and_still_agrees():
    """A two-space mixture reads a streamed space through ``features[a:b]`` (one space at a time)."""
    design = miniature(n_train=150, n_test=30, mixture_share=0.3, mixture_spaces=("conv2", "fc6"))
    streamed, _ = _generate(design, streamed=True)
    held, _ = _generate(design, streamed=False)
    _assert_same(streamed, held)
    assert np.isfinite(streamed.study.truth["mixture_share"]).sum() > 5


def test_streamed_features_read_like_the_array():
    features = _features(300)["conv2"]
    stream = FeatureStream(lambda a, b: {"conv2": features[a:b]}, {"conv2": SHAPES["conv2"]}, 300, block=128)
    rows = stream.space("conv2")
    assert isinstance(rows, StreamedFeatures) and rows.shape == features.shape and len(rows) == 300
    for a, b in [(0, 64), (100, 140), (120, 300), (250, 400), (0, 300), (299, 300), (300, 300)]:
        assert np.array_equal(rows[a:b], features[a:b]), (a, b)
    with pytest.raises(ValueError, match="multiple of 128"):
        FeatureStream(lambda a, b: {}, {}, 10, block=100)


@pytest.mark.parametrize("max_block_bytes", [1, 8 * 7 * 5, 1 << 25])
def test_streamed_presentations_draw_the_same_numbers(max_block_bytes):
    rng = np.random.default_rng(0)
    signal = rng.standard_normal((23, 7))
    kind = np.array(["signal", "nonstationary", "noise", "nonstationary", "signal", "signal", "noise"], dtype=object)
    snr = rng.uniform(0.5, 2, 7)
    a_rng, b_rng = np.random.default_rng(4), np.random.default_rng(4)
    a = presentations(signal, kind, snr, 3, a_rng)
    b = presentations_streamed(signal, kind, snr, 3, b_rng, max_block_bytes=max_block_bytes)
    assert a.dtype == b.dtype == np.float32 and np.array_equal(a, b)
    assert a_rng.random() == b_rng.random()  # both leave the stream where the next draw expects it


# ---------------------------------------------------------------- p2v simulate, streamed (AlexNet) vs held

def test_simulate_streamed_equals_held_and_records_its_resources(tmp_path):
    """The AlexNet-driven path on an nsd miniature: streamed (two network passes, nothing stored) and written,
    against the memory maps' study in memory (the network's features are the same: only the projections'
    rounding differs); study.json records the step's time and peak memory."""
    from p2v.simulate import design_study, simulate_design

    design = miniature(n_train=170, n_test=30, voxels_per_roi=8)  # 200 images: 2 blocks, a short batch at the end
    out = simulate_design(design, seed=1, out=tmp_path / "S", name="mini-nsd", preset="nsd", stream=True)
    held = design_study(design, 1, tmp_path, name="mini-nsd", preset="nsd", stream=False).study
    written = load_study(out)
    # the default (fast) projections: to rounding
    assert np.allclose(written.responses_train, held.responses_train, rtol=1e-6, atol=1e-6)
    assert np.allclose(written.responses_test, held.responses_test, rtol=1e-6, atol=1e-6)
    assert np.array_equal(written.stimuli_train, held.stimuli_train)
    assert list(written.truth["space"]) == list(held.truth["space"])
    assert np.array_equal(written.truth["snr"], held.truth["snr"])
    meta = json.loads((out / "study.json").read_text())
    assert list(meta)[-3:] == ["seconds", "peak_rss_mib", "streamed"]
    assert meta["streamed"] is True and meta["seconds"] > 0 and meta["peak_rss_mib"] > 50
    assert written.responses_train.shape == (3, 170, 72) and written.responses_test.shape == (3, 30, 72)
