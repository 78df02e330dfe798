"""How well can a voxel's layer be recovered? A power sweep at the seed's design (issue 16, item 4).

Studies are generated from seeded random AlexNet layers (``synthetic_fmri``,
the seed's 126 test images x 12 presentations, training images x 2; 10%
pure-noise and 10% non-stationary voxels), filtered with ``p2v fit``'s default
p_SNR (the training presentations, p < 0.001), fitted with ridge per layer
(alpha by 5-fold CV, one per layer, as ``p2v fit``), each voxel given its best
layer by CV r, and scored against what drives it most: on the signal voxels
whose ``truth.tsv`` ``dominant`` source is a network layer (a V1-V3 voxel drawn
from a layer but taking most of its signal from the ROI's Gabor baseline is
Gabor-dominant, and not counted):

- ``kept``: share passing the filter;
- ``exact``, ``within1``: share (kept or not: a dropped voxel gets no layer)
  whose assigned layer is the true one, or within one of it;
- ``spearman``: Spearman correlation of true and assigned layer over the kept
  ones.

First the point the README quotes: the ``paper`` preset's fMRI-like cortex
(the SNR per ROI, baseline mixtures and unexplained tuning that give Table
9.1's magnitudes; ``p2v demo`` shows them at ``small``), 1260 training images.
Then the sweep on a plain cortex: one single-trial SNR for every voxel, every
voxel driven by one layer with all of its signal explainable, at each SNR and
number of training images (the first ``n`` of the 1260: one study per SNR and
seed serves every ``n``).

Mean and sd over seeds are printed and drawn in ``docs/figures/power.png``.
The voxels are fitted with the activations that drove them (random weights,
seed 0), as in ``p2v demo``. To keep it cheap, the voxels of every study that
shares a training set are fitted together, one ridge per layer, and each
study's alpha is then chosen from its own voxels' CV scores with the
estimator's own rule (:func:`encoding.ridge.scores.select_alphas`): the
per-voxel CV scores are the same as in separate fits.

Run: ``python bench/power.py`` (default: SNR 0.15, 0.3, 0.6, 1.2 x 315, 630
and 1260 training images x 2 seeds, 40 voxels per ROI; about 12 minutes on 2
cores, a third of it AlexNet on the 1386 images).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from p2v.simulate import network_sources  # noqa: E402
from encoding.reliability.p_snr_sources import DEFAULT_P_SNR_FROM, p_snr_from  # noqa: E402
from encoding.ridge import RidgeCV  # noqa: E402
from encoding.ridge.scores import select_alphas  # noqa: E402
from encoding.study import Categories  # noqa: E402
from features.gabor import GaborPyramid  # noqa: E402
from features.stimuli import study_stimuli  # noqa: E402
from synthetic_fmri.generator import PRESETS, SourceSpace, simulate_study  # noqa: E402

MEASURES = ("kept", "exact", "within1", "spearman")
TITLES = ("signal voxels kept", "true layer exactly", "true layer within one", "Spearman(true, assigned layer)")


@dataclasses.dataclass(frozen=True)
class Point:
    """One study, filtered at one number of training images; ``snr`` None: the fMRI-like cortex."""

    snr: float | None
    n_train: int
    seed: int


@dataclasses.dataclass
class Filtered:
    """A point's study after the stationarity filter: what the fit and the score need."""

    kept: np.ndarray  # (V,) bool
    y_train: np.ndarray  # (n_train, kept) repeat means
    truth_dominant: np.ndarray  # truth.tsv's dominant source
    kind: np.ndarray


def score(f: Filtered, assigned: np.ndarray, layers: list[str]) -> dict[str, float]:
    """The four measures over the layer-dominated signal voxels; ``assigned`` (V,) '' where not fitted."""
    index = {s: i for i, s in enumerate(layers)}
    signal = (f.kind == "signal") & np.isin(f.truth_dominant, layers)
    true = np.array([index[s] for s in f.truth_dominant[signal]])
    got = np.array([index.get(s, -99) for s in assigned[signal]])  # -99: dropped, never within one
    k = f.kept[signal]
    rho = scipy.stats.spearmanr(true[k], got[k]).statistic if k.sum() > 2 else np.nan
    return {"kept": float(k.mean()), "exact": float(np.mean(got == true)),
            "within1": float(np.mean(np.abs(got - true) <= 1)), "spearman": float(rho)}


def design_for(snr: float | None, voxels_per_roi: int):
    """The paper preset (fMRI-like) or a plain cortex at one SNR, all voxels network-driven and explainable."""
    if snr is None:
        return dataclasses.replace(PRESETS["paper"], voxels_per_roi=voxels_per_roi)
    return dataclasses.replace(PRESETS["paper"], voxels_per_roi=voxels_per_roi, snr_range=(snr, snr),
                               gabor_share={}, category_share={}, snr_by_roi={}, baseline_mix={}, feature_share={})


def assign_layers(features: dict, filtered: dict[Point, Filtered], n_train: int, layers: list[str]) -> dict:
    """Best layer per kept voxel of every point with ``n_train``: one ridge per layer over all their voxels."""
    points = [p for p in filtered if p.n_train == n_train]
    Y = np.concatenate([filtered[p].y_train for p in points], axis=1)
    bounds = np.cumsum([0] + [filtered[p].y_train.shape[1] for p in points])
    cv = {p: [] for p in points}
    for layer in layers:
        ridge = RidgeCV().fit(features[layer][:n_train], Y)
        for p, a, b in zip(points, bounds[:-1], bounds[1:]):
            cv[p].append(select_alphas(ridge.cv_scores_all_[:, a:b], ridge.alphas_, per_voxel=False).cv_scores)
    assigned = {}
    for p in points:
        scores = np.nan_to_num(np.stack(cv[p]), nan=-np.inf)
        out = np.full(len(filtered[p].kept), "", dtype=object)
        out[filtered[p].kept] = np.asarray(layers, dtype=object)[scores.argmax(0)]  # ties: the lower layer
        assigned[p] = out
    return assigned


def summary(rows: list[dict]) -> list[str]:
    cells = []
    for key in MEASURES:
        v = np.array([r[key] for r in rows])
        cells.append(f"{v.mean():.3f}±{v.std(ddof=1) if len(v) > 1 else 0:.3f}")
    return cells


def plot(results: dict, snrs, n_trains, fmri: list[dict], out: Path) -> None:
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    fig = Figure(figsize=(13, 3.6), constrained_layout=True)
    axes = fig.subplots(1, 4)
    for ax, key, title in zip(axes, MEASURES, TITLES):
        for n in n_trains:
            values = np.array([[r[key] for r in results[(s, n)]] for s in snrs])
            ax.errorbar(snrs, values.mean(1), yerr=values.std(1, ddof=1) if values.shape[1] > 1 else None,
                        marker="o", capsize=3, label=f"plain cortex, {n} training images x 2")
        v = np.array([r[key] for r in fmri])
        ax.axhline(v.mean(), color="k", ls="--", lw=1, label="Table 9.1-like cortex (paper preset), 1260 x 2")
        ax.set_xscale("log")
        ax.set_xticks(snrs, [f"{s:g}" for s in snrs])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("single-trial SNR (signal sd / noise sd)")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Recovering a voxel's layer at the seed's design (126 test images x 12); layer-dominated signal "
                 "voxels, mean ± sd over seeds", fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--snr", type=lambda t: [float(v) for v in t.split(",")], default=[0.15, 0.3, 0.6, 1.2])
    parser.add_argument("--n-train", type=lambda t: [int(v) for v in t.split(",")], default=[315, 630, 1260])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--voxels-per-roi", type=int, default=40)
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/power.png"))
    args = parser.parse_args(argv)
    start = time.perf_counter()
    design = PRESETS["paper"]
    if max(args.n_train) > design.n_train:
        parser.error(f"--n-train at most {design.n_train} (the seed's training set)")
    train, test = study_stimuli(design.n_train, design.n_test, size=design.image_size, seed=0)
    categories = Categories(names=list(train.names), train=train.labels, test=test.labels)
    fmri_n = design.n_train
    with tempfile.TemporaryDirectory(prefix="p2v-power-") as work:
        images = np.concatenate([train.images, test.images])
        sources, _ = network_sources(images, Path(work))
        layers = list(sources)
        gabor = GaborPyramid.from_preset("small", image_size=design.image_size)
        g = np.concatenate([gabor(images[i:i + 64]).cpu().numpy() for i in range(0, len(images), 64)])
        sources["gabor"] = SourceSpace(g, (g.shape[1],))  # drives the fMRI-like cortex's V1-V3 baselines
        features = {layer: np.asarray(sources[layer].features) for layer in layers}
        print(f"sources ready in {time.perf_counter() - start:.0f} s", flush=True)

        filtered: dict[Point, Filtered] = {}
        for snr in [None, *args.snr]:
            for seed in range(args.seeds):
                study = simulate_study(sources, train.images, test.images, design_for(snr, args.voxels_per_roi),
                                       seed=seed, layers=layers, categories=categories if snr is None else None)
                for n in ([fmri_n] if snr is None else args.n_train):
                    r_train = study.responses_train[:, :n]
                    kept = p_snr_from(r_train, study.responses_test, DEFAULT_P_SNR_FROM) < 1e-3
                    filtered[Point(snr, n, seed)] = Filtered(
                        kept, r_train[:, :, kept].mean(0), np.asarray(study.truth["dominant"]),
                        np.asarray(study.truth["kind"]))
        print(f"{len(filtered)} filtered points in {time.perf_counter() - start:.0f} s", flush=True)

        scores = {}
        for n in sorted({p.n_train for p in filtered}):
            assigned = assign_layers(features, filtered, n, layers)
            scores.update({p: score(filtered[p], a, layers) for p, a in assigned.items()})
            print(f"  fitted {n} training images in {time.perf_counter() - start:.0f} s", flush=True)

    fmri = [scores[Point(None, fmri_n, s)] for s in range(args.seeds)]
    print(f"\nTable 9.1-like cortex (paper preset's model, {fmri_n} x 2 / 126 x 12), layer-dominated signal voxels, "
          f"{args.seeds} seeds x {args.voxels_per_roi} voxels per ROI:")
    print(f"{'kept':>13} {'exact':>13} {'within1':>13} {'spearman':>13}")
    print(" ".join(f"{c:>13}" for c in summary(fmri)))
    print("\nSweep: one SNR, every voxel network-driven and fully explainable:")
    print(f"{'snr':>5} {'n_train':>7} " + " ".join(f"{k:>13}" for k in MEASURES))
    results = {}
    for snr in args.snr:
        for n in args.n_train:
            results[(snr, n)] = [scores[Point(snr, n, s)] for s in range(args.seeds)]
            print(f"{snr:5.2f} {n:7d} " + " ".join(f"{c:>13}" for c in summary(results[(snr, n)])))
    plot(results, args.snr, args.n_train, fmri, args.figure)
    print(f"\nwrote {args.figure} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
