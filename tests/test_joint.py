"""`p2v fit --joint` end to end on voxels driven by known two-space mixtures: columns, shares, report, figures."""
from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from p2v.cli import main
from encoding.study import save_study
from encoding.tsv import read_tsv
from features.extract import images_sha256
from features.store import write_arrays

from mixture_study import N_TEST, N_TRAIN, mixture_study  # noqa: E402  (tests/mixture_study.py)

SPACES = ["gabor", "conv1"]
PER_SPACE_HEAD = ["voxel", "roi", "snr", "p_snr", "stationary", "best_space", "cv_r", "test_r", "p_value",
                  "significant", "explained_variance"] + [f"{m}__{s}" for m in ("cv_r", "test_r") for s in SPACES]
JOINT_COLUMNS = ["joint_test_r", "joint_r2"] + [f"unique_r2__{s}" for s in SPACES] + ["shared_r2"]


def write_store(path, spaces: dict, images) -> None:
    manifest = {
        "model": "synthetic", "layers": list(spaces), "nodes": None, "weights": {"kind": "random", "seed": 0},
        "preprocessing": {"test": "test_joint"}, "images_sha256": images_sha256([images[:N_TRAIN], images[N_TRAIN:]]),
        "n_train": N_TRAIN, "n_test": N_TEST, "dtype": "float32", "fast": False,
    }
    write_arrays(path, spaces, manifest, note="synthetic features for tests/test_joint.py")


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """The mixture study and its store; fits without --joint, with --joint (product) and --partition set."""
    root = tmp_path_factory.mktemp("joint")
    mixture = mixture_study(seed=1, dtype=np.float32)
    save_study(mixture.study, root / "S")
    write_store(root / "F", mixture.spaces, mixture.images)
    fit = ["fit", "--study", str(root / "S"), "--features", str(root / "F")]
    assert main([*fit, "--out", str(root / "FIT")]) == 0
    assert main([*fit, "--joint", "--joint-iter", "10", "--out", str(root / "JOINT")]) == 0
    assert main([*fit, "--joint", "--joint-iter", "10", "--partition", "set", "--out", str(root / "SET")]) == 0
    return root


def voxels(root, name):
    return read_tsv(root / name / "voxels.tsv")


def as_float(column):
    return np.array([float(v) if v not in ("", "nan") else np.nan for v in column])


def test_the_joint_model_only_adds_columns(job):
    """Steps 1-5 are computed as without --joint: same columns, same values; the joint columns come after."""
    plain, joint = voxels(job, "FIT"), voxels(job, "JOINT")
    assert set(PER_SPACE_HEAD) <= set(plain)
    assert not set(JOINT_COLUMNS) & set(plain)
    assert list(joint)[: len(plain)] == list(plain)
    assert set(JOINT_COLUMNS) <= set(joint)
    for column in plain:
        np.testing.assert_array_equal(joint[column], plain[column], err_msg=column)


def test_the_product_parts_sum_to_the_joint_r2_and_recover_the_true_shares(job):
    """Shares as tests/test_partition_truth.py (same study, same tolerance and its reason there: the test set's
    sampling correlation of independent parts, sd 0.035 on a share): mean |error| <= 0.05, every voxel <= 0.15."""
    table = voxels(job, "JOINT")
    truth = read_tsv(job / "S" / "truth.tsv")
    unique = np.array([as_float(table[f"unique_r2__{s}"]) for s in SPACES])
    joint, shared = as_float(table["joint_r2"]), as_float(table["shared_r2"])
    fitted = np.isfinite(joint)
    assert fitted.sum() >= 0.9 * len(joint)  # SNR 2-3, no noise voxels: nearly all pass the filter
    np.testing.assert_allclose(unique[:, fitted].sum(0) + shared[fitted], joint[fitted], atol=2e-6)
    assert np.abs(shared[fitted]).max() < 1e-5  # the product measure has no shared part
    w = as_float(truth["mixture_share"])[fitted]
    share = unique[0, fitted] / unique[:, fitted].sum(0)
    assert np.abs(share - w).mean() <= 0.05 and np.abs(share - w).max() <= 0.15
    # joint_test_r is the r of the joint prediction: its square cannot fall below R^2 (r^2 >= R^2 for any fit)
    r = as_float(table["joint_test_r"])[fitted]
    assert np.all(r ** 2 >= joint[fitted] - 1e-6)
    # the slope b of the test responses on the prediction ties R^2 to r: R^2 = r^2 (2b - 1) / b^2 (centred sums)
    b = as_float(table["joint_slope"])[fitted]
    np.testing.assert_allclose(joint[fitted], r ** 2 * (2 * b - 1) / b ** 2, rtol=0, atol=1e-5)
    assert np.all(np.isfinite(as_float(table["single_r2__gabor"])[fitted]))
    full = json.loads((job / "JOINT" / "fit.json").read_text())
    assert full["scoring"] == "r" and full["joint"]["scoring"] == "r2"  # the defaults, recorded
    assert full["joint"]["median_slope"] == pytest.approx(np.nanmedian(b), abs=1e-6)
    meta = full["joint"]
    assert meta["spaces"] == SPACES and meta["partition"] == "product" and meta["n_iter"] == 10
    assert meta["sub_models"] == [] and meta["n_negative"] == {
        f"unique:{s}": int((unique[k, fitted] < 0).sum()) for k, s in enumerate(SPACES)}


def test_the_set_partition_uses_the_same_joint_model_and_sub_models(job):
    """--partition set: the joint R^2 is the product's (same model, same seeded weights); unique = R^2(all) -
    R^2(all but the space), so unique + shared = joint again, and the shares are recovered as well."""
    product, sets = voxels(job, "JOINT"), voxels(job, "SET")
    np.testing.assert_array_equal(as_float(sets["joint_r2"]), as_float(product["joint_r2"]))
    unique = np.array([as_float(sets[f"unique_r2__{s}"]) for s in SPACES])
    joint, shared = as_float(sets["joint_r2"]), as_float(sets["shared_r2"])
    fitted = np.isfinite(joint)
    np.testing.assert_allclose(unique[:, fitted].sum(0) + shared[fitted], joint[fitted], atol=2e-6)
    w = as_float(read_tsv(job / "S" / "truth.tsv")["mixture_share"])[fitted]
    share = unique[0, fitted] / unique[:, fitted].sum(0)
    assert np.abs(share - w).mean() <= 0.05 and np.abs(share - w).max() <= 0.15
    meta = json.loads((job / "SET" / "fit.json").read_text())["joint"]
    assert meta["partition"] == "set" and meta["sub_models"] == [["conv1"], ["gabor"]]


def test_the_report_adds_the_partition_per_roi(job, capsys):
    """partition.md/csv: per ROI, the bootstrap estimate of the mean unique R^2 (in %) is the plain mean of the
    ROI's fitted voxels; the Table 9.1 files are the same as for a fit without --joint."""
    out_plain, out_joint = job / "REPORT_PLAIN", job / "REPORT"
    assert main(["report", "--fit", str(job / "FIT"), "--labels", "ConvNet", "--out", str(out_plain)]) == 0
    assert main(["report", "--fit", str(job / "JOINT"), "--labels", "ConvNet", "--out", str(out_joint)]) == 0
    assert not (out_plain / "partition.md").exists()
    assert (out_plain / "table.md").read_text() == (out_joint / "table.md").read_text()
    summary = json.loads((out_joint / "report.json").read_text())["partition"]
    table = voxels(job, "JOINT")
    roi = np.asarray(table["roi"]).astype(str)
    for k, measure in enumerate(summary["measures"]):
        column = {"joint": "joint_r2", "shared": "shared_r2"}.get(measure, measure.replace("unique ", "unique_r2__"))
        values = 100 * as_float(table[column])
        for r, name in enumerate(summary["rois"]):
            inside = (roi == name) & np.isfinite(values)
            # the bootstrap mean is within 4 of its own sds of the plain mean
            assert abs(summary["mean"][k][r] - values[inside].mean()) <= 4 * summary["sd"][k][r] / np.sqrt(
                summary["n_bootstrap"]) + 1e-9
    # the joint summary: each space alone per ROI, the best of them, and the median slope, from voxels.tsv
    check = json.loads((out_joint / "report.json").read_text())["joint"][0]
    stationary = np.char.lower(np.asarray(table["stationary"]).astype(str)) == "true"
    for r, name in enumerate(check["rois"]):
        inside = stationary & (roi == name)
        alone = {s: 100 * as_float(table[f"single_r2__{s}"])[inside].mean() for s in check["spaces"]}
        assert check["best_single"][r] == max(alone, key=alone.get)
        slopes = as_float(table["joint_slope"])[inside]
        slopes = slopes[np.isfinite(slopes)]
        assert check["median_slope"][r] == pytest.approx(np.median(slopes))
        index = np.random.default_rng(check["seed"]).integers(0, len(slopes), (check["n_bootstrap"], len(slopes)))
        assert check["median_slope_sd"][r] == pytest.approx(np.median(slopes[index], axis=1).std(ddof=1))
        low, high = check["slope_range"]
        assert (name in check["slope_misses"]) == (not low <= check["median_slope"][r] <= high)
    assert "median slope" in (out_joint / "partition.md").read_text()
    assert "unique gabor" in (out_joint / "partition.md").read_text()
    assert "product" in (out_joint / "partition.md").read_text()


def test_the_figures_draw_each_spaces_unique_variance_and_the_space_that_adds_most(job):
    out = job / "FIGURES"
    assert main(["figures", "--fit", str(job / "JOINT"), "--out", str(out)]) == 0
    summary = json.loads((out / "figures.json").read_text())["partition"]
    assert summary["files"] == ["unique_gabor.png", "unique_conv1.png", "adds_most.png"]
    for name in summary["files"]:
        assert mpimg.imread(out / name).std() > 0.01  # drawn, not blank
    table = voxels(job, "JOINT")
    unique = np.array([as_float(table[f"unique_r2__{s}"]) for s in SPACES])
    fitted = np.isfinite(unique).all(0)
    best = unique[:, fitted].argmax(0)
    adds = unique[:, fitted].max(0) > 0
    assert summary["adds_most"] == {"gabor": int((adds & (best == 0)).sum()), "conv1": int((adds & (best == 1)).sum()),
                                    "none": int((~adds).sum())}
    # a voxel mostly driven by a space (true share of it > 0.7) is drawn as the space that adds most
    w = as_float(read_tsv(job / "S" / "truth.tsv")["mixture_share"])[fitted]
    assert np.all(best[w > 0.7] == 0) and np.all(best[w < 0.3] == 1)
    plain = job / "FIGURES_PLAIN"
    assert main(["figures", "--fit", str(job / "FIT"), "--out", str(plain)]) == 0
    assert json.loads((plain / "figures.json").read_text())["partition"] is None
    assert not (plain / "adds_most.png").exists()


def test_joint_needs_two_spaces_and_leaves_nothing_behind(job, capsys):
    out = job / "ONE"
    code = main(["fit", "--study", str(job / "S"), "--features", str(job / "F"), "--spaces", "gabor", "--joint",
                 "--out", str(out)])
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--joint needs at least two candidate spaces" in err


def test_the_joint_maps_sit_on_the_mask_grid(tiny_job, tmp_path):
    """With a mask, each partition column is also a NIfTI on the mask's grid, value for value at the voxels' ijk."""
    import nibabel as nib

    from encoding.study import load_study

    out = tmp_path / "JOINT"
    assert main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.alexnet), "--features",
                 str(tiny_job.gabor), "--spaces", "conv1,gabor", "--joint", "--joint-iter", "4", "--out", str(out)]) == 0
    study = load_study(tiny_job.study)
    ijk = tuple(np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"]))
    table = voxels(tmp_path, "JOINT")
    for column in ["joint_test_r", "joint_r2", "unique_r2__conv1", "unique_r2__gabor", "shared_r2"]:
        image = nib.load(out / f"{column}.nii.gz")
        assert image.shape == study.mask.shape[:3]
        np.testing.assert_array_equal(image.affine, study.mask.affine)
        np.testing.assert_array_equal(np.asarray(image.dataobj)[ijk], as_float(table[column]).astype(np.float32))
