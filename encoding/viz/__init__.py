"""Static drawing (matplotlib, nilearn where installed): flatmaps of accuracy and best layer (the seed's
Figs 9.2/9.3), partition maps, volume and cortex views, the tuning montage (Fig. 9.4), the ROI bars.
"""
from __future__ import annotations

from .colours import accuracy_colors, layer_colors, layer_palette
from .cortex_views import write_flat_cortex, write_native_cortex
from .flatmap_data import flatmap_data, FlatmapData
from .fit_figures import write_figures
from .flatmaps import plot_accuracy_map, plot_adds_most_map, plot_layer_map, plot_unique_map
from .montage import plot_montage
from .roi_bars import plot_bars
from .volume_views import write_brain_figures

__all__ = [
    "accuracy_colors",
    "flatmap_data",
    "FlatmapData",
    "layer_colors",
    "layer_palette",
    "plot_accuracy_map",
    "plot_adds_most_map",
    "plot_bars",
    "plot_layer_map",
    "plot_montage",
    "plot_unique_map",
    "write_brain_figures",
    "write_figures",
    "write_flat_cortex",
    "write_native_cortex",
]
