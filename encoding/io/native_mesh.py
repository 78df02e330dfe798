"""A study on the user's own mesh (``p2v import --surface native --mesh-files ...``): its files read and checked,
copied into the study, read back for the figures.

Each file holds one surface of one hemisphere; both are read from its name. The hemisphere as for betas
(:func:`encoding.surface.hemisphere_of`: ``lh.``/``rh.``, ``.L.``/``.R.``, ``hemi-L``/``hemi-R``), the kind from
a word of the name (split at ``.``, ``_``, ``-``):

* ``midthickness`` (FreeSurfer's ``graymid`` too), ``pial``, ``white``: the cortex in mm; each hemisphere needs
  a midthickness or a pial surface;
* ``inflated`` (HCP's ``very_inflated`` too): needed, for the inflated views;
* ``flat`` (optional, both hemispheres or neither): a GIFTI surface whose patch (the vertices its faces use)
  lies at z = 0, or a FreeSurfer flat patch (a name with ``patch``, e.g. ``lh.full.flat.patch.3d``; FreeSurfer's
  binary patch format holds vertices only, so the patch's faces are the closed mesh's faces with all three
  corners on it);
* ``sulc`` (optional): sulcal depth, FreeSurfer ``lh.sulc`` or a GIFTI ``.shape.gii``.

A ``.gii`` file is read as GIFTI, any other as FreeSurfer geometry (``nibabel.freesurfer.read_geometry``;
``read_morph_data`` for sulc). All of it is cheap, so :func:`read_native_mesh` checks it all before the import
reads a beta, each failure one line naming the file: hemisphere and kind in every name, no surface given twice,
both hemispheres, the kinds each needs, a hemisphere's files of one vertex count and (closed surfaces) one
triangulation, face and patch indices in range, a flat surface flat.

A hemisphere becomes the :class:`~encoding.surface.Hemisphere` of the templates: midthickness as given, else
the mean of pial and white, else the pial; pial and white as given, else the midthickness; ``sulc`` as given,
else :func:`sulcal_proxy` (a curvature stand-in, not FreeSurfer's depth). Without a flat surface, ``flat`` is
the inflated surface seen from the side (:func:`side_view`) over the closed mesh's faces: positions for
``voxels.tsv``'s x, y, not a patch to draw (:attr:`NativeMesh.has_flat` is False).

In the study the mesh is GIFTI, ``mesh/<lh|rh>.<kind>.surf.gii`` (sulc ``.shape.gii``; the flat one with every
vertex, z = 0, and the patch's faces), listed in ``study.json``'s ``"mesh_files"`` (:func:`write_native_mesh`),
and read back by the same reader (:func:`load_native_mesh`), so the study stands alone.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.base.errors import InputError
from encoding.surface import HEMIS, Hemisphere, hemisphere_of

KINDS = ("midthickness", "pial", "white", "inflated", "flat", "sulc")
ALIASES = {"graymid": "midthickness"}
CLOSED = ("midthickness", "pial", "white", "inflated")
PREFIX = {"left": "lh", "right": "rh"}
GEOMETRIC_TYPE = {"midthickness": "Anatomical", "pial": "Anatomical", "white": "Anatomical",
                  "inflated": "Inflated", "flat": "Flat"}
FLAT_TOLERANCE = 0.01  # a flat patch's z may span at most this share of its x, y extent
SULC_SMOOTHING = 5  # neighbour averages of the curvature proxy (on fsaverage5 its sign is sulc's at 83% of vertices)


@dataclass(frozen=True)
class MeshFile:
    """One file of ``--mesh-files``: its hemisphere and the kind of surface it holds, from its name."""

    path: Path
    hemi: str
    kind: str
    patch: bool = False  # a FreeSurfer flat patch, not a surface


@dataclass(frozen=True)
class NativeMesh:
    """The user's mesh, read and checked: a Hemisphere each, and the kinds of surface each was given."""

    hemispheres: dict[str, Hemisphere]
    given: dict[str, tuple[str, ...]]

    @property
    def n_vertices(self) -> dict[str, int]:
        return {h: len(self.hemispheres[h].midthickness) for h in HEMIS}

    @property
    def has_flat(self) -> bool:
        """True where a flat surface was given (for both hemispheres: one alone is refused)."""
        return all("flat" in self.given[h] for h in HEMIS)


def mesh_file(path: str | Path) -> MeshFile:
    """A mesh file's hemisphere and kind from its name; InputError where the name does not say or the file is missing."""
    path = Path(path)
    hemi = hemisphere_of(path)
    words = {ALIASES.get(w, w) for w in re.split(r"[._-]", path.name.lower())}
    kinds = [k for k in KINDS if k in words]
    if len(kinds) != 1:
        said = f"names {' and '.join(kinds)}" if kinds else "no kind"
        raise InputError(f"cannot tell which surface this is from its name ({said}): name it with one of "
                         f"{', '.join(KINDS)}, e.g. lh.pial, lh.inflated, *.L.flat.surf.gii", path)
    if not path.is_file():
        raise InputError("file is missing", path)
    patch = "patch" in words and not path.name.lower().endswith(".gii")
    return MeshFile(path, hemi, kinds[0], patch)


# ---------------------------------------------------------------- reading one file


def _read_surface(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(coordinates (n, 3), faces (f, 3)) of a GIFTI or FreeSurfer surface, faces checked in range."""
    import nibabel as nib

    try:
        if path.name.lower().endswith(".gii"):
            image = nib.load(path)
            points = image.get_arrays_from_intent("NIFTI_INTENT_POINTSET")
            triangles = image.get_arrays_from_intent("NIFTI_INTENT_TRIANGLE")
            if not points or not triangles:
                raise InputError("holds no pointset and triangle arrays: not a GIFTI surface", path)
            coordinates, faces = points[0].data, triangles[0].data
        else:
            coordinates, faces = nib.freesurfer.read_geometry(path)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"cannot be read as a surface, GIFTI or FreeSurfer ({type(exc).__name__}: {exc})",
                         path) from None
    coordinates, faces = np.asarray(coordinates, dtype=float), np.asarray(faces)
    if coordinates.ndim != 2 or coordinates.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"coordinates {coordinates.shape} and faces {faces.shape} are not (n, 3) and (f, 3)", path)
    n = len(coordinates)
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise InputError(f"face indices {faces.min()}..{faces.max()} fall outside its {n} vertices (0..{n - 1})",
                         path)
    return coordinates, faces.astype(int)


def read_patch(path: Path, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertex indices (p,), x y z (p, 3)) of a FreeSurfer binary patch; InputError where an index is off the mesh.

    The format (FreeSurfer's ``read_patch.m``): big-endian int32 -1 and the point count, then per point an int32
    index (1-based; negated minus one on the patch's border) and x, y, z as float32.
    """
    raw = path.read_bytes()
    header = np.frombuffer(raw[:8], dtype=">i4") if len(raw) >= 8 else np.zeros(0)
    if len(header) != 2 or header[0] != -1 or (len(raw) - 8) % 16:
        raise InputError("is not a FreeSurfer binary patch (header -1, then 16 bytes a point)", path)
    points = np.frombuffer(raw[8:], dtype=[("index", ">i4"), ("xyz", ">f4", (3,))])
    if len(points) != header[1]:
        raise InputError(f"holds {len(points)} points, its header says {header[1]}", path)
    index = points["index"].astype(int)
    vertex = np.where(index < 0, -index - 1, index - 1)
    if len(vertex) and (vertex.min() < 0 or vertex.max() >= n_vertices):
        raise InputError(f"patch vertex indices {vertex.min()}..{vertex.max()} fall outside the mesh's 0..{n_vertices - 1}",
                         path)
    return vertex, points["xyz"].astype(float)


def _read_values(path: Path) -> np.ndarray:
    """A per-vertex map (sulcal depth): FreeSurfer morphometry, or a GIFTI of one array."""
    import nibabel as nib

    if path.name.lower().endswith(".gii"):
        from .gifti import read_gifti

        values = read_gifti(path)
    else:
        try:
            values = nib.freesurfer.read_morph_data(path)
        except Exception as exc:
            raise InputError(f"cannot be read as FreeSurfer morphometry ({type(exc).__name__}: {exc})", path) from None
    values = np.asarray(values, dtype=float)
    if values.ndim != 1:
        raise InputError(f"holds values of shape {values.shape}, expected one per vertex", path)
    return values


# ---------------------------------------------------------------- a hemisphere


def _neighbour_mean(faces: np.ndarray, n: int):
    """The (n, n) sparse operator averaging each vertex's edge neighbours."""
    from scipy.sparse import coo_matrix, diags

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adjacency = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(float)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return diags(1.0 / np.maximum(degree, 1.0)) @ adjacency


def sulcal_proxy(coordinates: np.ndarray, faces: np.ndarray, smoothing: int = SULC_SMOOTHING) -> np.ndarray:
    """A stand-in for sulcal depth where none was given, positive in sulci: a curvature proxy, not a depth.

    Per vertex, the umbrella Laplacian (its neighbours' mean minus the vertex) along the outward vertex normal
    (positive in a valley), then ``smoothing`` neighbour averages, less its median (a brain is convex as a whole:
    half its vertices count as sulcal, as in FreeSurfer's sulc); mm, but only its sign is drawn (the grey
    underlay of the flatmap and inflated views).
    """
    average = _neighbour_mean(faces, len(coordinates))
    corners = coordinates[faces]
    face_normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # area-weighted
    normal = np.zeros_like(coordinates)
    for k in range(3):
        np.add.at(normal, faces[:, k], face_normal)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    if ((coordinates - coordinates.mean(axis=0)) * normal).sum() < 0:  # faces wound inwards
        normal = -normal
    curvature = ((average @ coordinates - coordinates) * normal).sum(axis=1)
    for _ in range(smoothing):
        curvature = average @ curvature
    return curvature - np.median(curvature)


def side_view(inflated: np.ndarray, hemi: str) -> np.ndarray:
    """(n, 2) positions of the inflated surface seen from the side: (-y, z) left, (y, z) right (occipital inward)."""
    return np.column_stack([-inflated[:, 1] if hemi == "left" else inflated[:, 1], inflated[:, 2]])


def _flat(file: MeshFile, coordinates: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flat (n, 2), patch faces) from a flat file; InputError where its patch is not flat or holds no face."""
    n = len(coordinates)
    if file.patch:
        vertex, xyz = read_patch(file.path, n)
        flat = np.zeros((n, 3))
        flat[vertex] = xyz
        inside = np.zeros(n, bool)
        inside[vertex] = True
        patch_faces = faces[inside[faces].all(axis=1)]
    else:
        flat, patch_faces = _read_surface(file.path)
        if len(flat) != n:
            raise InputError(f"has {len(flat)} vertices, the hemisphere's other surfaces {n}", file.path)
    if not len(patch_faces):
        raise InputError("its flat patch holds no face of the mesh", file.path)
    on = flat[np.unique(patch_faces)]
    extent = max(np.ptp(on[:, 0]), np.ptp(on[:, 1]))
    if np.ptp(on[:, 2]) > FLAT_TOLERANCE * extent:
        raise InputError(f"is not flat: its patch spans {np.ptp(on[:, 2]):.3g} mm in z, {extent:.3g} mm in x, y "
                         "(a flat surface has z = 0)", file.path)
    return flat[:, :2], patch_faces


def _read_hemisphere(files: dict[str, MeshFile]) -> Hemisphere:
    """One hemisphere's files (kind -> file) as a Hemisphere (module docstring); InputError for any bad file."""
    reference = files.get("midthickness") or files["pial"]
    coordinates, faces = _read_surface(reference.path)
    n = len(coordinates)
    surfaces = {}
    for kind in CLOSED:
        if kind not in files:
            continue
        at, its_faces = (coordinates, faces) if files[kind] is reference else _read_surface(files[kind].path)
        if len(at) != n:
            raise InputError(f"has {len(at)} vertices, {reference.path.name} has {n}", files[kind].path)
        if not np.array_equal(its_faces, faces):
            raise InputError(f"its faces are not those of {reference.path.name}: the surfaces of a hemisphere share "
                             "one triangulation", files[kind].path)
        surfaces[kind] = at
    if "flat" in files:
        flat, flat_faces = _flat(files["flat"], coordinates, faces)
    else:
        flat, flat_faces = side_view(surfaces["inflated"], reference.hemi), faces
    if "sulc" in files:
        sulc = _read_values(files["sulc"].path)
        if len(sulc) != n:
            raise InputError(f"has {len(sulc)} values, {reference.path.name} has {n} vertices", files["sulc"].path)
    pial = surfaces.get("pial", surfaces.get("midthickness"))
    white = surfaces.get("white", surfaces.get("midthickness", pial))
    midthickness = surfaces.get("midthickness", (pial + white) / 2 if "white" in surfaces else pial)
    if "sulc" not in files:
        sulc = sulcal_proxy(midthickness, faces)
    return Hemisphere(midthickness=midthickness, pial=pial, white=white, faces=faces, flat=flat,
                      flat_faces=flat_faces, sulc=sulc, inflated=surfaces["inflated"])


def read_native_mesh(paths: Sequence[str | Path]) -> NativeMesh:
    """``--mesh-files`` as a checked NativeMesh (module docstring); InputError, one line, for any bad hand-over."""
    if not paths:
        raise InputError("--surface native needs --mesh-files: per hemisphere a midthickness or pial surface and an "
                         "inflated one (lh.pial lh.inflated rh.pial rh.inflated), optionally flat and sulc")
    by_hemi = {h: {} for h in HEMIS}
    for path in paths:
        file = mesh_file(path)
        if file.kind in by_hemi[file.hemi]:
            raise InputError(f"a second {file.hemi} {file.kind} surface (the first: "
                             f"{by_hemi[file.hemi][file.kind].path.name})", file.path)
        by_hemi[file.hemi][file.kind] = file
    for h in HEMIS:
        if not by_hemi[h]:
            raise InputError(f"no {h}-hemisphere mesh files among {', '.join(Path(p).name for p in paths)}")
        if "inflated" not in by_hemi[h] or not {"midthickness", "pial"} & set(by_hemi[h]):
            raise InputError(f"the {h} hemisphere needs a midthickness or pial surface and an inflated one; given: "
                             f"{', '.join(f.path.name for f in by_hemi[h].values())}")
    flat = [h for h in HEMIS if "flat" in by_hemi[h]]
    if len(flat) == 1:
        other = "right" if flat[0] == "left" else "left"
        raise InputError(f"a flat surface for the {flat[0]} hemisphere but none for the {other}: give both or neither",
                         by_hemi[flat[0]]["flat"].path)
    return NativeMesh({h: _read_hemisphere(by_hemi[h]) for h in HEMIS},
                      {h: tuple(k for k in KINDS if k in by_hemi[h]) for h in HEMIS})


# ---------------------------------------------------------------- in the study


def native_mesh_files(mesh: NativeMesh) -> dict[str, dict[str, str]]:
    """``study.json``'s ``"mesh_files"``: per hemisphere, per kind given, its GIFTI's path in the study."""
    return {h: {k: f"mesh/{PREFIX[h]}.{k}.{'shape' if k == 'sulc' else 'surf'}.gii" for k in mesh.given[h]}
            for h in HEMIS}


def write_native_mesh(mesh: NativeMesh, study_dir: str | Path) -> dict[str, dict[str, str]]:
    """Write the given surfaces as GIFTI into ``study_dir/mesh`` (:func:`native_mesh_files`); returns those paths."""
    import nibabel as nib

    from .gifti import STRUCTURE

    files = native_mesh_files(mesh)
    (Path(study_dir) / "mesh").mkdir(exist_ok=True)
    for h in HEMIS:
        m = mesh.hemispheres[h]
        for kind, name in files[h].items():
            meta = {"AnatomicalStructurePrimary": STRUCTURE[h]}
            if kind == "sulc":
                arrays = [nib.gifti.GiftiDataArray(m.sulc.astype(np.float32), intent="NIFTI_INTENT_SHAPE",
                                                   datatype="NIFTI_TYPE_FLOAT32")]
            else:
                points = np.column_stack([m.flat, np.zeros(len(m.flat))]) if kind == "flat" else getattr(m, kind)
                faces = m.flat_faces if kind == "flat" else m.faces
                meta["GeometricType"] = GEOMETRIC_TYPE[kind]
                arrays = [nib.gifti.GiftiDataArray(points.astype(np.float32), intent="NIFTI_INTENT_POINTSET",
                                                   datatype="NIFTI_TYPE_FLOAT32"),
                          nib.gifti.GiftiDataArray(faces.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE",
                                                   datatype="NIFTI_TYPE_INT32")]
            nib.save(nib.gifti.GiftiImage(darrays=arrays, meta=nib.gifti.GiftiMetaData(meta)),
                     Path(study_dir) / name)
    return files


def load_native_mesh(study) -> NativeMesh:
    """A native-mesh study's own mesh (``study.json``'s ``"mesh_files"``), checked against its ``n_vertices``."""
    from encoding.surface import vertex_counts

    listed = study.metadata.get("mesh_files")
    where = Path(study.path or "<study>")
    if not isinstance(listed, dict) or set(listed) != set(HEMIS):
        raise InputError('a native-mesh study needs "mesh_files": {"left": {KIND: FILE}, "right": {...}}',
                         where / "study.json")
    mesh = read_native_mesh([where / f for h in HEMIS for f in listed[h].values()])
    counts = vertex_counts(study.metadata, where / "study.json")
    for h in HEMIS:
        if mesh.n_vertices[h] != counts[h]:
            raise InputError(f"its {h} mesh has {mesh.n_vertices[h]} vertices, \"n_vertices\" says {counts[h]}",
                             where / "study.json")
    return mesh
