"""The ROI table as grouped bars (``bars.png``): one panel per measure, a bar per fit, bootstrap sd as error bars."""
from __future__ import annotations

import numpy as np

from encoding.report.roi_table import ROITable


def plot_bars(table: ROITable):
    """Grouped bar chart: one panel per measure, bars per fit, bootstrap sd as error bars."""
    import matplotlib
    from matplotlib.figure import Figure

    fig = Figure(figsize=(max(6.0, 0.9 * len(table.rois) + 2), 6.5), constrained_layout=True)
    axes = fig.subplots(2, 1, sharex=True)
    n_fits = len(table.labels)
    width = 0.8 / n_fits
    x = np.arange(len(table.rois))
    colours = matplotlib.colormaps["tab10"](np.arange(n_fits) % 10)
    for ax, (measure, mean, sd) in zip(axes, table._measures()):
        for f, label in enumerate(table.labels):
            ax.bar(x + (f - (n_fits - 1) / 2) * width, np.nan_to_num(mean[f]), width, yerr=np.nan_to_num(sd[f]),
                   capsize=3, color=colours[f], label=label, error_kw={"elinewidth": 1})
        ax.set_ylabel(measure)
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside upper center", frameon=False, ncols=min(n_fits, 4))
    axes[1].set_xticks(x, table.rois)
    axes[1].set_xlabel(f"ROI (mean ± sd over {table.n_bootstrap} bootstrap resamples of its stationary voxels)")
    return fig

