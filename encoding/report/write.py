"""``p2v report``'s files: fit directories read, :func:`~encoding.report.roi_table.roi_table` and
:func:`~encoding.report.partition_table.partition_table` computed, and ``table.csv``, ``table.md``,
``table.tex``, ``bars.png``/``bars.svg``, ``report.json`` (and ``partition.*``) written atomically.
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from encoding.base.atomic import atomic_directory
from encoding.base.errors import InputError
from encoding.base.strict_json import jsonable
from encoding.fit import as_bool, as_float, load_fit, study_rois
from encoding.viz.roi_bars import plot_bars

from .partition_table import partition_table
from .roi_table import ROITable, roi_table


def write_report(
    fits: Sequence[str | Path],
    out: str | Path,
    labels: Sequence[str] | None = None,
    n_bootstrap: int = 1000,
    seed: int = 0,
    force: bool = False,
) -> ROITable:

    """Read fit directories, compute :func:`roi_table`, write it; print the Markdown table.

    Parameters
    ----------
    fits : sequence of path
        Fit directories (``p2v fit`` outputs).
    out : path
        Report directory, written atomically: ``table.csv``, ``table.md``,
        ``table.tex``, ``bars.png``, ``bars.svg``, ``report.json``.
    labels : sequence of str, optional
        One per fit (default: the directories' names).
    n_bootstrap, seed : int
    force : bool
        Overwrite an existing ``out``.
    """
    out = Path(out)
    if out.exists() and not force:
        raise InputError("already exists; pass --force to overwrite", out)
    if not fits:
        raise InputError("no fit directories given")
    loaded = [load_fit(f) for f in fits]
    if labels is None:
        labels = [f.path.resolve().name for f in loaded]
    if len(labels) != len(loaded):
        raise InputError(f"{len(labels)} labels given for {len(loaded)} fits (--labels needs one per --fit)")
    rois = None
    for fit in loaded:
        rois = study_rois(fit)
        if rois:
            break
    table = roi_table(
        [f.voxels for f in loaded], rois=rois, labels=labels, n_bootstrap=n_bootstrap, seed=seed,
        n_test=[f.n_test for f in loaded], p=[f.p_threshold for f in loaded],
        repeats_test=[f.meta.get("repeats_test") for f in loaded],
    )
    if rois is None:
        table.notes.append("ROI order: no study.json found, default order used.")
    partition = partition_table([f.voxels for f in loaded], table.rois, labels, n_bootstrap=n_bootstrap, seed=seed,
                                methods=[f.meta.get("joint", {}).get("partition") for f in loaded])
    joint = _joint_summaries(loaded, labels, table.rois, n_bootstrap, seed)
    markdown = table.to_markdown()
    with atomic_directory(out, force=force) as tmp:
        (tmp / "table.csv").write_text(table.to_csv())
        (tmp / "table.md").write_text(markdown)
        (tmp / "table.tex").write_text(table.to_latex())
        fig = plot_bars(table)
        fig.savefig(tmp / "bars.png", dpi=150)
        fig.savefig(tmp / "bars.svg")
        summary = {k: jsonable(v) for k, v in asdict(table).items()}
        summary["fits"] = [str(f.path.resolve()) for f in loaded]
        if partition is not None:
            (tmp / "partition.csv").write_text(partition.to_csv())
            (tmp / "partition.md").write_text("\n".join([partition.to_markdown(), *(j.to_markdown() for j in joint)]))
            summary["partition"] = {k: jsonable(v) for k, v in asdict(partition).items()}
            summary["joint"] = [j.to_json() for j in joint]
        (tmp / "report.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    extra = ", partition.csv, partition.md" if partition is not None else ""
    print(f"wrote {out}: table.csv, table.md, table.tex, bars.png, bars.svg{extra}\n")
    print(markdown)
    if partition is not None:
        print(partition.to_markdown())
        for j in joint:
            print(j.to_markdown())
    return table


def _joint_summaries(loaded, labels, rois, n_bootstrap: int, seed: int) -> list:
    """:func:`encoding.report.joint_summary.joint_summary` of every fit whose voxels.tsv has its columns."""
    from .joint_summary import SINGLE_PREFIX, joint_summary, single_spaces

    out = []
    for fit, label in zip(loaded, labels):
        t = fit.voxels
        spaces = single_spaces(t)
        if spaces:
            out.append(joint_summary(t["roi"], as_float(t["joint_r2"]), {s: as_float(t[SINGLE_PREFIX + s]) for s in spaces},
                                     as_float(t["joint_slope"]), as_bool(t["stationary"]), rois, label,
                                     n_bootstrap=n_bootstrap, seed=seed))
    return out

