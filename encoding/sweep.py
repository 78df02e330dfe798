"""``p2v sweep --plan PLAN.toml``: subjects x models x layers, extraction and fits, one summary.

A plan (TOML, documented in docs/scale_out.md) names the subjects (study
directories), the models to extract (``p2v extract``) and the fits to run
(``p2v fit`` over one or more models' stores). Its units of work are

* one *extraction* per (subject, model): ``features/<subject>/<model>``;
* one *fit* per (subject, fit): ``fits/<subject>/<fit>``;

followed by the ROI report of each subject (``reports/<subject>``, through
:func:`encoding.report.write_report`) and a table across the sweep
(``summary.md``, ``summary.csv``, through :func:`encoding.report.roi_table`).

Resuming. Each unit's output directory is built atomically (feature stores by
:class:`features.store.StoreWriter`, fits by :func:`encoding.atomic.atomic_directory`),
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
:mod:`encoding.distributed` units, several fits at once.
"""
from __future__ import annotations

import contextlib
import datetime
import hashlib
import io
import json
import os
import re
import threading
import time
import tomllib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .atomic import atomic_file
from .errors import InputError

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
STUDY_FILES = ("study.json", "stimuli_train.npy", "stimuli_test.npy", "responses_train.npy", "responses_test.npy",
               "voxels.tsv", "categories.tsv")


# ---------------------------------------------------------------- the plan


@dataclass(frozen=True)
class SubjectSpec:
    name: str
    study: Path


@dataclass(frozen=True)
class ModelSpec:
    """One feature extraction per subject (``p2v extract`` arguments), or existing stores."""

    name: str
    model: str
    weights: str = "random"
    layers: tuple[str, ...] | None = None
    batch_size: int = 32
    dtype: str = "float32"
    fast: bool = False
    seed: int = 0
    store: str | None = None  # existing stores instead of extracting; "{subject}" is replaced


@dataclass(frozen=True)
class FitSpec:
    """One fit per subject over the stores of ``models`` (``p2v fit`` candidate spaces)."""

    name: str
    models: tuple[str, ...]
    spaces: tuple[str, ...] | None = None


@dataclass(frozen=True)
class FitOptions:
    cv: int = 5
    alphas: tuple[float, ...] | None = None
    alpha_per_voxel: bool = False
    p_snr: float = 1e-3
    p: float = 1e-3
    seed: int = 0


@dataclass(frozen=True)
class ReportOptions:
    n_bootstrap: int = 1000
    seed: int = 0


@dataclass(frozen=True)
class EngineOptions:
    scheduler: str | None = None
    workers: int | None = None
    max_parallel_fits: int | None = None


@dataclass(frozen=True)
class SweepPlan:
    path: Path | None
    out: Path
    device: str
    subjects: tuple[SubjectSpec, ...]
    models: tuple[ModelSpec, ...]
    fits: tuple[FitSpec, ...]
    fit: FitOptions = FitOptions()
    report: ReportOptions = ReportOptions()
    engine: EngineOptions = EngineOptions()

    def model(self, name: str) -> ModelSpec:
        return next(m for m in self.models if m.name == name)

    def store_path(self, subject: SubjectSpec, model: ModelSpec) -> Path:
        if model.store is not None:
            path = Path(model.store.replace("{subject}", subject.name))
            return path if path.is_absolute() or self.path is None else self.path.parent / path
        return self.out / "features" / subject.name / model.name

    def fit_path(self, subject: SubjectSpec, fit: FitSpec) -> Path:
        return self.out / "fits" / subject.name / fit.name


def _table(raw, where: str, spec_type, file: Path, rename: dict | None = None) -> dict:
    """The keys of TOML table ``raw`` as arguments of ``spec_type``; unknown keys are an error."""
    if not isinstance(raw, dict):
        raise InputError(f"{where} must be a table", file)
    rename = rename or {}
    known = set(spec_type.__dataclass_fields__) | set(rename)
    unknown = sorted(set(raw) - known)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})", file)
    args = {rename.get(k, k): tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
    return _check_types(args, where, file)


#: The type of every plan value that is not a name, a path or a list of names.
VALUE_TYPES = {"cv": int, "seed": int, "n_bootstrap": int, "batch_size": int, "workers": int,
               "max_parallel_fits": int, "p_snr": (int, float), "p": (int, float), "alpha_per_voxel": bool,
               "fast": bool, "model": str, "weights": str, "dtype": str, "store": str, "scheduler": str, "study": str, "out": str, "device": str}
LIST_KEYS = ("layers", "spaces", "models")  # lists of names


def _check_types(args: dict, where: str, file: Path) -> dict:
    for key, value in args.items():
        wanted = VALUE_TYPES.get(key)
        # bool is an int to Python; a TOML true where a number belongs is still a mistake
        if wanted is not None and (not isinstance(value, wanted) or isinstance(value, bool) and wanted is not bool):
            names = "/".join(t.__name__ for t in (wanted if isinstance(wanted, tuple) else (wanted,)))
            raise InputError(f"{where}: {key} must be {names}, got {value!r}", file)
    for key in LIST_KEYS:
        if key in args and not (isinstance(args[key], tuple) and all(isinstance(v, str) for v in args[key])):
            raise InputError(f"{where}: {key} must be a list of names, got {args[key]!r}", file)
    if "alphas" in args and not isinstance(args["alphas"], tuple):
        raise InputError(f"{where}: alphas must be a list of numbers", file)
    if "alphas" in args and not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args["alphas"]):
        raise InputError(f"{where}: alphas must be a list of numbers", file)
    return args


def _name(value, where: str, file: Path) -> str:
    if not isinstance(value, str) or not NAME.match(value):
        raise InputError(f"{where}: name {value!r} must be letters, digits, '.', '_' or '-'", file)
    return value


def load_plan(path: str | Path) -> SweepPlan:
    """Read and check a plan file; paths in it are relative to the file's folder."""
    file = Path(path)
    if not file.is_file():
        raise InputError("plan file does not exist", file)
    try:
        raw = tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"is not valid TOML ({exc})", file) from None
    return plan_from_dict(raw, file)


def plan_from_dict(raw: dict, file: Path | None = None) -> SweepPlan:
    """A :class:`SweepPlan` from the plan's parsed TOML (see docs/scale_out.md)."""
    where = file if file is not None else Path("<plan>")
    base = where.parent if file is not None else Path.cwd()
    unknown = sorted(set(raw) - {"out", "device", "subjects", "models", "fits", "fit", "report", "engine"})
    if unknown:
        raise InputError(f"unknown top-level key(s) {', '.join(unknown)}", where)
    if "out" not in raw:
        raise InputError("missing 'out' (the sweep's output directory)", where)
    _check_types({k: raw[k] for k in ("out", "device") if k in raw}, "top level", where)

    def resolve(p) -> Path:
        p = Path(p)
        return (p if p.is_absolute() else base / p).resolve()

    subjects = []
    for k, s in enumerate(raw.get("subjects", [])):
        args = _table(s, f"[[subjects]] #{k + 1}", SubjectSpec, where)
        if "study" not in args:
            raise InputError(f"[[subjects]] #{k + 1}: missing 'study' (a study directory)", where)
        subjects.append(SubjectSpec(_name(args.get("name", Path(args["study"]).name), "[[subjects]]", where),
                                    resolve(args["study"])))
    models = []
    for k, m in enumerate(raw.get("models", [])):
        args = _table(m, f"[[models]] #{k + 1}", ModelSpec, where)
        if "model" not in args:
            raise InputError(f"[[models]] #{k + 1}: missing 'model' (as p2v extract --model)", where)
        args["name"] = _name(args.get("name", args["model"]), "[[models]]", where)
        if args.get("store") is not None:
            args["store"] = str(args["store"])
        models.append(ModelSpec(**args))
    fits = []
    for k, f in enumerate(raw.get("fits", [])):
        args = _table(f, f"[[fits]] #{k + 1}", FitSpec, where)
        if not args.get("models"):
            raise InputError(f"[[fits]] #{k + 1}: missing 'models' (the models whose spaces compete)", where)
        args["name"] = _name(args.get("name", "+".join(args["models"])), "[[fits]]", where)
        fits.append(FitSpec(**args))
    if not subjects or not models:
        raise InputError("a plan needs at least one [[subjects]] and one [[models]] entry", where)
    for kind, items in (("subjects", subjects), ("models", models), ("fits", fits)):
        names = [i.name for i in items]
        if len(set(names)) != len(names):
            raise InputError(f"[[{kind}]]: names must be distinct, got {', '.join(names)}", where)
    known = {m.name for m in models}
    for f in fits:
        missing = [m for m in f.models if m not in known]
        if missing:
            raise InputError(f"fit {f.name!r} uses model(s) {', '.join(missing)} not in [[models]]", where)
    fit = FitOptions(**_table(raw.get("fit", {}), "[fit]", FitOptions, where))
    if fit.cv < 2 or fit.alphas is not None and (len(fit.alphas) == 0 or min(fit.alphas) <= 0):
        raise InputError("[fit]: cv must be at least 2 and alphas positive", where)
    engine = EngineOptions(**_table(raw.get("engine", {}), "[engine]", EngineOptions, where))
    return SweepPlan(
        path=file.resolve() if file is not None else None,
        out=resolve(raw["out"]),
        device=str(raw.get("device", "cpu")),
        subjects=tuple(subjects),
        models=tuple(models),
        fits=tuple(fits) or tuple(FitSpec(m.name, (m.name,)) for m in models),
        fit=fit,
        report=ReportOptions(**_table(raw.get("report", {}), "[report]", ReportOptions, where)),
        engine=engine,
    )


# ---------------------------------------------------------------- units and fingerprints


@dataclass(frozen=True)
class Unit:
    kind: str  # "extract" or "fit"
    subject: SubjectSpec
    spec: ModelSpec | FitSpec
    path: Path

    @property
    def label(self) -> str:
        return f"{self.kind} {self.subject.name}/{self.spec.name}"

    def marker(self, out: Path) -> Path:
        return out / "state" / f"{self.kind}--{self.subject.name}--{self.spec.name}.json"


def plan_units(plan: SweepPlan) -> list[Unit]:
    """Every extraction (models without an existing ``store``) and every fit, subject by subject."""
    units = [Unit("extract", s, m, plan.store_path(s, m)) for s in plan.subjects for m in plan.models
             if m.store is None]
    units += [Unit("fit", s, f, plan.fit_path(s, f)) for s in plan.subjects for f in plan.fits]
    return units


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()


def study_identity(study: Path) -> dict:
    """The study's files by size and modification time: a changed or replaced study is a new one."""
    if not (study / "study.json").is_file():
        raise InputError("is not a study directory (study.json is missing)", study)
    files = {}
    for name in STUDY_FILES:
        stat = (study / name).stat() if (study / name).exists() else None
        files[name] = None if stat is None else [stat.st_size, stat.st_mtime_ns]
    return {"path": str(study.resolve()), "files": files}


def unit_fingerprint(plan: SweepPlan, unit: Unit) -> str:
    """What decides the unit's output. A fit's includes its stores' own fingerprints (so it follows them).

    The device is left out: moving a sweep to a GPU does not make its finished units stale.
    """
    value = {"kind": unit.kind, "study": study_identity(unit.subject.study)}
    if unit.kind == "extract":
        value["model"] = {k: v for k, v in asdict(unit.spec).items() if k not in ("name", "batch_size")}
    else:
        from features.store import fingerprint, open_store

        stores = [plan.store_path(unit.subject, plan.model(m)) for m in unit.spec.models]
        value["stores"] = [{"path": str(p.resolve()), "features": fingerprint(open_store(p).manifest)} for p in stores]
        value["spaces"] = unit.spec.spaces
        value["options"] = asdict(plan.fit)
    return _digest(value)


def is_done(plan: SweepPlan, unit: Unit, fingerprint: str) -> bool:
    """The unit's output is complete and its marker holds ``fingerprint``."""
    marker = unit.marker(plan.out)
    try:
        recorded = json.loads(marker.read_text()).get("fingerprint")
    except (OSError, json.JSONDecodeError):
        return False
    if recorded != fingerprint:
        return False
    if unit.kind == "fit":
        return (unit.path / "voxels.tsv").is_file() and (unit.path / "fit.json").is_file()
    from features.store import open_store

    try:
        open_store(unit.path)
    except InputError:
        return False
    return True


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
    from .pipeline import fit_study

    stores = [plan.store_path(unit.subject, plan.model(m)) for m in unit.spec.models]
    o = plan.fit
    fit_study(study=unit.subject.study, feature_stores=stores, out=unit.path, spaces=unit.spec.spaces,
              alphas=o.alphas, cv=o.cv, alpha_per_voxel=o.alpha_per_voxel, p_snr_threshold=o.p_snr,
              p_threshold=o.p, device=plan.device, seed=o.seed, force=True, verbose=False, client=client)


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
    table: object | None  # encoding.report.ROITable over every finished fit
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
            from .distributed import dask_client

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
    from .distributed import n_workers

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
    """ROI report per subject, the table across the sweep, and units.tsv."""
    from .report import load_fit, roi_table, study_rois, write_report
    from .tsv import write_tsv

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
        fits += [load_fit(p) for p in paths]
        labels += [f"{subject.name}/{f.name}" for f in mine]
    table = None
    if fits:
        table = roi_table([f.voxels for f in fits], rois=study_rois(fits[0]), labels=labels,
                          n_bootstrap=plan.report.n_bootstrap, seed=plan.report.seed,
                          n_test=[f.n_test for f in fits], p=[f.p_threshold for f in fits])
        counts = ", ".join(f"{sum(o.status == s for o in outcomes)} {s}" for s in ("done", "skipped", "failed"))
        markdown = f"# Sweep {plan.out.name}\n\nUnits: {counts}.\n\n" + table.to_markdown()
        for name, text in (("summary.md", markdown), ("summary.csv", table.to_csv())):
            with atomic_file(plan.out / name) as tmp:
                tmp.write_text(text)
        if verbose:
            print(f"\nsweep {plan.out}: {counts}; ROI reports in {plan.out / 'reports'}\n")
            print(table.to_markdown())
    for o in (o for o in outcomes if o.status == "failed"):  # said even when quiet
        print(f"failed: {o.kind} {o.subject}/{o.name}: {o.error}")
    return SweepResult(plan.out, outcomes, table, reports)
