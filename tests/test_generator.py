"""The synthetic generator writes what its ground truth says."""
import numpy as np
import pytest

from encoding.study import Categories, load_study, save_study
from synthetic_fmri.generator import Design, SourceSpace, layer_for_roi, simulate_study
from synthetic_fmri.layout import ROIS, cortex_layout

LAYERS = ["conv1", "conv2", "fc6"]


def _spaces(n, rng):
    return {
        "conv1": SourceSpace(rng.random((n, 4 * 6 * 6)).astype(np.float32), (4, 6, 6)),
        "conv2": SourceSpace(rng.random((n, 8 * 3 * 3)).astype(np.float32), (8, 3, 3)),
        "fc6": SourceSpace(rng.random((n, 50)).astype(np.float32), (50,)),
        "gabor": SourceSpace(rng.random((n, 30)).astype(np.float32), (30,)),
    }


def _simulate():
    rng = np.random.default_rng(1)
    design = Design(n_train=120, n_test=30, repeats_train=2, repeats_test=8, voxels_per_roi=40,
                    share_noise=0.2, share_nonstationary=0.2, snr_range=(0.5, 2.0))
    n = design.n_train + design.n_test
    images = rng.integers(0, 255, size=(n, 8, 8, 3), dtype=np.uint8)
    names = ["face", "body", "building", "animal"]
    labels = (rng.random((n, 4)) < 0.3).astype(np.uint8)
    cats = Categories(names=names, train=labels[:120], test=labels[120:])
    return simulate_study(_spaces(n, rng), images[:120], images[120:], design, seed=3, categories=cats, layers=LAYERS)


@pytest.fixture(scope="module")
def study():
    return _simulate()


def test_layout_is_posterior_to_anterior_and_disjoint():
    layout = cortex_layout(30)
    centres = [layout.x[layout.roi == r].mean() for r in ROIS]
    assert centres[0] < centres[1] < centres[2] < centres[3] < centres[-1]
    cells = {tuple(c) for c in layout.ijk}
    assert len(cells) == layout.n_voxels  # no two voxels share a place


def test_layer_rises_along_hierarchy():
    rng = np.random.default_rng(0)
    means = [np.mean([layer_for_roi(r, 9, 7, rng) for _ in range(400)]) for r in range(9)]
    # The expected means rise by >= 0.56 per ROI (0.75 before the clip at either end); a draw's sd is
    # <= 0.67, so a difference of two 400-draw means has s.e. <= 0.047: 5 s.e. still leave a rise of 0.32.
    assert all(b >= a + 0.56 - 5 * 0.047 for a, b in zip(means, means[1:]))
    assert means[0] < 1 and means[-1] > 5


def test_truth_matches_responses(study):
    kind = study.truth["kind"]
    R = study.responses_train.astype(np.float64)
    # Responses repeat across presentations exactly for signal voxels.
    r_between = np.array([np.corrcoef(R[0, :, v], R[1, :, v])[0, 1] for v in range(study.n_voxels)])
    snr = study.truth["snr"]
    expected = snr**2 / (1 + snr**2)  # correlation between two presentations
    sig = kind == "signal"
    assert np.corrcoef(r_between[sig], expected[sig])[0, 1] > 0.8
    # r of two independent presentations has sd ~ 1 / sqrt(119); over 83 noise (66 nonstationary) voxels
    # the mean's s.e. is 0.010 (0.012): 0.05 is 4-5 s.e.
    assert abs(np.mean(r_between[kind == "noise"])) < 0.05
    assert abs(np.mean(r_between[kind == "nonstationary"])) < 0.05
    assert set(study.truth["space"][kind == "noise"]) == {""}
    assert (study.truth["stationary"] == (kind != "nonstationary")).all()


def test_category_voxels_prefer_their_category(study):
    cat = (study.truth["space"] == "categories") & (study.truth["kind"] == "signal")
    assert cat.sum() > 0
    assert set(study.roi[cat]) <= {"OFA", "FFA", "EBA", "PPA"}
    labels = study.categories.train
    mean_resp = study.responses_train.mean(0)
    for v in np.flatnonzero(cat & (study.roi == "FFA")):
        face = labels[:, 0] == 1
        assert mean_resp[face, v].mean() > mean_resp[~face, v].mean()


def test_deterministic_and_round_trips(study, tmp_path):
    again = _simulate()
    np.testing.assert_array_equal(again.responses_train, study.responses_train)
    path = save_study(study, tmp_path / "s")
    loaded = load_study(path)
    np.testing.assert_array_equal(loaded.responses_test, study.responses_test)
    assert list(loaded.truth["space"]) == list(study.truth["space"])
    assert loaded.mask is not None and loaded.mask.get_fdata().sum() == study.n_voxels


def test_feature_share_and_snr_by_roi():
    """feature_share: that share of a voxel's image-locked variance is a linear function of its source."""
    rng = np.random.default_rng(5)
    n_train, n_test, p = 1000, 20, 40  # dense voxels weight a random fifth of features: ~8 here, never none
    design = Design(n_train=n_train, n_test=n_test, repeats_train=4, repeats_test=2, voxels_per_roi=30,
                    share_noise=0.0, share_nonstationary=0.0, rois=("V1", "V2"), snr_range=(50.0, 50.0),
                    snr_by_roi={"V1": (30.0, 40.0)}, feature_share={"V1": 0.25})
    features = rng.standard_normal((n_train + n_test, p)).astype(np.float32)
    images = np.zeros((n_train + n_test, 4, 4, 3), dtype=np.uint8)
    study = simulate_study({"fc6": SourceSpace(features, (p,))}, images[:n_train], images[n_train:], design, seed=2)
    roi, snr = np.asarray(study.voxels["roi"]), np.asarray(study.truth["snr"])
    assert np.all((snr[roi == "V1"] >= 30) & (snr[roi == "V1"] <= 40)) and np.allclose(snr[roi == "V2"], 50, rtol=1e-12)  # exp(log(50)): an ulp or two
    y = np.asarray(study.responses_train, dtype=np.float64).mean(0)
    X = np.column_stack([np.ones(n_train), features[:n_train]])
    fitted = X @ np.linalg.lstsq(X, y, rcond=None)[0]
    r2 = 1 - ((y - fitted) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)
    # Noise is 1/(snr^2 R) <= 1/3600 of the variance; OLS on 40 features over 1000 images adds ~0.75 * 40/1000
    # = 0.03 to V1's R^2 by chance (the unexplained part's overlap with the features), with sd ~0.01 over 30
    # voxels: V2 (all explained) > 0.95; V1's mean within 0.08 of 0.25 (a wrong share, 0.5 or 1, fails).
    assert r2[roi == "V2"].min() > 0.95
    assert abs(r2[roi == "V1"].mean() - 0.25) < 0.08, r2[roi == "V1"].mean()


def two_roi_design(n_train, n_test, repeats_test, **kwargs) -> Design:
    """V1 and V2 at single-trial SNR 0.5-2, two training presentations, no baselines."""
    return Design(n_train=n_train, n_test=n_test, repeats_train=2, repeats_test=repeats_test, rois=("V1", "V2"),
                  snr_range=(0.5, 2.0), gabor_share={}, category_share={}, **kwargs)


def fc6_replicated(design: Design, n_features: int, features_seed: int, seed: int, test_replicate: bool = True):
    """The study of ``design`` driven by one Gaussian space "fc6" on blank images, its features and images."""
    from synthetic_fmri.generator import simulate_replicated

    n = design.n_train + design.n_test
    features = {"fc6": np.random.default_rng(features_seed).standard_normal((n, n_features))}
    blank = np.zeros((n, 1, 1, 3), dtype=np.uint8)
    rep = simulate_replicated(features, blank[:design.n_train], blank[design.n_train:], design, seed=seed,
                              test_replicate=test_replicate)
    return rep, features, blank


def test_test_replicate_is_a_second_session_of_the_same_study():
    """Same images and noise-free responses, new noise: the study is unchanged by drawing it; per voxel, the two
    sessions' test means covary by snr² var(signal) = snr² (unit-variance signal) and their noise is independent."""
    n_train, n_test, repeats = 60, 400, 4
    design = two_roi_design(n_train, n_test, repeats, voxels_per_roi=30, share_noise=0.3, share_nonstationary=0.0)
    rep, features, blank = fc6_replicated(design, n_features=40, features_seed=4, seed=2)
    plain = simulate_study(features, blank[:n_train], blank[n_train:], design, seed=2)
    np.testing.assert_array_equal(rep.study.responses_train, plain.responses_train)
    np.testing.assert_array_equal(rep.study.responses_test, plain.responses_test)
    a, b = rep.study.responses_test.mean(0), rep.responses_test_replicate.mean(0)
    assert b.shape == a.shape and not np.array_equal(a, b)
    snr = np.asarray(rep.study.truth["snr"], dtype=float)
    cov = ((a - a.mean(0)) * (b - b.mean(0))).sum(0) / (n_test - 1)
    # sample covariance of two means: sd about sqrt((snr² + 1/R)² + snr^4) / sqrt(N) (Gaussian products)
    se = np.sqrt((snr**2 + 1 / repeats) ** 2 + snr**4) / np.sqrt(n_test)
    assert np.all(np.abs(cov - snr**2) < 5 * se)
    noise = np.asarray(rep.study.truth["kind"]) == "noise"
    # independent noise: the noise voxels' covariance is 0 within 5 se, se = (1/R) / sqrt(N), pooled over voxels
    assert abs(cov[noise].mean()) < 5 * (1 / repeats) / np.sqrt(n_test * noise.sum())


def test_expected_test_is_each_images_noise_free_response():
    """``expected_test`` is E[presentation | image]: the presentations minus it are the generator's unit-variance
    noise (mean 0, variance 1, no slope on it); a non-stationary voxel's is constant over the images (its
    tuning moves), the stationary ones' vary with snr² variance."""
    n_train, n_test, repeats = 40, 300, 6
    design = two_roi_design(n_train, n_test, repeats, voxels_per_roi=40, share_noise=0.2, share_nonstationary=0.3)
    rep, _, _ = fc6_replicated(design, n_features=30, features_seed=5, seed=3, test_replicate=False)
    kind = np.asarray(rep.study.truth["kind"])
    snr = np.asarray(rep.study.truth["snr"], dtype=float)
    expected = rep.expected_test
    assert expected.shape == (n_test, rep.study.n_voxels)
    stationary = kind != "nonstationary"
    assert (~stationary).sum() > 5 and np.ptp(expected[:, ~stationary], axis=0).max() == 0
    residual = rep.study.responses_test[:, :, stationary] - expected[:, stationary]
    n = residual.size
    assert abs(residual.mean()) < 5 / np.sqrt(n)
    assert abs(residual.var() - 1) < 5 * np.sqrt(2 / n)
    # no slope of the noise on the expectation (a missing snr factor would leave one of 1 - 1/snr)
    e = expected[:, stationary] - expected[:, stationary].mean(0)
    slope = (residual.mean(0) * e).sum() / (e * e).sum()
    assert abs(slope) < 5 * np.sqrt(1 / repeats / (e * e).sum())
    signal = kind[stationary] == "signal"
    # a unit-variance signal's variance over n_test images has relative sd sqrt(2 / (n_test - 1))
    assert np.allclose(expected[:, stationary][:, signal].var(0), snr[stationary][signal] ** 2,
                       rtol=5 * np.sqrt(2 / (n_test - 1)))


def test_dominant_source_and_its_share():
    """truth's dominant: the space giving most of a voxel's image-locked variance, and its share, checked against
    what ordinary least squares on each space explains of the (nearly noise-free) responses."""
    rng = np.random.default_rng(7)
    n_train, n_test, p = 1000, 20, 40
    design = Design(n_train=n_train, n_test=n_test, repeats_train=4, repeats_test=2, voxels_per_roi=30,
                    share_noise=0.1, share_nonstationary=0.0, rois=("V1", "V2"), snr_range=(50.0, 50.0),
                    gabor_share={}, category_share={}, baseline_mix={"V1": 0.7}, feature_share={"V1": 0.5})
    spaces = {name: SourceSpace(rng.standard_normal((n_train + n_test, p)).astype(np.float32), (p,))
              for name in ("fc6", "gabor")}
    images = np.zeros((n_train + n_test, 4, 4, 3), dtype=np.uint8)
    study = simulate_study(spaces, images[:n_train], images[n_train:], design, seed=2)
    roi, kind = np.asarray(study.voxels["roi"]), np.asarray(study.truth["kind"])
    dominant, share = np.asarray(study.truth["dominant"]), np.asarray(study.truth["dominant_share"], dtype=float)
    v1, v2 = (roi == "V1") & (kind == "signal"), (roi == "V2") & (kind == "signal")
    assert set(dominant[v1]) == {"gabor"} and np.allclose(share[v1], 0.7 * 0.5)  # baseline 0.7 of the explained 0.5
    assert set(dominant[v2]) == {"fc6"} and np.allclose(share[v2], 1.0)
    assert set(dominant[kind == "noise"]) == {""} and np.isnan(share[kind == "noise"]).all()
    assert set(np.asarray(study.truth["space"])[v1]) == {"fc6"}  # the drawn source is kept
    y = np.asarray(study.responses_train, dtype=np.float64).mean(0)

    def r2(name):
        X = np.column_stack([np.ones(n_train), spaces[name].features[:n_train]])
        fitted = X @ np.linalg.lstsq(X, y, rcond=None)[0]
        return 1 - ((y - fitted) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)

    # as in test_feature_share_and_snr_by_roi: chance adds ~0.03 to an OLS R^2 here, sd ~0.01 over 30 voxels
    gabor, fc6 = r2("gabor"), r2("fc6")
    assert abs(gabor[v1].mean() - 0.35) < 0.08 and abs(fc6[v1].mean() - 0.15) < 0.08
    assert np.all(gabor[v1] > fc6[v1])
