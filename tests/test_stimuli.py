"""Embedded natural-image stimuli: determinism, streaming, honest labels."""
from __future__ import annotations

import numpy as np
import pytest

from features.photos import Photo, block_mean_pyramid, load_library
from features.stimuli import (
    CATEGORY_NAMES,
    TUNING_SEED_OFFSET,
    StimulusSet,
    colour_jitter,
    compose,
    generate_stimuli,
    iter_stimuli,
    resample,
    study_stimuli,
)

N_BIG = 1000


@pytest.fixture(scope="module")
def composites():
    """1000 stimuli at the default size, with their construction metadata."""
    library = load_library()
    return [compose(i, size=128, seed=0, library=library) for i in range(N_BIG)]


@pytest.fixture(scope="module")
def labels(composites):
    return np.stack([c.labels for c in composites])


def test_names():
    assert len(CATEGORY_NAMES) == 19
    assert len(set(CATEGORY_NAMES)) == 19
    for name in ("face", "body", "building", "indoor", "outdoor"):
        assert name in CATEGORY_NAMES  # the generator's FFA/EBA/PPA voxels prefer these


@pytest.mark.parametrize("size", [64, 96])
def test_shapes_and_dtypes(size):
    s = generate_stimuli(5, size=size, seed=2, start=3)
    assert isinstance(s, StimulusSet)
    assert s.images.dtype == np.uint8 and s.images.shape == (5, size, size, 3)
    assert s.labels.dtype == np.uint8 and s.labels.shape == (5, 19)
    assert set(np.unique(s.labels)) <= {0, 1}
    assert s.names == CATEGORY_NAMES and s.seed == 2 and s.start == 3
    assert generate_stimuli(0).images.shape == (0, 128, 128, 3)


@pytest.mark.parametrize("flip", [False, True])
def test_resample_is_bilinear_on_the_right_pyramid_level(flip):
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(0)
    planes = rng.integers(0, 256, (3, 90, 120), dtype=np.uint8)
    photo = Photo("random", block_mean_pyramid(planes), ())
    for top, left, height, width, out_h, out_w in [(10.0, 7.5, 40.0, 60.0, 50, 70), (4.0, 6.0, 80.0, 100.0, 30, 36)]:
        got = resample(photo, top, left, height, width, out_h, out_w, flip)
        # the level that shrinks by less than 2x; its pixel k is centred at (k + 0.5) * 2**level
        level = int(np.floor(np.log2(max(min(height / out_h, width / out_w), 1))))
        h, w = (90 >> level) << level, (120 >> level) << level
        src = planes[:, :h, :w].reshape(3, h >> level, 1 << level, w >> level, 1 << level).mean(axis=(2, 4))
        src = np.floor(src + 0.5)  # the pyramid stores uint8, rounded half up
        ys = (top + (np.arange(out_h) + 0.5) * height / out_h) / 2**level - 0.5
        xs = (left + (np.arange(out_w) + 0.5) * width / out_w) / 2**level - 0.5
        if flip:
            xs = xs[::-1]
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        want = np.stack([map_coordinates(src[c], [yy, xx], order=1, mode="nearest") for c in range(3)])
        # float32 lerps of values <= 255 against float64: the fractions round (u each), each pass's
        # difference, product and sum round (3u), the row pass's errors carry into the column pass
        np.testing.assert_allclose(got, want, rtol=0, atol=8 * 255 * 2.0 ** -24)


def test_colour_jitter_matches_its_definition():
    rng = np.random.default_rng(1)
    planes = rng.uniform(0, 255, (3, 16, 20)).astype(np.float32)
    got = colour_jitter(planes, np.random.default_rng(7))
    draw = np.random.default_rng(7)
    gain, contrast, saturation = draw.uniform(0.8, 1.2), draw.uniform(0.8, 1.2), draw.uniform(0.7, 1.3)
    balance = draw.uniform(0.92, 1.08, size=3)
    luma = np.array([0.299, 0.587, 0.114])
    rgb = planes.transpose(1, 2, 0).astype(float)
    gray = rgb @ luma
    mean = rgb[::4, ::4].reshape(-1, 3).mean(axis=0) @ luma
    want = gray[..., None] + saturation * (rgb - gray[..., None])  # saturation
    want = (want - mean) * contrast + mean * gain  # contrast about the mean, then exposure
    want = want * balance  # white balance
    # float32 against float64. The colour matrix has row sums |M| <= 1.08 x 1.2 x (1.3 + 0.3) = 2.07,
    # so sum_k |M_k x_k| <= 528 and |out| <= 528 + |offset| (<= 1.08 x 255 x 0.4 = 110) = 638: the entries
    # and products round (2u x 528), three sums (3u x 638), the offset (u x 110), and the library's float32
    # mean of the 20-pixel subsample (gamma(20) x 255) enters times balance |gain - contrast| <= 0.44
    u = 2.0 ** -24
    np.testing.assert_allclose(got.transpose(1, 2, 0), want, rtol=0,
                               atol=(2 * 528 + 3 * 638 + 110 + 0.44 * 20 * 255) * u)
    # a gray photo is jittered as the RGB photo with three equal planes
    gray_plane = planes[:1]
    as_rgb = np.repeat(gray_plane, 3, axis=0)
    # float32 both: one product of the matrix's row sum (cast, product, + offset) against three products and
    # sums (as above): (2 x 528 + 638) u + (2 x 528 + 3 x 638) u
    np.testing.assert_allclose(
        colour_jitter(gray_plane, np.random.default_rng(7)), colour_jitter(as_rgb, np.random.default_rng(7)), rtol=0,
        atol=(4 * 528 + 4 * 638) * u,
    )


def test_same_seed_and_index_give_identical_bytes(composites):
    a = generate_stimuli(6, seed=0)
    b = generate_stimuli(6, seed=0)
    assert a.images.tobytes() == b.images.tobytes()
    assert np.array_equal(a.labels, b.labels)
    # the batch generator and the single-image composer agree
    for i in range(6):
        assert np.array_equal(a.images[i], composites[i].image)
        assert np.array_equal(a.labels[i], composites[i].labels)


def test_start_offset_equals_slice():
    whole = generate_stimuli(15, size=64, seed=4)
    tail = generate_stimuli(10, size=64, seed=4, start=5)
    assert np.array_equal(tail.images, whole.images[5:])
    assert np.array_equal(tail.labels, whole.labels[5:])
    sliced = whole[5:]
    assert sliced.start == 5 and np.array_equal(sliced.images, tail.images)


def test_iter_stimuli_streams_and_resumes():
    reference = generate_stimuli(23, size=64, seed=1, start=2)
    batches = list(iter_stimuli(23, size=64, seed=1, batch_size=8, start=2))
    assert [len(b) for b in batches] == [8, 8, 7]
    assert [b.start for b in batches] == [2, 10, 18]
    assert np.array_equal(np.concatenate([b.images for b in batches]), reference.images)
    assert np.array_equal(np.concatenate([b.labels for b in batches]), reference.labels)


def test_different_seeds_differ():
    a = generate_stimuli(8, size=64, seed=0)
    b = generate_stimuli(8, size=64, seed=1)
    tuning = generate_stimuli(8, size=64, seed=0 + TUNING_SEED_OFFSET)
    for other in (b, tuning):
        for i in range(8):
            assert not np.array_equal(a.images[i], other.images[i])
    # within one collection no two images coincide either
    assert len({im.tobytes() for im in a.images}) == 8


def test_study_train_and_test_are_disjoint():
    train, test = study_stimuli(30, 10, size=64, seed=3)
    assert (train.start, test.start) == (0, 30)
    assert len(train) == 30 and len(test) == 10
    both = generate_stimuli(40, size=64, seed=3)
    assert np.array_equal(np.concatenate([train.images, test.images]), both.images)
    train_bytes = {im.tobytes() for im in train.images}
    assert not any(im.tobytes() in train_bytes for im in test.images)


def test_base_rates_in_range(labels):
    rates = labels.mean(axis=0)
    low = {n: r for n, r in zip(CATEGORY_NAMES, rates) if r < 0.03}
    high = {n: r for n, r in zip(CATEGORY_NAMES, rates) if r > 0.5}
    assert not low, f"categories rarer than 3%: {low}"
    assert not high, f"categories in more than half the images: {high}"


def test_labels_not_collinear(labels):
    assert np.linalg.matrix_rank(labels.astype(float)) == 19
    # nor any category a copy (or complement) of another
    corr = np.corrcoef(labels.T.astype(float))
    np.fill_diagonal(corr, 0.0)
    assert np.abs(corr).max() < 0.95


def _in_frame(layer, size):
    """The layer's opaque pixels as a frame-sized mask."""
    mask = np.zeros((size, size), bool)
    ys, xs = np.nonzero(layer.opaque)
    ys, xs = ys + layer.top, xs + layer.left
    inside = (ys >= 0) & (ys < size) & (xs >= 0) & (xs < size)
    mask[ys[inside], xs[inside]] = True
    return mask


def _face_sources():
    library = load_library()
    return {
        s.name
        for s in library.backgrounds + library.objects
        if any(r.category == "face" for p in s.variants for r in p.regions)
    }


def test_face_label_has_a_visible_face_by_construction(composites):
    """Recompute the occlusion of pasted LFW faces from the layer masks alone."""
    face_sources = _face_sources()
    face = CATEGORY_NAMES.index("face")
    checked = 0
    for c in composites:
        size = c.image.shape[0]
        if not any(layer.source in face_sources for layer in c.layers):
            assert c.labels[face] == 0, "face label without any face-bearing photo"
            continue
        # only images whose faces are all LFW cut-outs (the whole cut-out is the face)
        faces = [k for k, layer in enumerate(c.layers) if layer.source in face_sources]
        if any(c.layers[k].source != "lfw_face" for k in faces):
            continue
        best_visible = 0.0
        for k in faces:
            mask = _in_frame(c.layers[k], size)
            for above in c.layers[k + 1 :]:
                mask &= ~_in_frame(above, size)
            if mask.sum() >= 0.015 * size * size:  # big enough, and half of the face in view
                best_visible = max(best_visible, mask.sum() / c.layers[k].opaque.sum())
        expected = best_visible >= 0.5
        assert c.labels[face] == expected
        checked += 1
    assert checked > 50


def test_face_patches_contain_faces_for_a_face_detector(composites):
    """Where a face counts, OpenCV's LBP face detector (skimage) finds one far more
    often than in same-sized crops of images without a face."""
    from skimage import data
    from skimage.feature import Cascade
    from skimage.transform import resize

    detector = Cascade(data.lbp_frontal_face_cascade_filename())

    def detect(crop, target=50):
        f = target / max(crop.shape[:2])
        crop = resize(crop, (max(1, round(crop.shape[0] * f)), max(1, round(crop.shape[1] * f))), preserve_range=True)
        found = detector.detect_multi_scale(
            img=crop.astype(np.uint8), scale_factor=1.1, step_ratio=1, min_size=(20, 20), max_size=(target, target)
        )
        return len(found) > 0

    rng = np.random.default_rng(0)
    face = CATEGORY_NAMES.index("face")
    on_faces, off_faces = [], []
    for c in composites[:400]:
        if c.labels[face]:
            for layer in c.layers:
                if layer.source == "lfw_face" and "face" in layer.visible:
                    h, w = layer.opaque.shape
                    y0, x0 = max(layer.top, 0), max(layer.left, 0)
                    on_faces.append(detect(c.image[y0 : layer.top + h, x0 : layer.left + w]))
        elif len(off_faces) < 150:
            side = int(rng.integers(24, 50))
            y, x = rng.integers(0, c.image.shape[0] - side, size=2)
            off_faces.append(detect(c.image[y : y + side, x : x + side]))
    assert len(on_faces) >= 30 and len(off_faces) == 150
    # on raw LFW faces the detector fires on ~3 in 4 and on LFW non-faces never
    assert np.mean(on_faces) >= 0.3
    assert np.mean(off_faces) <= 0.05


def test_every_label_follows_the_visibility_rule(composites):
    """Re-derive all labels from the layers (masks, region boxes) with frame-sized masks:
    a region counts when its visible pixels reach min_frame of the frame and min_own of
    the region (at most a fifth of the frame), after cropping and occlusion."""
    for c in composites[:300]:
        size = c.image.shape[0]
        frame = size * size
        expected = np.zeros(len(CATEGORY_NAMES), np.uint8)
        hidden = np.zeros((size, size), bool)
        for depth, layer in enumerate(reversed(c.layers)):
            is_background = depth == len(c.layers) - 1
            opaque = _in_frame(layer, size)
            for region, (t, l, b, r) in layer.regions:
                y0, y1 = (np.clip(layer.top + int(round(v)), 0, size) for v in (t, b))
                x0, x1 = (np.clip(layer.left + int(round(v)), 0, size) for v in (l, r))
                in_frame = np.zeros((size, size), bool)
                in_frame[y0:y1, x0:x1] = True
                seen = (in_frame & opaque & ~hidden).sum()
                if is_background:
                    total = (b - t) * (r - l)
                else:
                    h, w = layer.opaque.shape
                    rows = slice(max(int(round(t)), 0), min(int(round(b)), h))
                    cols = slice(max(int(round(l)), 0), min(int(round(r)), w))
                    total = layer.opaque[rows, cols].sum()
                need = max(region.min_frame * frame, min(region.min_own * total, 0.2 * frame))
                if seen > 0 and seen >= need:
                    expected[CATEGORY_NAMES.index(region.category)] = 1
            hidden |= opaque
        np.testing.assert_array_equal(c.labels, expected)


def test_bad_arguments():
    with pytest.raises(ValueError):
        generate_stimuli(-1)
    with pytest.raises(ValueError):
        generate_stimuli(2, seed=-1)
    with pytest.raises(ValueError):
        next(iter_stimuli(4, batch_size=0))
