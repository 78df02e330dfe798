"""The Natural Scenes Dataset's files, read as the NSD data manual describes them (:mod:`encoding.io.nsd`).

* **ROI atlases**: a volume ``nsddata/ppdata/subjNN/<space>/roi/<atlas>.nii.gz`` or, on fsaverage,
  ``nsddata/freesurfer/fsaverage/label/{lh,rh}.<atlas>.mgz``: integer labels, positive inside a region, 0
  unlabelled, -1 outside the brain; the labels are named by ``<atlas>.mgz.ctab`` (one ``value name`` pair a
  line, read by nsd_access and the Algonauts 2023 preparation as two space-separated columns).
* **Session betas** ``betas_sessionNN`` of one subject, space and beta version: HDF5 (dataset ``betas``, int16,
  trials x Z x Y x X as h5py sees the manual's MATLAB "X x Y x Z x 750" with chunks [1 1 1 750], so one
  voxel's trials are one chunk), NIfTI (int16, X x Y x Z x trials) or, on fsaverage, ``{lh,rh}.betas_sessionNN.mgh``
  (vertices x 1 x 1 x trials). int16 betas are percent signal change x 300 (the manual: divide by 300); float
  betas are taken as percent signal change as they are.
* **The stimulus brick** ``nsd_stimuli.hdf5``, dataset ``imgBrick``: 73000 x H x W x 3 uint8, indexed by
  73KID - 1.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoding.base.errors import InputError
from encoding.surface import HEMIS

from .nifti import check_grid, load_nifti

#: Bytes of one session file held at a time where its format cannot read the study's voxels alone.
CHUNK_BYTES = 128 * 2**20
#: The manual's int16 scaling: betas were multiplied by 300 before conversion to int16.
INT16_FACTOR = 300.0
#: Images in the stimulus brick: every 73KID.
N_73K = 73000
HEMI_PREFIX = {"left": "lh", "right": "rh"}


# ---------------------------------------------------------------- ROI atlases


def _read_ctab(path: Path) -> dict[int, str]:
    """``value name`` per line (further columns, FreeSurfer's colours, ignored); InputError when malformed."""
    if not path.is_file():
        raise InputError("file is missing", path)
    table = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        try:
            value = int(words[0])
        except ValueError:
            raise InputError(f"line {number} does not start with an integer label value: {line.strip()!r}",
                             path) from None
        if len(words) < 2:
            raise InputError(f"line {number} names no label", path)
        if value in table:
            raise InputError(f"label value {value} is named twice", path)
        table[value] = words[1]
    return table


def find_ctab(candidates: list[Path]) -> tuple[Path, dict[int, str]]:
    """The color table among ``candidates`` (subject's label folder first); two that disagree are refused."""
    found = [(p, _read_ctab(p)) for p in candidates if p.is_file()]
    if not found:
        raise InputError("file is missing (the atlas's label names)", candidates[0])
    for path, table in found[1:]:
        if table != found[0][1]:
            raise InputError(f"names the labels differently from {found[0][0]}: which one the atlas uses is not "
                             "said; remove one", path)
    return found[0]


def _integer_labels(values: np.ndarray, path: Path) -> np.ndarray:
    """Label values as int; InputError where a value is not a whole number."""
    values = np.asarray(values)
    if values.dtype.kind == "f":
        if not np.isfinite(values).all() or (values != np.round(values)).any():
            raise InputError("holds values that are not integer labels", path)
    elif values.dtype.kind not in "iub":
        raise InputError(f"dtype {values.dtype} is not integer labels", path)
    return values.astype(np.int64)


@dataclass
class VolumeAtlas:
    path: Path
    labels: np.ndarray  # (X, Y, Z) int
    affine: np.ndarray


def read_volume_atlas(path: Path, ref: VolumeAtlas | None) -> VolumeAtlas:
    """An ROI volume, on ``ref``'s grid when given."""
    image = load_nifti(path)
    if len(image.shape) != 3:
        raise InputError(f"shape {image.shape} is not a 3-D label volume", path)
    if ref is not None:
        check_grid(path, image.shape, image.affine, ref.path, ref.labels.shape, ref.affine)
    return VolumeAtlas(path, _integer_labels(np.asanyarray(image.dataobj), path), np.asarray(image.affine))


def _load_mgh(path: Path):
    """The MGH/MGZ image at ``path`` (header only until its data are read); InputError when it cannot be."""
    import nibabel as nib

    problem = "file is missing"
    if path.is_file():
        try:
            return nib.load(path)
        except Exception as exc:  # a truncated or foreign file
            problem = f"cannot be read as MGH ({type(exc).__name__}: {exc})"
    raise InputError(problem, path)


def read_surface_labels(path: Path, n_vertices: int) -> np.ndarray:
    """One hemisphere's ``.mgz`` labels, (n_vertices,) int."""
    image = _load_mgh(path)
    if int(np.prod(image.shape)) != n_vertices or image.shape[0] != n_vertices:
        raise InputError(f"shape {image.shape} is not the {n_vertices} vertices of fsaverage's hemisphere", path)
    return _integer_labels(np.asanyarray(image.dataobj).reshape(n_vertices), path)


# ---------------------------------------------------------------- session betas


@dataclass
class SessionBetas:
    """One session's beta file(s), checked from their headers; nothing read yet."""

    session: int
    kind: str  # "hdf5", "nifti", "mgh"
    paths: list[Path]  # one file, or lh and rh (mgh)
    n_trials: int
    dtype: str
    scale: float  # to percent signal change: 1/300 for int16, 1 for float


def _psc_scale(dtype: np.dtype, path: Path, slope: float = 1.0, inter: float = 0.0) -> float:
    """The factor to percent signal change (module docstring); what the manual does not cover is refused."""
    dtype = np.dtype(dtype)
    if (slope, inter) != (1.0, 0.0):
        raise InputError(f"{dtype} betas carry a header scaling (slope {slope}, intercept {inter}); the manual's "
                         "units (int16 = percent signal change x 300) do not say how the two combine", path)
    if dtype == np.int16:
        return 1.0 / INT16_FACTOR
    if dtype.kind == "f":
        return 1.0
    raise InputError(f"betas of dtype {dtype}: the manual has int16 (x 300) or decimal percent signal change", path)


def open_hdf5_session(session: int, path: Path, grid: tuple[int, int, int]) -> SessionBetas:
    """``betas_sessionNN.hdf5``: dataset ``betas`` of shape (trials, Z, Y, X) for the ROI volumes' (X, Y, Z)."""
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            if "betas" not in handle:
                raise InputError(f"has no dataset 'betas' (found: {', '.join(handle)})", path)
            data = handle["betas"]
            shape, dtype = tuple(data.shape), data.dtype
    except OSError as exc:
        raise InputError(f"cannot be read as HDF5 ({exc})", path) from None
    if len(shape) != 4 or shape[1:] != tuple(reversed(grid)):
        raise InputError(f"dataset 'betas' has shape {shape}; the ROI volumes' grid {grid} stored as the manual "
                         f"says needs (trials, {grid[2]}, {grid[1]}, {grid[0]})", path)
    return SessionBetas(session, "hdf5", [path], int(shape[0]), str(dtype), _psc_scale(dtype, path))


def open_nifti_session(session: int, path: Path, ref: VolumeAtlas) -> SessionBetas:
    """``betas_sessionNN.nii.gz``: 4-D, trials last, on the ROI volumes' grid."""
    image = load_nifti(path)
    if len(image.shape) != 4:
        raise InputError(f"shape {image.shape} is not X x Y x Z x trials", path)
    check_grid(path, image.shape, image.affine, ref.path, ref.labels.shape, ref.affine)
    proxy = image.dataobj
    scale = _psc_scale(proxy.dtype, path, float(proxy.slope), float(proxy.inter))
    return SessionBetas(session, "nifti", [path], int(image.shape[3]), str(proxy.dtype), scale)


def open_mgh_session(session: int, paths: dict[str, Path], n_vertices: int) -> SessionBetas:
    """``{lh,rh}.betas_sessionNN.mgh``: vertices x 1 x 1 x trials, both hemispheres alike."""
    found = {}
    for hemi in HEMIS:
        path = paths[hemi]
        image = _load_mgh(path)
        shape = image.shape
        if len(shape) != 4 or shape[0] != n_vertices or tuple(shape[1:3]) != (1, 1):
            raise InputError(f"shape {shape} is not fsaverage's {n_vertices} vertices x 1 x 1 x trials", path)
        proxy = image.dataobj
        found[hemi] = (int(shape[3]), proxy.dtype, _psc_scale(proxy.dtype, path, float(proxy.slope),
                                                              float(proxy.inter)))
    if found["left"] != found["right"]:
        raise InputError(f"has {found['right'][0]} trials of {found['right'][1]}, the left hemisphere's file "
                         f"{found['left'][0]} of {found['left'][1]}", paths["right"])
    n_trials, dtype, scale = found["left"]
    return SessionBetas(session, "mgh", [paths[h] for h in HEMIS], n_trials, str(dtype), scale)


@dataclass
class VoxelIndex:
    """Where the study's voxels are in a session file, grouped the way each format reads them cheaply."""

    ijk: np.ndarray | None = None  # (V, 3) volume indices (NIfTI order)
    hemi: np.ndarray | None = None  # (V,) "left"/"right" on a surface
    vertex: np.ndarray | None = None  # (V,)

    def rows(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """(k, j, study columns, ascending i) per row of the HDF5 grid holding study voxels."""
        i, j, k = self.ijk.T
        order = np.lexsort((i, j, k))
        keys = k[order] * (j.max() + 1) + j[order]
        cuts = np.flatnonzero(np.diff(keys)) + 1
        return [(int(k[g[0]]), int(j[g[0]]), g, i[g]) for g in np.split(order, cuts)]


def read_session(source: SessionBetas, voxels: VoxelIndex) -> np.ndarray:
    """(trials, V) float32 percent signal change of one session at the study's voxels: the only read of betas."""
    n_voxels = len(voxels.ijk) if voxels.ijk is not None else len(voxels.vertex)
    out = np.empty((source.n_trials, n_voxels), dtype=np.float32)
    if source.kind == "hdf5":
        import h5py

        with h5py.File(source.paths[0], "r") as handle:
            data = handle["betas"]
            for k, j, columns, i in voxels.rows():  # one chunk per voxel: only the study's voxels are read
                out[:, columns] = data[:, k, j, i]
    elif source.kind == "nifti":
        import nibabel as nib

        proxy = nib.load(source.paths[0], keep_file_open=True).dataobj  # gzip read forward once, not per chunk
        at = tuple(voxels.ijk.T)
        step = max(1, CHUNK_BYTES // (int(np.prod(proxy.shape[:3])) * np.dtype(source.dtype).itemsize))
        for start in range(0, source.n_trials, step):
            stop = min(start + step, source.n_trials)
            out[start:stop] = np.asarray(proxy[..., start:stop])[at].T
    else:
        import nibabel as nib

        for hemi, path in zip(HEMIS, source.paths):
            columns = np.flatnonzero(voxels.hemi == hemi)
            if not columns.size:
                continue
            vertex = voxels.vertex[columns]
            first, last = int(vertex.min()), int(vertex.max()) + 1
            proxy = nib.load(path).dataobj
            step = max(1, CHUNK_BYTES // ((last - first) * np.dtype(source.dtype).itemsize))
            for start in range(0, source.n_trials, step):
                stop = min(start + step, source.n_trials)
                out[start:stop, columns] = np.asarray(proxy[first:last, 0, 0, start:stop])[vertex - first].T
    out *= np.float32(source.scale)
    return out


# ---------------------------------------------------------------- the stimulus brick


def check_brick(path: Path) -> tuple[int, int]:
    """(H, W) of ``imgBrick``; InputError unless it is 73000 x H x W x 3 uint8."""
    import h5py

    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        with h5py.File(path, "r") as handle:
            if "imgBrick" not in handle:
                raise InputError(f"has no dataset 'imgBrick' (found: {', '.join(handle)})", path)
            shape, dtype = tuple(handle["imgBrick"].shape), handle["imgBrick"].dtype
    except OSError as exc:
        raise InputError(f"cannot be read as HDF5 ({exc})", path) from None
    if len(shape) != 4 or shape[0] != N_73K or shape[3] != 3 or dtype != np.uint8:
        raise InputError(f"'imgBrick' is {dtype} {shape}, expected uint8 ({N_73K}, H, W, 3) RGB images", path)
    return shape[1], shape[2]
