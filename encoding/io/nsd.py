"""``p2v import nsd``: a study directory from a Natural Scenes Dataset (NSD) tree, one session at a time.

The tree is laid out as the NSD data manual (cvnlab.slite.page) describes it; docs/datasets.md lists the pages
and the loaders followed (tknapen/nsd_access ``nsd_access/nsda.py``, gifale95/algonauts_2023
``code/01_challenge_data_preparation/challenge_data_preparation.py``, cvnlab/nsdcode
``examples/examples_nsdmapdata.py``). What is read:

* **Trials -> images.** ``nsddata/ppdata/subjNN/behav/responses.tsv`` (one row per stimulus trial: ``SESSION``,
  ``RUN``, ``TRIAL``, ``73KID``, 1-based) where present, else ``nsddata/experiments/nsd/nsd_expdesign.mat``:
  trial t of the subject shows 73KID ``subjectim[NN-1, masterordering[t]-1]`` (both 1-based), session s holding
  trials ``(s-1)*T .. s*T-1`` (T = len(masterordering) / the 40 planned sessions, 750). With both, they must
  agree. ``sharedix`` (1-based 73KIDs) names the shared images.
* **Splits.** Training: the subject's own (non-shared) images; test: the shared images it saw; every
  presentation kept, repeat r the r-th in time. Images seen fewer times than the most-seen of their split are
  dropped and counted (:func:`encoding.io.dataset_study.max_repeat_selection`).
* **Betas** ``nsddata_betas/ppdata/subjNN/<space>/betas_fithrf_GLMdenoise_RR/``, one session file at a time
  (:mod:`encoding.io.nsd_files`): HDF5 (only the ROI voxels' chunks read) or NIfTI for func1pt8mm/func1mm,
  ``{lh,rh}.betas_sessionNN.mgh`` on fsaverage. int16 / 300 = percent signal change. ``zscore_sessions``:
  each voxel z-scored over each session's trials (population sd, a constant voxel 0, as scikit-learn's
  StandardScaler in the Algonauts 2023 preparation).
* **ROIs**: atlas volumes ``nsddata/ppdata/subjNN/<space>/roi/<atlas>.nii.gz`` or fsaverage labels
  ``nsddata/freesurfer/fsaverage/label/{lh,rh}.<atlas>.mgz``, named by ``<atlas>.mgz.ctab``.
* **Images**: ``nsddata_stimuli/stimuli/nsd/nsd_stimuli.hdf5`` ``imgBrick`` row 73KID - 1, only the study's,
  each resized once to ``image_size``.

Every check that reads no beta comes first (:func:`check_nsd_import`); then the arrays are filled in place
(:mod:`encoding.io.dataset_study`), so the peak memory is one session's betas at the ROI voxels, whatever the
number of sessions.
"""
from __future__ import annotations

import re
import warnings
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.base.tsv import read_tsv
from encoding.study import Study, load_study
from encoding.surface import MESHES, flat_xy, load_mesh

from .dataset_study import DEFAULT_IMAGE_SIZE, NpyTarget, RepeatSelection, describe_rois, max_repeat_selection, \
    resize_image, write_study_tables
from .nsd_files import INT16_FACTOR, N_73K, SessionBetas, check_brick, open_hdf5_session, open_mgh_session, \
    open_nifti_session, read_session
from .nsd_layout import NsdLayout, NsdRois, read_rois
from .volume import OVERLAP_RULES, lightbox_xy

SPACES = ("func1pt8mm", "func1mm", "fsaverage")
BETAS = "betas_fithrf_GLMdenoise_RR"
PLANNED_SESSIONS = 40
#: Core sessions each subject completed (the manual's "Technical notes"): the design's sessions without responses.tsv.
COMPLETED_SESSIONS = (40, 40, 32, 30, 40, 32, 40, 30)
SPLITS = ("train", "test")


@dataclass
class NsdTrials:
    """The subject's trials in time order: session and 73KID (1-based) of each, and the shared images."""

    session: np.ndarray  # (T,)
    kid73: np.ndarray  # (T,)
    shared: np.ndarray  # sharedix: the shared images' 73KIDs
    trials_per_session: int
    table: str  # which file gave the trials


def _parse_sessions(text: str | Sequence[int] | None) -> list[int] | None:
    """``"1-8,12"`` -> [1, ..., 8, 12]; a list passes through; None means every session of the design."""
    if text is None or not isinstance(text, str):
        return None if text is None else sorted({int(s) for s in text})
    sessions = set()
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match:
            raise InputError(f"--sessions {text!r}: expected numbers and ranges such as 1-8,12")
        first, last = int(match[1]), int(match[2] or match[1])
        sessions.update(range(first, last + 1))
    return sorted(sessions)


def _read_expdesign(path: Path) -> dict[str, np.ndarray]:
    """``masterordering``, ``subjectim``, ``sharedix`` of ``nsd_expdesign.mat`` (MATLAB v5, 1-based)."""
    from scipy.io import loadmat

    if not path.is_file():
        raise InputError("file is missing", path)
    names = ("masterordering", "subjectim", "sharedix")
    try:
        mat = loadmat(path, variable_names=names)
    except (NotImplementedError, ValueError, OSError) as exc:
        raise InputError(f"cannot be read as a MATLAB file ({type(exc).__name__}: {exc})", path) from None
    missing = [n for n in names if n not in mat]
    if missing:
        raise InputError(f"has no {', '.join(missing)}", path)
    return {"masterordering": np.asarray(mat["masterordering"]).astype(np.int64).ravel(),
            "subjectim": np.atleast_2d(np.asarray(mat["subjectim"]).astype(np.int64)),
            "sharedix": np.asarray(mat["sharedix"]).astype(np.int64).ravel()}


def _read_trials(layout: NsdLayout) -> NsdTrials:
    """The trial -> 73KID join (module docstring), from responses.tsv or the design; checked against each other."""
    design = _read_expdesign(layout.expdesign)
    order, subjectim = design["masterordering"], design["subjectim"]
    if layout.subject > subjectim.shape[0]:
        raise InputError(f"subject {layout.subject} does not exist: subjectim has {subjectim.shape[0]} rows",
                         layout.expdesign)
    if len(order) % PLANNED_SESSIONS or order.min() < 1 or order.max() > subjectim.shape[1]:
        raise InputError(f"masterordering must hold {PLANNED_SESSIONS} sessions' trials of 1-based indices into "
                         f"subjectim's {subjectim.shape[1]} columns", layout.expdesign)
    per_session = len(order) // PLANNED_SESSIONS
    from_design = subjectim[layout.subject - 1, order - 1]
    if not layout.responses_tsv.is_file():
        n = COMPLETED_SESSIONS[layout.subject - 1] * per_session
        return NsdTrials(np.repeat(np.arange(1, n // per_session + 1), per_session), from_design[:n],
                         design["sharedix"], per_session, "nsd_expdesign.mat (masterordering, subjectim)")
    path = layout.responses_tsv
    table = read_tsv(path, required=("SUBJECT", "SESSION", "RUN", "TRIAL", "73KID"))
    columns = {c: np.asarray(table[c]) for c in ("SUBJECT", "SESSION", "RUN", "TRIAL", "73KID")}
    if any(v.dtype.kind not in "iu" for v in columns.values()):
        raise InputError("columns SUBJECT, SESSION, RUN, TRIAL and 73KID must hold integers", path)
    if (columns["SUBJECT"] != layout.subject).any():
        raise InputError(f"lists trials of subject {int(columns['SUBJECT'][columns['SUBJECT'] != layout.subject][0])}"
                         f", not {layout.subject}", path)
    rows = np.lexsort((columns["TRIAL"], columns["RUN"], columns["SESSION"]))  # time order within each session
    session, kid73 = columns["SESSION"][rows], columns["73KID"][rows]
    sessions, counts = np.unique(session, return_counts=True)
    outside = sessions[(sessions < 1) | (sessions > PLANNED_SESSIONS)]
    if outside.size:
        raise InputError(f"session {int(outside[0])} is outside the design's 1-{PLANNED_SESSIONS}", path)
    short = np.flatnonzero(counts != per_session)
    if short.size:
        raise InputError(f"session {int(sessions[short[0]])} lists {int(counts[short[0]])} trials; the design's "
                         f"sessions hold {per_session}", path)
    position = (session - 1) * per_session + (np.arange(len(session)) - np.repeat(np.cumsum(counts) - counts, counts))
    disagree = np.flatnonzero(from_design[position] != kid73)
    if disagree.size:
        t = int(disagree[0])
        raise InputError(f"session {int(session[t])} trial {int(position[t] % per_session) + 1} shows 73KID "
                         f"{int(kid73[t])} where nsd_expdesign.mat has {int(from_design[position[t]])}", path)
    return NsdTrials(session, kid73, design["sharedix"], per_session, "responses.tsv")


@dataclass
class NsdPlan:
    """A checked import: which trials go where, which files hold them, which voxels are kept."""

    layout: NsdLayout
    trials: NsdTrials
    sessions: list[int]
    chosen: np.ndarray  # (T_chosen,) indices into trials of the chosen sessions
    split: np.ndarray  # (T_chosen,) 0 train, 1 test
    selections: dict[str, RepeatSelection]
    sources: list[SessionBetas]
    rois: NsdRois
    image_size: int


def check_nsd_import(root, subject: int, space: str, rois: Sequence[str], out: Path, sessions=None,
                     image_size: int = DEFAULT_IMAGE_SIZE, overlap: str = "error", force: bool = False) -> NsdPlan:
    """Every check that reads no beta, cheapest first; InputError, one line, for the first thing wrong."""
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if not 1 <= int(subject) <= len(COMPLETED_SESSIONS):
        raise InputError(f"subject {subject} does not exist: the NSD has subjects 1-{len(COMPLETED_SESSIONS)}")
    if space not in SPACES:
        raise InputError(f"--space must be one of {', '.join(SPACES)}, got {space!r}")
    if overlap not in OVERLAP_RULES:
        raise InputError(f"--overlap must be one of {', '.join(OVERLAP_RULES)}, got {overlap!r}")
    if int(image_size) < 8:
        raise InputError(f"--image-size must be at least 8 pixels, got {image_size}")
    layout = NsdLayout(Path(root), int(subject), space, BETAS)
    if not layout.root.is_dir():
        raise InputError("NSD root folder does not exist", layout.root)
    trials = _read_trials(layout)
    in_design = sorted(set(trials.session.tolist()))
    wanted = _parse_sessions(sessions) or in_design
    absent = [s for s in wanted if s not in in_design]
    if absent:
        raise InputError(f"session {absent[0]} is not among {layout.subj}'s sessions in {trials.table} "
                         f"({_ranges(in_design)})")
    chosen = np.flatnonzero(np.isin(trials.session, wanted))
    kid = trials.kid73[chosen]
    outside = np.flatnonzero((kid < 1) | (kid > N_73K))
    if outside.size:
        t = chosen[outside[0]]
        raise InputError(f"session {int(trials.session[t])} shows 73KID {int(trials.kid73[t])}, outside the "
                         f"stimulus brick's 1-{N_73K}", layout.responses_tsv if trials.table == "responses.tsv"
                         else layout.expdesign)
    split = np.isin(kid, trials.shared).astype(int)
    if not split.any() or split.all():
        raise InputError(f"sessions {_ranges(wanted)} show {'no' if not split.any() else 'only'} shared images: "
                         "the study needs both a training and a test split")
    selections = {name: max_repeat_selection(kid[split == s]) for s, name in enumerate(SPLITS)}
    roi_set = read_rois(layout, rois, overlap)
    sources = [_session_source(layout, s, roi_set, trials.trials_per_session) for s in wanted]
    check_brick(layout.brick)
    if space == "fsaverage":
        load_mesh(space)  # the flat positions need it: a missing mesh is said here, before the betas
    return NsdPlan(layout, trials, wanted, chosen, split, selections, sources, roi_set, int(image_size))


def _session_source(layout: NsdLayout, session: int, rois: NsdRois, per_session: int) -> SessionBetas:
    files = layout.session_files(session)
    if layout.space == "fsaverage":
        source = open_mgh_session(session, files, MESHES["fsaverage"])
    elif files["hdf5"].is_file():  # the manual's fast format: one voxel's trials per chunk
        source = open_hdf5_session(session, files["hdf5"], rois.atlas.labels.shape)
    elif files["nifti"].is_file():
        source = open_nifti_session(session, files["nifti"], rois.atlas)
    else:
        raise InputError(f"file is missing (nor is {files['nifti'].name} there); pass --sessions to import the "
                         "sessions you have", files["hdf5"])
    if source.n_trials != per_session:
        raise InputError(f"holds {source.n_trials} trials, the design's sessions {per_session}", source.paths[0])
    return source


def _ranges(values: Sequence[int]) -> str:
    """[1, 2, 3, 7] -> "1-3, 7"."""
    values, out = sorted(values), []
    for v in values:
        if out and v == out[-1][1] + 1:
            out[-1][1] = v
        else:
            out.append([v, v])
    return ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in out)


def _zscore_session(block: np.ndarray) -> np.ndarray:
    """Each voxel over the session's trials: population sd, NaN ignored, a constant voxel 0 (StandardScaler)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN voxel stays NaN
        mean = np.nanmean(block, axis=0)
        sd = np.nanstd(block, axis=0)
    sd[~(sd > 0)] = 1.0
    return ((block - mean) / sd).astype(np.float32)


def import_nsd(root, subject: int, space: str, rois: Sequence[str], out, sessions=None,
               zscore_sessions: bool = False, image_size: int = DEFAULT_IMAGE_SIZE, overlap: str = "error",
               force: bool = False, name: str | None = None) -> Study:
    """Build a study directory from an NSD tree (module docstring).

    Parameters
    ----------
    root : path
        The NSD root, holding ``nsddata/``, ``nsddata_betas/`` and ``nsddata_stimuli/``.
    subject : int
        1-8 (``subjNN``).
    space : {"func1pt8mm", "func1mm", "fsaverage"}
    rois : sequence of str
        ``ATLAS`` (each of its labels an ROI), ``ATLAS:LABEL``, or ``NAME=ATLAS:LABEL+LABEL...`` (the union).
    out : path
        Study directory, written atomically.
    sessions : str or sequence of int, optional
        A subset (``"1-8,12"``); default every session of the trial table.
    zscore_sessions : bool
        z-score each voxel over each session's trials.
    image_size : int
        Side of the square images kept in the study.
    overlap : {"error", "first", "drop"}
        A voxel inside several ROIs (see :func:`encoding.io.volume.parse_roi_masks`).
    force : bool
        Overwrite ``out``.
    name : str, optional
        Study name (default ``out``'s name).

    Returns
    -------
    Study
        The study as written, memory-mapped.

    Raises
    ------
    InputError
        One line, before any beta is read, for anything missing or inconsistent; nothing is written.
    """
    out = Path(out)
    plan = check_nsd_import(root, subject, space, rois, out, sessions, image_size, overlap, force)
    with atomic_directory(out, force=force) as tmp:
        nonfinite = _write_arrays(plan, tmp, zscore_sessions)
        _write_tables(plan, tmp, name or out.name, zscore_sessions, nonfinite)
    study = load_study(out)
    print("\n".join(summary_lines(plan, zscore_sessions, nonfinite)))
    return study


def _write_arrays(plan: NsdPlan, tmp: Path, zscore_sessions: bool) -> int:
    """Images, then one session at a time into the responses; returns how many voxels had non-finite betas."""
    import h5py

    size, n_voxels = plan.image_size, plan.rois.n_voxels
    with ExitStack() as stack:
        stimuli, responses = {}, {}
        for name, sel in plan.selections.items():
            stimuli[name] = NpyTarget.create(tmp / f"stimuli_{name}.npy", (len(sel.images), size, size, 3), np.uint8)
            responses[name] = NpyTarget.create(tmp / f"responses_{name}.npy", (sel.n_repeats, len(sel.images),
                                                                               n_voxels), np.float32)
            stack.callback(stimuli[name].close)
            stack.callback(responses[name].close)
        with h5py.File(plan.layout.brick, "r") as handle:
            brick = handle["imgBrick"]
            for name, sel in plan.selections.items():
                for n, kid in enumerate(tqdm(sel.images, desc=f"{name} images", unit="img", leave=False)):
                    stimuli[name].write((n,), resize_image(brick[int(kid) - 1], size))  # 73KID is 1-based
        slot = np.empty(len(plan.chosen), dtype=int)
        for s, name in enumerate(SPLITS):
            slot[plan.split == s] = plan.selections[name].slot
        session = plan.trials.session[plan.chosen]
        bad = np.zeros(n_voxels, bool)
        for source in tqdm(plan.sources, desc="sessions", unit="session", leave=False):
            block = read_session(source, plan.rois.index)  # (trials, V): the only betas in memory
            bad |= ~np.isfinite(block).all(axis=0)
            if zscore_sessions:
                block = _zscore_session(block)
            for row, t in enumerate(np.flatnonzero(session == source.session)):  # the file's trials in time order
                if slot[t] < 0:
                    continue  # its image is seen fewer times than its split's most-seen
                name = SPLITS[plan.split[t]]
                responses[name].write(divmod(int(slot[t]), len(plan.selections[name].images)), block[row])
    return int(bad.sum())


def _write_tables(plan: NsdPlan, tmp: Path, name: str, zscore_sessions: bool, nonfinite: int) -> None:
    rois, layout = plan.rois, plan.layout
    voxels = {"voxel": np.arange(rois.n_voxels), "roi": rois.roi}
    metadata = {"source": "p2v import nsd", "dataset": "NSD", "release": f"{layout.betas} ({layout.space})"}
    if layout.space == "fsaverage":
        voxels["x"], voxels["y"] = flat_xy(load_mesh("fsaverage"), rois.index.hemi, rois.index.vertex)
        voxels.update(hemi=rois.index.hemi, vertex=rois.index.vertex)
        metadata.update(mesh="fsaverage", flatmap="the fsaverage flat patch (nilearn), hemispheres side by side")
        mask = None
    else:
        import nibabel as nib

        ijk = rois.index.ijk
        voxels["x"], voxels["y"] = lightbox_xy(ijk)
        voxels.update(i=ijk[:, 0], j=ijk[:, 1], k=ijk[:, 2])
        union = np.zeros(rois.atlas.labels.shape, np.uint8)
        union[tuple(ijk.T)] = 1
        mask = nib.Nifti1Image(union, rois.atlas.affine)
        mask.set_data_dtype(np.uint8)
        metadata["flatmap"] = "lightbox mosaic of axial slices (x = i, y = j within each slice's panel)"
    in_design = sorted(set(plan.trials.session.tolist()))
    metadata["nsd"] = {
        "root": str(layout.root), "subject": layout.subject, "space": layout.space, "betas": layout.betas,
        "trial_table": plan.trials.table, "trials_per_session": plan.trials.trials_per_session,
        "sessions": plan.sessions, "sessions_left_out": [s for s in in_design if s not in plan.sessions],
        "session_files": {str(s.session): [str(p) for p in s.paths] for s in plan.sources},
        "units": "z-scored per session and voxel" if zscore_sessions else "percent signal change",
        "scaling": sorted({_scaling(s) for s in plan.sources}),
        "zscore_sessions": bool(zscore_sessions),
        "split": "train: the subject's own (non-shared) images; test: the shared (sharedix) images it saw",
        "repeat_policy": "per split, only the images seen the most times; repeats in time order",
        "train": plan.selections["train"].record(), "test": plan.selections["test"].record(),
        "73KID": {name: sel.images for name, sel in plan.selections.items()},
        "image_size": plan.image_size, "image_resize": "whole image, antialiased bilinear (PIL), never cropped",
        "rois": rois.specs, "roi_files": {k: str(v) for k, v in rois.files.items()}, "roi_overlap": rois.overlap,
        "labelled_voxels_left_out": rois.left_out, "voxels_with_nonfinite_betas": nonfinite,
    }
    write_study_tables(tmp, name, layout.subj, rois.names, voxels, metadata, mask)


def summary_lines(plan: NsdPlan, zscore_sessions: bool, nonfinite: int) -> list[str]:
    """What was read and what was left out, one line each."""
    layout, rois = plan.layout, plan.rois
    in_design = sorted(set(plan.trials.session.tolist()))
    left = [s for s in in_design if s not in plan.sessions]
    kinds = sorted({s.kind for s in plan.sources})
    unit = "vertices" if layout.space == "fsaverage" else "voxels"
    lines = [
        f"NSD {layout.subj} {layout.space} {layout.betas}: read sessions {_ranges(plan.sessions)} ({', '.join(kinds)}; "
        f"{len(plan.chosen)} trials from {plan.trials.table}); left out: "
        f"{_ranges(left) if left else 'no session'} of the {len(in_design)} in the trial table",
        *(plan.selections[n].describe(n) for n in SPLITS),
        f"{describe_rois(rois.names, rois.roi, unit)}; left out: {rois.left_out} labelled {unit} of the atlases "
        f"outside every chosen ROI, {rois.overlap[unit]} in several ROIs (--overlap {rois.overlap['rule']})",
        (f"betas: {'; '.join(sorted({_scaling(s) for s in plan.sources}))} -> percent signal change"
         + ("; z-scored per session" if zscore_sessions else "")
         + (f"; {nonfinite} {unit} with non-finite betas kept (the fit excludes them)" if nonfinite else "")),
    ]
    return lines


def _scaling(source: SessionBetas) -> str:
    return f"{source.dtype} / {INT16_FACTOR:g}" if source.scale != 1.0 else f"{source.dtype} as stored"
