"""Per-vertex maps of a surface study as GIFTI (``<stem>.L.func.gii``, ``<stem>.R.func.gii``), and back.

The surface twin of :mod:`encoding.io.nifti`: a map of one value per study vertex
becomes one GIFTI functional file per hemisphere, with one value per vertex of
that hemisphere's mesh (``fill`` where the study has no vertex), tagged
``AnatomicalStructurePrimary`` = ``CortexLeft`` / ``CortexRight`` so that
Connectome Workbench, nilearn and FreeSurfer open it on the right hemisphere.
:func:`write_map` writes a volume study's NIfTI or a surface study's GIFTI, so a
job that writes maps need not ask which.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from encoding.base.errors import InputError
from encoding.study import Study
from encoding.surface import HEMIS, vertex_counts

SUFFIX = {"left": "L", "right": "R"}
STRUCTURE = {"left": "CortexLeft", "right": "CortexRight"}


def map_paths(directory: str | Path, stem: str) -> dict[str, Path]:
    """The two files of the map ``stem``: ``{"left": <stem>.L.func.gii, "right": <stem>.R.func.gii}``."""
    return {h: Path(directory) / f"{stem}.{SUFFIX[h]}.func.gii" for h in HEMIS}


def _vertices(study: Study) -> tuple[np.ndarray, np.ndarray]:
    if study.mesh is None:
        raise InputError("study names no mesh; maps cannot be written as GIFTI", study.path)
    return np.asarray(study.voxels["hemi"]).astype(str), np.asarray(study.voxels["vertex"]).astype(int)


def write_surface_map(values: np.ndarray, study: Study, directory: str | Path, stem: str, fill: float = 0.0,
                      dtype=np.float32) -> list[Path]:
    """Write one value per study vertex as two GIFTI files (one per hemisphere); returns their paths.

    ``dtype``: float32, uint8 or int32, GIFTI's types; other integer types are written as int32.
    """
    import nibabel as nib

    hemi, vertex = _vertices(study)
    values = np.asarray(values)
    if values.shape != (len(vertex),):
        raise ValueError(f"values have shape {values.shape}, study has {len(vertex)} vertices")
    counts = vertex_counts(study.metadata)
    paths = map_paths(directory, stem)
    if np.dtype(dtype).kind in "iu" and np.dtype(dtype) != np.uint8:
        dtype = np.int32  # GIFTI's only other integer type
    for h in HEMIS:
        data = np.full(counts[h], fill, dtype=dtype)
        on = hemi == h
        data[vertex[on]] = values[on].astype(dtype)
        array = nib.gifti.GiftiDataArray(data, intent="NIFTI_INTENT_NONE", datatype=data.dtype)
        meta = nib.gifti.GiftiMetaData({"AnatomicalStructurePrimary": STRUCTURE[h], "Name": stem})
        nib.save(nib.gifti.GiftiImage(darrays=[array], meta=meta), paths[h])
    return [paths[h] for h in HEMIS]


def read_gifti(path: str | Path) -> np.ndarray:
    """A GIFTI file's data arrays stacked as columns: (n_vertices,) for one array, (n_vertices, k) for k."""
    import nibabel as nib

    path = Path(path)
    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        image = nib.load(path)
        arrays = [np.asarray(d.data) for d in image.darrays]
    except Exception as exc:
        raise InputError(f"cannot be read as GIFTI ({type(exc).__name__}: {exc})", path) from None
    if not arrays:
        raise InputError("holds no data array", path)
    if len({a.shape for a in arrays}) > 1 or arrays[0].ndim != 1:
        raise InputError(f"data arrays of shapes {sorted({a.shape for a in arrays})[:3]}, expected one value "
                         "per vertex each", path)
    return arrays[0] if len(arrays) == 1 else np.stack(arrays, axis=1)


def read_surface_map(directory: str | Path, stem: str, study: Study) -> np.ndarray:
    """The values of the map ``stem`` at the study's vertices, (V,); InputError when a file is not on its mesh."""
    hemi, vertex = _vertices(study)
    counts = vertex_counts(study.metadata)
    out = np.empty(len(vertex))
    for h, path in map_paths(directory, stem).items():
        data = read_gifti(path)
        if data.shape != (counts[h],):
            raise InputError(f"holds {data.shape} values, the {h} hemisphere of {study.mesh} has {counts[h]} "
                             "vertices", path)
        on = hemi == h
        out[on] = data[vertex[on]]
    return out


def write_map(values: np.ndarray, study: Study, directory: str | Path, stem: str, fill: float = 0.0,
              dtype=np.float32) -> list[Path]:
    """A per-voxel map in the study's own format: GIFTI for a surface study, NIfTI (``<stem>.nii.gz``) otherwise."""
    if study.mesh is not None:
        return write_surface_map(values, study, directory, stem, fill=fill, dtype=dtype)
    from .nifti import write_volume

    return [write_volume(values, study, Path(directory) / f"{stem}.nii.gz", fill=fill, dtype=dtype)]

