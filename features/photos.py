"""The photos that installed packages bundle, prepared as backgrounds and cut-outs.

Sources (all load offline): scikit-image's ``skimage.data`` (astronaut, camera,
chelsea, coffee, rocket, stereo_motorcycle, horse, coins, page, text, brick,
grass, gravel, moon, hubble_deep_field, immunohistochemistry, cell,
``lfw_subset``), scikit-learn's ``load_sample_images`` (china,
flower) and matplotlib's sample data (grace_hopper.jpg, logo2.png,
Minduka_Present_Blue_Pack.png).

Every photo carries hand-annotated :class:`Region` boxes, drawn by looking at
the images, saying what is visible where; :mod:`features.stimuli` turns
the boxes that remain visible after cropping and occlusion into labels. A
*thing* (a face, a vehicle) counts when enough of it is visible; *stuff* (sky,
grass, a texture) and a *scene* (indoor, outdoor) count when they fill enough
of the frame. Cut-out masks come from the photos themselves where they can
(alpha channels, thresholds, the stereo disparity of the motorcycle) and from
ellipses fitted by eye otherwise (heads, the cup and saucer).

Over 400 lines: one library of photos, each with its own hand-made mask; splitting it would split the list.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy import ndimage

#: Photos are stored at most this large: bigger sources only cost memory, the
#: stimuli are rarely rendered above 256 pixels.
MAX_SIDE = 1024


@dataclass(frozen=True)
class Region:
    """Where a category is visible in a photo.

    ``box`` is (top, left, bottom, right) in the photo's pixels, ``None`` for
    the whole photo. The category counts in a stimulus when its visible area
    reaches ``min_frame`` of the frame and ``min_own`` of the region itself
    (or a fifth of the frame, for a region larger than the frame).
    """

    category: str
    box: tuple[float, float, float, float] | None = None
    min_frame: float = 0.015
    min_own: float = 0.5


def thing(category: str, box=None) -> Region:
    """An object that counts when half of it is visible (and at least 1.5% of the frame)."""
    return Region(category, box)


def stuff(category: str, box=None, min_frame: float = 0.08) -> Region:
    """Extended surface (sky, grass, a texture): counts when it fills ``min_frame``."""
    return Region(category, box, min_frame=min_frame, min_own=0.0)


def scene(category: str) -> Region:
    """Scene class of a background photo: counts while the photo fills 40% of the frame."""
    return Region(category, None, min_frame=0.4, min_own=0.0)


@dataclass(frozen=True)
class Photo:
    """One prepared photo: a planar uint8 pyramid and its regions.

    Level ``l`` is (C, h, w), 2**l times smaller than level 0, planes gray or
    R, G, B, then alpha for a cut-out. Planar, because numpy loops fast over
    long rows and slowly over a trailing axis of 3; gray stays one plane.
    """

    name: str
    levels: tuple[np.ndarray, ...]
    regions: tuple[Region, ...]
    has_alpha: bool = False

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape[1:]


@dataclass(frozen=True)
class Source:
    """A kind of background or object, drawn with probability ~ ``weight``.

    ``scale`` is the range of its size as a fraction of the frame: the crop
    side relative to the photo's short side for a background, the long side
    relative to the frame side for a cut-out. ``variants`` are drawn uniformly.
    """

    name: str
    variants: tuple[Photo, ...]
    weight: float
    scale: tuple[float, float]


@dataclass(frozen=True)
class PhotoLibrary:
    backgrounds: tuple[Source, ...]
    objects: tuple[Source, ...]


def block_mean_pyramid(planes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Block-mean pyramid of (C, h, w) planes, so that resampling never shrinks by 2x or more (no aliasing)."""
    while max(planes.shape[1:]) > MAX_SIDE:
        planes = _halve(planes)
    levels = [np.ascontiguousarray(planes)]
    while min(levels[-1].shape[1:]) >= 32:
        levels.append(_halve(levels[-1]))
    return tuple(levels)


def _halve(planes: np.ndarray) -> np.ndarray:
    h, w = (planes.shape[1] // 2) * 2, (planes.shape[2] // 2) * 2
    p = planes[:, :h, :w].astype(np.uint16)
    total = p[:, 0::2, 0::2] + p[:, 1::2, 0::2] + p[:, 0::2, 1::2] + p[:, 1::2, 1::2]
    return ((total + 2) // 4).astype(np.uint8)


def _planes(image: np.ndarray) -> np.ndarray:
    """uint8 (C, h, w) colour planes from gray, RGB(A), bool or float [0, 1] input: one plane for gray."""
    image = np.asarray(image)
    if image.dtype == bool or image.dtype.kind == "f":
        image = np.rint(np.clip(image.astype(np.float64), 0, 1) * 255).astype(np.uint8)
    if image.ndim == 2:
        return image[None].copy()
    return np.ascontiguousarray(np.moveaxis(image[:, :, :3], 2, 0))


def _ellipse(shape, cy, cx, ry, rx) -> np.ndarray:
    y, x = np.ogrid[: shape[0], : shape[1]]
    return ((y - cy) / ry) ** 2 + ((x - cx) / rx) ** 2 <= 1.0


def _largest(mask: np.ndarray) -> np.ndarray:
    labels, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = ndimage.sum(mask, labels, index=np.arange(1, n + 1))
    return labels == (1 + int(np.argmax(sizes)))


def _clean(mask: np.ndarray, radius: int = 2) -> np.ndarray:
    """Largest blob of a thresholded mask, specks opened away and holes filled."""
    rows, cols = np.nonzero(mask)
    if not len(rows):
        return mask
    pad = 2 * radius + 1  # morphology only where the mask is: a fraction of the photo
    t, l = max(rows.min() - pad, 0), max(cols.min() - pad, 0)
    b, r = rows.max() + pad + 1, cols.max() + pad + 1
    structure = np.ones((2 * radius + 1, 2 * radius + 1), bool)
    part = ndimage.binary_opening(mask[t:b, l:r], structure=structure)
    part = ndimage.binary_closing(part, structure=structure)
    out = np.zeros_like(mask, dtype=bool)
    out[t:b, l:r] = ndimage.binary_fill_holes(_largest(part))
    return out


def background(name: str, image: np.ndarray, regions, weight: float, scale=(0.55, 1.0)) -> Source:
    """A photo that fills the frame, cropped at ``scale`` of its short side."""
    return Source(name, (Photo(name, block_mean_pyramid(_planes(image)), tuple(regions)),), weight, scale)


def _cutout(name: str, image: np.ndarray, mask: np.ndarray, regions, feather: float | None = None) -> Photo:
    """Crop ``image`` to ``mask``'s bounding box, with a feathered alpha (soft edge, like a real matte).

    Region boxes move into the cut-out's coordinates; a region without a box is the whole cut-out.
    """
    if feather is None:
        feather = max(0.6, 0.006 * max(mask.shape))
    rows, cols = np.nonzero(mask)
    pad = int(np.ceil(2 * feather))  # where the blurred edge falls below ~2%
    top, left = max(rows.min() - pad, 0), max(cols.min() - pad, 0)
    bottom, right = min(rows.max() + 1 + pad, mask.shape[0]), min(cols.max() + 1 + pad, mask.shape[1])
    alpha = ndimage.gaussian_filter(mask[top:bottom, left:right].astype(np.float32), feather)
    colour = _planes(np.asarray(image)[top:bottom, left:right])
    planes = np.concatenate([colour, np.rint(alpha * 255).astype(np.uint8)[None]], axis=0)
    shifted = []
    for r in regions:
        box = (0.0, 0.0, float(bottom - top), float(right - left))
        if r.box is not None:
            t, l, b, rr = r.box
            box = (t - top, l - left, b - top, rr - left)
        shifted.append(replace(r, box=box))
    return Photo(name, block_mean_pyramid(planes), tuple(shifted), has_alpha=True)


def _sample_image(name: str) -> np.ndarray:
    import matplotlib.image as mpimg
    from matplotlib import cbook

    return mpimg.imread(cbook.get_sample_data(name, asfileobj=False))


def _sklearn_image(name: str) -> np.ndarray:
    """scikit-learn's sample photo, read from its package data: the array that
    ``load_sample_images`` returns, without the seconds of importing scikit-learn."""
    import importlib.util
    from pathlib import Path

    from PIL import Image

    spec = importlib.util.find_spec("sklearn")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("scikit-learn is not installed; its sample images are stimulus sources")
    path = Path(list(spec.submodule_search_locations)[0]) / "datasets" / "images" / name
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def load_raw_photos() -> dict[str, np.ndarray]:
    """Every source photo as its package ships it (each read once)."""
    import skimage.data as data

    loaders = {
        name: getattr(data, name)
        for name in (
            "astronaut", "camera", "chelsea", "coffee", "rocket", "horse", "coins", "page", "text",
            "brick", "grass", "gravel", "moon", "hubble_deep_field", "immunohistochemistry", "cell",
        )
    }
    loaders["motorcycle"] = data.stereo_motorcycle  # (left, right, disparity)
    loaders["lfw"] = data.lfw_subset
    loaders["china"] = lambda: _sklearn_image("china.jpg")
    loaders["flower"] = lambda: _sklearn_image("flower.jpg")
    loaders["hopper"] = lambda: _sample_image("grace_hopper.jpg")
    loaders["present"] = lambda: _sample_image("Minduka_Present_Blue_Pack.png")
    loaders["logo"] = lambda: _sample_image("logo2.png")
    raw = {}
    for name, load in loaders.items():
        try:
            raw[name] = load()
        except Exception as exc:  # a package too old or too new: the stimuli would silently change
            raise RuntimeError(
                f"stimulus source photo {name!r} cannot be loaded ({type(exc).__name__}: {exc}); the embedded "
                "stimuli need scikit-image, scikit-learn and matplotlib with their bundled sample data"
            ) from exc
    raw["motorcycle"], _, raw["motorcycle_disparity"] = raw["motorcycle"]
    return raw


def _box_mask(shape, box) -> np.ndarray:
    mask = np.zeros(shape[:2], bool)
    t, l, b, r = box
    mask[t:b, l:r] = True
    return mask


def _motorcycle_mask(disparity: np.ndarray) -> np.ndarray:
    # The floor's disparity grows with the row; the motorcycle stands nearer
    # than the floor behind it. Where the tyres touch the floor disparity
    # cannot separate them, so the tyres are drawn as ellipses fitted by eye.
    disparity = np.where(np.isfinite(disparity), disparity, 0.0)
    rows = np.arange(disparity.shape[0])[:, None]
    floor = np.where(rows < 290, 26.0, 22.5 + 0.17 * (rows - 290))
    shape = disparity.shape
    near = (disparity > floor + 8.0) & (rows < 370) & _box_mask(shape, (75, 120, 465, 705))
    wheels = _ellipse(shape, 325, 224, 76, 76) | _ellipse(shape, 380, 615, 82, 86)
    stand = _box_mask(shape, (365, 335, 442, 352))
    return _clean(near | wheels | stand, radius=3)


def _cameraman_mask(camera: np.ndarray) -> np.ndarray:
    # his coat is far darker than lawn and sky; his face is not, so the head is an ellipse
    body = (camera < 75) & _box_mask(camera.shape, (85, 0, 512, 345))
    head = _ellipse(camera.shape, 162, 250, 72, 47)
    head[:185] &= camera[:185] < 185  # the sky behind his hair is brighter than face and hair
    body |= head
    body[:, 318:] &= camera[:, 318:] < 75  # keep the bright camera out: it is not the body
    return _clean(body)


def _flower_mask(flower: np.ndarray) -> np.ndarray:
    r, b = flower[:, :, 0].astype(int), flower[:, :, 2].astype(int)
    petals = (r > b + 40) & _ellipse(flower.shape, 228, 305, 145, 145)  # orange on blue-green foliage
    return _clean(petals)


def _pagoda_mask(china: np.ndarray) -> np.ndarray:
    # The sky and the haze over the lake are bright and bluish; the pagoda is
    # darker or red. Trees in front of its base come along (labelled plant).
    rgb = china.astype(int)
    bright_blue = (rgb.mean(axis=2) > 150) & (rgb[:, :, 2] >= rgb[:, :, 0] - 5)
    return _clean(~bright_blue & _box_mask(china.shape, (25, 75, 400, 390)))


def _coin_masks(coins: np.ndarray) -> list[np.ndarray]:
    """One mask per whole coin (bright discs on a dark tray)."""
    discs = ndimage.binary_fill_holes(ndimage.binary_opening(coins > 110, np.ones((5, 5), bool)))
    labels, n = ndimage.label(discs)
    masks = [labels == k for k in range(1, n + 1)]
    # whole coins only: not specks, not coins merged with the tray's rim
    return [m for m in masks if 900 <= m.sum() <= 6000 and _is_compact(m)]


def _is_compact(mask: np.ndarray) -> bool:
    rows, cols = np.nonzero(mask)
    h, w = np.ptp(rows) + 1, np.ptp(cols) + 1
    return max(h, w) < 1.4 * min(h, w) and mask.sum() > 0.6 * h * w


def _horse_colour(mask: np.ndarray) -> np.ndarray:
    # skimage's horse is a silhouette; paint it as a backlit dark bay horse
    h, w = mask.shape
    shade = np.linspace(1.0, 0.7, h)[:, None, None]
    base = np.array([70.0, 45.0, 28.0]) * shade
    return np.broadcast_to(base, (h, w, 3)).astype(np.uint8).copy()


def _source(name, image, mask, regions, weight, scale, feather=None) -> Source:
    return Source(name, (_cutout(name, image, mask, regions, feather),), weight, scale)


def _load_objects(raw: dict[str, np.ndarray]) -> tuple[Source, ...]:
    """The cut-outs pasted onto backgrounds; weights set the categories' base rates.

    Each entry: name, photo, mask, regions (boxes in the photo's pixels), weight,
    and the range of its long side as a fraction of the frame.
    """
    lfw = raw["lfw"][:100]  # lfw_subset: the first 100 are faces, the rest are not
    oval = _ellipse((25, 25), 12.0, 12.0, 12.5, 10.5)
    faces = tuple(_cutout(f"lfw_face_{i}", lfw[i], oval, [thing("face")], feather=0.8) for i in range(len(lfw)))
    coin_masks = _coin_masks(raw["coins"])
    coins = tuple(_cutout(f"coin_{k}", raw["coins"], m, [thing("object")]) for k, m in enumerate(coin_masks))
    a, h, cam, cof, china, cat = (raw[k] for k in ("astronaut", "hopper", "camera", "coffee", "china", "chelsea"))
    horse = ~raw["horse"]  # skimage's horse is True on the background
    present, logo, rocket, page, text = (raw[k] for k in ("present", "logo", "rocket", "page", "text"))
    rocket_mask = (rocket.mean(axis=2) > 85) & _box_mask(rocket.shape, (128, 306, 412, 348))
    return (
        Source("lfw_face", faces, 0.11, (0.16, 0.42)),
        _source("astronaut_head", a, _ellipse(a.shape, 128, 224, 98, 78),
                [thing("face", (60, 170, 205, 290))], 0.04, (0.25, 0.5)),
        _source("hopper_head", h, _ellipse(h.shape, 195, 316, 152, 122),
                [thing("face", (150, 205, 335, 425))], 0.04, (0.25, 0.5)),
        _source("cameraman", cam, _cameraman_mask(cam),
                [thing("face", (100, 210, 225, 300)), thing("body", (100, 0, 512, 345))], 0.06, (0.5, 0.9)),
        _source("cat_head", cat, _ellipse(cat.shape, 160, 228, 150, 205), [thing("animal")], 0.06, (0.3, 0.55)),
        _source("horse", _horse_colour(horse), horse, [thing("animal")], 0.06, (0.3, 0.6)),
        _source("coffee_cup", cof, _ellipse(cof.shape, 232, 283, 166, 206),
                [thing("object"), thing("food", (20, 160, 300, 440))], 0.07, (0.3, 0.55)),
        _source("flower", raw["flower"], _flower_mask(raw["flower"]), [thing("plant")], 0.07, (0.25, 0.5)),
        Source("coin", coins, 0.05, (0.1, 0.22)),
        _source("present", present, present[:, :, 3] > 0.5, [thing("object")], 0.05, (0.25, 0.45)),
        _source("logo_text", logo, logo[:, :, 3] > 0.5, [thing("text")], 0.03, (0.5, 0.85)),
        _source("page", page, np.ones(page.shape, bool), [thing("text")], 0.05, (0.35, 0.65), feather=0.6),
        _source("handwriting", text, np.ones(text.shape, bool), [thing("text")], 0.04, (0.35, 0.65), feather=0.6),
        _source("motorcycle", raw["motorcycle"], _motorcycle_mask(raw["motorcycle_disparity"]),
                [thing("vehicle")], 0.05, (0.45, 0.8)),
        _source("rocket", rocket, _clean(rocket_mask, radius=1), [thing("vehicle")], 0.04, (0.5, 0.85)),
        _source("pagoda", china, _pagoda_mask(china),
                [thing("building", (25, 75, 395, 390)), stuff("plant", (340, 75, 400, 390), 0.03)], 0.06, (0.5, 0.85)),
    )


def _load_backgrounds(raw: dict[str, np.ndarray]) -> tuple[Source, ...]:
    """Scene and texture photos that fill the frame; weights set the categories' base rates."""
    texture = (0.3, 0.8)  # textures look alike at any crop, so they may be cropped closer
    return (
        background("china", raw["china"], [
            scene("outdoor"), thing("building", (25, 75, 395, 390)),
            stuff("sky", (0, 0, 60, 640)), stuff("sky", (0, 380, 220, 640)), stuff("sky", (0, 0, 150, 120)),
            stuff("water", (225, 380, 335, 600), 0.05), stuff("water", (280, 0, 340, 100), 0.05),
            stuff("plant", (180, 560, 427, 640)), stuff("plant", (340, 380, 427, 560)), stuff("plant", (150, 0, 427, 90)),
        ], 0.10),
        background("camera", raw["camera"], [
            scene("outdoor"), thing("face", (100, 210, 225, 300)), thing("body", (100, 0, 512, 345)),
            thing("object", (130, 230, 512, 400)), thing("building", (115, 330, 245, 512)),
            stuff("sky", (0, 300, 165, 512)), stuff("sky", (0, 0, 125, 190)), stuff("plant", (250, 150, 512, 512)),
        ], 0.07),
        background("rocket", raw["rocket"], [
            scene("outdoor"), thing("vehicle", (125, 305, 420, 350)), stuff("sky", (0, 60, 370, 580)),
        ], 0.06),
        background("motorcycle", raw["motorcycle"], [
            scene("indoor"), thing("vehicle", (75, 120, 465, 705)),
            thing("furniture", (110, 60, 320, 310)), thing("furniture", (0, 350, 300, 740)),  # bench, shelves
        ], 0.07),
        background("coffee", raw["coffee"], [
            scene("indoor"), thing("object", (70, 80, 395, 485)), thing("food", (20, 160, 300, 440)),
            # the wooden table around the saucer
            stuff("furniture", (100, 0, 400, 80)), stuff("furniture", (0, 480, 400, 600)),
            stuff("furniture", (0, 150, 70, 480)),
        ], 0.06),
        background("astronaut", raw["astronaut"], [
            scene("indoor"), thing("face", (60, 170, 205, 290)), thing("body", (190, 20, 512, 450)),
            thing("flag", (0, 0, 330, 120)), thing("vehicle", (0, 355, 300, 475)), thing("object", (370, 300, 512, 512)),
        ], 0.07),
        background("hopper", raw["hopper"], [
            scene("indoor"), thing("face", (150, 205, 335, 425)), thing("body", (320, 20, 600, 512)),
            thing("flag", (0, 0, 470, 190)),
        ], 0.06),
        background("chelsea", raw["chelsea"], [thing("animal", (0, 20, 300, 420))], 0.05),
        background("flower", raw["flower"], [stuff("plant", None, 0.3), thing("plant", (90, 165, 365, 445))], 0.05),
        background("grass", raw["grass"], [stuff("plant"), stuff("natural_texture")], 0.06, texture),
        background("gravel", raw["gravel"], [stuff("natural_texture")], 0.05, texture),
        background("brick", raw["brick"], [stuff("artificial_texture")], 0.07, texture),
        background("moon", raw["moon"], [stuff("celestial"), stuff("natural_texture")], 0.03, texture),
        background("hubble_deep_field", raw["hubble_deep_field"], [stuff("celestial"), stuff("sky")], 0.04, texture),
        background("immunohistochemistry", raw["immunohistochemistry"], [stuff("microscopy")], 0.03, texture),
        background("cell", raw["cell"], [stuff("microscopy")], 0.02, (0.5, 1.0)),  # keep the cell in view
        background("coins", raw["coins"], [stuff("object", (20, 20, 285, 370), 0.1)], 0.03, texture),
        background("page", raw["page"], [stuff("text")], 0.03, (0.5, 1.0)),
        background("handwriting", raw["text"], [stuff("text", (40, 0, 172, 448))], 0.03, (0.5, 1.0)),
    )


@lru_cache(maxsize=1)
def load_library() -> PhotoLibrary:
    """Load and prepare every source photo, once per process (a few seconds)."""
    raw = load_raw_photos()
    return PhotoLibrary(backgrounds=_load_backgrounds(raw), objects=_load_objects(raw))
