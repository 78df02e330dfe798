"""Sweep plans (``p2v sweep --plan PLAN.toml``): the TOML file, its units of work and their fingerprints.

A plan (TOML, documented in docs/scale_out.md) names the subjects (study
directories), the models to extract (``p2v extract``) and the fits to run
(``p2v fit`` over one or more models' stores). Its units of work are

* one *extraction* per (subject, model): ``features/<subject>/<model>``;
* one *fit* per (subject, fit): ``fits/<subject>/<fit>``.

A finished unit leaves ``state/<kind>--<subject>--<name>.json`` holding the
fingerprint of what made it (:func:`unit_fingerprint`); :func:`is_done` tells
the runner (:mod:`p2v.sweep`) which units to skip.
"""
from __future__ import annotations

import hashlib
import json
import re
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

from encoding.base.errors import InputError
from encoding.reliability.p_snr_sources import DEFAULT_P_SNR_FROM, P_SNR_SOURCES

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
    p_snr_from: str = DEFAULT_P_SNR_FROM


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
               "max_parallel_fits": int, "p_snr": (int, float), "p": (int, float), "p_snr_from": str, "alpha_per_voxel": bool,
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
    return _plan_from_dict(raw, file)


def _plan_from_dict(raw: dict, file: Path | None = None) -> SweepPlan:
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
    if fit.p_snr_from not in P_SNR_SOURCES:
        raise InputError(f"[fit]: p_snr_from must be one of {', '.join(P_SNR_SOURCES)}, got {fit.p_snr_from!r}", where)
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


def check_plan_inputs(plan: SweepPlan) -> None:
    """Every subject's study and every given store is there, before the first unit runs."""
    for subject in plan.subjects:
        if not (subject.study / "study.json").is_file():
            raise InputError(f"subject {subject.name}: {subject.study} is not a study directory (study.json is missing)",
                             plan.path)
        for model in plan.models:
            if model.store is not None and not (plan.store_path(subject, model) / "manifest.json").is_file():
                raise InputError(f"subject {subject.name}, model {model.name}: {plan.store_path(subject, model)} is "
                                 "not a feature store (manifest.json is missing)", plan.path)
    if plan.device.startswith("cuda") or plan.device.startswith("mps"):
        from encoding.base.hardware import resolve_device

        resolve_device(plan.device)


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


def _study_identity(study: Path) -> dict:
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
    value = {"kind": unit.kind, "study": _study_identity(unit.subject.study)}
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
