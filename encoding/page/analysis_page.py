"""One page per analysis: a self-contained ``index.html`` for one or more fits (``p2v page``).

Every image is embedded (PNG as ``data:`` URIs, downscaled: :data:`encoding.page.html.MAX_IMAGE_WIDTH`), all
CSS and JavaScript (package data in ``static/``) are inlined, and nothing refers to the network, so the page opens from ``file://`` anywhere
and can be sent as one file. Sections, in the protocol's order (:mod:`encoding.page.sections`):

1. the study: design (images × repeats), ROIs and their sizes, the stationarity filter's kept / dropped
   counts per ROI, the p_SNR source;
2. the fit: spaces, alphas, folds, significance threshold, voxels fitted, versions, this machine's CPU and
   fast paths (``p2v info``'s facts), the commands that made each output;
3. Table 9.1 (the report's, or computed here without one), beside the seed's for the ``paper``/``small``
   presets, and the bar chart;
4. flatmaps of accuracy and best layer, whose voxels name themselves under the mouse (ROI, voxel, test r,
   best layer: :mod:`encoding.page.figures`); brain views where the study is in MNI152 (the ``p2v figures``
   PNGs, and nilearn's interactive viewer, made offline, where nilearn is installed);
5. per ROI the best-layer histogram; the joint model's partition (table and maps) where the fit has one;
   the tuning montages;
6. the best voxels of each ROI, a table sortable by any column.

Several fits are shown side by side, as ``p2v report --fit A --fit B`` tabulates them.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from importlib.util import find_spec
from pathlib import Path
from typing import Sequence

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.fit import load_fit, study_rois

from .html import document, downscaled_png, esc, figure, figure_png, markdown_table, table
from .sections import (
    BEST_VOXELS_HEADER,
    BEST_VOXELS_NUMERIC,
    PageInputs,
    best_voxels_rows,
    figures_pngs,
    fit_section,
    hover_flatmap,
    study_section,
    table_section,
)

N_BEST = 10  # best voxels listed per ROI and fit


@dataclass
class PageResult:
    path: Path  # the index.html
    n_bytes: int
    seconds: float
    sections: list[str] = field(default_factory=list)


def read_inputs(fits: Sequence[str | Path], labels: Sequence[str] | None = None, report: str | Path | None = None,
                figures: Sequence[str | Path] = (), tuning: Sequence[str | Path] = (),
                study: str | Path | None = None, command: str = "") -> PageInputs:
    """Load the fits, their studies, and the report (or compute the ROI table when none is given)."""
    from encoding.report.partition_table import partition_table
    from encoding.report.roi_table import roi_table
    from encoding.study import load_study
    from encoding.viz.flatmap_data import flatmap_data
    from encoding.viz.roi_bars import plot_bars

    if not fits:
        raise InputError("no fit directories given")
    loaded = [load_fit(f) for f in fits]
    labels = list(labels) if labels else [f.path.resolve().name for f in loaded]
    if len(labels) != len(loaded):
        raise InputError(f"{len(labels)} labels given for {len(loaded)} fits (--labels needs one per --fit)")
    studies, data = [], []
    for fit in loaded:
        where = Path(study) if study is not None else Path(fit.meta.get("study", ""))
        if not str(where) or not (where / "study.json").is_file():
            raise InputError("its study directory is not found; pass --study", fit.path / "fit.json")
        studies.append(load_study(where))
        if studies[-1].n_voxels != fit.n_voxels:
            raise InputError(f"has {fit.n_voxels} voxels, study {where} has {studies[-1].n_voxels}",
                             fit.path / "voxels.tsv")
        data.append(flatmap_data(fit, studies[-1].voxels["x"], studies[-1].voxels["y"], rois=studies[-1].rois))
    for folder, marker in [(Path(f), "figures.json") for f in figures] + [(Path(t), "tuning.json") for t in tuning]:
        if not (folder / marker).is_file():
            raise InputError(f"has no {marker}", folder)
    if report is not None:
        report = Path(report)
        for name in ("report.json", "table.md", "bars.png"):
            if not (report / name).is_file():
                raise InputError(f"has no {name} (not a p2v report directory)", report)
        summary = json.loads((report / "report.json").read_text())
        partition = report / "partition.md"
        table_md, bars = (report / "table.md").read_text(), downscaled_png(report / "bars.png")
        partition_md = partition.read_text() if partition.is_file() else ""
    else:  # the report's own computation, not written anywhere but the page
        from dataclasses import asdict

        from encoding.base.strict_json import jsonable

        rois = study_rois(loaded[0]) or studies[0].rois
        roi = roi_table([f.voxels for f in loaded], rois=rois, labels=labels, n_test=[f.n_test for f in loaded],
                        p=[f.p_threshold for f in loaded], repeats_test=[f.meta.get("repeats_test") for f in loaded])
        summary = {k: jsonable(v) for k, v in asdict(roi).items()}
        part = partition_table([f.voxels for f in loaded], roi.rois, labels,
                               methods=[f.meta.get("joint", {}).get("partition") for f in loaded])
        table_md, partition_md = roi.to_markdown(), part.to_markdown() if part is not None else ""
        bars = figure_png(plot_bars(roi), 80)
    return PageInputs(loaded, labels, studies, data, table_md, partition_md, bars, summary, report,
                      [Path(f) for f in figures], [Path(t) for t in tuning], command)


def build_page(inputs: PageInputs, n_best: int = N_BEST) -> tuple[str, list[str]]:
    """The page's HTML and its section titles."""
    from encoding.base.sys_info import collect
    from encoding.viz.flatmaps import plot_accuracy_map, plot_layer_map

    from .figures import HISTOGRAM_DPI, hover_map, plot_layer_histograms

    p = inputs
    sections = [("study", "The study", study_section(p)), ("fit", "The fit", fit_section(p, collect("cpu"))),
                ("table", "Table 9.1: ROI accuracy", table_section(p))]
    maps, layers = [], []
    for k, (label, data) in enumerate(zip(p.labels, p.data)):
        accuracy = hover_map(plot_accuracy_map(data, title=f"{label}: prediction accuracy (test r)"), data)
        layer = hover_map(plot_layer_map(data, title=f"{label}: best space per voxel"), data)
        maps.append(f"<h3>{esc(label)}</h3>"
                    + hover_flatmap(f"flatmap-{k}-accuracy", accuracy, f"{label}: accuracy flatmap (hover a voxel)")
                    + hover_flatmap(f"flatmap-{k}-layer", layer, f"{label}: best-layer flatmap (hover a voxel)"))
        layers.append(figure(figure_png(plot_layer_histograms(data, title=f"{label}: best layer per ROI (solid: "
                                                                           "significant; pale: fitted, not significant)"),
                                        HISTOGRAM_DPI), f"{label}: best-layer histogram per ROI"))
    sections.append(("maps", "Flatmaps and brain views", "\n".join(maps) + _brain_views(p)))
    sections.append(("layers", "Best layer per ROI", "\n".join(layers)))
    sections.append(("partition", "The joint model's partition", _partition_section(p)))
    sections.append(("tuning", "Voxel tuning", _tuning_section(p)))
    rows = [row for label, fit, data in zip(p.labels, p.fits, p.data)
            for row in best_voxels_rows(label, fit, data.rois, n_best)]
    sections.append(("voxels", "Best voxels per ROI", table(
        BEST_VOXELS_HEADER, rows, sortable=True, numeric=BEST_VOXELS_NUMERIC, id="best-voxels",
        caption=f"The {n_best} fitted voxels of each ROI with the highest test r; click a header to sort.")))
    study_names = ", ".join(dict.fromkeys(s.name for s in p.studies))
    title = f"pixels2voxels: {study_names} ({', '.join(p.labels)})"
    subtitle = f"Built {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} from {', '.join(str(f.path) for f in p.fits)}"
    return document(title, sections, subtitle), [t for _, t, _ in sections]


def _brain_views(p: PageInputs) -> str:
    """Static views from the figures folders; the interactive viewer where the study is MNI152 and nilearn is here."""
    from encoding.viz.volume_views import brain_maps, standard_space

    parts = []
    for folder in p.figures:
        brain = json.loads((folder / "figures.json").read_text()).get("brain") or {}
        if brain.get("files"):
            parts.append(f"<h3>Brain views ({esc(brain.get('space'))}: {esc(brain.get('how'))})</h3>"
                         + figures_pngs(folder, brain["files"]))
    for k, (label, data, study) in enumerate(zip(p.labels, p.data, p.studies)):
        space, how = standard_space(study)
        if space is None:
            parts.append(f'<p class="note">{esc(label)}: no brain views: {esc(how)}.</p>')
            continue
        if find_spec("nilearn") is None:
            parts.append(f'<p class="note">{esc(label)}: no interactive brain view (nilearn is not installed).</p>')
            continue
        from .figures import offline_viewer

        maps = brain_maps(data, study, space, how)
        for which, what in (("test_r", "test r"), ("best_space", "best space")):
            parts.append(f"<h3>{esc(label)}: {what}, interactive ({esc(space)}; nilearn's viewer)</h3>"
                         f'<iframe class="viewer" id="viewer-{k}-{which}" title="{esc(label)} {what}" '
                         f'sandbox="allow-scripts" srcdoc="{esc(offline_viewer(maps, which))}"></iframe>')
    return "\n".join(parts)


def _partition_section(p: PageInputs) -> str:
    if not p.partition_md:
        return '<p class="note">No fit here has a joint model (p2v fit --joint).</p>'
    parts = [markdown_table(p.partition_md)]
    for folder in p.figures:
        partition = json.loads((folder / "figures.json").read_text()).get("partition") or {}
        parts.append(figures_pngs(folder, partition.get("files", [])))
    return "\n".join(parts)


def _tuning_section(p: PageInputs) -> str:
    if not p.tuning:
        return '<p class="note">No tuning run given (p2v tuning; p2v page --tuning DIR).</p>'
    parts = []
    for folder in p.tuning:
        meta = json.loads((folder / "tuning.json").read_text())
        rows = [[v["voxel"], v["roi"], v["best_space"], v["test_r"], v["refit_test_r"]] for v in meta.get("voxels", [])]
        parts.append(figure(downscaled_png(folder / "montage.png"),
                            f"{folder.name}: the {meta.get('k')} images of {meta.get('n_images')} with the highest and "
                            "lowest predicted response of each voxel")
                     + table(["voxel", "ROI", "best space", "test r", "refit test r"], rows,
                             numeric=[True, False, False, True, True]))
    return "\n".join(parts)


def index_page(title: str, pages: Sequence[tuple[str, str]], table_md: str = "", note: str = "") -> str:
    """A page linking to other pages: ``(label, relative path)`` each, then a Markdown table (the sweep's summary)."""
    items = "".join(f'<li><a href="{esc(href)}">{esc(label)}</a></li>' for label, href in pages)
    body = f"<ul>{items}</ul>" + (f'<p class="caption">{esc(note)}</p>' if note else "")
    sections = [("pages", "One page per subject", body)]
    if table_md:
        sections.append(("summary", "Across the sweep", markdown_table(table_md)))
    return document(title, sections, f"Built {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")


def write_page(fits: Sequence[str | Path], out: str | Path, labels: Sequence[str] | None = None,
               report: str | Path | None = None, figures: Sequence[str | Path] = (),
               tuning: Sequence[str | Path] = (), study: str | Path | None = None, n_best: int = N_BEST,
               command: str = "", force: bool = False, verbose: bool = True) -> PageResult:
    """Write ``out/index.html`` (atomically) for ``fits``; see the module docstring for what it shows."""
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    start = time.perf_counter()
    inputs = read_inputs(fits, labels, report, figures, tuning, study, command)
    page, titles = build_page(inputs, n_best)
    with atomic_directory(out, force=force) as tmp:
        (tmp / "index.html").write_text(page, encoding="utf-8")
    result = PageResult(out / "index.html", len(page.encode("utf-8")), time.perf_counter() - start, titles)
    if verbose:
        print(f"wrote {result.path} ({result.n_bytes / 1e6:.2f} MB, {result.seconds:.1f} s)")
    return result
