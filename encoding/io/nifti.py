"""Per-voxel maps as NIfTI volumes on a study mask's grid (the fit's ``*.nii.gz``), and back.

A study with ``mask.nii.gz`` (an imported one, or a synthetic one given a
grid) lists its voxels' ``i``, ``j``, ``k``; a map of one value per voxel
becomes a 3-D volume with the mask's shape and affine, so results open in
FSLeyes, nilearn or pycortex.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from encoding.base.errors import InputError
from encoding.study import Study


def load_nifti(path: Path):
    """The NIfTI image at ``path`` (header only until its data are read); InputError when it cannot be."""
    import nibabel as nib

    path = Path(path)
    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        return nib.load(path)
    except Exception as exc:
        raise InputError(f"cannot be read as NIfTI ({type(exc).__name__}: {exc})", path) from None


def check_grid(path: Path, shape: tuple, affine: np.ndarray, ref_path: Path, ref_shape: tuple, ref_affine: np.ndarray) -> None:
    """InputError unless (shape, affine) is the voxel grid of ``ref_path``."""
    if tuple(shape[:3]) != tuple(ref_shape[:3]):
        raise InputError(f"spatial shape {tuple(shape[:3])} differs from {ref_path.name}'s {tuple(ref_shape[:3])}", path)
    if not np.allclose(affine, ref_affine):
        raise InputError(f"affine differs from {ref_path.name}'s (not the same voxel grid)", path)


def _study_grid(study: Study) -> tuple[tuple[int, int, int], np.ndarray, np.ndarray]:
    if study.mask is None:
        raise InputError("study has no mask.nii.gz; maps cannot be written as NIfTI", study.path)
    ijk = np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"], axis=1)
    return tuple(study.mask.shape[:3]), np.asarray(study.mask.affine), ijk


def write_volume(values: np.ndarray, study: Study, path: str | Path, fill: float = 0.0, dtype=np.float32) -> Path:
    """Write one value per voxel as a 3-D NIfTI on the study mask's grid.

    Parameters
    ----------
    values : (V,) array
        Value of voxel ``v``, placed at its (i, j, k) from ``voxels.tsv``.
    study : Study
        Must have a mask (its shape and affine are used).
    path : path
        Output file (``.nii`` or ``.nii.gz``).
    fill : float
        Value outside the study's voxels.
    dtype : numpy dtype
        On-disk data type.
    """
    import nibabel as nib

    shape, affine, ijk = _study_grid(study)
    values = np.asarray(values)
    if values.shape != (len(ijk),):
        raise ValueError(f"values have shape {values.shape}, study has {len(ijk)} voxels")
    volume = np.full(shape, fill, dtype=dtype)
    volume[tuple(ijk.T)] = values.astype(dtype)
    image = nib.Nifti1Image(volume, affine)
    image.set_data_dtype(dtype)
    nib.save(image, Path(path))
    return Path(path)


def read_volume(path: str | Path, study: Study) -> np.ndarray:
    """The values of a 3-D NIfTI at the study's voxels, (V,) float.

    Raises :class:`InputError` when the volume is not on the study mask's grid.
    """
    path = Path(path)
    shape, affine, ijk = _study_grid(study)
    image = load_nifti(path)
    ref = study.path / "mask.nii.gz" if study.path is not None else Path("mask.nii.gz")
    if len(image.shape) != 3:
        raise InputError(f"shape {image.shape} is not a 3-D volume", path)
    check_grid(path, image.shape, image.affine, ref, shape, affine)
    return np.asarray(image.dataobj)[tuple(ijk.T)]
