"""ROI table: bootstrap statistics, counts read back from voxels.tsv, written outputs."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from encoding.base.errors import InputError
from encoding.report.roi_table import roi_table
from encoding.report.write import write_report
from encoding.base.tsv import write_tsv

from encoding import stats  # noqa: E402

ROIS = ["V1", "V2", "FFA", "PPA"]


def fake_fit_table(rng: np.random.Generator, n_per_roi=(40, 25, 30, 0), p_significant=0.5) -> dict:
    """voxels.tsv columns as p2v fit writes them: empty fit cells for non-stationary voxels."""
    roi = np.concatenate([[name] * n for name, n in zip(ROIS, n_per_roi)] + [["V1"] * 6]).astype(object)
    n = len(roi)
    stationary = rng.random(n) < 0.8
    stationary[-6:] = False  # V1 voxels that fail the filter: must not count
    test_r = rng.uniform(-0.1, 0.7, n)
    significant = rng.random(n) < p_significant
    return {
        "voxel": np.arange(n),
        "roi": roi,
        "snr": rng.random(n),
        "p_snr": rng.random(n),
        "stationary": np.where(stationary, "true", "false").astype(object),
        "best_space": np.where(stationary, "conv1", "").astype(object),
        "cv_r": np.where(stationary, test_r, np.nan),
        "test_r": np.where(stationary, test_r, np.nan),
        "p_value": np.where(stationary, 0.01, np.nan),
        "significant": np.where(stationary, np.where(significant, "true", "false"), "").astype(object),
        "explained_variance": np.where(stationary, np.maximum(test_r, 0) ** 2, np.nan),
    }


def write_fit(path: Path, table: dict, n_test: int = 126, p: float = 1e-3) -> Path:
    path.mkdir(parents=True)
    write_tsv(path / "voxels.tsv", table)
    meta = {"study": str(path.parent / "no_study"), "spaces": ["conv1"], "n_test": n_test,
            "thresholds": {"p_snr": 1e-3, "p": p}, "cv": 5, "rois": ROIS}
    (path / "fit.json").write_text(json.dumps(meta))
    return path


def direct_bootstrap(values: np.ndarray, n_bootstrap: int, seed: int) -> tuple[float, float]:
    """The protocol written out: resample voxels with replacement, mean per resample."""
    n = len(values)
    index = np.random.default_rng(seed).integers(0, n, size=(n_bootstrap, n))
    means = np.array([values[row].mean() for row in index])
    return means.mean(), means.std(ddof=BOOTSTRAP_DDOF)


# encoding.stats.bootstrap_mean's sd convention (sample sd of the bootstrap means)
BOOTSTRAP_DDOF = 1
F64 = 2.0 ** -53  # float64 unit roundoff


def gamma64(n: int) -> float:
    """Worst-case relative error of a float64 sum of n terms, in any order (Higham, Thm 3.1)."""
    return n * F64 / (1 - n * F64)


def bootstrap_rtol(values: np.ndarray, sd: float, n_bootstrap: int) -> float:
    """How far two float64 evaluations of direct_bootstrap may differ, whatever their summation order.

    values >= 0, so each draw (a mean of n) errs by <= gamma(n + 1) relative and their mean adds
    gamma(n_bootstrap + 1); the sd sees the draws' errors (<= gamma(n + 1) max(values), twice: draw and
    mean) against its own size, plus its 300-term sum of squares (halved by the sqrt). Both sides err.
    """
    n = len(values)
    mean_tol = gamma64(n + 1) + gamma64(n_bootstrap + 1)
    sd_tol = 2.01 * gamma64(n + 1) * values.max() / sd + gamma64(n_bootstrap + 3) / 2 + F64 if sd > 0 else 0.0
    return 2 * max(mean_tol, sd_tol)


def test_bootstrap_cells_match_direct_numpy():
    rng = np.random.default_rng(3)
    tables = [fake_fit_table(rng), fake_fit_table(rng, p_significant=0.2)]
    table = roi_table(tables, rois=ROIS, labels=["ConvNet", "Baseline"], n_bootstrap=300, seed=7)
    assert table.labels == ["ConvNet", "Baseline"] and table.rois == ROIS
    for f, t in enumerate(tables):
        stationary = t["stationary"] == "true"
        for r, roi in enumerate(ROIS):
            counted = (t["roi"] == roi) & stationary
            if not counted.any():
                assert np.isnan(table.pct_significant[f, r]) and table.n_voxels[f, r] == 0
                continue
            sig = 100.0 * (t["significant"][counted] == "true")
            ev = 100.0 * t["explained_variance"][counted]
            np.testing.assert_allclose((table.pct_significant[f, r], table.pct_significant_sd[f, r]),
                                       direct_bootstrap(sig, 300, 7),
                                       rtol=bootstrap_rtol(sig, table.pct_significant_sd[f, r], 300))
            np.testing.assert_allclose((table.pct_explained[f, r], table.pct_explained_sd[f, r]),
                                       direct_bootstrap(ev, 300, 7),
                                       rtol=bootstrap_rtol(ev, table.pct_explained_sd[f, r], 300))
            assert table.n_voxels[f, r] == counted.sum()


def test_pct_of_explainable_variance_by_hand(tmp_path):
    rng = np.random.default_rng(4)
    t = fake_fit_table(rng)
    n = len(t["voxel"])
    t["noise_ceiling"] = rng.uniform(0.05, 0.6, n)  # single-presentation explainable variance
    R, B, seed = 6, 250, 3
    table = roi_table([t], rois=ROIS, n_bootstrap=B, seed=seed, repeats_test=[R])
    stationary = t["stationary"] == "true"
    for r, roi in enumerate(ROIS):
        counted = (t["roi"] == roi) & stationary
        if not counted.any():
            assert np.isnan(table.pct_of_ceiling[0, r])
            continue
        ev, c = t["explained_variance"][counted], t["noise_ceiling"][counted]
        ceiling = R * c / (1 + (R - 1) * c)  # Spearman-Brown: explainable variance of the mean of R repeats
        index = np.random.default_rng(seed).integers(0, len(ev), size=(B, len(ev)))
        ratios = np.array([100 * ev[i].mean() / ceiling[i].mean() for i in index])
        # Each ratio: two means of non-negative values (gamma(n + 1) each) and a division; their mean adds
        # gamma(B + 1); the sd sees the ratios' errors against its own size; both sides err (factor 2).
        mean_tol = 2 * (2 * gamma64(len(ev) + 1) + 4 * F64 + gamma64(B + 1))
        sd = ratios.std(ddof=1)
        sd_tol = 2 * ((2 * gamma64(len(ev) + 1) + 4 * F64) * 2 * ratios.max() / sd + gamma64(B + 3))
        np.testing.assert_allclose(table.pct_of_ceiling[0, r], ratios.mean(), rtol=mean_tol)
        np.testing.assert_allclose(table.pct_of_ceiling_sd[0, r], sd, rtol=sd_tol)
        # Normalising by the single-presentation ceiling instead would be larger by ~ the step-up factor.
        assert table.pct_of_ceiling[0, r] < 100 * ev.mean() / c.mean()
    assert "% of explainable variance" in table.to_markdown()
    # Without repeats_test (an old fit.json) or the column, the row is absent.
    assert roi_table([t], rois=ROIS, n_bootstrap=B).pct_of_ceiling is None
    assert "% of explainable variance" not in roi_table([fake_fit_table(rng)], rois=ROIS, n_bootstrap=B,
                                                        repeats_test=[R]).to_markdown()


def test_significant_counts_equal_voxels_tsv(tmp_path, capsys):
    rng = np.random.default_rng(0)
    fits = [write_fit(tmp_path / "fit_a", fake_fit_table(rng)), write_fit(tmp_path / "fit_b", fake_fit_table(rng, p_significant=0.9), n_test=60)]
    table = write_report(fits, tmp_path / "R", n_bootstrap=200, seed=1)
    printed = capsys.readouterr().out
    assert (tmp_path / "R" / "table.md").read_text() in printed
    assert table.labels == ["fit_a", "fit_b"]
    with open(tmp_path / "R" / "table.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [row["label"] for row in rows] == ["fit_a", "fit_b"]
    for fit, row in zip(fits, rows):
        # count straight from the written TSV text, not through read_tsv
        with open(fit / "voxels.tsv", newline="") as f:
            voxels = list(csv.DictReader(f, delimiter="\t"))
        for roi in ROIS:
            counted = [v for v in voxels if v["roi"] == roi and v["stationary"] == "true"]
            n_sig = sum(v["significant"] == "true" for v in counted)
            assert int(row[f"{roi}_n_voxels"]) == len(counted)
            assert int(row[f"{roi}_n_significant"]) == n_sig
            if counted:  # the bootstrap mean lands near the observed share
                # it is unbiased for the share, with standard error sd / sqrt(200): 5 s.e. (two-sided
                # p ~ 6e-7), plus float64 rounding of a share <= 100 where sd = 0
                sd = float(row[f"{roi}_pct_significant_sd"])
                assert abs(float(row[f"{roi}_pct_significant_mean"]) - 100 * n_sig / len(counted)) < 5 * sd / np.sqrt(200) + 64 * F64 * 100
            else:
                assert row[f"{roi}_pct_significant_mean"] == ""
    # the significance cutoff in r implied by each fit's test-set size
    # the CSV holds repr of the same function's double: exact
    assert float(rows[0]["r_threshold"]) == pytest.approx(stats.r_threshold(126, p=1e-3), rel=0, abs=0)
    assert float(rows[1]["r_threshold"]) == pytest.approx(stats.r_threshold(60, p=1e-3), rel=0, abs=0)
    assert f"r > {stats.r_threshold(60, p=1e-3):.3f}" in printed
    for name in ("table.csv", "table.md", "table.tex", "bars.png", "bars.svg", "report.json"):
        assert (tmp_path / "R" / name).stat().st_size > 0
    summary = json.loads((tmp_path / "R" / "report.json").read_text())
    assert summary["pct_significant"][0][3] is None  # PPA has no voxels: null, not NaN


def test_r_threshold_is_the_p_cutoff_of_pearson_r():
    from scipy import stats as st

    # one-sided p of r with n - 2 df, the closed form p2v fit uses for significance
    for n in (30, 126):
        r = stats.r_threshold(n, p=1e-3)
        t = r * np.sqrt((n - 2) / (1 - r * r))
        # float64 round trip: t -> r -> t costs ~12 ulps (1 - r^2 at r <= 0.55 keeps its bits), which sf
        # amplifies by <= t^2 + 1; stdtrit and stdtr err by <= ~100 ulps each
        assert st.t.sf(t, n - 2) == pytest.approx(1e-3, rel=(t * t + 1) * 12 * 2 * F64 + 200 * 2 * F64)


def test_markdown_and_latex_render_cells():
    rng = np.random.default_rng(1)
    table = roi_table([fake_fit_table(rng)], rois=ROIS, labels=["Conv_Net"], n_bootstrap=50, seed=0, n_test=[126])
    md = table.to_markdown()
    lines = md.splitlines()
    assert lines[0] == "| measure | fit | V1 | V2 | FFA | PPA |"
    sig_row = next(line for line in lines if line.startswith("| % significant | Conv_Net"))
    cells = [c.strip() for c in sig_row.strip("|").split("|")][2:]
    assert cells[0] == f"{table.pct_significant[0, 0]:.1f} ± {table.pct_significant_sd[0, 0]:.1f}"
    assert cells[3] == "–"  # PPA: no voxels
    tex = table.to_latex()
    assert "\\% significant & Conv\\_Net & " in tex and "$\\pm$" in tex and "\\bottomrule" in tex


def test_bad_input(tmp_path):
    rng = np.random.default_rng(0)
    fit = write_fit(tmp_path / "fit", fake_fit_table(rng))
    with pytest.raises(InputError, match="2 labels given for 1 fits"):
        write_report([fit], tmp_path / "R", labels=["a", "b"], n_bootstrap=10)
    write_report([fit], tmp_path / "R", n_bootstrap=10)
    with pytest.raises(InputError, match="already exists"):
        write_report([fit], tmp_path / "R", n_bootstrap=10)
    with pytest.raises(InputError, match=r"fit\.json: file is missing"):
        write_report([tmp_path / "R"], tmp_path / "R2", n_bootstrap=10)


def test_demo_prints_the_seed_table_beside_ours(tmp_path):
    from encoding.report.seed_comparison import SEED_ROIS, SEED_TABLE_9_1, seed_comparison

    rng = np.random.default_rng(6)
    fits = [write_fit(tmp_path / "c", fake_fit_table(rng)), write_fit(tmp_path / "b", fake_fit_table(rng))]
    table = write_report(fits, tmp_path / "R", labels=["ConvNet", "Baseline"], n_bootstrap=50, seed=0)
    text = seed_comparison(json.loads((tmp_path / "R" / "report.json").read_text()))
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): [c.strip() for c in line.split("|")[3:-1]]
            for line in text.splitlines()[2:] if line.startswith("| %")}
    assert len(rows) == 4
    for row in SEED_TABLE_9_1:
        ours = table.pct_significant if row.measure == "% significant" else table.pct_explained
        f = table.labels.index(row.model)
        for roi, cell, seed_mean in zip(SEED_ROIS, rows[(row.measure, row.model)], row.mean):
            have = roi in table.rois and table.n_voxels[f, table.rois.index(roi)] > 0
            value = f"{ours[f, table.rois.index(roi)]:.1f}" if have else "–"
            assert cell == f"{value} ({seed_mean:.1f})", (row.measure, row.model, roi, cell)
    within = 0
    for row in SEED_TABLE_9_1:
        ours = table.pct_significant if row.measure == "% significant" else table.pct_explained
        f = table.labels.index(row.model)
        for roi, seed_mean in zip(SEED_ROIS, row.mean):
            if roi in table.rois and table.n_voxels[f, table.rois.index(roi)] > 0:
                within += 1 / 1.5 <= ours[f, table.rois.index(roi)] / seed_mean <= 1.5
    last = text.strip().splitlines()[-1]
    assert last.startswith(f"Magnitudes: {within} of 36 cells within a factor 1.5"), last
    from encoding.report.seed_comparison import AHEAD_SD

    assert "calibrated to Table 9.1 at seed 0" in last and f"ahead by > {AHEAD_SD:g} sds" in last, last


def test_table_shape_reads_the_seed_as_printed():
    """The shape check on the seed's own Table 9.1 and on tables that lack the shape."""
    from encoding.report.seed_comparison import SEED_ROIS, seed_shape, table_shape

    seed = seed_shape()
    # V4: (4.7 - 3.5) / hypot(0.3, 0.2); LO (10.8 - 8.4) / hypot(0.8, 0.6) = 2.4; OFA 3.6 / hypot(2.0, 1.3)
    np.testing.assert_allclose(seed.z[3:6], [1.2 / np.hypot(0.3, 0.2), 2.4, 3.6 / np.hypot(2.0, 1.3)], rtol=1e-12)
    # one "ahead" threshold (AHEAD_SD, 2 sds) everywhere: the seed is ahead in V4 and LO, not OFA, so not "holds"
    assert seed.ahead == ("V4", "LO") and set(seed.equal) == set(SEED_ROIS) - {"V4", "LO"} and not seed.holds
    assert seed_shape(ahead_sd=1.4).holds  # ahead by 1.5-3.3 sds, within 1.2 elsewhere

    def report(conv, base, sd=1.0):
        return {"labels": ["ConvNet", "Baseline"], "rois": list(SEED_ROIS), "pct_explained": [conv, base],
                "pct_explained_sd": [[sd] * 9, [sd] * 9]}

    base = [10.0] * 9
    shaped = [10.0, 11.0, 9.0, 15.0, 15.0, 15.0, 10.0, 12.0, 10.0]  # ahead by 5 / sqrt(2) = 3.5 sds
    assert table_shape(report(shaped, base)).holds
    ahead_everywhere = [15.0] * 9
    assert not table_shape(report(ahead_everywhere, base)).holds
    assert not table_shape(report(base, base)).holds  # equal everywhere: not ahead in V4/LO/OFA
    worse_in_v1 = list(shaped)
    worse_in_v1[0] = 7.0  # Baseline ahead by 2.1 sds
    assert not table_shape(report(worse_in_v1, base)).holds
    missing = report(shaped, base)
    missing["rois"] = list(SEED_ROIS[:-1])  # no PPA: NaN, neither equal nor ahead
    assert not table_shape(missing).holds
