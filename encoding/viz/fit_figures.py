"""A fit's figures written to a folder, the job of ``p2v figures``: the accuracy and best-layer flatmaps (PNG,
SVG), the same maps as NIfTI volumes on the study mask's grid or GIFTI per hemisphere, the brain views of an
MNI152 study, the cortex views of a surface (or projected MNI152) study, and the variance-partition maps of a
``--joint`` fit, with ``figures.json`` saying what is there.

The drawing is :mod:`.flatmaps`, :mod:`.volume_views` and :mod:`.cortex_views`; :func:`write_figures` loads the
fit and its study, checks them, draws, and writes the folder atomically.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.fit import FitDirectory, load_fit
from encoding.study import Study

from .colours import accuracy_vmax
from .cortex_views import write_flat_cortex
from .flatmap_data import FlatmapData, flatmap_data
from .flatmaps import (
    adds_most,
    plot_accuracy_map,
    plot_adds_most_map,
    plot_layer_map,
    plot_unique_map,
    unique_r2,
    unique_vmax,
)
from .volume_views import write_brain_figures

#: What the layer maps hold, in figures.json.
LAYER_CODE_NOTE = "best space code (see layer_codes), 0 = not fitted"


@dataclass
class FigurePaths:
    """Files written by :func:`write_figures`."""

    out: Path
    accuracy_png: Path
    accuracy_svg: Path
    layer_png: Path
    layer_svg: Path
    accuracy_nifti: Path | None
    layer_nifti: Path | None
    partition_png: list[Path] = field(default_factory=list)  # unique_<space>.png per space, then adds_most.png


@dataclass
class FitAndStudy:
    """A fit directory and the study it was fitted on, checked to match (:func:`load_fit_and_study`)."""

    fit: FitDirectory
    study_path: Path
    study: Study


def load_fit_and_study(fit: str | Path, study: str | Path | None = None) -> FitAndStudy:
    """Load a fit and its study (``study``, else fit.json's ``study``); InputError when missing or mismatched."""
    from encoding.study import load_study

    fit_dir = load_fit(fit)
    study_path = Path(study) if study is not None else Path(fit_dir.meta.get("study", ""))
    if not str(study_path) or not study_path.exists():
        raise InputError("study directory not found; pass --study",
                         study_path if str(study_path) else Path(fit) / "fit.json")
    study_obj = load_study(study_path)
    if study_obj.n_voxels != fit_dir.n_voxels:
        raise InputError(f"has {fit_dir.n_voxels} voxels, study {study_path} has {study_obj.n_voxels}",
                         fit_dir.path / "voxels.tsv")
    return FitAndStudy(fit_dir, study_path, study_obj)


def _write_flatmaps(tmp: Path, data: FlatmapData, name: str) -> None:
    """``accuracy_map`` and ``layer_map``, each as PNG and SVG."""
    accuracy = plot_accuracy_map(data, title=f"{name}: prediction accuracy (test r)")
    accuracy.savefig(tmp / "accuracy_map.png", dpi=150)
    accuracy.savefig(tmp / "accuracy_map.svg", dpi=150)
    layer = plot_layer_map(data, title=f"{name}: best space per voxel")
    layer.savefig(tmp / "layer_map.png", dpi=150)
    layer.savefig(tmp / "layer_map.svg", dpi=150)


def layer_codes(data: FlatmapData) -> dict[str, int]:
    """Each candidate space's code in the layer maps: 1-based, in the fit's order (0 = not fitted)."""
    return {s: k + 1 for k, s in enumerate(data.spaces)}


def _layer_code_map(data: FlatmapData, codes: dict[str, int]) -> np.ndarray:
    return np.array([codes.get(s, 0) for s in data.best_space], dtype=np.int16)


def _write_nifti_maps(tmp: Path, data: FlatmapData, study: Study, codes: dict[str, int]) -> dict[str, str]:
    """Test r and the best space as NIfTI volumes on the study mask's grid; figures.json's ``nifti`` (empty
    without a mask)."""
    if study.mask is None:
        return {}
    from encoding.io.nifti import write_volume

    write_volume(data.test_r, study, tmp / "accuracy_map.nii.gz", fill=np.nan)
    write_volume(_layer_code_map(data, codes), study, tmp / "layer_map.nii.gz", fill=0, dtype=np.int16)
    return {"accuracy_map.nii.gz": "test r, NaN outside the fitted voxels", "layer_map.nii.gz": LAYER_CODE_NOTE}


def _write_gifti_maps(tmp: Path, data: FlatmapData, study: Study, codes: dict[str, int]) -> dict[str, str]:
    """Test r and the best space as GIFTI maps, one per hemisphere; figures.json's ``gifti`` (empty off a
    surface study)."""
    if study.mesh is None:
        return {}
    from encoding.io.gifti import write_surface_map

    written = (write_surface_map(data.test_r, study, tmp, "accuracy_map", fill=np.nan)
               + write_surface_map(_layer_code_map(data, codes), study, tmp, "layer_map", fill=0, dtype=np.int16))
    return {p.name: "test r, NaN off the study's vertices" if p.name.startswith("accuracy") else LAYER_CODE_NOTE
            for p in written}


def _write_partition_maps(tmp: Path, data: FlatmapData, fit_dir: FitDirectory, name: str) -> dict | None:
    """Write the unique-variance maps and the adds-most map (PNG, SVG); figures.json's ``partition`` (None
    unless the fit is ``--joint``)."""
    spaces, unique = unique_r2(fit_dir, data.stationary)
    if not spaces:
        return None
    vmax = unique_vmax(unique)
    figures = [(f"unique_{s}", plot_unique_map(data, unique[k], s, vmax, title=f"{name}: unique variance of {s}"))
               for k, s in enumerate(spaces)]
    figures.append(("adds_most", plot_adds_most_map(data, spaces, unique, title=f"{name}: the space that adds most")))
    for stem, fig in figures:
        fig.savefig(tmp / f"{stem}.png", dpi=150)
        fig.savefig(tmp / f"{stem}.svg", dpi=150)
    best = adds_most(unique)
    return {"spaces": spaces, "unique_vmax": vmax, "files": [f"{stem}.png" for stem, _ in figures],
            "adds_most": {s: int((best == k).sum()) for k, s in enumerate(spaces)}
            | {"none": int((data.stationary & (best < 0)).sum())}}


def _figures_summary(loaded: FitAndStudy, data: FlatmapData, codes: dict[str, int], nifti: dict,
                    gifti: dict) -> dict:
    """figures.json's entries about the fit and its maps (the views are added as they are drawn)."""
    return {
        "fit": str(loaded.fit.path.resolve()),
        "study": str(loaded.study_path.resolve()),
        "spaces": data.spaces,
        "layer_codes": codes,
        "r_cutoff": data.r_cutoff,
        "accuracy_vmax": accuracy_vmax(data.test_r),
        "n_voxels": int(len(data.x)),
        "n_fitted": int(data.stationary.sum()),
        "n_significant": int(data.significant.sum()),
        "nifti": nifti,
        "gifti": gifti,
        "note": "" if loaded.study.mask is not None or gifti else "study has no mask.nii.gz: no NIfTI maps written",
    }


def write_figures(fit: str | Path, out: str | Path, study: str | Path | None = None, force: bool = False) -> FigurePaths:
    """Draw the accuracy and layer flatmaps of a fit (PNG, SVG; NIfTI when the study has a mask).

    Parameters
    ----------
    fit : path
        Fit directory.
    out : path
        Output directory, written atomically: ``accuracy_map.{png,svg}``,
        ``layer_map.{png,svg}``, ``figures.json`` and, with a mask,
        ``accuracy_map.nii.gz`` (test r, NaN where not fitted) and
        ``layer_map.nii.gz`` (1-based index into ``spaces``, 0 = not fitted); with a mask in MNI152
        space and nilearn, ``brain_{glass,slices,surface}_{test_r,best_space}.png`` (:mod:`encoding.viz.volume_views`);
        for a ``--joint`` fit, ``unique_<space>.{png,svg}`` per space and ``adds_most.{png,svg}``.
    study : path, optional
        Study directory for the flatmap positions (default: fit.json's ``study``).
    force : bool
        Overwrite an existing ``out``.

    Returns
    -------
    FigurePaths
        The files written.
    """
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    loaded = load_fit_and_study(fit, study)
    data = flatmap_data(loaded.fit, loaded.study.voxels["x"], loaded.study.voxels["y"], rois=loaded.study.rois)
    name = loaded.fit.path.resolve().name
    with atomic_directory(out, force=force) as tmp:
        _write_flatmaps(tmp, data, name)
        codes = layer_codes(data)
        nifti = _write_nifti_maps(tmp, data, loaded.study, codes)
        gifti = _write_gifti_maps(tmp, data, loaded.study, codes)
        summary = _figures_summary(loaded, data, codes, nifti, gifti)
        # glass brain, slices, surface: MNI152 studies, with nilearn
        summary["brain"] = write_brain_figures(data, loaded.study, tmp, name=name)
        # the fsaverage5 flat patch: surface and MNI152 studies
        summary["cortex"] = write_flat_cortex(data, loaded.study, tmp, name=name)
        summary["partition"] = _write_partition_maps(tmp, data, loaded.fit, name)
        (tmp / "figures.json").write_text(json.dumps(summary, indent=2) + "\n")
    partition = summary["partition"]
    print(f"wrote {out}: accuracy_map and layer_map (.png, .svg{', .nii.gz' if nifti else ''})"
          f"{', the variance-partition maps ' + ', '.join(partition['files']) if partition else ''}; "
          f"{summary['n_fitted']} of {summary['n_voxels']} voxels fitted, {summary['n_significant']} significant")
    return FigurePaths(
        out=out,
        accuracy_png=out / "accuracy_map.png",
        accuracy_svg=out / "accuracy_map.svg",
        layer_png=out / "layer_map.png",
        layer_svg=out / "layer_map.svg",
        accuracy_nifti=out / "accuracy_map.nii.gz" if nifti else None,
        layer_nifti=out / "layer_map.nii.gz" if nifti else None,
        partition_png=[out / f for f in partition["files"]] if partition else [],
    )
