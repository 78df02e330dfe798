"""Digit pairs with a known relative transformation, generated on the fly.

The seed's MNIST experiment: the second image of a pair is the first one
translated by an integer (tx, ty) in [-3, 3] pixels along X and Y (7 classes
each) and rotated by an angle in [-30, 30) degrees, classified into 20 bins of
3 degrees. Slowness (SFA) pairs are drawn from the same transformations and
called *temporally close* when |tx|, |ty| <= 1 and |rotation| <= 3 degrees.

Conventions (pixel coordinates, x to the right, y down): +tx moves the digit
right, +ty moves it down, +rotation turns it counter-clockwise as displayed
(the direction of ``scipy.ndimage.rotate``), about the image centre.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

MAX_SHIFT = 3
MAX_ROTATION = 30.0
ROTATION_BIN = 3.0
N_ROTATION_BINS = int(round(2 * MAX_ROTATION / ROTATION_BIN))  # 20
CLOSE_SHIFT = 1
CLOSE_ROTATION = 3.0


@dataclass
class DigitMotion:
    """Relative transformation of each pair: integer pixel shifts, rotation in degrees."""

    tx: torch.Tensor  # (N,) long
    ty: torch.Tensor  # (N,) long
    rotation: torch.Tensor  # (N,) float, degrees

    def labels(self) -> dict[str, torch.Tensor]:
        """Class of each dimension: ``tx + 3``, ``ty + 3`` (0..6), the 3-degree rotation bin (0..19)."""
        return {
            "tx": translation_class(self.tx),
            "ty": translation_class(self.ty),
            "rotation": rotation_bin(self.rotation),
        }


@dataclass
class DigitPairs:
    """``b`` is ``a`` moved by ``motion``; images are float in [0, 1], (N, 1, H, W)."""

    a: torch.Tensor
    b: torch.Tensor
    motion: DigitMotion
    labels: dict[str, torch.Tensor]
    close: torch.Tensor  # (N,) bool: temporally close in the slowness sense


def translation_class(t: torch.Tensor, max_shift: int = MAX_SHIFT) -> torch.Tensor:
    """Integer shift in [-max_shift, max_shift] -> class 0..2*max_shift."""
    t = torch.as_tensor(t)
    if t.numel() and (t.abs().max() > max_shift):
        raise ValueError(f"translation outside [-{max_shift}, {max_shift}]")
    return (t.long() + max_shift)


def rotation_bin(rotation: torch.Tensor, max_rotation: float = MAX_ROTATION, width: float = ROTATION_BIN) -> torch.Tensor:
    """Angle in [-max_rotation, max_rotation] degrees -> bin ``floor((angle + max) / width)``.

    The upper edge (+max_rotation exactly) falls into the last bin.
    """
    rotation = torch.as_tensor(rotation, dtype=torch.float64)
    n_bins = int(round(2 * max_rotation / width))
    bins = torch.floor((rotation + max_rotation) / width).long()
    if rotation.numel() and ((rotation < -max_rotation).any() or (rotation > max_rotation).any()):
        raise ValueError(f"rotation outside [-{max_rotation}, {max_rotation}] degrees")
    return bins.clamp(0, n_bins - 1)


def is_close(motion: DigitMotion, max_shift: int = CLOSE_SHIFT, max_rotation: float = CLOSE_ROTATION) -> torch.Tensor:
    """The seed's slowness criterion: |tx|, |ty| <= 1 pixel and |rotation| <= 3 degrees."""
    return (motion.tx.abs() <= max_shift) & (motion.ty.abs() <= max_shift) & (motion.rotation.abs() <= max_rotation)


def warp(images: torch.Tensor, tx: torch.Tensor, ty: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """Rotate (about the centre) then translate each image; bilinear, zero outside.

    ``images`` is (N, C, H, W) float; ``tx``, ``ty`` in pixels, ``rotation`` in
    degrees, each (N,). An integer shift without rotation moves whole pixels (no blur, up to rounding).
    """
    n, _, h, w = images.shape
    dtype, device = images.dtype, images.device
    theta = torch.as_tensor(rotation, dtype=torch.float64, device=device) * (math.pi / 180.0)
    cos, sin = torch.cos(theta), torch.sin(theta)
    # Output pixel q samples input p = R(-theta) (q - c - t) + c. With y pointing
    # down, a counter-clockwise turn as displayed is R(theta) = [[cos, sin], [-sin, cos]],
    # so R(-theta) = [[cos, -sin], [sin, cos]]. align_corners=True maps pixel
    # centres 0 and W-1 to -1 and +1, which samples integer shifts at pixel centres (no blur).
    sx, sy = (w - 1) / 2.0, (h - 1) / 2.0
    txn = torch.as_tensor(tx, dtype=torch.float64, device=device) / sx
    tyn = torch.as_tensor(ty, dtype=torch.float64, device=device) / sy
    # Normalised coordinates scale x and y differently when H != W; do it in pixels.
    a11, a12 = cos, -sin * (sy / sx)
    a21, a22 = sin * (sx / sy), cos
    b1 = -(a11 * txn + a12 * tyn)
    b2 = -(a21 * txn + a22 * tyn)
    mat = torch.stack([torch.stack([a11, a12, b1], -1), torch.stack([a21, a22, b2], -1)], 1)
    grid = F.affine_grid(mat.to(dtype), list(images.shape), align_corners=True)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def make_digit_pairs(images: torch.Tensor, motion: DigitMotion) -> DigitPairs:
    """Pair each image with itself moved by ``motion`` (no randomness)."""
    if images.dim() == 3:
        images = images.unsqueeze(1)
    b = warp(images, motion.tx, motion.ty, motion.rotation)
    return DigitPairs(a=images, b=b, motion=motion, labels=motion.labels(), close=is_close(motion))


def _sample_motion(n: int, generator: torch.Generator, close: bool = False) -> DigitMotion:
    """Uniform shifts in [-3, 3] and rotations in [-30, 30) degrees (``close``: within the slowness limits)."""
    s = CLOSE_SHIFT if close else MAX_SHIFT
    r = CLOSE_ROTATION if close else MAX_ROTATION
    tx = torch.randint(-s, s + 1, (n,), generator=generator)
    ty = torch.randint(-s, s + 1, (n,), generator=generator)
    rotation = (torch.rand(n, generator=generator, dtype=torch.float64) * 2 - 1) * r
    return DigitMotion(tx=tx, ty=ty, rotation=rotation)


def sample_digit_pairs(
    images: torch.Tensor,
    n: int,
    generator: torch.Generator,
    close_fraction: float | None = None,
) -> DigitPairs:
    """Draw ``n`` random digits from ``images`` (N, 1, H, W) in [0, 1] and move each randomly.

    ``close_fraction=None`` draws every motion from the full range (egomotion
    training). For slowness training, a ``close_fraction`` of the pairs is drawn
    within the slowness limits and the rest from the full range: uniform draws
    alone would make only ~2% of pairs close. ``close`` is always computed from
    the motion itself, so a far draw that happens to be small counts as close.
    """
    idx = torch.randint(0, images.shape[0], (n,), generator=generator)
    motion = _sample_motion(n, generator)
    if close_fraction:
        n_close = int(round(n * close_fraction))
        near = _sample_motion(n_close, generator, close=True)
        motion = DigitMotion(
            tx=torch.cat([near.tx, motion.tx[n_close:]]),
            ty=torch.cat([near.ty, motion.ty[n_close:]]),
            rotation=torch.cat([near.rotation, motion.rotation[n_close:]]),
        )
    return make_digit_pairs(images[idx.to(images.device)], motion)
