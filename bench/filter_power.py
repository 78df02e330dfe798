"""The stationarity filter's power and specificity on generated studies (issue 16's "Must show").

Two studies from ``synthetic_fmri`` (seeded random AlexNet voxels, Gabor and
category voxels, 10% pure-noise and 10% non-stationary voxels spread over the
nine ROIs):

* ``small-design``: 480 training images x 2, 60 test images x 10, single-trial
  SNR log-uniform in 0.25-1.2;
* ``seed-design``: the seed's 1260 x 2 and 126 x 12, SNR 0.1-0.6.

For each p_SNR source (``all``, ``train``, ``test``) it prints the share of
signal voxels kept and of pure-noise and non-stationary voxels dropped at
p_SNR < 0.001, with PASS/FAIL against the issue's targets: on the first study
the default (``all``) keeps >= 95% of signal voxels and drops >= 99% of noise
and non-stationary voxels; on the second it keeps at least as many signal
voxels as ``test``. With ``--fit`` it then runs ``p2v fit`` (ConvNet) on the
first study with the default filter and counts noise voxels called significant
(target 0).

Run: ``python bench/filter_power.py [--fit] [--out bench_out/filter_power]``
(some 5 minutes on 2 cores with ``--fit``; the studies are kept for reruns).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encoding.reliability import p_snr_sources  # noqa: E402
from encoding.study import load_study  # noqa: E402
from encoding.base.tsv import read_tsv  # noqa: E402
from synthetic_fmri.generator import Design  # noqa: E402
from p2v.simulate import simulate_design  # noqa: E402

STUDIES = {
    "small-design": Design(n_train=480, n_test=60, repeats_train=2, repeats_test=10, voxels_per_roi=150,
                           snr_range=(0.25, 1.2)),
    "seed-design": Design(voxels_per_roi=150, snr_range=(0.1, 0.6)),
}


def keep_rates(study_dir: Path, alpha: float) -> dict[str, dict[str, float]]:
    study = load_study(study_dir)
    kind = np.asarray(study.truth["kind"])
    rates = {}
    for source in p_snr_sources.P_SNR_SOURCES:
        kept = p_snr_sources.p_snr_from(study.responses_train, study.responses_test, source) < alpha
        rates[source] = {k: float(kept[kind == k].mean()) for k in ("signal", "noise", "nonstationary")}
        rates[source]["n"] = {k: int((kind == k).sum()) for k in ("signal", "noise", "nonstationary")}
    return rates


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_out/filter_power"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--alpha", type=float, default=1e-3)
    parser.add_argument("--fit", action="store_true", help="also fit the first study and count significant noise voxels")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    ok = []
    for name, design in STUDIES.items():
        study_dir = args.out / name
        if not study_dir.exists():
            simulate_design(design, seed=args.seed, out=study_dir, name=f"filter-power-{name}")
        rates = keep_rates(study_dir, args.alpha)
        n = rates["all"]["n"]
        print(f"{name}: {design.n_train} x {design.repeats_train} train, {design.n_test} x {design.repeats_test} "
              f"test, SNR {design.snr_range[0]}-{design.snr_range[1]}; {n['signal']} signal, {n['noise']} noise, "
              f"{n['nonstationary']} non-stationary voxels")
        for source, r in rates.items():
            print(f"  p_SNR from {source:<5}  signal kept {r['signal']:.4f}  noise dropped {1 - r['noise']:.4f}  "
                  f"non-stationary dropped {1 - r['nonstationary']:.4f}")
        a = rates["all"]
        if name == "small-design":
            checks = [("signal kept >= 0.95", a["signal"] >= 0.95), ("noise dropped >= 0.99", a["noise"] <= 0.01),
                      ("non-stationary dropped >= 0.99", a["nonstationary"] <= 0.01)]
        else:
            checks = [("all keeps >= test", a["signal"] >= rates["test"]["signal"])]
        for label, passed in checks:
            print(f"  {'PASS' if passed else 'FAIL'}  {name} (all): {label}")
            ok.append(passed)
    if args.fit:
        from p2v.fit.pipeline import fit_study
        from features.extract import extract_study

        study_dir = args.out / "small-design"
        store, fit = args.out / "small-design_alexnet", args.out / "small-design_fit"
        if not store.exists():
            extract_study(study=study_dir, model="alexnet", out=store, seed=args.seed)
        if not fit.exists():
            fit_study(study_dir, [store], fit, verbose=False)
        table, truth = read_tsv(fit / "voxels.tsv"), read_tsv(study_dir / "truth.tsv")
        significant = np.array([str(v).lower() == "true" for v in table["significant"]])
        n_false = int(significant[truth["kind"] != "signal"].sum())
        print(f"  {'PASS' if n_false == 0 else 'FAIL'}  small-design fit (default filter): {n_false} noise or "
              f"non-stationary voxels significant at p < 0.001 (target 0); "
              f"{int(significant[truth['kind'] == 'signal'].sum())} signal voxels significant")
        ok.append(n_false == 0)
    print(f"filter_power: {sum(ok)}/{len(ok)} PASS in {time.perf_counter() - start:.1f} s")
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())
