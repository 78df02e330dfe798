"""A fit's accuracy and best-layer maps on a real cortex: the fsaverage flat patch (the seed's Figs 9.2/9.3 as
pycortex draws them) and the inflated surface.

What is drawn is the flatmaps' (:mod:`encoding.flatmap`): test r on
:data:`~encoding.viz.colours.ACCURACY_CMAP`; the best space in its layer colour,
opacity ``test r / r_cutoff`` and opaque where significant; failing vertices
:data:`~encoding.viz.colours.NOT_FITTED_GREY`. Both hemispheres lie side by side
on the flat patches of :mod:`encoding.surface` (occipital poles in the middle),
over the cortex's sulcal depth in two light greys (sulci darker).

Each vertex is drawn as its *dual cell*: in every flat triangle around it, the
quadrilateral from the vertex to the two edge midpoints and the triangle's
centroid. The cells tile the patch, so a vertex's colour lies exactly at its
flat position, and an ROI's outline is the cells' boundary: in each triangle,
the midpoint-to-centroid segments between corners of different ROIs (and the
half-edges along the patch's cut). Labels sit on each hemisphere's ROI vertex
nearest the ROI's centroid there.

Two sources: a surface study's own vertices (:func:`study_cortex`), and an MNI152
volume study projected onto fsaverage5 (:func:`projected_cortex`, nilearn's
``vol_to_surf`` between the white and pial surfaces, as :mod:`encoding.viz.volume_views`).
A study on its own ("native") mesh is drawn on that mesh, read from the study
(:func:`write_native_cortex`): its flat surface where it has one, its inflated
surface always.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoding.surface import HEMIS, NATIVE, Hemisphere, flat_offsets

from .colours import accuracy_colors, accuracy_vmax, layer_colors
from .flatmap_data import FlatmapData
from .flatmaps import roi_label_positions

SULCUS_GREY, GYRUS_GREY = 0.80, 0.92
# Projection: a vertex shows a voxel map where at least this share of its white-to-pial line lies in study voxels.
PROJECTION_MIN_WEIGHT = 0.25
FLAT_MAPS = {"test_r": "flat_accuracy", "best_space": "flat_best_layer"}


@dataclass
class CortexData:
    """The flatmap's data on mesh vertices: one entry per drawn vertex (``data``), with its hemisphere and index."""

    data: FlatmapData  # x, y are the side-by-side flat positions
    hemi: np.ndarray  # (V,) str
    vertex: np.ndarray  # (V,) int
    mesh: str
    source: str  # "surface study" or how the volume was projected


def study_cortex(data: FlatmapData, hemi, vertex, mesh: str) -> CortexData:
    """A surface study's flatmap data (``x, y`` already the flat positions of :func:`encoding.surface.flat_xy`)."""
    return CortexData(data, np.asarray(hemi).astype(str), np.asarray(vertex).astype(int), mesh, "surface study")


# ---------------------------------------------------------------- drawing


def dual_cells(hemi: Hemisphere, shift: float, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corner quadrilaterals (q, 4, 2) of ``vertices``' dual cells on the flat patch, and the vertex of each."""
    faces = hemi.flat_faces
    p = hemi.flat + np.array([shift, 0.0])
    wanted = np.zeros(len(p), bool)
    wanted[vertices] = True
    quads, owner = [], []
    centroid = p[faces].mean(axis=1)
    for k in range(3):
        a, b, c = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        keep = wanted[a]
        quads.append(np.stack([p[a], (p[a] + p[b]) / 2, centroid, (p[a] + p[c]) / 2], axis=1)[keep])
        owner.append(a[keep])
    return np.concatenate(quads), np.concatenate(owner)


def _roi_boundaries(hemi: Hemisphere, shift: float, label: np.ndarray) -> np.ndarray:
    """Segments (s, 2, 2) outlining each labelled region's dual cells (``label``: per vertex, "" = none)."""
    faces = hemi.flat_faces
    p = hemi.flat + np.array([shift, 0.0])
    centroid = p[faces].mean(axis=1)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, index, count = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    on_cut = count[index.ravel()] == 1
    segments = []
    n = len(faces)
    for k in range(3):
        a, b = faces[:, k], faces[:, (k + 1) % 3]
        mid = (p[a] + p[b]) / 2
        differ = (label[a] != label[b]) & ((label[a] != "") | (label[b] != ""))
        segments.append(np.stack([mid, centroid], axis=1)[differ])
        cut = on_cut[k * n:(k + 1) * n]
        for end in (a, b):
            along = cut & (label[end] != "")
            segments.append(np.stack([p[end], mid], axis=1)[along])
    return np.concatenate(segments)


def _label_spots(hemi: Hemisphere, vertex, roi, x, y, rois: list[str], share: float = 0.25) -> list:
    """(name, (x, y)) for each piece of an ROI on the flat patch holding at least ``share`` of its vertices.

    The patch is cut along the calcarine, so V1-V3 fall in two pieces (upper and lower bank): each gets its name,
    at its vertex nearest the piece's centroid.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = hemi.flat_faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    spots = []
    for name in rois:
        inside = np.flatnonzero(roi == name)
        if not inside.size:
            continue
        local = np.full(len(hemi.flat), -1)
        local[vertex[inside]] = np.arange(inside.size)
        keep = (local[edges[:, 0]] >= 0) & (local[edges[:, 1]] >= 0)
        a, b = local[edges[keep, 0]], local[edges[keep, 1]]
        graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(inside.size, inside.size))
        _, piece = connected_components(graph, directed=False)
        for k in np.unique(piece):
            members = inside[piece == k]
            if members.size < share * inside.size:
                continue
            spot = roi_label_positions(x[members], y[members], roi[members], [name])[name]
            spots.append((name, spot))
    return spots


def _draw_cortex(ax, cortex: CortexData, colors: np.ndarray, mesh: dict[str, Hemisphere]) -> None:
    """Sulcal background, the drawn vertices' cells in ``colors``, ROI outlines and names, on ``ax``."""
    from matplotlib import patheffects
    from matplotlib.collections import LineCollection, PolyCollection

    shift = flat_offsets(mesh)
    halo = [patheffects.withStroke(linewidth=3, foreground="white")]
    data = cortex.data
    for h in HEMIS:
        m = mesh[h]
        triangles = m.flat[m.flat_faces] + np.array([shift[h], 0.0])
        sulcal = m.sulc[m.flat_faces].mean(axis=1) > 0
        grey = np.where(sulcal, SULCUS_GREY, GYRUS_GREY)
        ax.add_collection(PolyCollection(triangles, facecolors=np.column_stack([grey, grey, grey, np.ones_like(grey)]),
                                         edgecolors="none", rasterized=True))
        rows = np.flatnonzero(cortex.hemi == h)
        if not rows.size:
            continue
        color_of = np.zeros((len(m.flat), 4))
        color_of[cortex.vertex[rows]] = colors[rows]
        quads, owner = dual_cells(m, shift[h], cortex.vertex[rows])
        ax.add_collection(PolyCollection(quads, facecolors=color_of[owner], edgecolors="none", rasterized=True))
        label = np.full(len(m.flat), "", dtype=object)
        label[cortex.vertex[rows]] = data.roi[rows]
        ax.add_collection(LineCollection(_roi_boundaries(m, shift[h], label), colors="black", linewidths=0.5))
        for name, (lx, ly) in _label_spots(m, cortex.vertex[rows], data.roi[rows], data.x[rows], data.y[rows],
                                          data.rois):
            ax.text(lx, ly, name, ha="center", va="center", fontsize=8, fontweight="bold", path_effects=halo)
    extent = np.concatenate([mesh[h].flat[mesh[h].on_patch] + np.array([shift[h], 0.0]) for h in HEMIS])
    ax.set_xlim(extent[:, 0].min() - 5, extent[:, 0].max() + 5)
    ax.set_ylim(extent[:, 1].min() - 5, extent[:, 1].max() + 5)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_label("cortex flat")  # a reader (or test) finds the map's axes by it


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 5.2), constrained_layout=True)
    return fig, fig.add_subplot()


def _plot_cortex_accuracy(cortex: CortexData, mesh: dict[str, Hemisphere], title: str = ""):
    """Figure: test r on the flat cortex (Fig. 9.2); grey where not fitted."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    from .colours import ACCURACY_CMAP, NOT_FITTED_GREY

    data = cortex.data
    vmax = accuracy_vmax(data.test_r)
    fig, ax = _figure()
    _draw_cortex(ax, cortex, accuracy_colors(data.test_r, data.stationary, vmax), mesh)
    bar = fig.colorbar(ScalarMappable(Normalize(0.0, vmax), matplotlib.colormaps[ACCURACY_CMAP]), ax=ax, shrink=0.7,
                       pad=0.01)
    bar.set_label("prediction accuracy (test r)")
    if np.isfinite(data.r_cutoff) and data.r_cutoff < vmax:
        bar.ax.axhline(data.r_cutoff, color="white", linewidth=1.5)
    ax.legend(handles=[Patch(color=NOT_FITTED_GREY, label="not fitted (failed stationarity filter)")],
              loc="upper left", bbox_to_anchor=(0, 0), frameon=False, fontsize=8)
    fig.suptitle(title or f"Prediction accuracy on {cortex.mesh}", fontsize=12)
    return fig


def plot_cortex_layer(cortex: CortexData, mesh: dict[str, Hemisphere], title: str = ""):
    """Figure: best space per vertex on the flat cortex (Fig. 9.3), opacity = accuracy, opaque = significant."""
    from .flatmaps import layer_legend

    data = cortex.data
    fig, ax = _figure()
    _draw_cortex(ax, cortex, layer_colors(data), mesh)
    layer_legend(ax, data, "vertices", anchor=1.0)
    fig.suptitle(f"{title or f'Best layer per vertex on {cortex.mesh}'}\n(opacity = "
                 f"test r / {data.r_cutoff:.3f}, opaque = significant)", fontsize=12)
    return fig


# ---------------------------------------------------------------- an MNI152 volume study on fsaverage5


def projected_cortex(data: FlatmapData, study, mesh: dict[str, Hemisphere], how: str = "") -> CortexData:
    """An MNI152 volume study's flatmap data carried onto the fsaverage5 vertices.

    Per vertex, linear ``vol_to_surf`` samples between its white and pial points of the study-voxel indicator
    ``w``, the fitted indicator, ``r * fitted``, each space's and each ROI's indicator. A vertex is drawn where
    ``w >= PROJECTION_MIN_WEIGHT``; it is fitted where fitted voxels hold at least half that weight; its r is
    their weighted mean, its best space and ROI the ones of largest weight, significant where that r passes
    the fit's cutoff.
    """
    import nibabel as nib
    from nilearn import surface

    ijk = tuple(np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"]))
    shape, affine = tuple(study.mask.shape[:3]), np.asarray(study.mask.affine)
    fitted = np.asarray(data.stationary, bool)
    channels = [np.ones(len(fitted)), fitted.astype(float), np.where(fitted, np.nan_to_num(data.test_r), 0.0)]
    channels += [(data.best_space == s) & fitted for s in data.spaces]
    channels += [data.roi == r for r in data.rois]
    stack = np.zeros(shape + (len(channels),), np.float32)
    for k, values in enumerate(channels):
        stack[ijk + (np.full(len(fitted), k),)] = np.asarray(values, dtype=np.float32)
    image = nib.Nifti1Image(stack, affine)
    shift = flat_offsets(mesh)
    parts = {key: [] for key in ("hemi", "vertex", "x", "y", "roi", "r", "fitted", "best")}
    n_spaces = len(data.spaces)
    for h in HEMIS:
        m = mesh[h]
        sampled = surface.vol_to_surf(image, surface.InMemoryMesh(m.pial, m.faces),
                                      inner_mesh=surface.InMemoryMesh(m.white, m.faces), interpolation="linear")
        sampled = np.nan_to_num(np.asarray(sampled, dtype=float))
        weight = sampled[:, 0]
        shown = np.flatnonzero((weight >= PROJECTION_MIN_WEIGHT) & m.on_patch)
        s = sampled[shown]
        is_fitted = s[:, 1] >= 0.5 * s[:, 0]
        parts["hemi"].append(np.full(len(shown), h, dtype=object))
        parts["vertex"].append(shown)
        parts["x"].append(m.flat[shown, 0] + shift[h])
        parts["y"].append(m.flat[shown, 1])
        parts["roi"].append(np.array(data.rois, dtype=object)[np.argmax(s[:, 3 + n_spaces:], axis=1)]
                            if data.rois else np.full(len(shown), "", dtype=object))
        parts["r"].append(np.where(is_fitted, s[:, 2] / np.maximum(s[:, 1], 1e-12), np.nan))
        parts["fitted"].append(is_fitted)
        best = (np.array(data.spaces, dtype=object)[np.argmax(s[:, 3:3 + n_spaces], axis=1)] if n_spaces
                else np.full(len(shown), "", dtype=object))
        parts["best"].append(np.where(is_fitted, best, ""))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    projected = FlatmapData(x=cat["x"], y=cat["y"], roi=cat["roi"], rois=list(data.rois), test_r=cat["r"],
                            stationary=cat["fitted"], significant=cat["fitted"] & (np.nan_to_num(cat["r"]) >= data.r_cutoff),
                            best_space=cat["best"].astype(object), spaces=list(data.spaces), r_cutoff=data.r_cutoff)
    return CortexData(projected, cat["hemi"].astype(str), cat["vertex"].astype(int), "fsaverage5",
                      f"MNI152 volume projected by nilearn vol_to_surf (white to pial, linear){'; ' + how if how else ''}")


# ---------------------------------------------------------------- inflated views and the job's files


def _inflated_values(cortex: CortexData, n_vertices: dict[str, int]) -> dict[str, dict[str, np.ndarray]]:
    """Per hemisphere, per mesh vertex: ``test_r`` (NaN where not drawn) and ``best_space`` (code, 0 = none)."""
    data = cortex.data
    codes = {s: k + 1 for k, s in enumerate(data.spaces)}
    out = {}
    for h in HEMIS:
        rows = np.flatnonzero((cortex.hemi == h) & data.stationary)
        r = np.full(n_vertices[h], np.nan)
        best = np.zeros(n_vertices[h], np.int16)
        r[cortex.vertex[rows]] = data.test_r[rows]
        best[cortex.vertex[rows]] = [codes.get(s, 0) for s in data.best_space[rows]]
        out[h] = {"test_r": r, "best_space": best}
    return out


def _inflated_surfaces(mesh: dict[str, Hemisphere]):
    """The (meshes, sulcal depth) pair :func:`encoding.viz.volume_views.plot_surface` takes, from our inflated surfaces."""
    from nilearn.surface import InMemoryMesh, PolyMesh, SurfaceImage

    inflated = PolyMesh(**{h: InMemoryMesh(mesh[h].inflated, mesh[h].faces) for h in HEMIS})
    return {"inflated": inflated}, SurfaceImage(inflated, {h: np.asarray(mesh[h].sulc, float) for h in HEMIS})


def _write_cortex_figures(cortex: CortexData, mesh: dict[str, Hemisphere], out: str | Path, name: str = "",
                         flat: bool = True, inflated: bool = True) -> list[str]:
    """``flat_accuracy`` and ``flat_best_layer`` (PNG, SVG) and ``inflated_{test_r,best_space}.png`` into ``out``.

    The inflated views are drawn on the hemispheres' own ``inflated`` surfaces where they have them (a native
    mesh), else on nilearn's fsaverage5.
    """
    from . import volume_views as brain

    out = Path(out)
    prefix = f"{name}: " if name else ""
    on = "the native mesh" if cortex.mesh == NATIVE else cortex.mesh
    files = []
    flatmaps = (("flat_accuracy", _plot_cortex_accuracy, "prediction accuracy (test r)"),
                ("flat_best_layer", plot_cortex_layer, "best space per vertex"))
    for stem, draw, label in flatmaps if flat else ():
        fig = draw(cortex, mesh, title=f"{prefix}{label} on {on} (left | right hemisphere)")
        for ext in ("png", "svg"):
            fig.savefig(out / f"{stem}.{ext}", dpi=150)
            files.append(f"{stem}.{ext}")
    if not inflated:
        return files
    data = cortex.data
    surf = _inflated_values(cortex, {h: len(mesh[h].flat) for h in HEMIS})
    maps = brain.BrainMaps(space=cortex.mesh, how=cortex.source, test_r=None, best_space=None, drawn=data.stationary,
                           spaces=list(data.spaces), vmax=accuracy_vmax(data.test_r))
    fsaverage = _inflated_surfaces(mesh) if mesh["left"].inflated is not None else brain.fsaverage5()
    for which in brain.MAPS:
        fig = brain.plot_surface(maps, which, surf=surf, fsaverage=fsaverage,
                                 title=f"{prefix}{'test r' if which == 'test_r' else 'best space'} on the inflated "
                                       f"{cortex.mesh} surface")
        fig.savefig(out / f"inflated_{which}.png", dpi=110)
        files.append(f"inflated_{which}.png")
    return files


def write_flat_cortex(data: FlatmapData, study, out: str | Path, name: str = "") -> dict:
    """The cortex figures of a surface study on fsaverage5 or of an MNI152 volume study projected there; a study on
    its own mesh is drawn there (:func:`write_native_cortex`).

    Returns what to record in ``figures.json``: ``{"mesh", "source", "files", "n_vertices"}``, or
    ``{"skipped": reason}`` (printed, unless the study is a volume study outside MNI152).
    """
    from encoding.surface import load_mesh
    from . import volume_views as brain

    if study.mesh is None:
        space, how = brain.standard_space(study)
        if space is None:
            return {"skipped": f"not a surface study, and not MNI152 ({how})"}
    elif study.mesh == NATIVE and study.metadata.get("mesh_files"):
        return write_native_cortex(data, study, out, name=name)
    elif study.mesh != "fsaverage5":
        reason = f"cortex flatmaps are drawn on fsaverage5; this study is on {study.mesh}"
        if study.mesh == NATIVE:
            reason += ' with no "mesh_files" in study.json (p2v import --surface native --mesh-files copies them in)'
        print(f"cortex flatmaps skipped: {reason}")
        return {"skipped": reason}
    missing = brain.without_nilearn("cortex flatmaps")
    if missing:
        return missing
    mesh = load_mesh("fsaverage5")
    if study.mesh is not None:
        cortex = study_cortex(data, study.voxels["hemi"], study.voxels["vertex"], study.mesh)
    else:
        cortex = projected_cortex(data, study, mesh, how)
    files = _write_cortex_figures(cortex, mesh, out, name=name)
    print(f"cortex flatmaps ({cortex.source}): {', '.join(files)}")
    return {"mesh": cortex.mesh, "source": cortex.source, "files": files, "n_vertices": int(len(cortex.vertex))}


def write_native_cortex(data: FlatmapData, study, out: str | Path, name: str = "") -> dict:
    """The cortex figures of a study on its own mesh (``study.json``'s ``"mesh_files"``).

    The flatmaps where the mesh has a flat surface (else one line says they were skipped, and why), the inflated
    views where nilearn is installed (else one line); figures.json's record as :func:`write_flat_cortex`'s, with
    ``flat_skipped`` / ``inflated_skipped`` where either was.
    """
    from encoding.io.native_mesh import load_native_mesh
    from . import volume_views as brain

    native = load_native_mesh(study)
    cortex = study_cortex(data, study.voxels["hemi"], study.voxels["vertex"], NATIVE)
    record = {"mesh": NATIVE, "source": cortex.source}
    if not native.has_flat:
        reason = ("the study's native mesh has no flat surface (give one to p2v import --mesh-files: "
                  "*.flat.surf.gii at z = 0, or a FreeSurfer flat patch)")
        print(f"cortex flatmap skipped: {reason}")
        record["flat_skipped"] = reason
    missing = brain.without_nilearn("inflated views")
    if missing:
        record["inflated_skipped"] = missing["skipped"]
    files = _write_cortex_figures(cortex, native.hemispheres, out, name=name, flat=native.has_flat,
                                 inflated=not missing)
    if files:
        print(f"cortex figures ({cortex.source}, native mesh): {', '.join(files)}")
    return record | {"files": files, "n_vertices": int(len(cortex.vertex))}
