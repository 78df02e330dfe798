"""The Gabor wavelet pyramid against pymoten, PIL, skimage and the properties of Gabor energy."""
import json

import moten  # pymoten, in the `test` extra
import numpy as np
import pytest
import skimage.color
import skimage.data
import torch
from PIL import Image

from encoding.base.errors import InputError
from features.gabor import PRESETS, GaborPyramid, GaborPyramidParams
from features.luminance import cie_lightness, resize_like_pil

U = 2.0 ** -24  # float32 unit roundoff
# Two float64 energies less than a float32 ulp apart round to float32s <= 1 ulp (2u) apart; log1p then
# runs in float32, in ATen's vectorised kernel or its scalar loop for the tail (each <= 2 ulps = 4u).
LOG1P_OF_FLOAT64_ENERGY = 2 * U + 2 * 4 * U


@pytest.fixture(scope="module")
def photos():
    """24 crops of skimage's natural photos (various scales), as 150 x 150 uint8 RGB."""
    sources = [skimage.data.astronaut(), skimage.data.coffee(), skimage.data.chelsea(),
               skimage.data.rocket(), skimage.data.immunohistochemistry(),
               np.stack([skimage.data.camera()] * 3, axis=-1)]
    rng = np.random.default_rng(0)
    crops = []
    for k in range(24):
        image = sources[k % len(sources)]
        side = int(rng.integers(120, min(image.shape[:2]) + 1))
        i, j = (int(rng.integers(0, n - side + 1)) for n in image.shape[:2])
        crop = Image.fromarray(np.ascontiguousarray(image[i:i + side, j:j + side]))
        crops.append(np.asarray(crop.resize((150, 150), Image.BICUBIC)))
    return np.stack(crops)


def _columnwise_r(a, b):
    a, b = a - a.mean(0), b - b.mean(0)
    return (a * b).sum(0) / np.sqrt((a * a).sum(0) * (b * b).sum(0))


PYMOTEN_CASES = [
    dict(image_size=(64, 64)),  # StimulusStaticGaborPyramid's defaults
    dict(image_size=(48, 80), spatial_frequencies=(0, 3, 6, 12), include_edges=True,
         spatial_orientations=tuple(45 * k for k in range(8))),  # non-square, edges, >= 180 deg dropped
]


@pytest.mark.parametrize("case", PYMOTEN_CASES)
def test_matches_pymoten_static_pyramid(photos, case):
    kwargs = {k: v for k, v in case.items() if k != "image_size"}
    lum = moten.io.imagearray2luminance(photos, size=case["image_size"])
    reference = moten.pyramids.StimulusStaticGaborPyramid(lum, **kwargs)
    expected = reference.project(dtype="float64")

    ours = GaborPyramid.from_pymoten(image_size=case["image_size"], **kwargs)
    names = ("centerh", "centerv", "orientation", "spatial_freq", "spatial_env")
    table = np.stack([getattr(ours.channels, n) for n in names], axis=1)
    np.testing.assert_array_equal(table, reference.view.parameters_matrix[:, :5])  # same channels, same order

    got = ours(photos).numpy()
    assert got.shape == expected.shape
    r = _columnwise_r(got, expected)
    # 0.99 is the project's acceptance criterion against pymoten (bench/bench_gabor.py's target), not a
    # rounding bound: ours is float32 (L* to ~1e-5, projections), pymoten float64, and log(E + 1e-5) magnifies
    # that where E ~ 0. A wrong channel table, orientation or luminance drops r far below it.
    assert r.min() >= 0.99, f"worst channel r = {r.min():.4f}"


def test_torch_resize_is_pils_bit_for_bit():
    """The GPU path's resize (CPUs call PIL itself) equals PIL's uint8 Lanczos resize exactly."""
    for image in (skimage.data.astronaut()[:300, :250], skimage.data.coffee()[:61, :83]):  # down, up
        for size in [(64, 64), (97, 128)]:
            expected = np.asarray(Image.fromarray(np.ascontiguousarray(image)).resize(size[::-1], Image.LANCZOS))
            got = resize_like_pil(torch.tensor(image).permute(2, 0, 1)[None], size)[0].permute(1, 2, 0)
            np.testing.assert_array_equal(got.numpy(), expected)


def test_cie_lightness_is_skimage_lab(photos):
    rgb = photos[:4] / 255.0
    expected = np.stack([skimage.color.rgb2lab(im)[..., 0] for im in rgb])
    got = cie_lightness(torch.tensor(rgb, dtype=torch.float64)).numpy()
    # both float64, the same formulas: f = Y^(1/3) within ~8 ulps each way (pow 2.4, the 3-term Y, pow vs
    # cbrt), times L* = 116 f - 16
    np.testing.assert_allclose(got, expected, rtol=0, atol=116 * 16 * 2.0 ** -52)


def _gratings(pyramid, freqs, thetas, phase=0.0):
    """Zero-mean luminance gratings: wave vector at theta ccw from +x (y up), f cycles per image height."""
    h, w = pyramid.image_size
    y = np.arange(h)[:, None] / (h - 1)
    x = np.arange(w)[None, :] * (w / h) / (w - 1)
    images = [40 * np.cos(2 * np.pi * f * (x * np.cos(np.deg2rad(t)) - y * np.sin(np.deg2rad(t))) + phase)
              for f in freqs for t in thetas]
    return torch.tensor(np.stack(images), dtype=torch.float32)


@pytest.mark.parametrize("params", [
    PRESETS["small"][0],  # pymoten tiling, 4 orientations
    GaborPyramidParams(spatial_frequencies=(0, 2, 4, 8, 16), orientations=tuple(22.5 * k for k in range(8)),
                       grid="frequency"),  # Kay's f x f tiling, 8 orientations
])
def test_grating_drives_the_channel_of_its_frequency_and_orientation(params):
    pyramid = GaborPyramid(params, (64, 64))
    ch = pyramid.channels
    freqs = [f for f in params.spatial_frequencies if f > 0]
    energy = pyramid.energies(_gratings(pyramid, freqs, params.orientations)).numpy()
    groups = [(f, t) for f in freqs for t in params.orientations]
    # mean energy over positions of each (frequency, orientation) group of channels
    by_group = np.stack([energy[:, (ch.spatial_freq == f) & (ch.orientation == t)].mean(1) for f, t in groups], 1)
    np.testing.assert_array_equal(by_group.argmax(1), np.arange(len(groups)))


def test_energy_is_invariant_to_grating_phase():
    pyramid = GaborPyramid.from_preset("small")
    ch = pyramid.channels
    phases = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    thetas = (0, 45, 90, 135)
    for f in (8, 16):
        energy = torch.stack([pyramid.energies(_gratings(pyramid, [f], thetas, p)) for p in phases]).numpy()
        for k, theta in enumerate(thetas):
            # the centre position is 0 x step + 0.5: exactly 0.5 (the next is >= 0.13 away)
            centre = np.flatnonzero((ch.spatial_freq == f) & (ch.orientation == theta)
                                    & np.isclose(ch.centerh, 0.5, rtol=0, atol=0) & np.isclose(ch.centerv, 0.5, rtol=0, atol=0))
            matched = energy[:, k, centre[0]]
            # sin and cos alone swing between 0 and their peak with the phase; their energy must not. The
            # 0.001 mask and the pixel grid leave a float64 pair's energy varying by <= 1.8e-4 here; float32
            # adds <= 2 gamma(4096) x (sum|k x| / E <= 1.41 for a matched grating) = 6.9e-4: <= 8.7e-4
            assert matched.max() / matched.min() - 1 < 1e-3, (f, theta, matched)


def test_kay2008_has_10921_channels_on_f_by_f_grids():
    channels = PRESETS["kay2008"][0].channels()
    assert len(channels) == 10921
    for f in (1, 2, 4, 8, 16, 32):
        at_f = channels.spatial_freq == f
        assert at_f.sum() == 8 * f * f
        assert len(np.unique(channels.centerh[at_f])) == f and len(np.unique(channels.centerv[at_f])) == f
    assert (channels.spatial_freq == 0).sum() == 1


def test_batches_equal_one_by_one(photos):
    images = photos[:5, :, :120]  # non-square input: resized, never cropped
    # float64 projections, so that what is compared is the batching, not float32 rounding
    # (in float32 a low-energy channel is a small difference of large sums: ~1e-4 relative).
    # L* is elementwise, the same whatever the batch. The batch size changes only the float64 GEMM's
    # order: <= 2 gamma_64(4096) sum|k L| <= 5e-9 of E (sum|k L| / E <= 5.3e3 on these photos), under
    # a float32 ulp, so the outputs differ by LOG1P_OF_FLOAT64_ENERGY at most.
    pyramid = GaborPyramid.from_preset("small", batch_size=2, dtype=torch.float64)
    batched = pyramid(images).numpy()
    single = np.concatenate([pyramid(images[k:k + 1]).numpy() for k in range(5)])
    np.testing.assert_allclose(batched, single, rtol=LOG1P_OF_FLOAT64_ENERGY, atol=0)
    assert batched.dtype == np.float32 and batched.shape == (5, pyramid.n_channels)


def test_dense_and_patch_projections_agree(photos):
    params = GaborPyramidParams(spatial_frequencies=(0, 1, 2, 4, 8, 16), orientations=(0, 120),
                                grid="frequency")
    outputs = {m: GaborPyramid(params, (64, 64), method=m)(photos[:4]).numpy() for m in ("dense", "patches", "auto")}
    # float32, as run: a GEMM over 4096 pixels against batched window products (window pixels outside
    # the image read zeros, which add exactly). No worst-case bound is useful (sum|k L| / E reaches 1.2e4);
    # in the sqrt(n) u model each E errs by <= 64u sum|k L|, and sum|k L| / (1 + E) <= 1340 on these
    # photos, so log1p(E) differs by <= 2 x 64u x 1340 = 1.0e-2.
    float32_bound = 2 * 64 * U * 1340
    np.testing.assert_allclose(outputs["patches"], outputs["dense"], rtol=0, atol=float32_bound)
    np.testing.assert_allclose(outputs["auto"], outputs["dense"], rtol=0, atol=float32_bound)
    # The same in float64 compares the windows themselves: both sums err by <= gamma_64(4096) x 1.2e4 =
    # 5.6e-9 of E, under a float32 ulp, so the outputs differ by LOG1P_OF_FLOAT64_ENERGY at most.
    exact = {m: GaborPyramid(params, (64, 64), method=m, dtype=torch.float64)(photos[:4]).numpy()
             for m in ("dense", "patches", "auto")}
    np.testing.assert_allclose(exact["patches"], exact["dense"], rtol=LOG1P_OF_FLOAT64_ENERGY, atol=0)
    np.testing.assert_allclose(exact["auto"], exact["dense"], rtol=LOG1P_OF_FLOAT64_ENERGY, atol=0)


def test_bfloat16_projection_agrees_with_float32(photos):
    """bf16 is offered only because every channel keeps r >= 0.99 with the float32 result.

    bfloat16 is not IEEE float32 (8-bit significand): 0.99 is the acceptance criterion, not a rounding bound.
    """
    exact = GaborPyramid.from_preset("small")(photos).numpy()
    fast = GaborPyramid.from_preset("small", dtype=torch.bfloat16)(photos).numpy()
    assert _columnwise_r(fast.astype(np.float64), exact).min() >= 0.99


def test_config_is_json_and_rebuilds_the_pyramid(photos):
    pyramid = GaborPyramid.from_preset("small", image_size=(48, 48))
    config = json.loads(json.dumps(pyramid.config()))
    assert config["n_channels"] == pyramid.n_channels and config["preset"] == "small"
    rebuilt = GaborPyramid.from_config(config)
    np.testing.assert_array_equal(rebuilt(photos[:3]).numpy(), pyramid(photos[:3]).numpy())


def test_bad_images_are_refused():
    pyramid = GaborPyramid.from_preset("small")
    with pytest.raises(InputError, match="uint8"):
        pyramid(np.zeros((2, 32, 32, 3), dtype=np.float32))
    with pytest.raises(InputError, match="uint8"):
        pyramid(np.zeros((2, 32, 32, 4), dtype=np.uint8))
    with pytest.raises(InputError, match="unknown Gabor preset"):
        GaborPyramid.from_preset("kay2009")
