"""NIfTI import (betas + order + masks -> study) and maps written back as volumes."""
from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from encoding.base.errors import InputError
from encoding.io.volume import import_study, lightbox_xy
from encoding.io.nifti import read_volume, write_volume
from encoding.study import load_study
from encoding.base.tsv import write_tsv

SHAPE = (6, 5, 4)
AFFINE = np.array([[2.0, 0, 0, -10], [0, 2.0, 0, -20], [0, 0, 2.5, 5], [0, 0, 0, 1]])


def _save(path: Path, data: np.ndarray, affine: np.ndarray = AFFINE) -> Path:
    nib.save(nib.Nifti1Image(data, affine), path)
    return path


def write_order(path: Path, images: np.ndarray) -> Path:
    write_tsv(path, {"image": images})
    return path


@pytest.fixture
def inputs(tmp_path):
    """Random betas for 5 train images x 2 repeats (one 4-D file) and 3 test images x 3 repeats (3-D files)."""
    rng = np.random.default_rng(0)
    n_train, r_train, n_test, r_test = 5, 2, 3, 3
    order_train = rng.permutation(np.repeat(np.arange(n_train), r_train))
    order_test = rng.permutation(np.repeat(np.arange(n_test), r_test))
    betas_train = rng.standard_normal(SHAPE + (len(order_train),)).astype(np.float32)
    betas_test = rng.standard_normal(SHAPE + (len(order_test),)).astype(np.float32)
    v1 = np.zeros(SHAPE, np.uint8)
    v1[0:2, 1:4, 1] = 1
    v1[1, 2, 2] = 1
    ffa = np.zeros(SHAPE, np.uint8)
    ffa[4:6, 0:2, 0:3] = 1
    d = tmp_path
    test_files = [_save(d / f"test_{t:02d}.nii.gz", betas_test[..., t]) for t in range(len(order_test))]
    paths = dict(
        betas_train=[_save(d / "train.nii.gz", betas_train)],
        betas_test=test_files,
        order_train=write_order(d / "order_train.tsv", order_train),
        order_test=write_order(d / "order_test.tsv", order_test),
        stimuli_train=d / "stim_train.npy",
        stimuli_test=d / "stim_test.npy",
        roi_masks=[f"V1={_save(d / 'v1.nii.gz', v1)}", f"FFA={_save(d / 'ffa.nii.gz', ffa)}"],
    )
    np.save(paths["stimuli_train"], rng.integers(0, 256, (n_train, 8, 8, 3), dtype=np.uint8))
    np.save(paths["stimuli_test"], rng.integers(0, 256, (n_test, 8, 8, 3), dtype=np.uint8))
    truth = dict(
        betas_train=betas_train, betas_test=betas_test, order_train=order_train, order_test=order_test,
        v1=v1.astype(bool), ffa=ffa.astype(bool),
    )
    return paths, truth


def _expected(betas: np.ndarray, order: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """(repeats, N, V) by a plain loop: r-th presentation (volume order) of image n."""
    n_images = order.max() + 1
    repeats = np.bincount(order)[0]
    out = np.empty((repeats, n_images, len(ijk)), np.float32)
    for n in range(n_images):
        for r, t in enumerate(np.flatnonzero(order == n)):
            for v, (i, j, k) in enumerate(ijk):
                out[r, n, v] = betas[i, j, k, t]
    return out


def test_round_trip_responses_are_the_betas_at_mask_voxels(inputs, tmp_path):
    paths, truth = inputs
    import_study(**paths, out=tmp_path / "S", subject="s01")
    study = load_study(tmp_path / "S")
    ijk = np.stack([study.voxels[c] for c in "ijk"], axis=1)
    union = truth["v1"] | truth["ffa"]
    # voxels are the union of the masks, lexicographic in (i, j, k)
    assert [tuple(c) for c in ijk] == sorted(zip(*np.nonzero(union)))
    assert list(study.roi) == ["V1" if truth["v1"][tuple(c)] else "FFA" for c in ijk]
    assert study.rois == ["V1", "FFA"] and study.subject == "s01" and study.name == "S"
    np.testing.assert_array_equal(study.responses_train, _expected(truth["betas_train"], truth["order_train"], ijk))
    np.testing.assert_array_equal(study.responses_test, _expected(truth["betas_test"], truth["order_test"], ijk))
    assert study.responses_train.dtype == np.float32 and study.responses_test.shape == (3, 3, len(ijk))
    np.testing.assert_array_equal(study.stimuli_train, np.load(paths["stimuli_train"]))
    np.testing.assert_array_equal(np.asarray(study.mask.dataobj) != 0, union)
    np.testing.assert_allclose(study.mask.affine, AFFINE, rtol=2.0 ** -24, atol=0)  # the header's float32 sform
    # flatmap: one distinct cell per voxel
    assert len({(x, y) for x, y in zip(study.voxels["x"], study.voxels["y"])}) == len(ijk)


def test_repeat_column_orders_presentations(inputs, tmp_path):
    paths, truth = inputs
    order = truth["order_train"]
    # number each image's presentations backwards: repeat 0 is its last volume
    repeat = np.zeros(len(order), int)
    for n in np.unique(order):
        where = np.flatnonzero(order == n)
        repeat[where] = np.arange(len(where))[::-1]
    write_tsv(paths["order_train"], {"image": order, "repeat": repeat})
    study = import_study(**paths, out=tmp_path / "S")
    ijk = np.stack([study.voxels[c] for c in "ijk"], axis=1)
    np.testing.assert_array_equal(study.responses_train, _expected(truth["betas_train"], order, ijk)[::-1])


def test_maps_written_back_sit_at_their_ijk(inputs, tmp_path):
    paths, _ = inputs
    import_study(**paths, out=tmp_path / "S")
    study = load_study(tmp_path / "S")
    values = np.arange(1, study.n_voxels + 1, dtype=float) * 0.5
    write_volume(values, study, tmp_path / "map.nii.gz", fill=-1.0)
    image = nib.load(tmp_path / "map.nii.gz")
    np.testing.assert_allclose(image.affine, AFFINE, rtol=2.0 ** -24, atol=0)  # NIfTI stores the sform in float32
    volume = np.asarray(image.dataobj)
    assert volume.shape == SHAPE
    for v in range(study.n_voxels):
        assert volume[study.voxels["i"][v], study.voxels["j"][v], study.voxels["k"][v]] == values[v]
    assert (volume == -1.0).sum() == np.prod(SHAPE) - study.n_voxels
    np.testing.assert_array_equal(read_volume(tmp_path / "map.nii.gz", study), values)
    _save(tmp_path / "shifted.nii.gz", volume, AFFINE + np.diag([0, 0, 0.1, 0]))
    with pytest.raises(InputError, match="shifted.nii.gz.*affine"):
        read_volume(tmp_path / "shifted.nii.gz", study)


def test_mismatched_affine_names_the_mask(inputs, tmp_path):
    paths, truth = inputs
    bad = _save(tmp_path / "ffa_moved.nii.gz", truth["ffa"].astype(np.uint8), AFFINE + np.diag([0.5, 0, 0, 0]))
    paths["roi_masks"][1] = f"FFA={bad}"
    with pytest.raises(InputError, match=r"ffa_moved\.nii\.gz: affine differs"):
        import_study(**paths, out=tmp_path / "S")
    assert not (tmp_path / "S").exists()


def test_mismatched_shape_names_the_beta_file(inputs, tmp_path):
    paths, truth = inputs
    paths["betas_test"][1] = _save(tmp_path / "small.nii.gz", truth["betas_test"][:5, ..., 1])
    with pytest.raises(InputError, match=r"small\.nii\.gz: spatial shape \(5, 5, 4\)"):
        import_study(**paths, out=tmp_path / "S")


def test_overlapping_masks_name_the_second_mask(inputs, tmp_path):
    paths, truth = inputs
    eba = np.zeros(SHAPE, np.uint8)
    eba[5, 1:3, 2] = 1  # (5, 1, 2) is inside FFA
    paths["roi_masks"].append(f"EBA={_save(tmp_path / 'eba.nii.gz', eba)}")
    with pytest.raises(InputError, match=r"eba\.nii\.gz: ROI EBA overlaps ROI FFA .* in 1 voxel"):
        import_study(**paths, out=tmp_path / "S")


@pytest.mark.parametrize("rule", ["first", "drop"])
def test_overlapping_masks_follow_the_stated_rule(inputs, tmp_path, rule, capsys):
    """EBA shares (5, 1, 2) with FFA and owns (5, 2, 2): ``first`` gives the shared voxel to FFA, ``drop`` to nobody."""
    paths, truth = inputs
    eba = np.zeros(SHAPE, np.uint8)
    eba[5, 1:3, 2] = 1
    paths["roi_masks"].append(f"EBA={_save(tmp_path / 'eba.nii.gz', eba)}")
    study = import_study(**paths, out=tmp_path / "S", overlap=rule)
    where = {tuple(int(study.voxels[c][v]) for c in "ijk"): study.voxels["roi"][v] for v in range(study.n_voxels)}
    assert where[(5, 2, 2)] == "EBA"
    assert where.get((5, 1, 2)) == ("FFA" if rule == "first" else None)
    n_union = int((truth["v1"] | truth["ffa"] | eba.astype(bool)).sum())
    assert study.n_voxels == n_union - (rule == "drop")
    assert load_study(tmp_path / "S").metadata["roi_overlap"] == {"rule": rule, "voxels": 1, "shared": {"FFA&EBA": 1}}
    assert "1 voxel(s) lie in more than one ROI mask (FFA&EBA 1)" in capsys.readouterr().out


def test_categories_table_becomes_the_studys_labels(inputs, tmp_path):
    paths, truth = inputs
    rows = {"split": ["train"] * 5 + ["test"] * 3, "index": [4, 3, 2, 1, 0, 2, 1, 0],
            "face": [1, 0, 0, 1, 0, 1, 1, 0], "place": [0, 1, 0, 0, 1, 0, 0, 1]}
    write_tsv(tmp_path / "cats.tsv", rows)
    import_study(**paths, out=tmp_path / "S", categories=tmp_path / "cats.tsv")
    cats = load_study(tmp_path / "S").categories
    assert cats.names == ["face", "place"]
    np.testing.assert_array_equal(cats.train[:, 0], [0, 1, 0, 0, 1])  # rows listed in reverse image order
    np.testing.assert_array_equal(cats.test[:, 1], [1, 0, 0])


def test_a_categories_table_missing_an_image_is_refused_before_any_beta(inputs, tmp_path, monkeypatch):
    import encoding.io.volume

    paths, truth = inputs
    write_tsv(tmp_path / "cats.tsv", {"split": ["train"] * 4 + ["test"] * 3, "index": [0, 1, 2, 3, 0, 1, 2],
                                      "face": [1, 0, 0, 1, 0, 1, 1]})
    monkeypatch.setattr(encoding.io.volume, "gather_responses", lambda *a, **k: pytest.fail("read a beta"))
    with pytest.raises(InputError, match=r"cats\.tsv: split train must list each index 0..4 once"):
        import_study(**paths, out=tmp_path / "S", categories=tmp_path / "cats.tsv")
    assert not (tmp_path / "S").exists()


def test_order_length_must_match_volumes(inputs, tmp_path):
    paths, truth = inputs
    write_order(paths["order_test"], truth["order_test"][:-1])
    with pytest.raises(InputError, match=r"order_test\.tsv: has 8 presentation rows but the 9 test beta files hold 9"):
        import_study(**paths, out=tmp_path / "S")


def test_unequal_repeats_and_stimulus_count(inputs, tmp_path):
    paths, truth = inputs
    order = truth["order_train"].copy()
    order[np.flatnonzero(order == 0)[0]] = 1  # image 1 shown 3x, image 0 once
    write_order(paths["order_train"], order)
    with pytest.raises(InputError, match=r"order_train\.tsv: every image must be shown equally often"):
        import_study(**paths, out=tmp_path / "S")
    write_order(paths["order_train"], truth["order_train"])
    np.save(paths["stimuli_train"], np.zeros((6, 8, 8, 3), np.uint8))  # one image never shown
    with pytest.raises(InputError, match=r"order_train\.tsv: the stimuli hold 6 images but 1 are never shown"):
        import_study(**paths, out=tmp_path / "S")
    np.save(paths["stimuli_train"], np.zeros((4, 8, 8, 3), np.uint8))  # order indexes image 4
    with pytest.raises(InputError, match=r"order_train\.tsv: column image must be 0\.\.3"):
        import_study(**paths, out=tmp_path / "S")


def test_stimulus_dtype_refused_gray_and_rgba_converted(inputs, tmp_path, capsys):
    paths, _ = inputs
    np.save(paths["stimuli_test"], np.zeros((3, 8, 8, 3), np.float32))
    with pytest.raises(InputError, match=r"stim_test\.npy: dtype is float32"):
        import_study(**paths, out=tmp_path / "S")
    gray = np.arange(3 * 8 * 8, dtype=np.uint8).reshape(3, 8, 8)
    np.save(paths["stimuli_test"], gray)
    rgba = np.random.default_rng(1).integers(0, 256, (5, 8, 8, 4), dtype=np.uint8)
    np.save(paths["stimuli_train"], rgba)
    study = import_study(**paths, out=tmp_path / "S")
    printed = capsys.readouterr().out
    assert "grayscale" in printed and "RGBA" in printed
    for c in range(3):
        np.testing.assert_array_equal(study.stimuli_test[..., c], gray)
    np.testing.assert_array_equal(study.stimuli_train, rgba[..., :3])


def test_existing_output_needs_force(inputs, tmp_path):
    paths, _ = inputs
    import_study(**paths, out=tmp_path / "S")
    with pytest.raises(InputError, match="already exists"):
        import_study(**paths, out=tmp_path / "S")
    import_study(**paths, out=tmp_path / "S", force=True)


def test_lightbox_panels_do_not_overlap():
    ijk = np.array([[0, 0, 3], [2, 1, 3], [0, 0, 7], [1, 1, 9], [2, 1, 9]])
    x, y = lightbox_xy(ijk)
    # 3 slices -> 2 columns; panels are (span + 1) apart: span_x = 3, span_y = 2
    np.testing.assert_array_equal(x, [0, 2, 4, 1, 2])
    np.testing.assert_array_equal(y, [0, 1, 0, 4, 4])


def test_cli_import_one_line_error(inputs, tmp_path, capsys):
    from p2v.cli import main

    paths, truth = inputs
    write_order(paths["order_test"], truth["order_test"][:-2])
    argv = ["import", "--betas-train", *map(str, paths["betas_train"]), "--betas-test", *map(str, paths["betas_test"]),
            "--order-train", str(paths["order_train"]), "--order-test", str(paths["order_test"]),
            "--stimuli-train", str(paths["stimuli_train"]), "--stimuli-test", str(paths["stimuli_test"]),
            "--roi", *paths["roi_masks"], "--out", str(tmp_path / "S")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "order_test.tsv" in err
