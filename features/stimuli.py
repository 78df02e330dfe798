"""Embedded natural-image stimuli with honest category labels.

Every stimulus is a composite of photos that ship with installed packages
(:mod:`features.photos`): a background (a crop of a scene or texture
photo, at a random position and scale, maybe mirrored, colour-jittered) with
0-3 pasted cut-outs (faces, heads, a body, animals, vehicles, food, text,
objects). Its labels over :data:`CATEGORY_NAMES` (the "19-Cat" baseline) say
what is *visible*: a category counts when the annotated region that carries it
is still in the frame and not hidden behind a later cut-out (see
:class:`features.photos.Region`).

Image ``i`` of a collection depends only on ``(seed, start + i)``, so
``generate_stimuli(10, start=5)`` equals ``generate_stimuli(15)[5:]`` and a
large collection can be streamed and resumed.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from features.photos import Photo, PhotoLibrary, Region, Source, load_library

#: The 19 categories of the category-indicator ("19-Cat") baseline.
CATEGORY_NAMES: tuple[str, ...] = (
    "face",
    "body",
    "animal",
    "building",
    "vehicle",
    "furniture",
    "object",
    "food",
    "text",
    "flag",
    "plant",
    "sky",
    "water",
    "indoor",
    "outdoor",
    "natural_texture",
    "artificial_texture",
    "celestial",
    "microscopy",
)

#: A tuning collection draws from ``seed + TUNING_SEED_OFFSET``, so it never
#: repeats a study's images (which use ``seed`` itself).
TUNING_SEED_OFFSET = 1_000_003

#: Probability of 0, 1, 2 and 3 pasted cut-outs.
N_OBJECTS_P = (0.3, 0.35, 0.23, 0.12)


@dataclass
class StimulusSet:
    """A run of consecutive stimuli ``start .. start + N - 1`` of one seed."""

    images: np.ndarray  # uint8 (N, size, size, 3) RGB
    labels: np.ndarray  # uint8 (N, 19), columns as ``names``
    names: tuple[str, ...]
    seed: int
    start: int  # index of the first image

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def __getitem__(self, item: slice) -> "StimulusSet":
        if not isinstance(item, slice) or item.step not in (None, 1):
            raise TypeError("StimulusSet supports contiguous slices only (it keeps a start index)")
        first = range(len(self))[item].start if len(range(len(self))[item]) else 0
        return StimulusSet(self.images[item], self.labels[item], self.names, self.seed, self.start + first)


@dataclass
class Layer:
    """How one photo was placed in a stimulus (construction metadata)."""

    source: str  # Source name, e.g. "lfw_face" or "china"
    photo: str  # the variant used
    top: int  # position of the layer's (unclipped) output box in the frame
    left: int
    opaque: np.ndarray  # bool (h, w): where the layer hides what is below it
    regions: list[tuple[Region, tuple[float, float, float, float]]]  # with boxes in the layer's pixels
    visible: dict[str, int]  # category -> visible pixels of its best region, for the categories that counted


@dataclass
class Composite:
    """One stimulus with the layers it was built from, bottom first."""

    image: np.ndarray  # uint8 (size, size, 3)
    labels: np.ndarray  # uint8 (19,)
    layers: list[Layer]


def _axis(n_out: int, start: float, length: float, n_src: int, level: int):
    """Bilinear taps along one axis for output pixels covering [start, start + length) of level 0.

    Coordinates are continuous (pixel k spans [k, k + 1)); a level-l pixel k
    has its centre at (k + 0.5) * 2**l of level 0.
    """
    step = length / n_out
    u = (start + (np.arange(n_out) + 0.5) * step) / (1 << level) - 0.5
    u = np.clip(u, 0, n_src - 1)
    i0 = np.minimum(u.astype(np.intp), max(n_src - 2, 0))
    frac = (u - i0).astype(np.float32)
    i1 = np.minimum(i0 + 1, n_src - 1)
    return i0, i1, frac


def resample(
    photo: Photo, top: float, left: float, height: float, width: float, out_h: int, out_w: int, flip: bool
) -> np.ndarray:
    """The box (top, left, height, width) of ``photo`` (level-0 pixels) resized to (C, out_h, out_w), float32.

    Bilinear, from the pyramid level that shrinks by less than 2x, so nothing aliases.
    """
    shrink = min(height / out_h, width / out_w)
    level = int(np.clip(np.floor(np.log2(max(shrink, 1.0))), 0, len(photo.levels) - 1))
    src = photo.levels[level]
    y0, y1, fy = _axis(out_h, top, height, src.shape[1], level)
    x0, x1, fx = _axis(out_w, left, width, src.shape[2], level)
    if flip:
        x0, x1, fx = x0[::-1], x1[::-1], fx[::-1]
    lo, hi = int(min(x0.min(), x1.min())), int(max(x0.max(), x1.max())) + 1
    band = src[:, :, lo:hi]
    rows = band[:, y0].astype(np.float32)
    rows += (band[:, y1] - rows) * fy[None, :, None]
    x0, x1 = x0 - lo, x1 - lo
    left_px = rows[:, :, x0]
    left_px += (rows[:, :, x1] - left_px) * fx
    return left_px


def colour_jitter(planes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photographic colour variation of (1 or 3, h, w) planes -> RGB (3, h, w).

    Exposure, contrast, saturation and white balance are all linear in the
    pixel values, so they fold into one 3x3 colour matrix and an offset; a
    gray photo gets the matrix's row sums (a tint).
    """
    gain = rng.uniform(0.8, 1.2)
    contrast = rng.uniform(0.8, 1.2)
    saturation = rng.uniform(0.7, 1.3)
    balance = rng.uniform(0.92, 1.08, size=3)
    luma = np.array([0.299, 0.587, 0.114])
    # the contrast pivot: a 1-in-16 subsample estimates the mean luminance well enough, and fast
    means = planes[:, ::4, ::4].mean(axis=(1, 2))
    mean = float(means @ luma) if len(means) == 3 else float(means[0])
    # saturation: mix each channel with the luminance; contrast about the mean luminance
    matrix = balance[:, None] * contrast * (saturation * np.eye(3) + (1.0 - saturation) * luma[None, :])
    offset = (balance * mean * (gain - contrast)).astype(np.float32)[:, None]
    c, h, w = planes.shape
    flat = planes.reshape(c, h * w)
    if c == 1:
        matrix = matrix.sum(axis=1, keepdims=True)
    matrix = matrix.astype(np.float32)
    # elementwise rather than BLAS: the same bytes on every CPU (no FMA or blocking differences)
    out = matrix[:, :1] * flat[0] + offset
    for k in range(1, c):
        out += matrix[:, k : k + 1] * flat[k]
    return out.reshape(3, h, w)


def _pick(sources: tuple[Source, ...], rng: np.random.Generator) -> Source:
    cumulative = np.cumsum([s.weight for s in sources])
    return sources[min(int(np.searchsorted(cumulative, rng.random() * cumulative[-1], side="right")), len(sources) - 1)]


def _project(box, top, left, scale, width_out, flip):
    """A region box of the source photo in the layer's output pixels."""
    t, l, b, r = box
    t, b = (t - top) * scale, (b - top) * scale
    l, r = (l - left) * scale, (r - left) * scale
    if flip:
        l, r = width_out - r, width_out - l
    return t, l, b, r


def compose(index: int, size: int = 128, seed: int = 0, library: PhotoLibrary | None = None) -> Composite:
    """Build stimulus ``index`` of collection ``seed``: image, labels and the layers behind them.

    Every random choice is drawn in units of the frame, so the same index gives
    the same composition at any ``size``.
    """
    library = load_library() if library is None else library
    rng = np.random.default_rng([int(seed), int(index)])
    names = {n: k for k, n in enumerate(CATEGORY_NAMES)}

    # Background: a square crop of a scene or texture photo.
    src = _pick(library.backgrounds, rng)
    photo = src.variants[int(rng.integers(len(src.variants)))]
    h, w = photo.shape
    side = rng.uniform(*src.scale) * min(h, w)
    top, left = rng.uniform(0, h - side), rng.uniform(0, w - side)
    flip = bool(rng.random() < 0.5)
    canvas = colour_jitter(resample(photo, top, left, side, side, size, size, flip), rng)  # (3, size, size)
    scale = size / side
    regions = [(r, _project(r.box or (0, 0, h, w), top, left, scale, size, flip)) for r in photo.regions]
    placed = [(src.name, photo, 0, 0, np.ones((size, size), bool), regions)]

    # Cut-outs, pasted bottom to top.
    n_objects = int(rng.choice(len(N_OBJECTS_P), p=N_OBJECTS_P))
    for _ in range(n_objects):
        src = _pick(library.objects, rng)
        photo = src.variants[int(rng.integers(len(src.variants)))]
        h, w = photo.shape
        long_side = rng.uniform(*src.scale) * size
        scale = long_side / max(h, w)
        out_h, out_w = max(2, int(round(h * scale))), max(2, int(round(w * scale)))
        cy, cx = rng.uniform(0.12, 0.88, size=2) * size
        flip = bool(rng.random() < 0.5)
        planes = resample(photo, 0, 0, h, w, out_h, out_w, flip)
        rgb = colour_jitter(planes[:-1], rng)
        alpha = planes[-1] * np.float32(1 / 255)
        otop, oleft = int(round(cy - out_h / 2)), int(round(cx - out_w / 2))
        # the part of the cut-out that falls inside the frame
        fy0, fx0 = max(otop, 0), max(oleft, 0)
        fy1, fx1 = min(otop + out_h, size), min(oleft + out_w, size)
        if fy1 > fy0 and fx1 > fx0:
            a = alpha[fy0 - otop : fy1 - otop, fx0 - oleft : fx1 - oleft]
            c = rgb[:, fy0 - otop : fy1 - otop, fx0 - oleft : fx1 - oleft]
            view = canvas[:, fy0:fy1, fx0:fx1]
            view += (c - view) * a
        regions = [(r, _project(r.box, 0, 0, scale, out_w, flip)) for r in photo.regions]
        placed.append((src.name, photo, otop, oleft, alpha > 0.5, regions))

    np.clip(canvas, 0.0, 255.0, out=canvas)
    canvas += 0.5  # round half up on the way to uint8
    image = np.ascontiguousarray(canvas.astype(np.uint8).transpose(1, 2, 0))
    labels = np.zeros(len(CATEGORY_NAMES), np.uint8)
    layers = _visibility(placed, size, labels, names)
    return Composite(image=image, labels=labels, layers=layers)


def _visibility(placed, size: int, labels: np.ndarray, names: dict[str, int]) -> list[Layer]:
    """Label what stays visible, walking the layers top down while the hidden part grows."""
    frame = float(size * size)
    covered = np.zeros((size, size), bool)
    layers = []
    for depth, (source, photo, otop, oleft, opaque, regions) in enumerate(reversed(placed)):
        is_background = depth == len(placed) - 1
        oh, ow = opaque.shape
        visible: dict[str, int] = {}
        for region, (t, l, b, r) in regions:
            # region pixels in the layer's own (unclipped) box
            lt, ll = max(int(round(t)), 0), max(int(round(l)), 0)
            lb, lr = min(int(round(b)), oh), min(int(round(r)), ow)
            if lb <= lt or lr <= ll:
                continue
            own = opaque[lt:lb, ll:lr]
            # a background region may extend beyond the crop: its size is the projected box
            total = (b - t) * (r - l) if is_background else float(own.sum())
            # the same pixels clipped to the frame, minus what later layers hide
            ft, fl = max(lt + otop, 0), max(ll + oleft, 0)
            fb, fr = min(lb + otop, size), min(lr + oleft, size)
            if fb <= ft or fr <= fl:
                continue
            own_in_frame = own[ft - otop - lt : fb - otop - lt, fl - oleft - ll : fr - oleft - ll]
            seen = int((own_in_frame & ~covered[ft:fb, fl:fr]).sum())
            need = max(region.min_frame * frame, min(region.min_own * total, 0.2 * frame))
            if seen >= need and seen > visible.get(region.category, 0):
                visible[region.category] = seen
        for category in visible:
            labels[names[category]] = 1
        frame_part = opaque[max(-otop, 0) : size - otop, max(-oleft, 0) : size - oleft]
        y, x = max(otop, 0), max(oleft, 0)
        covered[y : y + frame_part.shape[0], x : x + frame_part.shape[1]] |= frame_part
        layers.append(Layer(source, photo.name, otop, oleft, opaque, regions, visible))
    return layers[::-1]


def generate_stimuli(n: int, size: int = 128, seed: int = 0, start: int = 0) -> StimulusSet:
    """Stimuli ``start .. start + n - 1`` of collection ``seed``.

    Parameters
    ----------
    n : int
        Number of images.
    size : int
        Side of the square RGB images in pixels.
    seed : int
        Collection; image ``i`` depends only on ``(seed, start + i)``.
    start : int
        Index of the first image.

    Returns
    -------
    StimulusSet
        ``images`` uint8 (n, size, size, 3), ``labels`` uint8 (n, 19).
    """
    if n < 0 or start < 0 or seed < 0 or size < 8:
        raise ValueError(f"need n, start, seed >= 0 and size >= 8 (got n={n}, start={start}, seed={seed}, size={size})")
    from tqdm.auto import tqdm

    library = load_library()
    images = np.empty((n, size, size, 3), np.uint8)
    labels = np.empty((n, len(CATEGORY_NAMES)), np.uint8)
    for i in tqdm(range(n), desc="stimuli", unit="img", disable=n < 2048):
        c = compose(start + i, size=size, seed=seed, library=library)
        images[i], labels[i] = c.image, c.labels
    return StimulusSet(images=images, labels=labels, names=CATEGORY_NAMES, seed=int(seed), start=int(start))


def iter_stimuli(n: int, size: int = 128, seed: int = 0, batch_size: int = 256, start: int = 0) -> Iterator[StimulusSet]:
    """Stream stimuli ``start .. start + n - 1`` in batches of ``batch_size`` (the last may be shorter)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    from tqdm.auto import tqdm

    with tqdm(total=n, desc="stimuli", unit="img", disable=n < 4 * batch_size) as bar:
        for first in range(start, start + n, batch_size):
            batch = generate_stimuli(min(batch_size, start + n - first), size=size, seed=seed, start=first)
            bar.update(len(batch))
            yield batch


def study_stimuli(n_train: int, n_test: int, size: int = 128, seed: int = 0) -> tuple[StimulusSet, StimulusSet]:
    """Training images ``0 .. n_train - 1`` and test images ``n_train .. n_train + n_test - 1`` of ``seed``."""
    train = generate_stimuli(n_train, size=size, seed=seed, start=0)
    test = generate_stimuli(n_test, size=size, seed=seed, start=n_train)
    return train, test
