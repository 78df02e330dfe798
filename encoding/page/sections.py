"""The sections of the analysis page (:mod:`encoding.page.analysis_page`), in the protocol's order, each a pure function
from what was read (fits, studies, report, figures, tuning) to HTML.
"""
from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from encoding.fit import FitDirectory, as_float

from .html import definition_list, downscaled_png, esc, figure, img, json_script, markdown_table, table

SEED_PRESETS = ("paper", "small")  # the presets whose design is the seed's, so its Table 9.1 is comparable


@dataclass
class PageInputs:
    """Everything the page shows, read once."""

    fits: list[FitDirectory]
    labels: list[str]
    studies: list  # encoding.study.Study per fit
    data: list  # encoding.viz.flatmap_data.FlatmapData per fit
    table_md: str
    partition_md: str
    bars_png: bytes
    report: dict  # report.json's content (or the same, computed)
    report_dir: Path | None
    figures: list[Path] = field(default_factory=list)
    tuning: list[Path] = field(default_factory=list)
    page_command: str = ""


# ---------------------------------------------------------------- 1. the study


def study_section(p: PageInputs) -> str:
    parts = []
    seen = set()
    for study in p.studies:
        if str(study.path) in seen:
            continue
        seen.add(str(study.path))
        preset = study.metadata.get("preset")
        kind = (f"synthetic (preset {preset}, seed {study.metadata.get('seed')})" if study.metadata.get("synthetic")
                else "imported")
        rows = [(split, getattr(study, f"responses_{split}").shape[1], getattr(study, f"responses_{split}").shape[0],
                 int(np.prod(getattr(study, f"responses_{split}").shape[:2]))) for split in ("train", "test")]
        parts.append(f"<h3>{esc(study.name)}</h3>" + definition_list([
            ("directory", f"<code>{esc(study.path)}</code>"), ("subject", esc(study.subject or "–")),
            ("kind", esc(kind)), ("voxels", esc(study.n_voxels)),
            ("image size", esc("×".join(map(str, study.stimuli_train.shape[1:3])) + " px")),
        ]) + table(["split", "images", "repeats", "presentations"], rows, numeric=[False, True, True, True], id="design",
                   caption="Design: images × repeats of each split."))
    fit_heads = [f"{label}: kept" for label in p.labels] + [f"{label}: dropped" for label in p.labels]
    rows = []
    for roi in p.data[0].rois:
        counts = [int((fit.roi == roi).sum()) for fit in p.fits]
        kept = [int(((fit.roi == roi) & fit.stationary).sum()) for fit in p.fits]
        rows.append([roi, counts[0], *kept, *[c - k for c, k in zip(counts, kept)]])
    parts.append("<h3>ROIs and the stationarity filter</h3>" + table(
        ["ROI", "voxels", *fit_heads], rows, numeric=[False] + [True] * (1 + 2 * len(p.fits)), id="roi-filter",
        caption="Voxels per ROI; kept: passed the stationarity filter (fitted), dropped: did not."))
    sources = [(label, esc(_p_snr_source(fit))) for label, fit in zip(p.labels, p.fits)]
    parts.append("<h3>p_SNR source</h3>" + definition_list(sources))
    return "\n".join(parts)


def _p_snr_source(fit: FitDirectory) -> str:
    source = fit.meta.get("p_snr_from", "train")
    how = {"all": "every presentation (Fisher's combination of the train and the test ANOVA)",
           "train": "the training presentations (the seed's)", "test": "the test presentations",
           "pooled": "one ANOVA over all images, split means removed"}.get(source, source)
    return f"p_SNR < {fit.meta.get('thresholds', {}).get('p_snr', 1e-3):g}, computed from {how}"


# ---------------------------------------------------------------- 2. the fit


def fit_section(p: PageInputs, info: dict) -> str:
    from encoding.stats import r_threshold

    rows = []
    def row(name, values):
        rows.append([name, *values])

    row("spaces", [", ".join(f.spaces) for f in p.fits])
    row("alphas", [_alphas(f.meta.get("alphas")) + (" (per voxel)" if f.meta.get("alpha_per_voxel") else "")
                   for f in p.fits])
    row("folds (cv)", [str(f.meta.get("cv", "–")) for f in p.fits])
    row("significance", [f"p < {f.p_threshold:g} with {f.n_test} test images: r > "
                         f"{float(r_threshold(f.n_test, p=f.p_threshold)):.3f}" for f in p.fits])
    row("voxels fitted", [f"{int(f.stationary.sum())} of {f.n_voxels}; {int(f.significant.sum())} significant"
                          for f in p.fits])
    row("joint model", [_joint(f) for f in p.fits])
    row("engine, device, seed", [f"{f.meta.get('engine', '–')}, {f.meta.get('device', '–')}, seed {f.meta.get('seed')}"
                                 for f in p.fits])
    row("fit time", [f"{f.meta['timings']['total_s']:.1f} s" if "total_s" in f.meta.get("timings", {}) else "–"
                     for f in p.fits])
    row("versions (at fit time)", [", ".join(f"{k} {v}" for k, v in f.meta.get("versions", {}).items())
                                   for f in p.fits])
    cpu = info["cpu"]
    machine = [("CPU", esc(f"{cpu['name']} ({cpu['kernels']} kernels, {cpu['threads']} threads; "
                            f"native bfloat16 {'yes' if cpu['native_bf16'] else 'no'})")),
               ("torch", esc(f"{info['torch']['version']}, CPU kernels {info['torch']['cpu_capability']}, "
                              f"oneDNN {info['torch']['onednn']}, BLAS {info['torch']['blas']}")),
               ("pixels2voxels", esc(info["pixels2voxels"])), ("platform", esc(info["platform"]))]
    for device, stages in info["fast_paths"].items():
        machine += [(f"fast path: {stage}", esc(f"{s['dtype']}{' + channels_last' if s['channels_last'] else ''} "
                                                f"({s['reason']})")) for stage, s in stages.items()]
    return (table(["setting", *p.labels], rows, caption="Settings recorded in each fit.json.")
            + "<h3>This machine (p2v info, when the page was built)</h3>" + definition_list(machine)
            + "<h3>Commands</h3><p class=caption>Reconstructed from the settings each output records.</p><pre>"
            + esc("\n".join(commands(p))) + "</pre>")


def _alphas(alphas) -> str:
    if isinstance(alphas, dict):
        return ", ".join(f"{k} {v:.3g}" for k, v in alphas.items())
    return "–" if alphas is None else str(alphas)


def _joint(fit: FitDirectory) -> str:
    joint = fit.meta.get("joint")
    if not joint:
        return "no"
    return f"banded ridge over all spaces, partition {joint.get('partition', '?')}"


def commands(p: PageInputs) -> list[str]:
    """The ``p2v`` command lines that made the outputs shown, from what each records."""
    q = shlex.quote
    lines, seen = [], set()
    for study in p.studies:
        if str(study.path) in seen:
            continue
        seen.add(str(study.path))
        m = study.metadata
        lines.append(f"p2v simulate --preset {m.get('preset')} --seed {m.get('seed')} --out {q(str(study.path))}"
                     if m.get("synthetic") else f"p2v import ... --out {q(str(study.path))}  # arguments not recorded")
    for fit in p.fits:
        for store in fit.meta.get("stores", []):
            if store["path"] in seen:
                continue
            seen.add(store["path"])
            weights = store.get("weights") or {}
            extra = f" --weights {weights.get('kind')}" if weights.get("kind") else ""
            extra += f" --seed {weights['seed']}" if "seed" in weights else ""
            lines.append(f"p2v extract --study {q(fit.meta.get('study', ''))} --model {store.get('model')}{extra} "
                         f"--out {q(store['path'])}")
    for fit in p.fits:
        m = fit.meta
        args = " ".join(f"--features {q(s['path'])}" for s in m.get("stores", []))
        th = m.get("thresholds", {})
        extra = " --alpha-per-voxel" if m.get("alpha_per_voxel") else ""
        extra += f" --joint --partition {m['joint'].get('partition')}" if m.get("joint") else ""
        lines.append(f"p2v fit --study {q(m.get('study', ''))} {args} --cv {m.get('cv')} --p-snr {th.get('p_snr')} "
                     f"--p-snr-from {m.get('p_snr_from')} --p {th.get('p')} --seed {m.get('seed')}{extra} "
                     f"--out {q(str(fit.path))}")
    if p.report_dir is not None:
        fits = " ".join(f"--fit {q(f)}" for f in p.report.get("fits", []))
        lines.append(f"p2v report {fits} --labels {q(','.join(p.report['labels']))} "
                     f"--n-bootstrap {p.report['n_bootstrap']} --seed {p.report['seed']} --out {q(str(p.report_dir))}")
    for folder in p.figures:
        meta = _read_json(folder / "figures.json")
        lines.append(f"p2v figures --fit {q(meta.get('fit', '?'))} --out {q(str(folder))}")
    for folder in p.tuning:
        meta = _read_json(folder / "tuning.json")
        collection = meta.get("collection", {})
        what = collection.get("kind", "embedded") if isinstance(collection, dict) else str(collection)
        lines.append(f"p2v tuning --fit {q(meta.get('fit', '?'))} --k {meta.get('k')} --out {q(str(folder))}"
                     f"  # collection: {what}")
    if p.page_command:
        lines.append(p.page_command)
    return lines


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


# ---------------------------------------------------------------- 3. Table 9.1


def table_section(p: PageInputs) -> str:
    from encoding.report.seed_comparison import seed_comparison

    parts = [markdown_table(p.table_md)]
    presets = {s.metadata.get("preset") for s in p.studies}
    if presets <= set(SEED_PRESETS) and {"ConvNet", "Baseline"} <= set(p.report["labels"]):
        parts.append("<h3>Beside the seed's Table 9.1</h3><p class=caption>Cells read ours (seed), bootstrap means."
                     "</p>" + markdown_table(seed_comparison(p.report)))
    parts.append(figure(p.bars_png, "ROI measures per fit (bootstrap mean ± sd)"))
    return "\n".join(parts)


# ---------------------------------------------------------------- 4. maps


def hover_flatmap(element_id: str, hover, caption: str) -> str:
    """A flatmap image that names the voxel under the mouse (see ``encoding/page/static/page.js``)."""
    readout = f"{element_id}-readout"
    return (f'<figure class="flatmap">{img(hover.png, caption, id=element_id + "-img", data_voxels=element_id, data_readout=readout)}'
            f'<figcaption>{esc(caption)}</figcaption><div class="hover-readout" id="{readout}"></div></figure>'
            + json_script(element_id, hover.voxels))


def figures_pngs(folder: Path, names: Sequence[str]) -> str:
    return "".join(figure(downscaled_png(folder / n), n) for n in names if (folder / n).is_file())


# ---------------------------------------------------------------- 6. best voxels


def best_voxels_rows(label: str, fit: FitDirectory, rois: Sequence[str], n: int) -> list[list]:
    """The ``n`` stationary voxels of each ROI with the highest test r: fit, ROI, voxel, r, p, layer, ceiling."""
    test_r = fit.test_r
    p_value = as_float(fit.voxels["p_value"]) if "p_value" in fit.voxels else np.full(fit.n_voxels, np.nan)
    ceiling = as_float(fit.voxels["noise_ceiling"]) if "noise_ceiling" in fit.voxels else np.full(fit.n_voxels, np.nan)
    roi, fitted = fit.roi, fit.stationary & np.isfinite(test_r)
    rows = []
    for name in rois:
        inside = np.flatnonzero(fitted & (roi == name))
        for v in inside[np.argsort(-test_r[inside], kind="stable")][:n]:
            rows.append([label, name, int(fit.voxels["voxel"][v]), float(test_r[v]), float(p_value[v]),
                         str(fit.best_space[v]), float(ceiling[v]), "yes" if fit.significant[v] else "no"])
    return rows


BEST_VOXELS_HEADER = ["fit", "ROI", "voxel", "test r", "p", "best layer", "noise ceiling", "significant"]
BEST_VOXELS_NUMERIC = [False, False, True, True, True, False, True, False]
