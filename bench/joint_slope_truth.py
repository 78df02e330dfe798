"""The joint model's median test slope against the truth: how much of its distance from 1 is the test set's noise.

Issue 28 asks the joint model's median test slope (``p2v report``'s ``partition.md``) to lie in [0.85, 1.15] in
every ROI of ``small``. The slope is measured on noisy test responses, so it is noisy too. The generator knows each
test image's expected response (:attr:`synthetic_fmri.generator.Replicated.expected_test`), so for one joint model,
fitted as ``p2v fit --joint`` fits it (the README's six spaces, default settings), the script reports per ROI:

* ``measured``: the median over the ROI's fitted voxels of the slope of the repeat-averaged test responses on the
  joint prediction, ± the sd of the median over 1000 voxel resamples (the report's numbers; with ``--check-fit``
  the slopes are checked equal to that fit directory's ``joint_slope``);
* ``true``: the same median with the expected test responses in place of the measured ones: the model's own
  calibration, the test noise taken out (what an infinitely repeated test session would measure);
* ``fresh``: the median slope on ``--draws`` fresh test sessions of the same model (expected responses plus the
  generator's noise: the mean of ``repeats_test`` unit-variance presentations per image), its mean and sd and
  the share of sessions outside the window; and the share of sessions in which every ROI is inside it.

A ``measured`` outside the window with ``true`` inside and ``fresh`` often outside is the test set's noise, not the
model's. The study is regenerated from its seed (seeded random AlexNet weights, as ``p2v demo``) and must equal
the one on disk bit for bit. About 4 min per seed on 2 cores (AlexNet over the 1386 images, then the joint fit).

The joint fit's own ``--seed`` (``--fit-seed``, default 0 as ``p2v fit``'s) draws its 20 candidate weightings; it is
not the study's seed, and it moves a small ROI's median slope by about as much as the test noise does.

Run: ``p2v demo --preset small --seed S --out D`` once, then ``python bench/joint_slope_truth.py --demo D --seed S``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encoding.fit import as_float, load_fit  # noqa: E402
from encoding.stats import bootstrap_indices  # noqa: E402
from encoding.study import load_study  # noqa: E402
from p2v.fit.joint import fit_joint, slope  # noqa: E402
from p2v.fit.pipeline import check_fit_inputs, mean_responses, stationarity_filter  # noqa: E402
from p2v.simulate import design_study  # noqa: E402
from synthetic_fmri.generator import PRESETS  # noqa: E402

#: The README's joint command: ``p2v fit --spaces conv1,conv3,conv5,fc7,gabor,categories --joint``.
SPACES = ["conv1", "conv3", "conv5", "fc7", "gabor", "categories"]
STORES = ("features_alexnet", "features_gabor", "features_categories")
WINDOW = (0.85, 1.15)


def median_slopes(y: np.ndarray, prediction: np.ndarray, groups: list[np.ndarray]) -> np.ndarray:
    """(len(groups),) the median over each group's voxels of the slope of ``y`` on ``prediction``."""
    s = slope(y, prediction)
    return np.array([np.nanmedian(s[g]) for g in groups])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a `p2v demo --preset small` output folder")
    ap.add_argument("--seed", type=int, required=True, help="the demo's seed")
    ap.add_argument("--fit-seed", type=int, default=0,
                    help="the joint fit's --seed, which draws its candidate weightings (default 0, p2v fit's)")
    ap.add_argument("--draws", type=int, default=1000, help="fresh test sessions")
    ap.add_argument("--check-fit", type=Path, default=None,
                    help="a `p2v fit --joint` of the same study: its joint_slope must equal ours")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = ap.parse_args(argv)

    study = load_study(args.demo / "study")
    preset = study.metadata.get("preset")
    weights = study.metadata.get("voxel_sources", {}).get("weights", {})
    if preset not in PRESETS or weights.get("kind") != "random":
        sys.exit(f"{args.demo}: not a `p2v demo` study with seeded random weights (preset {preset!r})")
    design = PRESETS[preset]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="p2v-truth-") as work:
        truth = design_study(design, args.seed, Path(work), weights="random", device=args.device, name=study.name,
                             preset=preset)
    if not np.array_equal(truth.study.responses_test, np.asarray(study.responses_test)):
        sys.exit(f"{args.demo}/study is not the generator's {preset} study at seed {args.seed}")
    print(f"regenerated the {preset} study at seed {args.seed}: test responses equal to the saved ones bit for bit "
          f"({time.perf_counter() - t0:.0f} s)")

    # ``p2v fit --joint``'s steps and defaults (cv 5, 20 candidate weightings, the default alphas, scored by R²);
    # nothing is written: the out path, inside the removed temporary folder, only has to be absent
    inputs = check_fit_inputs(args.demo / "study", [args.demo / s for s in STORES], Path(work) / "fit", SPACES,
                              5, None, None, False, joint=True)
    fitted = stationarity_filter(inputs.study, 1e-3, say=lambda *a: None).fitted
    joint = fit_joint(inputs, *mean_responses(inputs.study, fitted), n_iter=20, partition="product", alphas=None,
                      cv=5, seed=args.fit_seed, device=args.device, voxel_batch=None, verbose=False,
                      say=lambda *a: None, scoring="r2")
    print(f"joint model over {', '.join(SPACES)}: {len(fitted)} fitted voxels, {joint.seconds:.0f} s")
    if args.check_fit is not None:
        theirs = as_float(load_fit(args.check_fit).voxels["joint_slope"])[fitted]
        np.testing.assert_allclose(joint.slope, theirs, rtol=0, atol=1e-5 * np.nanmax(np.abs(theirs)))
        print(f"joint_slope equal to {args.check_fit}/voxels.tsv's (max |diff| "
              f"{np.nanmax(np.abs(joint.slope - theirs)):.1e})")

    roi = np.asarray(study.roi).astype(str)[fitted]
    rois = [r for r in study.rois if (roi == r).any()]
    groups = [np.flatnonzero((roi == r) & np.isfinite(joint.slope)) for r in rois]
    measured = np.array([np.median(joint.slope[g]) for g in groups])
    measured_sd = np.array([np.median(joint.slope[g][bootstrap_indices(len(g), 1000, 0)], axis=1).std(ddof=1)
                            for g in groups])
    expected = truth.expected_test[:, fitted]
    true = median_slopes(expected, joint.prediction, groups)
    rng = np.random.default_rng([args.seed, 2])
    noise_sd = 1 / np.sqrt(design.repeats_test)
    fresh = np.stack([median_slopes(expected + noise_sd * rng.standard_normal(expected.shape), joint.prediction,
                                    groups) for _ in range(args.draws)])
    outside = (fresh < WINDOW[0]) | (fresh > WINDOW[1])

    lines = [
        f"Joint model, `{preset}` seed {args.seed}, fitted with --seed {args.fit_seed} ({len(fitted)} fitted voxels; "
        f"{args.draws} fresh test sessions of {design.n_test} images x {design.repeats_test}). Median slope of the "
        f"test responses on the joint prediction; window [{WINDOW[0]}, {WINDOW[1]}].",
        "",
        "| ROI | voxels | measured | true (noise-free) | measured - true | fresh: mean | fresh: sd | fresh: outside |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for i, name in enumerate(rois):
        flag = "**" if not WINDOW[0] <= measured[i] <= WINDOW[1] else ""
        lines.append(f"| {name} | {len(groups[i])} | {flag}{measured[i]:.2f} ± {measured_sd[i]:.2f}{flag} | "
                     f"{true[i]:.2f} | {measured[i] - true[i]:+.2f} | {fresh[:, i].mean():.2f} | "
                     f"{fresh[:, i].std(ddof=1):.2f} | {100 * outside[:, i].mean():.1f}% |")
    every = 100 * (~outside.any(1)).mean()
    lines += ["", f"True median slope inside the window in {int(((true >= WINDOW[0]) & (true <= WINDOW[1])).sum())} "
              f"of {len(rois)} ROIs; measured in {int(((measured >= WINDOW[0]) & (measured <= WINDOW[1])).sum())}. "
              f"On a fresh test session this same model has every ROI inside the window in {every:.1f}% of "
              f"sessions."]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
