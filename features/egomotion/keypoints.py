"""Keypoint matching with known correspondences: the seed's Fig. 2.4 analogue.

The seed (Ch. 2.4.3) matches keypoints across PASCAL object instances: each
ground-truth box is resized (aspect ratio kept) so that its smaller side is
227 pixels, conv feature maps are computed for both images of a pair, the
features at each keypoint of the first image predict where the same keypoint
is in the second, and "the normalized pixel distance between the actual and
predicted keypoint locations" is the error, averaged over keypoints, pairs and
classes, as a function of the viewpoint distance between the two images
(Fig. 2.4: conv3 and conv4). The chapter does not say what the distance is
normalised by (its details are in supplementary material we do not have):
here it is divided by the image diagonal (:func:`normalised_error`).

Instead of annotated keypoints on different instances, the correspondences
here are known exactly (:mod:`.correspondences`): synthetic warps of the
library's photos (a homography per *warp size*, the seed's viewpoint
distance) and scikit-image's stereo pair with its ground-truth disparity.

The protocol, one function a step:

1. :func:`.correspondences.detect_keypoints`: Harris corners of A, away from
   the border; those whose true match falls outside B's margin are dropped;
2. :func:`feature_maps`: a trunk's ReLU outputs (conv3, conv4), and
   :func:`layer_geometry`: where each unit's receptive field sits in pixels
   (unit i is centred on pixel ``start + jump * i``);
3. :func:`sample_descriptors`: A's features bilinearly sampled at each
   keypoint, L2-normalised;
4. :func:`match_keypoints`: B's feature map bilinearly sampled on a dense
   pixel grid (every ``grid_step`` pixels, over the span of its units'
   centres, :func:`dense_grid`), the grid point with the nearest descriptor
   (highest cosine) is the prediction;
5. :func:`normalised_error`, and :func:`chance_error` (a uniformly random
   grid point: the error of a guess).

Networks (:class:`Trunk`) are CaffeNet conv trunks: a seeded random
initialisation (:func:`random_trunk`), a ``caffenet.pt`` state_dict
(:func:`caffenet_file_trunk`), or torchvision's ImageNet AlexNet when its file
is in the torch hub cache (:func:`imagenet_alexnet_trunk`; never downloaded).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from encoding.base.errors import InputError
from features.egomotion.correspondences import KeypointPair
from features.egomotion.networks import natural_trunk, normalize_rgb

#: The layers of Fig. 2.4.
LAYERS = ("conv3", "conv4")
#: What the chapter reports for Fig. 2.4 (its text; the plot's values are not in it).
SEED_REPORTED = (
    "Seed Fig. 2.4 (PASCAL intra-class keypoints, conv3 and conv4): the chapter's text gives the ordering, "
    "no numbers. KITTI-Net (egomotion, 20K frames) beats AlexNet-20K and AlexNet-100K and is beaten only by "
    "AlexNet-1M; AlexNet-Rand beats AlexNet-20K; SIFT matches AlexNet-1M's conv4; KITTI-Net significantly "
    "beats KITTI-SFA-Net."
)

#: Modules that act on each position alone (or across channels only): they leave the geometry as it is.
_POINTWISE = (nn.ReLU, nn.LocalResponseNorm, nn.Dropout, nn.Identity, nn.BatchNorm2d)


# ----------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class LayerGeometry:
    """Where a layer's units sit in its input image (pixel centres at integer coordinates).

    Unit i (along x or y) has its receptive field centred on pixel
    ``start + jump * i`` and ``size`` pixels wide.
    """

    start: float
    jump: int
    size: int

    def to_units(self, pixels: np.ndarray) -> np.ndarray:
        return (np.asarray(pixels, dtype=np.float64) - self.start) / self.jump

    def to_pixels(self, units: np.ndarray) -> np.ndarray:
        return self.start + self.jump * np.asarray(units, dtype=np.float64)


def _square(value) -> int:
    values = value if isinstance(value, tuple) else (value, value)
    if values[0] != values[1]:
        raise ValueError(f"only square kernels, strides and paddings are supported, got {value}")
    return int(values[0])


def layer_geometry(trunk: nn.Sequential, upto: str) -> LayerGeometry:
    """Receptive-field geometry of ``trunk``'s output at child ``upto`` (inclusive).

    Each convolution or pooling of kernel k (dilated to ``d (k - 1) + 1``),
    stride s and padding p moves the first centre by ``((k - 1) / 2 - p)`` input
    jumps, widens the field by ``k - 1`` jumps and multiplies the jump by s.
    Pooling in ceil mode drops or adds units at the end only: the centres stay.
    """
    start, jump, size = 0.0, 1, 1
    for name, module in trunk.named_children():
        if isinstance(module, (nn.Conv2d, nn.MaxPool2d, nn.AvgPool2d)):
            k, s, p = _square(module.kernel_size), _square(module.stride), _square(module.padding)
            k = _square(getattr(module, "dilation", 1)) * (k - 1) + 1
            start += ((k - 1) / 2 - p) * jump
            size += (k - 1) * jump
            jump *= s
        elif not isinstance(module, _POINTWISE):
            raise ValueError(f"no receptive-field rule for {type(module).__name__} ({name})")
        if name == upto:
            return LayerGeometry(start, jump, size)
    raise KeyError(f"{upto!r} is not a child of the trunk")


# ----------------------------------------------------------------------------- networks


#: Layer name -> child of ``CaffeNet().features`` (the ReLU outputs).
CAFFENET_TRUNK_LAYERS = {f"conv{i}": f"relu{i}" for i in range(1, 6)}
#: Layer name -> child of torchvision's ``alexnet().features``.
ALEXNET_TRUNK_LAYERS = {"conv1": "1", "conv2": "4", "conv3": "7", "conv4": "9", "conv5": "11"}


@dataclass(frozen=True)
class Trunk:
    """A conv trunk (``nn.Sequential``) with its named layers and what it is."""

    name: str
    module: nn.Sequential
    layers: Mapping[str, str]
    source: str
    info: dict = field(default_factory=dict)


def random_trunk(seed: int, name: str = "random") -> Trunk:
    """CaffeNet conv1-pool5 with the egomotion network's He initialisation, seeded (the seed's AlexNet-Rand)."""
    from features.egomotion.train import seeded
    from features.weights import state_dict_sha256

    with seeded(seed, "cpu"):
        module = natural_trunk()
    return Trunk(name, module.eval(), CAFFENET_TRUNK_LAYERS,
                 f"CaffeNet trunk, He initialisation (features.egomotion.networks.natural_trunk), seed {seed}",
                 {"kind": "random", "seed": int(seed), "state_dict_sha256": state_dict_sha256(module.state_dict())})


def caffenet_file_trunk(name: str, path: Path) -> Trunk:
    """The conv trunk of a CaffeNet state_dict file (``p2v egomotion pretrain --data natural``'s caffenet.pt).

    The file holds a full ``features.caffenet.CaffeNet`` (its ``features.*``
    tensors are loaded, strictly, into :func:`features.caffenet.caffenet_trunk`;
    fc6-fc8 are not needed here) or the trunk alone (``conv1.weight`` ...).
    """
    from features.caffenet import caffenet_trunk
    from features.egomotion.state_dicts import load_state
    from features.weights import file_sha256, read_sidecar

    state = load_state(path)
    if any(k.startswith("features.") for k in state):
        state = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
    trunk = caffenet_trunk()
    try:
        trunk.load_state_dict(state)
    except RuntimeError as exc:
        lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
        raise InputError(f"is not a CaffeNet state_dict ({lines[1] if len(lines) > 1 else lines[0]})"[:300], path) from None
    sidecar = (read_sidecar(path) or {}).get("content", {})  # pretrain's caffenet.json says what was trained
    trained = sidecar.get("trained", "")
    source = f"CaffeNet state_dict {path}" + (f" ({trained})" if trained else "")
    info = {"kind": "file", "path": str(Path(path).resolve()), "file_sha256": file_sha256(path), "trained": trained}
    if "heldout_transformation_accuracy" in sidecar:  # how far its pretraining got (chance: 1 / bins)
        info["heldout_transformation_accuracy"] = sidecar["heldout_transformation_accuracy"]
    return Trunk(name, trunk.eval(), CAFFENET_TRUNK_LAYERS, source, info)


def imagenet_alexnet_trunk(name: str = "alexnet-imagenet") -> Trunk:
    """torchvision's ImageNet AlexNet (the seed's AlexNet-1M analogue), from the torch hub cache only.

    Raises :class:`InputError` (saying where the file would be) when it is not
    cached: nothing is downloaded. Its architecture is torchvision's AlexNet
    (64-192-384-256-256 channels, no LRN), not CaffeNet.
    """
    from features.weights import build_architecture, imagenet_file, load_weights

    found = imagenet_file("alexnet")
    if not found.cached:
        raise InputError(f"torchvision's ImageNet AlexNet is not in the torch hub cache ({found.path} is missing); "
                         f"nothing is downloaded: put {found.path.name} there (or set TORCH_HOME) to add it")
    with torch.device("meta"):
        skeleton = build_architecture("alexnet")[0]
    net, info = load_weights("alexnet", "imagenet", 0, skeleton, ["features.9"])
    return Trunk(name, net.features.eval(), ALEXNET_TRUNK_LAYERS, f"torchvision AlexNet, {info.get('name')}", info)


# ----------------------------------------------------------------------------- features and matching


@dataclass(frozen=True)
class FeatureMap:
    """One layer's output for one image, (C, h, w), and where its units sit in the image."""

    values: np.ndarray
    geometry: LayerGeometry


def feature_maps(trunk: Trunk, image: np.ndarray, layers: Iterable[str], device: str = "cpu") -> dict[str, FeatureMap]:
    """The trunk's outputs at ``layers`` for one float (H, W, 3) image in [0, 1] (ImageNet-normalised, as trained)."""
    wanted = {trunk.layers[layer]: layer for layer in layers}
    x = normalize_rgb(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float().to(device))
    module = trunk.module.to(device).eval()
    out: dict[str, FeatureMap] = {}
    with torch.no_grad():
        for name, child in module.named_children():
            x = child(x)
            if name in wanted:
                out[wanted[name]] = FeatureMap(x[0].float().cpu().numpy(), layer_geometry(module, name))
            if len(out) == len(wanted):
                break
    return out


def sample_descriptors(fmap: FeatureMap, points: np.ndarray) -> np.ndarray:
    """(K, C) bilinear samples of the map at pixel points (x, y), each L2-normalised.

    Points beyond the span of the units' centres take the edge values.
    """
    values = fmap.values
    _, h, w = values.shape
    u = np.clip(fmap.geometry.to_units(points[:, 0]), 0, w - 1)
    v = np.clip(fmap.geometry.to_units(points[:, 1]), 0, h - 1)
    u0, v0 = np.minimum(np.floor(u).astype(int), max(w - 2, 0)), np.minimum(np.floor(v).astype(int), max(h - 2, 0))
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    fu, fv = (u - u0)[None], (v - v0)[None]
    sampled = ((1 - fv) * ((1 - fu) * values[:, v0, u0] + fu * values[:, v0, u1])
               + fv * ((1 - fu) * values[:, v1, u0] + fu * values[:, v1, u1])).T
    norms = np.linalg.norm(sampled, axis=1, keepdims=True)
    return sampled / np.maximum(norms, 1e-12)


def dense_grid(fmap: FeatureMap, step: float) -> np.ndarray:
    """(G, 2) pixel points (x, y) every ``step`` pixels over the span of the map's unit centres."""
    _, h, w = fmap.values.shape
    g = fmap.geometry
    xs = np.arange(g.start, g.to_pixels(w - 1) + 1e-9, step)
    ys = np.arange(g.start, g.to_pixels(h - 1) + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    return np.c_[gx.ravel(), gy.ravel()]


def match_keypoints(map_a: FeatureMap, map_b: FeatureMap, points_a: np.ndarray, grid_step: float) -> np.ndarray:
    """Predicted (x, y) in B of each keypoint of A: the grid point of B with the nearest (cosine) descriptor."""
    grid = dense_grid(map_b, grid_step)
    similarity = sample_descriptors(map_a, points_a) @ sample_descriptors(map_b, grid).T
    return grid[np.argmax(similarity, axis=1)]


def normalised_error(predicted: np.ndarray, truth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixel distance between predicted and true locations over the image diagonal (our reading of the seed's)."""
    return np.linalg.norm(np.asarray(predicted) - np.asarray(truth), axis=1) / np.hypot(*shape[:2])


def chance_error(map_b: FeatureMap, truth: np.ndarray, shape: tuple[int, int], grid_step: float) -> np.ndarray:
    """Expected normalised error of a uniformly random grid point of B, per keypoint: what a guess scores."""
    grid = dense_grid(map_b, grid_step)
    return np.array([normalised_error(grid, np.broadcast_to(t, grid.shape), shape).mean() for t in truth])


# ----------------------------------------------------------------------------- the evaluation


@dataclass(frozen=True)
class PairErrors:
    """Per-keypoint errors of one network layer on one pair."""

    network: str
    layer: str
    dataset: str
    name: str
    warp_size: float | None
    errors: np.ndarray
    chance: np.ndarray


@dataclass(frozen=True)
class KeypointRow:
    """One line of ``keypoints.csv``: errors pooled over every keypoint of every pair of a setting."""

    network: str
    layer: str
    dataset: str
    warp_size: float | None
    n_pairs: int
    n_keypoints: int
    error_mean: float
    error_median: float
    fraction_within: float
    threshold: float
    chance_mean: float
    #: Standard error of the mean over pairs (keypoints of one pair are not independent); none for one pair.
    error_sem_pairs: float | None = None

    def to_dict(self) -> dict:
        row = asdict(self)
        for key in ("warp_size", "error_sem_pairs"):
            row[key] = "" if row[key] is None else row[key]
        return row


def evaluate_trunk(
    trunk: Trunk, pairs: list[KeypointPair], layers: Iterable[str] = LAYERS, grid_step: float = 4.0,
    device: str = "cpu", progress: bool = False,
) -> list[PairErrors]:
    """Match every pair's keypoints with each of ``layers``; A's maps are computed once per image."""
    layers = tuple(layers)
    cache: dict[str, dict[str, FeatureMap]] = {}
    results = []
    for pair in tqdm(pairs, desc=f"keypoints {trunk.name}", disable=not progress, mininterval=2.0):
        if pair.key_a not in cache:
            cache[pair.key_a] = feature_maps(trunk, pair.image_a, layers, device)
        maps_b = feature_maps(trunk, pair.image_b, layers, device)
        shape = pair.image_b.shape[:2]
        for layer in layers:
            predicted = match_keypoints(cache[pair.key_a][layer], maps_b[layer], pair.points_a, grid_step)
            results.append(PairErrors(
                trunk.name, layer, pair.dataset, pair.name, pair.warp_size,
                normalised_error(predicted, pair.points_b, shape),
                chance_error(maps_b[layer], pair.points_b, shape, grid_step),
            ))
    return results


def summarise(errors: list[PairErrors], threshold: float = 0.05) -> list[KeypointRow]:
    """Pool keypoints over pairs per (network, layer, dataset, warp size).

    Rows come by network and layer (in first-seen order), then the warps by
    size, then the stereo pair.
    """
    groups: dict[tuple, list[PairErrors]] = {}
    for e in errors:
        groups.setdefault((e.network, e.layer, e.dataset, e.warp_size), []).append(e)
    networks = list(dict.fromkeys(e.network for e in errors))
    layers = list(dict.fromkeys(e.layer for e in errors))
    order = sorted(groups, key=lambda k: (networks.index(k[0]), layers.index(k[1]), k[2] != "warp", k[3] or 0.0))
    rows = []
    for network, layer, dataset, size in order:
        group = groups[(network, layer, dataset, size)]
        err = np.concatenate([g.errors for g in group])
        chance = np.concatenate([g.chance for g in group])
        per_pair = np.array([g.errors.mean() for g in group if len(g.errors)])
        nan = float("nan")
        rows.append(KeypointRow(
            network, layer, dataset, size, len(group), len(err),
            float(err.mean()) if len(err) else nan, float(np.median(err)) if len(err) else nan,
            float(np.mean(err <= threshold)) if len(err) else nan, threshold,
            float(chance.mean()) if len(chance) else nan,
            float(per_pair.std(ddof=1) / np.sqrt(len(per_pair))) if len(per_pair) > 1 else None,
        ))
    return rows
