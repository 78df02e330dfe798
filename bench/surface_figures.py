"""The README's cortex figures from a ``p2v demo --space fsaverage5`` run, and the same fit as an MNI152 volume
study drawn on the same flatmap.

    python bench/surface_figures.py DEMO_OUT docs/figures

1. Copies ``DEMO_OUT/figures/flat_best_layer.png`` and ``flat_accuracy.png`` to ``surface_best_layer.png`` and
   ``surface_accuracy.png``.
2. Carries the demo's study and fit into MNI152 space: each vertex's midthickness point (fsaverage5 is in MNI
   space) falls in a voxel of FSL's 2 mm grid; every voxel holding study vertices becomes a voxel of a volume
   study, with the responses, ROI and fit row of the first of them. ``p2v figures`` on that volume fit projects it
   back onto fsaverage5 (``vol_to_surf``) and draws ``mni_projected_best_layer.png``: what an MNI152 volume
   study's maps look like on the flatmap, beside the surface original.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import nibabel as nib
import numpy as np

from encoding.study import Study, load_study, save_study
from encoding.surface import load_mesh
from encoding.base.tsv import read_tsv, write_tsv
from encoding.viz.fit_figures import write_figures

FSL_2MM = np.array([[-2.0, 0, 0, 90], [0, 2.0, 0, -126], [0, 0, 2.0, -72], [0, 0, 0, 1]])


def carry_to_mni(demo: Path, out: Path) -> tuple[Path, Path]:
    """The demo's surface study and ConvNet fit as an MNI152 2 mm volume study and fit (module docstring)."""
    study = load_study(demo / "study")
    mesh = load_mesh("fsaverage5")
    hemi = np.asarray(study.voxels["hemi"]).astype(str)
    vertex = np.asarray(study.voxels["vertex"]).astype(int)
    xyz = np.array([mesh[h].midthickness[v] for h, v in zip(hemi, vertex)])
    ijk = np.rint((xyz - FSL_2MM[:3, 3]) @ np.linalg.inv(FSL_2MM[:3, :3]).T).astype(int)
    _, first = np.unique(ijk, axis=0, return_index=True)
    first = np.sort(first)  # one vertex per voxel, in the study's order
    mask = np.zeros((91, 109, 91), np.uint8)
    mask[tuple(ijk[first].T)] = 1
    volume = Study(
        name="demo-fsaverage5-as-MNI152", subject=study.subject, rois=study.rois,
        stimuli_train=study.stimuli_train, stimuli_test=study.stimuli_test,
        responses_train=np.asarray(study.responses_train)[..., first],
        responses_test=np.asarray(study.responses_test)[..., first],
        voxels={"voxel": np.arange(len(first)), "roi": study.roi[first], "x": ijk[first, 0].astype(float),
                "y": ijk[first, 1].astype(float) + 110.0 * ijk[first, 2], "i": ijk[first, 0], "j": ijk[first, 1],
                "k": ijk[first, 2]},
        mask=nib.Nifti1Image(mask, FSL_2MM), metadata={"space": "MNI152NLin6Asym"},
    )
    save_study(volume, out / "study", force=True)
    fit = read_tsv(demo / "fit_convnet" / "voxels.tsv")
    table = {k: np.asarray(v)[first] for k, v in fit.items()}
    table["voxel"] = np.arange(len(first))
    (out / "fit").mkdir(parents=True, exist_ok=True)
    write_tsv(out / "fit" / "voxels.tsv", table)
    meta = json.loads((demo / "fit_convnet" / "fit.json").read_text())
    meta["study"] = str((out / "study").resolve())
    (out / "fit" / "fit.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"{len(first)} MNI voxels hold the {study.n_voxels} vertices")
    return out / "study", out / "fit"


def copy_small(source: Path, target: Path) -> None:
    """A figure for the docs, as a 256-colour PNG (a third of the size; the maps use far fewer colours)."""
    from PIL import Image

    with Image.open(source) as image:
        image.convert("RGB").quantize(256).save(target, optimize=True)


def main(demo: str, figures: str) -> None:
    demo, figures = Path(demo), Path(figures)
    for stem, name in (("flat_best_layer", "surface_best_layer"), ("flat_accuracy", "surface_accuracy")):
        copy_small(demo / "figures" / f"{stem}.png", figures / f"{name}.png")
    work = demo / "as_mni152"
    _, fit = carry_to_mni(demo, work)
    paths = write_figures(fit, work / "figures", force=True)
    copy_small(paths.out / "flat_best_layer.png", figures / "mni_projected_best_layer.png")
    agreement(demo, fit)


def agreement(demo: Path, fit: Path) -> None:
    """How often the projected volume's best layer is the surface original's, at the vertices both draw fitted."""
    from encoding.viz.cortex_views import projected_cortex
    from encoding.viz.flatmap_data import flatmap_data
    from encoding.fit import load_fit

    surface = load_study(demo / "study")
    original = load_fit(demo / "fit_convnet")
    volume = load_study(fit.parent / "study")
    data = flatmap_data(load_fit(fit), volume.voxels["x"], volume.voxels["y"], rois=volume.rois)
    projected = projected_cortex(data, volume, load_mesh("fsaverage5"))
    best = {(h, int(v)): (b, ok) for h, v, b, ok in zip(np.asarray(surface.voxels["hemi"]).astype(str),
                                                        surface.voxels["vertex"], original.best_space,
                                                        original.stationary)}
    pairs = [(best[(h, int(v))][0], b) for h, v, b, ok in zip(projected.hemi, projected.vertex,
                                                               projected.data.best_space, projected.data.stationary)
             if ok and (h, int(v)) in best and best[(h, int(v))][1]]
    same = np.mean([a == b for a, b in pairs])
    print(f"projected best layer = the surface fit's at {100 * same:.1f}% of the {len(pairs)} study vertices both "
          f"draw fitted ({len(projected.vertex)} vertices drawn)")


if __name__ == "__main__":
    main(*sys.argv[1:3])
