"""Natural images for the egomotion network: the embedded stimuli (:mod:`features.stimuli`).

They come with 19 category labels, used for the Table 2.2 analogue.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features.stimuli import generate_stimuli


@dataclass
class NaturalImages:
    """uint8 (N, H, W, 3) images with optional multi-label categories (N, C)."""

    images: np.ndarray
    labels: np.ndarray | None
    category_names: tuple[str, ...]
    source: str  # "embedded-stimuli"
    note: str


def load_natural_images(n: int, size: int, seed: int) -> NaturalImages:
    """``n`` embedded stimuli of collection ``seed``, ``size`` x ``size``."""
    stim = generate_stimuli(n, size, seed)
    return NaturalImages(
        images=np.asarray(stim.images, dtype=np.uint8),
        labels=np.asarray(stim.labels, dtype=np.uint8),
        category_names=tuple(stim.names),
        source="embedded-stimuli",
        note=f"{n} embedded stimuli (features.stimuli, seed {seed}, {size}x{size})",
    )
