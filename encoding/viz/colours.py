"""The maps' colours, pure (arrays in, RGBA out):

* **accuracy**: test r of the voxel's best space on :data:`ACCURACY_CMAP` over
  [0, the largest r rounded up to 0.05], grey where not fitted;
* **best layer**: one discrete colour per space in ``fit.json`` order (layer
  order); opacity ``test_r / r_cutoff`` clipped to [0, 1], so it reaches 1
  exactly where voxels become significant.
"""
from __future__ import annotations

import numpy as np

from .flatmap_data import FlatmapData

NOT_FITTED_GREY = (0.62, 0.62, 0.62, 1.0)
ACCURACY_CMAP = "viridis"
LAYER_CMAP = "turbo"

# ---------------------------------------------------------------- colours (pure)


def scale_top(top: float) -> float:
    """A colour scale's top: ``top`` rounded up to 0.05, at least 0.05."""
    return max(0.05, round(float(np.ceil(top / 0.05 - 1e-9)) * 0.05, 2))


def accuracy_vmax(test_r: np.ndarray) -> float:
    """Top of the accuracy colour scale: the largest fitted r, rounded up to 0.05."""
    finite = test_r[np.isfinite(test_r)]
    return scale_top(float(finite.max()) if finite.size else 0.0)


def accuracy_colors(test_r: np.ndarray, stationary: np.ndarray, vmax: float, cmap: str = ACCURACY_CMAP) -> np.ndarray:
    """RGBA per voxel: colormap of test r on [0, vmax]; grey where not fitted."""
    import matplotlib

    scaled = np.clip(np.nan_to_num(test_r) / vmax, 0.0, 1.0)
    colors = matplotlib.colormaps[cmap](scaled)
    colors[~stationary] = NOT_FITTED_GREY
    return colors


def layer_palette(spaces: list[str], cmap: str = LAYER_CMAP) -> np.ndarray:
    """One RGBA per space, evenly along the colormap (ends trimmed: turbo's are too dark)."""
    import matplotlib

    if len(spaces) == 1:
        return matplotlib.colormaps[cmap](np.array([0.15]))
    return matplotlib.colormaps[cmap](np.linspace(0.1, 0.9, len(spaces)))


def layer_alpha(test_r: np.ndarray, significant: np.ndarray, r_cutoff: float) -> np.ndarray:
    """Opacity: test r scaled by the significance cutoff, clipped to [0, 1]; 1 where significant."""
    alpha = np.clip(np.nan_to_num(test_r) / r_cutoff, 0.0, 1.0) if r_cutoff > 0 else np.zeros(len(test_r))
    return np.where(significant, 1.0, alpha)


def layer_colors(data: FlatmapData, cmap: str = LAYER_CMAP) -> np.ndarray:
    """RGBA per voxel for the layer map: space colour, accuracy as alpha; grey where not fitted."""
    palette = layer_palette(data.spaces, cmap)
    code = {s: k for k, s in enumerate(data.spaces)}
    colors = np.tile(np.array(NOT_FITTED_GREY), (len(data.x), 1))
    fitted = np.flatnonzero(data.stationary)
    colors[fitted] = palette[[code[s] for s in data.best_space[fitted]]]
    colors[fitted, 3] = layer_alpha(data.test_r[fitted], data.significant[fitted], data.r_cutoff)
    return colors
