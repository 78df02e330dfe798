"""Where the NSD data manual puts one subject's files, and the study's ROIs read from the NSD's atlases.

ROIs are asked for as ``ATLAS`` (each labelled region of the atlas an ROI, named as its ``.ctab`` names it),
``ATLAS:LABEL`` (one region) or ``NAME=ATLAS:LABEL+LABEL...`` (the union of regions, one ROI named NAME), e.g.
``V1=prf-visualrois:V1v+V1d floc-faces:FFA-1``. An atlas is a volume on the subject's functional grid
(``nsddata/ppdata/subjNN/<space>/roi/<atlas>.nii.gz``, ``lh.``/``rh.`` versions included) or, on fsaverage, a
pair of label files ``nsddata/freesurfer/fsaverage/label/{lh,rh}.<atlas>.mgz``. Label names come from
``<atlas>.mgz.ctab`` in the subject's FreeSurfer ``label`` folder (as the Algonauts 2023 preparation reads
them) or fsaverage's (as nsd_access reads them); where both exist they must agree.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.base.errors import InputError
from encoding.surface import HEMIS, MESHES

from .nsd_files import HEMI_PREFIX, VolumeAtlas, VoxelIndex, find_ctab, read_surface_labels, read_volume_atlas
from .volume import resolve_overlaps


@dataclass(frozen=True)
class NsdLayout:
    """The manual's paths for one subject, space and beta version under the NSD root."""

    root: Path
    subject: int
    space: str
    betas: str

    @property
    def subj(self) -> str:
        return f"subj{self.subject:02d}"

    @property
    def responses_tsv(self) -> Path:
        return self.root / "nsddata" / "ppdata" / self.subj / "behav" / "responses.tsv"

    @property
    def expdesign(self) -> Path:
        return self.root / "nsddata" / "experiments" / "nsd" / "nsd_expdesign.mat"

    @property
    def brick(self) -> Path:
        return self.root / "nsddata_stimuli" / "stimuli" / "nsd" / "nsd_stimuli.hdf5"

    @property
    def betas_dir(self) -> Path:
        return self.root / "nsddata_betas" / "ppdata" / self.subj / self.space / self.betas

    def session_files(self, session: int) -> dict[str, Path]:
        """``hdf5``/``nifti`` paths of a volume session, ``left``/``right`` of an fsaverage one."""
        stem = f"betas_session{session:02d}"
        if self.space == "fsaverage":
            return {h: self.betas_dir / f"{HEMI_PREFIX[h]}.{stem}.mgh" for h in HEMIS}
        return {"hdf5": self.betas_dir / f"{stem}.hdf5", "nifti": self.betas_dir / f"{stem}.nii.gz"}

    def roi_volume(self, atlas: str) -> Path:
        return self.root / "nsddata" / "ppdata" / self.subj / self.space / "roi" / f"{atlas}.nii.gz"

    def roi_surface(self, atlas: str, hemi: str) -> Path:
        return self.root / "nsddata" / "freesurfer" / "fsaverage" / "label" / f"{HEMI_PREFIX[hemi]}.{atlas}.mgz"

    def ctab_candidates(self, atlas: str) -> list[Path]:
        base = atlas[3:] if atlas[:3] in ("lh.", "rh.") else atlas  # one table names both hemispheres' labels
        folders = ["fsaverage"] if self.space == "fsaverage" else [self.subj, "fsaverage"]
        return [self.root / "nsddata" / "freesurfer" / f / "label" / f"{base}.mgz.ctab" for f in folders]


@dataclass
class RoiRequest:
    """One ``--rois`` word: the ROI's name (None: the label's own), its atlas and labels (none: all of them)."""

    name: str | None
    atlas: str
    labels: list[str]


def _parse_roi_request(spec: str) -> RoiRequest:
    """``ATLAS``, ``ATLAS:LABEL`` or ``NAME=ATLAS:LABEL+LABEL...`` (module docstring)."""
    name, sep, rest = str(spec).partition("=")
    if not sep:
        name, rest = None, str(spec)
    atlas, _, labels = rest.partition(":")
    words = [w for w in labels.split("+") if w] if labels else []
    if not atlas or (sep and not name) or (labels and not words) or (sep and not words):
        raise InputError(f"--rois {spec!r}: expected ATLAS, ATLAS:LABEL or NAME=ATLAS:LABEL+LABEL")
    if name is None and len(words) > 1:
        raise InputError(f"--rois {spec!r}: name the union of several labels, NAME={rest}")
    return RoiRequest(name, atlas, words)


@dataclass
class NsdRois:
    """The study's voxels (or vertices): their ROI, where they are, and what was left out."""

    names: list[str]
    roi: np.ndarray  # (V,) object
    index: VoxelIndex
    atlas: VolumeAtlas | None  # the grid of a volume study (the first atlas)
    specs: dict[str, str]  # ROI -> "atlas:label+label"
    files: dict[str, Path]  # atlas file(s) read
    overlap: dict
    left_out: int  # labelled voxels of the atlases outside every chosen ROI

    @property
    def n_voxels(self) -> int:
        return len(self.roi)


def read_rois(layout: NsdLayout, specs: Sequence[str], overlap: str) -> NsdRois:
    """The ROIs asked for, on the subject's grid or fsaverage's vertices; InputError naming the file at fault."""
    if not specs:
        raise InputError("no ROIs given (expected e.g. --rois V1=prf-visualrois:V1v+V1d floc-faces:FFA-1)")
    requests = [_parse_roi_request(s) for s in specs]
    labels, tables, files, grid = {}, {}, {}, None
    for atlas in dict.fromkeys(r.atlas for r in requests):
        if layout.space == "fsaverage":
            n = MESHES["fsaverage"]
            paths = {h: layout.roi_surface(atlas, h) for h in HEMIS}
            labels[atlas] = np.concatenate([read_surface_labels(paths[h], n) for h in HEMIS])
            files.update({f"{HEMI_PREFIX[h]}.{atlas}": paths[h] for h in HEMIS})
        else:
            read = read_volume_atlas(layout.roi_volume(atlas), grid)
            grid = grid or read
            labels[atlas], files[atlas] = read.labels, read.path
        tables[atlas] = find_ctab(layout.ctab_candidates(atlas))
    names, paths, insides, record = [], [], [], {}
    for request in requests:
        ctab_path, table = tables[request.atlas]
        by_name = {label: value for value, label in table.items() if value > 0}
        wanted = request.labels or [label for label, value in by_name.items() if (labels[request.atlas] == value).any()]
        unknown = [w for w in wanted if w not in by_name]
        if unknown:
            raise InputError(f"has no label {unknown[0]!r} (labels: {', '.join(by_name)})", ctab_path)
        if not wanted:
            raise InputError(f"labels no voxels with any of its labels ({', '.join(by_name)})", files.get(
                request.atlas, ctab_path))
        groups = [(request.name, wanted)] if request.name else [(w, [w]) for w in wanted]
        for name, group in groups:
            inside = np.isin(labels[request.atlas], [by_name[w] for w in group])
            if not inside.any():
                raise InputError(f"ROI {name} ({request.atlas}:{'+'.join(group)}) has no voxels", files.get(
                    request.atlas, ctab_path))
            if name in names:
                raise InputError(f"ROI name {name!r} given twice")
            if any(c in name for c in "\t\r\n"):
                raise InputError(f"ROI name {name!r} holds a tab or line break (voxels.tsv cannot)")
            names.append(name)
            paths.append(files.get(request.atlas, ctab_path))
            insides.append(inside)
            record[name] = f"{request.atlas}:{'+'.join(group)}"
    unit = "vertex" if layout.space == "fsaverage" else "voxel"
    label, overlaps = resolve_overlaps(names, paths, insides, overlap, unit=unit)
    labelled = np.any([values > 0 for values in labels.values()], axis=0)
    left_out = int((labelled & ~np.any(insides, axis=0)).sum())
    if layout.space == "fsaverage":
        keep = np.flatnonzero(label >= 0)  # left hemisphere first, by vertex
        n = MESHES["fsaverage"]
        index = VoxelIndex(hemi=np.where(keep < n, "left", "right").astype(object), vertex=np.where(keep < n, keep,
                                                                                                     keep - n))
        roi = np.array(names, dtype=object)[label[keep]]
    else:
        ijk = np.argwhere(label >= 0)  # lexicographic (i, j, k), as p2v import orders a volume's voxels
        index = VoxelIndex(ijk=ijk)
        roi = np.array(names, dtype=object)[label[tuple(ijk.T)]]
    return NsdRois(names, roi, index, grid, record, files, overlaps, left_out)
