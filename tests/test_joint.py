"""`p2v fit --joint` end to end on voxels driven by known two-space mixtures: columns, shares, report, figures."""
from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from p2v.cli import main
from encoding.study import save_study
from encoding.base.tsv import read_tsv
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
    """The mixture study and its store; fits without --joint, with --joint (product) and --partition set. Seed 2:
    tests/test_partition_truth.py recovers the library's shares at seed 1, so through the command line they are
    recovered on another draw of the voxels, not the same one again."""
    root = tmp_path_factory.mktemp("joint")
    mixture = mixture_study(seed=2, dtype=np.float32)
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
    """Shares through ``p2v fit --joint``, with tests/test_partition_truth.py::test_partition_recovers_the_true_shares'
    tolerance and its reason there (the test set's sampling correlation of independent parts, sd <= 0.035 on a
    share at this SNR): mean |error| <= 0.05, every voxel <= 0.15."""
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


def markdown_tables(text: str) -> list[dict]:
    """The pipe tables of a Markdown text, parsed: ``head`` (cells of the first row) and ``rows`` (first cell ->
    the other cells), and the paragraph that follows each (``caption``)."""
    blocks = [b.strip() for b in text.split("\n\n") if b.strip()]
    tables = []
    for k, block in enumerate(blocks):
        if not block.startswith("|"):
            continue
        lines = [[c.strip() for c in line.strip().strip("|").split("|")] for line in block.splitlines()]
        body = [cells for cells in lines[1:] if not all(set(c) <= set("-:") for c in cells)]
        caption = blocks[k + 1] if k + 1 < len(blocks) and not blocks[k + 1].startswith("|") else ""
        tables.append({"head": lines[0], "rows": {cells[0]: cells[1:] for cells in body}, "caption": caption})
    return tables


def mean_and_sd(cell: str) -> tuple[float, float]:
    """``"8.2 ± 1.4"`` (or ``"8.2 ± 1.4 (conv3)"``) -> (8.2, 1.4)."""
    mean, sd = cell.split("(")[0].split("±")
    return float(mean), float(sd)


def bootstrap_median_sd(values: np.ndarray, n_resamples: int, seed: int) -> tuple[float, float]:
    """The sd of the median over ``n_resamples`` bootstrap resamples of ``values``, and its kurtosis (for the
    sampling error of an sd estimated from so many resamples)."""
    medians = np.median(values[np.random.default_rng(seed).integers(0, len(values), (n_resamples, len(values)))], 1)
    centred = medians - medians.mean()
    return float(medians.std(ddof=1)), float((centred ** 4).mean() / max((centred ** 2).mean() ** 2, 1e-300))


def test_the_report_adds_the_partition_per_roi(job, capsys):
    """partition.md, read as tables, says what voxels.tsv holds. Per ROI and measure, the partition table's cell
    is report.json's bootstrap mean ± sd, the mean within sampling error of the ROI's plain mean; the joint
    summary's best single space is the space of the highest mean single-space R^2, its median slope the median of
    the ROI's slopes, with an sd that an independent bootstrap of the ROI's voxels (other resamples, 4x as many)
    reproduces within the sampling error of an sd estimated from that many resamples; and the verdict below it
    names exactly the ROIs whose median is outside the slope range. The Table 9.1 files are the same as for a fit
    without --joint."""
    from encoding.report.joint_summary import SLOPE_RANGE

    out_plain, out_joint = job / "REPORT_PLAIN", job / "REPORT"
    assert main(["report", "--fit", str(job / "FIT"), "--labels", "ConvNet", "--out", str(out_plain)]) == 0
    assert main(["report", "--fit", str(job / "JOINT"), "--labels", "ConvNet", "--out", str(out_joint)]) == 0
    assert not (out_plain / "partition.md").exists()
    assert (out_plain / "table.md").read_text() == (out_joint / "table.md").read_text()
    report = json.loads((out_joint / "report.json").read_text())
    summary, check = report["partition"], report["joint"][0]
    parts, joint_table = markdown_tables((out_joint / "partition.md").read_text())
    table = voxels(job, "JOINT")
    roi = np.asarray(table["roi"]).astype(str)

    assert parts["head"][2:] == summary["rois"] and list(parts["rows"]) == summary["measures"]
    assert summary["measures"] == ["joint", "unique gabor", "unique conv1", "shared"]
    assert "product" in parts["caption"]
    for k, measure in enumerate(summary["measures"]):
        column = {"joint": "joint_r2", "shared": "shared_r2"}.get(measure, measure.replace("unique ", "unique_r2__"))
        values = 100 * as_float(table[column])
        cells = parts["rows"][measure][1:]  # after the fit's label
        for r, name in enumerate(summary["rois"]):
            mean, sd = mean_and_sd(cells[r])
            assert (mean, sd) == pytest.approx((summary["mean"][k][r], summary["sd"][k][r]), abs=0.05 + 1e-9)
            inside = (roi == name) & np.isfinite(values)
            # the bootstrap mean is within 4 of its own standard errors of the plain mean
            assert abs(summary["mean"][k][r] - values[inside].mean()) <= 4 * summary["sd"][k][r] / np.sqrt(
                summary["n_bootstrap"]) + 1e-9

    assert joint_table["head"][1:] == check["rois"]
    rows = joint_table["rows"]
    stationary = np.char.lower(np.asarray(table["stationary"]).astype(str)) == "true"
    named_misses = set()
    for r, name in enumerate(check["rois"]):
        inside = stationary & (roi == name)
        alone = {s: 100 * as_float(table[f"single_r2__{s}"])[inside].mean() for s in check["spaces"]}
        best = max(alone, key=alone.get)
        assert rows["best single R² (%)"][r].endswith(f"({best})")
        # cells are bootstrap means: the plain mean within 4 of their standard errors, and the rounding
        for row, plain in (("best single R² (%)", alone[best]),
                           ("joint R² (%)", 100 * as_float(table["joint_r2"])[inside].mean())):
            mean, sd = mean_and_sd(rows[row][r])
            assert abs(mean - plain) <= 0.05 + 4 * (sd + 0.05) / np.sqrt(check["n_bootstrap"]) + 1e-9, (row, name)
        slopes = as_float(table["joint_slope"])[inside]
        slopes = slopes[np.isfinite(slopes)]
        median, sd = mean_and_sd(rows["median slope"][r])
        assert check["median_slope"][r] == pytest.approx(np.median(slopes), abs=1e-12)
        assert median == pytest.approx(np.median(slopes), abs=0.005 + 1e-9)
        assert sd == pytest.approx(check["median_slope_sd"][r], abs=0.005 + 1e-9)
        # an sd from B resamples has relative variance (kurtosis - 1) / (4 B); both estimates carry one
        theirs, n = check["median_slope_sd"][r], check["n_bootstrap"]
        ours, kurtosis = bootstrap_median_sd(slopes, 4 * n, seed=12345 + r)
        tolerance = 4 * ours * np.sqrt((kurtosis - 1) / 4 * (1 / n + 1 / (4 * n)))
        assert abs(theirs - ours) <= tolerance + 1e-12, (name, theirs, ours, tolerance)
        low, high = SLOPE_RANGE
        if not low <= np.median(slopes) <= high:
            named_misses.add(name)
    verdict = joint_table["caption"].split("Median slope ")[-1]
    if named_misses:
        listed = verdict.split(" in ", 1)[1].rstrip(".").split("; ")
        assert {entry.split(":")[0] for entry in listed} == named_misses
    else:
        assert verdict.startswith(f"in [{SLOPE_RANGE[0]}, {SLOPE_RANGE[1]}] in every ROI")
    assert set(check["slope_misses"]) == named_misses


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


@pytest.fixture(scope="module")
def tiny_joint(tiny_job, tmp_path_factory):
    """The tiny study's joint fit over conv1 and gabor, calibrated (the default) and with --no-calibrate."""
    root = tmp_path_factory.mktemp("tiny_joint")
    fit = ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.alexnet), "--features",
           str(tiny_job.gabor), "--spaces", "conv1,gabor", "--joint", "--joint-iter", "4"]
    assert main([*fit, "--out", str(root / "JOINT")]) == 0
    assert main([*fit, "--no-calibrate", "--out", str(root / "NOCAL")]) == 0
    return root


def test_no_calibrate_changes_the_joint_predictions_scale_only(tiny_joint):
    """--no-calibrate fits the same joint model without the held-out slope: the per-space columns and the joint
    test r (blind to a positive scale) are the calibrated fit's, while the calibration, a factor in [0, 1], can only
    have spread the predictions less, so the uncalibrated slope is nowhere above the calibrated one, and below it
    where the tiny study's low SNR made the factor < 1; fit.json says which."""
    cal, raw = voxels(tiny_joint, "JOINT"), voxels(tiny_joint, "NOCAL")
    for column in [c for c in cal if not c.startswith(("joint_", "unique_r2__", "shared_r2"))]:
        np.testing.assert_array_equal(raw[column], cal[column], err_msg=column)
    r_cal, r_raw = as_float(cal["joint_test_r"]), as_float(raw["joint_test_r"])
    both = np.isfinite(r_cal) & np.isfinite(r_raw)
    assert both.sum() > 0.5 * np.isfinite(r_raw).sum()
    np.testing.assert_allclose(r_raw[both], r_cal[both], rtol=0, atol=1e-5)
    b_cal, b_raw = as_float(cal["joint_slope"]), as_float(raw["joint_slope"])
    both = np.isfinite(b_cal) & np.isfinite(b_raw)
    assert np.all(b_raw[both] <= b_cal[both] + 1e-5)
    assert np.any(b_raw[both] < b_cal[both] - 1e-3)
    meta = {name: json.loads((tiny_joint / name / "fit.json").read_text())["joint"] for name in ("JOINT", "NOCAL")}
    assert meta["NOCAL"]["calibration"].startswith("none") and not meta["JOINT"]["calibration"].startswith("none")


def test_the_joint_maps_sit_on_the_mask_grid(tiny_job, tiny_joint):
    """With a mask, each partition column is also a NIfTI on the mask's grid, value for value at the voxels' ijk."""
    import nibabel as nib

    from encoding.study import load_study

    out = tiny_joint / "JOINT"
    study = load_study(tiny_job.study)
    ijk = tuple(np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"]))
    table = voxels(tiny_joint, "JOINT")
    for column in ["joint_test_r", "joint_r2", "unique_r2__conv1", "unique_r2__gabor", "shared_r2"]:
        image = nib.load(out / f"{column}.nii.gz")
        assert image.shape == study.mask.shape[:3]
        np.testing.assert_array_equal(image.affine, study.mask.affine)
        np.testing.assert_array_equal(np.asarray(image.dataobj)[ijk], as_float(table[column]).astype(np.float32))
