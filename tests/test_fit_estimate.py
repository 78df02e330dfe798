"""``p2v fit --estimate`` (issue 40 item 4) and the memory a fit records: what it predicts for is the fit's own work,
it writes nothing, and fit.json's peaks are per space. The estimate's accuracy is measured, not tested
(bench/bench_estimate.py: predicted against measured time and memory; no timed tests)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from encoding.ridge.bases import dual_bases, kfold_splits, primal_bases
from encoding.ridge.cost import Machine, space_cost
from encoding.ridge.kernels import zscore_features, zscore_kernel
from encoding.ridge.scores import alpha_components, default_alphas
from p2v.cli import main

# fixed rates: the tests never time anything
MACHINE = Machine(gemm_flops=50e9, gemm64_flops=25e9, zscore_values=5e7, gather_values=2e8, eigh_seconds=0.5,
                  eigh_exponent=3.0, threads=2, seconds=0.0)


@pytest.fixture
def fixed_machine(monkeypatch):
    import p2v.fit.estimate

    monkeypatch.setattr(p2v.fit.estimate, "measure_machine", lambda *a, **k: MACHINE)


def test_estimate_writes_nothing_and_predicts_the_fits_own_voxels_and_spaces(tiny_job, tmp_path, capsys,
                                                                          fixed_machine, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "FIT"
    assert main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.alexnet), "--out", str(out),
                 "--estimate"]) == 0
    assert not out.exists() and list(tmp_path.iterdir()) == []
    printed = capsys.readouterr().out
    fit = json.loads((tiny_job.fit_convnet / "fit.json").read_text())
    # the voxels it predicts for are those the fit fitted: the filter ran, it was not guessed
    assert f"{fit['n_stationary']} fitted voxels" in printed
    space_lines = [line.strip() for line in printed.splitlines() if line.startswith("  ") and " features, " in line]
    assert [line.split(" ")[0] for line in space_lines] == fit["spaces"]
    for line, space in zip(space_lines, fit["spaces"]):
        assert f"{fit['solver'][space]})" in line  # the solver the fit took, resolved as the fit resolves it


def test_fit_needs_out_unless_it_estimates(tiny_job, capsys):
    assert main(["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.alexnet)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]


def test_fit_json_records_peak_memory_per_space(tiny_job):
    fit = json.loads((tiny_job.fit_convnet / "fit.json").read_text())
    t = fit["timings"]
    peaks = t["per_space_peak_rss_mib"]
    assert list(peaks) == fit["spaces"]
    # a running peak: once each space is fitted, never below the one before, none above the end's
    values = [t["filter_peak_rss_mib"]] + [peaks[s] for s in fit["spaces"]] + [t["peak_rss_mib"]]
    assert all(a <= b for a, b in zip(values, values[1:]))
    assert values[0] > 0 and t["filter_s"] >= 0


@pytest.mark.parametrize("n, p, V", [(300, 900, 50), (300, 900, 5000), (300, 120, 50), (300, 120, 5000)])
def test_the_cost_model_scores_cv_in_the_form_the_fit_takes(n, p, V):
    """The CV cost counts the product the scores run: factored or multiplied out, as alpha_components decides."""
    X = torch.as_tensor(np.random.default_rng(0).standard_normal((n, p)), dtype=torch.float32)
    splits = kfold_splits(n, 5)
    if p >= n:
        basis = dual_bases(zscore_kernel(X).kernel, splits[:1])[0]
    else:
        basis = primal_bases(zscore_features(X).features, splits[:1])[0]
    comp = alpha_components(basis, default_alphas(), V)
    K = comp.coef.shape[1]
    r, n_fold, m_fold = basis.project.shape[0], basis.project.shape[1], basis.expand.shape[0]
    cost = space_cost(n, 50, p, V, MACHINE, components=K)
    # the CV phase is the five folds' products of the form taken, at the machine's product rate
    factored = 2.0 * V * r * (n_fold + K * m_fold)
    multiplied = 2.0 * K * m_fold * r * n_fold + 2.0 * V * n_fold * K * m_fold
    expected = 5 * (factored if comp.right_t is not None else multiplied) / MACHINE.gemm_flops
    assert cost.seconds["cv_scores"] == pytest.approx(expected, rel=1e-9)


def test_estimate_follows_the_fits_cv_path():
    """At n >= 3,000 with few voxels per row the fit takes the identity path (no fold eigendecompositions):
    the estimate must too, and then predict less eigendecomposition time."""
    few, many = space_cost(4000, 100, 8000, 1000, MACHINE), space_cost(4000, 100, 8000, 3000, MACHINE)
    assert (few.cv_path, many.cv_path) == ("identity", "folds")
    assert few.seconds["eigendecompositions"] < many.seconds["eigendecompositions"] / 3
