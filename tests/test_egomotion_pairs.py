"""Pairs with known motion get the right bins, and the images really are moved that way."""
import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from features.egomotion.natural_pairs import (
    CameraMotion, CameraRanges, footprint_radius, make_camera_pairs, sample_camera_pairs, uniform_bin, view_grid,
)
from features.egomotion.digits_pairs import (
    DigitMotion, is_close, make_digit_pairs, rotation_bin, sample_digit_pairs, translation_class, warp,
)


# Images here are float64, as are scipy's references. A bilinear sample is off by (coordinate error) x
# (pixel step <= 1) plus its own rounding: <= 32 float64 roundings of coordinates <= 80 px (affine_grid,
# grid_sample's unnormalisation, scipy's own transform, cos/sin of the angle, the 4-term weighted sum).
F64_SAMPLING = 32 * 2.0 ** -52 * 80  # 5.7e-13


def _digit(seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros((28, 28))
    img[6:22, 6:22] = rng.random((16, 16))  # zero border of 6 > max shift 3
    return img


def test_integer_shift_moves_whole_pixels():
    img = _digit()
    out = warp(torch.tensor(img)[None, None], torch.tensor([2]), torch.tensor([-3]), torch.tensor([0.0]))[0, 0]
    # +tx moves right (columns), +ty moves down (rows)
    np.testing.assert_allclose(out.numpy(), ndimage.shift(img, (-3, 2), order=0), rtol=0, atol=F64_SAMPLING)


@pytest.mark.parametrize("angle", [17.0, -29.5])
def test_rotation_matches_scipy(angle):
    img = _digit(1)
    out = warp(torch.tensor(img)[None, None], torch.tensor([0]), torch.tensor([0]), torch.tensor([angle]))[0, 0]
    ref = ndimage.rotate(img, angle, reshape=False, order=1, mode="constant", cval=0.0)
    np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=F64_SAMPLING)


def test_known_pair_gets_right_bins_and_image():
    img = _digit(2)
    motion = DigitMotion(tx=torch.tensor([2, -3, 0]), ty=torch.tensor([-3, 3, 1]), rotation=torch.tensor([10.5, -30.0, 29.99]))
    pairs = make_digit_pairs(torch.tensor(np.stack([img] * 3))[:, None], motion)
    assert pairs.labels["tx"].tolist() == [5, 0, 3]
    assert pairs.labels["ty"].tolist() == [0, 6, 4]
    # bins of 3 degrees from -30: 10.5 -> floor(40.5 / 3) = 13, -30 -> 0, 29.99 -> 19
    assert pairs.labels["rotation"].tolist() == [13, 0, 19]
    ref = ndimage.shift(ndimage.rotate(img, 10.5, reshape=False, order=1), (-3, 2), order=0)
    np.testing.assert_allclose(pairs.b[0, 0].numpy(), ref, rtol=0, atol=F64_SAMPLING)
    np.testing.assert_array_equal(pairs.a[0, 0].numpy(), img)


def test_rotation_bin_edges_and_range():
    got = rotation_bin(torch.tensor([-30.0, -27.0, -0.001, 0.0, 2.999, 3.0, 30.0]))
    assert got.tolist() == [0, 1, 9, 10, 10, 11, 19]
    with pytest.raises(ValueError):
        rotation_bin(torch.tensor([30.5]))
    with pytest.raises(ValueError):
        translation_class(torch.tensor([4]))


def test_slowness_closeness():
    m = DigitMotion(tx=torch.tensor([1, 2, 0, -1]), ty=torch.tensor([-1, 0, 0, 1]), rotation=torch.tensor([3.0, 0.0, 3.5, -2.9]))
    assert is_close(m).tolist() == [True, False, False, True]


def test_sampled_pairs_are_seeded_and_consistent():
    images = torch.rand(50, 1, 28, 28)
    p1 = sample_digit_pairs(images, 400, torch.Generator().manual_seed(3), close_fraction=0.5)
    p2 = sample_digit_pairs(images, 400, torch.Generator().manual_seed(3), close_fraction=0.5)
    assert torch.equal(p1.b, p2.b)
    m = p1.motion
    assert m.tx.abs().max() <= 3 and m.rotation.abs().max() <= 30
    assert torch.equal(p1.labels["tx"], m.tx + 3)
    assert torch.equal(p1.labels["rotation"], torch.floor((m.rotation + 30) / 3).long().clamp(max=19))
    expected_close = (m.tx.abs() <= 1) & (m.ty.abs() <= 1) & (m.rotation.abs() <= 3)
    assert torch.equal(p1.close, expected_close)
    assert p1.close[:200].all()  # the first half is drawn close
    assert p1.close.float().mean() < 0.6


def _photo(h=64, w=80, seed=0):
    return torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _pair(photo, tx=0.0, ty=0.0, zoom=1.0, rotation=0.0, size=15, ranges=CameraRanges()):
    motion = CameraMotion(torch.tensor([tx]), torch.tensor([ty]), torch.tensor([zoom]), torch.tensor([rotation]))
    return make_camera_pairs(photo, torch.tensor([0]), torch.tensor([[40.0, 32.0]]), torch.tensor([1.0]), motion, size, ranges)


def test_camera_pan_shifts_content():
    photo = _photo()
    p = _pair(photo, tx=1.0, ty=-1.0)
    a, b = p.a[0].numpy(), p.b[0].numpy()
    # the camera pans right/up by one pixel: b[y, x] = a[y - 1, x + 1]
    np.testing.assert_allclose(b[:, 1:, :-1], a[:, :-1, 1:], rtol=0, atol=F64_SAMPLING)
    np.testing.assert_allclose(a, photo[0, :, 25:40, 33:48].numpy(), rtol=0, atol=F64_SAMPLING)


def test_camera_zoom_magnifies_about_centre():
    p = _pair(_photo(seed=1), zoom=2.0, ranges=CameraRanges(zoom=2.0))
    a, b = p.a[0].numpy(), p.b[0].numpy()
    c = 7  # centre of a 15-pixel crop; b at offset 2k shows a at offset k
    for k in (-3, -1, 2, 3):
        np.testing.assert_allclose(b[:, c + 2 * k, c + 2 * k], a[:, c + k, c + k], rtol=0, atol=F64_SAMPLING)


def test_camera_roll_turns_content_clockwise():
    p = _pair(_photo(seed=2), rotation=90.0, ranges=CameraRanges(rotation=90.0))
    a, b = p.a[0].numpy(), p.b[0].numpy()
    np.testing.assert_allclose(b, np.rot90(a, k=-1, axes=(1, 2)), rtol=0, atol=F64_SAMPLING)


#: Explicit ranges, so the expected bins do not follow the package's defaults.
NARROW = CameraRanges(shift=0.125, zoom=1.2, rotation=15.0, min_contrast=0.0)


def test_camera_bins():
    s = 0.125 * 100
    m = CameraMotion(
        tx=torch.tensor([-s, 0.0, s, 0.3 * s]), ty=torch.tensor([0.0, -s, 0.0, 0.0]),
        zoom=torch.tensor([1.0, 1 / 1.2, 1.2, 1.0]), rotation=torch.tensor([-15.0, 0.0, 15.0, 7.0]),
    )
    labels = m.labels(crop_size=100, ranges=NARROW)
    assert labels["tx"].tolist() == [0, 10, 19, 13]  # floor((0.3 s + s) / (2 s) * 20) = 13
    assert labels["ty"].tolist() == [10, 0, 10, 10]
    assert labels["zoom"].tolist() == [10, 0, 19, 10]
    assert labels["rotation"].tolist() == [0, 10, 19, 14]  # floor(22 / 30 * 20) = 14
    with pytest.raises(ValueError):
        uniform_bin(torch.tensor([1.5]), -1.0, 1.0, 20)


def test_sampled_camera_pairs_stay_inside_photo():
    photos = torch.randint(0, 256, (3, 3, 120, 100), dtype=torch.uint8)
    g = torch.Generator().manual_seed(0)
    p = sample_camera_pairs(photos, 64, 31, g, NARROW)
    assert p.a.shape == (64, 3, 31, 31) and p.a.dtype == torch.float32
    assert 0.0 <= float(p.a.min()) and float(p.a.max()) <= 1.0
    # the worst-case footprint at the largest allowed scale fits the photo
    radius = footprint_radius(31, NARROW)
    scale = (100 - 1) / 2 / radius
    worst = CameraMotion(torch.tensor([3.875]), torch.tensor([-3.875]), torch.tensor([1 / 1.2]), torch.tensor([15.0]))
    grid = view_grid(torch.tensor([[49.5, 59.5]]), torch.tensor([scale]), worst, 31, (120, 100))
    # float64 grid: a few roundings of coordinates <= 100 px, normalised by 2 / 99 (each <= 2**-52 x 2)
    assert float(grid.abs().max()) <= 1.0 + 16 * 2.0 ** -52
    # the same float64 products and sum: a few ulps
    assert math.isclose(radius, 0.125 * 31 * math.sqrt(2) + 15 * math.sqrt(2) * 1.2, rel_tol=4 * 2.0 ** -52)


def test_flat_crops_are_redrawn_and_textured_ones_kept_in_order():
    """A photo that is flat in one half: every first view kept has contrast; the draw is the unfiltered one's subsequence."""
    g = torch.Generator().manual_seed(3)
    photos = torch.full((2, 3, 160, 160), 128, dtype=torch.uint8)
    photos[1] = torch.randint(0, 256, (3, 160, 160), generator=g, dtype=torch.uint8)  # photo 1 textured, photo 0 flat
    ranges = CameraRanges(min_contrast=0.05)
    p = sample_camera_pairs(photos, 16, 31, torch.Generator().manual_seed(0), ranges)
    assert len(p.a) == 16 and bool((p.a.flatten(1).std(1) >= 0.05).all())
    plain = sample_camera_pairs(photos, 32, 31, torch.Generator().manual_seed(0), CameraRanges(min_contrast=0.0))
    textured = (plain.a.flatten(1).std(1) >= 0.05).nonzero().flatten()
    n = min(16, len(textured))
    assert 0 < n < 32  # the flat photo was drawn, and some of it dropped
    torch.testing.assert_close(p.a[:n], plain.a[textured[:n]], rtol=0, atol=0)
    assert p.labels["tx"][:n].tolist() == plain.labels["tx"][textured[:n]].tolist()
    with pytest.raises(ValueError, match="flat"):
        sample_camera_pairs(photos[:1], 4, 31, torch.Generator().manual_seed(0), ranges)
