"""The demo's ROI table at seeds the presets were not calibrated on.

The fMRI-like presets' settings (``synthetic_fmri.generator.FMRI_LIKE``) were chosen by fitting ``small`` at
seed 0 until its table matched Table 9.1's magnitudes and shape; ``p2v demo`` runs exactly that. This script runs
the demo's analysis (simulate, extract AlexNet / Gabor / categories, fit ConvNet and Baseline, report; not the
figures or tuning, which do not enter the table) at other seeds, changing nothing else, and prints per seed:

* every cell's ratio to the seed's (ours / Table 9.1's, bootstrap means),
* how many of the 36 cells lie within a factor 1.5,
* the shape: ConvNet minus Baseline % explained variance in bootstrap sds per ROI, the ROIs where the ConvNet is
  ahead (> :data:`encoding.report.seed_comparison.AHEAD_SD` sds), and whether the shape is the seed's own read the same
  way (ahead in V4 and LO, equal within :data:`encoding.report.seed_comparison.EQUAL_SD` elsewhere).

Each seed's ``report.json`` is kept under ``--out``/seed<k>/ (only the report: the study and features are
deleted after each seed), so an interrupted run resumes where it stopped. Nothing here is tuned: a held-out
seed that misses is reported as a miss.

Run: ``python bench/demo_seeds.py --seeds 1 2 3 4 5 --out bench_out/demo_seeds`` (about 12 CPU minutes a seed at
``small`` on the AMD EPYC).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encoding.report.published import SEED_ROIS, SEED_TABLE_9_1  # noqa: E402
from encoding.report.seed_comparison import AHEAD_SD, cell_ratios, seed_shape, table_shape  # noqa: E402


def run_seed(seed: int, out: Path, preset: str, p_snr_from: str) -> dict:
    """The demo's report at ``seed`` (``report.json``'s content), computed once and kept under ``out``."""
    from encoding.report.write import write_report
    from features.extract import extract_study
    from p2v.fit.pipeline import fit_study
    from p2v.simulate import simulate_preset

    done = out / f"seed{seed}" / "report.json"
    if done.is_file():
        return json.loads(done.read_text())
    work = out / f"seed{seed}_work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    with contextlib.redirect_stdout(io.StringIO()):
        simulate_preset(preset=preset, seed=seed, out=work / "study", weights="random")
        extract_study(study=work / "study", model="alexnet", out=work / "alexnet", weights="random", seed=seed)
        extract_study(study=work / "study", model="gabor", out=work / "gabor")
        extract_study(study=work / "study", model="categories", out=work / "categories")
        fit_study(study=work / "study", feature_stores=[work / "alexnet"], out=work / "fit_convnet", seed=seed,
                  p_snr_from=p_snr_from)
        fit_study(study=work / "study", feature_stores=[work / "gabor", work / "categories"],
                  out=work / "fit_baseline", seed=seed, p_snr_from=p_snr_from)
        write_report(fits=[work / "fit_convnet", work / "fit_baseline"], out=work / "report",
                     labels=["ConvNet", "Baseline"], seed=seed)
    done.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(work / "report" / "report.json", done)
    shutil.rmtree(work)
    return json.loads(done.read_text())


def seed_lines(seed: int, report: dict, factor: float) -> tuple[list[str], int]:
    """Markdown rows of one seed: each measure's ratios, then the shape; and the count within ``factor``."""
    lines, within = [], 0
    for row, ratio in zip(SEED_TABLE_9_1, cell_ratios(report)):
        within += int(np.sum((ratio <= factor) & (ratio >= 1 / factor)))
        cells = " | ".join("–" if not np.isfinite(x) else f"{x:.2f}" for x in ratio)
        lines.append(f"| {seed} | {row.measure}, {row.model} | {cells} |")
    shape = table_shape(report)
    lines.append(f"| {seed} | ConvNet − Baseline (sds) | " + " | ".join(f"{z:.1f}" for z in shape.z) + " |")
    return lines, within


def main(argv=None) -> int:
    from encoding.reliability.p_snr_sources import DEFAULT_P_SNR_FROM

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--p-snr-from", default=DEFAULT_P_SNR_FROM)
    parser.add_argument("--factor", type=float, default=1.5)
    parser.add_argument("--out", type=Path, default=Path("bench_out/demo_seeds"))
    args = parser.parse_args(argv)
    rows = ["| seed | cell (ours / Table 9.1) | " + " | ".join(SEED_ROIS) + " |", "|---|---|" + "---:|" * len(SEED_ROIS)]
    published = seed_shape()
    summary = [f"| seed | cells within {args.factor:g}x | ConvNet ahead (> {AHEAD_SD:g} sds) | shape as the seed's "
               f"(ahead in {', '.join(published.ahead)} only, equal elsewhere) |", "|---|---:|---|---|"]
    for seed in args.seeds:
        start = time.perf_counter()
        report = run_seed(seed, args.out, args.preset, args.p_snr_from)
        lines, within = seed_lines(seed, report, args.factor)
        rows += lines
        shape = table_shape(report)
        summary.append(f"| {seed} | {within} of {len(SEED_TABLE_9_1) * len(SEED_ROIS)} | "
                       f"{', '.join(shape.ahead) or 'none'} | "
                       f"{'yes' if (shape.ahead, shape.equal) == (published.ahead, published.equal) else 'no'} |")
        print(f"seed {seed}: {within} cells within {args.factor:g}x, ahead in {', '.join(shape.ahead) or 'none'} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
    print(f"\npreset {args.preset}, --p-snr-from {args.p_snr_from}; ratio = ours / Table 9.1 (bootstrap means)\n")
    print("\n".join(rows))
    print()
    print("\n".join(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
