"""``p2v sweep --plan PLAN.toml``: runs a plan's units (:mod:`p2v.plan`), one summary.

The extractions and fits of the plan are followed by the ROI report of each subject (``reports/<subject>``, through
:func:`encoding.report.write.write_report`), its page (``pages/<subject>/index.html``, :func:`encoding.page.analysis_page.write_page`),
a table across the sweep (``summary.md``, ``summary.csv``, through :func:`encoding.report.roi_table.roi_table`) and
``index.html`` linking to every subject's page above that table.

Resuming. Each unit's output directory is built atomically (feature stores by
:class:`features.store.StoreWriter`, fits by :func:`encoding.base.atomic.atomic_directory`),
and a finished unit leaves ``state/<kind>--<subject>--<name>.json`` holding the
fingerprint of what made it: the plan's settings, the study's files (size and
modification time) and, for a fit, the fingerprints of its feature stores. A
unit whose output and matching fingerprint are there is skipped, so a sweep
killed by a crash, or a worker lost on the way, is finished by running it
again. On Dask a lost worker's tasks are recomputed by the scheduler within the
same run.

Engines: in this process, one unit at a time (nothing needs Dask); or on a
Dask cluster (``client``, ``scheduler`` address or ``workers`` count), where
extractions are tasks on the workers and fits are split into
:mod:`p2v.fit.distributed` units, several fits at once.
"""
from __future__ import annotations

import contextlib
import datetime
import io
import json
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from encoding.base.atomic import atomic_file
from p2v.plan import SweepPlan, Unit, check_plan_inputs, is_done, load_plan, plan_units, unit_fingerprint


def _write_json(path: Path, value: dict) -> None:
    # write then rename: a reader sees the old marker or the new one, never half of one
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(value, indent=2) + "\n")


# ---------------------------------------------------------------- running units


def run_extraction(study: str, out: str, model: str, weights: str, layers, batch_size: int, dtype: str,
                   fast: bool, seed: int, device: str) -> str:
    """One extraction unit (runs in this process or on a worker); returns the store's path.

    ``force=True``: a store made with other settings is rebuilt, one that
    already holds these features is kept (``extract_study`` compares fingerprints),
    and an interrupted one is resumed.
    """
    from features.extract import extract_study

    extract_study(study=study, model=model, out=out, weights=weights, layers=list(layers) if layers else None,
                  batch_size=batch_size, device=device, fast=fast, dtype=dtype, seed=seed, force=True)
    return out


def _extraction_args(plan: SweepPlan, unit: Unit) -> tuple:
    m = unit.spec
    return (str(unit.subject.study), str(unit.path), m.model, m.weights, m.layers, m.batch_size, m.dtype, m.fast,
            m.seed, plan.device)


def _run_fit(plan: SweepPlan, unit: Unit, client) -> None:
    from p2v.fit.pipeline import fit_study

    stores = [plan.store_path(unit.subject, plan.model(m)) for m in unit.spec.models]
    o = plan.fit
    fit_study(study=unit.subject.study, feature_stores=stores, out=unit.path, spaces=unit.spec.spaces,
              alphas=o.alphas, cv=o.cv, alpha_per_voxel=o.alpha_per_voxel, p_snr_threshold=o.p_snr,
              p_threshold=o.p, p_snr_from=o.p_snr_from, device=plan.device, seed=o.seed, force=True, verbose=False, client=client)


@dataclass
class UnitOutcome:
    kind: str
    subject: str
    name: str
    path: str
    status: str  # "done", "skipped" (already done) or "failed"
    seconds: float = 0.0
    error: str = ""


@dataclass
class SweepResult:
    """What a sweep did, unit by unit, and the table across it."""

    out: Path
    outcomes: list[UnitOutcome]
    table: object | None  # encoding.report.roi_table.ROITable over every finished fit
    reports: dict[str, Path] = field(default_factory=dict)

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failed(self) -> list[UnitOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]


def run_sweep(
    plan: str | Path | SweepPlan,
    client=None,
    scheduler: str | None = None,
    workers: int | None = None,
    force: bool = False,
    progress: bool | None = None,
    on_unit: Callable[[UnitOutcome], None] | None = None,
    verbose: bool = True,
) -> SweepResult:
    """Run every unit of ``plan`` not already done, then the reports and the summary.

    Parameters
    ----------
    plan : path or SweepPlan
    client, scheduler, workers
        The Dask engine (at most one of them; else the plan's ``[engine]``; else this process).
    force : bool
        Redo every unit, done or not.
    progress : bool, optional
        tqdm bar over the units (None: only on a terminal).
    on_unit : callable, optional
        Called with each unit's outcome as it finishes (from the thread that ran it).
    verbose : bool
        Print a line per unit run and the summary table.

    Returns
    -------
    SweepResult
        Units that failed are listed in it (the others still ran); running the sweep again redoes them.
    """
    from tqdm.auto import tqdm

    plan = plan if isinstance(plan, SweepPlan) else load_plan(plan)
    check_plan_inputs(plan)  # validate, then compute
    if client is None and scheduler is None and workers is None:
        scheduler, workers = plan.engine.scheduler, plan.engine.workers
    units = plan_units(plan)
    plan.out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(units), desc="sweep", unit="unit", disable=None if progress is None else not progress)
    outcomes: list[UnitOutcome] = []
    lock = threading.Lock()

    def finish(unit: Unit, status: str, start: float, error: str = "", fingerprint: str | None = None):
        outcome = UnitOutcome(unit.kind, unit.subject.name, unit.spec.name, str(unit.path), status,
                              round(time.perf_counter() - start, 3), error)
        if status == "done":  # the marker goes last: only a complete output is ever marked done
            _write_json(unit.marker(plan.out), {
                "fingerprint": fingerprint, "unit": unit.label, "path": str(unit.path), "seconds": outcome.seconds,
                "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})
        with lock:
            outcomes.append(outcome)
            bar.update(1)
            if status != "skipped" and verbose:
                bar.write(f"{status}: {unit.label} ({outcome.seconds:.1f} s)" + (f": {error}" if error else ""))
        if on_unit is not None:
            on_unit(outcome)
        return outcome

    try:
        if client is None and scheduler is None and workers is None:
            _run_in_process(plan, units, force, finish)
        else:
            from p2v.fit.distributed import dask_client

            with dask_client(client, scheduler, workers) as dask:
                _run_on_dask(plan, units, force, finish, dask)
    finally:
        bar.close()
    return _summarise(plan, outcomes, verbose)


def _attempt(plan: SweepPlan, unit: Unit, force: bool, finish, run: Callable[[], None],
             blocked: str = "") -> UnitOutcome:
    """Skip the unit if done, else run it and mark it done; failures are recorded, not raised."""
    start = time.perf_counter()
    if blocked:
        return finish(unit, "failed", start, error=blocked)
    try:
        fingerprint = unit_fingerprint(plan, unit)
        if not force and is_done(plan, unit, fingerprint):
            return finish(unit, "skipped", start)
        run()
    except Exception as exc:  # noqa: BLE001 - one unit's failure must not stop the others
        return finish(unit, "failed", start, error=f"{type(exc).__name__}: {exc}")
    return finish(unit, "done", start, fingerprint=fingerprint)


def _inputs(plan: SweepPlan, unit: Unit) -> list[Path]:
    return [plan.store_path(unit.subject, plan.model(m)) for m in unit.spec.models]


def _blocked(plan: SweepPlan, unit: Unit, failed: dict[Path, str]) -> str:
    bad = [f"{p} ({failed[p]})" for p in _inputs(plan, unit) if p in failed]
    return f"its feature store(s) could not be made: {'; '.join(bad)}" if bad else ""


def _run_in_process(plan: SweepPlan, units: Sequence[Unit], force: bool, finish) -> None:
    failed: dict[Path, str] = {}
    for unit in units:
        if unit.kind == "extract":
            outcome = _attempt(plan, unit, force, finish, lambda u=unit: run_extraction(*_extraction_args(plan, u)))
            if outcome.status == "failed":
                failed[unit.path] = outcome.error
        else:
            _attempt(plan, unit, force, finish, lambda u=unit: _run_fit(plan, u, None), _blocked(plan, unit, failed))


def _run_on_dask(plan: SweepPlan, units: Sequence[Unit], force: bool, finish, client) -> None:
    """Extractions as worker tasks; fits from client threads, each split into units on the cluster.

    A worker lost on the way costs the tasks it ran or held: the scheduler
    runs them again elsewhere (an interrupted extraction resumes from its
    last checkpoint), so the sweep still completes.
    """
    from p2v.fit.distributed import n_workers

    extracting: dict[Path, object] = {}  # store path -> future of its extraction
    for unit in (u for u in units if u.kind == "extract"):
        start = time.perf_counter()
        try:
            fingerprint = unit_fingerprint(plan, unit)
            if not force and is_done(plan, unit, fingerprint):
                finish(unit, "skipped", start)
                continue
        except Exception as exc:  # noqa: BLE001
            finish(unit, "failed", start, error=f"{type(exc).__name__}: {exc}")
            continue
        future = client.submit(run_extraction, *_extraction_args(plan, unit), pure=False,
                               key=f"p2v-extract-{unit.subject.name}-{unit.spec.name}-{os.urandom(4).hex()}")
        extracting[unit.path] = (unit, start, fingerprint, future)

    # One thread marks extractions as they complete; each fit waits for the outcome of its own
    outcome = {path: Future() for path in extracting}

    def mark_extractions() -> None:
        from distributed import as_completed

        by_key = {job[3].key: (path, job) for path, job in extracting.items()}
        try:
            for future in as_completed([job[3] for job in extracting.values()]):
                path, (unit, start, fingerprint, _) = by_key[future.key]
                try:
                    future.result()
                except Exception as exc:  # noqa: BLE001
                    error = f"{type(exc).__name__}: {exc}"
                    finish(unit, "failed", start, error=error)
                    outcome[path].set_result(error)
                    continue
                finish(unit, "done", start, fingerprint=fingerprint)
                outcome[path].set_result("")
        finally:  # never leave a fit waiting
            for pending in outcome.values():
                if not pending.done():
                    pending.set_result("the sweep stopped before this extraction was marked")

    with ThreadPoolExecutor(1, thread_name_prefix="p2v-extract") as marker:
        marking = marker.submit(mark_extractions) if extracting else None

        def fit_job(unit: Unit) -> None:
            failed = {p: outcome[p].result() for p in _inputs(plan, unit) if p in outcome and outcome[p].result()}
            _attempt(plan, unit, force, finish, lambda: _run_fit(plan, unit, client), _blocked(plan, unit, failed))

        parallel = plan.engine.max_parallel_fits or n_workers(client)
        with ThreadPoolExecutor(max(1, parallel), thread_name_prefix="p2v-fit") as pool:
            list(pool.map(fit_job, [u for u in units if u.kind == "fit"]))
        if marking is not None:
            marking.result()


# ---------------------------------------------------------------- reports


def _summarise(plan: SweepPlan, outcomes: list[UnitOutcome], verbose: bool = True) -> SweepResult:
    """ROI report and page per subject, the table across the sweep, its index page, and units.tsv."""
    from encoding.base.tsv import write_tsv
    from encoding.fit import load_fit, study_rois
    from encoding.page.analysis_page import write_page
    from encoding.report.roi_table import roi_table
    from encoding.report.write import write_report

    order = {(u.kind, u.subject.name, u.spec.name): k for k, u in enumerate(plan_units(plan))}
    outcomes = sorted(outcomes, key=lambda o: order[(o.kind, o.subject, o.name)])
    write_tsv(plan.out / "units.tsv", {k: np.array([getattr(o, k) for o in outcomes], dtype=object)
                                        for k in UnitOutcome.__dataclass_fields__})
    finished = {(o.subject, o.name) for o in outcomes if o.kind == "fit" and o.status != "failed"}
    reports, fits, labels = {}, [], []
    for subject in plan.subjects:
        mine = [f for f in plan.fits if (subject.name, f.name) in finished]
        if not mine:
            continue
        paths = [plan.fit_path(subject, f) for f in mine]
        reports[subject.name] = plan.out / "reports" / subject.name
        with contextlib.redirect_stdout(io.StringIO()):  # its table is in the summary below
            write_report(paths, reports[subject.name], labels=[f.name for f in mine],
                         n_bootstrap=plan.report.n_bootstrap, seed=plan.report.seed, force=True)
        write_page(paths, plan.out / "pages" / subject.name, labels=[f.name for f in mine],
                   report=reports[subject.name], force=True, verbose=False)
        fits += [load_fit(p) for p in paths]
        labels += [f"{subject.name}/{f.name}" for f in mine]
    table = None
    if fits:
        table = roi_table([f.voxels for f in fits], rois=study_rois(fits[0]), labels=labels,
                          n_bootstrap=plan.report.n_bootstrap, seed=plan.report.seed,
                          n_test=[f.n_test for f in fits], p=[f.p_threshold for f in fits])
        counts = ", ".join(f"{sum(o.status == s for o in outcomes)} {s}" for s in ("done", "skipped", "failed"))
        markdown = f"# Sweep {plan.out.name}\n\nUnits: {counts}.\n\n" + table.to_markdown()
        from encoding.page.analysis_page import index_page

        pages = [(name, f"pages/{name}/index.html") for name in reports]
        index = index_page(f"Sweep {plan.out.name}", pages, table.to_markdown(), note=f"Units: {counts}.")
        for name, text in (("summary.md", markdown), ("summary.csv", table.to_csv()), ("index.html", index)):
            with atomic_file(plan.out / name) as tmp:
                tmp.write_text(text)
        if verbose:
            print(f"\nsweep {plan.out}: {counts}; ROI reports in {plan.out / 'reports'}, one page per subject "
                  f"from {plan.out / 'index.html'}\n")
            print(table.to_markdown())
    for o in (o for o in outcomes if o.status == "failed"):  # said even when quiet
        print(f"failed: {o.kind} {o.subject}/{o.name}: {o.error}")
    return SweepResult(plan.out, outcomes, table, reports)
