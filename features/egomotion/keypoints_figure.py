"""The keypoint-matching figure (the seed's Fig. 2.4 analogue): one figure, two panels.

Left: mean normalised matching error against warp size (the seed's viewpoint
distance), one line per network (colour) and layer (conv3 solid, conv4
dashed), with the error of a random guess. Right: the stereo pair's mean
error per network and layer (bars). Below: what the seed reports and the
notes of the run (fallbacks included).
"""
from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from features.egomotion.keypoints import KeypointRow

_STYLES = {"conv3": "-", "conv4": "--"}
_HATCH = {"conv3": "", "conv4": "//"}


def _networks(rows: Sequence[KeypointRow]) -> list[str]:
    return list(dict.fromkeys(r.network for r in rows))


def _layers(rows: Sequence[KeypointRow]) -> list[str]:
    return list(dict.fromkeys(r.layer for r in rows))


def save_keypoint_figure(rows: Sequence[KeypointRow], paths: Iterable[str | Path], notes: Sequence[str] = ()) -> None:
    """Draw the figure once and save it to each of ``paths`` (format from the suffix: .png, .svg)."""
    from matplotlib.figure import Figure  # no pyplot: no backend chosen, no global figure state

    networks, layers = _networks(rows), _layers(rows)
    colours = {n: f"C{i % 10}" for i, n in enumerate(networks)}
    text = "\n".join(textwrap.fill(t, 160) for t in notes)
    notes_in = 0.13 * (text.count("\n") + 1) + 0.15 if text else 0.1
    height = 4.4 + notes_in
    fig = Figure(figsize=(11, height), dpi=110)
    grid = fig.add_gridspec(1, 2, width_ratios=(1.6, 1), left=0.07, right=0.98, top=1 - 0.75 / height,
                            bottom=(notes_in + 0.6) / height, wspace=0.25)
    warp_ax, stereo_ax = fig.add_subplot(grid[0]), fig.add_subplot(grid[1])

    warp = [r for r in rows if r.dataset == "warp"]
    for network in networks:
        for layer in layers:
            mine = sorted((r for r in warp if r.network == network and r.layer == layer), key=lambda r: r.warp_size)
            if mine:
                sem = [np.nan if r.error_sem_pairs is None else r.error_sem_pairs for r in mine]
                warp_ax.errorbar([r.warp_size for r in mine], [r.error_mean for r in mine], yerr=sem,
                                 fmt=_STYLES.get(layer, ":"), marker="o", ms=3, capsize=2, color=colours[network],
                                 label=f"{network} {layer}")
    reference = sorted((r for r in warp if r.network == networks[0] and r.layer == layers[0]), key=lambda r: r.warp_size)
    top = max((r.error_mean for r in warp), default=0.0)
    if reference and max(r.chance_mean for r in reference) < 2 * top:
        warp_ax.plot([r.warp_size for r in reference], [r.chance_mean for r in reference], ":", color="0.5",
                     label="random guess")
    elif reference:  # far above the errors: a line there would flatten them
        warp_ax.text(0.02, 0.97, f"random guess: {min(r.chance_mean for r in reference):.3f} to "
                     f"{max(r.chance_mean for r in reference):.3f} (off the scale)", transform=warp_ax.transAxes,
                     va="top", fontsize=8, color="0.35")
    warp_ax.set_xlabel("warp size (rotation 30°, scale 1.5x, shear 0.3, tilt 1.5x, shift 0.1 at 1)")
    warp_ax.set_ylabel("mean error / image diagonal (± s.e. over pairs)")
    warp_ax.set_title("synthetic warps of the library's photos", fontsize=10)
    warp_ax.set_ylim(bottom=0)
    warp_ax.grid(alpha=0.3)
    warp_ax.legend(fontsize=7, ncol=2)

    stereo = [r for r in rows if r.dataset == "stereo"]
    width = 0.8 / max(len(layers), 1)
    for j, layer in enumerate(layers):
        values = [next((r.error_mean for r in stereo if r.network == n and r.layer == layer), np.nan) for n in networks]
        x = np.arange(len(networks)) + (j - (len(layers) - 1) / 2) * width
        bars = stereo_ax.bar(x, values, width, color=[colours[n] for n in networks], hatch=_HATCH.get(layer, ".."),
                             edgecolor="k", linewidth=0.5, label=layer)
        stereo_ax.bar_label(bars, fmt="%.4f", fontsize=7)
    stereo_ax.set_xticks(np.arange(len(networks)), networks, fontsize=8)
    stereo_ax.set_ylabel("mean matching error")
    if stereo:
        n_kp = stereo[0].n_keypoints
        stereo_ax.set_title(f"stereo motorcycle, true disparity ({n_kp} keypoints)\n"
                            f"random guess: {stereo[0].chance_mean:.3f}", fontsize=10)
    stereo_ax.margins(y=0.25)
    stereo_ax.legend(fontsize=7, loc="upper left", ncol=2)
    stereo_ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Keypoint matching with known correspondences (seed Fig. 2.4 analogue): "
                 "nearest neighbour of conv3 / conv4 features", fontsize=11)
    if text:
        fig.text(0.01, 0.01, text, fontsize=6.5, va="bottom", ha="left", family="monospace")
    for path in paths:
        fig.savefig(path)
