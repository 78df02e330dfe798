"""``p2v import --surface MESH``: per-hemisphere betas on a template or the user's mesh + order tables + ROI labels
-> a surface study.

The surface twin of :mod:`encoding.io.volume` (same order tables, stimuli,
categories and ``--overlap`` rule), writing the study of :mod:`encoding.surface`:

* **Betas**: per hemisphere, files of (vertices x presentations): GIFTI
  (``.func.gii`` / ``.gii``, one data array per presentation, or one 2-D array),
  FreeSurfer MGH/MGZ (vertices x 1 x 1 x presentations) or ``.npy``
  (vertices, presentations). A file's hemisphere is read from its name:
  FreeSurfer's ``lh.`` / ``rh.`` prefix, or ``.L.`` / ``.R.`` / ``hemi-L`` /
  ``hemi-R``. Several files of a hemisphere are concatenated in the order given.
* **ROIs**: ``NAME=FILE[,FILE...]`` (files of either hemisphere, told apart by
  name as above): a FreeSurfer ``.label`` (its vertices), ``.annot`` or GIFTI
  label file ``FILE:LABEL`` (the vertices of that label), or a per-vertex mask
  (``.npy``, GIFTI, MGH: nonzero vertices).
* **Vertices** are the union of the ROIs, left hemisphere first, by vertex
  index; ``x, y`` their flat positions (:func:`encoding.surface.flat_xy`).
* **The mesh**: a template (``fsaverage5``, ``fsaverage6``, ``fsaverage``: nilearn's), or ``native`` with
  ``mesh_files``, the user's surfaces (:mod:`encoding.io.native_mesh`): read and checked first, the vertex counts
  theirs, copied into the study's ``mesh/`` as GIFTI.

Every check that needs no beta comes first (:func:`check_surface_import`): a
native mesh's files, each file's hemisphere, both hemispheres present, each beta file's vertex count
against the mesh, the same number of presentations in both hemispheres, label
vertex indices in range, overlaps, the order tables and stimuli; only then
:func:`read_betas` reads the data. GIFTI's sizes come from its XML attributes
(``Dim0``, ``Dim1``), MGH's from its header, ``.npy``'s from its header.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.base.errors import InputError
from encoding.study import Study, read_categories, save_study
from encoding.surface import HEMIS, MESHES, NATIVE, flat_xy, hemisphere_of, load_mesh

from .native_mesh import NativeMesh, native_mesh_files, read_native_mesh, write_native_mesh
from .volume import OVERLAP_RULES, read_order, read_stimuli, resolve_overlaps


@dataclass
class SurfaceBetas:
    """One beta file: its hemisphere, format and size (from its header), data not read."""

    path: Path
    hemi: str
    kind: str  # "gifti", "mgh", "npy"
    n_vertices: int
    n_presentations: int


def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".gii"):
        return "gifti"
    if name.endswith((".mgh", ".mgz")):
        return "mgh"
    if name.endswith(".npy"):
        return "npy"
    raise InputError("is neither GIFTI (.gii), MGH/MGZ nor .npy", path)


def _gifti_shape(path: Path) -> tuple[int, int]:
    """(vertices, presentations) from a GIFTI's DataArray attributes, without decoding its data."""
    shapes = []
    try:
        for _, element in ET.iterparse(path, events=("end",)):
            if element.tag == "DataArray":
                a = element.attrib
                dims = [int(a[f"Dim{d}"]) for d in range(int(a.get("Dimensionality", 1)))]
                shapes.append(dims)
                element.clear()  # the data text is not kept
    except (ET.ParseError, KeyError, ValueError) as exc:
        raise InputError(f"cannot be read as GIFTI ({type(exc).__name__}: {exc})", path) from None
    if not shapes:
        raise InputError("holds no data array", path)
    if len(shapes) == 1 and len(shapes[0]) == 2:
        return shapes[0][0], shapes[0][1]
    if any(len(s) != 1 for s in shapes) or len({s[0] for s in shapes}) > 1:
        raise InputError(f"data arrays of shapes {shapes[:3]}: expected one per presentation, one value per vertex",
                         path)
    return shapes[0][0], len(shapes)


def beta_source(path: Path) -> SurfaceBetas:
    """A beta file's hemisphere, format and (vertices, presentations), from its name and header."""
    path = Path(path)
    hemi = hemisphere_of(path)
    if not path.is_file():
        raise InputError("file is missing", path)
    kind = _kind(path)
    if kind == "gifti":
        n, k = _gifti_shape(path)
    elif kind == "mgh":
        import nibabel as nib

        try:
            shape = nib.load(path).shape
        except Exception as exc:
            raise InputError(f"cannot be read as MGH ({type(exc).__name__}: {exc})", path) from None
        if len(shape) in (3, 4) and tuple(shape[1:3]) == (1, 1):
            n, k = shape[0], (shape[3] if len(shape) == 4 else 1)
        else:
            raise InputError(f"shape {shape} is not vertices x 1 x 1 x presentations", path)
    else:
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise InputError(f"cannot be read as a .npy array ({type(exc).__name__}: {exc})", path) from None
        if array.ndim != 2:
            raise InputError(f"shape {array.shape} is not (vertices, presentations)", path)
        n, k = array.shape
    return SurfaceBetas(path, hemi, kind, int(n), int(k))


def read_betas(source: SurfaceBetas) -> np.ndarray:
    """The file's betas, (vertices, presentations) float32: the only place a beta is read."""
    import nibabel as nib

    if source.kind == "gifti":
        arrays = [np.asarray(d.data) for d in nib.load(source.path).darrays]
        data = arrays[0] if len(arrays) == 1 else np.stack(arrays, axis=1)  # one 2-D array, or one per presentation
    elif source.kind == "mgh":
        data = np.asarray(nib.load(source.path).dataobj).reshape(source.n_vertices, -1)
    else:
        data = np.load(source.path, allow_pickle=False)
    return np.asarray(data, dtype=np.float32).reshape(source.n_vertices, source.n_presentations)


# ---------------------------------------------------------------- ROIs


def _roi_vertices(spec_file: str, counts: dict[str, int]) -> tuple[str, np.ndarray, Path]:
    """(hemisphere, vertex indices, path) of one ROI file spec (``FILE`` or ``FILE:LABEL``)."""
    import nibabel as nib

    file, _, label = spec_file.partition(":") if not Path(spec_file).is_file() else (spec_file, "", "")
    path = Path(file)
    hemi = hemisphere_of(path)
    n = counts[hemi]
    if not path.is_file():
        raise InputError("file is missing", path)
    name = path.name.lower()
    try:
        if name.endswith(".label") and not label:
            vertices = np.asarray(nib.freesurfer.read_label(path), dtype=int)
        elif name.endswith(".annot") or name.endswith(".label.gii"):
            if name.endswith(".annot"):
                codes, _, names = nib.freesurfer.read_annot(path)
                names = [x.decode() if isinstance(x, bytes) else str(x) for x in names]
                index = {nm: k for k, nm in enumerate(names)}
            else:
                image = nib.load(path)
                codes = np.asarray(image.darrays[0].data)
                # the label table's entries themselves: get_labels_as_dict() maps key -> name, not -> label
                index = {str(lab.label): int(lab.key) for lab in image.labeltable.labels}
            if len(codes) != n:
                raise InputError(f"has {len(codes)} vertices, the {hemi} hemisphere of the mesh has {n}", path)
            if not label:
                raise InputError(f"name the label: NAME={file}:LABEL (labels: {', '.join(list(index)[:8])}...)", path)
            if label not in index:
                raise InputError(f"has no label {label!r} (labels: {', '.join(list(index)[:8])}...)", path)
            vertices = np.flatnonzero(np.asarray(codes) == index[label])
        else:
            from .gifti import read_gifti

            values = np.load(path, allow_pickle=False) if name.endswith(".npy") else \
                read_gifti(path) if name.endswith(".gii") else np.asarray(nib.load(path).dataobj).ravel()
            values = np.asarray(values).ravel()
            if len(values) != n:
                raise InputError(f"mask has {len(values)} values, the {hemi} hemisphere of the mesh has {n} vertices",
                                 path)
            vertices = np.flatnonzero(np.nan_to_num(values.astype(float)) != 0)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"cannot be read as an ROI ({type(exc).__name__}: {exc})", path) from None
    if len(vertices) and (vertices.min() < 0 or vertices.max() >= n):
        raise InputError(f"vertex indices {vertices.min()}..{vertices.max()} fall outside the {hemi} hemisphere's "
                         f"0..{n - 1}", path)
    return hemi, vertices, path


@dataclass
class SurfaceRois:
    names: list[str]
    hemi: np.ndarray  # (V,) object
    vertex: np.ndarray  # (V,) int
    roi: np.ndarray  # (V,) object
    files: dict[str, list[str]]
    overlap: dict


def _parse_surface_rois(specs: Sequence[str], counts: dict[str, int], overlap: str = "error") -> SurfaceRois:
    """``NAME=FILE[,FILE...]`` specs -> the study's vertices and their ROIs (module docstring)."""
    if overlap not in OVERLAP_RULES:
        raise InputError(f"--overlap must be one of {', '.join(OVERLAP_RULES)}, got {overlap!r}")
    if not specs:
        raise InputError("no ROIs given (expected NAME=lh.NAME.label,rh.NAME.label)")
    names, paths, insides = [], [], {h: [] for h in HEMIS}
    for spec in specs:
        name, sep, files = str(spec).partition("=")
        if not sep or not name or not files:
            raise InputError(f"ROI {spec!r} is not of the form NAME=FILE[,FILE...]")
        if name in names:
            raise InputError(f"ROI name {name!r} given twice")
        inside = {h: np.zeros(counts[h], bool) for h in HEMIS}
        first = None
        for part in files.split(","):
            hemi, vertices, path = _roi_vertices(part, counts)
            inside[hemi][vertices] = True
            first = first or path
        if not any(inside[h].any() for h in HEMIS):
            raise InputError(f"ROI {name} is empty", first)
        names.append(name)
        paths.append(first)
        for h in HEMIS:
            insides[h].append(inside[h])
    # one rule over both hemispheres: the vertices of the two laid end to end
    both = [np.concatenate([insides["left"][k], insides["right"][k]]) for k in range(len(names))]
    label, record = resolve_overlaps(names, paths, both, overlap, unit="vertex")
    keep = np.flatnonzero(label >= 0)
    n_left = counts["left"]
    hemi = np.where(keep < n_left, "left", "right").astype(object)
    vertex = np.where(keep < n_left, keep, keep - n_left)
    roi = np.array(names, dtype=object)[label[keep]]
    return SurfaceRois(names, hemi, vertex, roi, {n: s.partition("=")[2].split(",") for n, s in zip(names, specs)},
                       record)


# ---------------------------------------------------------------- import


@dataclass
class SurfacePlan:
    mesh: str
    sources: dict[str, dict[str, list[SurfaceBetas]]]  # split -> hemi -> files
    rois: SurfaceRois
    stimuli: dict[str, np.ndarray]
    volumes: dict[str, list[list[int]]]
    categories: object
    native: NativeMesh | None = None  # the user's mesh, with mesh "native"


def _mesh_counts(mesh: str, mesh_files) -> tuple[dict[str, int], NativeMesh | None]:
    """Vertices per hemisphere of ``mesh``, and the user's mesh read from ``mesh_files`` where it is native."""
    if mesh == NATIVE:
        native = read_native_mesh(mesh_files or [])
        return native.n_vertices, native
    if mesh not in MESHES:
        raise InputError(f"--surface must be one of {', '.join([*MESHES, NATIVE])}, got {mesh!r}")
    if mesh_files:
        raise InputError(f"--mesh-files goes with --surface native; the {mesh} mesh is nilearn's")
    return {h: MESHES[mesh] for h in HEMIS}, None


def check_surface_import(mesh: str, betas_train, betas_test, order_train, order_test, stimuli_train, stimuli_test,
                         roi_specs, out: Path, force: bool, overlap: str = "error", categories=None,
                         mesh_files=None) -> SurfacePlan:
    """Every check that reads no beta (module docstring), in the order a typo is likeliest found."""
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    counts, native = _mesh_counts(mesh, mesh_files)
    on = "the native mesh" if native is not None else mesh
    sources = {}
    for split, files in (("train", betas_train), ("test", betas_test)):
        if not files:
            raise InputError(f"no {split} beta files given")
        found = [beta_source(Path(f)) for f in files]
        sources[split] = {h: [s for s in found if s.hemi == h] for h in HEMIS}
        for h in HEMIS:
            if not sources[split][h]:
                raise InputError(f"no {h}-hemisphere {split} betas among {', '.join(Path(f).name for f in files)}")
            for s in sources[split][h]:
                if s.n_vertices != counts[h]:
                    raise InputError(f"has {s.n_vertices} vertices, the {h} hemisphere of {on} has {counts[h]}",
                                     s.path)
        n = {h: sum(s.n_presentations for s in sources[split][h]) for h in HEMIS}
        if n["left"] != n["right"]:
            raise InputError(f"{split} betas: the left hemisphere has {n['left']} presentations, the right "
                             f"{n['right']}", sources[split]["right"][0].path)
    rois = _parse_surface_rois(roi_specs, counts, overlap)
    stimuli, volumes = {}, {}
    for split, order_file, stim_file in (("train", order_train, stimuli_train), ("test", order_test, stimuli_test)):
        stimuli[split] = read_stimuli(Path(stim_file))
        n_volumes = sum(s.n_presentations for s in sources[split]["left"])
        volumes[split] = read_order(Path(order_file), n_volumes, len(stimuli[split]), f"the {split} betas")
    if stimuli["train"].shape[1:] != stimuli["test"].shape[1:]:
        raise InputError(f"image size {stimuli['test'].shape[1:3]} differs from the training images' "
                         f"{stimuli['train'].shape[1:3]}", Path(stimuli_test))
    labels = None if categories is None else read_categories(Path(categories), len(stimuli["train"]),
                                                              len(stimuli["test"]))
    if native is None:
        load_mesh(mesh)  # the flat positions need it: a missing nilearn is said here, before the betas
    return SurfacePlan(mesh, sources, rois, stimuli, volumes, labels, native)


def _surface_responses(plan: SurfacePlan, split: str) -> np.ndarray:
    """(repeats, N, V) betas of one split at the ROI vertices; InputError where they are not finite."""
    rois = plan.rois
    columns = []
    for h in HEMIS:
        data = np.concatenate([read_betas(s) for s in plan.sources[split][h]], axis=1)  # (n_vertices, T)
        columns.append(data[rois.vertex[rois.hemi == h]])
    at = np.concatenate(columns).T  # (T, V), left hemisphere first as the vertices are
    bad = ~np.isfinite(at)
    if bad.any():
        v = int(np.flatnonzero(bad.any(axis=0))[0])
        raise InputError(f"betas are not finite at {int(bad.any(axis=0).sum())} ROI vertex(es), e.g. {rois.hemi[v]} "
                         f"vertex {rois.vertex[v]} of ROI {rois.roi[v]}", plan.sources[split][rois.hemi[v]][0].path)
    order = np.asarray(plan.volumes[split])  # (N, repeats)
    return np.ascontiguousarray(at[order.T])


def import_surface_study(mesh: str, betas_train, betas_test, order_train, order_test, stimuli_train, stimuli_test,
                         roi_masks, out, name=None, subject: str = "", force: bool = False, overlap: str = "error",
                         categories=None, mesh_files=None) -> Study:
    """Build a surface study directory (module docstring); InputError, one line, for any bad hand-over."""
    out = Path(out)
    plan = check_surface_import(mesh, betas_train, betas_test, order_train, order_test, stimuli_train,
                                stimuli_test, roi_masks, out, force, overlap, categories, mesh_files)
    rois = plan.rois
    if rois.overlap["vertices"]:
        kept = "given to the ROI listed first" if overlap == "first" else "left out"
        print(f"note: {rois.overlap['vertices']} vertex(es) lie in more than one ROI: {kept} (--overlap {overlap})")
    responses = {split: _surface_responses(plan, split) for split in ("train", "test")}  # only now the betas
    native = plan.native
    x, y = flat_xy(load_mesh(mesh) if native is None else native.hemispheres, rois.hemi, rois.vertex)
    voxels = {"voxel": np.arange(len(rois.vertex)), "roi": rois.roi, "x": x, "y": y, "hemi": rois.hemi,
              "vertex": rois.vertex}
    study = Study(
        name=name or out.name, subject=subject, rois=list(rois.names),
        stimuli_train=plan.stimuli["train"], stimuli_test=plan.stimuli["test"],
        responses_train=responses["train"], responses_test=responses["test"], voxels=voxels,
        categories=plan.categories,
        metadata={"mesh": mesh, **(_native_metadata(native, mesh_files) if native is not None else {}),
                  "source": "p2v import --surface", "roi_overlap": rois.overlap,
                  "flatmap": _flatmap_note(mesh, native),
                  "betas_train": [str(s.path) for h in HEMIS for s in plan.sources["train"][h]],
                  "betas_test": [str(s.path) for h in HEMIS for s in plan.sources["test"][h]],
                  "order_train": str(order_train), "order_test": str(order_test), "roi_files": rois.files},
    )
    save_study(study, out, force=force, write_more=None if native is None else partial(write_native_mesh, native))
    counts = ", ".join(f"{n} {int((rois.roi == n).sum())}" for n in rois.names)
    on = mesh if native is None else f"the native mesh ({native.n_vertices['left']} + {native.n_vertices['right']})"
    print(f"imported {out}: {study.n_voxels} vertices on {on} ({counts}); train {study.n_train} images x "
          f"{study.responses_train.shape[0]} repeats, test {study.n_test} images x {study.responses_test.shape[0]} repeats")
    return study


def _native_metadata(native: NativeMesh, mesh_files) -> dict:
    """``study.json``'s record of a native mesh: its vertex counts, its files in the study, where they came from."""
    return {"n_vertices": native.n_vertices, "mesh_files": native_mesh_files(native),
            "mesh_sources": [str(f) for f in mesh_files]}


def _flatmap_note(mesh: str, native: NativeMesh | None) -> str:
    if native is None:
        return f"the {mesh} flat patch (nilearn), hemispheres side by side"
    if native.has_flat:
        return "the native mesh's flat surface, hemispheres side by side"
    return "no flat surface: the native inflated surface seen from the side, hemispheres side by side"
