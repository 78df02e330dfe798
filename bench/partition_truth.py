"""The partition against the truth on the mixture study: the numbers behind docs/joint_model.md's "The set
partition on independent spaces" and "Mixture recovery at fMRI-like SNR", and the tests that assert them
(tests/test_partition_truth.py: same study, same estimator, same derivations, imported from there).

    python bench/partition_truth.py --seeds 1,2,3,4,5 --out docs/joint_model/partition_truth.md

Per seed: the set partition's mean shared variance of two independent spaces (OLS sub-models against the
finite-sample derivation, ridge sub-models chosen by R^2 and by r), and the product partition's share recovery at
the ``small`` preset's SNR (the error's mean against the truth and against the derived bias, the mean |error|
against the derived tolerance, and the errors' sd in units of the derived sd).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "bench")]

from common import cpu_model  # noqa: E402  (bench/common.py)
from encoding.model.partition import r2  # noqa: E402
from encoding.ridge import RidgeCV  # noqa: E402
from mixture_study import N_TRAIN, mixture_study  # noqa: E402  (tests/mixture_study.py)
from test_partition_truth import expected_ols_shared, recovered_shares  # noqa: E402


def shared_variance(seed: int) -> dict:
    m = mixture_study(seed)
    study, A, B = m.study, m.spaces["gabor"], m.spaces["conv1"]
    Y_train, Y_test = study.responses_train.mean(0), study.responses_test.mean(0)

    def shared(**kw):
        def held_out(X):
            return r2(Y_test, RidgeCV(**kw).fit(X[:N_TRAIN], Y_train).predict(X[N_TRAIN:]))
        return held_out(A) + held_out(B) - held_out(np.hstack([A, B]))

    derived = expected_ols_shared(study, A.shape[1], B.shape[1])
    ols = shared(alphas=[1e-6], cv=2)
    out = {"derived": derived.mean(), "ols": ols.mean(), "ols_se": (ols - derived).std(ddof=1) / np.sqrt(ols.size)}
    for name, scoring in (("ridge_r2", "r2"), ("ridge_r", "r")):
        values = shared(alpha_per_voxel=True, scoring=scoring)
        out[name], out[name + "_se"] = values.mean(), values.std(ddof=1) / np.sqrt(values.size)
    return out


def recovery(seed: int) -> dict:
    r = recovered_shares(seed)
    err, centred = r.share - r.w, r.share - r.expected
    return {"kept": r.share.size, "of": r.n_voxels, "mean_abs": np.abs(err).mean(), "bias": err.mean(),
            "derived_bias": (r.expected - r.w).mean(), "bias_bound": r.bias_bound, "spread": np.abs(centred).mean(),
            "tolerance": r.tolerance, "z_sd": (centred / r.sd).std(ddof=1), "guess": np.abs(0.5 - r.w).mean(),
            "corr": np.corrcoef(r.share, r.w)[0, 1]}


def cpu_line() -> str:
    """``cpu_model()`` with the CPU family and model number, which tell the generations of one brand apart."""
    facts = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            facts.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    family = f" (family {facts['cpu family']}, model {facts['model']})" if "cpu family" in facts else ""
    return cpu_model() + family


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1,2,3,4,5")
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown here too")
    a = parser.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    start = time.perf_counter()
    sets = {s: shared_variance(s) for s in seeds}
    recovered = {s: recovery(s) for s in seeds}
    lines = [f"Made by `python bench/partition_truth.py --seeds {a.seeds}` on {cpu_line()}, "
             f"{time.perf_counter() - start:.0f} s wall.", "",
             "Set partition, two independent spaces (high SNR): mean shared variance over the voxels", "",
             "| seed | OLS measured | OLS derived | s.e. of OLS − derived | ridge by R² (s.e.) | ridge by r (s.e.) |",
             "|---|---:|---:|---:|---:|---:|"]
    for s, v in sets.items():
        lines.append(f"| {s} | {v['ols']:.3f} | {v['derived']:.3f} | {v['ols_se']:.3f} | {v['ridge_r2']:.3f} "
                     f"({v['ridge_r2_se']:.3f}) | {v['ridge_r']:.3f} ({v['ridge_r_se']:.3f}) |")
    lines += ["", "Product partition, share recovery at the `small` preset's SNR (voxels with joint R² > 0.05):", "",
              "| seed | voxels | mean \\|error\\| | bias | derived bias | \\|bias − derived\\| bound | "
              "mean \\|error − derived\\| | tolerance | errors / derived sd (sd) | constant guess | corr |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s, v in recovered.items():
        lines.append(f"| {s} | {v['kept']} / {v['of']} | {v['mean_abs']:.3f} | {v['bias']:+.3f} | "
                     f"{v['derived_bias']:+.3f} | {v['bias_bound']:.3f} | {v['spread']:.3f} | {v['tolerance']:.3f} | "
                     f"{v['z_sd']:.2f} | {v['guess']:.3f} | {v['corr']:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
