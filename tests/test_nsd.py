"""``p2v import nsd``: a miniature NSD tree in the manual's layout becomes the study built by hand from the same
numbers; every bad tree is refused in one line before a beta is read; memory does not grow with the sessions."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image
from scipy.io import loadmat, savemat

import encoding.io.nsd
from encoding.base.errors import InputError
from encoding.io.nsd import import_nsd
from encoding.surface import Hemisphere
from nsd_miniature import FSAVERAGE, build_nsd
from refusal import assert_refused, forbid_reading, with_defaults

ROIS = ["V1=prf-visualrois:V1v+V1d", "prf-visualrois:hV4", "floc-faces:FFA-1"]
SIZE = 16


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return build_nsd(tmp_path_factory.mktemp("nsd") / "NSD")


def by_hand(mini, rois: dict[str, np.ndarray], zscore: bool = False, sessions=None):
    """The study the manual's numbers make: ROI voxels (first listed wins), splits by sharedix, the most-seen images
    of each split (73KID order), repeats in time order, int16 / 300, images resized by PIL bilinear."""
    from sklearn.preprocessing import StandardScaler

    names = list(rois)
    voxels, labels = [], []
    for ijk in np.ndindex(*next(iter(rois.values())).shape):
        inside = [n for n in names if rois[n][ijk]]
        if inside:
            voxels.append(ijk)
            labels.append(inside[0])
    at = tuple(np.array(voxels).T)
    shown = {"train": {}, "test": {}}  # 73KID -> its presentations' responses, in time order
    for s in sessions or mini.sessions:
        values = np.stack([mini.betas[s][t][at] for t in range(mini.trials_per_session)]).astype(np.float32) / 300
        if zscore:
            values = StandardScaler().fit_transform(values.astype(np.float64))
        for t, kid in enumerate(mini.kid73[s]):
            split = "test" if kid in set(mini.shared.tolist()) else "train"
            shown[split].setdefault(int(kid), []).append(values[t])
    out = {"voxels": np.array(voxels), "roi": labels}
    for split, images in shown.items():
        most = max(len(v) for v in images.values())
        kept = sorted(k for k, v in images.items() if len(v) == most)
        out[split] = np.array([[images[k][r] for k in kept] for r in range(most)], dtype=np.float32)
        out[f"kid_{split}"] = kept
        out[f"stimuli_{split}"] = np.stack([np.asarray(Image.fromarray(mini.images[k]).resize(
            (SIZE, SIZE), Image.Resampling.BILINEAR)) for k in kept])
        out[f"dropped_{split}"] = sum(len(v) != most for v in images.values())
    return out


def test_the_study_is_the_one_built_by_hand(tree, tmp_path, capsys):
    study = import_nsd(tree.root, 1, "func1pt8mm", ROIS, tmp_path / "S", image_size=SIZE, overlap="first")
    prf, faces = tree.atlases["prf-visualrois"], tree.atlases["floc-faces"]
    want = by_hand(tree, {"V1": np.isin(prf, (1, 2)), "hV4": prf == 7, "FFA-1": faces == 2})
    for split in ("train", "test"):
        np.testing.assert_allclose(getattr(study, f"responses_{split}"), want[split], rtol=1e-6, atol=0)
        np.testing.assert_array_equal(getattr(study, f"stimuli_{split}"), want[f"stimuli_{split}"])
    ijk = np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"], axis=1)
    np.testing.assert_array_equal(ijk, want["voxels"])
    assert list(study.roi) == want["roi"] and study.rois == ["V1", "hV4", "FFA-1"]
    np.testing.assert_allclose(study.mask.affine, tree.affine, rtol=1e-6)  # NIfTI keeps float32
    assert study.mask.shape == tree.atlases["prf-visualrois"].shape
    meta = json.loads((tmp_path / "S" / "study.json").read_text())
    assert meta["subject"] == "subj01" and meta["dataset"] == "NSD"
    record = meta["nsd"]
    assert record["73KID"] == {"train": want["kid_train"], "test": want["kid_test"]}
    assert record["sessions"] == [1, 2, 3] and record["trial_table"] == "responses.tsv"
    assert record["train"]["dropped"] == want["dropped_train"] and record["zscore_sessions"] is False
    out = capsys.readouterr().out
    assert f"train: kept {len(want['kid_train'])} images seen {len(want['train'])}x; dropped" in out
    assert f"test: kept {len(want['kid_test'])} images seen {len(want['test'])}x" in out
    assert "read sessions 1-3" in out and "int16 / 300" in out


def test_zscored_sessions_are_scikit_learns_standard_scaler_per_session(tree, tmp_path):
    study = import_nsd(tree.root, 1, "func1pt8mm", ["prf-visualrois"], tmp_path / "S", image_size=SIZE,
                       zscore_sessions=True, sessions="1,3")
    prf = tree.atlases["prf-visualrois"]
    rois = {name: prf == value for value, name in enumerate(["V1v", "V1d", "V2v", "V2d", "V3v", "V3d", "hV4"], 1)}
    want = by_hand(tree, rois, zscore=True, sessions=[1, 3])
    np.testing.assert_allclose(study.responses_train, want["train"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(study.responses_test, want["test"], rtol=1e-5, atol=1e-5)
    assert study.metadata["nsd"]["sessions_left_out"] == [2] and study.metadata["nsd"]["zscore_sessions"]


def test_nifti_betas_and_the_design_alone_give_the_same_study(tmp_path):
    """The same numbers as .nii.gz, the trials from nsd_expdesign.mat (no responses.tsv): the HDF5 study again."""
    hdf5 = build_nsd(tmp_path / "A", seed=3)
    nifti = build_nsd(tmp_path / "B", seed=3, formats=("nifti",), with_responses_tsv=False)
    a = import_nsd(hdf5.root, 1, "func1pt8mm", ROIS, tmp_path / "SA", sessions="1-3", image_size=SIZE, overlap="drop")
    b = import_nsd(nifti.root, 1, "func1pt8mm", ROIS, tmp_path / "SB", sessions="1-3", image_size=SIZE,
                   overlap="drop")
    for name in ("responses_train", "responses_test", "stimuli_train", "stimuli_test"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert b.metadata["nsd"]["trial_table"].startswith("nsd_expdesign.mat")


def fake_fsaverage() -> dict[str, Hemisphere]:
    """fsaverage's 163842 vertices a hemisphere, every one on a flat patch (nilearn would download the mesh)."""
    rng = np.random.default_rng(0)
    faces = np.arange(FSAVERAGE - FSAVERAGE % 3).reshape(-1, 3)
    faces = np.vstack([faces, [FSAVERAGE - 3, FSAVERAGE - 2, FSAVERAGE - 1]])
    flat = rng.normal(0, 50, (FSAVERAGE, 2))
    zeros = np.zeros((FSAVERAGE, 3))
    return {h: Hemisphere(zeros, zeros, zeros, faces, flat + (i * 200, 0), faces, np.zeros(FSAVERAGE))
            for i, h in enumerate(("left", "right"))}


def test_fsaverage_betas_and_labels(tmp_path, monkeypatch):
    mesh = fake_fsaverage()
    monkeypatch.setattr(encoding.io.nsd, "load_mesh", lambda name: mesh)
    mini = build_nsd(tmp_path / "NSD", space="fsaverage", sessions=2, trials_per_session=20)
    study = import_nsd(mini.root, 1, "fsaverage", ["streams:early", "nsdgeneral"], tmp_path / "S", image_size=SIZE,
                       overlap="first")
    streams, general = mini.atlases["streams"], mini.atlases["nsdgeneral"]
    sites = np.flatnonzero((streams == 1) | (general == 1))  # left hemisphere first, by vertex
    np.testing.assert_array_equal(np.where(study.voxels["hemi"] == "left", 0, FSAVERAGE) + study.voxels["vertex"],
                                  sites)
    assert list(study.roi) == ["early" if streams[s] == 1 else "nsdgeneral" for s in sites]
    shown = {}
    for s in mini.sessions:
        for t, kid in enumerate(mini.kid73[s]):
            if kid not in set(mini.shared.tolist()):
                shown.setdefault(int(kid), []).append(mini.betas[s][t][sites])  # float32 as stored: no scaling
    most = max(map(len, shown.values()))
    want = np.array([[shown[k][r] for k in sorted(k for k in shown if len(shown[k]) == most)] for r in range(most)])
    np.testing.assert_array_equal(study.responses_train, want)
    assert study.mesh == "fsaverage" and study.metadata["nsd"]["scaling"] == [">f4 as stored"] or \
        study.metadata["nsd"]["scaling"][0].endswith("as stored")


def _rewrite_mat(path: Path, change) -> None:
    mat = {k: v for k, v in loadmat(path).items() if not k.startswith("__")}
    change(mat)
    savemat(path, mat)


def _first_trial_outside(root: Path) -> None:
    """The image of trial 1 of session 1 becomes 73KID 73001, in the design and in responses.tsv alike."""
    mat_path = root / "nsddata/experiments/nsd/nsd_expdesign.mat"
    order = loadmat(mat_path)["masterordering"].astype(int).ravel()
    _rewrite_mat(mat_path, lambda m: m["subjectim"].__setitem__((0, order[0] - 1), 73001))
    tsv = root / "nsddata/ppdata/subj01/behav/responses.tsv"
    header, *rows = [line.split("\t") for line in tsv.read_text().splitlines()]
    first = rows[0][4]
    for cells in rows:
        cells[4] = "73001" if cells[4] == first else cells[4]
    tsv.write_text("\n".join("\t".join(cells) for cells in [header, *rows]) + "\n")


def _short_brick(root: Path) -> None:
    path = root / "nsddata_stimuli/stimuli/nsd/nsd_stimuli.hdf5"
    with h5py.File(path, "w") as handle:
        handle.create_dataset("imgBrick", shape=(1000, 20, 20, 3), dtype=np.uint8)


def _other_grid(root: Path) -> None:
    path = root / "nsddata_betas/ppdata/subj01/func1pt8mm/betas_fithrf_GLMdenoise_RR/betas_session02.hdf5"
    with h5py.File(path, "w") as handle:
        handle.create_dataset("betas", shape=(40, 5, 6, 8), dtype=np.int16, chunks=(40, 1, 1, 1))


def _disagreeing_tables(root: Path) -> None:
    tsv = root / "nsddata/ppdata/subj01/behav/responses.tsv"
    lines = tsv.read_text().splitlines()
    cells = lines[5].split("\t")
    cells[4] = str(int(cells[4]) % 73000 + 1)
    tsv.write_text("\n".join([*lines[:5], "\t".join(cells), *lines[6:]]) + "\n")


BAD = {
    "missing session": (lambda r: (r / "nsddata_betas/ppdata/subj01/func1pt8mm/betas_fithrf_GLMdenoise_RR/"
                                   "betas_session02.hdf5").unlink(), [], "betas_session02.hdf5: file is missing"),
    "grid": (_other_grid, [], "dataset 'betas' has shape (40, 5, 6, 8)"),
    "image outside the brick": (_first_trial_outside, [], "shows 73KID 73001, outside the stimulus brick's 1-73000"),
    "subject": (None, ["--subject", "9"], "subject 9 does not exist: the NSD has subjects 1-8"),
    "brick shape": (_short_brick, [], "'imgBrick' is uint8 (1000, 20, 20, 3), expected uint8 (73000, H, W, 3)"),
    "tables disagree": (_disagreeing_tables, [], "where nsd_expdesign.mat has"),
    "session outside the design": (None, ["--sessions", "2-5"], "session 4 is not among subj01's sessions"),
    "unknown label": (None, ["--rois", "prf-visualrois:V4"], "has no label 'V4' (labels: V1v, V1d"),
    "overlap": (None, ["--rois", "prf-visualrois", "floc-faces"], "pass --overlap first or --overlap drop"),
    "design only, sessions missing": (lambda r: (r / "nsddata/ppdata/subj01/behav/responses.tsv").unlink(), [],
                                      "betas_session04.hdf5: file is missing (nor is betas_session04.nii.gz there)"),
}


@pytest.mark.parametrize("bad", list(BAD))
def test_a_bad_tree_is_refused_in_one_line_before_any_beta_is_read(bad, tmp_path, monkeypatch, capsys):
    forbid_reading(monkeypatch, encoding.io.nsd, "read_session", "beta")
    mini = build_nsd(tmp_path / "NSD")
    change, words, expect = BAD[bad]
    if change:
        change(mini.root)
    words = with_defaults(words, {"--subject": ["1"], "--rois": ROIS[:1]})
    assert_refused(["import", "nsd", "--root", str(mini.root), "--space", "func1pt8mm", "--image-size", str(SIZE),
                    "--out", str(tmp_path / "S"), *words], tmp_path, expect, capsys)


def test_int16_betas_with_a_header_scaling_are_refused(tmp_path):
    import nibabel as nib

    mini = build_nsd(tmp_path / "NSD", formats=("nifti",), sessions=1)
    path = mini.root / "nsddata_betas/ppdata/subj01/func1pt8mm/betas_fithrf_GLMdenoise_RR/betas_session01.nii.gz"
    image = nib.load(path)
    scaled = nib.Nifti1Image(np.asarray(image.dataobj), image.affine)
    scaled.header.set_data_dtype(np.int16)
    scaled.header.set_slope_inter(2.0, 0.0)
    nib.save(scaled, path)
    with pytest.raises(InputError, match="carry a header scaling"):
        import_nsd(mini.root, 1, "func1pt8mm", ROIS[:1], tmp_path / "S", image_size=SIZE)


PEAK = """
import json, sys, tracemalloc
from encoding.io.nsd import import_nsd
root, out, sessions = sys.argv[1:4]
tracemalloc.start()  # the Python heap (numpy's arrays included); its own bookkeeping is a few bytes an allocation
import_nsd(root, 1, "func1pt8mm", ["nsdgeneral"], out, sessions=sessions, image_size=16)
# VmHWM: this process's own peak RSS (ru_maxrss would count the pages of the pytest process it was forked from)
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps({"peak_rss_kib": hwm, "traced_peak": tracemalloc.get_traced_memory()[1]}))
"""


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads the peak RSS from /proc (Linux)")
def test_peak_memory_does_not_grow_with_the_number_of_sessions(tmp_path):
    """2 vs 8 sessions of 750 trials x 9216 voxels: 6 more sessions would hold 158 MiB more if kept in memory."""
    mini = build_nsd(tmp_path / "NSD", sessions=8, trials_per_session=750, grid=(24, 24, 16), atlases="general",
                     keep=False)
    per_session = 750 * 24 * 24 * 16 * 4  # float32 betas at the ROI voxels
    peak = {}
    for n in (2, 8):
        done = subprocess.run([sys.executable, "-c", PEAK, str(mini.root), str(tmp_path / f"S{n}"), f"1-{n}"],
                              capture_output=True, text=True, check=True)
        peak[n] = json.loads(done.stdout.strip().splitlines()[-1])
    rss = {n: peak[n]["peak_rss_kib"] * 1024 for n in peak}
    traced = {n: peak[n]["traced_peak"] for n in peak}
    print(f"\npeak RSS: 2 sessions {rss[2] / 2**20:.1f} MiB, 8 sessions {rss[8] / 2**20:.1f} MiB; "
          f"tracemalloc peak: {traced[2] / 2**20:.1f} MiB, {traced[8] / 2**20:.1f} MiB; "
          f"one session's betas {per_session / 2**20:.1f} MiB")
    assert rss[8] - rss[2] < per_session, rss
    assert traced[8] - traced[2] < per_session / 2, traced


def test_an_imported_study_runs_through_extract_fit_report_and_page(tmp_path):
    """The import's study is an ordinary one: gabor features, a fit, the ROI table and the page, as a user runs them."""
    from encoding.base.tsv import read_tsv
    from p2v.cli import main

    from encoding.study import load_study

    mini = build_nsd(tmp_path / "NSD", sessions=4, trials_per_session=60, grid=(8, 7, 6))
    s, f, fit, report, page = (str(tmp_path / n) for n in ("S", "F", "FIT", "R", "P"))
    for argv in (["import", "nsd", "--root", str(mini.root), "--subject", "1", "--space", "func1pt8mm", "--rois",
                  "V1=prf-visualrois:V1v+V1d", "V2=prf-visualrois:V2v+V2d", "prf-visualrois:hV4", "--image-size",
                  "32", "--out", s],
                 ["extract", "--study", s, "--model", "gabor", "--out", f],
                 ["fit", "--study", s, "--features", f, "--out", fit],
                 ["report", "--fit", fit, "--n-bootstrap", "50", "--out", report],
                 ["page", "--fit", fit, "--report", report, "--out", page]):
        assert main(argv) == 0, argv
    study = load_study(s)
    voxels = read_tsv(tmp_path / "FIT" / "voxels.tsv")
    assert len(voxels["voxel"]) == study.n_voxels and list(voxels["roi"]) == list(study.roi)
    table = (tmp_path / "R" / "table.csv").read_text().splitlines()[0].split(",")
    for roi in ("V1", "V2", "hV4"):
        assert f"{roi}_n_voxels" in table
    assert (tmp_path / "P" / "index.html").stat().st_size > 0
