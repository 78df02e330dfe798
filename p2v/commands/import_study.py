"""``p2v import``: NIfTI betas (or per-hemisphere surface betas with ``--surface``) + stimulus order tables +
ROI masks -> a study directory (:func:`encoding.io.volume.import_study`,
:func:`encoding.io.surface.import_surface_study`).

``p2v import nsd`` and ``p2v import things-fmri`` take a released dataset's tree instead
(:func:`encoding.io.nsd.import_nsd`, :func:`encoding.io.things_fmri.import_things_fmri`; docs/datasets.md): each
form has its own parser (:func:`dataset_parser`), which :func:`p2v.cli.main` hands the words after the dataset's
name to, so the plain ``import``'s options and usage line stay as they are.

The module is named ``import_study`` because ``import`` is a Python keyword.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from p2v.commands.options import add_force


def add_parser(subparsers) -> None:
    """Add ``import`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("import", help="NIfTI betas + stimulus order + ROI masks -> study directory")
    p.add_argument("--betas-train", required=True, nargs="+", type=Path,
                   help="one 4-D NIfTI, or one 3-D NIfTI per presentation")
    p.add_argument("--betas-test", required=True, nargs="+", type=Path)
    p.add_argument("--order-train", required=True, type=Path,
                   help="TSV: one row per presentation, column 'image' (and optional 'repeat')")
    p.add_argument("--order-test", required=True, type=Path)
    p.add_argument("--stimuli-train", required=True, type=Path, help=".npy uint8 (N,H,W,3) or a folder of images")
    p.add_argument("--stimuli-test", required=True, type=Path)
    p.add_argument("--roi", required=True, nargs="+", metavar="NAME=MASK.nii.gz",
                   help="with --surface: NAME=FILE[,FILE...] of FreeSurfer .label, .annot:LABEL, GIFTI "
                        ".label.gii:LABEL or per-vertex masks, hemisphere from the name (lh./rh., .L./.R.)")
    p.add_argument("--surface", default=None, choices=["fsaverage5", "fsaverage6", "fsaverage", "native"],
                   help="betas on this mesh, per hemisphere (GIFTI, MGH/MGZ or .npy vertices x presentations, "
                        "hemisphere from the file name): a surface study (docs/surface.md); native: the mesh of "
                        "--mesh-files")
    p.add_argument("--mesh-files", nargs="+", type=Path, default=None, metavar="FILE",
                   help="with --surface native: per hemisphere a midthickness or pial and an inflated surface, "
                        "optionally white, flat (GIFTI at z = 0 or a FreeSurfer flat patch) and sulc; FreeSurfer "
                        "geometry or GIFTI .surf.gii, hemisphere and kind from the name (lh.pial, rh.inflated, "
                        "*.L.flat.surf.gii); copied into the study")
    p.add_argument("--overlap", default="error", choices=["error", "first", "drop"],
                   help="a voxel in several ROI masks: refuse (default), give it to the ROI listed first, or drop it")
    p.add_argument("--categories", type=Path, default=None, metavar="TSV",
                   help="category labels of the images: columns split (train/test), index, one 0/1 column per "
                        "category (the study's categories.tsv format), for the category baseline")
    p.add_argument("--name", default=None)
    p.add_argument("--subject", default="")
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Import a volume study, or with ``--surface`` a surface study, into ``args.out``."""
    common = {"betas_train": args.betas_train, "betas_test": args.betas_test, "order_train": args.order_train,
              "order_test": args.order_test, "stimuli_train": args.stimuli_train, "stimuli_test": args.stimuli_test,
              "roi_masks": args.roi, "out": args.out, "overlap": args.overlap, "categories": args.categories,
              "name": args.name, "subject": args.subject, "force": args.force}
    if args.surface is not None:
        from encoding.io.surface import import_surface_study

        import_surface_study(args.surface, mesh_files=args.mesh_files, **common)
    elif args.mesh_files:
        from encoding.base.errors import InputError

        raise InputError("--mesh-files goes with --surface native")
    else:
        from encoding.io.volume import import_study

        import_study(**common)
    return 0


#: The datasets ``p2v import`` reads by name (``p2v import nsd ...``).
DATASETS = ("nsd", "things-fmri")
OVERLAP_HELP = "a voxel in several ROIs: refuse (default), give it to the ROI listed first, or drop it"
IMAGE_SIZE_HELP = "side of the square images kept in the study (default 227), each resized once, never cropped"


def dataset_parser(dataset: str) -> argparse.ArgumentParser:
    """The parser of ``p2v import <dataset>`` (one of :data:`DATASETS`); its defaults name ``run`` and the command."""
    if dataset == "nsd":
        p = argparse.ArgumentParser(prog="p2v import nsd", description="A Natural Scenes Dataset tree (as the NSD "
                                    "data manual lays it out) -> a study directory, one session at a time "
                                    "(docs/datasets.md)")
        p.add_argument("--root", required=True, type=Path, help="the NSD folder: nsddata/, nsddata_betas/, "
                       "nsddata_stimuli/")
        p.add_argument("--subject", required=True, type=int, help="1-8 (subjNN)")
        p.add_argument("--space", required=True, choices=["func1pt8mm", "func1mm", "fsaverage"])
        p.add_argument("--rois", required=True, nargs="+", metavar="ROI",
                       help="ATLAS (each labelled region), ATLAS:LABEL, or NAME=ATLAS:LABEL+LABEL (their union); "
                            "labels as <atlas>.mgz.ctab names them, e.g. V1=prf-visualrois:V1v+V1d floc-faces:FFA-1")
        p.add_argument("--sessions", default=None, metavar="LIST",
                       help="a subset, e.g. 1-8,12 (default: every session of the trial table)")
        p.add_argument("--zscore-sessions", action="store_true",
                       help="z-score each voxel over each session's trials (recorded in study.json)")
        p.set_defaults(func=_run_nsd)
    elif dataset == "things-fmri":
        p = argparse.ArgumentParser(prog="p2v import things-fmri", description="THINGS-fMRI's single-trial tables "
                                    "(THINGS-data betas_csv) -> a study directory (docs/datasets.md)")
        p.add_argument("--root", required=True, type=Path,
                       help="the THINGS-fMRI derivatives folder: betas_csv/ (and brainmasks/)")
        p.add_argument("--subject", required=True, type=int, help="sub-NN")
        p.add_argument("--rois", required=True, nargs="+", metavar="ROI",
                       help="an ROI column of sub-NN_VoxelMetadata.csv (V1, lFFA, ...) or NAME=COLUMN+COLUMN "
                            "(their union)")
        p.add_argument("--images", type=Path, default=None,
                       help="the THINGS images, one folder per concept (default: ROOT/images)")
        p.set_defaults(func=_run_things)
    else:
        raise ValueError(f"no dataset {dataset!r} (known: {', '.join(DATASETS)})")
    p.add_argument("--image-size", type=int, default=None, help=IMAGE_SIZE_HELP)
    p.add_argument("--overlap", default="error", choices=["error", "first", "drop"], help=OVERLAP_HELP)
    p.add_argument("--name", default=None)
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(command="import")
    return p


def _common(args) -> dict:
    size = {} if args.image_size is None else {"image_size": args.image_size}
    return dict(subject=args.subject, rois=args.rois, out=args.out, overlap=args.overlap, force=args.force,
                name=args.name, **size)


def _run_nsd(args) -> int:
    """``p2v import nsd``."""
    from encoding.io.nsd import import_nsd

    import_nsd(args.root, space=args.space, sessions=args.sessions, zscore_sessions=args.zscore_sessions,
               **_common(args))
    return 0


def _run_things(args) -> int:
    """``p2v import things-fmri``."""
    from encoding.io.things_fmri import import_things_fmri

    import_things_fmri(args.root, images=args.images, **_common(args))
    return 0
