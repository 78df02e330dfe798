"""Gabor wavelet pyramid: the Kay et al. (2008) baseline feature space.

Images become luminance at a working resolution, then every channel is one
quadrature pair of Gabor wavelets (sine and cosine phase, same position,
frequency, orientation and Gaussian envelope). The pair's *contrast energy*
``E = sqrt(sin^2 + cos^2)`` is invariant to the phase of what it sees, as
complex cells are; a compressive nonlinearity follows. Kay et al. (2008) used
six spatial frequencies (1-32 cycles per field of view, octave steps), eight
orientations (0-157.5 deg) and a square grid of positions at each frequency;
their 10,921 wavelets are 1 + 8 * (1 + 4 + 16 + 64 + 256 + 1024), i.e. an
f x f grid at f cycles per field of view plus one DC channel: the ``kay2008``
preset, with ``log(1 + sqrt(sin^2 + cos^2))``. The grid rule, the DC channel,
the envelope (s.d. = 0.6 / f field of view, at most 0.3, pymoten's) and the
nonlinearity are our reconstruction from memory of the paper's supplement,
which could not be checked offline.

Conventions are pymoten's (gallantlab/pymoten, ``mk_3d_gabor``), so that
:meth:`GaborPyramid.from_pymoten` reproduces its static Gabor pyramid
(``StimulusStaticGaborPyramid``) channel for channel:

* pixel ``(i, j)`` sits at ``y = i / (H - 1)``, ``x = j * aspect / (W - 1)``:
  the field of view is 1 high and ``aspect = W / H`` wide; frequencies are in
  cycles per field-of-view height; envelopes are s.d. in the same unit.
* a channel's phase is ``2 pi f (-cos(theta) dx + sin(theta) dy)``: its wave
  vector points along ``theta`` counter-clockwise from +x with y up (0 deg:
  vertical bars). Energy does not depend on a phase offset, so there is none.
* pixels where ``|sin| + |cos| <= mask_threshold`` (0.001) are left out.
* luminance is CIE L* (0-100) of the RGB image after resizing it to the
  working resolution with PIL's Lanczos filter, as ``moten.io.imagearray2luminance``
  does (:mod:`features.luminance`).

The projection is a dense matmul against a (pixels x 2 channels) bank where a
channel covers much of the image, and elsewhere a gather of each position's
window followed by one batched matmul per frequency: all orientations at a
position share the window, and small, high-frequency wavelets (most of the
channels) touch a few hundred of the 16,384 pixels of a 128 x 128 image.

Over 400 lines: one pyramid, its filter bank and the dense and patch paths that must give the same energies.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, replace
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from encoding.base.errors import InputError
from features.luminance import uint8_images_to_lightness

NONLINEARITIES = ("log1p", "log", "sqrt", "none")
GRIDS = ("envelope", "frequency")
METHODS = ("auto", "dense", "patches")


@dataclass(frozen=True)
class GaborChannels:
    """One row per channel (a quadrature pair), in output order.

    Attributes
    ----------
    centerh, centerv : np.ndarray, (F,)
        Position in field-of-view units (x in [0, aspect], y in [0, 1], from the top left).
    orientation : np.ndarray, (F,)
        Degrees; pymoten's ``direction``.
    spatial_freq : np.ndarray, (F,)
        Cycles per field of view; 0 is a DC (Gaussian blob) channel.
    spatial_env : np.ndarray, (F,)
        Gaussian envelope s.d., field-of-view units.
    """

    centerh: np.ndarray
    centerv: np.ndarray
    orientation: np.ndarray
    spatial_freq: np.ndarray
    spatial_env: np.ndarray

    def __len__(self) -> int:
        return len(self.spatial_freq)


def _envelope(freq: float, sf_gauss_ratio: float, max_spatial_env: float) -> float:
    return min(math.inf if freq == 0 else sf_gauss_ratio / freq, max_spatial_env)


def _as_channels(rows: list) -> GaborChannels:
    table = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    return GaborChannels(*(table[:, k].copy() for k in range(5)))


def envelope_grid_channels(aspect_ratio: float, spatial_frequencies: Sequence[float],
                           orientations: Sequence[float], sf_gauss_ratio: float = 0.6,
                           max_spatial_env: float = 0.3, filter_spacing: float = 3.5,
                           include_edges: bool = False) -> GaborChannels:
    """pymoten's static tiling (``mk_moten_pyramid_params`` with ``temporal_frequencies=[0]``).

    Positions are spaced by ``filter_spacing`` envelope s.d., an odd number
    centred on the image; orientations >= 180 deg are dropped (a static Gabor
    at theta + 180 is the one at theta); a frequency of 0 adds, at every
    position of every frequency, a DC channel after the 0-deg one. The order is
    pymoten's, so channel i is its filter i.
    """
    freqs = [f for f in spatial_frequencies if f != 0]
    local_dc = len(freqs) < len(spatial_frequencies)
    rows = []
    for freq, theta in itertools.product(freqs, orientations):
        env = _envelope(freq, sf_gauss_ratio, max_spatial_env)
        step = env * filter_spacing
        n_v = max(np.floor(((1.0 - step) / step) / 2.0), 0) + int(include_edges)
        n_h = max(np.floor(((aspect_ratio - step) / step) / 2.0), 0) + int(include_edges)
        ycenters = step * np.arange(-n_v, n_v + 1) + 0.5
        xcenters = step * np.arange(-n_h, n_h + 1) + aspect_ratio / 2.0
        for cx, cy in itertools.product(xcenters, ycenters):
            if theta >= 180:
                continue
            rows.append([cx, cy, theta, freq, env])
            if theta == 0 and local_dc:
                rows.append([cx, cy, theta, 0.0, env])
    return _as_channels(rows)


def frequency_grid_channels(aspect_ratio: float, spatial_frequencies: Sequence[float],
                            orientations: Sequence[float], sf_gauss_ratio: float = 0.6,
                            max_spatial_env: float = 0.3) -> GaborChannels:
    """Kay et al. (2008) tiling: an f x f grid at f cycles per field of view.

    The grid cells are one wavelength wide (``round(f * aspect)`` across), a
    wavelet at each cell centre; a frequency of 0 is a single DC channel at the
    centre (the 1 x 1 grid), with the largest envelope.
    """
    rows = []
    for freq in spatial_frequencies:
        env = _envelope(freq, sf_gauss_ratio, max_spatial_env)
        n_v, n_h = max(round(freq), 1), max(round(freq * aspect_ratio), 1)
        ycenters = (np.arange(n_v) + 0.5) / n_v
        xcenters = (np.arange(n_h) + 0.5) * aspect_ratio / n_h
        for theta in (orientations[:1] if freq == 0 else orientations):
            for cx, cy in itertools.product(xcenters, ycenters):
                rows.append([cx, cy, 0.0 if freq == 0 else theta, freq, env])
    return _as_channels(rows)


@dataclass(frozen=True)
class GaborPyramidParams:
    """Everything that defines a pyramid apart from its working resolution.

    Attributes
    ----------
    spatial_frequencies : tuple of float
        Cycles per field of view; 0 adds DC channels (see the grids).
    orientations : tuple of float
        Degrees.
    grid : {"envelope", "frequency"}
        :func:`envelope_grid_channels` (pymoten) or :func:`frequency_grid_channels` (Kay 2008).
    sf_gauss_ratio, max_spatial_env : float
        Envelope s.d. = ``min(sf_gauss_ratio / f, max_spatial_env)``.
    filter_spacing : float
        Envelope grid only: position spacing in envelope s.d.
    include_edges : bool
        Envelope grid only: one more ring of positions, partly outside the image.
    nonlinearity : {"log1p", "log", "sqrt", "none"}
        On energy E: ``log(1 + E)`` (Kay 2008), ``log(E + 1e-5)`` (pymoten's default), ``sqrt(E)``, E.
    mask_threshold : float
        Kernel pixels with ``|sin| + |cos|`` at or below it are dropped (pymoten: 0.001).
    """

    spatial_frequencies: tuple
    orientations: tuple
    grid: str = "envelope"
    sf_gauss_ratio: float = 0.6
    max_spatial_env: float = 0.3
    filter_spacing: float = 3.5
    include_edges: bool = False
    nonlinearity: str = "log1p"
    mask_threshold: float = 0.001

    def __post_init__(self):
        if self.grid not in GRIDS:
            raise InputError(f"grid must be one of {GRIDS}, got {self.grid!r}")
        if self.nonlinearity not in NONLINEARITIES:
            raise InputError(f"nonlinearity must be one of {NONLINEARITIES}, got {self.nonlinearity!r}")
        if any(f < 0 for f in self.spatial_frequencies) or not self.orientations:
            raise InputError("spatial frequencies must be >= 0 and orientations non-empty")

    def channels(self, aspect_ratio: float = 1.0) -> GaborChannels:
        """The channel table for a field of view ``aspect_ratio`` wide and 1 high."""
        if self.grid == "frequency":
            return frequency_grid_channels(aspect_ratio, self.spatial_frequencies, self.orientations,
                                           self.sf_gauss_ratio, self.max_spatial_env)
        return envelope_grid_channels(aspect_ratio, self.spatial_frequencies, self.orientations,
                                      self.sf_gauss_ratio, self.max_spatial_env,
                                      self.filter_spacing, self.include_edges)


#: name -> (parameters, default working resolution (H, W)).
PRESETS = {
    "kay2008": (GaborPyramidParams(spatial_frequencies=(0, 1, 2, 4, 8, 16, 32),
                                   orientations=tuple(22.5 * k for k in range(8)),
                                   grid="frequency", nonlinearity="log1p"), (128, 128)),
    # pymoten's static defaults (300 channels): fast tests and the synthetic study.
    "small": (GaborPyramidParams(spatial_frequencies=(0, 2, 4, 8, 16), orientations=(0, 45, 90, 135),
                                 grid="envelope", nonlinearity="log1p"), (64, 64)),
}


def apply_nonlinearity(energy: torch.Tensor, name: str) -> torch.Tensor:
    if name == "log1p":
        return torch.log1p(energy)
    if name == "log":
        return torch.log(energy + 1e-5)
    if name == "sqrt":
        return torch.sqrt(energy)
    return energy


@dataclass
class _DenseLevel:
    kernels: torch.Tensor  # (2F, H*W): sine rows, then cosine rows
    sums: torch.Tensor  # (2F,): each kernel's response to a uniform image of 1
    channel_ids: torch.Tensor  # (F,)


@dataclass
class _PatchLevel:
    index: torch.Tensor  # (P, n): each position's window in the flattened image; outside it, H * W (a row of zeros)
    kernels: torch.Tensor  # (P, 2K, n): sine rows, then cosine rows
    sums: torch.Tensor  # (P, 2K, 1): responses to a uniform image of 1 (pixels inside it only)
    channel_ids: torch.Tensor  # (P, K); -1 marks an empty slot (zero kernel)


def _accumulator(dtype: torch.dtype) -> torch.dtype:
    """Where sums are added up: float64 for float64 projections, else float32."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def _quadrature_pairs(x, y, cx, cy, theta, freq, env, mask_threshold, precise=True):
    """Gabor quadrature pairs ``cos + i sin``, channel parameters broadcast against pixel rows x and columns y.

    A Gabor is separable, ``exp(-(dx^2 + dy^2) / 2 s^2 + i (kx dx + ky dy))``
    being a row factor times a column factor, so the transcendental functions
    are evaluated once per row and column rather than once per pixel. Pixels
    where ``|sin| + |cos| <= mask_threshold`` are set to 0.
    """
    rad = theta / 180.0 * np.pi
    kx, ky = -2 * np.pi * freq * np.cos(rad), 2 * np.pi * freq * np.sin(rad)
    dx, dy = x - cx, y - cy
    dtype = np.complex128 if precise else np.complex64
    pair = (np.exp(-dx**2 / (2 * env**2) + 1j * kx * dx).astype(dtype)
            * np.exp(-dy**2 / (2 * env**2) + 1j * ky * dy).astype(dtype))
    pair[(np.abs(pair.real) + np.abs(pair.imag)) <= mask_threshold] = 0
    return pair


def _window_halves(env: float, spacing: tuple, mask_threshold: float) -> tuple:
    """Half-sizes (rows, cols) of a window holding every pixel the mask can keep."""
    if mask_threshold <= 0:
        return math.inf, math.inf
    # |sin| + |cos| <= sqrt(2) * envelope, so nothing beyond this radius survives the mask.
    radius = env * math.sqrt(2 * math.log(max(math.sqrt(2) / mask_threshold, 1.0)))
    return tuple(math.ceil(radius / step + 0.5) for step in spacing)


def _build_bank(channels: GaborChannels, image_size: tuple, mask_threshold: float, method: str,
                dtype: torch.dtype, device: torch.device):
    """Split channels into levels (one per envelope size) and build each level's kernels."""
    height, width = image_size
    dv, dh = 1.0 / (height - 1), (width / height) / (width - 1)
    y, x = np.arange(height) * dv, np.arange(width) * dh
    precise = dtype == torch.float64
    table = lambda name, ids, shape: getattr(channels, name)[ids].reshape(shape)  # noqa: E731
    dense, patch_specs = [], []
    for env in dict.fromkeys(channels.spatial_env.tolist()):
        ids = np.flatnonzero(channels.spatial_env == env)
        hv, hh = _window_halves(env, (dv, dh), mask_threshold)
        small = (2 * hv + 1) * (2 * hh + 1) * 4 <= height * width
        if method == "patches" and math.isinf(hv):
            raise InputError("method='patches' needs mask_threshold > 0 (finite windows)")
        if method == "dense" or (method == "auto" and not small):
            c = [table(k, ids, (-1, 1, 1)) for k in ("centerh", "centerv", "orientation", "spatial_freq")]
            pair = _quadrature_pairs(x[None, None, :], y[None, :, None], *c, env, mask_threshold, precise)
            dense.append((ids, pair.reshape(len(ids), -1)))
        else:
            patch_specs.append((env, ids, hv, hh))
    if dense:  # one matmul for all dense levels
        ids = np.concatenate([part[0] for part in dense])
        pairs = np.concatenate([part[1] for part in dense])
        bank = np.concatenate([pairs.imag, pairs.real])  # (2F, pixels): sines, then cosines
        dense = [_DenseLevel(torch.as_tensor(bank, dtype=dtype, device=device),
                             torch.as_tensor(bank.sum(1), dtype=_accumulator(dtype), device=device),
                             torch.as_tensor(ids, device=device))]
    patches = []
    for env, ids, hv, hh in patch_specs:
        centers = np.stack([channels.centerh[ids], channels.centerv[ids]], axis=1)
        positions, slot_of = np.unique(centers, axis=0, return_inverse=True)
        slot_of = slot_of.ravel()
        counts = np.bincount(slot_of)
        order = np.argsort(slot_of, kind="stable")
        rank = np.arange(len(ids)) - np.repeat(np.cumsum(counts) - counts, counts)
        channel_ids = np.full((len(positions), counts.max()), -1)
        channel_ids[slot_of[order], rank] = ids[order]
        r0 = np.rint(positions[:, 1] / dv).astype(int)[:, None, None] + np.arange(-hv, hv + 1)[None, :, None]
        c0 = np.rint(positions[:, 0] / dh).astype(int)[:, None, None] + np.arange(-hh, hh + 1)[None, None, :]
        inside = (r0 >= 0) & (r0 < height) & (c0 >= 0) & (c0 < width)
        # a window's pixels outside the image read row ``height * width`` of the projection's input: zeros
        index = np.where(inside, r0 * width + c0, height * width).reshape(len(positions), -1)
        safe = np.maximum(channel_ids, 0)  # empty slots compute a kernel that is never read
        c = [table(k, safe, safe.shape + (1, 1)) for k in ("centerh", "centerv", "orientation", "spatial_freq")]
        pair = _quadrature_pairs((c0 * dh)[:, None], (r0 * dv)[:, None], *c, env, mask_threshold, precise)
        pair = pair.reshape(*channel_ids.shape, -1)
        kernels = np.concatenate([pair.imag, pair.real], axis=1)  # (P, 2K, n): sines, then cosines
        inside = inside.reshape(len(positions), 1, -1)
        patches.append(_PatchLevel(torch.as_tensor(index, device=device),
                                   torch.as_tensor(kernels, dtype=dtype, device=device),
                                   torch.as_tensor((kernels * inside).sum(2, keepdims=True),
                                                   dtype=_accumulator(dtype), device=device),
                                   torch.as_tensor(channel_ids, device=device)))
    return dense, patches


class GaborPyramid:
    """A Gabor wavelet pyramid at a fixed working resolution, ready to project images.

    Parameters
    ----------
    params : GaborPyramidParams
    image_size : int or (int, int)
        Working resolution (H, W); images are resized to it (never cropped).
    preset : str, optional
        Name recorded in :meth:`config`.
    method : {"auto", "dense", "patches"}
        Projection per envelope level: dense matmul, window gather + batched
        matmul, or (auto) patches where a window is under a quarter of the image.
    dtype : torch.dtype
        Compute dtype of the projection. float32 by default; bfloat16 agrees
        with it to per-channel r >= 0.995 on natural photos with ``log1p``
        (measured, bench/bench_gabor.py), but not with pymoten's
        ``log(E + 1e-5)``, which magnifies errors at E ~ 0 (r down to 0.90);
        float64 for checks that must not see rounding.
    device : str or torch.device
    batch_size : int
        Images per chunk.

    Attributes
    ----------
    n_channels : int
    channels : GaborChannels
    """

    def __init__(self, params: GaborPyramidParams, image_size=(128, 128), *, preset: str | None = None,
                 method: str = "auto", dtype: torch.dtype = torch.float32, device="cpu", batch_size: int = 64):
        if method not in METHODS:
            raise InputError(f"method must be one of {METHODS}, got {method!r}")
        size = (image_size, image_size) if isinstance(image_size, int) else tuple(int(s) for s in image_size)
        if len(size) != 2 or min(size) < 8:
            raise InputError(f"image_size must be an int or (H, W) of at least 8 pixels, got {image_size!r}")
        self.params, self.image_size, self.preset = params, size, preset
        self.method, self.dtype, self.device, self.batch_size = method, dtype, torch.device(device), int(batch_size)
        self.channels = params.channels(aspect_ratio=size[1] / size[0])
        self.n_channels = len(self.channels)
        self._dense, self._patches = _build_bank(self.channels, size, params.mask_threshold, method, dtype, self.device)

    @classmethod
    def from_preset(cls, name: str = "kay2008", image_size=None, device="cpu", **kwargs) -> "GaborPyramid":
        """A named pyramid (``kay2008``: 10,921 channels at 128 px; ``small``: 300 at 64 px)."""
        if name not in PRESETS:
            raise InputError(f"unknown Gabor preset {name!r}; known: {sorted(PRESETS)}")
        params, default_size = PRESETS[name]
        return cls(params, image_size or default_size, preset=name, device=device, **kwargs)

    @classmethod
    def from_pymoten(cls, image_size=(96, 96), spatial_frequencies=(0, 2, 4, 8, 16),
                     spatial_orientations=(0, 45, 90, 135), sf_gauss_ratio=0.6, max_spatial_env=0.3,
                     filter_spacing=3.5, include_edges=False, nonlinearity="log", device="cpu",
                     **kwargs) -> "GaborPyramid":
        """The pyramid of ``moten.pyramids.StimulusStaticGaborPyramid`` with these arguments.

        Channel i is pymoten's filter i and, with ``nonlinearity="log"``, the
        output is what its ``project()`` returns for ``imagearray2luminance``
        of the same images at ``image_size``.
        """
        params = GaborPyramidParams(tuple(spatial_frequencies), tuple(spatial_orientations), "envelope",
                                    sf_gauss_ratio, max_spatial_env, filter_spacing, include_edges, nonlinearity)
        return cls(params, image_size, preset="pymoten_static", device=device, **kwargs)

    @classmethod
    def from_config(cls, config: dict, device="cpu", **kwargs) -> "GaborPyramid":
        """Rebuild the pyramid that wrote ``config`` (the output of :meth:`config`)."""
        fields = GaborPyramidParams.__dataclass_fields__
        params = GaborPyramidParams(**{k: tuple(v) if isinstance(v, list) else v
                                       for k, v in config.items() if k in fields})
        options = dict(method=config.get("method", "auto"),
                       dtype=getattr(torch, config.get("dtype", "float32")))
        options.update(kwargs)
        return cls(params, tuple(config["image_size"]), preset=config.get("preset"), device=device, **options)

    def with_params(self, **changes) -> "GaborPyramid":
        """A copy with some parameters changed (e.g. ``nonlinearity="sqrt"``)."""
        return GaborPyramid(replace(self.params, **changes), self.image_size, preset=self.preset,
                            method=self.method, dtype=self.dtype, device=self.device, batch_size=self.batch_size)

    def config(self) -> dict:
        """JSON-able description, enough for :meth:`from_config` to rebuild the pyramid."""
        params = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.params).items()}
        return {"feature_space": "gabor", "model": "gabor_wavelet_pyramid", "preset": self.preset,
                "image_size": list(self.image_size), "n_channels": self.n_channels, **params,
                "luminance": "CIE L* (0-100) after PIL-Lanczos resize of RGB",
                "energy": "sqrt(sin^2 + cos^2)", "method": self.method,
                "dtype": str(self.dtype).replace("torch.", "")}

    def luminance(self, images) -> torch.Tensor:
        """uint8 images (B, H, W, 3) or (B, H, W) -> float32 CIE L* (B, h, w) at the working size."""
        return uint8_images_to_lightness(images, self.image_size, self.device)

    def energies(self, luminance: torch.Tensor) -> torch.Tensor:
        """Contrast energy ``sqrt(sin^2 + cos^2)`` (B, n_channels), float32, before the nonlinearity."""
        lum = torch.as_tensor(luminance, device=self.device)
        if lum.ndim != 3 or tuple(lum.shape[1:]) != self.image_size:
            raise InputError(f"luminance must be (B, {self.image_size[0]}, {self.image_size[1]}), "
                             f"got {tuple(lum.shape)}")
        # In bf16, project the image minus its mean and add the mean's response in float32: the
        # mean (~50 L*) dwarfs the contrast a channel sees, and its rounding would be noise. Not in
        # float32: there a black region must stay exactly 0, as log(E + 1e-5) magnifies any error.
        mean = lum.to(_accumulator(self.dtype)).mean(dim=(1, 2))
        if self.dtype in (torch.float32, torch.float64):
            mean = torch.zeros_like(mean)
        centred = (lum - mean[:, None, None]).to(self.dtype)
        out = torch.zeros(lum.shape[0], self.n_channels, dtype=torch.float32, device=self.device)
        flat = centred.reshape(lum.shape[0], -1)
        for level in self._dense:
            sc = (flat @ level.kernels.T).to(mean.dtype) + mean[:, None] * level.sums
            half = sc.shape[1] // 2
            out[:, level.channel_ids] = torch.sqrt(sc[:, :half] ** 2 + sc[:, half:] ** 2).float()
        if self._patches:
            # (pixels + 1, B): gathers rows; the last row, zeros, is what windows see outside the image
            columns = torch.cat([flat.T, flat.new_zeros(1, lum.shape[0])])
            for level in self._patches:
                windows = columns.index_select(0, level.index.reshape(-1)).view(*level.index.shape, -1)
                sc = torch.bmm(level.kernels, windows).to(mean.dtype) + level.sums * mean  # (P, 2K, B)
                half = sc.shape[1] // 2
                energy = torch.sqrt(sc[:, :half] ** 2 + sc[:, half:] ** 2)
                used = level.channel_ids >= 0
                out[:, level.channel_ids[used]] = energy[used].T.float()
        return out

    def __call__(self, images, progress: bool = True) -> torch.Tensor:
        """uint8 images (B, H, W, 3) numpy or torch -> features (B, n_channels), float32 on the CPU."""
        n = len(images)
        out = torch.empty(n, self.n_channels, dtype=torch.float32)
        with torch.no_grad(), tqdm(total=n, unit="img", desc="gabor", disable=not progress or n <= self.batch_size) as bar:
            for start in range(0, n, self.batch_size):
                lum = self.luminance(images[start:start + self.batch_size])
                features = apply_nonlinearity(self.energies(lum), self.params.nonlinearity)
                out[start:start + len(lum)] = features.cpu()
                bar.update(len(lum))
        return out

    def __repr__(self) -> str:
        return (f"GaborPyramid(preset={self.preset!r}, n_channels={self.n_channels}, "
                f"image_size={self.image_size}, method={self.method!r}, dtype={self.dtype})")
