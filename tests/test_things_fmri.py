"""``p2v import things-fmri``: a miniature THINGS-data tree becomes the study built by hand from the same numbers;
every bad tree is refused in one line before a response is read."""
from __future__ import annotations

import csv
import json

import h5py
import numpy as np
import pytest
from PIL import Image

import encoding.io.things_fmri
from encoding.io.things_fmri import import_things_fmri
from encoding.io.things_tables import open_response_data, read_response_rows
from refusal import assert_refused, forbid_reading, with_defaults
from things_miniature import build_things

ROIS = ["V1", "FFA=lFFA+rFFA", "p9=glasser-p9-\n46v"]
SIZE = 16


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return build_things(tmp_path_factory.mktemp("things") / "THINGS")


def by_hand(mini, rois: dict[str, list[str]]):
    """Voxels in any ROI (first listed wins) in table order; per split the most-seen stimuli by name, repeats in
    time order; images resized by PIL bilinear."""
    rows, labels = [], []
    for v in range(len(mini.ijk)):
        inside = [name for name, columns in rois.items() if any(mini.membership[c][v] for c in columns)]
        if inside:
            rows.append(v)
            labels.append(inside[0])
    out = {"rows": np.array(rows), "roi": labels}
    for split in ("train", "test"):
        shown = {}
        for t, trial in enumerate(mini.trials):
            if trial["trial_type"] == split:
                shown.setdefault(trial["stimulus"], []).append(mini.responses[rows, t])
        most = max(map(len, shown.values()))
        kept = sorted(s for s in shown if len(shown[s]) == most)
        out[split] = np.array([[shown[s][r] for s in kept] for r in range(most)], dtype=np.float32)
        out[f"names_{split}"] = kept
        out[f"stimuli_{split}"] = np.stack([np.asarray(Image.open(mini.files[s]).convert("RGB").resize(
            (SIZE, SIZE), Image.Resampling.BILINEAR)) for s in kept])
    return out


def test_the_study_is_the_one_built_by_hand(tree, tmp_path, capsys):
    from encoding.study import load_study
    from p2v.cli import main

    assert main(["import", "things-fmri", "--root", str(tree.root), "--subject", "1", "--rois", *ROIS, "--overlap",
                 "first", "--image-size", str(SIZE), "--out", str(tmp_path / "S")]) == 0
    study = load_study(tmp_path / "S")
    want = by_hand(tree, {"V1": ["V1"], "FFA": ["lFFA", "rFFA"], "p9": ["glasser-p9-\n46v"]})
    for split in ("train", "test"):
        np.testing.assert_array_equal(getattr(study, f"responses_{split}"), want[split])
        np.testing.assert_array_equal(getattr(study, f"stimuli_{split}"), want[f"stimuli_{split}"])
    assert study.responses_train.shape[0] == 1 and study.responses_test.shape[0] == 3  # once; once a session
    ijk = np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"], axis=1)
    np.testing.assert_array_equal(ijk, tree.ijk[want["rows"]])
    assert list(study.roi) == want["roi"] and study.rois == ["V1", "FFA", "p9"]
    np.testing.assert_array_equal(np.argwhere(np.asarray(study.mask.dataobj)), tree.ijk[want["rows"]])
    meta = json.loads((tmp_path / "S" / "study.json").read_text())
    assert meta["dataset"] == "THINGS-fMRI" and meta["subject"] == "sub-01"
    assert meta["things"]["stimulus"] == {"train": want["names_train"], "test": want["names_test"]}
    assert meta["things"]["voxels_left_out"] == len(tree.ijk) - len(want["rows"])
    out = capsys.readouterr().out
    assert f"train: kept {len(want['names_train'])} images seen 1x; dropped none" in out
    assert f"test: kept {len(want['names_test'])} images seen 3x" in out


def test_without_a_brain_mask_the_study_has_no_mask_but_keeps_the_coordinates(tmp_path):
    mini = build_things(tmp_path / "THINGS", with_brainmask=False, sessions=2)
    study = import_things_fmri(mini.root, 1, ["IT"], tmp_path / "S", image_size=SIZE)
    rows = np.flatnonzero(mini.membership["IT"])
    assert study.mask is None and study.responses_test.shape[0] == 2
    np.testing.assert_array_equal(np.asarray(study.voxels["i"]).astype(int), mini.ijk[rows, 0])


def test_reading_the_responses_takes_only_the_rows_asked_for_in_blocks(tree, monkeypatch):
    monkeypatch.setattr(encoding.io.things_tables, "CHUNK_BYTES", 3 * tree.responses.shape[1] * 8)
    source = open_response_data(tree.root / "betas_csv" / "sub-01_ResponseData.h5")
    rows = np.array([1, 4, 5, 9, 30, len(tree.ijk) - 1])
    blocks = list(read_response_rows(source, rows))
    assert [start for start, _ in blocks] == [0, 3]
    np.testing.assert_array_equal(np.concatenate([b for _, b in blocks]), tree.responses[rows].astype(np.float32))


def test_a_frame_pandas_wrote_is_read(tmp_path):
    """Where PyTables is installed: DataFrame.to_hdf's own file, compressed or not, reads as the frame."""
    pytest.importorskip("tables")
    import pandas as pd

    values = np.random.default_rng(1).normal(size=(9, 5))
    frame = pd.DataFrame(values)
    frame.insert(0, "voxel_id", np.arange(9))
    for options in ({}, {"complib": "zlib", "complevel": 4}):
        frame.to_hdf(tmp_path / "r.h5", key="df", mode="w", **options)
        source = open_response_data(tmp_path / "r.h5")
        got = np.concatenate([b for _, b in read_response_rows(source, np.array([0, 2, 8]))])
        np.testing.assert_array_equal(got, values[[0, 2, 8]].astype(np.float32))


def _rewrite_csv(path, change) -> None:
    with open(path, newline="", encoding="utf-8") as handle:
        header, *rows = list(csv.reader(handle))
    header, rows = change(header, rows)
    with open(path, "w", newline="", encoding="utf-8") as handle:
        csv.writer(handle).writerows([header, *rows])


def _stimulus(root):
    return root / "betas_csv" / "sub-01_StimulusMetadata.csv"


def _voxels(root):
    return root / "betas_csv" / "sub-01_VoxelMetadata.csv"


def _table_format(root) -> None:
    with h5py.File(root / "betas_csv" / "sub-01_ResponseData.h5", "r+") as handle:
        handle["ResponseData"].attrs["pandas_type"] = np.bytes_("frame_table")


def _missing_image(root) -> None:
    first = next(p for p in sorted((root / "images").rglob("*.jpg")))
    first.unlink()


def _other_mask(root) -> None:
    import nibabel as nib

    path = root / "brainmasks" / "sub-01_space-T1w_brainmask.nii.gz"
    image = nib.load(path)
    data = np.asarray(image.dataobj).copy()
    data[0, 0, 0] = 1
    nib.save(nib.Nifti1Image(data, image.affine), path)


BAD = {
    "subject": (None, ["--subject", "4"], "subject 4 does not exist: betas_csv holds sub-01"),
    "table format": (_table_format, [], "stores a pandas 'frame_table'; this import reads pandas' 'fixed' format"),
    "trial count": (lambda r: _rewrite_csv(_stimulus(r), lambda h, rows: (h, rows[:-1])), [],
                    "has 51 trial columns, sub-01_StimulusMetadata.csv 50 rows"),
    "trial order": (lambda r: _rewrite_csv(_stimulus(r), lambda h, rows: (h, [rows[1], rows[0], *rows[2:]])), [],
                    "trial_id must run 0..T-1 in row order"),
    "not an ROI column": (None, ["--rois", "nc_testset"], "column 'nc_testset' is not a 0/1 ROI column"),
    "unknown column": (None, ["--rois", "FFA=lFFA+mFFA"], "has no ROI column 'mFFA'"),
    "voxel table": (lambda r: _rewrite_csv(_voxels(r), lambda h, rows: (h, rows[:-1])), [],
                    "lists 84 voxels; they are not ResponseData.h5's 85 voxel_id rows in order"),
    "image missing": (_missing_image, [], "image file is missing"),
    "brain mask": (_other_mask, [], "brain voxels that are not the voxel table's 85 voxel_x/y/z in order"),
    "line break in a name": (None, ["--rois", "glasser-p9-\n46v"], "holds a tab or line break"),
}


@pytest.mark.parametrize("bad", list(BAD))
def test_a_bad_tree_is_refused_in_one_line_before_any_response_is_read(bad, tmp_path, monkeypatch, capsys):
    forbid_reading(monkeypatch, encoding.io.things_fmri, "read_response_rows", "response")
    mini = build_things(tmp_path / "THINGS")
    assert len(mini.ijk) == 85 and len(mini.trials) == 51  # the numbers the messages quote
    change, words, expect = BAD[bad]
    if change:
        change(mini.root)
    words = with_defaults(words, {"--subject": ["1"], "--rois": ROIS[:2]})
    assert_refused(["import", "things-fmri", "--root", str(mini.root), "--overlap", "first", "--image-size",
                    str(SIZE), "--out", str(tmp_path / "S"), *words], tmp_path, expect, capsys)
