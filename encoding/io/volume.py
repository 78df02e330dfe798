"""``p2v import``: NIfTI betas + stimulus order tables + ROI masks -> a study directory.

Real data enters the package here and becomes the same study
directory the synthetic generator writes (see :mod:`encoding.study`):

* **Voxels** are the union of the ROI masks, in (i, j, k) lexicographic order
  (the order of ``np.argwhere``); ``voxels.tsv`` keeps ``i``, ``j``, ``k`` and
  ``mask.nii.gz`` is the union mask, with the betas' affine.
* **Flatmap x, y** are a *lightbox mosaic*, not a cortical flattening: each
  axial slice ``k`` that holds ROI voxels becomes a panel, panels laid out left
  to right, then bottom to top, in a near-square grid with one empty voxel
  between panels; within a panel ``x = i``, ``y = j``.  Every voxel gets its own
  cell, so maps drawn from x, y show each voxel exactly once.
* **Responses** ``(repeats, N, V)``: repeat ``r`` of image ``n`` is the r-th
  presentation of that image in volume order (or in ``repeat`` order when the
  order table has a ``repeat`` column).

Input that is silently wrong (affines or shapes that disagree, overlapping
masks, an order table of the wrong length, unequal repeat counts) is refused
with a one-line :class:`~encoding.base.errors.InputError` naming the file, in the
spirit of nibabel's explicitness about affines.

Over 400 lines: one hand-over, its checks (headers, tables, masks, images) beside the reading they guard.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from encoding.base.errors import InputError
from encoding.base.tsv import read_tsv
from encoding.study import Categories, Study, read_categories, save_study

from .images import image_files
from .nifti import check_grid, load_nifti

# Volumes read per chunk from a 4-D file: bounds memory for long runs.
_CHUNK_BYTES = 256 * 2**20


@dataclass
class BetaSource:
    """One NIfTI file of beta estimates: its spatial grid and how many volumes it holds."""

    path: Path
    image: object  # nibabel image (data not yet read)
    n_volumes: int


@dataclass
class RoiMasks:
    """The parsed ROI masks: names in command-line order and one voxel's ROI each."""

    names: list[str]
    paths: list[Path]
    union: np.ndarray  # bool (X, Y, Z)
    ijk: np.ndarray  # (V, 3) int, lexicographic
    roi: np.ndarray  # (V,) object: ROI name of each voxel
    affine: np.ndarray
    overlap: dict  # the rule, the voxels in more than one mask, and per pair of ROIs how many they share

#: What to do with a voxel inside more than one ROI mask (functional ROIs such as LO, OFA, FFA, EBA often overlap).
OVERLAP_RULES = ("error", "first", "drop")


# ---------------------------------------------------------------- reading inputs


def _beta_sources(paths: Sequence[Path]) -> list[BetaSource]:
    """Each file is either one 3-D volume (one presentation) or a 4-D series."""
    if not paths:
        raise InputError("no beta files given")
    sources = []
    for path in map(Path, paths):
        image = load_nifti(path)
        shape = image.shape
        if len(shape) == 3:
            n = 1
        elif len(shape) == 4:
            n = shape[3]
        else:
            raise InputError(f"shape {shape} is neither 3-D (one volume) nor 4-D (volumes last)", path)
        sources.append(BetaSource(path=path, image=image, n_volumes=int(n)))
    return sources


def parse_roi_masks(specs: Sequence[str], ref_path: Path, ref_shape: tuple, ref_affine: np.ndarray,
                    overlap: str = "error") -> RoiMasks:
    """Parse ``NAME=mask.nii.gz`` specs into voxels on the reference (betas') grid.

    ``overlap`` says what happens to a voxel inside several masks: ``"error"``
    refuses the masks, ``"first"`` gives it to the ROI listed first, ``"drop"``
    leaves it out of every ROI. Raises :class:`InputError` for a malformed
    spec, a repeated name, a mask on another grid, an empty mask, or (with
    ``"error"``) masks that overlap.
    """
    if overlap not in OVERLAP_RULES:
        raise InputError(f"--overlap must be one of {', '.join(OVERLAP_RULES)}, got {overlap!r}")
    if not specs:
        raise InputError("no ROI masks given (expected NAME=mask.nii.gz)")
    names, paths, insides = [], [], []
    for spec in specs:
        name, sep, file = str(spec).partition("=")
        if not sep or not name or not file:
            raise InputError(f"ROI mask {spec!r} is not of the form NAME=mask.nii.gz")
        path = Path(file)
        if name in names:
            raise InputError(f"ROI name {name!r} given twice", path)
        image = load_nifti(path)
        if len(image.shape) == 4 and image.shape[3] == 1:
            data = np.asanyarray(image.dataobj)[..., 0]
        elif len(image.shape) == 3:
            data = np.asanyarray(image.dataobj)
        else:
            raise InputError(f"mask shape {image.shape} is not 3-D", path)
        check_grid(path, data.shape, image.affine, ref_path, ref_shape, ref_affine)
        inside = np.nan_to_num(np.asarray(data, dtype=float)) != 0
        if not inside.any():
            raise InputError(f"ROI {name} mask is empty", path)
        names.append(name)
        paths.append(path)
        insides.append(inside)
    label, record = resolve_overlaps(names, paths, insides, overlap)
    union = label >= 0
    ijk = np.argwhere(union)  # C order: lexicographic in (i, j, k)
    roi = np.array([names[label[tuple(c)]] for c in ijk], dtype=object)
    return RoiMasks(names=names, paths=paths, union=union, ijk=ijk, roi=roi, affine=np.asarray(ref_affine),
                    overlap=record)


def resolve_overlaps(names: list[str], paths: list[Path], insides: list[np.ndarray], overlap: str,
                     unit: str = "voxel") -> tuple[np.ndarray, dict]:
    """Each element's ROI index (-1: none) under the ``--overlap`` rule, and the record of the overlaps.

    ``insides``: one boolean array per ROI, all of one shape (a volume's voxels, or a hemisphere's vertices).
    """
    count = np.sum(insides, axis=0)
    shared = {f"{names[i]}&{names[j]}": int((insides[i] & insides[j]).sum())
              for i in range(len(names)) for j in range(i + 1, len(names))}
    shared = {pair: n for pair, n in shared.items() if n}
    if shared and overlap == "error":
        pair, n = next(iter(shared.items()))
        first, second = pair.split("&")
        raise InputError(f"ROI {second} overlaps ROI {first} ({paths[names.index(first)]}) in {n} {unit}(s); "
                         "pass --overlap first or --overlap drop to accept overlapping masks", paths[names.index(second)])
    label = np.full(count.shape, -1, dtype=np.int32)
    for k in reversed(range(len(names))):  # the first listed ROI wins
        label[insides[k]] = k
    if overlap == "drop":
        label[count > 1] = -1
    for k, name in enumerate(names):
        if not (label == k).any():
            raise InputError(f"ROI {name} keeps no {unit} after --overlap {overlap}", paths[k])
    plural = {"voxel": "voxels", "vertex": "vertices"}.get(unit, f"{unit}s")
    return label, {"rule": overlap, plural: int((count > 1).sum()), "shared": shared}


def read_order(path: Path, n_volumes: int, n_images: int, betas_desc: str) -> list[list[int]]:
    """Presentation volumes of each image, in repeat order.

    Returns ``volumes[n]``: the volume indices showing image ``n``. Raises
    :class:`InputError` (naming ``path``) when the table's length differs from
    the number of volumes, an index is out of range, an image is never shown,
    or images are shown unequal numbers of times.
    """
    path = Path(path)
    table = read_tsv(path, required=("image",))
    image = np.asarray(table["image"])
    if len(image) != n_volumes:
        raise InputError(f"has {len(image)} presentation rows but {betas_desc} hold {n_volumes} volumes", path)
    if image.dtype.kind not in "iu":
        raise InputError("column image must hold integer stimulus indices (0-based)", path)
    if len(image) and (image.min() < 0 or image.max() >= n_images):
        raise InputError(f"column image must be 0..{n_images - 1} (the stimuli hold {n_images} images); found {image.min()}..{image.max()}", path)
    shown = np.bincount(image, minlength=n_images) if len(image) else np.zeros(n_images, int)
    if (shown == 0).any():
        missing = np.flatnonzero(shown == 0)
        raise InputError(
            f"the stimuli hold {n_images} images but {len(missing)} are never shown (e.g. image {missing[0]})", path
        )
    if len(set(shown.tolist())) > 1:
        raise InputError(
            f"every image must be shown equally often; counts range {shown.min()}..{shown.max()} (image {int(np.argmin(shown))} shown {shown.min()}x)",
            path,
        )
    if "repeat" in table:
        repeat = np.asarray(table["repeat"])
        if repeat.dtype.kind not in "iuf":
            raise InputError("column repeat must be numeric", path)
        keys = np.lexsort((np.arange(len(image)), repeat, image))  # by image, then repeat, then volume
    else:
        keys = np.lexsort((np.arange(len(image)), image))
    n_repeats = int(shown[0])
    volumes = keys.reshape(n_images, n_repeats)
    if "repeat" in table:
        rep = repeat[volumes]
        if (np.diff(rep, axis=1) == 0).any():
            raise InputError("an image has two presentations with the same repeat number", path)
    return volumes.tolist()


def _to_rgb_uint8(array: np.ndarray, path: Path) -> np.ndarray:
    """(N,H,W,3) uint8 as is; grayscale or RGBA converted with a printed note."""
    if array.dtype != np.uint8:
        raise InputError(f"dtype is {array.dtype}, expected uint8 (0..255) images", path)
    if array.ndim == 3:
        print(f"note: {path}: grayscale images {array.shape} converted to RGB (channel repeated)")
        return np.repeat(np.asarray(array)[..., None], 3, axis=3)
    if array.ndim == 4 and array.shape[3] == 1:
        print(f"note: {path}: grayscale images {array.shape} converted to RGB (channel repeated)")
        return np.repeat(np.asarray(array), 3, axis=3)
    if array.ndim == 4 and array.shape[3] == 4:
        print(f"note: {path}: RGBA images converted to RGB (alpha channel dropped)")
        return np.ascontiguousarray(np.asarray(array)[..., :3])
    if array.ndim == 4 and array.shape[3] == 3:
        return array
    raise InputError(f"shape is {array.shape}, expected (N, H, W, 3) RGB", path)


def read_stimuli(path: Path) -> np.ndarray:
    """Stimuli from an ``.npy`` array or a folder of images (sorted by file name)."""
    path = Path(path)
    if path.is_dir():
        from PIL import Image

        files = image_files(path)
        images, modes = [], set()
        for file in files:
            with Image.open(file) as im:
                if im.mode not in ("RGB", "L", "RGBA", "LA", "P"):
                    raise InputError(f"image mode {im.mode} is not 8-bit (expected uint8 RGB)", file)
                modes.add(im.mode)
                images.append(np.asarray(im.convert("RGB")))
        if modes - {"RGB"}:
            print(f"note: {path}: images of mode {', '.join(sorted(modes - {'RGB'}))} converted to RGB")
        shapes = {im.shape for im in images}
        if len(shapes) > 1:
            raise InputError(f"images differ in size ({sorted(shapes)[:3]}...); resize them to one size first", path)
        return np.stack(images)
    if not path.is_file():
        raise InputError("file is missing", path)
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:
        raise InputError(f"cannot be read as a .npy array ({type(exc).__name__}: {exc})", path) from None
    return _to_rgb_uint8(array, path)


def gather_responses(sources: Sequence[BetaSource], ijk: np.ndarray, volumes: list[list[int]], desc: str) -> np.ndarray:
    """Betas at the ROI voxels, arranged (repeats, N, V) float32.

    Reads 4-D files in chunks of volumes (the last axis, contiguous on disk) so
    memory holds one chunk plus the (T, V) result, never the whole series.
    """
    n_volumes = sum(s.n_volumes for s in sources)
    at_voxels = np.empty((n_volumes, len(ijk)), dtype=np.float32)
    index = tuple(ijk.T)
    t = 0
    with tqdm(total=n_volumes, desc=f"reading {desc} betas", unit="vol", leave=False) as bar:
        for source in sources:
            proxy = source.image.dataobj
            if len(source.image.shape) == 3:
                at_voxels[t] = np.asanyarray(proxy).astype(np.float32, copy=False)[index]
                t += 1
                bar.update(1)
                continue
            per_volume = int(np.prod(source.image.shape[:3])) * 4
            step = max(1, _CHUNK_BYTES // per_volume)
            for start in range(0, source.n_volumes, step):
                stop = min(start + step, source.n_volumes)
                chunk = np.asarray(proxy[..., start:stop]).astype(np.float32, copy=False)
                at_voxels[t : t + stop - start] = chunk[index].T
                t += stop - start
                bar.update(stop - start)
    order = np.asarray(volumes)  # (N, repeats)
    return np.ascontiguousarray(at_voxels[order.T])  # (repeats, N, V)


def lightbox_xy(ijk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flatmap position of each voxel: a mosaic of its axial (k) slice panels.

    Only slices holding voxels get a panel; panels are ``(X span + 1)`` by
    ``(Y span + 1)`` apart, in a grid of ``ceil(sqrt(n_slices))`` columns.
    """
    ijk = np.asarray(ijk, dtype=int)
    if len(ijk) == 0:
        return np.zeros(0), np.zeros(0)
    lo = ijk.min(axis=0)
    span = ijk.max(axis=0) - lo + 1
    slices, panel = np.unique(ijk[:, 2], return_inverse=True)
    n_cols = int(np.ceil(np.sqrt(len(slices))))
    x = (ijk[:, 0] - lo[0]) + (panel % n_cols) * (span[0] + 1)
    y = (ijk[:, 1] - lo[1]) + (panel // n_cols) * (span[1] + 1)
    return x.astype(float), y.astype(float)


# ---------------------------------------------------------------- import


def import_study(
    betas_train: Sequence[str | Path],
    betas_test: Sequence[str | Path],
    order_train: str | Path,
    order_test: str | Path,
    stimuli_train: str | Path,
    stimuli_test: str | Path,
    roi_masks: Sequence[str],
    out: str | Path,
    name: str | None = None,
    subject: str = "",
    force: bool = False,
    overlap: str = "error",
    categories: str | Path | None = None,
) -> Study:
    """Build a study directory from NIfTI betas, stimulus order tables and ROI masks.

    Parameters
    ----------
    betas_train, betas_test : sequence of path
        One 4-D NIfTI (volumes last) or one 3-D NIfTI per presentation, in
        presentation order; several 4-D files are concatenated.
    order_train, order_test : path
        TSV with one row per presentation volume, in volume order, column
        ``image`` = 0-based index into the stimuli; optional ``repeat`` orders
        an image's presentations.
    stimuli_train, stimuli_test : path
        ``.npy`` uint8 (N, H, W, 3) RGB, or a folder of images (sorted by name).
        Grayscale and RGBA are converted (with a printed note); other dtypes refused.
    roi_masks : sequence of str
        ``NAME=mask.nii.gz``, on the betas' grid.
    out : path
        Study directory to write (atomically).
    name : str, optional
        Study name (default: ``out``'s directory name).
    subject : str
    force : bool
        Overwrite an existing ``out``.
    overlap : {"error", "first", "drop"}
        A voxel inside several masks: refuse, give it to the ROI listed first,
        or leave it out (the count is printed and kept in ``study.json``).
    categories : path, optional
        Category labels of the images, in the study's ``categories.tsv`` format
        (``split``, ``index``, one 0/1 column per category), for the category baseline.

    Returns
    -------
    Study
        The study as written (``path`` set to ``out``).

    Raises
    ------
    InputError
        One line naming the offending file, for any disagreement between inputs.
    """
    out = Path(out)
    plan = _check_import(betas_train, betas_test, order_train, order_test, stimuli_train, stimuli_test, roi_masks,
                        out, force, overlap, categories)
    if plan.masks.overlap["voxels"]:
        shared = ", ".join(f"{pair} {n}" for pair, n in plan.masks.overlap["shared"].items())
        kept = "given to the ROI listed first" if overlap == "first" else "left out"
        print(f"note: {plan.masks.overlap['voxels']} voxel(s) lie in more than one ROI mask ({shared}): {kept} "
              f"(--overlap {overlap})")
    responses = {split: _read_split_responses(sources, plan.masks, plan.volumes[split], split)
                 for split, sources in plan.sources.items()}  # only now the voxel data
    study = _imported_study(plan, responses, name or out.name, subject, order_train, order_test)
    save_study(study, out, force=force)
    counts = ", ".join(f"{n} {int((plan.masks.roi == n).sum())}" for n in plan.masks.names)
    print(
        f"imported {out}: {study.n_voxels} voxels ({counts}); train {study.n_train} images x "
        f"{study.responses_train.shape[0]} repeats, test {study.n_test} images x {study.responses_test.shape[0]} repeats"
    )
    return study


@dataclass
class ImportPlan:
    """A checked hand-over: where each presentation's beta is, for which image, in which ROI voxel."""

    sources: dict[str, list[BetaSource]]  # "train" / "test" -> the split's beta files
    masks: RoiMasks
    stimuli: dict[str, np.ndarray]
    volumes: dict[str, list[list[int]]]  # split -> per image, its presentations' volume indices
    categories: Categories | None


def _check_import(betas_train, betas_test, order_train, order_test, stimuli_train, stimuli_test, roi_masks,
                 out: Path, force: bool, overlap: str = "error", categories=None) -> ImportPlan:
    """Everything that can be checked from headers, tables and images, before any beta is read.

    A typo then costs seconds, not the minutes of reading a real study's betas.
    """
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    sources = {"train": _beta_sources(betas_train), "test": _beta_sources(betas_test)}
    ref = sources["train"][0]
    for source in sources["train"][1:] + sources["test"]:
        check_grid(source.path, source.image.shape, source.image.affine, ref.path, ref.image.shape, ref.image.affine)
    masks = parse_roi_masks(roi_masks, ref.path, ref.image.shape, ref.image.affine, overlap)
    files = {"train": (order_train, stimuli_train), "test": (order_test, stimuli_test)}
    stimuli, volumes = {}, {}
    for split, (order_file, stim_file) in files.items():
        stimuli[split] = read_stimuli(Path(stim_file))
        n_volumes = sum(s.n_volumes for s in sources[split])  # from the headers
        desc = sources[split][0].path.name if len(sources[split]) == 1 else f"the {len(sources[split])} {split} beta files"
        volumes[split] = read_order(Path(order_file), n_volumes, len(stimuli[split]), desc)
    if stimuli["train"].shape[1:] != stimuli["test"].shape[1:]:
        raise InputError(
            f"image size {stimuli['test'].shape[1:3]} differs from the training images' {stimuli['train'].shape[1:3]}",
            Path(stimuli_test),
        )
    labels = None if categories is None else read_categories(Path(categories), len(stimuli["train"]),
                                                              len(stimuli["test"]))
    return ImportPlan(sources, masks, stimuli, volumes, labels)


def _read_split_responses(sources: list[BetaSource], masks: RoiMasks, volumes: list[list[int]], split: str) -> np.ndarray:
    """(repeats, N, V) betas of one split at the ROI voxels; InputError where they are not finite."""
    responses = gather_responses(sources, masks.ijk, volumes, split)
    bad = ~np.isfinite(responses)
    if bad.any():
        # NaN betas inside a mask usually mean the mask extends past the brain.
        v = int(np.flatnonzero(bad.any(axis=(0, 1)))[0])
        raise InputError(
            f"betas are not finite at {int(bad.any(axis=(0, 1)).sum())} ROI voxel(s), e.g. (i,j,k)={tuple(masks.ijk[v])} "
            f"of ROI {masks.roi[v]}",
            sources[0].path,
        )
    return responses


def _imported_study(plan: ImportPlan, responses: dict[str, np.ndarray], name: str, subject: str, order_train,
                   order_test) -> Study:
    """The study: responses, the voxel table (ROI, lightbox x/y, i/j/k), the mask and where it came from."""
    import nibabel as nib

    masks = plan.masks
    x, y = lightbox_xy(masks.ijk)
    voxels = {"voxel": np.arange(len(masks.ijk)), "roi": masks.roi, "x": x, "y": y,
              "i": masks.ijk[:, 0], "j": masks.ijk[:, 1], "k": masks.ijk[:, 2]}
    mask = nib.Nifti1Image(masks.union.astype(np.uint8), masks.affine)
    mask.set_data_dtype(np.uint8)
    return Study(
        name=name,
        subject=subject,
        rois=list(masks.names),
        stimuli_train=plan.stimuli["train"],
        stimuli_test=plan.stimuli["test"],
        responses_train=responses["train"],
        responses_test=responses["test"],
        voxels=voxels,
        mask=mask,
        categories=plan.categories,
        metadata={
            "source": "p2v import",
            "roi_overlap": masks.overlap,
            "flatmap": "lightbox mosaic of axial slices (x = i, y = j within each slice's panel); not a cortical flattening",
            "betas_train": [str(s.path) for s in plan.sources["train"]],
            "betas_test": [str(s.path) for s in plan.sources["test"]],
            "order_train": str(order_train),
            "order_test": str(order_test),
            "roi_masks": {n: str(p) for n, p in zip(masks.names, masks.paths)},
        },
    )
