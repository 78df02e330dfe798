"""The THINGS-fMRI single-trial tables (THINGS-data ``betas_csv``), read column by column and row by row.

* ``sub-NN_ResponseData.h5``: what ``pandas.read_hdf`` reads (ViCCo-Group/THINGS-data ``MRI/thingsmri/dataset.py``),
  a DataFrame of one row per voxel, a ``voxel_id`` column, then one column per trial. On disk (pandas' ``fixed``
  format, the default of ``DataFrame.to_hdf``) that is one HDF5 group holding per dtype block
  ``block<i>_items`` (the block's column labels) and ``block<i>_values`` (rows x the block's columns, in column
  order): the trials are the float block, ``voxel_id`` the block whose label reads ``voxel_id``. Read with h5py,
  the voxels' rows only; the ``table`` format, or a frame of any other shape, is refused rather than guessed at.
* ``sub-NN_StimulusMetadata.csv``, ``sub-NN_VoxelMetadata.csv``: read with the ``csv`` module, only the
  columns asked for (the voxel table has 222 columns for about 211000 voxels; a header may hold a quoted
  line break).
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.base.errors import InputError

#: Bytes of responses held at a time (a block of voxels' rows, every trial).
CHUNK_BYTES = 128 * 2**20


def read_csv_columns(path: Path, columns: Sequence[str]) -> dict[str, list[str]]:
    """The named columns of a CSV as lists of strings; InputError naming a missing column."""
    if not path.is_file():
        raise InputError("file is missing", path)
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        try:
            header = next(reader)
        except StopIteration:
            raise InputError("is empty (no header row)", path) from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise InputError(f"has no column {missing[0]!r}", path)
        at = [header.index(c) for c in columns]
        out = {c: [] for c in columns}
        for number, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise InputError(f"row {number} has {len(row)} cells, the header {len(header)}", path)
            for c, i in zip(columns, at):
                out[c].append(row[i])
    return out


def csv_header(path: Path) -> list[str]:
    if not path.is_file():
        raise InputError("file is missing", path)
    with open(path, newline="", encoding="utf-8") as handle:
        return next(csv.reader(handle), [])


def as_integers(values: list[str], column: str, path: Path) -> np.ndarray:
    """A column of whole numbers ("3" or "3.0"); InputError otherwise."""
    try:
        numbers = np.array([float(v) for v in values])
    except ValueError:
        raise InputError(f"column {column} must hold integers", path) from None
    if len(numbers) and (~np.isfinite(numbers) | (numbers != np.round(numbers))).any():
        raise InputError(f"column {column} must hold integers", path)
    return numbers.astype(np.int64)


@dataclass
class ResponseData:
    """The responses' HDF5 layout, checked; nothing of the responses read yet."""

    path: Path
    values: str  # the float block's dataset, (voxels, trials)
    n_voxels: int
    n_trials: int
    dtype: str
    voxel_id: np.ndarray  # (V,) the voxel_id column, row by row


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def open_response_data(path: Path) -> ResponseData:
    """The frame's group, its trial block and its ``voxel_id`` column (module docstring)."""
    import h5py

    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"cannot be read as HDF5 ({exc})", path) from None
    with handle:
        frames = [k for k in handle if isinstance(handle[k], h5py.Group) and "pandas_type" in handle[k].attrs]
        if len(frames) != 1:
            raise InputError(f"holds {len(frames)} pandas objects; expected the one DataFrame pd.read_hdf reads", path)
        group = handle[frames[0]]
        kind = _text(group.attrs["pandas_type"])
        if kind != "frame":
            raise InputError(f"stores a pandas {kind!r}; this import reads pandas' 'fixed' format ('frame'): re-save "
                             "it with DataFrame.to_hdf(path, key=..., format='fixed')", path)
        voxel_id, trials = None, []
        for i in range(int(group.attrs.get("nblocks", 0))):
            items, values = group.get(f"block{i}_items"), group.get(f"block{i}_values")
            if items is None or values is None or values.ndim != 2:
                raise InputError(f"block {i} of the frame is not an items/values pair", path)
            if not bool(values.attrs.get("transposed", True)):
                raise InputError(f"block {i} is not stored rows x columns (transposed=False): the layout is not "
                                 "pandas' fixed frame", path)
            labels = items[()] if items.dtype.kind in "SUiu" else None  # other labels are pickled: not read
            if labels is not None and items.dtype.kind in "SU" and [_text(x) for x in labels] == ["voxel_id"]:
                voxel_id = np.asarray(values[:, 0]).astype(np.int64)
            elif values.dtype.kind == "f":
                trials.append((values.name, tuple(values.shape), str(values.dtype), labels))
        if voxel_id is None or len(trials) != 1:
            raise InputError(f"has {len(trials)} float blocks and {'a' if voxel_id is not None else 'no'} voxel_id "
                             "column; expected one block of trial responses beside voxel_id", path)
        name, shape, dtype, labels = trials[0]
        if shape[0] != len(voxel_id):
            raise InputError(f"the trial block has {shape[0]} rows, voxel_id {len(voxel_id)}", path)
        if labels is not None and labels.dtype.kind in "iu" and not np.array_equal(labels, np.arange(shape[1])):
            raise InputError("the trial columns are not labelled 0..T-1 in order", path)
    return ResponseData(path, name, shape[0], shape[1], dtype, voxel_id)


def read_response_rows(source: ResponseData, rows: np.ndarray):
    """Yield (first study column, (block, trials) float32) for the ascending ``rows``, a block at a time."""
    import h5py

    step = max(1, CHUNK_BYTES // (source.n_trials * np.dtype(source.dtype).itemsize))
    with h5py.File(source.path, "r") as handle:
        values = handle[source.values]
        for start in range(0, len(rows), step):
            yield start, np.asarray(values[rows[start:start + step], :], dtype=np.float32)
