"""The figures the analysis page (:mod:`encoding.page.analysis_page`) draws itself: flatmaps whose voxels answer the mouse,
the best-layer histogram of each ROI, and nilearn's interactive brain viewer made safe to open offline.

A hover flatmap is :func:`encoding.viz.flatmaps.plot_accuracy_map` / :func:`~encoding.viz.flatmaps.plot_layer_map` drawn
at :data:`FLATMAP_DPI`, with each voxel's centre read through the axes' ``transData`` after the figure is laid
out at that dpi: the same transform the PNG is rasterised with, so the positions are the PNG's own pixels (y
flipped: image rows count down).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from encoding.viz.colours import layer_palette
from encoding.viz.flatmap_data import FlatmapData

# 9 inches wide at 80 dpi: 720 px, sharp enough for a voxel grid, small enough to embed twice per fit.
FLATMAP_DPI = 80
HISTOGRAM_DPI = 72


@dataclass
class HoverMap:
    """A flatmap PNG and what its voxels say under the mouse."""

    png: bytes
    voxels: dict  # JSON for the page: px, py, half, roi, voxel, test_r, best_layer, width, height


def hover_map(fig, data: FlatmapData, dpi: float = FLATMAP_DPI) -> HoverMap:
    """Render ``fig`` (a flatmap of ``data``, its first axes the map) and the pixel centre of every voxel."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from encoding.viz.flatmaps import voxel_pitch

    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # constrained layout settles here, at the dpi the PNG is saved with
    ax = fig.axes[0]
    width, height = canvas.get_width_height()
    centres = ax.transData.transform(np.column_stack([data.x, data.y]))
    pitch = voxel_pitch(data.x, data.y)
    corner = ax.transData.transform([[data.x[0], data.y[0]], [data.x[0] + pitch, data.y[0]]])
    half = abs(float(corner[1, 0] - corner[0, 0])) / 2
    png = _canvas_png(canvas)  # the very pixels the positions were read from: no second draw
    voxels = {
        "width": int(width), "height": int(height), "half": round(half, 2),
        "px": np.round(centres[:, 0], 2).tolist(), "py": np.round(height - centres[:, 1], 2).tolist(),
        "roi": [str(r) for r in data.roi],
        "voxel": list(range(len(data.x))),
        "test_r": [round(float(r), 4) if np.isfinite(r) else None for r in data.test_r],
        "best_layer": [str(s) for s in data.best_space],
    }
    return HoverMap(png, voxels)


def _canvas_png(canvas) -> bytes:
    """The drawn Agg canvas as an optimised RGB PNG."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3]).save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def plot_layer_histograms(data: FlatmapData, title: str = ""):
    """Per ROI, how many fitted voxels each space wins (significant ones solid, the rest pale)."""
    from matplotlib.figure import Figure

    rois = [r for r in data.rois if (data.roi == r).any()]
    n_cols = min(len(rois), 5) or 1
    n_rows = max(1, -(-len(rois) // n_cols))
    height = 2.1 * n_rows + 0.8
    fig = Figure(figsize=(2.4 * n_cols, height))  # fixed margins: constrained layout costs more than the drawing
    fig.subplots_adjust(left=0.35 / n_cols, right=0.99, top=1 - 0.6 / height, bottom=0.9 / height,
                        hspace=1.1, wspace=0.15)
    axes = np.atleast_1d(fig.subplots(n_rows, n_cols, sharey=True, squeeze=False)).ravel()
    palette = layer_palette(data.spaces)
    x = np.arange(len(data.spaces))
    for ax, roi in zip(axes, rois):
        inside = (data.roi == roi) & data.stationary
        sig = np.array([np.sum(inside & data.significant & (data.best_space == s)) for s in data.spaces])
        all_ = np.array([np.sum(inside & (data.best_space == s)) for s in data.spaces])
        ax.bar(x, all_, color=palette, alpha=0.35)
        ax.bar(x, sig, color=palette)
        ax.set_title(f"{roi} ({int(inside.sum())} fitted)", fontsize=9)
        ax.set_xticks(x, data.spaces, rotation=90, fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
    for ax in axes[len(rois):]:
        ax.set_axis_off()
    fig.suptitle(title or "Best layer per ROI (solid: significant; pale: fitted, not significant)", fontsize=10)
    return fig


_FAVICON = re.compile(r"<link[^>]*rel=[\"']?(?:shortcut )?icon[^>]*>", re.IGNORECASE)


def offline_viewer(maps, which: str = "test_r") -> str:
    """nilearn's ``view_img`` of one brain map as standalone HTML, with its one remote reference (a favicon
    link) removed, so it asks nothing of the network; ``maps`` from :func:`encoding.viz.volume_views.brain_maps`."""
    from nilearn import plotting

    from encoding.viz.volume_views import ACCURACY_CMAP, R_FLOOR, layer_colormap

    # the cross starts on the best voxel: the default (the volume's centre of mass) may miss small ROIs
    r = np.asarray(maps.test_r.dataobj)
    best = np.unravel_index(int(np.argmax(r)), r.shape)
    cut = [float(c) for c in (np.asarray(maps.test_r.affine) @ np.array([*best, 1.0]))[:3]]
    if which == "test_r":
        view = plotting.view_img(maps.test_r, threshold=R_FLOOR / 2, cmap=ACCURACY_CMAP, vmin=0.0, vmax=maps.vmax,
                                 symmetric_cmap=False, title="test r", resampling_interpolation="nearest", cut_coords=cut,
                                 black_bg=False, colorbar=True)
    else:
        view = plotting.view_img(maps.best_space, threshold=0.5, cmap=layer_colormap(maps.spaces), vmin=0.5,
                                 vmax=len(maps.spaces) + 0.5, symmetric_cmap=False, title="best space", cut_coords=cut,
                                 resampling_interpolation="nearest", black_bg=False, colorbar=True)
    return _FAVICON.sub("", view.get_standalone())
