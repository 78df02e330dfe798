"""Image pairs with known correspondences, for keypoint matching (:mod:`.keypoints`).

Two sources, where the seed (Ch. 2.4.3) had annotated PASCAL keypoints:

* **synthetic warps** of photos of the package's library (:data:`WARP_PHOTOS`,
  :mod:`features.photos`), resized as the seed resizes (smaller side 227,
  aspect ratio kept, :func:`to_side`): a homography whose rotation, scale,
  shear, tilt and translation grow together with one number, the *warp size*
  (the seed's viewpoint distance; :func:`warp_homography`), maps a point p
  of image A to H p of image B exactly (:func:`warp_image`, :func:`map_points`);
* **the stereo pair** scikit-image ships (``skimage.data.stereo_motorcycle``,
  Middlebury 2014) with its ground-truth disparity: the left pixel (x, y) is
  the right pixel (x - d, y); invalid disparities are inf (:func:`stereo_pair`;
  the convention is tested against the images).

Keypoints are Harris corners of A (:func:`detect_keypoints`), kept
:data:`MARGIN` pixels from the border; those whose true match in B is not as
far inside are dropped. Points are (x, y) = (column, row), pixel centres at
integers.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

#: The seed's input size: the smaller side of every image, in pixels.
SIDE = 227
#: Colour photos of :func:`features.photos.load_raw_photos` that are warped
#: (and the cameraman, grey); the motorcycle is kept for the stereo pair.
WARP_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "china", "flower", "hopper", "camera")
#: Keypoints and their true matches stay this far from the border: inside the
#: span of conv3/conv4 unit centres (pixel 17 to at most 32 from each edge for
#: CaffeNet, 15 to 30 for AlexNet at 16-pixel jumps), so no match needs an
#: extrapolated feature.
MARGIN = 32


# ----------------------------------------------------------------------------- images and pairs


@dataclass(frozen=True)
class KeypointPair:
    """Two images and the true location in B of each keypoint of A (x = column, y = row)."""

    dataset: str  # "warp" | "stereo"
    name: str
    warp_size: float | None
    image_a: np.ndarray  # float32 (H, W, 3) in [0, 1]
    image_b: np.ndarray
    points_a: np.ndarray  # (K, 2) x, y
    points_b: np.ndarray
    homography: np.ndarray | None = None  # warp pairs: points_b = map_points(homography, points_a)

    @property
    def key_a(self) -> str:
        return f"{self.dataset}:{self.name}"


def to_side(image: np.ndarray, side: int = SIDE) -> np.ndarray:
    """RGB float32 in [0, 1] with its smaller side ``side`` (aspect ratio kept, anti-aliased), as the seed resizes."""
    from skimage.transform import resize

    image = np.asarray(image)
    scale = 1.0 / 255 if image.dtype == np.uint8 else 1.0
    image = image.astype(np.float32) * scale
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = image[..., :3]
    h, w = image.shape[:2]
    shape = (side, max(side, round(w * side / h))) if h <= w else (max(side, round(h * side / w)), side)
    return resize(image, shape, order=1, anti_aliasing=True, preserve_range=True).astype(np.float32)


def warp_photos(side: int = SIDE, names: Iterable[str] = WARP_PHOTOS) -> dict[str, np.ndarray]:
    """The photos to warp, from the package's library, each with its smaller side ``side``."""
    from features.photos import load_raw_photos

    raw = load_raw_photos()
    return {name: to_side(raw[name], side) for name in names}


def warp_homography(size: float, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """3x3 homography (x, y, 1) of warp size ``size`` (0: identity, 1: the largest) for an image of ``shape``.

    About the image centre, with directions drawn from ``rng`` and magnitudes
    fixed by ``size``: rotation ``30 * size`` degrees, scale ``1.5 ** (+-size)``,
    shear ``0.3 * size``, a tilt (the projective denominator varies by
    ``+-0.2 * size`` across the smaller side: opposite edges are scaled 1.5x
    against each other at size 1) and a translation of ``0.1 * size`` of the
    smaller side.
    """
    h, w = shape
    side = min(h, w)
    c = np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2], [0, 0, 1]], dtype=np.float64)
    sign = lambda: rng.choice([-1.0, 1.0])  # noqa: E731
    angle = np.deg2rad(30.0 * size) * sign()
    scale = 1.5 ** (size * sign())
    shear = 0.3 * size * sign()
    tilt_dir = rng.uniform(0, 2 * np.pi)
    tilt = 0.4 * size / side * np.array([np.cos(tilt_dir), np.sin(tilt_dir)])
    move_dir = rng.uniform(0, 2 * np.pi)
    move = 0.1 * size * side * np.array([np.cos(move_dir), np.sin(move_dir)])
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    affine = rot @ np.array([[scale, scale * shear, 0], [0, scale, 0], [0, 0, 1]])
    perspective = np.array([[1, 0, 0], [0, 1, 0], [tilt[0], tilt[1], 1]])
    back = np.array([[1, 0, (w - 1) / 2 + move[0]], [0, 1, (h - 1) / 2 + move[1]], [0, 0, 1]])
    matrix = back @ affine @ perspective @ c
    return matrix / matrix[2, 2]


def map_points(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(K, 2) points x, y of A -> their exact positions in B."""
    points = np.asarray(points, dtype=np.float64)
    mapped = np.c_[points, np.ones(len(points))] @ homography.T
    return mapped[:, :2] / mapped[:, 2:3]


def warp_image(image: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """B with ``B(H p) = A(p)`` (bilinear; what A does not cover is black)."""
    from skimage.transform import ProjectiveTransform, warp

    inverse = ProjectiveTransform(matrix=np.linalg.inv(homography))
    return warp(image, inverse, order=1, mode="constant", cval=0.0, preserve_range=True).astype(np.float32)


def inside(points: np.ndarray, shape: tuple[int, int], margin: float) -> np.ndarray:
    """Which (x, y) points are at least ``margin`` pixels from every edge of an image of ``shape``."""
    h, w = shape
    x, y = np.asarray(points, dtype=np.float64).T
    return (x >= margin) & (x <= w - 1 - margin) & (y >= margin) & (y <= h - 1 - margin)


def detect_keypoints(image: np.ndarray, n: int, margin: float = MARGIN, min_distance: int = 5) -> np.ndarray:
    """Up to ``n`` Harris corners (x, y) of the image's grey level, strongest first, ``margin`` from the border."""
    from skimage.feature import corner_harris, corner_peaks

    grey = np.asarray(image, dtype=np.float64).mean(axis=2)
    response = corner_harris(grey, sigma=1.5)
    peaks = corner_peaks(response, min_distance=min_distance, threshold_rel=0.01,
                         exclude_border=int(np.ceil(margin)))
    peaks = peaks[np.argsort(-response[peaks[:, 0], peaks[:, 1]], kind="stable")]
    points = peaks[:, ::-1].astype(np.float64)
    return points[inside(points, grey.shape, margin)][:n]


def warp_pairs(
    photos: Mapping[str, np.ndarray], sizes: Iterable[float], n_keypoints: int, warps_per_photo: int = 1,
    seed: int = 0, margin: float = MARGIN,
) -> list[KeypointPair]:
    """Each photo warped ``warps_per_photo`` times at every warp size; keypoints whose match leaves B dropped."""
    pairs = []
    for p, (name, image) in enumerate(photos.items()):
        candidates = detect_keypoints(image, 4 * n_keypoints, margin)
        for s, size in enumerate(sizes):
            for r in range(warps_per_photo):
                rng = np.random.default_rng([seed, p, s, r])
                homography = warp_homography(float(size), image.shape[:2], rng)
                truth = map_points(homography, candidates)
                keep = np.flatnonzero(inside(truth, image.shape[:2], margin))[:n_keypoints]
                pairs.append(KeypointPair("warp", name, float(size), image, warp_image(image, homography),
                                          candidates[keep], truth[keep], homography))
    return pairs


def stereo_truth(points_left: np.ndarray, disparity: np.ndarray, window: int = 2, max_range: float = 2.0):
    """True right-image points of left-image points (full resolution) and which of them are valid.

    Middlebury's convention: left pixel (x, y) is right pixel (x - d, y).
    Valid: the disparity is finite in the ``2 window + 1`` square around the
    point and varies there by at most ``max_range`` pixels (no depth edge,
    where the nearest pixel's disparity may belong to the other surface).
    """
    h, w = disparity.shape
    xi = np.clip(np.rint(points_left[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(points_left[:, 1]).astype(int), 0, h - 1)
    valid = np.zeros(len(points_left), bool)
    d = np.full(len(points_left), np.nan)
    for k, (x, y) in enumerate(zip(xi, yi)):
        patch = disparity[max(0, y - window): y + window + 1, max(0, x - window): x + window + 1]
        if np.isfinite(patch).all() and patch.max() - patch.min() <= max_range:
            valid[k], d[k] = True, disparity[y, x]
    right = np.c_[points_left[:, 0] - d, points_left[:, 1]]
    return right, valid


def stereo_pair(n_keypoints: int, side: int = SIDE, margin: float = MARGIN) -> KeypointPair:
    """The motorcycle pair resized (smaller side ``side``), with keypoints of valid disparity only."""
    from skimage.data import stereo_motorcycle

    left, right, disparity = stereo_motorcycle()
    a, b = to_side(left, side), to_side(right, side)
    sy, sx = a.shape[0] / left.shape[0], a.shape[1] / left.shape[1]
    candidates = detect_keypoints(a, 4 * n_keypoints, margin)
    # resize maps the centre of output pixel x to input coordinate (x + 0.5) / s - 0.5
    full = np.c_[(candidates[:, 0] + 0.5) / sx - 0.5, (candidates[:, 1] + 0.5) / sy - 0.5]
    truth_full, valid = stereo_truth(full, disparity)
    truth = np.c_[(truth_full[:, 0] + 0.5) * sx - 0.5, (truth_full[:, 1] + 0.5) * sy - 0.5]
    keep = np.flatnonzero(valid & inside(np.nan_to_num(truth, nan=-1.0), a.shape[:2], margin))[:n_keypoints]
    return KeypointPair("stereo", "motorcycle", None, a, b, candidates[keep], truth[keep])
