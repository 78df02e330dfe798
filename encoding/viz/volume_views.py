"""A fit's accuracy and best-layer maps on a brain (nilearn): glass brain, slices, inflated surface.

Drawn only for a study whose ``mask.nii.gz`` is in MNI152 space, known by the
first of these rules that applies (:func:`standard_space`):

1. ``study.json`` names it: a ``"space"`` entry starting with ``MNI`` (e.g.
   ``"MNI152NLin6Asym"``, ``"MNI152NLin2009cAsym"``) means MNI152; any other
   value (``"T1w"``, ``"native"``) means *not* a standard space, and no grid
   guess overrides it.
2. The mask's grid is one of the MNI152 template grids in :data:`MNI152_GRIDS`
   (shape and affine, to 0.01 mm): FSL's 2 mm and 1 mm (91 x 109 x 91,
   182 x 218 x 182) and nilearn's bundled 2 mm and 1 mm templates.
3. The mask's header says so: sform or qform code 4 (``NIFTI_XFORM_MNI_152``).

What is drawn (the same voxels, colours and scales as the flatmaps of
:mod:`encoding.figures`):

* **test r**: :data:`encoding.viz.colours.ACCURACY_CMAP` on [0, the flatmap's
  ``accuracy_vmax``]; r <= 0 shows as the bottom colour.
* **best space**: one colour per space from :func:`encoding.viz.colours.layer_palette`
  (the flatmap's layer colours), fully opaque.
* Voxels that failed the stationarity filter (no fit) are not drawn.

Views: a glass brain (maximum-intensity projections; where voxels of several
layers lie on one line of sight the later layer shows), axial slices through
the voxels on the MNI152 template, and the inflated fsaverage5 surface
(lateral, medial, ventral and posterior, both hemispheres). A vertex takes the voxels along its
white-to-pial line (:func:`nilearn.surface.vol_to_surf`, linear): it is drawn
when at least :data:`SURFACE_MIN_WEIGHT` of the line lies in drawn voxels; its
r is the drawn voxels' weighted mean, its layer the one with the largest
weight. nilearn ships the templates and the fsaverage5 mesh: nothing is
downloaded.

nilearn is optional (``pip install "pixels2voxels[brain]"``) and imported
inside the functions.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoding.study import Study

from .colours import ACCURACY_CMAP, accuracy_vmax, layer_palette
from .flatmap_data import FlatmapData

INSTALL_HINT = 'pip install "pixels2voxels[brain]"'
NIFTI_XFORM_MNI_152 = 4
# shape -> affine of the MNI152 template grids recognised without a "space" entry in study.json.
MNI152_GRIDS = {
    "FSL MNI152 2 mm": ((91, 109, 91), [[-2, 0, 0, 90], [0, 2, 0, -126], [0, 0, 2, -72], [0, 0, 0, 1]]),
    "FSL MNI152 1 mm": ((182, 218, 182), [[-1, 0, 0, 90], [0, 1, 0, -126], [0, 0, 1, -72], [0, 0, 0, 1]]),
    "nilearn MNI152 2 mm": ((99, 117, 95), [[2, 0, 0, -98], [0, 2, 0, -134], [0, 0, 2, -72], [0, 0, 0, 1]]),
    "nilearn MNI152 1 mm": ((197, 233, 189), [[1, 0, 0, -98], [0, 1, 0, -134], [0, 0, 1, -72], [0, 0, 0, 1]]),
}
# Drawn test r never falls below this, so nilearn's threshold (half of it) hides exactly the undrawn voxels.
R_FLOOR = 1e-3
SURFACE_MIN_WEIGHT = 0.25
MAPS = ("test_r", "best_space")
SURFACE_VIEWS = ("lateral", "medial", "ventral", "posterior")


def standard_space(study: Study) -> tuple[str | None, str]:
    """``("MNI152", how it is known)``, or ``(None, why not)``; rules in the module docstring."""
    if study.mask is None:
        return None, "study has no mask.nii.gz"
    named = study.metadata.get("space")
    if named is not None:
        if str(named).upper().startswith("MNI"):
            return "MNI152", f'study.json names the space "{named}"'
        return None, f'study.json names the space "{named}", not MNI152'
    shape, affine = tuple(study.mask.shape[:3]), np.asarray(study.mask.affine)
    for grid, (grid_shape, grid_affine) in MNI152_GRIDS.items():
        if shape == grid_shape and np.allclose(affine, grid_affine, atol=1e-2):
            return "MNI152", f"the mask is on the {grid} grid"
    header = study.mask.header
    if NIFTI_XFORM_MNI_152 in (int(header.get("sform_code", 0)), int(header.get("qform_code", 0))):
        return "MNI152", "the mask's header has sform/qform code 4 (MNI152)"
    return None, (f"the mask's grid {shape} is not an MNI152 template grid and study.json names no space "
                  '(add "space": "MNI152NLin6Asym" or the like to study.json if it is)')


@dataclass
class BrainMaps:
    """The volumes handed to nilearn, on the study mask's grid."""

    space: str
    how: str  # how the space is known
    test_r: object  # nibabel image, float32: max(test r, R_FLOOR) at drawn voxels, 0 elsewhere
    best_space: object  # nibabel image, int16: 1-based index into spaces at drawn voxels, 0 elsewhere
    drawn: np.ndarray  # (V,) bool: the study's voxels that are drawn (fitted)
    spaces: list[str]
    vmax: float  # top of the test r scale (the flatmap's)


def brain_maps(data: FlatmapData, study: Study, space: str = "MNI152", how: str = "") -> BrainMaps:
    """The test r and best-space volumes of the fitted voxels (``data`` from :func:`encoding.viz.flatmap_data.flatmap_data`)."""
    import nibabel as nib

    ijk = tuple(np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"]))
    shape, affine = tuple(study.mask.shape[:3]), np.asarray(study.mask.affine)
    drawn = np.asarray(data.stationary, bool)
    r = np.zeros(shape, np.float32)
    r[ijk] = np.where(drawn, np.maximum(np.nan_to_num(data.test_r, nan=0.0), R_FLOOR), 0.0)
    codes = {s: k + 1 for k, s in enumerate(data.spaces)}
    layer = np.zeros(shape, np.int16)
    layer[ijk] = np.where(drawn, [codes.get(s, 0) for s in data.best_space], 0)
    return BrainMaps(space, how, nib.Nifti1Image(r, affine), nib.Nifti1Image(layer, affine), drawn,
                     list(data.spaces), accuracy_vmax(data.test_r))


def layer_colormap(spaces: list[str]):
    """The flatmap's layer colours as a colormap for codes 1..K (with ``vmin=0.5, vmax=K+0.5``)."""
    from matplotlib.colors import ListedColormap

    return ListedColormap(layer_palette(spaces)[:, :3], name="p2v_layers")


def _scale(maps: BrainMaps, which: str) -> dict:
    """Image, colormap, range and threshold of one map, the same for every view."""
    if which == "test_r":
        return dict(img=maps.test_r, cmap=ACCURACY_CMAP, vmin=0.0, vmax=maps.vmax, threshold=R_FLOOR / 2,
                    label="test r")
    if which == "best_space":
        return dict(img=maps.best_space, cmap=layer_colormap(maps.spaces), vmin=0.5, vmax=len(maps.spaces) + 0.5,
                    threshold=0.5, label="best space")
    raise ValueError(f"map must be one of {MAPS}, not {which!r}")


def _layer_colorbar(fig, maps: BrainMaps, rect) -> None:
    """A discrete colour bar naming the spaces (nilearn's continuous one would not)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm

    n = len(maps.spaces)
    mappable = ScalarMappable(BoundaryNorm(np.arange(n + 1) + 0.5, n), layer_colormap(maps.spaces))
    bar = fig.colorbar(mappable, cax=fig.add_axes(rect), ticks=np.arange(1, n + 1))
    bar.ax.set_yticklabels(maps.spaces, fontsize=8)
    bar.set_label("best space", fontsize=9)


def _accuracy_colorbar(fig, maps: BrainMaps, rect) -> None:
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    bar = fig.colorbar(ScalarMappable(Normalize(0.0, maps.vmax), matplotlib.colormaps[ACCURACY_CMAP]),
                       cax=fig.add_axes(rect))
    bar.set_label("test r", fontsize=9)


def _colorbar(fig, maps: BrainMaps, which: str, rect=(0.92, 0.15, 0.015, 0.7)) -> None:
    (_layer_colorbar if which == "best_space" else _accuracy_colorbar)(fig, maps, rect)


def plot_glass(maps: BrainMaps, which: str, title: str = ""):
    """Figure: glass brain (sagittal, coronal, axial projections) of one map."""
    from matplotlib.figure import Figure
    from nilearn import plotting

    s = _scale(maps, which)
    fig = Figure(figsize=(10, 3.6))
    display = plotting.plot_glass_brain(s["img"], figure=fig, axes=(0.0, 0.0, 0.9, 0.9), display_mode="ortho", colorbar=False,
                              cmap=s["cmap"], vmin=s["vmin"], vmax=s["vmax"], threshold=s["threshold"],
                              plot_abs=False, alpha=1.0, resampling_interpolation="nearest", annotate=True)
    for direction, axes in display.axes.items():  # named, so a reader (or test) can find each projection
        axes.ax.set_label(f"glass {direction}")
    _colorbar(fig, maps, which)
    fig.suptitle(title or f"{s['label']} (glass brain, {maps.space})", fontsize=11)
    return fig


def _slice_coords(maps: BrainMaps, n: int = 6) -> list[float]:
    """Axial slice positions (mm) through the drawn voxels: up to ``n``, evenly over their z range."""
    volume = np.asarray(maps.best_space.dataobj) > 0
    k = np.unique(np.nonzero(volume)[2])
    if k.size == 0:
        return [0.0]
    chosen = np.unique(k[np.round(np.linspace(0, k.size - 1, min(n, k.size))).astype(int)])
    affine = np.asarray(maps.best_space.affine)
    return [float((affine @ np.array([0.0, 0.0, kk, 1.0]))[2]) for kk in chosen]


def _plot_slices(maps: BrainMaps, which: str, title: str = ""):
    """Figure: axial slices through the drawn voxels, on the MNI152 template."""
    from matplotlib.figure import Figure
    from nilearn import plotting

    s = _scale(maps, which)
    fig = Figure(figsize=(12, 3.0))
    plotting.plot_stat_map(s["img"], figure=fig, axes=(0.0, 0.0, 0.9, 0.88), display_mode="z",
                           cut_coords=_slice_coords(maps), colorbar=False, cmap=s["cmap"], vmin=s["vmin"],
                           vmax=s["vmax"], threshold=s["threshold"], symmetric_cbar=False, black_bg=False,
                           resampling_interpolation="nearest", draw_cross=False)
    _colorbar(fig, maps, which)
    fig.suptitle(title or f"{s['label']} (axial slices, {maps.space})", fontsize=11)
    return fig


def fsaverage5():
    """nilearn's bundled fsaverage5 meshes (pial, white, inflated) and sulcal depth; no download."""
    from nilearn import datasets

    mesh = datasets.load_fsaverage("fsaverage5")
    sulcal = datasets.load_fsaverage_data("fsaverage5", data_type="sulcal")
    return mesh, sulcal


def surface_maps(maps: BrainMaps, mesh) -> dict[str, dict[str, np.ndarray]]:
    """Per hemisphere, per vertex: ``test_r`` (NaN where not drawn) and ``best_space`` (code, 0 = not drawn).

    Linear projections of the drawn-voxel indicator ``w``, of ``r * w`` and of
    each layer's indicator; their ratios are the weighted means over drawn voxels.
    """
    import nibabel as nib
    from nilearn import surface

    affine = maps.best_space.affine
    codes = np.asarray(maps.best_space.dataobj)
    drawn = (codes > 0).astype(np.float32)
    r = np.asarray(maps.test_r.dataobj, dtype=np.float32) * drawn
    layers = [(codes == k + 1).astype(np.float32) for k in range(len(maps.spaces))]
    stack = nib.Nifti1Image(np.stack([drawn, r] + layers, axis=-1), affine)
    out = {}
    for hemi in ("left", "right"):
        projected = surface.vol_to_surf(stack, mesh["pial"].parts[hemi], inner_mesh=mesh["white_matter"].parts[hemi],
                                        interpolation="linear")
        projected = np.nan_to_num(np.asarray(projected, dtype=float))
        weight = projected[:, 0]
        shown = weight >= SURFACE_MIN_WEIGHT
        test_r = np.full(len(weight), np.nan)
        test_r[shown] = projected[shown, 1] / weight[shown]
        best = np.zeros(len(weight), np.int16)
        if layers:
            best[shown] = np.argmax(projected[shown, 2:], axis=1) + 1
        out[hemi] = {"test_r": test_r, "best_space": best}
    return out


def plot_surface(maps: BrainMaps, which: str, surf: dict | None = None, fsaverage=None, title: str = ""):
    """Figure: one map on the inflated fsaverage5 surface, each of :data:`SURFACE_VIEWS`, both hemispheres."""
    from matplotlib.figure import Figure
    from nilearn import plotting

    s = _scale(maps, which)
    mesh, sulcal = fsaverage or fsaverage5()
    surf = surf or surface_maps(maps, mesh)
    fig = Figure(figsize=(3.0 * len(SURFACE_VIEWS), 5.6))
    for row, hemi in enumerate(("left", "right")):
        values = surf[hemi][which]
        # not drawn: 0 (below the threshold); drawn r floored as in the volume
        values = np.where(np.isfinite(values), np.maximum(values, R_FLOOR), 0.0) if which == "test_r" else values
        for col, view in enumerate(SURFACE_VIEWS):
            ax = fig.add_subplot(2, len(SURFACE_VIEWS), len(SURFACE_VIEWS) * row + col + 1, projection="3d")
            plotting.plot_surf_stat_map(mesh["inflated"], values.astype(float), hemi=hemi, view=view,
                                        bg_map=sulcal, engine="matplotlib", axes=ax, figure=fig, colorbar=False,
                                        cmap=s["cmap"], vmin=s["vmin"], vmax=s["vmax"], threshold=s["threshold"],
                                        symmetric_cbar=False, avg_method="median")
            ax.set_title(f"{hemi}, {view}", fontsize=9)
    fig.subplots_adjust(left=0.0, right=0.9, bottom=0.0, top=0.9, wspace=0.0, hspace=0.05)
    _colorbar(fig, maps, which, rect=(0.91, 0.2, 0.015, 0.6))
    fig.suptitle(title or f"{s['label']} on the inflated fsaverage5 surface", fontsize=11)
    return fig


def without_nilearn(what: str) -> dict | None:
    """``{"skipped": reason}``, said in one line, when nilearn is missing; None when it is there."""
    try:
        import nilearn  # noqa: F401
    except ImportError:
        reason = f"nilearn is not installed ({INSTALL_HINT})"
        print(f"{what} skipped: {reason}")
        return {"skipped": reason}
    return None


def write_brain_figures(data: FlatmapData, study: Study, out: str | Path, name: str = "") -> dict:
    """Write ``brain_{glass,slices,surface}_{test_r,best_space}.png`` into ``out`` when the study is in MNI152.

    Returns what to record in ``figures.json``: ``{"space", "how", "files"}``, or
    ``{"skipped": reason}`` (printed, unless the study has no mask at all).
    """
    out = Path(out)
    space, how = standard_space(study)
    if space is None:
        if study.mask is not None:
            print(f"brain views skipped: {how}")
        return {"skipped": how}
    missing = without_nilearn("brain views")
    if missing:
        return missing
    maps = brain_maps(data, study, space, how)
    fsaverage = fsaverage5()
    surf = surface_maps(maps, fsaverage[0])
    prefix = f"{name}: " if name else ""
    files = []
    for which in MAPS:
        label = "prediction accuracy (test r)" if which == "test_r" else "best space per voxel"
        for view, draw in (("glass", plot_glass), ("slices", _plot_slices), ("surface", plot_surface)):
            kwargs = {"surf": surf, "fsaverage": fsaverage} if view == "surface" else {}
            fig = draw(maps, which, title=f"{prefix}{label}, {view} ({space})", **kwargs)
            path = out / f"brain_{view}_{which}.png"
            fig.savefig(path, dpi=110)
            files.append(path.name)
    print(f"brain views ({space}: {how}): {', '.join(files)}")
    return {"space": space, "how": how, "files": files}
