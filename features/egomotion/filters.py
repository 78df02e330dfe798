"""The conv1 filter grid (the seed's Fig. 2.3): each first-layer filter as a small image."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch


def _filter_grid(weight: torch.Tensor, columns: int | None = None, pad: int = 1) -> np.ndarray:
    """Tile conv1 weights (K, C, h, w), C in {1, 3}, into one RGB image in [0, 1].

    Each filter is scaled on its own (min-max) so that the pattern, not the
    norm, is visible, as filter figures are usually drawn.
    """
    w = weight.detach().float().cpu().numpy()
    k, c, h, wd = w.shape
    if c not in (1, 3):
        raise ValueError(f"conv1 filters need 1 or 3 input channels, got {c}")
    columns = columns or int(math.ceil(math.sqrt(k)))
    rows = int(math.ceil(k / columns))
    grid = np.ones((rows * (h + pad) + pad, columns * (wd + pad) + pad, 3))
    for i in range(k):
        f = w[i].transpose(1, 2, 0)
        lo, hi = f.min(), f.max()
        f = (f - lo) / (hi - lo) if hi > lo else np.full_like(f, 0.5)
        if c == 1:
            f = np.repeat(f, 3, axis=2)
        r, col = divmod(i, columns)
        top, left = pad + r * (h + pad), pad + col * (wd + pad)
        grid[top : top + h, left : left + wd] = f
    return grid


def save_filter_figure(weight: torch.Tensor, path: str | Path, title: str, scale: int = 4) -> Path:
    """Write the conv1 grid as a PNG (nearest-neighbour upsampled by ``scale``)."""
    from matplotlib.figure import Figure  # no pyplot: no backend chosen, no global figure state

    grid = _filter_grid(weight)
    grid = np.kron(grid, np.ones((scale, scale, 1)))
    path = Path(path)
    fig = Figure(figsize=(grid.shape[1] / 100 + 0.2, grid.shape[0] / 100 + 0.5), dpi=100)
    ax = fig.add_axes([0.01, 0.01, 0.98, 0.98 - 0.35 / (grid.shape[0] / 100 + 0.5)])
    ax.imshow(grid, interpolation="nearest")
    ax.set_axis_off()
    fig.suptitle(title, fontsize=8, wrap=True)  # long sidecar titles would run off a narrow grid
    fig.savefig(path, dpi=100)
    return path
