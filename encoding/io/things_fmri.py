"""``p2v import things-fmri``: a study directory from the THINGS-fMRI single-trial responses (THINGS-data).

Read as ViCCo-Group/THINGS-data documents them (``MRI/notebooks/fmri_usage.ipynb``,
``MRI/notebooks/working_with_rois.ipynb``, ``MRI/thingsmri/dataset.py``; docs/datasets.md):

* ``ROOT/betas_csv/sub-NN_ResponseData.h5``: voxels x trials (:mod:`encoding.io.things_tables`); only the ROI
  voxels' rows are read, a block at a time. Responses are kept as released (single-trial response estimates).
* ``ROOT/betas_csv/sub-NN_StimulusMetadata.csv``: one row per trial, row t the responses' column t (``trial_id``
  0..T-1): ``trial_type`` (``train``: an image seen once; ``test``: the 100 images shown in each of the 12
  sessions; catch trials are not in the table format), ``session``, ``run``, ``stimulus`` (file name),
  ``concept``.
* ``ROOT/betas_csv/sub-NN_VoxelMetadata.csv``: ``voxel_id``, ``voxel_x``, ``voxel_y``, ``voxel_z`` and one 0/1
  column per ROI (``V1``, ``lFFA``, ``glasser-V1``, ...). ``--rois COLUMN`` or ``NAME=COLUMN+COLUMN`` (the union).
* ``ROOT/brainmasks/sub-NN_space-T1w_brainmask.nii.gz`` where present: the voxel grid (``mask.nii.gz``), whose
  nonzero voxels in C order are the table's voxels, ``voxel_x, y, z`` their indices (nilearn's ``unmask``).
* Images: ``IMAGES/<concept>/<stimulus>``, the THINGS object images (default ``ROOT/images``), each resized once.

Splits: training = ``train`` trials, test = ``test`` trials; the repeat policy of
:func:`encoding.io.dataset_study.max_repeat_selection` (by design 8640 images x 1 and 100 x 12).
"""
from __future__ import annotations

from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.study import Study, load_study

from .dataset_study import DEFAULT_IMAGE_SIZE, NpyTarget, RepeatSelection, describe_rois, max_repeat_selection, \
    resize_image, write_study_tables
from .nifti import load_nifti
from .things_tables import ResponseData, as_integers, csv_header, open_response_data, read_csv_columns, \
    read_response_rows
from .volume import OVERLAP_RULES, lightbox_xy, resolve_overlaps

SPLITS = ("train", "test")
STIMULUS_COLUMNS = ("trial_type", "session", "subject_id", "trial_id", "stimulus", "concept")


@dataclass(frozen=True)
class ThingsLayout:
    """THINGS-data's paths for one subject under the THINGS-fMRI derivatives folder."""

    root: Path
    subject: int
    images: Path

    @property
    def sub(self) -> str:
        return f"sub-{self.subject:02d}"

    def table(self, what: str) -> Path:
        return self.root / "betas_csv" / f"{self.sub}_{what}"

    @property
    def brainmask(self) -> Path:
        return self.root / "brainmasks" / f"{self.sub}_space-T1w_brainmask.nii.gz"


@dataclass
class ThingsRois:
    names: list[str]
    rows: np.ndarray  # (V,) ascending rows of the responses (and of the voxel table)
    roi: np.ndarray  # (V,) object
    ijk: np.ndarray  # (V, 3) voxel_x, voxel_y, voxel_z
    specs: dict[str, str]
    overlap: dict
    left_out: int  # voxels of the table outside every chosen ROI
    table_ijk: np.ndarray  # (V_table, 3) every voxel's voxel_x, voxel_y, voxel_z


@dataclass
class ThingsPlan:
    layout: ThingsLayout
    responses: ResponseData
    split: np.ndarray  # (T,) 0 train, 1 test, -1 other trial types (left out)
    stimulus: np.ndarray  # (T,) object: file name
    concept: np.ndarray  # (T,) object
    n_sessions: int
    selections: dict[str, RepeatSelection]
    rois: ThingsRois
    mask: object | None  # the brain mask image, or None
    image_size: int


def _subject_exists(layout: ThingsLayout) -> None:
    folder = layout.root / "betas_csv"
    if not folder.is_dir():
        raise InputError("folder is missing (THINGS-data's single-trial tables)", folder)
    if not layout.table("ResponseData.h5").is_file():
        found = sorted({p.name.split("_")[0] for p in folder.glob("sub-*_ResponseData.h5")})
        raise InputError(f"subject {layout.subject} does not exist: betas_csv holds {', '.join(found) or 'none'}",
                         layout.table("ResponseData.h5"))


def _read_things_rois(layout: ThingsLayout, specs: Sequence[str], overlap: str, n_voxels: int,
                     voxel_id: np.ndarray) -> ThingsRois:
    """The ROI columns asked for, the voxels' coordinates; InputError for a column that is not 0/1."""
    path = layout.table("VoxelMetadata.csv")
    if not specs:
        raise InputError("no ROIs given (expected e.g. --rois V1 FFA=lFFA+rFFA)")
    header = csv_header(path)
    requests = []
    for spec in specs:
        name, sep, rest = str(spec).partition("=")
        columns = rest.split("+") if sep else [str(spec)]
        if not name or not all(columns):
            raise InputError(f"--rois {spec!r}: expected COLUMN or NAME=COLUMN+COLUMN")
        unknown = [c for c in columns if c not in header]
        if unknown:
            raise InputError(f"has no ROI column {unknown[0]!r}", path)
        requests.append((name if sep else columns[0], columns))
    wanted = list(dict.fromkeys(c for _, columns in requests for c in columns))
    table = read_csv_columns(path, ["voxel_id", "voxel_x", "voxel_y", "voxel_z", *wanted])
    ids = as_integers(table["voxel_id"], "voxel_id", path)
    if len(ids) != n_voxels or not np.array_equal(ids, voxel_id):
        raise InputError(f"lists {len(ids)} voxels; they are not ResponseData.h5's {n_voxels} voxel_id rows in order",
                         path)
    member = {}
    for column in wanted:
        values = np.array([float(v) if v else np.nan for v in table[column]])
        if not np.isin(values, (0.0, 1.0)).all():
            raise InputError(f"column {column!r} is not a 0/1 ROI column", path)
        member[column] = values == 1
    names, insides, record = [], [], {}
    for name, columns in requests:
        if name in names:
            raise InputError(f"ROI name {name!r} given twice")
        if any(c in name for c in "\t\r\n"):
            raise InputError(f"ROI name {name!r} holds a tab or line break (voxels.tsv cannot); name it: "
                             f"NAME={'+'.join(columns)!r}")
        inside = np.any([member[c] for c in columns], axis=0)
        if not inside.any():
            raise InputError(f"ROI {name} ({'+'.join(columns)}) has no voxels", path)
        names.append(name)
        insides.append(inside)
        record[name] = "+".join(columns)
    label, overlaps = resolve_overlaps(names, [path] * len(names), insides, overlap)
    rows = np.flatnonzero(label >= 0)
    ijk = np.stack([as_integers(table[c], c, path) for c in ("voxel_x", "voxel_y", "voxel_z")], axis=1)
    return ThingsRois(names, rows, np.array(names, dtype=object)[label[rows]], ijk[rows], record, overlaps,
                      int((~np.any(insides, axis=0)).sum()), ijk)


def _check_brainmask(layout: ThingsLayout, ijk_all: np.ndarray):
    """The brain mask where present, once its voxels in C order are shown to be the table's (or None)."""
    if not layout.brainmask.is_file():
        return None
    image = load_nifti(layout.brainmask)
    voxels = np.argwhere(np.asanyarray(image.dataobj) != 0)
    if len(voxels) != len(ijk_all) or not np.array_equal(voxels, ijk_all):
        raise InputError(f"has {len(voxels)} brain voxels that are not the voxel table's {len(ijk_all)} voxel_x/y/z "
                         "in order: which grid the table is on is unclear", layout.brainmask)
    return image


def _check_things_import(root, subject: int, rois: Sequence[str], out: Path, images=None,
                        image_size: int = DEFAULT_IMAGE_SIZE, overlap: str = "error",
                        force: bool = False) -> ThingsPlan:
    """Every check that reads no response, cheapest first; InputError, one line, for the first thing wrong."""
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if overlap not in OVERLAP_RULES:
        raise InputError(f"--overlap must be one of {', '.join(OVERLAP_RULES)}, got {overlap!r}")
    if int(image_size) < 8:
        raise InputError(f"--image-size must be at least 8 pixels, got {image_size}")
    root = Path(root)
    layout = ThingsLayout(root, int(subject), Path(images) if images else root / "images")
    _subject_exists(layout)
    path = layout.table("StimulusMetadata.csv")
    table = read_csv_columns(path, STIMULUS_COLUMNS)
    trial_id = as_integers(table["trial_id"], "trial_id", path)
    if not np.array_equal(trial_id, np.arange(len(trial_id))):
        raise InputError("trial_id must run 0..T-1 in row order (row t describes the responses' column t)", path)
    subject_id = as_integers(table["subject_id"], "subject_id", path)
    if (subject_id != layout.subject).any():
        raise InputError(f"lists trials of subject {int(subject_id[subject_id != layout.subject][0])}, not "
                         f"{layout.subject}", path)
    responses = open_response_data(layout.table("ResponseData.h5"))
    if responses.n_trials != len(trial_id):
        raise InputError(f"has {responses.n_trials} trial columns, {path.name} {len(trial_id)} rows",
                         responses.path)
    kind = np.array(table["trial_type"], dtype=object)
    split = np.select([kind == "train", kind == "test"], [0, 1], -1)
    stimulus, concept = np.array(table["stimulus"], dtype=object), np.array(table["concept"], dtype=object)
    if not (split == 0).any() or not (split == 1).any():
        raise InputError("needs both train and test trials (trial_type)", path)
    selections = {name: max_repeat_selection(stimulus[split == s].astype(str)) for s, name in enumerate(SPLITS)}
    roi_set = _read_things_rois(layout, rois, overlap, responses.n_voxels, responses.voxel_id)
    mask = _check_brainmask(layout, roi_set.table_ijk)
    if not layout.images.is_dir():
        raise InputError("folder of THINGS images is missing (pass --images, the folder of one sub-folder per "
                         "concept)", layout.images)
    concept_of = {str(s): str(c) for s, c in zip(stimulus, concept)}
    for sel in selections.values():
        for file in sel.images:
            if not (layout.images / concept_of[file] / file).is_file():
                raise InputError("image file is missing", layout.images / concept_of[file] / file)
    sessions = as_integers(table["session"], "session", path)
    return ThingsPlan(layout, responses, split, stimulus, concept, len(np.unique(sessions)), selections, roi_set,
                      mask, int(image_size))


def import_things_fmri(root, subject: int, rois: Sequence[str], out, images=None,
                       image_size: int = DEFAULT_IMAGE_SIZE, overlap: str = "error", force: bool = False,
                       name: str | None = None) -> Study:
    """Build a study directory from THINGS-fMRI's single-trial tables (module docstring).

    Parameters
    ----------
    root : path
        The THINGS-fMRI derivatives folder, holding ``betas_csv/`` (and ``brainmasks/``).
    subject : int
        ``sub-NN``.
    rois : sequence of str
        ``COLUMN`` of the voxel table (``V1``, ``lFFA``, ...) or ``NAME=COLUMN+COLUMN`` (the union).
    out : path
        Study directory, written atomically.
    images : path, optional
        The THINGS images, one sub-folder per concept (default ``root/images``).
    image_size : int
        Side of the square images kept in the study.
    overlap : {"error", "first", "drop"}
        A voxel inside several ROIs.
    force : bool
        Replace an existing ``out``.
    name : str, optional
        The study's name; ``out``'s directory name by default.

    Returns
    -------
    Study
        Memory-mapped, as :func:`encoding.study.load_study` opens it.

    Raises
    ------
    InputError
        For anything missing or inconsistent, in one line, before a response is read (and nothing is written).
    """
    out = Path(out)
    plan = _check_things_import(root, subject, rois, out, images, image_size, overlap, force)
    with atomic_directory(out, force=force) as tmp:
        nonfinite = _write_arrays(plan, tmp)
        _write_tables(plan, tmp, name or out.name, nonfinite)
    print("\n".join(summary_lines(plan, nonfinite)))
    return load_study(out)


def _write_arrays(plan: ThingsPlan, tmp: Path) -> int:
    """Images, then the ROI voxels' rows a block at a time; returns how many voxels had non-finite responses."""
    from PIL import Image

    size, rois = plan.image_size, plan.rois
    concept_of = {str(s): str(c) for s, c in zip(plan.stimulus, plan.concept)}
    slot = np.full(len(plan.split), -1)
    for s, name in enumerate(SPLITS):
        slot[plan.split == s] = plan.selections[name].slot
    bad = 0
    with ExitStack() as stack:
        responses = {}
        for name, sel in plan.selections.items():
            stimuli = NpyTarget.create(tmp / f"stimuli_{name}.npy", (len(sel.images), size, size, 3), np.uint8)
            stack.callback(stimuli.close)
            for n, file in enumerate(tqdm(sel.images, desc=f"{name} images", unit="img", leave=False)):
                with Image.open(plan.layout.images / concept_of[file] / file) as picture:
                    stimuli.write((n,), resize_image(np.asarray(picture.convert("RGB")), size))
            responses[name] = NpyTarget.create(tmp / f"responses_{name}.npy",
                                               (sel.n_repeats, len(sel.images), len(rois.rows)), np.float32)
            stack.callback(responses[name].close)
        kept = np.flatnonzero(slot >= 0)
        for start, block in tqdm(read_response_rows(plan.responses, rois.rows), desc="voxel blocks", leave=False):
            bad += int((~np.isfinite(block)).any(axis=1).sum())
            for t in kept:
                name = SPLITS[plan.split[t]]
                r, n = divmod(int(slot[t]), len(plan.selections[name].images))
                responses[name].write((r, n, start), block[:, t])
    return bad


def _write_tables(plan: ThingsPlan, tmp: Path, name: str, nonfinite: int) -> None:
    rois, layout = plan.rois, plan.layout
    x, y = lightbox_xy(rois.ijk)
    voxels = {"voxel": np.arange(len(rois.rows)), "roi": rois.roi, "x": x, "y": y,
              "i": rois.ijk[:, 0], "j": rois.ijk[:, 1], "k": rois.ijk[:, 2]}
    mask = None
    if plan.mask is not None:
        import nibabel as nib

        union = np.zeros(plan.mask.shape[:3], np.uint8)
        union[tuple(rois.ijk.T)] = 1
        mask = nib.Nifti1Image(union, plan.mask.affine)
        mask.set_data_dtype(np.uint8)
    metadata = {
        "source": "p2v import things-fmri", "dataset": "THINGS-fMRI",
        "release": "THINGS-data single-trial responses, table format (betas_csv)",
        "flatmap": "lightbox mosaic of axial slices (x = i, y = j within each slice's panel)",
        "things": {
            "root": str(layout.root), "subject": layout.subject, "images": str(layout.images),
            "files": [str(layout.table(w)) for w in ("ResponseData.h5", "StimulusMetadata.csv", "VoxelMetadata.csv")],
            "brainmask": str(layout.brainmask) if plan.mask is not None else None,
            "sessions": plan.n_sessions, "trials": len(plan.split),
            "trials_left_out": int((plan.split < 0).sum()),
            "split": "train: trial_type train; test: trial_type test",
            "repeat_policy": "per split, only the images seen the most times; repeats in time order",
            "train": plan.selections["train"].record(), "test": plan.selections["test"].record(),
            "stimulus": {n: sel.images for n, sel in plan.selections.items()},
            "units": f"as released ({plan.responses.dtype} stored as float32)",
            "image_size": plan.image_size, "image_resize": "whole image, antialiased bilinear (PIL), never cropped",
            "rois": rois.specs, "roi_overlap": rois.overlap, "voxels_left_out": rois.left_out,
            "voxels_with_nonfinite_responses": nonfinite,
        },
    }
    write_study_tables(tmp, name, layout.sub, rois.names, voxels, metadata, mask)


def summary_lines(plan: ThingsPlan, nonfinite: int) -> list[str]:
    """What was read and what was left out, one line each."""
    rois, counts = plan.rois, {s: int((plan.split == s).sum()) for s in (0, 1, -1)}
    return [
        f"THINGS-fMRI {plan.layout.sub}: {len(plan.split)} trials of {plan.n_sessions} sessions ({counts[0]} train, "
        f"{counts[1]} test; left out: {counts[-1]} of other trial types), {plan.responses.n_voxels} voxels in "
        f"{plan.responses.path.name}",
        *(plan.selections[n].describe(n) for n in SPLITS),
        f"{describe_rois(rois.names, rois.roi)}; left out: {rois.left_out} outside every chosen ROI, "
        f"{rois.overlap['voxels']} in several ROIs (--overlap {rois.overlap['rule']})",
        (f"responses: as released ({plan.responses.dtype} -> float32)"
         + (f"; {nonfinite} voxels with non-finite responses kept (the fit excludes them)" if nonfinite else "")),
    ]
