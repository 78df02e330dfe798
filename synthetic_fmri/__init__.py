"""Synthetic fMRI studies with known ground truth: which space or layer drives each voxel, its SNR, whether it
is stationary, on a flat cortex layout or fsaverage; every presentation kept, as a real study would be.
"""
from __future__ import annotations

from encoding.base.lazy import lazy_exports

#: Public name -> the module of this package that defines it, imported on first use
#: (:func:`encoding.base.lazy.lazy_exports`); tests/test_layers.py counts these as imports.
_LAZY = {
    "cortex_layout": "layout",
    "Design": "design",
    "fsaverage_layout": "surface_layout",
    "Layout": "layout",
    "PRESETS": "design",
    "Replicated": "generator",
    "simulate_replicated": "generator",
    "simulate_study": "generator",
    "SourceSpace": "generator",
}

__all__ = [
    "cortex_layout",
    "Design",
    "fsaverage_layout",
    "Layout",
    "PRESETS",
    "Replicated",
    "simulate_replicated",
    "simulate_study",
    "SourceSpace",
]

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
