"""The seed's nine ROIs on a real cortex: fsaverage5, both hemispheres, where they are in human cortex.

``p2v simulate --space fsaverage5`` lays its voxels out here instead of on the
flat synthetic sheet of :mod:`synthetic_fmri.layout`. Each ROI gets
``voxels_per_roi`` vertices, half in each hemisphere (the left gets the odd
one), so its size is the volume preset's; distances are geodesic, along the
edges of the midthickness mesh (mean of pial and white, MNI mm).

* **V1, V2, V3**: nested bands around the calcarine sulcus. Its fundus is traced
  as the deepest vertex (FreeSurfer sulcal depth) of the medial occipital
  cortex (|x| < 22 mm, -8 < z < 12 mm) in each 4 mm step of y from the occipital
  pole (y = -98) forward to y = -66, where the calcarine meets the
  parieto-occipital sulcus. V1 is the n vertices nearest that line, V2 the next
  n, V3 the next n: V2 and V3 wrap V1 dorsally and ventrally, as the upper and
  lower field representations do (Wandell, Dumoulin & Brewer 2007, Neuron 56:366;
  Benson et al. 2012, Curr Biol 22:2081).
* **V4, LO, OFA, FFA, EBA, PPA**: grown from the vertex nearest each ROI's group
  location in :data:`CENTROIDS` (MNI mm, left hemisphere; the right mirrors x),
  all six at once, one vertex at a time in turn, each taking its nearest vertex
  not yet taken, so that neighbours (LO, OFA, EBA) share the ground between
  them instead of the first listed taking it all.

The centroids are approximate group locations rounded to the millimetre, taken
from the localiser studies named beside each (where a study reports Talairach
coordinates they are used as MNI: the difference, a few mm, is below an ROI's
size here). They place a synthetic ROI; they are not an atlas.
"""
from __future__ import annotations

import numpy as np

from encoding.surface import HEMIS, Hemisphere, flat_xy, load_mesh
from synthetic_fmri.layout import ROIS, Layout

#: Group locations (MNI mm, left hemisphere; right: x mirrored) of the ROIs grown from a seed vertex.
CENTROIDS = {
    "V4": (-30.0, -80.0, -14.0),  # hV4, ventral occipital (Wang et al. 2015, Cereb Cortex 25:3911)
    "LO": (-44.0, -77.0, -2.0),  # lateral occipital complex (Malach et al. 1995, PNAS 92:8135)
    "OFA": (-40.0, -81.0, -12.0),  # inferior occipital gyrus (Gauthier et al. 2000, J Cogn Neurosci 12:495)
    "FFA": (-40.0, -54.0, -18.0),  # mid-fusiform gyrus (Kanwisher, McDermott & Chun 1997, J Neurosci 17:4302)
    "EBA": (-50.0, -71.0, 4.0),  # lateral occipitotemporal (Downing et al. 2001, Science 293:2470)
    "PPA": (-27.0, -45.0, -9.0),  # parahippocampal gyrus (Epstein & Kanwisher 1998, Nature 392:598)
}
BANDS = ("V1", "V2", "V3")
# The calcarine fundus search: medial occipital box (|x|, z range) and the y steps from the pole forward.
CALCARINE_X = 22.0
CALCARINE_Z = (-8.0, 12.0)
CALCARINE_Y = np.arange(-98.0, -65.0, 4.0)


def edge_graph(hemi: Hemisphere):
    """Sparse (n, n) graph of the mesh's edges, weighted by their midthickness length (mm)."""
    from scipy.sparse import coo_matrix

    f = hemi.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(hemi.midthickness[edges[:, 0]] - hemi.midthickness[edges[:, 1]], axis=1)
    n = len(hemi.midthickness)
    graph = coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    return graph.maximum(graph.T)


def geodesic(graph, sources) -> np.ndarray:
    """Distance (mm along mesh edges) from the nearest of ``sources`` to every vertex."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(graph, directed=False, indices=np.atleast_1d(sources), min_only=True)


def calcarine_fundus(hemi: Hemisphere, side: str) -> np.ndarray:
    """Vertices tracing the calcarine sulcus's fundus, pole first (module docstring)."""
    xyz = hemi.midthickness
    medial = (np.abs(xyz[:, 0]) < CALCARINE_X) & (xyz[:, 2] > CALCARINE_Z[0]) & (xyz[:, 2] < CALCARINE_Z[1])
    medial &= hemi.on_patch
    line = []
    for y in CALCARINE_Y:
        step = np.flatnonzero(medial & (xyz[:, 1] >= y) & (xyz[:, 1] < y + 4.0))
        if step.size:
            line.append(step[np.argmax(hemi.sulc[step])])
    if not line:
        raise ValueError(f"no medial occipital vertices on the {side} hemisphere: is this an fsaverage mesh?")
    return np.array(line)


def _nearest_free(order: np.ndarray, free: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` vertices of ``order`` still free."""
    return order[free[order]][:n]


def _hemisphere_rois(hemi: Hemisphere, side: str, counts: dict[str, int]) -> dict[str, np.ndarray]:
    """Vertex indices of each ROI on one hemisphere (``counts``: ROI -> vertices wanted)."""
    graph = edge_graph(hemi)
    free = hemi.on_patch.copy()  # cut vertices (medial wall) are drawn nowhere on the flatmap: none is used
    out: dict[str, np.ndarray] = {}
    bands = [r for r in BANDS if r in counts]
    if bands:
        order = np.argsort(geodesic(graph, calcarine_fundus(hemi, side)), kind="stable")
        for roi in bands:
            out[roi] = _nearest_free(order, free, counts[roi])
            free[out[roi]] = False
    grown = [r for r in counts if r not in BANDS]
    mirror = 1.0 if side == "left" else -1.0
    orders, taken = {}, {}
    for roi in grown:
        if roi not in CENTROIDS:
            raise ValueError(f"no place on fsaverage for ROI {roi!r} (known: {', '.join(BANDS + tuple(CENTROIDS))})")
        c = np.array(CENTROIDS[roi]) * np.array([mirror, 1.0, 1.0])
        candidates = np.flatnonzero(free)
        seed = candidates[np.argmin(np.linalg.norm(hemi.midthickness[candidates] - c, axis=1))]
        orders[roi] = np.argsort(geodesic(graph, seed), kind="stable")
        taken[roi] = []
    cursor = dict.fromkeys(grown, 0)
    while any(len(taken[r]) < counts[r] for r in grown):
        for roi in grown:  # one vertex each, in turn
            if len(taken[roi]) >= counts[roi]:
                continue
            order = orders[roi]
            while cursor[roi] < len(order) and not free[order[cursor[roi]]]:
                cursor[roi] += 1
            if cursor[roi] == len(order):
                raise ValueError(f"{side} hemisphere has no free vertex left for ROI {roi}")
            v = order[cursor[roi]]
            free[v] = False
            taken[roi].append(v)
    out.update({roi: np.array(taken[roi], dtype=int) for roi in grown})
    return out


def fsaverage_layout(voxels_per_roi: int, rois: tuple[str, ...] = ROIS, mesh: str = "fsaverage5") -> Layout:
    """``voxels_per_roi`` vertices per ROI on ``mesh`` (half per hemisphere): ROI by ROI, left hemisphere first."""
    meshes = load_mesh(mesh)
    per_hemi = {"left": {r: (voxels_per_roi + 1) // 2 for r in rois}, "right": {r: voxels_per_roi // 2 for r in rois}}
    placed = {side: _hemisphere_rois(meshes[side], side, per_hemi[side]) for side in HEMIS}
    roi, hemi, vertex = [], [], []
    for name in rois:  # ROI by ROI, as the sheet lists them: the generator's draws are then the sheet's
        for side in HEMIS:
            roi += [name] * len(placed[side][name])
            hemi += [side] * len(placed[side][name])
            vertex.append(placed[side][name])
    vertex = np.concatenate(vertex).astype(int)
    hemi = np.array(hemi, dtype=object)
    x, y = flat_xy(meshes, hemi, vertex)
    return Layout(roi=np.array(roi, dtype=object), x=x, y=y, ijk=np.zeros((len(vertex), 3), int),
                  volume_shape=(0, 0, 0), hemi=hemi, vertex=vertex, mesh=mesh)
