"""A miniature THINGS-fMRI tree in THINGS-data's layout, for the tests of encoding/io/things_fmri.py.

``betas_csv/sub-NN_ResponseData.h5`` is written with h5py exactly as ``DataFrame.to_hdf`` (pandas' ``fixed``
format through PyTables) writes the THINGS frame (``voxel_id`` then one float64 column per trial): the group's
pandas attributes, ``axis0`` and the integer block's ``block0_items`` as PyTables VLArrays of pickled labels,
``block1_items`` = [b"voxel_id"], ``block<i>_values`` rows x columns with ``transposed``. (Checked against
pandas 3.1 with PyTables 3.11: ``pd.read_hdf`` reads this file back as the frame; PyTables is not a dependency,
so the suite writes it by hand.) The CSVs have the released columns (a subset of the 200 or so ROI and atlas
columns, one header with a quoted line break as in the release), ``brainmasks/`` the T1w brain mask whose
nonzero voxels in C order are the voxel table's, and the images ``<images>/<concept>/<stimulus>`` are JPEG.
"""
from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

VOXEL_COLUMNS = ["voxel_id", "subject_id", "voxel_x", "voxel_y", "voxel_z", "nc_singletrial", "nc_testset",
                 "splithalf_uncorrected", "splithalf_corrected", "prf-eccentricity", "prf-polarangle", "prf-rsquared",
                 "prf-size", "V1", "V2", "V3", "hV4", "LO1 (prf)", "lFFA", "rFFA", "lPPA", "rPPA", "IT",
                 "glasser-V1", "glasser-p9-\n46v"]
ROI_COLUMNS = VOXEL_COLUMNS[13:]
STIMULUS_COLUMNS = ["trial_type", "session", "run", "subject_id", "trial_id", "stimulus", "concept"]


@dataclass
class ThingsMiniature:
    root: Path
    images: Path
    subject: int
    responses: np.ndarray  # (V_table, T) as stored
    trials: list[dict]  # StimulusMetadata rows
    membership: dict[str, np.ndarray]  # ROI column -> (V_table,) 0/1
    ijk: np.ndarray  # (V_table, 3)
    files: dict[str, Path] = field(default_factory=dict)  # stimulus -> its image file


def _text_type(size: int, cset):
    """PyTables' strings: fixed length, null-terminated (h5py's own are null-padded)."""
    import h5py

    kind = h5py.h5t.C_S1.copy()
    kind.set_size(max(1, size))
    kind.set_cset(cset)
    kind.set_strpad(h5py.h5t.STR_NULLTERM)
    return kind


def _attr(node, key: str, value) -> None:
    """An attribute as PyTables writes it: str UTF-8, a pickle (bytes) ASCII, both null-terminated scalars;
    an empty string (a null dataspace); bool a 1-byte bitfield; numbers numpy scalars."""
    import h5py

    if isinstance(value, (str, bytes)):
        raw = value.encode() if isinstance(value, str) else value
        cset = h5py.h5t.CSET_UTF8 if isinstance(value, str) else h5py.h5t.CSET_ASCII
        kind = _text_type(len(raw), cset)
        space = h5py.h5s.create(h5py.h5s.SCALAR if raw else h5py.h5s.NULL)
        attribute = h5py.h5a.create(node.id, key.encode(), kind, space)
        if raw:
            attribute.write(np.array(raw, dtype=f"S{len(raw)}"), mtype=kind)
    elif isinstance(value, bool):
        attribute = h5py.h5a.create(node.id, key.encode(), h5py.h5t.NATIVE_B8, h5py.h5s.create(h5py.h5s.SCALAR))
        attribute.write(np.array(value, dtype=np.uint8), mtype=h5py.h5t.NATIVE_B8)
    else:
        node.attrs[key] = value


def _tables_attrs(node, klass: str, version: str, **more) -> None:
    _attr(node, "CLASS", klass)
    _attr(node, "TITLE", "")
    _attr(node, "VERSION", version)
    for key, value in more.items():
        _attr(node, key, value)


def _array(group, key: str, data: np.ndarray, **more) -> None:
    node = group.create_dataset(key, data=data)
    _tables_attrs(node, "ARRAY", "2.4", FLAVOR="numpy", transposed=True, **more)


def _pickled(group, key: str, labels: np.ndarray) -> None:
    """A PyTables VLArray of one pickled object row (an object Index, as pandas stores mixed labels)."""
    import h5py

    row = np.frombuffer(pickle.dumps(labels, protocol=pickle.HIGHEST_PROTOCOL), dtype=np.uint8)
    node = group.create_dataset(key, shape=(1,), dtype=h5py.vlen_dtype(np.uint8), chunks=(65536,), maxshape=(None,))
    node[0] = row
    _tables_attrs(node, "VLARRAY", "1.4", PSEUDOATOM="object", kind="object",
                  name=b"N.", transposed=True)


def write_response_data(path: Path, responses: np.ndarray, key: str = "ResponseData") -> None:
    """``pd.DataFrame(responses).insert(0, "voxel_id", ...)`` then ``to_hdf(path, key=key)``, by hand."""
    import h5py

    n_voxels, n_trials = responses.shape
    with h5py.File(path, "w") as handle:
        _tables_attrs(handle, "GROUP", "1.0", PYTABLES_FORMAT_VERSION="2.1")
        group = handle.create_group(key)
        _tables_attrs(group, "GROUP", "1.0", axis0_variety="regular", axis1_variety="regular",
                      block0_items_variety="regular", block1_items_variety="regular",
                      encoding="UTF-8", errors="strict", nblocks=np.int64(2),
                      ndim=np.int64(2), pandas_type="frame")
        _pickled(group, "axis0", np.array(["voxel_id", *range(n_trials)], dtype=object))
        _array(group, "axis1", np.arange(n_voxels, dtype=np.int64), kind="integer", name=b"N.")
        _pickled(group, "block0_items", np.array(list(range(n_trials)), dtype=object))
        _array(group, "block0_values", np.asarray(responses, dtype=np.float64))
        items = h5py.h5d.create(group.id, b"block1_items", _text_type(8, h5py.h5t.CSET_ASCII),
                                h5py.h5s.create_simple((1,)))
        items.write(h5py.h5s.ALL, h5py.h5s.ALL, np.array([b"voxel_id"], dtype="S8"),
                    mtype=_text_type(8, h5py.h5t.CSET_ASCII))
        _tables_attrs(group["block1_items"], "ARRAY", "2.4", FLAVOR="numpy", kind="string", name=b"N.",
                      nan_rep="", transposed=True)
        _array(group, "block1_values", np.arange(n_voxels, dtype=np.int64)[:, None])


def _csv(path: Path, header: list[str], rows: list[list]) -> None:
    import csv

    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


def build_things(root: Path, subject: int = 1, sessions: int = 3, n_test: int = 5, train_per_session: int = 12,
                 grid: tuple[int, int, int] = (8, 7, 6), seed: int = 0, with_brainmask: bool = True) -> ThingsMiniature:
    """The tree under ``root`` (images under ``root/images``): ``test`` images once per session, ``train`` ones once."""
    import nibabel as nib
    from PIL import Image

    rng = np.random.default_rng(seed)
    root = Path(root)
    sub = f"sub-{subject:02d}"
    (root / "betas_csv").mkdir(parents=True)
    concepts = ["aardvark", "candelabra", "dog", "mango", "spatula", "panda"]
    test = [(f"{c}_{k:02d}s.jpg", c) for k, c in enumerate(rng.choice(concepts, n_test), start=13)]
    trials = []
    for session in range(1, sessions + 1):
        train = [(f"{c}_{session:02d}{k:02d}s.jpg", c) for k, c in enumerate(rng.choice(concepts, train_per_session))]
        shown = [("train", *t) for t in train] + [("test", *t) for t in test]
        for number in rng.permutation(len(shown)):
            kind, stimulus, concept = shown[number]
            trials.append({"trial_type": kind, "session": session, "run": 1 + len(trials) % 10,
                           "subject_id": subject, "trial_id": len(trials), "stimulus": stimulus, "concept": concept})
    brain = np.zeros(grid, bool)
    brain[1:-1, 1:-1, 1:-1] = rng.random((grid[0] - 2, grid[1] - 2, grid[2] - 2)) < 0.8
    ijk = np.argwhere(brain)  # C order: nilearn's unmask order
    n_voxels = len(ijk)
    membership = {c: (rng.random(n_voxels) < 0.25).astype(int) for c in ROI_COLUMNS}
    pattern = {}
    responses = np.stack([pattern.setdefault(t["stimulus"], rng.normal(0, 1, n_voxels)) for t in trials], axis=1)
    responses = responses + rng.normal(0, 0.8, responses.shape)
    write_response_data(root / "betas_csv" / f"{sub}_ResponseData.h5", responses)
    _csv(root / "betas_csv" / f"{sub}_StimulusMetadata.csv", STIMULUS_COLUMNS,
         [[t[c] for c in STIMULUS_COLUMNS] for t in trials])
    rows = []
    for v in range(n_voxels):
        values = [v, subject, *ijk[v], *np.round(rng.random(8), 4)] + [membership[c][v] for c in ROI_COLUMNS]
        rows.append(values)
    _csv(root / "betas_csv" / f"{sub}_VoxelMetadata.csv", VOXEL_COLUMNS, rows)
    if with_brainmask:
        (root / "brainmasks").mkdir()
        nib.save(nib.Nifti1Image(brain.astype(np.uint8), np.diag([2.0, 2.0, 2.0, 1.0])),
                 root / "brainmasks" / f"{sub}_space-T1w_brainmask.nii.gz")
    mini = ThingsMiniature(root, root / "images", subject, responses, trials, membership, ijk)
    for t in trials:
        file = mini.images / t["concept"] / t["stimulus"]
        if t["stimulus"] not in mini.files:
            file.parent.mkdir(parents=True, exist_ok=True)
            side = int(rng.integers(30, 60))
            Image.fromarray(rng.integers(0, 256, (side, side, 3), dtype=np.uint8)).save(file, quality=90)
            mini.files[t["stimulus"]] = file
    return mini
