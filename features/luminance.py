"""uint8 RGB images -> CIE L* luminance at a working resolution, as pymoten (and PIL) compute it.

``moten.io.imagearray2luminance`` resizes each uint8 RGB image with PIL's
Lanczos filter, then takes the L* of CIE L*a*b*. :func:`uint8_images_to_lightness`
does the same, bit for bit in the resize: on a CPU with PIL itself (faster
there than any float64 matmul), elsewhere with :func:`resize_like_pil`,
PIL's fixed-point arithmetic as exact float64 matmuls.
"""
from __future__ import annotations

import numpy as np
import torch

from encoding.base.errors import InputError

#: Relative luminance Y of linear sRGB (the row of pymoten's, and skimage's, RGB -> XYZ matrix).
SRGB_TO_Y = (0.212671, 0.715160, 0.072169)


def uint8_images_to_lightness(images, size: tuple, device="cpu") -> torch.Tensor:
    """uint8 images (B, H, W, 3) or (B, H, W), numpy or torch -> float32 L* (B, h, w) on ``device``.

    Raises
    ------
    InputError
        For anything but uint8 RGB or grey images.
    """
    # np.array copies: memory-mapped stimuli are read-only, which torch warns about.
    x = torch.as_tensor(np.array(images) if not torch.is_tensor(images) else images)
    if x.dtype != torch.uint8 or x.ndim not in (3, 4) or (x.ndim == 4 and x.shape[-1] != 3):
        raise InputError(f"need uint8 images (B, H, W, 3) or (B, H, W); "
                         f"got {x.dtype} {tuple(x.shape)}")
    device = torch.device(device)
    if device.type == "cpu":  # PIL, and numpy's table lookups, are faster here than torch
        return torch.as_tensor(_lightness_numpy(_resize_with_pil(x.cpu().numpy(), size)))
    x = x.to(device)
    return uint8_lightness(resize_like_pil(x[:, None] if x.ndim == 3 else x.permute(0, 3, 1, 2), size))


def _lanczos_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) resampling weights of PIL's Lanczos (a = 3) resize along one axis.

    The same support (widened by the reduction factor), pixel-centre alignment
    and per-row normalisation as Pillow's ``Resample.c``; :func:`resize_like_pil`
    adds its fixed-point rounding.
    """
    scale = n_in / n_out
    filterscale = max(scale, 1.0)
    support = 3.0 * filterscale
    weights = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = (i + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        t = (np.arange(lo, hi) - center + 0.5) / filterscale
        w = np.where(np.abs(t) < 3.0, np.sinc(t) * np.sinc(t / 3.0), 0.0)
        weights[i, lo:hi] = w / w.sum()
    return weights


def resize_like_pil(images: torch.Tensor, size: tuple) -> torch.Tensor:
    """PIL's Lanczos resize of uint8 images, bit for bit, batched in torch (for GPUs).

    Parameters
    ----------
    images : torch.Tensor, (B, C, H, W)
        uint8 values, any dtype.
    size : (int, int)
        Output (h, w).

    Returns
    -------
    torch.Tensor, (B, C, h, w), float64 holding integers 0-255.

    Notes
    -----
    Pillow resamples 8-bit images in fixed point: weights scaled by 2**22 and
    rounded, sums rounded back to uint8 after the horizontal and again after
    the vertical pass. Integer-valued float64 makes every sum exact, so the
    result does not depend on batch size or summation order. On a CPU, PIL
    itself is faster (these passes are memory-bound in float64).
    """
    x = images.to(torch.float64)
    one = float(1 << 22)
    for axis, n_out in ((3, size[1]), (2, size[0])):
        if x.shape[axis] != n_out:
            weights = _lanczos_matrix(x.shape[axis], n_out) * one
            fixed = torch.as_tensor(np.trunc(weights + np.where(weights < 0, -0.5, 0.5)), device=x.device)
            x = x @ fixed.T if axis == 3 else fixed @ x
            x = torch.floor_((x + one / 2) / one).clamp_(0, 255)
    return x


def _resize_with_pil(images: np.ndarray, size: tuple) -> np.ndarray:
    """uint8 (B, H, W[, 3]) -> uint8 (B, h, w[, 3]) with ``PIL.Image.resize(..., LANCZOS)``."""
    from PIL import Image

    if images.shape[1:3] == tuple(size):
        return images
    return np.stack([np.asarray(Image.fromarray(np.ascontiguousarray(im)).resize(size[::-1], Image.LANCZOS))
                     for im in images])


def _srgb_to_linear(v: torch.Tensor) -> torch.Tensor:
    return torch.where(v < 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _lightness_of_linear(lum: torch.Tensor) -> torch.Tensor:
    f = torch.where(lum < 0.008856, lum * 7.787 + 4.0 / 29.0, lum.clamp(min=0) ** (1.0 / 3.0))
    return 116.0 * f - 16.0


def cie_lightness(rgb: torch.Tensor) -> torch.Tensor:
    """CIE L* (0-100) of sRGB values in [0, 1], channels last (pymoten's ``rgb2lab``)."""
    weights = torch.tensor(SRGB_TO_Y, dtype=rgb.dtype, device=rgb.device)
    return _lightness_of_linear(_srgb_to_linear(rgb) @ weights)


def uint8_lightness(images: torch.Tensor) -> torch.Tensor:
    """CIE L* of uint8-valued (B, C, H, W) images, C = 3 (RGB) or 1 (grey), as float32 (B, H, W).

    Same as :func:`cie_lightness` (to ~1e-5), but each channel's contribution
    to Y is a 256-entry table (the values are integers) and the cube root is
    taken once per pixel, in float32.
    """
    weights = torch.tensor(SRGB_TO_Y, dtype=torch.float64, device=images.device)
    linear = _srgb_to_linear(torch.arange(256, dtype=torch.float64, device=images.device) / 255.0)
    if images.shape[1] == 1:
        weights = weights.sum(0, keepdim=True)
    tables = (weights[:, None] * linear[None, :]).float()  # (C, 256)
    index = images.int()
    lum = tables[0][index[:, 0]]
    for c in range(1, images.shape[1]):
        lum += tables[c][index[:, c]]
    return _lightness_of_linear(lum)


def _lightness_numpy(images: np.ndarray) -> np.ndarray:
    """:func:`uint8_lightness` of uint8 (B, H, W, 3) or (B, H, W) numpy images."""
    linear = _srgb_to_linear(torch.arange(256, dtype=torch.float64) / 255.0).numpy()
    weights = np.asarray(SRGB_TO_Y)
    if images.ndim == 3:
        lum = (linear * weights.sum()).astype(np.float32)[images]
    else:
        tables = (weights[:, None] * linear[None, :]).astype(np.float32)
        lum = tables[0][images[..., 0]] + tables[1][images[..., 1]] + tables[2][images[..., 2]]
    f = np.where(lum < 0.008856, lum * np.float32(7.787) + np.float32(4.0 / 29.0), np.cbrt(np.maximum(lum, 0)))
    return (116.0 * f - 16.0).astype(np.float32)
