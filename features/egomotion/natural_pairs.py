"""Natural-image pairs with simulated camera motion (the seed's KITTI/SF analogue).

A pair is two square crops of one photo: ``a`` is the camera's first view,
``b`` the view after the camera pans by (tx, ty) crop pixels in the image
plane, moves forward (``zoom``: the scene appears magnified by that factor)
and rolls by ``rotation`` degrees (the view turns counter-clockwise, so the
content turns clockwise as displayed). Each dimension is binned into 20
uniform classes over its range (zoom in log space), as the seed bins KITTI's
odometry.

Coordinates: x to the right, y down. Crops are sampled with bilinear
interpolation from inside the photo only (each pair's footprint is kept
within bounds), so no padding reveals the motion.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

N_BINS = 20


@dataclass(frozen=True)
class CameraRanges:
    """Largest motion per dimension (pan as a fraction of the crop, zoom factor, roll in degrees) and the bins.

    A pair whose first view has a pixel sd (over its pixels and channels, in
    [0, 1] units) below ``min_contrast`` is redrawn: a flat crop (sky, a wall)
    shows no motion, so its label is noise. The ranges are wide enough that a
    pan bin is 3 crop pixels of a 99-pixel crop; at (0.125, 1.2, 15) a bin was
    1.2 pixels, and the networks of docs/egomotion_quick_natural learned zoom
    only after ~1,800 iterations and pan and roll not at all in 4,000.
    """

    shift: float = 0.3
    zoom: float = 1.5
    rotation: float = 30.0
    bins: int = N_BINS
    min_contrast: float = 0.06

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class CameraMotion:
    """Per pair: pan (crop pixels), zoom factor, roll (degrees)."""

    tx: torch.Tensor
    ty: torch.Tensor
    zoom: torch.Tensor
    rotation: torch.Tensor

    def labels(self, crop_size: int, ranges: CameraRanges = CameraRanges()) -> dict[str, torch.Tensor]:
        """20 uniform bins per dimension over [-max, max] (zoom: log zoom over [-log max, log max])."""
        s = ranges.shift * crop_size
        lz = math.log(ranges.zoom)
        return {
            "tx": uniform_bin(self.tx, -s, s, ranges.bins),
            "ty": uniform_bin(self.ty, -s, s, ranges.bins),
            "zoom": uniform_bin(torch.log(self.zoom), -lz, lz, ranges.bins),
            "rotation": uniform_bin(self.rotation, -ranges.rotation, ranges.rotation, ranges.bins),
        }


@dataclass
class CameraPairs:
    """Crops as float (N, 3, S, S) in [0, 1], the motion between them and its class per dimension."""

    a: torch.Tensor
    b: torch.Tensor
    motion: CameraMotion
    labels: dict[str, torch.Tensor]


def uniform_bin(x: torch.Tensor, lo: float, hi: float, n_bins: int) -> torch.Tensor:
    """Bin ``x`` in [lo, hi] into ``n_bins`` equal classes; ``hi`` itself falls into the last."""
    x = torch.as_tensor(x, dtype=torch.float64)
    tol = 1e-6 * max(abs(lo), abs(hi), 1.0)  # float32 inputs at the very edge
    if x.numel() and ((x < lo - tol).any() or (x > hi + tol).any()):
        raise ValueError(f"value outside [{lo}, {hi}]")
    return torch.floor((x - lo) / (hi - lo) * n_bins).long().clamp(0, n_bins - 1)


def _rotation(deg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    rad = deg.to(torch.float64) * (math.pi / 180.0)
    return torch.cos(rad), torch.sin(rad)


def view_grid(
    center: torch.Tensor, scale: torch.Tensor, motion: CameraMotion | None, crop_size: int, photo_hw: tuple[int, int]
) -> torch.Tensor:
    """Sampling grid (N, S, S, 2) for ``grid_sample`` (align_corners=True) of each view.

    A crop pixel q (offset q_c from the crop centre) of the first view shows
    photo point ``center + scale * q_c``; after the motion it shows
    ``center + scale * (t + R(rotation) q_c / zoom)``, R turning the view
    counter-clockwise as displayed.
    """
    n = center.shape[0]
    device = center.device
    h, w = photo_hw
    r = torch.arange(crop_size, dtype=torch.float64, device=device) - (crop_size - 1) / 2.0
    qy, qx = torch.meshgrid(r, r, indexing="ij")  # (S, S)
    qx, qy = qx.expand(n, -1, -1), qy.expand(n, -1, -1)
    sc = scale.to(torch.float64).view(n, 1, 1)
    if motion is None:
        px, py = qx, qy
    else:
        cos, sin = _rotation(motion.rotation)
        cos, sin = cos.view(n, 1, 1), sin.view(n, 1, 1)
        z = motion.zoom.to(torch.float64).view(n, 1, 1)
        # R(theta) = [[cos, sin], [-sin, cos]] with y down turns a vector counter-clockwise as displayed.
        px = motion.tx.to(torch.float64).view(n, 1, 1) + (cos * qx + sin * qy) / z
        py = motion.ty.to(torch.float64).view(n, 1, 1) + (-sin * qx + cos * qy) / z
    x = center[:, 0].to(torch.float64).view(n, 1, 1) + sc * px
    y = center[:, 1].to(torch.float64).view(n, 1, 1) + sc * py
    return torch.stack([2 * x / (w - 1) - 1, 2 * y / (h - 1) - 1], -1)


def footprint_radius(crop_size: int, ranges: CameraRanges) -> float:
    """Largest distance (in units of ``scale``) from the centre that either view may sample."""
    half = (crop_size - 1) / 2.0 * math.sqrt(2.0)
    return ranges.shift * crop_size * math.sqrt(2.0) + half * ranges.zoom  # zoom-out shows more


def _sample_camera_motion(n: int, crop_size: int, generator: torch.Generator, ranges: CameraRanges = CameraRanges()) -> CameraMotion:
    """Uniform pan and roll, log-uniform zoom, within ``ranges``."""

    def u(k: int) -> torch.Tensor:
        return torch.rand(k, generator=generator, dtype=torch.float64) * 2 - 1

    s = ranges.shift * crop_size
    return CameraMotion(
        tx=u(n) * s,
        ty=u(n) * s,
        zoom=torch.exp(u(n) * math.log(ranges.zoom)),
        rotation=u(n) * ranges.rotation,
    )


def make_camera_pairs(
    photos: torch.Tensor,
    photo_index: torch.Tensor,
    center: torch.Tensor,
    scale: torch.Tensor,
    motion: CameraMotion,
    crop_size: int,
    ranges: CameraRanges = CameraRanges(),
) -> CameraPairs:
    """Crop both views of each pair from ``photos`` (P, 3, H, W), uint8 or float in [0, 1] (no randomness)."""
    h, w = photos.shape[-2:]
    src = photos[photo_index.to(photos.device)]
    if src.dtype == torch.uint8:  # photos stay uint8 in memory; only the batch is converted
        src = src.float() / 255.0
    grid_a = view_grid(center, scale, None, crop_size, (h, w)).to(src.dtype).to(photos.device)
    grid_b = view_grid(center, scale, motion, crop_size, (h, w)).to(src.dtype).to(photos.device)
    a = F.grid_sample(src, grid_a, mode="bilinear", padding_mode="border", align_corners=True)
    b = F.grid_sample(src, grid_b, mode="bilinear", padding_mode="border", align_corners=True)
    return CameraPairs(a=a, b=b, motion=motion, labels=motion.labels(crop_size, ranges))


def sample_camera_pairs(
    photos: torch.Tensor,
    n: int,
    crop_size: int,
    generator: torch.Generator,
    ranges: CameraRanges = CameraRanges(),
    min_scale_fraction: float = 0.5,
) -> CameraPairs:
    """Random photo, scale and position per pair; the whole footprint stays inside the photo.

    ``scale`` (photo pixels per crop pixel) is drawn in [min_scale_fraction, 1]
    times the largest scale that fits, so crops vary in apparent size too.
    """
    if ranges.min_contrast > 0:
        return _textured_pairs(photos, n, crop_size, generator, ranges, min_scale_fraction)
    p, _, h, w = photos.shape
    radius = footprint_radius(crop_size, ranges)
    max_scale = (min(h, w) - 1) / 2.0 / radius
    idx = torch.randint(0, p, (n,), generator=generator)
    frac = min_scale_fraction + (1 - min_scale_fraction) * torch.rand(n, generator=generator, dtype=torch.float64)
    scale = frac * max_scale
    margin = scale * radius
    cx = margin + torch.rand(n, generator=generator, dtype=torch.float64) * ((w - 1) - 2 * margin)
    cy = margin + torch.rand(n, generator=generator, dtype=torch.float64) * ((h - 1) - 2 * margin)
    motion = _sample_camera_motion(n, crop_size, generator, ranges)
    return make_camera_pairs(photos, idx, torch.stack([cx, cy], 1), scale, motion, crop_size, ranges)


def _textured_pairs(photos, n, crop_size, generator, ranges, min_scale_fraction) -> CameraPairs:
    """Pairs drawn as :func:`sample_camera_pairs`, keeping those whose first view has contrast, in drawing order."""
    plain = CameraRanges(ranges.shift, ranges.zoom, ranges.rotation, ranges.bins, min_contrast=0.0)
    kept: list[CameraPairs] = []
    have = 0
    for _ in range(100):
        p = sample_camera_pairs(photos, 2 * n, crop_size, generator, plain, min_scale_fraction)
        keep = (p.a.flatten(1).std(1) >= ranges.min_contrast).nonzero().flatten()
        if len(keep):
            kept.append(_subset(p, keep))
            have += len(keep)
        if have >= n:
            break
    else:
        raise ValueError(f"fewer than {n} of the crops have a pixel sd >= {ranges.min_contrast}: the photos are flat")
    motion = CameraMotion(*(torch.cat([getattr(k.motion, f) for k in kept])[:n] for f in ("tx", "ty", "zoom", "rotation")))
    return CameraPairs(
        a=torch.cat([k.a for k in kept])[:n], b=torch.cat([k.b for k in kept])[:n], motion=motion,
        labels={name: torch.cat([k.labels[name] for k in kept])[:n] for name in kept[0].labels},
    )


def _subset(p: CameraPairs, index: torch.Tensor) -> CameraPairs:
    i = index.cpu()  # the motion and labels live on the CPU, the crops on the photos' device
    motion = CameraMotion(p.motion.tx[i], p.motion.ty[i], p.motion.zoom[i], p.motion.rotation[i])
    return CameraPairs(a=p.a[index], b=p.b[index], motion=motion, labels={k: v[i] for k, v in p.labels.items()})
