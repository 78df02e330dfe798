"""Weight sets of a network side by side on one study: a feature store and a fit each, one ROI table.

The *Learning to See by Moving* question asked of cortex: does a network pretrained by egomotion explain
voxels as well as the same network with random weights, or with ImageNet's? Each :class:`WeightSet` is
extracted into its own store (``p2v extract --model caffenet --weights FILE``) and fitted on its own with
all its layers as candidate spaces (``p2v fit``), so every voxel gets each set's best layer; one ``p2v
report`` over the fits then has one row per weight set. The fits see the same stationary voxels (the
filter reads only the responses), so the report's bootstrap draws the same resamples for every row.
:func:`best_layer_table` adds where each set's best layers fall, per ROI.

No new contract: the stores, fits and report are the ordinary ones, and :func:`compare_weight_sets`
records the ``p2v`` command of every step (``comparison/comparison.json``), so the comparison can be
rerun by hand. ``bench/egomotion_encoding.py`` runs it from an egomotion weights file.
"""
from __future__ import annotations

import json
import re
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.fit import FitDirectory, load_fit
from encoding.report.roi_table import ROITable


@dataclass(frozen=True)
class WeightSet:
    """A network and its weights as ``p2v extract`` takes them; ``label`` names its row of the report."""

    label: str
    model: str = "caffenet"
    weights: str = "random"  # "random" (seeded), "imagenet" (torch hub cache) or a state_dict file
    seed: int = 0  # of the random init

    @property
    def slug(self) -> str:
        """The label as a directory name: ``features_<slug>``, ``fit_<slug>``."""
        return re.sub(r"[^a-z0-9]+", "_", self.label.lower()).strip("_") or "weights"

    def extract_argv(self, study: Path, out: Path, layers: Sequence[str] | None = None) -> list[str]:
        """The ``p2v extract`` arguments of this set."""
        argv = ["extract", "--study", str(study), "--model", self.model, "--weights", str(self.weights)]
        if self.weights == "random":
            argv += ["--seed", str(self.seed)]
        if layers:
            argv += ["--layers", ",".join(layers)]
        return argv + ["--out", str(out)]


@dataclass(frozen=True)
class AbsentWeightSet:
    """A weight set the comparison goes on without, and why."""

    label: str
    reason: str

    def line(self) -> str:
        return f"{self.label}: absent ({self.reason}); the comparison goes on without it"


def imagenet_weight_set(spec: str = "auto") -> WeightSet | AbsentWeightSet:
    """ImageNet weights where they are on this machine, else why not; nothing is downloaded.

    ``spec``: ``"auto"`` takes torchvision's ImageNet AlexNet when its file is in the torch hub cache
    (torchvision's variant, not CaffeNet: 64-192-384-256-256 filters and a 224 input, the same seven
    layer names); a path is a CaffeNet state_dict with ImageNet weights (e.g. converted from Caffe's
    ``bvlc_reference_caffenet``), refused if missing; ``"none"`` leaves ImageNet out.
    """
    from features.weights import imagenet_file

    if spec == "none":
        return AbsentWeightSet("ImageNet", "left out: --imagenet none")
    if spec != "auto":
        path = Path(spec)
        if not path.is_file():
            raise InputError("ImageNet CaffeNet weights file does not exist", path)
        return WeightSet("ImageNet", "caffenet", str(path))
    found = imagenet_file("alexnet")
    if found.cached:
        return WeightSet("ImageNet AlexNet", "alexnet", "imagenet")
    return AbsentWeightSet("ImageNet", f"no CaffeNet ImageNet file given (--imagenet FILE), and torchvision's "
                                       f"{found.name} is not in the torch hub cache ({found.path})")


# ---------------------------------------------------------------- where the best layers fall


@dataclass
class BestLayerTable:
    """Per ROI and fit, the % of the ROI's significant voxels whose best space is each space.

    ``share`` is (n_fits, n_spaces, n_rois) in %, ``mean_layer`` (n_fits, n_rois) the mean position of the
    best space among the fit's own spaces (1 = its first), both over the ROI's significant voxels and NaN
    where it has none; ``n_significant`` (n_fits, n_rois) counts them.
    """

    labels: list[str]
    spaces: list[str]
    rois: list[str]
    n_significant: np.ndarray
    share: np.ndarray
    mean_layer: np.ndarray

    def to_markdown(self) -> str:
        lines = ["| best layer | fit | " + " | ".join(self.rois) + " |", "|---|---|" + "---:|" * len(self.rois)]
        for s, space in enumerate(self.spaces):
            for f, label in enumerate(self.labels):
                lines.append(f"| {space} | {label} | " + " | ".join(_pct(v) for v in self.share[f, s]) + " |")
        for f, label in enumerate(self.labels):
            lines.append(f"| mean layer (1 = {self.spaces[0]}) | {label} | "
                         + " | ".join("–" if not np.isfinite(v) else f"{v:.1f}" for v in self.mean_layer[f]) + " |")
        for f, label in enumerate(self.labels):
            lines.append(f"| significant voxels | {label} | " + " | ".join(str(n) for n in self.n_significant[f]) + " |")
        caption = ("% of each ROI's significantly predicted voxels (p < the fit's threshold, stationary) whose best "
                   "layer (highest cross-validated r among the fit's candidate spaces) is the row's; columns of a "
                   "fit sum to 100. Mean layer: the best layer's position, over the same voxels.")
        return "\n".join(lines) + "\n\n" + caption + "\n"

    def to_csv(self) -> str:
        rows = [",".join(["label", "measure"] + list(self.rois))]
        for f, label in enumerate(self.labels):
            for s, space in enumerate(self.spaces):
                rows.append(",".join([label, f"pct_best_{space}"] + [_num(v) for v in self.share[f, s]]))
            rows.append(",".join([label, "mean_layer"] + [_num(v) for v in self.mean_layer[f]]))
            rows.append(",".join([label, "n_significant"] + [str(n) for n in self.n_significant[f]]))
        return "\n".join(rows) + "\n"


def _pct(value: float) -> str:
    return "–" if not np.isfinite(value) else f"{value:.0f}"


def _num(value: float) -> str:
    return "" if not np.isfinite(value) else repr(float(value))


def best_layer_table(fits: Sequence[FitDirectory], labels: Sequence[str], rois: Sequence[str]) -> BestLayerTable:
    """The :class:`BestLayerTable` of fits already read (:func:`encoding.fit.load_fit`)."""
    spaces = list(dict.fromkeys(s for fit in fits for s in fit.spaces))
    shape = (len(fits), len(rois))
    n_significant = np.zeros(shape, dtype=int)
    share = np.full((len(fits), len(spaces), len(rois)), np.nan)
    mean_layer = np.full(shape, np.nan)
    for f, fit in enumerate(fits):
        best, roi, significant = fit.best_space, fit.roi.astype(str), fit.significant
        position = {s: i + 1 for i, s in enumerate(fit.spaces)}
        for r, name in enumerate(rois):
            chosen = best[significant & (roi == name)]
            n_significant[f, r] = len(chosen)
            if len(chosen):
                share[f, :, r] = [100.0 * np.mean(chosen == s) for s in spaces]
                mean_layer[f, r] = float(np.mean([position[s] for s in chosen]))
    return BestLayerTable(list(labels), spaces, list(rois), n_significant, share, mean_layer)


# ---------------------------------------------------------------- the comparison


@dataclass
class WeightSetRun:
    """What one weight set made: its store and fit, what the store says of its weights, the commands, the times."""

    weight_set: WeightSet
    features: Path
    fit: Path
    weights: str  # the store's weights, in words (features.store.describe_weights)
    notes: list[str]  # the store's notes: random weights, a sidecar's trained and untrained layers
    commands: list[list[str]]  # p2v arguments of the extract and fit steps
    seconds: dict[str, float]


@dataclass
class Comparison:
    """Every weight set's run, those left out, and the one report over their fits."""

    study: Path
    runs: list[WeightSetRun]
    absent: list[AbsentWeightSet]
    report: Path
    table: ROITable
    best_layers: BestLayerTable
    report_command: list[str]
    seconds: dict[str, float]  # "report", "total", and the steps before the comparison (e.g. "simulate")
    n_voxels: int
    n_fitted: int
    machine: dict = field(default_factory=dict)
    prior_commands: list[list[str]] = field(default_factory=list)  # e.g. the p2v simulate that made the study

    def commands(self) -> list[str]:
        """Every step as a ``p2v`` command line, in order."""
        argvs = [*self.prior_commands, *[argv for run in self.runs for argv in run.commands], self.report_command]
        return ["p2v " + shlex.join(argv) for argv in argvs]

    def to_markdown(self) -> str:
        lines = [
            "# Weight sets of one network on one study",
            "",
            f"Study `{self.study}`: {self.n_voxels} voxels, {self.n_fitted} pass the stationarity filter and are fitted "
            f"by every weight set (the same voxels, the same bootstrap resamples). Each weight set is its own feature "
            f"store and its own fit, all its layers candidate spaces (best layer per voxel by cross-validated r).",
            "",
            "| weight set | network | weights | what the store says of them |",
            "|---|---|---|---|",
        ]
        for run in self.runs:
            notes = "; ".join(run.notes) or "–"
            lines.append(f"| {run.weight_set.label} | {run.weight_set.model} | {run.weights} | {notes} |")
        lines.append("")
        lines += [absent.line() + "." for absent in self.absent] + ([""] if self.absent else [])
        lines += ["## ROI table (`p2v report`: report/table.md)", "", self.table.to_markdown(),
                  "## Best layer per voxel (best_layer.md)", "", self.best_layers.to_markdown(),
                  "## Commands", "", "```", *self.commands(), "```", "", "## Run time", ""]
        for run in self.runs:
            lines.append(f"- {run.weight_set.label}: " + ", ".join(f"{k} {v:.1f} s" for k, v in run.seconds.items()))
        before = "".join(f"{k} {v:.1f} s, " for k, v in self.seconds.items() if k not in ("report", "total"))
        lines += [f"- {before}report {self.seconds['report']:.1f} s; all {self.seconds['total']:.1f} s"]
        if self.machine:
            lines.append("- machine: " + ", ".join(f"{k} {v}" for k, v in self.machine.items()))
        return "\n".join(lines) + "\n"

    def to_json(self) -> dict:
        return {
            "study": str(self.study),
            "n_voxels": self.n_voxels,
            "n_fitted": self.n_fitted,
            "weight_sets": [
                {"label": r.weight_set.label, "model": r.weight_set.model, "weights": str(r.weight_set.weights),
                 "seed": r.weight_set.seed, "features": str(r.features), "fit": str(r.fit),
                 "weights_described": r.weights, "notes": r.notes, "seconds": r.seconds}
                for r in self.runs
            ],
            "absent": [{"label": a.label, "reason": a.reason} for a in self.absent],
            "report": str(self.report),
            "commands": self.commands(),
            "seconds": self.seconds,
            "machine": self.machine,
        }


def check_weight_sets(weight_sets: Sequence[WeightSet], layers: Sequence[str] | None) -> None:
    """Refuse what would fail late: no sets, clashing labels, weights files that do not load (one line each)."""
    from features.convnet import load_convnet

    if not weight_sets:
        raise InputError("no weight sets to compare")
    slugs = [w.slug for w in weight_sets]
    if len(set(slugs)) != len(slugs):
        raise InputError(f"weight set labels must differ as directory names, got {', '.join(w.label for w in weight_sets)}")
    for w in weight_sets:
        if w.weights not in ("random", "imagenet"):
            load_convnet(w.model, weights=w.weights, layers=list(layers) if layers else None)  # InputError if it does not fit


def compare_weight_sets(
    study: str | Path,
    weight_sets: Sequence[WeightSet],
    out: str | Path,
    *,
    layers: Sequence[str] | None = None,
    absent: Sequence[AbsentWeightSet] = (),
    n_bootstrap: int = 1000,
    seed: int = 0,
    device: str = "cpu",
    force: bool = False,
    machine: dict | None = None,
    prior_steps: Sequence[tuple[list[str], float]] = (),
    say: Callable[[str], None] = print,
) -> Comparison:
    """Extract and fit each weight set on ``study``, then one report; write them under ``out``.

    ``out`` receives ``features_<slug>/`` and ``fit_<slug>/`` per set (ordinary stores and fits), ``report/``
    (``p2v report`` over the fits, labels the sets' labels) and ``comparison/``: ``comparison.md`` (the sets,
    what their stores say of their weights, the ROI table, the best-layer table, the commands, the times),
    ``comparison.json``, ``best_layer.md`` and ``best_layer.csv``. ``layers`` restricts every set's layers
    (default: the network's seven). ``absent`` sets are named in the output, one line each. An existing
    store of the same features is reused; an existing fit, report or comparison is refused unless ``force``.
    ``machine`` (what ran it) and ``prior_steps`` (``p2v`` arguments and seconds of steps that made the
    study) are recorded as given.
    """
    from encoding.report.write import write_report
    from encoding.study import load_study
    from features.extract import extract_study
    from features.store import describe_weights, open_store
    from p2v.fit.pipeline import fit_study

    study, out = Path(study), Path(out)
    check_weight_sets(weight_sets, layers)
    planned = [out / f"fit_{w.slug}" for w in weight_sets] + [out / "report", out / "comparison"]
    existing = [p for p in planned if p.exists()]
    if existing and not force:
        raise InputError("already exists; pass --force to overwrite", existing[0])
    for a in absent:
        say(a.line())
    t0 = time.perf_counter()
    runs = []
    for w in weight_sets:
        features, fit = out / f"features_{w.slug}", out / f"fit_{w.slug}"
        extract_argv = w.extract_argv(study, features, layers)
        fit_argv = ["fit", "--study", str(study), "--features", str(features), "--seed", str(seed), "--out", str(fit)]
        seconds = {}
        say(f"\n== {w.label}: p2v {shlex.join(extract_argv)}")
        start = time.perf_counter()
        extract_study(study=study, model=w.model, out=features, weights=w.weights, seed=w.seed,
                      layers=list(layers) if layers else None, device=device, force=force)
        seconds["extract"] = time.perf_counter() - start
        say(f"\n== {w.label}: p2v {shlex.join(fit_argv)}")
        start = time.perf_counter()
        fit_study(study=study, feature_stores=[features], out=fit, seed=seed, device=device, force=force)
        seconds["fit"] = time.perf_counter() - start
        manifest = open_store(features).manifest
        runs.append(WeightSetRun(w, features, fit, describe_weights(manifest.get("weights")),
                                 list(manifest.get("notes", [])), [extract_argv, fit_argv], seconds))
    labels = [w.label for w in weight_sets]
    report = out / "report"
    report_argv = ["report", *[a for r in runs for a in ("--fit", str(r.fit))], "--labels", ",".join(labels),
                   "--n-bootstrap", str(n_bootstrap), "--seed", str(seed), "--out", str(report)]
    fits = [load_fit(r.fit) for r in runs]
    fitted = {int(fit.stationary.sum()) for fit in fits}
    if len(fitted) != 1:  # the filter reads only the responses: a difference means other settings or studies
        raise InputError(f"the fits passed different numbers of voxels ({sorted(fitted)}); they are not comparable")
    say(f"\n== p2v {shlex.join(report_argv)}")
    start = time.perf_counter()
    table = write_report(fits=[r.fit for r in runs], out=report, labels=labels, n_bootstrap=n_bootstrap, seed=seed,
                         force=force)
    report_seconds = time.perf_counter() - start
    best = best_layer_table(fits, labels, table.rois)
    comparison = Comparison(
        study=study, runs=runs, absent=list(absent), report=report, table=table, best_layers=best,
        report_command=report_argv,
        seconds={**{argv[0]: seconds for argv, seconds in prior_steps}, "report": report_seconds,
                 "total": time.perf_counter() - t0 + sum(seconds for _, seconds in prior_steps)},
        n_voxels=load_study(study).n_voxels, n_fitted=fitted.pop(), machine=dict(machine or {}),
        prior_commands=[list(argv) for argv, _ in prior_steps],
    )
    with atomic_directory(out / "comparison", force=force) as tmp:
        (tmp / "best_layer.md").write_text(best.to_markdown())
        (tmp / "best_layer.csv").write_text(best.to_csv())
        (tmp / "comparison.md").write_text(comparison.to_markdown())
        (tmp / "comparison.json").write_text(json.dumps(comparison.to_json(), indent=2) + "\n")
    say(f"\nwrote {out / 'comparison'}: comparison.md, comparison.json, best_layer.md, best_layer.csv")
    return comparison
