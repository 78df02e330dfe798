"""A miniature Natural Scenes Dataset tree, in the NSD data manual's layout, for the tests of encoding/io/nsd.py.

Real names, folders, dataset names, dtypes and index conventions: ``nsd_expdesign.mat`` (MATLAB v5 doubles,
``masterordering`` 1 x 40T, ``subjectim`` 8 x 10000, ``sharedix`` 1 x 1000, all 1-based), ``responses.tsv``
(the manual's columns, 73KID 1-based), session betas as int16 x 300 (HDF5 ``betas`` trials x Z x Y x X with
chunks (T, 1, 1, 1); NIfTI X x Y x Z x T) or float32 fsaverage MGH (163842 x 1 x 1 x T), ROI volumes with -1
outside the brain, ``.mgz.ctab`` tables of ``value name`` lines, and ``imgBrick`` 73000 x H x W x 3 uint8 with
one (H, W, 3) chunk per image, only the images the sessions show written. Smaller than the real thing where size
is free: T trials per session (750 in the NSD), the grid, the image size.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

N_73K, N_10K, N_SHARED, N_SUBJECTS, PLANNED = 73000, 10000, 1000, 8, 40
FSAVERAGE = 163842
CTABS = {
    "prf-visualrois": {0: "Unknown", 1: "V1v", 2: "V1d", 3: "V2v", 4: "V2d", 5: "V3v", 6: "V3d", 7: "hV4"},
    "floc-faces": {0: "Unknown", 1: "OFA", 2: "FFA-1", 3: "FFA-2", 4: "mTL-faces", 5: "aTL-faces"},
    "nsdgeneral": {0: "Unknown", 1: "nsdgeneral"},
    "streams": {0: "Unknown", 1: "early", 2: "midventral", 3: "midlateral", 4: "midparietal", 5: "ventral",
                6: "lateral", 7: "parietal"},
}
COLUMNS = ["SUBJECT", "SESSION", "RUN", "TRIAL", "73KID", "10KID", "TIME", "ISOLD", "ISCORRECT", "RT",
           "CHANGEMIND", "MEMORYRECENT", "MEMORYFIRST", "ISOLDCURRENT", "ISCORRECTCURRENT", "TOTAL1", "TOTAL2",
           "BUTTON", "MISSINGDATA"]


@dataclass
class NsdMiniature:
    """The tree and the numbers in it, for expected arrays computed without the adapter."""

    root: Path
    subject: int
    space: str
    sessions: list[int]
    trials_per_session: int
    kid73: dict[int, np.ndarray]  # session -> (T,) 73KID of each trial, in time order
    shared: np.ndarray  # sharedix (1-based 73KIDs)
    atlases: dict[str, np.ndarray]  # volume (X, Y, Z) or fsaverage (2 x 163842,) labels
    betas: dict[int, np.ndarray] = field(default_factory=dict)  # session -> stored values (T, X, Y, Z) / (T, 2n)
    images: dict[int, np.ndarray] = field(default_factory=dict)  # 73KID -> the brick's (H, W, 3)
    affine: np.ndarray | None = None


def write_ctab(path: Path, table: dict[int, str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{value} {name}\n" for value, name in table.items()))


def design(rng, trials_per_session: int) -> dict[str, np.ndarray]:
    """A masterordering that repeats images soon (so a few sessions hold 1x, 2x and 3x images of both splits)."""
    shared = rng.choice(np.arange(1, N_73K + 1), N_SHARED, replace=False)
    own = rng.permutation(np.setdiff1d(np.arange(1, N_73K + 1), shared)).reshape(N_SUBJECTS, -1)
    subjectim = np.concatenate([np.tile(shared, (N_SUBJECTS, 1)), own], axis=1)  # shared first (Algonauts 2023)
    fresh = list(rng.permutation(np.arange(N_SHARED + 1, N_10K + 1)))  # 10k indices, 1-based
    fresh_shared = list(rng.permutation(np.arange(1, N_SHARED + 1)))
    shown, again, order = {}, [], []  # again: images shown fewer than 3 times
    for _ in range(PLANNED * trials_per_session):
        if again and (rng.random() < 0.55 or not (fresh or fresh_shared)):
            at = int(rng.integers(len(again)))
            pick = again[at]
            if shown[pick] == 2:
                again[at] = again[-1]
                again.pop()
        else:
            pool = fresh_shared if (fresh_shared and rng.random() < 0.3) or not fresh else fresh
            pick = pool.pop()
            again.append(pick)
        shown[pick] = shown.get(pick, 0) + 1
        order.append(pick)
    return {"masterordering": np.array([order], dtype=float), "subjectim": subjectim.astype(float),
            "sharedix": shared[None, :].astype(float)}


def write_responses_tsv(path: Path, subject: int, kid73: dict[int, np.ndarray], ten_k: dict[int, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["\t".join(COLUMNS)]
    for session, kids in kid73.items():
        runs = np.array_split(np.arange(len(kids)), min(12, len(kids)))
        for run, trials in enumerate(runs, start=1):
            for trial, t in enumerate(trials, start=1):
                row = [subject, session, run, trial, int(kids[t]), int(ten_k[session][t]), 0.5 + session + t / 1e4,
                       0, 1, 800, 0, "", "", 0, 1, 0, 0, 1, 0]
                lines.append("\t".join(map(str, row)))
    path.write_text("\n".join(lines) + "\n")


def volume_atlases(grid: tuple[int, int, int], rng, which: str) -> dict[str, np.ndarray]:
    """ROI volumes: -1 on the grid's border (outside the brain), regions inside."""
    inside = np.zeros(grid, bool)
    inside[1:-1, 1:-1, 1:-1] = True
    out = {}
    if which == "general":
        out["nsdgeneral"] = np.ones(grid, np.int16)
        return out
    prf = np.where(inside, rng.integers(0, 8, grid), -1)
    faces = np.where(inside, rng.choice([0, 0, 0, 1, 2, 3], grid), -1)
    out["prf-visualrois"], out["floc-faces"] = prf.astype(np.int16), faces.astype(np.int16)
    return out


def build_nsd(root: Path, subject: int = 1, sessions: int = 3, space: str = "func1pt8mm",
              trials_per_session: int = 40, grid: tuple[int, int, int] = (7, 6, 5), formats=("hdf5",),
              image_hw: tuple[int, int] = (20, 20), atlases: str = "visual", keep: bool = True,
              with_responses_tsv: bool = True, seed: int = 0) -> NsdMiniature:
    """Write the tree under ``root``; ``keep`` holds the betas and images for expected arrays (small trees)."""
    import h5py
    import nibabel as nib
    from scipy.io import savemat

    rng = np.random.default_rng(seed)
    subj = f"subj{subject:02d}"
    root = Path(root)
    exp = design(rng, trials_per_session)
    (root / "nsddata/experiments/nsd").mkdir(parents=True)
    savemat(root / "nsddata/experiments/nsd/nsd_expdesign.mat", exp)
    order = exp["masterordering"].astype(int).ravel()
    row = exp["subjectim"].astype(int)[subject - 1]
    ten_k = {s: order[(s - 1) * trials_per_session: s * trials_per_session] for s in range(1, sessions + 1)}
    kid73 = {s: row[ten_k[s] - 1] for s in ten_k}
    if with_responses_tsv:
        write_responses_tsv(root / f"nsddata/ppdata/{subj}/behav/responses.tsv", subject, kid73, ten_k)
    mini = NsdMiniature(root, subject, space, list(kid73), trials_per_session, kid73,
                        exp["sharedix"].astype(int).ravel(), {})
    betas_dir = root / f"nsddata_betas/ppdata/{subj}/{space}/betas_fithrf_GLMdenoise_RR"
    betas_dir.mkdir(parents=True)
    affine = np.diag([1.8, 1.8, 1.8, 1.0])
    affine[:3, 3] = [-40, -60, -30]
    mini.affine = affine
    if space == "fsaverage":
        for name in ("streams", "nsdgeneral"):
            labels = np.zeros(2 * FSAVERAGE, np.int32)
            labels[rng.choice(2 * FSAVERAGE, 300, replace=False)] = rng.integers(1, max(CTABS[name]) + 1, 300)
            mini.atlases[name] = labels
            for h, part in zip(("lh", "rh"), (labels[:FSAVERAGE], labels[FSAVERAGE:])):
                path = root / f"nsddata/freesurfer/fsaverage/label/{h}.{name}.mgz"
                path.parent.mkdir(parents=True, exist_ok=True)
                nib.save(nib.MGHImage(part.reshape(-1, 1, 1), np.eye(4)), path)
            write_ctab(root / f"nsddata/freesurfer/fsaverage/label/{name}.mgz.ctab", CTABS[name])
    else:
        for name, labels in volume_atlases(grid, rng, atlases).items():
            mini.atlases[name] = labels
            path = root / f"nsddata/ppdata/{subj}/{space}/roi/{name}.nii.gz"
            path.parent.mkdir(parents=True, exist_ok=True)
            nib.save(nib.Nifti1Image(labels, affine), path)
            write_ctab(root / f"nsddata/freesurfer/{subj}/label/{name}.mgz.ctab", CTABS[name])
    n_sites = 2 * FSAVERAGE if space == "fsaverage" else int(np.prod(grid))
    pattern = {}  # 73KID -> each site's response to it, so voxels are repeatable
    for s, kids in kid73.items():
        signal = np.stack([pattern.setdefault(int(k), rng.normal(0, 1.0, n_sites)) for k in kids]) if keep else 0
        psc = signal + rng.normal(0, 0.7, (len(kids), n_sites))
        if space == "fsaverage":
            values = psc.astype(np.float32)  # fsaverage betas are decimal percent signal change
            for h, part in zip(("lh", "rh"), (values[:, :FSAVERAGE], values[:, FSAVERAGE:])):
                nib.save(nib.MGHImage(part.T.reshape(FSAVERAGE, 1, 1, -1), np.eye(4)),
                         betas_dir / f"{h}.betas_session{s:02d}.mgh")
        else:
            values = np.clip(np.round(psc * 300), -32768, 32767).astype(np.int16).reshape(len(kids), *grid)
            if "hdf5" in formats:
                with h5py.File(betas_dir / f"betas_session{s:02d}.hdf5", "w") as handle:
                    handle.create_dataset("betas", data=values.transpose(0, 3, 2, 1),
                                          chunks=(len(kids), 1, 1, 1))
            if "nifti" in formats:
                image = nib.Nifti1Image(values.transpose(1, 2, 3, 0), affine)
                image.set_data_dtype(np.int16)
                nib.save(image, betas_dir / f"betas_session{s:02d}.nii.gz")
        if keep:
            mini.betas[s] = values
    brick = root / "nsddata_stimuli/stimuli/nsd/nsd_stimuli.hdf5"
    brick.parent.mkdir(parents=True)
    with h5py.File(brick, "w") as handle:
        data = handle.create_dataset("imgBrick", shape=(N_73K, *image_hw, 3), dtype=np.uint8,
                                     chunks=(1, *image_hw, 3))
        for kid in sorted({int(k) for kids in kid73.values() for k in kids}):
            image = rng.integers(0, 256, (*image_hw, 3), dtype=np.uint8)
            data[kid - 1] = image  # 73KID is 1-based
            if keep:
                mini.images[kid] = image
    return mini
