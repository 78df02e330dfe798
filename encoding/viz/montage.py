"""The tuning montage (the seed's Fig. 9.4): each voxel's top and bottom images in one figure."""
from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------- tuning montage (Fig. 9.4)


def plot_montage(cells: list[list[np.ndarray | None]], row_titles: list[str], k: int):
    """One row per voxel: its k most preferred images (left), a gap, its k least preferred (right).

    ``cells[v]`` holds 2k images (uint8 (H, W, 3), or None for an empty slot):
    top 1..k from high to low, then bottom 1..k from low to high.
    """
    from matplotlib.figure import Figure

    n_rows = max(len(cells), 1)
    fig = Figure(figsize=(1.05 * (2 * k + 0.5) + 1.9, 1.1 * n_rows + 0.7))
    grid = fig.add_gridspec(n_rows, 2 * k + 1, width_ratios=[1] * k + [0.5] + [1] * k,
                            left=1.9 / fig.get_figwidth(), right=0.99, top=1 - 0.55 / fig.get_figheight(),
                            bottom=0.02, wspace=0.06, hspace=0.12)
    for v, row in enumerate(cells):
        for c, image in enumerate(row):
            ax = fig.add_subplot(grid[v, c if c < k else c + 1])
            ax.set_xticks([])
            ax.set_yticks([])
            if image is not None:
                ax.imshow(image)
            for spine in ax.spines.values():
                spine.set_visible(False)
            if c == 0:
                ax.set_ylabel(row_titles[v], rotation=0, ha="right", va="center", fontsize=8, labelpad=6)
    fig.text(0.5 * (1.9 / fig.get_figwidth() + (1.9 + 1.05 * k) / fig.get_figwidth()), 1 - 0.3 / fig.get_figheight(),
             f"highest predicted response (1 → {k})", ha="center", va="center", fontsize=10)
    fig.text(0.99 - 0.5 * 1.05 * k / fig.get_figwidth(), 1 - 0.3 / fig.get_figheight(),
             f"lowest predicted response (1 → {k})", ha="center", va="center", fontsize=10)
    return fig
