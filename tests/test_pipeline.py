"""`p2v fit` end to end: the fit directory contract, bad voxels, recovery of ground truth."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import scipy.stats

from p2v.cli import main
from encoding.base.tsv import read_tsv

LAYERS = ["conv1", "conv2", "conv3", "conv4", "conv5", "fc6", "fc7"]
ROIS = ["V1", "V2", "V3", "V4", "LO", "OFA", "FFA", "EBA", "PPA"]


def _flag(column):
    return np.array([str(x).lower() == "true" for x in column])


def test_fit_directory_contract(tiny_job):
    table = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    head = ["voxel", "roi", "snr", "p_snr", "stationary", "best_space", "cv_r", "test_r", "p_value",
            "significant", "explained_variance"]
    names = list(table)
    assert names[: len(head)] == head
    assert names[len(head): len(head) + 14] == [f"cv_r__{s}" for s in LAYERS] + [f"test_r__{s}" for s in LAYERS]
    truth = read_tsv(tiny_job.study / "truth.tsv")
    assert len(table["voxel"]) == len(truth["voxel"])
    meta = json.loads((tiny_job.fit_convnet / "fit.json").read_text())
    for key in ("spaces", "alphas", "cv", "thresholds", "versions", "seed", "timings"):
        assert key in meta
    assert meta["spaces"] == LAYERS and set(meta["alphas"]) == set(LAYERS)
    assert (tiny_job.fit_convnet / "test_r.nii.gz").is_file()


def test_every_map_is_on_the_mask_grid_and_holds_its_column(tiny_job):
    """Each per-voxel measure of voxels.tsv as a NIfTI with the study mask's shape and affine, value for value."""
    import nibabel as nib

    from encoding.study import load_study

    study = load_study(tiny_job.study)
    t = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    ijk = tuple(np.stack([np.asarray(study.voxels[c]).astype(int) for c in "ijk"]))
    maps = sorted(p.name for p in tiny_job.fit_convnet.glob("*.nii.gz"))
    expected = ["best_space", "cv_r", "explained_variance", "p_snr", "p_value", "significant", "snr", "test_r"]
    assert set(maps) >= {f"{c}.nii.gz" for c in expected}
    for name in maps:
        image = nib.load(tiny_job.fit_convnet / name)
        assert image.shape == study.mask.shape[:3]
        np.testing.assert_array_equal(image.affine, study.mask.affine)
    for column in ("test_r", "cv_r", "p_snr"):
        at_voxels = np.asarray(nib.load(tiny_job.fit_convnet / f"{column}.nii.gz").dataobj)[ijk]
        np.testing.assert_array_equal(at_voxels, np.asarray(t[column], dtype=float).astype(np.float32))
    significant = np.asarray(nib.load(tiny_job.fit_convnet / "significant.nii.gz").dataobj)[ijk]
    fitted = np.array([s != "" for s in t["best_space"]])
    np.testing.assert_array_equal(significant[fitted], _flag(t["significant"])[fitted].astype(np.float32))
    assert np.isnan(significant[~fitted]).all()
    codes = json.loads((tiny_job.fit_convnet / "best_space.json").read_text())["codes"]
    assert codes == {s: k + 1 for k, s in enumerate(LAYERS)}
    best = np.asarray(nib.load(tiny_job.fit_convnet / "best_space.nii.gz").dataobj)[ijk]
    np.testing.assert_array_equal(best, [codes.get(s, 0) for s in t["best_space"]])


def test_fit_columns_are_consistent(tiny_job):
    t = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    stationary = _flag(t["stationary"])
    fitted = stationary
    # Voxels failing the filter keep their row with empty fit columns.
    assert np.isnan(t["test_r"][~fitted]).all() and (t["best_space"][~fitted] == "").all()
    assert (t["p_snr"][stationary] < 1e-3).all() and (t["p_snr"][~stationary] >= 1e-3).all()
    # best space is the argmax of the per-space CV accuracy, and its test r is reported.
    cv = np.stack([t[f"cv_r__{s}"][fitted] for s in LAYERS])
    assert list(np.array(LAYERS)[cv.argmax(0)]) == list(t["best_space"][fitted])
    test = np.stack([t[f"test_r__{s}"][fitted] for s in LAYERS])
    # the selected space's own double, written by repr: exact
    np.testing.assert_allclose(t["test_r"][fitted], test[cv.argmax(0), np.arange(fitted.sum())], rtol=0, atol=0)
    # p-value and significance agree with scipy's one-sided Pearson test at n_test.
    n_test = json.loads((tiny_job.fit_convnet / "fit.json").read_text())["n_test"]
    r = t["test_r"][fitted]
    t_stat = r * np.sqrt((n_test - 2) / (1 - r**2))
    expected_p = scipy.stats.t.sf(t_stat, n_test - 2)
    # Both are float64 special.stdtr (t.sf calls it); only t differs: 1 - r^2 against (1 - r)(1 + r), <= 4
    # ulps x (1 + r^2 / (1 - r^2)) relative, which sf amplifies by <= t^2 + 1; stdtr's own error ~ tens of ulps.
    p_rtol = float(np.max((t_stat**2 + 1) * 4 * 2.0 ** -52 * (1 + r**2 / (1 - r**2)))) + 64 * 2.0 ** -52
    np.testing.assert_allclose(t["p_value"][fitted], expected_p, rtol=p_rtol, atol=0)
    assert (_flag(t["significant"][fitted]) == (t["p_value"][fitted] < 1e-3)).all()
    # the same double squared (correctly rounded) and written by repr: exact
    np.testing.assert_allclose(t["explained_variance"][fitted], np.maximum(r, 0) ** 2, rtol=0, atol=0)


def test_recovery_on_tiny_study(tiny_job):
    """The tiny preset is far smaller than `small`; recovery must still beat chance plainly."""
    truth = read_tsv(tiny_job.study / "truth.tsv")
    t = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    kept = _flag(t["stationary"])
    kind = truth["kind"]
    assert kept[kind == "signal"].mean() >= 0.95
    assert (~kept[kind == "nonstationary"]).mean() >= 0.95
    net = (kind == "signal") & kept & np.isin(truth["space"], LAYERS)
    match = np.mean(t["best_space"][net] == truth["space"][net])
    assert match > 3 / len(LAYERS), match  # chance is 1/7
    layer = {s: i for i, s in enumerate(LAYERS)}
    mean_layer = [np.mean([layer[s] for s in t["best_space"][kept & (t["roi"] == roi)]]) for roi in ROIS]
    assert mean_layer[0] < mean_layer[4] < mean_layer[-1]


def test_bad_voxels_are_excluded_and_do_not_poison(tiny_job, tmp_path):
    study = tmp_path / "S"
    shutil.copytree(tiny_job.study, study)
    truth = read_tsv(study / "truth.tsv")
    noise = np.flatnonzero(truth["kind"] == "noise")[:3]
    R = np.load(study / "responses_train.npy")
    R[0, 5, noise[0]] = np.nan
    R[1, 7, noise[1]] = np.inf
    R[:, :, noise[2]] = 1.5
    Rt = np.load(study / "responses_test.npy")
    Rt[:, :, noise[2]] = 1.5
    np.save(study / "responses_train.npy", R)
    np.save(study / "responses_test.npy", Rt)
    out = tmp_path / "FIT"
    with pytest.warns(UserWarning, match="3 voxel"):
        assert main(["fit", "--study", str(study), "--features", str(tiny_job.alexnet), "--out", str(out)]) == 0
    bad = read_tsv(out / "voxels.tsv")
    clean = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    assert list(bad["note"][noise]) == ["non-finite responses", "non-finite responses", "constant responses"]
    others = np.setdiff1d(np.arange(len(clean["voxel"])), noise)
    # The same voxels were fitted (noise voxels never pass the filter), so every other number is identical.
    np.testing.assert_array_equal(bad["test_r"][others], clean["test_r"][others])
    assert list(bad["best_space"][others]) == list(clean["best_space"][others])


def test_spaces_restricts_candidates(tiny_job, tmp_path):
    out = tmp_path / "FIT"
    assert main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.alexnet),
                 "--spaces", "conv1,fc7", "--out", str(out)]) == 0
    t = read_tsv(out / "voxels.tsv")
    assert set(t["best_space"]) <= {"conv1", "fc7", ""}
    assert [c for c in t if c.startswith("cv_r__")] == ["cv_r__conv1", "cv_r__fc7"]
    clean = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    np.testing.assert_array_equal(t["cv_r__fc7"], clean["cv_r__fc7"])


def test_p_snr_from_chooses_the_presentations(tiny_job, tmp_path, capsys):
    """The default selects on the training presentations only (the seed's); the choices that also select on the
    test presentations say so, printed and in fit.json; SNR comes from the same presentations as p_SNR."""
    from encoding.reliability import p_snr_sources as rel
    from encoding.reliability.measures import snr
    from encoding.study import load_study

    study = load_study(tiny_job.study)
    meta = json.loads((tiny_job.fit_convnet / "fit.json").read_text())
    assert meta["p_snr_from"] == "train" and meta["p_snr_notice"] is None
    default = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    # The same function on copies laid out differently (the fit takes the usable voxels' columns), so einsum's
    # summation order differs: F errs by ~ n_obs ulps (1200 x 1e-16 here, well-conditioned noise-scale data)
    # and p by that times F pdf(F) / sf(F), a few hundred at p ~ 1e-130: 1e-9 bounds it with room.
    rtol = 1e-9
    np.testing.assert_allclose(default["p_snr"], rel.p_snr(study.responses_train), rtol=rtol, atol=0)
    np.testing.assert_allclose(default["snr"], snr(study.responses_train), rtol=1e-9, atol=1e-12)
    assert (_flag(default["stationary"]) == (default["p_snr"] < 1e-3)).all()
    out = tmp_path / "FIT_all"
    capsys.readouterr()
    assert main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.categories),
                 "--p-snr-from", "all", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    meta = json.loads((out / "fit.json").read_text())
    assert meta["p_snr_from"] == "all" and meta["p_snr_notice"] == rel.circular_notice("all")
    assert "selects voxels on test presentations too" in meta["p_snr_notice"] and meta["p_snr_notice"] in printed
    assert rel.CIRCULAR["all"] in meta["p_snr_notice"]  # the measured bias
    t = read_tsv(out / "voxels.tsv")
    np.testing.assert_allclose(t["p_snr"], rel.p_snr_combined([study.responses_train, study.responses_test]),
                               rtol=rtol, atol=0)
    np.testing.assert_allclose(t["snr"], rel.snr_from(study.responses_train, study.responses_test, "all"),
                               rtol=1e-9, atol=1e-12)
    assert (_flag(t["stationary"]) == (t["p_snr"] < 1e-3)).all()
    with pytest.raises(SystemExit):
        main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.categories),
              "--p-snr-from", "both", "--out", str(tmp_path / "bad")])


def test_noise_ceiling_column_by_hand(tiny_job):
    from encoding.study import load_study

    study = load_study(tiny_job.study)
    t = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    meta = json.loads((tiny_job.fit_convnet / "fit.json").read_text())
    x = np.asarray(study.responses_test, dtype=np.float64)
    R, N = x.shape[:2]
    assert meta["repeats_test"] == R
    for v in (0, 1, len(t["voxel"]) // 2, len(t["voxel"]) - 1):
        z = (x[:, :, v] - x[:, :, v].mean(axis=1, keepdims=True)) / x[:, :, v].std(axis=1, keepdims=True)
        ev = z.mean(axis=0).var(ddof=1) / z.var(axis=1, ddof=1).mean()
        # ratios of variances of O(1) values over R * N = 240 numbers: float64 errs by ~1e-13; 1e-10 is room
        np.testing.assert_allclose(t["noise_ceiling"][v], ev - (1 - ev) / (R - 1), rtol=0, atol=1e-10)
    truth = read_tsv(tiny_job.study / "truth.tsv")
    # the ceiling tracks the truth: snr^2 / (1 + snr^2) for signal voxels, ~0 for noise voxels
    signal = truth["kind"] == "signal"
    assert np.corrcoef(t["noise_ceiling"][signal], truth["snr"][signal] ** 2 / (1 + truth["snr"][signal] ** 2))[0, 1] > 0.8


def test_fit_is_deterministic(tiny_job, tmp_path):
    out = tmp_path / "again"
    assert main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.gabor),
                 "--features", str(tiny_job.categories), "--out", str(out)]) == 0
    assert (out / "voxels.tsv").read_bytes() == (tiny_job.fit_baseline / "voxels.tsv").read_bytes()


def test_a_fit_leaves_no_process_wide_state(tiny_job, tmp_path):
    """numpy's global RNG and torch's thread count are the caller's after a fit (two fits may share a process)."""
    import torch

    from p2v.fit.pipeline import fit_study

    np.random.seed(1234)
    state = np.random.get_state()
    threads = torch.get_num_threads()
    fit_study(tiny_job.study, [tiny_job.gabor], tmp_path / "F", verbose=False)
    after = np.random.get_state()
    assert after[0] == state[0] and np.array_equal(after[1], state[1]) and after[2:] == state[2:]
    assert torch.get_num_threads() == threads


def test_convnet_beats_baseline_where_the_generator_says(tiny_job):
    truth = read_tsv(tiny_job.study / "truth.tsv")
    conv = read_tsv(tiny_job.fit_convnet / "voxels.tsv")
    base = read_tsv(tiny_job.fit_baseline / "voxels.tsv")
    kept = _flag(conv["stationary"]) & (truth["kind"] == "signal")
    net = kept & np.isin(truth["dominant"], LAYERS)  # scored against what drives a voxel most
    baseline_driven = kept & np.isin(truth["dominant"], ["gabor", "categories"])
    assert np.mean(conv["test_r"][net] - base["test_r"][net]) > 0
    assert np.mean(base["test_r"][baseline_driven] - conv["test_r"][baseline_driven]) > 0


@pytest.fixture(scope="module")
def tiny_jobs(tiny_job, tmp_path_factory):
    """The tiny preset at seed 0 (the tests' study) and at two seeds its settings were not chosen on."""
    from conftest import build_tiny_job

    return [tiny_job] + [build_tiny_job(tmp_path_factory.mktemp(f"tiny_seed{s}"), seed=s) for s in (3, 4)]


def test_roi_table_shape_at_tiny(tiny_jobs):
    """Table 9.1's shape from the tiny preset, through the report's own bootstrap table, at three seeds.

    ConvNet minus Baseline % explained variance, in bootstrap sds of the difference (encoding.report.seed_comparison.
    table_shape): ahead by more than AHEAD_SD in each of V4, LO and OFA at every seed; in the other six ROIs
    equal within sampling error: if the two models are equal there, each z is at most standard normal (the
    quadrature sd overstates the paired one), so the 18 z's squared sum below chi2(18)'s 0.999 quantile (42.3).
    Before the preset took the shape (main's tiny preset of 0.2.0) the ConvNet was ahead by > 5 sds in V1-V3
    as well (a sum of squares above 75 from those alone), and this test failed.
    """
    import dataclasses

    from encoding.report.roi_table import roi_table
    from encoding.report.seed_comparison import AHEAD_ROIS, AHEAD_SD, table_shape

    others = [r for r in ROIS if r not in AHEAD_ROIS]
    squares = []
    for job in tiny_jobs:
        fits = [read_tsv(job.fit_convnet / "voxels.tsv"), read_tsv(job.fit_baseline / "voxels.tsv")]
        table = roi_table(fits, rois=ROIS, labels=["ConvNet", "Baseline"], n_bootstrap=1000, seed=0, n_test=[40, 40])
        shape = table_shape(dataclasses.asdict(table))
        z = dict(zip(shape.rois, np.round(shape.z, 2)))
        assert set(AHEAD_ROIS) <= set(shape.ahead), (job.root, z)
        assert all(z[roi] > AHEAD_SD for roi in AHEAD_ROIS), (job.root, z)
        squares += [z[roi] ** 2 for roi in others]
    assert sum(squares) < scipy.stats.chi2.ppf(0.999, len(squares)), squares
