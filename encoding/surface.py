"""Studies on the cortical surface: vertices instead of voxels, two hemispheres, a named mesh.

A *surface study* is the study directory of :mod:`encoding.study` with

* ``study.json``: ``"mesh"`` names the mesh, one of :data:`MESHES` (FreeSurfer's
  ``fsaverage5``, ``fsaverage6``, ``fsaverage``) or ``"native"`` with
  ``"n_vertices": {"left": n, "right": n}`` (the user's own mesh; imported with its files, it lives in the
  study's ``mesh/``, listed in ``"mesh_files"``: :mod:`encoding.io.native_mesh`);
* ``voxels.tsv``: ``hemi`` (``left``/``right``) and ``vertex`` (0-based index
  into that hemisphere's mesh) where a volume study has ``i, j, k``; ``x, y``
  are the vertex's place on the mesh's *flat* patch (:func:`flat_xy`), so every
  command that draws from x, y works unchanged;
* no ``mask.nii.gz``: per-vertex maps are GIFTI files (:mod:`encoding.io.gifti`).

Flat positions: nilearn's fsaverage5 ``flat`` mesh (the pycortex-style cut and
flattened hemisphere, z = 0 on the patch) in mm (a native mesh: its own flat
surface, or its inflated one seen from the side), the left hemisphere shifted
left and the right one right so that the two occipital poles face each other
across a :data:`HEMI_GAP` mm gap in the middle (pycortex's layout). Vertices
cut out of the patch (the medial wall) take the flat position of their nearest
vertex on the patch (in midthickness mm), so each has a finite x, y.

The meshes come from nilearn (``pip install "pixels2voxels[brain]"``), which
ships fsaverage5 (nothing downloaded); it is imported inside the functions.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from encoding.base.errors import InputError

HEMIS = ("left", "right")
#: Vertices per hemisphere of FreeSurfer's icosahedral template meshes.
MESHES = {"fsaverage5": 10242, "fsaverage6": 40962, "fsaverage": 163842}
NATIVE = "native"
HEMI_GAP = 20.0  # mm between the two hemispheres' flat patches
INSTALL_HINT = 'pip install "pixels2voxels[brain]"'


_LEFT = re.compile(r"(^lh\.)|(\.L\.)|(hemi-L)")
_RIGHT = re.compile(r"(^rh\.)|(\.R\.)|(hemi-R)")


def hemisphere_of(path: Path) -> str:
    """``left`` or ``right`` from a file's name; InputError when the name does not say."""
    name = Path(path).name
    left, right = bool(_LEFT.search(name)), bool(_RIGHT.search(name))
    if left == right:
        raise InputError("cannot tell the hemisphere from the file name: name it lh.* / rh.* (FreeSurfer) or "
                         "*.L.* / *.R.* / *hemi-L* / *hemi-R* (GIFTI, BIDS)", path)
    return "left" if left else "right"


def study_mesh(meta: dict) -> str | None:
    """The mesh a study lives on (``study.json``'s ``"mesh"``), or None for a volume study."""
    mesh = meta.get("mesh")
    return None if mesh is None else str(mesh)


def vertex_counts(meta: dict, where: Path | None = None) -> dict[str, int]:
    """Vertices per hemisphere of the study's mesh; InputError for an unknown mesh."""
    mesh = study_mesh(meta)
    if mesh in MESHES:
        return {h: MESHES[mesh] for h in HEMIS}
    if mesh == NATIVE:
        counts = meta.get("n_vertices")
        if not isinstance(counts, dict) or set(counts) != set(HEMIS):
            raise InputError('mesh "native" needs "n_vertices": {"left": N, "right": N}', where)
        return {h: int(counts[h]) for h in HEMIS}
    raise InputError(f"mesh {mesh!r} is not one of {', '.join(list(MESHES) + [NATIVE])}", where)


def check_surface_voxels(voxels: dict, meta: dict, vox_file: Path, meta_file: Path) -> None:
    """InputError unless every row names a hemisphere and an in-range vertex, each (hemi, vertex) once."""
    counts = vertex_counts(meta, meta_file)
    for column in ("hemi", "vertex"):
        if column not in voxels:
            raise InputError(f"study.json names a mesh but voxels.tsv lacks column {column}", vox_file)
    hemi = np.asarray(voxels["hemi"]).astype(str)
    bad = sorted(set(hemi) - set(HEMIS))
    if bad:
        raise InputError(f"column hemi must be left or right, found {bad[0]!r}", vox_file)
    try:
        vertex = np.asarray(voxels["vertex"]).astype(float)
    except ValueError:
        raise InputError("column vertex must hold integer vertex indices", vox_file) from None
    if len(vertex) and (~np.isfinite(vertex) | (vertex != np.round(vertex))).any():
        raise InputError("column vertex must hold integer vertex indices", vox_file)
    vertex = vertex.astype(int)
    for h in HEMIS:
        on = vertex[hemi == h]
        if len(on) and (on.min() < 0 or on.max() >= counts[h]):
            raise InputError(f"{h} vertices must be 0..{counts[h] - 1} ({meta.get('mesh')}); found "
                             f"{on.min()}..{on.max()}", vox_file)
        if len(np.unique(on)) != len(on):
            raise InputError(f"a {h} vertex is listed twice", vox_file)


# ---------------------------------------------------------------- the meshes (nilearn)


@dataclass(frozen=True)
class Hemisphere:
    """One hemisphere's meshes: midthickness (mm), flat patch, sulcal depth; inflated where drawn from it."""

    midthickness: np.ndarray  # (n, 3) mean of pial and white, MNI mm
    pial: np.ndarray
    white: np.ndarray
    faces: np.ndarray  # (f, 3) of the closed meshes
    flat: np.ndarray  # (n, 2) flat patch positions, mm, before the side-by-side shift
    flat_faces: np.ndarray  # (g, 3) faces of the flat patch (the medial wall is cut out)
    sulc: np.ndarray  # (n,) sulcal depth (positive in sulci)
    inflated: np.ndarray | None = None  # (n, 3) on a native mesh (the templates' inflated views are nilearn's)

    @property
    def on_patch(self) -> np.ndarray:
        """(n,) bool: vertices of the flat patch."""
        used = np.zeros(len(self.flat), bool)
        used[self.flat_faces.ravel()] = True
        return used


@lru_cache(maxsize=2)
def load_mesh(name: str = "fsaverage5") -> dict[str, Hemisphere]:
    """The meshes of ``name`` from nilearn (fsaverage5 ships with it; others are downloaded by nilearn)."""
    if name not in MESHES:
        raise InputError(f"no template mesh {name!r} to draw on (known: {', '.join(MESHES)})")
    try:
        from nilearn import datasets
    except ImportError:
        raise InputError(f"the {name} mesh needs nilearn, which is not installed ({INSTALL_HINT})") from None
    try:
        mesh = datasets.load_fsaverage(name)
        sulcal = datasets.load_fsaverage_data(name, data_type="sulcal")
    except Exception as exc:  # not bundled and no network
        raise InputError(f"nilearn cannot load the {name} mesh ({type(exc).__name__}: {exc})") from None
    out = {}
    for h in HEMIS:
        pial = np.asarray(mesh["pial"].parts[h].coordinates, dtype=float)
        white = np.asarray(mesh["white_matter"].parts[h].coordinates, dtype=float)
        out[h] = Hemisphere(
            midthickness=(pial + white) / 2, pial=pial, white=white,
            faces=np.asarray(mesh["pial"].parts[h].faces, dtype=int),
            flat=np.asarray(mesh["flat"].parts[h].coordinates, dtype=float)[:, :2],
            flat_faces=np.asarray(mesh["flat"].parts[h].faces, dtype=int),
            sulc=np.asarray(sulcal.data.parts[h], dtype=float),
        )
    return out


def flat_offsets(mesh: dict[str, Hemisphere]) -> dict[str, float]:
    """x shift of each hemisphere's patch: left patch ends HEMI_GAP/2 left of 0, right begins HEMI_GAP/2 right."""
    left = mesh["left"].flat[mesh["left"].on_patch, 0]
    right = mesh["right"].flat[mesh["right"].on_patch, 0]
    return {"left": -HEMI_GAP / 2 - float(left.max()), "right": HEMI_GAP / 2 - float(right.min())}


def flat_xy(mesh: dict[str, Hemisphere], hemi: np.ndarray, vertex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Side-by-side flat position (x, y) in mm of each (hemi, vertex); cut vertices at their nearest patch vertex."""
    from scipy.spatial import cKDTree

    hemi, vertex = np.asarray(hemi).astype(str), np.asarray(vertex).astype(int)
    x, y = np.zeros(len(vertex)), np.zeros(len(vertex))
    shift = flat_offsets(mesh)
    for h in HEMIS:
        rows = np.flatnonzero(hemi == h)
        if not rows.size:
            continue
        m = mesh[h]
        patch = np.flatnonzero(m.on_patch)
        stand_in = np.arange(len(m.flat))
        cut = np.flatnonzero(~m.on_patch)
        if cut.size:
            stand_in[cut] = patch[cKDTree(m.midthickness[patch]).query(m.midthickness[cut])[1]]
        at = m.flat[stand_in[vertex[rows]]]
        x[rows], y[rows] = at[:, 0] + shift[h], at[:, 1]
    return x, y
