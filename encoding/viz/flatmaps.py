"""Flatmaps of a fit: prediction accuracy (the seed's Fig. 9.2) and best layer (Fig. 9.3).

Each voxel is drawn as a square at its flatmap position (``x``, ``y`` of the
study's ``voxels.tsv``), the square's side being the median distance to the
nearest other voxel, so a grid layout tiles without gaps. ROI outlines follow
the boundary of each ROI's squares (not a convex hull, which would swallow
neighbours), and each ROI is labelled at its voxel nearest the ROI's centroid.

* **Accuracy map**: colour = test r of the voxel's best space (0 to the
  largest r), grey = voxels that failed the stationarity filter (not fitted).
* **Layer map**: colour = best space, one discrete colour per space in
  ``fit.json`` order (layer order); opacity = accuracy, ``test_r / r_cutoff``
  clipped to [0, 1] so it reaches 1 exactly where voxels become significant;
  significant voxels are opaque.

A fit made with ``p2v fit --joint`` (columns ``unique_r2__<space>``) adds the
variance-partition maps:

* **Unique variance maps**, one per space: its unique test R^2, on a diverging
  map over [-top, top] with the same top for every space (:func:`unique_vmax`:
  the 99th percentile of |unique R^2|, so one outlier does not wash the map
  out; beyond it the end colours); negative estimates are drawn, blue; grey
  where not fitted.
* **Adds-most map**: per voxel, the space with the largest unique R^2, in that
  space's colour of the layer map (:func:`layer_palette` over ``fit.json``'s
  spaces); pale where no space adds anything (every unique R^2 <= 0).

"""
from __future__ import annotations

import numpy as np

from encoding.fit import FitDirectory, as_float
from encoding.report.partition_table import partition_columns

from .colours import (
    ACCURACY_CMAP,
    NOT_FITTED_GREY,
    accuracy_colors,
    accuracy_vmax,
    layer_colors,
    layer_palette,
    scale_top,
)
from .flatmap_data import FlatmapData

UNIQUE_CMAP = "RdBu_r"
NOTHING_ADDS = (0.92, 0.92, 0.92, 1.0)
# Largest outline raster (cells per side); past it the layout is too sparse for a grid and hulls are drawn.
_MAX_GRID = 2000


# ---------------------------------------------------------------- drawing


def voxel_pitch(x: np.ndarray, y: np.ndarray) -> float:
    """Median distance from each voxel to its nearest neighbour (1 for a single voxel)."""
    if len(x) < 2:
        return 1.0
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(np.column_stack([x, y])).query(np.column_stack([x, y]), k=2)
    nearest = distance[:, 1]
    positive = nearest[nearest > 0]
    return float(np.median(positive)) if positive.size else 1.0


def roi_outlines(x: np.ndarray, y: np.ndarray, roi: np.ndarray, rois: list[str], pitch: float) -> dict[str, list[np.ndarray]]:
    """Boundary polylines of each ROI's squares, in flatmap coordinates.

    The voxels are snapped to a raster of ``pitch`` cells; the 0.5 level set of
    each ROI's (hole-filled) indicator runs along the squares' outer edges.
    """
    import contourpy  # matplotlib's own contouring engine
    from scipy import ndimage

    col = np.round((x - x.min()) / pitch).astype(int) + 1
    row = np.round((y - y.min()) / pitch).astype(int) + 1
    shape = (row.max() + 2, col.max() + 2)
    outlines: dict[str, list[np.ndarray]] = {}
    if max(shape) > _MAX_GRID:
        return _hull_outlines(x, y, roi, rois, pitch)
    # Sub-cells: marching squares cuts each corner diagonally; at 1/4 pitch the cut is barely visible.
    fine = 4
    gx = x.min() + ((np.arange(shape[1] * fine) + 0.5) / fine - 1.5) * pitch
    gy = y.min() + ((np.arange(shape[0] * fine) + 0.5) / fine - 1.5) * pitch
    for name in rois:
        inside = roi == name
        if not inside.any():
            continue
        indicator = np.zeros(shape, dtype=bool)
        indicator[row[inside], col[inside]] = True
        indicator = ndimage.binary_fill_holes(indicator)
        indicator = np.kron(indicator, np.ones((fine, fine)))
        lines = contourpy.contour_generator(gx, gy, indicator).lines(0.5)
        outlines[name] = [np.asarray(line) for line in lines if len(line) > 1]
    return outlines


def _hull_outlines(x, y, roi, rois, pitch) -> dict[str, list[np.ndarray]]:
    from scipy.spatial import ConvexHull, QhullError

    outlines = {}
    for name in rois:
        points = np.column_stack([x[roi == name], y[roi == name]])
        if len(points) == 0:
            continue
        try:
            hull = points[ConvexHull(points).vertices]
            outlines[name] = [np.vstack([hull, hull[:1]])]
        except (QhullError, ValueError):  # collinear or too few points
            outlines[name] = [points]
    return outlines


def roi_label_positions(x: np.ndarray, y: np.ndarray, roi: np.ndarray, rois: list[str]) -> dict[str, tuple[float, float]]:
    """Each ROI's voxel nearest its centroid: a label spot that lies on the ROI."""
    spots = {}
    for name in rois:
        inside = np.flatnonzero(roi == name)
        if inside.size == 0:
            continue
        cx, cy = x[inside].mean(), y[inside].mean()
        nearest = inside[np.argmin((x[inside] - cx) ** 2 + (y[inside] - cy) ** 2)]
        spots[name] = (float(x[nearest]), float(y[nearest]))
    return spots


def _draw_flatmap(ax, data: FlatmapData, colors: np.ndarray) -> None:
    """Voxel squares, ROI outlines and labels on ``ax`` (equal aspect, no axes)."""
    from matplotlib import patheffects
    from matplotlib.collections import PolyCollection

    pitch = voxel_pitch(data.x, data.y)
    h = pitch / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    squares = np.column_stack([data.x, data.y])[:, None, :] + corners[None]
    # Rasterised in the SVG: thousands of squares as vectors make a heavy file for no gain.
    ax.add_collection(PolyCollection(squares, facecolors=colors, edgecolors="none", rasterized=True))
    for name, lines in roi_outlines(data.x, data.y, data.roi, data.rois, pitch).items():
        for line in lines:
            ax.plot(line[:, 0], line[:, 1], color="black", linewidth=1.0)
    halo = [patheffects.withStroke(linewidth=3, foreground="white")]
    for name, (lx, ly) in roi_label_positions(data.x, data.y, data.roi, data.rois).items():
        ax.text(lx, ly, name, ha="center", va="center", fontsize=9, fontweight="bold", path_effects=halo)
    ax.set_xlim(data.x.min() - 2 * pitch, data.x.max() + 2 * pitch)
    ax.set_ylim(data.y.min() - 2 * pitch, data.y.max() + 2 * pitch)
    ax.set_aspect("equal")
    ax.set_axis_off()


def _figure(data: FlatmapData):
    from matplotlib.figure import Figure

    width = max(float(np.ptp(data.x)), 1.0)
    height = max(float(np.ptp(data.y)), 1.0)
    fig_w = 9.0
    fig_h = float(np.clip(fig_w * 0.8 * height / width + 1.2, 3.0, 9.0))
    fig = Figure(figsize=(fig_w, fig_h), constrained_layout=True)
    return fig, fig.add_subplot()


def plot_accuracy_map(data: FlatmapData, title: str = ""):
    """Figure: test r of each voxel's best space; grey where the voxel was not fitted."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    vmax = accuracy_vmax(data.test_r)
    fig, ax = _figure(data)
    _draw_flatmap(ax, data, accuracy_colors(data.test_r, data.stationary, vmax))
    mappable = ScalarMappable(Normalize(0.0, vmax), matplotlib.colormaps[ACCURACY_CMAP])
    bar = fig.colorbar(mappable, ax=ax, shrink=0.8, pad=0.01)
    bar.set_label("prediction accuracy (test r)")
    handles = [Patch(color=NOT_FITTED_GREY, label="not fitted (failed stationarity filter)")]
    if np.isfinite(data.r_cutoff) and data.r_cutoff < vmax:
        bar.ax.axhline(data.r_cutoff, color="white", linewidth=1.5)
        handles.append(Line2D([], [], color="black", linewidth=1.5,
                              label=f"white line on colour bar: significance cutoff r = {data.r_cutoff:.3f}"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(0, -0.01), frameon=False, fontsize=8, ncols=2)
    ax.set_title(title or "Prediction accuracy")
    return fig


def layer_legend(ax, data: FlatmapData, unit: str = "voxels", anchor: float = 1.01) -> None:
    """The layer map's legend, right of ``ax``: each space's colour and count, and the not-fitted grey."""
    from matplotlib.patches import Patch

    palette = layer_palette(data.spaces)
    counts = {s: int(((data.best_space == s) & data.stationary).sum()) for s in data.spaces}
    handles = [Patch(color=palette[k], label=f"{s} ({counts[s]})") for k, s in enumerate(data.spaces)]
    handles.append(Patch(color=NOT_FITTED_GREY, label="not fitted"))
    ax.legend(handles=handles, title=f"best space ({unit})", loc="center left", bbox_to_anchor=(anchor, 0.5),
              frameon=False, fontsize=8)


def plot_layer_map(data: FlatmapData, title: str = ""):
    """Figure: best space per voxel (discrete colours, legend), opacity = accuracy."""
    fig, ax = _figure(data)
    _draw_flatmap(ax, data, layer_colors(data))
    layer_legend(ax, data, "voxels")
    ax.set_title(f"{title or 'Best layer per voxel'}\n(opacity = test r / {data.r_cutoff:.3f}, opaque = significant)")
    return fig


# ---------------------------------------------------------------- variance partition (p2v fit --joint)


def unique_r2(fit: FitDirectory, stationary: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The joint model's spaces and their unique R^2 (S, V), NaN where not fitted; ([], empty) without --joint."""
    columns = [c for c in partition_columns(fit.voxels) if c.startswith("unique_r2__")]
    if not columns:
        return [], np.empty((0, len(stationary)))
    return [c[len("unique_r2__"):] for c in columns], np.array([np.where(stationary, as_float(fit.voxels[c]), np.nan)
                                                                for c in columns])


def unique_vmax(unique: np.ndarray) -> float:
    """Top of the unique-variance colour scale: the 99th percentile of |unique R^2| over fitted voxels and
    spaces, rounded up to 0.05; the rarer, larger values take the end colours (the colour bar's arrows)."""
    finite = np.abs(unique[np.isfinite(unique)])
    return scale_top(float(np.percentile(finite, 99)) if finite.size else 0.0)


def _unique_colors(values: np.ndarray, stationary: np.ndarray, vmax: float) -> np.ndarray:
    """RGBA per voxel: unique R^2 on :data:`UNIQUE_CMAP` over [-vmax, vmax]; grey where not fitted."""
    return accuracy_colors((values + vmax) / 2, stationary & np.isfinite(values), vmax, cmap=UNIQUE_CMAP)


def adds_most(unique: np.ndarray) -> np.ndarray:
    """Per voxel, the index of the space with the largest unique R^2; -1 where not fitted or none is > 0."""
    masked = np.where(np.isfinite(unique).all(0), unique, -np.inf)  # not fitted: no space can win
    return np.where(masked.max(0) > 0, masked.argmax(0), -1)


def plot_unique_map(data: FlatmapData, values: np.ndarray, space: str, vmax: float, title: str = ""):
    """Figure: one space's unique test R^2 per voxel (diverging colours, negatives kept); grey where not fitted."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig, ax = _figure(data)
    _draw_flatmap(ax, data, _unique_colors(values, data.stationary, vmax))
    bar = fig.colorbar(ScalarMappable(Normalize(-vmax, vmax), matplotlib.colormaps[UNIQUE_CMAP]), ax=ax, shrink=0.8,
                       pad=0.01, extend="both")
    bar.set_label(f"unique test R² of {space} (grey: not fitted)")
    ax.set_title(title or f"Unique variance: {space}")
    return fig


def plot_adds_most_map(data: FlatmapData, spaces: list[str], unique: np.ndarray, title: str = ""):
    """Figure: the space with the largest unique R^2 per voxel, in the layer map's colour of that space."""
    from matplotlib.patches import Patch

    order = data.spaces if set(spaces) <= set(data.spaces) else spaces  # the layer map's colours where it can
    palette = layer_palette(order)
    best = adds_most(unique)
    colors = np.tile(np.array(NOT_FITTED_GREY), (len(data.x), 1))
    colors[data.stationary & (best < 0)] = NOTHING_ADDS
    for k, space in enumerate(spaces):
        colors[best == k] = palette[order.index(space)]
    fig, ax = _figure(data)
    _draw_flatmap(ax, data, colors)
    handles = [Patch(color=palette[order.index(s)], label=f"{s} ({int((best == k).sum())})") for k, s in enumerate(spaces)]
    handles += [Patch(color=NOTHING_ADDS, label=f"none > 0 ({int((data.stationary & (best < 0)).sum())})"),
                Patch(color=NOT_FITTED_GREY, label="not fitted")]
    ax.legend(handles=handles, title="largest unique R² (voxels)", loc="center left", bbox_to_anchor=(1.01, 0.5),
              frameon=False, fontsize=8)
    ax.set_title(title or "The space that adds most")
    return fig


